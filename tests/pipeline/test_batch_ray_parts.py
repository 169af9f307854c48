"""``batch --ray`` without a cluster: worker sizing, the dispatch rules, moving a scene as files, the
worker's answers, the CLI's checks and the missing extra. The cluster tests are in test_batch_ray.py."""

from __future__ import annotations

import json
import sys

import pytest
from typer.testing import CliRunner

from structsplat.batch.dispatch import Dispatcher, plan_workers
from structsplat.batch.ray_worker import SceneTask, SceneWorker
from structsplat.batch.transfer import pack_scene, publish_scene
from structsplat.errors import StructsplatError
from structsplat_cli.app import app

runner = CliRunner()


# --- sizing -------------------------------------------------------------------------------------------

def test_plan_one_worker_per_gpu():
    nodes = [{"CPU": 16.0, "GPU": 4.0}, {"CPU": 8.0, "GPU": 2.0}, {"CPU": 4.0}]
    plan = plan_workers(nodes, todo=100)
    assert (plan.count, plan.num_gpus, plan.num_cpus, plan.capacity) == (6, 1, 1, 6)
    assert plan_workers(nodes, todo=3).count == 3  # no more workers than inputs
    # 4 cores beside each GPU: the 16-core node holds 4 such workers, the 8-core one 2
    assert plan_workers(nodes, todo=100, cpus_per_worker=4).capacity == 6
    assert plan_workers(nodes, todo=100, cpus_per_worker=8).capacity == 3


def test_plan_cpu_workers_per_cores():
    nodes = [{"CPU": 16.0}, {"CPU": 6.0}]
    plan = plan_workers(nodes, todo=100)
    assert (plan.count, plan.num_gpus, plan.num_cpus) == (5, 0, 4)  # 4 + 1
    assert plan_workers(nodes, todo=100, cpus_per_worker=2).count == 11
    assert plan_workers([{"CPU": 2.0}], todo=9).num_cpus == 2  # a small node: its cores, not 4
    assert plan_workers([{"CPU": 1.0}, {"CPU": 1.0}], todo=6, cpus_per_worker=1).count == 2
    assert plan_workers(nodes, todo=100, workers=30).count == 30  # asked for: the extra ones wait for nodes


def test_plan_refuses_what_no_node_holds():
    with pytest.raises(StructsplatError, match="--ray-cpus-per-worker 8: no node .* has 8 CPUs .*largest has 6"):
        plan_workers([{"CPU": 6.0}], todo=4, cpus_per_worker=8)
    with pytest.raises(StructsplatError, match="no node with a CPU"):
        plan_workers([], todo=4)


# --- dispatch -----------------------------------------------------------------------------------------

def _two_nodes(retries: int = 2) -> Dispatcher:
    d = Dispatcher(["a", "b", "c", "d"], retries=retries)
    for key, node in ((1, "n1"), (2, "n2")):
        d.add_worker(key)
        d.ready(key, node)
    return d


def test_dispatch_in_order_one_input_per_worker():
    d = _two_nodes()
    assert (d.assign(1), d.assign(2), d.assign(1)) == ("a", "b", None)  # worker 1 is busy
    assert d.finished(1) == "a" and d.assign(1) == "c"
    assert d.idle() == [] and d.busy() == 2 and not d.done


def test_a_dead_workers_input_goes_first_to_another_node():
    d = _two_nodes()
    d.assign(1), d.assign(2)  # a on n1, b on n2
    assert d.died(1) == ("a", True)
    d.add_worker(3)
    d.ready(3, "n1")  # the replacement, on the node where a's worker died
    assert d.assign(3) == "c"  # a waits for the worker on n2
    d.finished(2)
    assert d.assign(2) == "a" and d.attempts["a"] == 2


def test_a_dead_workers_input_runs_on_its_node_when_no_other_is_alive():
    d = Dispatcher(["a"], retries=1)
    d.add_worker(1)
    d.ready(1, "n1")
    d.assign(1)
    assert d.died(1) == ("a", True)
    d.add_worker(2)
    d.ready(2, "n1")
    assert d.assign(2) == "a"
    assert d.died(2) == ("a", False)  # out of retries: 2 attempts
    assert d.done and d.attempts["a"] == 2


def test_a_worker_not_ready_gets_nothing():
    d = Dispatcher(["a"])
    d.add_worker(1)
    assert d.assign(1) is None and d.idle() == []
    assert d.died(1) == (None, False) and d.pending[0] == "a"


# --- a scene as files ---------------------------------------------------------------------------------

def _scene(folder):
    (folder / "views").mkdir(parents=True)
    (folder / "views" / "v0.png").write_bytes(b"\x89PNG fake")
    (folder / "report.json").write_text('{"counts": {"gaussians": 3}}\n')
    (folder / "gaussians.ply").write_bytes(bytes(range(256)) * 10)
    return folder


def test_pack_and_publish_give_the_same_folder(tmp_path):
    files = pack_scene(_scene(tmp_path / "src" / "garden"))
    assert sorted(files) == ["gaussians.ply", "report.json", "views/v0.png"]
    root = tmp_path / "out"
    root.mkdir()
    (root / "garden").mkdir()  # an unfinished folder a resumed batch finds: replaced
    (root / "garden" / "stale.txt").write_text("x")
    publish_scene(files, root / "garden")
    assert pack_scene(root / "garden") == files
    assert sorted(p.name for p in root.iterdir()) == ["garden"]  # no partial or old folder left


