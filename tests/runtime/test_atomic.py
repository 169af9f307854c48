"""Atomic writes: success, errors, and processes killed half-way through a write."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from structsplat.runtime.atomic import (
    atomic_path,
    atomic_write,
    is_temp_name,
    remove_stale_temps,
    temp_name_for,
    write_bytes_atomic,
    write_json_atomic,
    write_text_atomic,
)

REPO = Path(__file__).resolve().parents[2]


def _run_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_write_replaces_and_leaves_no_temp(tmp_path: Path) -> None:
    target = tmp_path / "out.bin"
    write_bytes_atomic(target, b"old")
    write_bytes_atomic(target, b"new content")
    assert target.read_bytes() == b"new content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_text_mode_writes_lf_and_utf8(tmp_path: Path) -> None:
    target = tmp_path / "a.txt"
    write_text_atomic(target, "α\nβ\n")
    assert target.read_bytes() == "α\nβ\n".encode()


def test_permissions_follow_umask_not_0600(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        write_bytes_atomic(tmp_path / "p.bin", b"x")
    finally:
        os.umask(old)
    if os.name == "posix":
        assert (tmp_path / "p.bin").stat().st_mode & 0o777 == 0o644


def test_error_inside_block_removes_temp_and_keeps_old_file(tmp_path: Path) -> None:
    target = tmp_path / "keep.json"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="boom"), atomic_write(target, "w") as f:
        f.write("partial new content")
        raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.json"]


def test_unserialisable_json_creates_nothing(tmp_path: Path) -> None:
    with pytest.raises(TypeError):
        write_json_atomic(tmp_path / "x.json", {"a": object()})
    with pytest.raises(ValueError):
        write_json_atomic(tmp_path / "x.json", {"a": float("nan")})
    assert list(tmp_path.iterdir()) == []


def test_atomic_path_keeps_suffix_for_format_sniffing_writers(tmp_path: Path) -> None:
    target = tmp_path / "img.png"
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".png" and tmp.name.startswith(".")
        assert is_temp_name(tmp.name)
        tmp.write_bytes(b"png bytes")
    assert target.read_bytes() == b"png bytes"
    assert not tmp.exists()


def test_overwrite_false_refuses_existing(tmp_path: Path) -> None:
    target = tmp_path / "a.txt"
    target.write_text("x")
    with pytest.raises(FileExistsError), atomic_write(target, "w", overwrite=False):
        pass
    assert target.read_text() == "x"


def test_temp_names_are_recognised_and_distinct(tmp_path: Path) -> None:
    names = {temp_name_for(tmp_path / "gaussians.ply").name for _ in range(50)}
    assert len(names) == 50
    assert all(is_temp_name(n) and n.endswith(".tmp.ply") for n in names)
    assert not is_temp_name("gaussians.ply") and not is_temp_name(".gaussians.ply")


def test_bad_mode_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="mode"), atomic_write(tmp_path / "a", "a"):
        pass


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"child exited early ({proc.returncode}): {err.decode()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("child never reached the kill point")
        time.sleep(0.01)


@pytest.mark.skipif(os.name != "posix", reason="needs POSIX signals")
def test_sigkill_half_way_leaves_no_final_file(tmp_path: Path) -> None:
    """A writer is SIGKILLed after 8 of 64 chunks: the old file survives, the new one never appears."""
    out = tmp_path / "scene"
    out.mkdir()
    target = out / "big.bin"
    target.write_bytes(b"previous complete version")
    ready = tmp_path / "ready"
    child = textwrap.dedent(
        """
        import sys
        from structsplat.runtime.atomic import atomic_write
        target, ready = sys.argv[1], sys.argv[2]
        with atomic_write(target, "wb") as f:
            for i in range(64):
                f.write(bytes([i]) * (1 << 18))
                if i == 7:
                    f.flush()
                    open(ready, "w").close()
                    sys.stdin.read()  # blocks until the parent kills us
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", child, str(target), str(ready)], stdin=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=_run_env())
    _wait_for(ready, proc)
    temps = [p for p in out.iterdir() if p.name != "big.bin"]
    assert len(temps) == 1 and is_temp_name(temps[0].name)
    assert temps[0].stat().st_size == 8 * (1 << 18)  # really half-way: 8 of 64 chunks
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stdin.close()
    proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    assert target.read_bytes() == b"previous complete version"
    leftovers = [p.name for p in out.iterdir() if p.name != "big.bin"]
    assert leftovers == [temps[0].name]  # only the hidden temp, never a partial final file
    assert remove_stale_temps(out) == [temps[0]]
    assert [p.name for p in out.iterdir()] == ["big.bin"]


@pytest.mark.skipif(os.name != "posix", reason="needs POSIX signals and resource limits")
def test_ply_writer_killed_mid_write_leaves_no_ply(tmp_path: Path) -> None:
    """write_ply is killed by the kernel (SIGXFSZ at a 1 MiB file-size limit) while writing ~6.8 MB."""
    ready = tmp_path / "ready"
    child = textwrap.dedent(
        """
        import resource, signal, sys
        sys.path.insert(0, sys.argv[3])
        from random_objects import random_gaussians
        from structsplat.formats.ply import write_ply
        g = random_gaussians(100_000, seed=1)
        open(sys.argv[2], "w").close()
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, resource.RLIM_INFINITY))
        signal.signal(signal.SIGXFSZ, signal.SIG_DFL)  # Python ignores it by default
        write_ply(sys.argv[1], g)
        """
    )
    target = tmp_path / "gaussians.ply"
    proc = subprocess.run([sys.executable, "-c", child, str(target), str(ready), str(Path(__file__).parents[1] / "helpers")],
                          capture_output=True, env=_run_env(), timeout=60)
    assert ready.exists(), proc.stderr.decode()
    assert proc.returncode == -signal.SIGXFSZ, proc.stderr.decode()
    assert not target.exists()
    files = [p for p in tmp_path.iterdir() if p.name != "ready"]
    assert len(files) == 1 and is_temp_name(files[0].name)
    assert files[0].stat().st_size == 1 << 20  # cut off half-way
    assert not any(p.name == "gaussians.ply" for p in tmp_path.iterdir())


def test_json_helper_output_is_parseable(tmp_path: Path) -> None:
    write_json_atomic(tmp_path / "a.json", {"x": [1, 2.5], "s": "é"})
    assert json.loads((tmp_path / "a.json").read_text(encoding="utf-8")) == {"x": [1, 2.5], "s": "é"}
    assert (tmp_path / "a.json").read_text(encoding="utf-8").endswith("\n")


def test_replace_folder_swaps_whole_folders_and_puts_the_old_one_back_on_failure(tmp_path, monkeypatch):
    from structsplat.runtime import atomic

    out, new = tmp_path / "scene", tmp_path / ".scene.partial-1"
    out.mkdir()
    (out / "old.txt").write_text("old")
    new.mkdir()
    (new / "new.txt").write_text("new")
    atomic.replace_folder(new, out)
    assert [p.name for p in out.iterdir()] == ["new.txt"] and not new.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]  # the replaced folder is gone

    again = tmp_path / ".scene.partial-2"
    again.mkdir()
    real_replace = atomic.os.replace

    def fail_second(src, dst):
        if src == again:
            raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", fail_second)
    with pytest.raises(OSError):
        atomic.replace_folder(again, out)
    assert [p.name for p in out.iterdir()] == ["new.txt"]  # the folder that was there is back
