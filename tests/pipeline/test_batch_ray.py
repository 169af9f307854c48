"""``batch --ray`` on a real Ray cluster of this machine: a head and a second node joined to it, one CPU
each, on the loopback (tools/ray_local_cluster.py), the drivers as separate processes like a user's.

Four inputs (two photo folders, a video: the apple clip cut to 8 frames, an empty video) with the small
fixture model: every good scene written once and bit for bit as the local batch writes it, the bad one
reported, the local batch's exit code; a worker killed with SIGKILL mid-task has its input run again on the other node;
the same command again recomputes nothing; ``--gather``; Ctrl-C with a cluster the batch started.
The clusters are torn down by their fixtures, and no process of them may survive.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.ray, pytest.mark.slow,
              pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs the ray extra")]

REPO = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("ray_local_cluster", REPO / "tools" / "ray_local_cluster.py")
ray_local_cluster = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ray_local_cluster)

GOOD = ("s0", "s1", "apple")
STUCK = "s1"  # the input whose first attempt hangs while writing, for the kill and the interrupt


@pytest.fixture(scope="module")
def cluster():
    c = ray_local_cluster.LocalCluster(nodes=2, cpus_per_node=1)
    c.start()
    try:
        yield c
    finally:
        c.stop()
        assert c.survivors() == [], "Ray processes of the test cluster survived"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, fox, apple_clip) -> list[Path]:
    root = tmp_path_factory.mktemp("in")
    shots = sorted(fox.iterdir())
    out = []
    for k in range(2):
        folder = root / f"s{k}"
        folder.mkdir()
        for p in shots[2 * k: 2 * k + 2]:
            shutil.copy(p, folder / p.name)
        out.append(folder)
    shutil.copy(apple_clip, root / "apple.mp4")
    (root / "broken.mp4").write_bytes(b"")
    return [*out, root / "apple.mp4", root / "broken.mp4"]


def _cli(args: list, *, patch: str = "", after: str = "") -> list[str]:
    """``python -c`` running the CLI after ``patch``; ``after`` runs at exit (the allocator re-run is off).
    Ctrl-C is Python's KeyboardInterrupt in it even where the test runner was started in the background
    (``make test &``), whose children inherit SIGINT ignored."""
    code = ("import signal, sys, atexit\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n"
            + textwrap.dedent(patch) + "\n"
            + (f"def _after():\n{textwrap.indent(textwrap.dedent(after), '    ')}\natexit.register(_after)\n"
               if after else "")
            + "from structsplat_cli.main import main\n"
            f"sys.argv = ['structsplat', *{[str(a) for a in args]!r}]\nmain()\n")
    return [sys.executable, "-c", code]


def _stuck_writing(marker: Path) -> str:
    """Driver patch: every Ray worker of this job, on its first write of STUCK's report.json, writes its pid
    to ``marker`` and hangs (until killed); a later attempt finds the marker and goes on."""
    return f"""
        import ray
        def _hook():
            import os, time
            from pathlib import Path
            import structsplat.outputs.reconstruction as scene_folder
            write = scene_folder.write_json_atomic
            def write_json_atomic(path, obj, **kwargs):
                marker = Path({str(marker)!r})
                if ".{STUCK}.partial-" in str(path) and not marker.exists():
                    tmp = marker.with_suffix(".tmp")
                    tmp.write_text(str(os.getpid()))
                    os.replace(tmp, marker)
                    time.sleep(600)
                return write(path, obj, **kwargs)
            scene_folder.write_json_atomic = write_json_atomic
        _init = ray.init
        def _init_with_hook(*args, **kwargs):
            return _init(*args, runtime_env={{"worker_process_setup_hook": _hook}}, **kwargs)
        ray.init = _init_with_hook
    """


def _wait_for(path: Path, proc: subprocess.Popen, seconds: float = 240) -> str:
    deadline = time.monotonic() + seconds
    while not path.exists():
        if proc.poll() is not None:
            _, err = proc.communicate()
            pytest.fail(f"the batch ended ({proc.returncode}) before {path.name}: {err[-3000:]}")
        assert time.monotonic() < deadline, f"{path.name} did not appear"
        time.sleep(0.05)
    return path.read_text()


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _last_line(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr
    return stderr.strip().splitlines()[-1]


def _report(root: Path) -> dict[str, dict]:
    return {i["name"]: i for i in json.loads((root / "batch_report.json").read_text())["items"]}


def _assert_complete_and_same(root: Path, reference: Path) -> None:
    """The good scenes and nothing else (no partial folder); each the local batch's, bit for bit."""
    assert sorted(p.name for p in root.iterdir()) == sorted([*GOOD, "batch_report.json"])
    for name in GOOD:
        for f in ("gaussians.ply", "cameras.json", "transforms.json"):
            assert (root / name / f).read_bytes() == (reference / name / f).read_bytes(), (name, f)
        assert json.loads((root / name / "report.json").read_text())["inputs"] == \
            json.loads((reference / name / "report.json").read_text())["inputs"]