@pytest.mark.parametrize("bad", ["../escape.txt", "/abs.txt", "views/../../x", "a//b", ""])
def test_publish_refuses_paths_outside_the_folder(tmp_path, bad):
    with pytest.raises(ValueError, match="not a relative path inside the scene folder"):
        publish_scene({"report.json": b"{}", bad: b"x"}, tmp_path / "garden")
    assert list(tmp_path.iterdir()) == []


def test_publish_that_fails_midway_leaves_nothing(tmp_path):
    with pytest.raises(ValueError, match="two entries"):  # a file and a folder of one name
        publish_scene({"views": b"x", "views/v0.png": b"y"}, tmp_path / "garden")
    assert list(tmp_path.iterdir()) == []


# --- the worker, in this process -------------------------------------------------------------------------

def test_worker_that_cannot_see_the_root_stops_the_batch(tmp_path):
    worker = SceneWorker("structsplat-small", threads=None)
    task = SceneTask(input=str(tmp_path), name="x", root=str(tmp_path), probe=str(tmp_path / ".missing"))
    result = worker.run(task)
    assert isinstance(result.fatal, StructsplatError) and "pass --gather" in str(result.fatal)


def test_worker_reports_a_bad_input_on_one_line_and_loads_no_model(tmp_path, model_calls):
    (tmp_path / "broken.mp4").write_bytes(b"")
    worker = SceneWorker("structsplat-small")
    result = worker.run(SceneTask(input=str(tmp_path / "broken.mp4"), name="broken", root=str(tmp_path / "out")))
    assert result.status == "failed" and result.fatal is None and model_calls == []
    assert "broken.mp4" in result.error and "\n" not in result.error


def test_worker_model_error_is_fatal_with_its_type(tmp_path, fox):
    worker = SceneWorker(str(tmp_path / "no-such-checkpoint"))
    result = worker.run(SceneTask(input=str(fox), name="fox", root=None))
    assert result.fatal is not None and str(tmp_path / "no-such-checkpoint") in str(result.fatal)
    assert isinstance(result.fatal, (StructsplatError, ValueError, FileNotFoundError))  # exit 2 as locally


def test_worker_finds_a_folder_an_earlier_attempt_published(tmp_path):
    _scene(tmp_path / "out" / "garden")
    result = SceneWorker("structsplat-small").run(SceneTask(input="unused", name="garden", root=str(tmp_path / "out")))
    assert (result.status, result.resumed, result.gaussians) == ("done", True, 3)


# --- the command line ----------------------------------------------------------------------------------

@pytest.mark.parametrize(("options", "needle"), [
    (["--gather"], "--gather: only with --ray"),
    (["--ray-workers", "2"], "--ray-workers: only with --ray"),
    (["--retries", "5"], "--retries: only with --ray"),
    (["--ray", "auto", "--ray-cpus-per-worker", "0"], "--ray-cpus-per-worker 0: give at least 1 core"),
    (["--ray", "auto", "--retries", "-1"], "--retries -1: give at least 0 retries"),
])
def test_ray_options_checked_first(tmp_path, fox, model_calls, options, needle):
    result = runner.invoke(app, ["batch", str(fox), "--out", str(tmp_path / "o"), "-q", *options])
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().splitlines() == [f"structsplat: error: {needle}"]
    assert not (tmp_path / "o").exists() and model_calls == []


def test_missing_ray_names_the_extra(tmp_path, fox, model_calls, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails, as where it is not installed
    result = runner.invoke(app, ["batch", str(fox), "--out", str(tmp_path / "o"), "--ray", "auto", "-q"])
    assert result.exit_code == 2
    line = result.stderr.strip().splitlines()
    assert line == ['structsplat: error: --ray needs Ray, which is not installed; install the extra: '
                    'pip install "structsplat[ray]"'], line
    from structsplat.batch.ray_driver import RayMissingError, run_batch_ray

    with pytest.raises(RayMissingError, match=r'pip install "structsplat\[ray\]"'):
        run_batch_ray([str(fox)], tmp_path / "o2", model="structsplat-small")
    assert not (tmp_path / "o2").exists()


def test_ray_batch_with_everything_done_needs_no_cluster(tmp_path, monkeypatch):
    """All folders complete: no ray.init, the same report as the local batch's (every input skipped)."""
    import structsplat.batch.ray_driver as batch_ray

    _scene(tmp_path / "out" / "garden")

    class NoCluster:
        def init(self, *a, **k):
            raise AssertionError("connected to a cluster")

    monkeypatch.setattr(batch_ray, "import_ray", lambda: NoCluster())
    items = batch_ray.run_batch_ray([str(tmp_path / "in" / "garden")], tmp_path / "out", model="structsplat-small")
    assert [(i.name, i.status) for i in items] == [("garden", "skipped")]
    report = json.loads((tmp_path / "out" / "batch_report.json").read_text())
    assert report["items"][0]["status"] == "skipped" and report["ray"] is None
