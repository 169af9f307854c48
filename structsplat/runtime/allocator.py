"""A caching memory allocator (mimalloc) for the heavy commands on Linux.

Why: PyTorch's CPU allocator hands every large tensor straight to the C library, and glibc maps
allocations above 32 MB freshly from the kernel and unmaps them on free. The official forward allocates
tens of gigabytes of full-resolution feature maps this way (1.56 GB each at 294×518), so the kernel
zeroes every page again on first touch: on the 2-core development machine this "system" time was about
a third of the float32 forward (``clear_page_erms`` at the top of ``perf``). mimalloc keeps freed
memory in its arenas and reuses it; with arenas large enough for those maps and no purging, the
repeated zeroing disappears (same outputs, bit for bit: only where the bytes live changes).
See docs/benchmarks.md ("Model forward") for the figures.

A process cannot change its ``malloc`` after it started, so the library is put in front with
``LD_PRELOAD``: ``structsplat_cli.main`` re-runs itself once under it for the commands that do heavy
work (the way ``python -m torch.backends.xeon.run_cpu`` preloads jemalloc or tcmalloc). The library
comes from the ``cmeel-mimalloc`` wheel (a dependency on Linux). ``STRUCTSPLAT_ALLOCATOR`` chooses:
unset or ``mimalloc`` (the default), ``system`` (no preload), or a path to another allocator to
preload (jemalloc, tcmalloc). For your own Python scripts, ``preload_environment()`` gives the
variables to set (``structsplat info`` prints them).
"""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

#: Environment variable choosing the allocator: "mimalloc" (default), "system", or a library path.
ENV_CHOICE = "STRUCTSPLAT_ALLOCATOR"
#: The ``structsplat`` commands that allocate large tensors and so re-run under the preloaded allocator.
HEAVY_COMMANDS: tuple[str, ...] = ("reconstruct", "refine", "render", "batch", "train", "eval")
#: Set in the re-run process, so that a failed preload is not retried in a loop.
ENV_MARKER = "STRUCTSPLAT_ALLOCATOR_PRELOADED"
#: mimalloc settings: arenas that hold a 1.56 GB map (the default reserve is 1 GiB, and larger blocks
#: go back to the kernel on free), no purging of freed memory while the process lives, and arenas
#: committed as they are used (eager commit made the bf16 cast of a memory-mapped checkpoint 7x slower).
MIMALLOC_SETTINGS: Mapping[str, str] = {"MIMALLOC_ARENA_RESERVE": "8GiB", "MIMALLOC_PURGE_DELAY": "-1",
                                        "MIMALLOC_ARENA_EAGER_COMMIT": "0"}


@dataclass(frozen=True)
class AllocatorStatus:
    """Which allocator this process uses and which one the heavy commands would use.

    Args:
        active: "mimalloc <version>" when mimalloc serves this process, else "system"
        preload: the library the heavy commands preload, or None (system malloc)
        reason: why ``preload`` is None, when it is
    """

    active: str
    preload: Path | None
    reason: str = ""


def _mimalloc_version() -> str | None:
    """The version of the mimalloc loaded into this process, or None when it is not loaded."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None).mi_version
    except (AttributeError, OSError):
        return None
    fn.restype = ctypes.c_int
    v = int(fn())  # major * 10000 + minor * 100 + patch: 30403 for 3.4.3
    return f"{v // 10000}.{v // 100 % 100}.{v % 100}"


def bundled_mimalloc() -> Path | None:
    """The shared library of the ``cmeel-mimalloc`` wheel, or None when it is not installed.

    The files the wheel installed are read from the ``RECORD`` of its ``.dist-info`` folder on ``sys.path``;
    ``importlib.metadata`` finds them where there is no such folder (an egg, a zip). Importing
    ``importlib.metadata`` costs 0.1–0.2 s, paid by every heavy command before its re-run.
    """
    for entry in sys.path:
        for info in sorted(Path(entry or ".").glob("cmeel_mimalloc-*.dist-info")):
            try:
                lines = (info / "RECORD").read_text(encoding="utf-8").splitlines()
            except OSError:
                continue
            return _versioned_library([(line.split(",")[0], info.parent / line.split(",")[0]) for line in lines])
    try:
        from importlib.metadata import PackageNotFoundError, distribution
        dist = distribution("cmeel-mimalloc")
    except (ImportError, PackageNotFoundError):
        return None
    return _versioned_library([(str(f), Path(str(dist.locate_file(f)))) for f in dist.files or ()])


def _versioned_library(files: Sequence[tuple[str, Path]]) -> Path | None:
    """The first ``libmimalloc.so.N...`` among a wheel's (recorded name, location) pairs that is a file."""
    for recorded, path in files:
        name = Path(recorded).name
        if name.startswith("libmimalloc.so") and name.count(".") >= 2 and path.is_file():
            return path  # the versioned file, not a dangling link
    return None