@pytest.fixture(scope="module")
def local_reference(tmp_path_factory, inputs, small_checkpoint, cluster) -> Path:
    """The local batch of the same inputs (one torch thread, as each Ray worker here); Ray is never imported."""
    root = tmp_path_factory.mktemp("local") / "scenes"
    flag = root.parent / "ray-imported"
    command = _cli(["batch", *inputs, "--out", root, "--model", small_checkpoint, "--no-flythrough", "-q"],
                   after=f"open({str(flag)!r}, 'w').write(str('ray' in sys.modules))")
    result = subprocess.run(command, capture_output=True, text=True, env=cluster.env(), timeout=600)
    assert result.returncode == 1, result.stderr
    assert flag.read_text() == "False"
    assert {n: i["status"] for n, i in _report(root).items()} == {**dict.fromkeys(GOOD, "done"), "broken": "failed"}
    return root


def test_ray_batch_survives_a_killed_worker_and_resumes(tmp_path, inputs, small_checkpoint, cluster, local_reference):
    root = tmp_path / "scenes"
    marker = tmp_path / "stuck-worker-pid"
    args = ["batch", *inputs, "--out", root, "--model", small_checkpoint, "--no-flythrough", "-q",
            "--ray", cluster.address, "--ray-cpus-per-worker", "1"]
    proc = subprocess.Popen(_cli(args, patch=_stuck_writing(marker)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=cluster.env())
    try:
        pid = int(_wait_for(marker, proc))
        assert [p.name for p in root.iterdir() if p.name.startswith(f".{STUCK}.partial-")], "not stuck mid-write"
        os.kill(pid, signal.SIGKILL)  # the worker process, in the middle of writing STUCK
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 1, err  # as the local batch: an input failed
    line = _last_line(err)
    assert line.startswith("structsplat: error: 1 input(s) failed, first: ") and "broken.mp4" in line, line
    report = _report(root)
    assert {n: i["status"] for n, i in report.items()} == {**dict.fromkeys(GOOD, "done"), "broken": "failed"}
    assert "broken.mp4" in report["broken"]["error"] and "empty" in report["broken"]["error"]
    stuck = report[STUCK]["attempts"]
    assert [a["outcome"] for a in stuck] == ["worker died", "done"], stuck
    assert stuck[0]["pid"] == pid and stuck[1]["node_id"] != stuck[0]["node_id"]  # run again on the other node
    for name in GOOD:
        if name != STUCK:
            assert [a["outcome"] for a in report[name]["attempts"]] == ["done"], report[name]
    _assert_complete_and_same(root, local_reference)
    assert not _alive(pid)

    stamps = {n: (root / n / "report.json").stat().st_mtime_ns for n in GOOD}
    again = subprocess.run(_cli(args), capture_output=True, text=True, env=cluster.env(), timeout=300)
    assert again.returncode == 1 and "broken.mp4" in _last_line(again.stderr), again.stderr
    report = _report(root)
    assert {n: i["status"] for n, i in report.items()} == {**dict.fromkeys(GOOD, "skipped"), "broken": "failed"}
    assert {n: (root / n / "report.json").stat().st_mtime_ns for n in GOOD} == stamps  # nothing recomputed
    _assert_complete_and_same(root, local_reference)


def test_ray_auto_joins_ray_address_and_gathers_through_the_driver(tmp_path, inputs, small_checkpoint, cluster, local_reference):
    root = tmp_path / "scenes"
    args = ["batch", *inputs, "--out", root, "--model", small_checkpoint, "--no-flythrough", "--json",
            "--ray", "auto", "--ray-cpus-per-worker", "1", "--gather"]  # auto: joins RAY_ADDRESS
    result = subprocess.run(_cli(args), capture_output=True, text=True, env=cluster.env(RAY_ADDRESS=cluster.address),
                            timeout=300)
    assert result.returncode == 1, result.stderr
    items = {i["name"]: i for i in json.loads(result.stdout)["items"]}  # stdout is the JSON alone
    assert {n: i["status"] for n, i in items.items()} == {**dict.fromkeys(GOOD, "done"), "broken": "failed"}
    ray_record = json.loads((root / "batch_report.json").read_text())["ray"]
    assert ray_record["gather"] is True and ray_record["address"] == cluster.address
    assert len(ray_record["workers"]) == 2
    _assert_complete_and_same(root, local_reference)


def test_ctrl_c_stops_a_cluster_the_batch_started(tmp_path, inputs, small_checkpoint, cluster):
    """``--ray auto`` with no cluster to join starts one; Ctrl-C: exit 1 with the one line, the workers and
    that cluster gone, no half-written folder."""
    ray_tmp = Path(tempfile.mkdtemp(prefix="rayauto-", dir="/tmp"))
    root = tmp_path / "scenes"
    marker = tmp_path / "stuck-worker-pid"
    env = cluster.env(RAY_TMPDIR=str(ray_tmp), RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0")  # a local cluster on 127.0.0.1
    env.pop("RAY_ADDRESS", None)
    args = ["batch", *inputs, "--out", root, "--model", small_checkpoint, "--no-flythrough", "-q",
            "--ray", "auto", "--ray-cpus-per-worker", "1"]
    proc = subprocess.Popen(_cli(args, patch=_stuck_writing(marker)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        pid = int(_wait_for(marker, proc))
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 1, err
        assert _last_line(err) == "structsplat: error: interrupted; nothing was written under the output name"
        assert not _alive(pid)
        # the root this run created goes when no input had finished before Ctrl-C (which input the
        # other worker finishes first, if any, depends on the machine's speed); else what is there is complete
        entries = list(root.iterdir()) if root.exists() else []
        left = [p for p in entries if p.name.startswith(".") or p.name == STUCK]
        assert left == [], left  # no partial folder, and STUCK not published
        scenes = [p for p in entries if p.is_dir()]
        for scene in scenes:
            assert (scene / "report.json").is_file(), scene  # what is there is complete
        assert not root.exists() or scenes, "an output root with no finished input was left behind"
        deadline = time.monotonic() + 30
        while (survivors := _processes_under(ray_tmp)) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert survivors == [], survivors
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        for pid_line in _processes_under(ray_tmp):
            os.kill(int(pid_line.split()[0]), signal.SIGKILL)
        shutil.rmtree(ray_tmp, ignore_errors=True)


def _processes_under(folder: Path) -> list[str]:
    """Live processes whose command line names ``folder`` (the Ray processes of a cluster using it)."""
    found = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit() and _alive(int(proc.name)):
            try:
                cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if str(folder) in cmdline:
                found.append(f"{proc.name} {cmdline[:160]}")
    return found
