"""Atomic file writes: write to a temporary name in the same folder, then rename.

Every writer of the package (:mod:`structsplat.formats`, :mod:`structsplat.outputs`) goes through this
module, so that a run killed at any moment (Ctrl-C, SIGKILL, out of memory, a full disk) never leaves
a half-written file under a final name. A reader either sees the previous complete file, the new complete file, or no file.

How it works:

1. A temporary file is created next to the target, ``.<stem>.<token>.tmp<suffix>`` (hidden, with
   a random token, and with the target's suffix kept so that libraries that pick a format from
   the extension, such as OpenCV or PyAV, still work through :func:`atomic_path`).
2. The caller writes the complete content to it.
3. The data are flushed and ``fsync``-ed, the temporary file is renamed over the target with
   ``os.replace`` (atomic on POSIX and on Windows when both names are on the same volume, which
   holds because they share a folder), and the folder is ``fsync``-ed so the rename itself is
   durable.
4. If anything raises before the rename, the temporary file is removed and the target is left
   untouched.

A process killed with SIGKILL cannot run step 4; it leaves a hidden ``*.tmp*`` file but never a
partial file under the final name. :func:`remove_stale_temps` deletes such leftovers.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = [
    "atomic_path",
    "atomic_write",
    "write_bytes_atomic",
    "write_text_atomic",
    "write_json_atomic",
    "temp_name_for",
    "final_name",
    "is_temp_name",
    "remove_stale_temps",
    "replace_folder",
]

# ".<stem>.<12 hex digits>.tmp<suffix>": the pattern is specific enough that remove_stale_temps
# never deletes a file that this module did not create.
_TEMP_RE = re.compile(r"^\.(?P<stem>.*)\.(?P<token>[0-9a-f]{12})\.tmp(?P<suffix>\.[^.]*)?$")


def temp_name_for(path: str | os.PathLike[str]) -> Path:
    """A fresh temporary path in the same folder as ``path`` (not created).

    Args:
        path: the final file name

    Returns:
        ``<folder>/.<stem>.<token>.tmp<suffix>`` with a random 12-hex-digit token.
    """
    p = Path(path)
    return p.with_name(f".{p.stem}.{secrets.token_hex(6)}.tmp{p.suffix}")


def final_name(name: str) -> str:
    """The final file name a temporary name stands for (``.x.<token>.tmp.png`` -> ``x.png``); other names
    are returned as they are.

    Args:
        name: a file name (no folder)
    """
    m = _TEMP_RE.match(name)
    return m["stem"] + (m["suffix"] or "") if m else name


def is_temp_name(name: str) -> bool:
    """Whether a file name has the shape of one of our temporary files.

    Args:
        name: a file name (no folder)
    """
    return _TEMP_RE.match(name) is not None


def _create_temp(path: Path) -> Path:
    """Create (exclusively) and return a new empty temporary file next to ``path``."""
    for _ in range(16):
        tmp = temp_name_for(path)
        try:
            # 0o666 then the umask, like open(): the final file gets the usual permissions
            # (tempfile.mkstemp would give 0o600).
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise FileExistsError(errno.EEXIST, "could not create a unique temporary file", str(path))


def _fsync_path(path: Path) -> None:
    """fsync a file that is already closed."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_BINARY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(folder: Path) -> None:
    """fsync a folder so that a rename inside it is durable; a no-op where unsupported."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # Windows cannot open folders; renames there are durable on close
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _remove_quietly(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is renamed to ``path``.

    Use this for third-party writers that take a file name (``cv2.imwrite``, ``np.save``, PyAV).
    The temporary file exists (empty) when the block starts; the writer may replace it. When the
    block raises, the temporary file is removed and ``path`` is not touched.

    Args:
        path: the final file name; its folder must exist
        overwrite: replace an existing ``path`` (``False``: raise ``FileExistsError`` up front)

    Yields:
        The temporary path, in the same folder as ``path`` and with the same suffix.
    """
    final = Path(path)
    if not overwrite and final.exists():
        raise FileExistsError(errno.EEXIST, "refusing to overwrite", str(final))
    tmp = _create_temp(final)
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(errno.ENOENT, "the writer removed its temporary file", str(tmp))
        _fsync_path(tmp)
        os.replace(tmp, final)
    except BaseException:
        _remove_quietly(tmp)
        raise
    _fsync_dir(final.parent)


