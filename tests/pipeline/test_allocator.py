"""The caching allocator: which library the heavy commands preload, and that the CLI really re-runs under it."""

import json
import os
import platform
import shutil
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

from structsplat.runtime import allocator

LINUX_WHEEL = sys.platform.startswith("linux") and platform.machine() in ("x86_64", "aarch64")
ROOT = Path(__file__).resolve().parents[2]


def test_bundled_mimalloc_is_found_where_the_dependency_installs():
    lib = allocator.bundled_mimalloc()
    if LINUX_WHEEL:
        assert lib is not None and lib.is_file() and lib.name.startswith("libmimalloc.so")
        assert allocator.preload_library({}) == (lib, "")
    else:
        assert allocator.preload_library({})[0] is None


def test_the_wheels_record_and_importlib_metadata_name_the_same_library(tmp_path, monkeypatch):
    """The RECORD read directly (no ``importlib.metadata`` import before the re-run) and the fallback agree;
    a dangling versioned link and the unversioned name are passed over."""
    from importlib.metadata import PackageNotFoundError, distribution

    try:
        dist = distribution("cmeel-mimalloc")
    except PackageNotFoundError:
        pytest.skip("cmeel-mimalloc is not installed")
    fast = allocator.bundled_mimalloc()
    import importlib.metadata

    monkeypatch.setattr(sys, "path", [str(tmp_path)])  # no dist-info on the path: importlib.metadata's answer
    monkeypatch.setattr(importlib.metadata, "distribution", lambda name: dist)
    assert allocator.bundled_mimalloc() == fast is not None
    site = tmp_path / "site"
    (site / "cmeel_mimalloc-9.dist-info").mkdir(parents=True)
    (site / "lib").mkdir()
    (site / "lib" / "libmimalloc.so").write_bytes(b"")
    (site / "lib" / "libmimalloc.so.9").symlink_to(site / "lib" / "gone")
    (site / "lib" / "libmimalloc.so.9.1").write_bytes(b"")
    (site / "cmeel_mimalloc-9.dist-info" / "RECORD").write_text(
        "lib/libmimalloc.so,,\nlib/libmimalloc.so.9,,\nlib/libmimalloc.so.9.1,sha256=x,1\n")
    monkeypatch.setattr(sys, "path", [str(site)])
    assert allocator.bundled_mimalloc() == site / "lib" / "libmimalloc.so.9.1"


def test_choice_system_and_bad_path_mean_no_preload(tmp_path):
    lib, reason = allocator.preload_library({allocator.ENV_CHOICE: "system"})
    assert lib is None and "system" in reason
    if sys.platform.startswith("linux"):
        lib, reason = allocator.preload_library({allocator.ENV_CHOICE: str(tmp_path / "libnope.so")})
        assert lib is None and "libnope.so" in reason and "no such library" in reason
        other = tmp_path / "libjemalloc.so.2"
        other.write_bytes(b"")
        assert allocator.preload_library({allocator.ENV_CHOICE: str(other)}) == (other, "")


def test_preload_environment_prepends_and_keeps_user_settings(tmp_path):
    lib = tmp_path / "libmimalloc.so.3"
    env = allocator.preload_environment(lib, {"LD_PRELOAD": "/x/libfoo.so", "MIMALLOC_PURGE_DELAY": "10",
                                              "PATH": "/bin"})
    assert env["LD_PRELOAD"] == f"{lib} /x/libfoo.so"
    assert env["MIMALLOC_PURGE_DELAY"] == "10"  # the user's choice wins
    assert env["MIMALLOC_ARENA_RESERVE"] == allocator.MIMALLOC_SETTINGS["MIMALLOC_ARENA_RESERVE"]
    assert env["PATH"] == "/bin" and env[allocator.ENV_MARKER] == "1"
    again = allocator.preload_environment(lib, env)
    assert again["LD_PRELOAD"] == env["LD_PRELOAD"]  # not added twice
    assert "MIMALLOC_ARENA_RESERVE" not in allocator.preload_environment(tmp_path / "libjemalloc.so.2", {})


def _mapped_mimalloc(pid: str = "self") -> list[str]:
    """The libmimalloc files mapped into a process, from the kernel's view (/proc/PID/maps)."""
    with open(f"/proc/{pid}/maps") as f:
        return sorted({line.split()[-1] for line in f if "libmimalloc" in line})


_CHILD_REPORT = ("import json, structsplat.runtime.allocator as a; "
                 "maps = sorted({l.split()[-1] for l in open('/proc/self/maps') if 'libmimalloc' in l}); "
                 "print(json.dumps([a.active(), maps]))")


