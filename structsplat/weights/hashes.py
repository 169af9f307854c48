"""sha256 of weight files: the pinned sums of the official files, and a cache of the sums computed here.

**Pinned sums.** ``bundled/official_sha256.json`` maps each official file (``REPO/FILE``) to the
sha256 of its content as the hub publishes it for LFS files, or to ``null`` where that sum could not
be known when the file was written: the hub is not reachable from where this package is developed,
and a sum is only pinned when it was read from a public source, never guessed or made up. A file
with no pin is reported as ``sha256 not pinned here (cannot be known offline)``, never as "ok".

**The hash cache.** Hashing a multi-GB checkpoint takes seconds to minutes, so the sum of a file is
kept in ``sha256-cache.json`` in the structsplat cache folder (``STRUCTSPLAT_CACHE``, else
``$XDG_CACHE_HOME/structsplat``, else ``~/.cache/structsplat``), keyed by the file's real path
with its size and ``mtime_ns``. A file whose size or modification time changed is hashed again;
the cache is rewritten atomically (a temporary file renamed over it), and a cache that cannot be
read or written is ignored (the sum is computed, nothing fails). ``report.json`` takes its sums from
here; ``structsplat weights verify`` always reads the file again (it is the integrity check) and
refreshes the entry.
"""

from __future__ import annotations

import json
import os
from functools import lru_cache
from importlib import resources
from pathlib import Path

from structsplat.weights.sources import OFFICIAL, sha256_file

#: the wording for an official file without a pinned sum
NOT_PINNED = "sha256 not pinned here (cannot be known offline)"
HASH_CACHE_NAME = "sha256-cache.json"
#: entries kept in the hash cache (the most recently written win)
HASH_CACHE_MAX = 256


@lru_cache(maxsize=1)
def _shipped_pins() -> dict[str, str | None]:
    text = resources.files("structsplat.weights").joinpath("bundled/official_sha256.json").read_text()
    return dict(json.loads(text)["files"])


def official_pins() -> dict[str, str]:
    """``REPO/FILE`` -> pinned sha256 of the official files that have one (see the module doc)."""
    return {name: sha.lower() for name, sha in _shipped_pins().items() if sha}


def official_name(role: str, path: Path) -> str | None:
    """The official file (``REPO/FILE``) a weight file of a role stands for, or None (a custom role).

    The file's own name decides (``model.pt`` and ``model.safetensors`` of VGGT-1B are different
    files with different sums); a renamed copy is matched by suffix among the role's weight files.
    """
    spec = OFFICIAL.get(role)
    if spec is None:
        return None
    names = [n for n in (*spec.files, *spec.alternatives) if not n.endswith(".json")]
    if path.name in names:
        return f"{spec.repo_id}/{path.name}"
    same_suffix = [n for n in names if Path(n).suffix == path.suffix]
    return f"{spec.repo_id}/{same_suffix[0]}" if len(same_suffix) == 1 else None


def pinned_sha256(role: str, path: Path) -> tuple[str | None, str | None]:
    """(official file name or None, its pinned sha256 or None) for a weight file of a role."""
    name = official_name(role, path)
    return name, (official_pins().get(name) if name else None)


def structsplat_cache_dir() -> Path:
    """structsplat's own cache folder: ``STRUCTSPLAT_CACHE``, ``$XDG_CACHE_HOME/structsplat`` or
    ``~/.cache/structsplat`` (not created here)."""
    if os.environ.get("STRUCTSPLAT_CACHE"):
        return Path(os.environ["STRUCTSPLAT_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "structsplat"


def hash_cache_file() -> Path:
    return structsplat_cache_dir() / HASH_CACHE_NAME


def _read_cache(path: Path) -> dict[str, dict]:
    try:
        data = json.loads(path.read_text())
        entries = data.get("files", {}) if data.get("format") == 1 else {}
        return {k: v for k, v in entries.items() if isinstance(v, dict)}
    except (OSError, ValueError, AttributeError):
        return {}


def _write_cache(path: Path, real: str, entry: dict) -> None:
    from structsplat.runtime.atomic import write_json_atomic

    try:
        entries = _read_cache(path)  # read again just before writing: another process may have added entries
        entries.pop(real, None)
        entries[real] = entry
        entries = dict(list(entries.items())[-HASH_CACHE_MAX:])
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, {"format": 1, "what": "sha256 of weight files by real path, size and mtime_ns "
                                                      "(structsplat.weights.hashes)", "files": entries})
    except (OSError, TypeError, ValueError):
        pass  # a cache that cannot be written costs a re-hash next time, nothing else


def file_sha256(path: str | os.PathLike, *, refresh: bool = False, cache: Path | None = None) -> str:
    """The sha256 of a file, from the hash cache when its size and mtime_ns are unchanged.

    Args:
        path: the file (symbolic links are followed: the cache key is the real path)
        refresh: hash the file even if the cache has it (and update the cache)
        cache: the cache file (default: ``sha256-cache.json`` in :func:`structsplat_cache_dir`)
    """
    real = os.path.realpath(path)
    cache = cache or hash_cache_file()
    st = os.stat(real)
    if not refresh:
        entry = _read_cache(cache).get(real)
        if entry and entry.get("size") == st.st_size and entry.get("mtime_ns") == st.st_mtime_ns \
                and isinstance(entry.get("sha256"), str):
            return entry["sha256"]
    digest = sha256_file(Path(real))
    after = os.stat(real)
    if (after.st_size, after.st_mtime_ns) == (st.st_size, st.st_mtime_ns):  # not changed while it was read
        _write_cache(cache, real, {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": digest})
    return digest