@contextlib.contextmanager
def atomic_write(
    path: str | os.PathLike[str],
    mode: str = "wb",
    *,
    encoding: str | None = "utf-8",
    newline: str | None = "\n",
    overwrite: bool = True,
) -> Iterator[IO[Any]]:
    """Open a temporary file for writing; on success it replaces ``path``.

    Example::

        with atomic_write(out / "cameras.json", "w") as f:
            json.dump(data, f)

    Args:
        path: the final file name; its folder must exist
        mode: ``"wb"`` (bytes) or ``"w"`` (text)
        encoding: text encoding (text mode only)
        newline: newline translation (text mode only); ``"\\n"`` writes the same bytes everywhere
        overwrite: replace an existing ``path`` (``False``: raise ``FileExistsError`` up front)

    Yields:
        The open file object. It is flushed, fsync-ed and closed by the context manager.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    with atomic_path(path, overwrite=overwrite) as tmp:
        if mode == "wb":
            f = open(tmp, "wb")  # closed below, before the rename
        else:
            f = open(tmp, "w", encoding=encoding, newline=newline)
        try:
            yield f
            f.flush()
            os.fsync(f.fileno())
        finally:
            f.close()


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes | bytearray | memoryview) -> Path:
    """Write ``data`` to ``path`` atomically and return the path.

    Args:
        path: the final file name
        data: the complete content
    """
    with atomic_write(path, "wb") as f:
        f.write(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike[str], text: str, *, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (``\\n`` newlines) and return the path.

    Args:
        path: the final file name
        text: the complete content
        encoding: text encoding
    """
    with atomic_write(path, "w", encoding=encoding) as f:
        f.write(text)
    return Path(path)


def write_json_atomic(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 2) -> Path:
    """Serialise ``obj`` as JSON (UTF-8, trailing newline) and write it atomically.

    The JSON text is built completely before the file is opened, so an object that cannot be
    serialised raises ``TypeError`` without creating any file. NaN and infinity are refused
    (``allow_nan=False``): they are not JSON.

    Args:
        path: the final file name
        obj: a JSON-serialisable object
        indent: indentation (None: one line)
    """
    text = json.dumps(obj, indent=indent, ensure_ascii=False, allow_nan=False) + "\n"
    return write_text_atomic(path, text)


def remove_stale_temps(folder: str | os.PathLike[str]) -> list[Path]:
    """Delete temporary files left in ``folder`` by writers that were killed.

    Only names of the exact shape this module creates are removed (see :func:`is_temp_name`).
    Do not call this while another process may be writing into the same folder.

    Args:
        folder: the folder to clean (not recursive)

    Returns:
        The removed paths, sorted.
    """
    removed = []
    for entry in sorted(Path(folder).iterdir()):
        if entry.is_file() and is_temp_name(entry.name):
            _remove_quietly(entry)
            removed.append(entry)
    return removed


def replace_folder(tmp: str | os.PathLike[str], out: str | os.PathLike[str]) -> None:
    """Move a finished temporary folder to ``out`` by rename, replacing a folder already there.

    An existing ``out`` is first renamed aside (``.NAME.old-PID``) and deleted only once the new
    folder is in place; if the move fails, it goes back, so ``out`` is always either the old
    folder or the new one, never a mix. ``tmp`` and ``out`` must be on the same file system.

    Args:
        tmp: the complete folder (usually a sibling of ``out`` with a temporary name)
        out: where it goes
    """
    import shutil

    tmp, out = Path(tmp), Path(out)
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        if old is not None:
            os.replace(old, out)  # the replaced folder goes back
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
