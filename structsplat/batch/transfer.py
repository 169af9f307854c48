"""Moving a finished scene folder between machines as bytes, and publishing it atomically.

``batch --ray --gather`` runs the model on cluster workers that cannot see the output folder (a
laptop driving a remote cluster): the worker saves the scene into a private temporary folder, reads
it back with :func:`pack_scene` (relative path -> bytes) and returns that; the driver writes it with
:func:`publish_scene`, which fills a hidden sibling folder ``.<name>.partial-<pid>`` (the name the
local batch cleans up after a killed run) and renames it into place only when every file is there
and synced. A reader therefore sees no folder or the complete one, as for a folder that
``Reconstruction.save`` writes itself.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path, PurePosixPath

from structsplat.runtime.atomic import replace_folder

__all__ = ["SceneFiles", "pack_scene", "publish_scene", "scene_bytes"]

#: A scene folder's files: POSIX path relative to the folder -> content.
SceneFiles = dict[str, bytes]


def pack_scene(folder: str | os.PathLike) -> SceneFiles:
    """Read every file under ``folder`` (recursively).

    Args:
        folder: a finished scene folder

    Returns:
        relative POSIX path -> bytes, in sorted order; empty folders are not kept (a scene has none).

    Raises:
        ValueError: the folder holds a symbolic link or something that is not a plain file.
    """
    root = Path(folder)
    files: SceneFiles = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        if path.is_symlink() or not (path.is_file() or path.is_dir()):
            raise ValueError(f"{path}: not a plain file; a scene folder holds only files and folders")
        if path.is_file():
            files[rel] = path.read_bytes()
    return files


def scene_bytes(files: SceneFiles) -> int:
    """Total size of the files' contents in bytes."""
    return sum(len(v) for v in files.values())


def _checked(rel: str) -> PurePosixPath:
    """The relative path, refused when it could leave the folder (absolute, ``..``, empty parts)."""
    p = PurePosixPath(rel)
    if not rel or p.is_absolute() or any(part in ("", ".", "..") for part in rel.split("/")) or "\\" in rel:
        raise ValueError(f"{rel!r}: not a relative path inside the scene folder")
    return p


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:  # folders on some file systems cannot be synced; the rename stays atomic
        pass
    finally:
        os.close(fd)


def publish_scene(files: SceneFiles, out: str | os.PathLike) -> Path:
    """Write ``files`` as the folder ``out``, atomically: complete or not there at all.

    An existing ``out`` (an unfinished folder, as a resumed batch may find) is replaced the way
    ``Reconstruction.save(force=True)`` replaces it: moved aside, the new folder renamed in, the old
    one removed.

    Args:
        files: relative POSIX path -> bytes (from :func:`pack_scene`)
        out: the final folder; its parent must exist

    Returns:
        ``out`` as a Path.

    Raises:
        ValueError: a path that is absolute, holds ``..`` or would put a file where a folder is.
        OSError: writing failed (disk full, permission); nothing is left under ``out``'s name.
    """
    out = Path(out)
    checked = {_checked(rel): data for rel, data in files.items()}
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        folders = {tmp}
        for rel, data in checked.items():
            target = tmp.joinpath(*rel.parts)
            target.parent.mkdir(parents=True, exist_ok=True)
            folders.add(target.parent)
            with open(target, "xb") as f:  # "x": a second entry for the same name is refused, not merged
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        for folder in sorted(folders, key=lambda p: len(p.parts), reverse=True):
            _fsync(folder)
        replace_folder(tmp, out)
        _fsync(out.parent)
    except FileExistsError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ValueError(f"{out}: two entries of the scene's files name {exc.filename}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