def preload_library(env: Mapping[str, str] | None = None) -> tuple[Path | None, str]:
    """The allocator library the heavy commands should preload, and why none when it is None.

    Args:
        env: the environment to read ``STRUCTSPLAT_ALLOCATOR`` from (default: ``os.environ``)

    Returns:
        (library path or None, reason when None).
    """
    env = os.environ if env is None else env
    if not sys.platform.startswith("linux"):
        return None, "LD_PRELOAD is Linux only"
    choice = env.get(ENV_CHOICE, "mimalloc").strip() or "mimalloc"
    if choice == "system":
        return None, f"{ENV_CHOICE}=system"
    if choice == "mimalloc":
        lib = bundled_mimalloc()
        return (lib, "") if lib else (None, "the cmeel-mimalloc package is not installed")
    path = Path(choice).expanduser()
    if not path.is_file():
        return None, f"{ENV_CHOICE}={choice}: no such library file"
    return path, ""


def preload_environment(library: Path, env: Mapping[str, str] | None = None) -> dict[str, str]:
    """A copy of ``env`` that preloads ``library`` (first in ``LD_PRELOAD``) with the mimalloc settings.

    Settings the user already made are kept.

    Args:
        library: the allocator's shared library
        env: the base environment (default: ``os.environ``)

    Returns:
        The new environment.
    """
    out = dict(os.environ if env is None else env)
    current = [p for p in out.get("LD_PRELOAD", "").replace(":", " ").split() if p]
    if str(library) not in current:
        out["LD_PRELOAD"] = " ".join([str(library), *current])
    if "mimalloc" in library.name:
        for key, value in MIMALLOC_SETTINGS.items():
            out.setdefault(key, value)
    out[ENV_MARKER] = "1"
    return out


def active() -> str:
    """The allocator serving this process: "mimalloc <version>" or "system" (cheap: one symbol lookup)."""
    version = _mimalloc_version()
    return f"mimalloc {version}" if version else "system"


def status() -> AllocatorStatus:
    """What this process uses and what the heavy commands would preload (for ``structsplat info``)."""
    lib, reason = preload_library()
    return AllocatorStatus(active=active(), preload=lib, reason=reason)


def child_environment(choice: str, env: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a child process that should run with ``choice`` ("mimalloc" or "system").

    Used by the benchmarks so that their children measure what the CLI's heavy commands run with.

    Args:
        choice: "mimalloc" (preload it) or "system" (no preload, and none for the child's own re-runs)
        env: the base environment (default: ``os.environ``)

    Returns:
        The new environment.

    Raises:
        RuntimeError: mimalloc was asked for and cannot be preloaded here (the reason is in the message).
    """
    out = dict(os.environ if env is None else env)
    if choice == "system":
        out[ENV_CHOICE] = "system"
        return out
    lib, reason = preload_library(out)
    if lib is None:
        raise RuntimeError(f"cannot preload {choice}: {reason}")
    return preload_environment(lib, out)


def script_preload_line(library: Path) -> str:
    """The ``VAR=value ...`` prefix that runs a Python script with ``library`` preloaded and set up."""
    env = preload_environment(library, {})
    return " ".join(f"{k}={v}" for k, v in env.items() if k != ENV_MARKER)


def rerun_under_preload(argv: Sequence[str]) -> None:
    """Replace this process by ``python -m structsplat_cli ARGV...`` with the allocator preloaded.

    Returns without doing anything when there is nothing to do: not Linux, ``STRUCTSPLAT_ALLOCATOR=system``,
    no library, mimalloc already serving this process, or this process is itself the re-run (a preload
    that did not take is not retried). Standard streams, the working directory and the exit code are
    those of the re-run process.

    Args:
        argv: the command-line arguments after the program name
    """
    if os.environ.get(ENV_MARKER) or _mimalloc_version() is not None:
        return
    lib, _ = preload_library()
    if lib is None:
        return
    env = preload_environment(lib)
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable, "-m", "structsplat_cli", *argv], env)
    except OSError:
        return  # could not re-run: go on with the system allocator