def _child_report(env: dict) -> tuple[str, list[str]]:
    out = subprocess.run([sys.executable, "-c", _CHILD_REPORT], env=env, capture_output=True, text=True, check=True)
    active, maps = json.loads(out.stdout)
    return active, maps


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/PID/maps and LD_PRELOAD are Linux only")
def test_status_says_what_the_kernel_has_mapped():
    assert (allocator.status().active != "system") == bool(_mapped_mimalloc())  # this test process, either way
    plain = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", allocator.ENV_MARKER)}
    assert _child_report(plain) == ("system", [])
    if LINUX_WHEEL:  # the dependency is installed there: a preloaded child runs on it and says so
        lib = allocator.bundled_mimalloc()
        active, maps = _child_report(allocator.preload_environment(lib, plain))
        assert maps == [str(lib.resolve())]
        assert active == f"mimalloc {version('cmeel-mimalloc').split('+')[0]}"


@pytest.mark.skipif(not LINUX_WHEEL, reason="the mimalloc wheel exists for Linux x86_64/aarch64 only")
def test_torch_runs_under_the_preloaded_allocator():
    lib = allocator.bundled_mimalloc()
    code = ("import torch, structsplat.runtime.allocator as a; x = torch.randn(64, 1024, 1024); y = (x @ x[0]).sum(); "
            "del x; z = torch.ones(300, 1024, 1024); print(a.status().active, float(z.sum()))")
    env = allocator.preload_environment(lib, os.environ)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    name, total = out.stdout.split()[:2], out.stdout.split()[2]
    assert name[0] == "mimalloc" and name[1].count(".") == 2
    assert float(total) == 300 * 1024 * 1024


#: Imported by every Python process of the run (PYTHONPATH): one line per process start, from the kernel.
_PROBE = """
import json, os
with open("/proc/self/maps") as f:
    maps = sorted({line.split()[-1] for line in f if "libmimalloc" in line})
with open(os.environ["STRUCTSPLAT_TEST_PROBE"], "a") as f:
    f.write(json.dumps({"pid": os.getpid(), "maps": maps, "marker": os.environ.get(MARKER)}) + "\\n")
""".replace("MARKER", repr(allocator.ENV_MARKER))


@pytest.mark.skipif(not LINUX_WHEEL, reason="the mimalloc wheel exists for Linux x86_64/aarch64 only")
@pytest.mark.parametrize("choice", ["mimalloc", "system"])
def test_reconstruct_reruns_under_mimalloc_unless_told_not_to(tmp_path, fox, small_checkpoint, choice):
    probe_dir, probe_log = tmp_path / "probe", tmp_path / "starts.jsonl"
    probe_dir.mkdir()
    (probe_dir / "sitecustomize.py").write_text(_PROBE)
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", allocator.ENV_MARKER)}
    env[allocator.ENV_CHOICE] = choice
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(probe_dir), env.get("PYTHONPATH")) if p)
    env["STRUCTSPLAT_TEST_PROBE"] = str(probe_log)
    photos = tmp_path / "photos"  # two photos: the allocator, not the input, is what this checks
    photos.mkdir()
    for p in sorted(fox.iterdir())[:2]:
        shutil.copy(p, photos / p.name)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "structsplat_cli", "reconstruct", str(photos), "--out", str(out),
                             "--model", str(small_checkpoint), "--no-flythrough", "--json", "--quiet"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    starts = [start for line in probe_log.read_text().splitlines() if (start := json.loads(line))["pid"] == proc.pid]
    summary = json.loads(stdout)
    report = json.loads((out / "report.json").read_text())
    lib = allocator.bundled_mimalloc()
    if choice == "mimalloc":
        # the same process (execve keeps the pid) started twice: on the system allocator, then with the
        # library mapped by the kernel before any Python code ran, marked so that it does not re-run again
        assert starts == [{"pid": proc.pid, "maps": [], "marker": None},
                          {"pid": proc.pid, "maps": [str(lib.resolve())], "marker": "1"}]
        assert summary["allocator"] == f"mimalloc {version('cmeel-mimalloc').split('+')[0]}"
    else:
        assert starts == [{"pid": proc.pid, "maps": [], "marker": None}]  # no re-run, nothing preloaded
        assert summary["allocator"] == "system"
    assert report["settings"]["allocator"] == summary["allocator"]


def test_child_environment_for_the_benchmarks(tmp_path):
    env = allocator.child_environment("system", {"PATH": "/bin"})
    assert env == {"PATH": "/bin", allocator.ENV_CHOICE: "system"}
    if LINUX_WHEEL:
        env = allocator.child_environment("mimalloc", {"PATH": "/bin"})
        assert env["LD_PRELOAD"] == str(allocator.bundled_mimalloc()) and env[allocator.ENV_MARKER] == "1"
        line = allocator.script_preload_line(allocator.bundled_mimalloc())
        assert line.startswith(f"LD_PRELOAD={allocator.bundled_mimalloc()} ") and allocator.ENV_MARKER not in line
    else:
        with pytest.raises(RuntimeError, match="cannot preload mimalloc"):
            allocator.child_environment("mimalloc", {})
