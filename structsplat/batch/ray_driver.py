"""``batch --ray``: the inputs of a batch run as Ray tasks on worker actors across a cluster.

The driver (this module) does what the local batch (:mod:`structsplat.batch.local`) does around the
model: expands the inputs, skips those whose folder is complete, records every input in
``root/batch_report.json`` and removes half-written folders of killed runs. The model runs in
worker actors (:class:`structsplat.batch.ray_worker.SceneWorker`), each loading it once: one actor per GPU
where the cluster has GPUs, else one per ``cpus_per_worker`` cores (:mod:`structsplat.batch.dispatch`).
Each worker takes one input at a time; the driver hands the next to whichever is idle.

Outputs are those of the local batch, folder for folder: a worker writes ``root/NAME`` itself when
``root`` is on storage it shares with the driver (checked: a worker that cannot see a probe folder
the driver made stops the batch with a hint), or with ``gather`` returns the files and the driver
publishes them (:mod:`structsplat.batch.transfer`). Either way a folder appears only when complete.

Faults: an input whose worker dies (killed, out of memory, its node lost) is run again, first in the
queue, by a worker on another node while one is alive there, up to ``retries`` times; a dead worker
is replaced while work remains. A bad input fails alone with its one-line error. An error creating
the model stops the batch, as locally. On Ctrl-C (or any error) the driver kills its workers, waits
for them to go, removes their half-written folders and disconnects; a cluster that ``ray.init``
started for this batch (``address="auto"`` with none running) shuts down with it.

Ray is imported only here, and only when a Ray batch runs (it is the optional extra ``ray``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import secrets
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from structsplat.batch.dispatch import Dispatcher, WorkerPlan, plan_workers
from structsplat.batch.local import BatchItem, plan_batch, remove_stale_partials
from structsplat.batch.ray_worker import SceneResult, SceneTask, SceneWorker, WorkerInfo
from structsplat.batch.transfer import publish_scene
from structsplat.errors import StructsplatError
from structsplat.runtime.atomic import write_json_atomic
from structsplat.runtime.progress import Reporter

__all__ = ["RayBatchItem", "RayMissingError", "RayOptions", "import_ray", "run_batch_ray"]

#: Seconds the driver waits with work queued and no worker able to take it before it gives up.
STALL_SECONDS = 600.0
#: Seconds the driver waits for killed workers to be gone before removing their half-written folders.
KILL_WAIT_SECONDS = 15.0


class RayMissingError(StructsplatError):
    """``--ray`` was asked for and Ray is not installed (exit 2, the line names the extra)."""


@dataclass(frozen=True)
class RayOptions:
    """How the batch uses the cluster.

    Args:
        address: "auto" (``RAY_ADDRESS``, else a cluster started on this machine with ``ray start``,
            else a new local one) or a cluster address (``host:6379``, ``ray://host:10001``)
        cpus_per_worker: cores per worker actor (None: 1 next to a GPU, else up to 4)
        workers: number of worker actors (None: as many as the cluster holds)
        retries: times an input whose worker died is run again
        gather: the workers return the scenes' files and the driver writes them (for an output folder
            the workers cannot see)
    """

    address: str = "auto"
    cpus_per_worker: int | None = None
    workers: int | None = None
    retries: int = 2
    gather: bool = False


@dataclass
class RayBatchItem(BatchItem):
    """The outcome for one input of a Ray batch: :class:`~structsplat.batch.local.BatchItem` and where it ran.

    Args:
        worker: the worker that finished it ("w1", ...)
        node: that worker's node IP address
        node_id: its Ray node id
        host: its host name
        started: wall-clock start of the finishing attempt on the worker (seconds since the epoch)
        finished: wall-clock end as the driver saw it
        attempts: every attempt, in order: worker, node, node_id, pid, started, seconds, outcome, error
    """

    worker: str | None = None
    node: str | None = None
    node_id: str | None = None
    host: str | None = None
    started: float | None = None
    finished: float | None = None
    attempts: list[dict] = field(default_factory=list)


def import_ray():
    """The ``ray`` module, or :class:`RayMissingError` with the install line."""
    try:
        import ray
    except ImportError as exc:
        raise RayMissingError(f'--ray needs Ray, which is not installed ({exc}); install the extra: '
                              f'pip install "structsplat[ray]"') from None
    return ray


def _death_types(ray) -> tuple[type[BaseException], ...]:
    """Errors of a task whose worker (or its node) died, as opposed to an error the task raised."""
    e = ray.exceptions
    names = ("RayActorError", "WorkerCrashedError", "NodeDiedError", "OutOfMemoryError", "ObjectLostError")
    return tuple(getattr(e, n) for n in names if hasattr(e, n))


def _line(exc: BaseException) -> str:
    """One line for a Ray error: the underlying ``XError: ...`` line where the text holds one."""
    text = str(getattr(exc, "cause", None) or exc)
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    named = [ln for ln in lines if re.match(r"^[\w.]+(Error|Exception|Exit): ", ln)]
    return (named[-1] if named else lines[0] if lines else type(exc).__name__)[:500]


def _connect(ray, address: str) -> None:
    try:
        ray.init(address=None if address == "auto" else address, logging_level=logging.WARNING,
                 log_to_driver=False)
    except ConnectionError as exc:
        raise ConnectionError(f"--ray {address}: no Ray cluster answered ({_line(exc)})") from None


@dataclass
class _Pool:
    """The driver's view of its worker actors."""

    handles: dict[int, object] = field(default_factory=dict)
    infos: dict[int, WorkerInfo] = field(default_factory=dict)
    since: dict[int, float] = field(default_factory=dict)
    done: dict[int, int] = field(default_factory=dict)
    started: int = 0
    ever_ready: bool = False
    start_failures: int = 0

    def label(self, key: int) -> str:
        return f"w{key}"

    def throughput(self, limit: int = 4) -> str:
        """Per-worker scenes and scenes per minute, for the progress bar."""
        now = time.monotonic()
        parts = [f"{self.label(k)} {self.done.get(k, 0)} ({60 * self.done.get(k, 0) / max(now - t, 1e-6):.1f}/min)"
                 for k, t in self.since.items() if k in self.handles]
        more = f", +{len(parts) - limit} more" if len(parts) > limit else ""
        return ", ".join(parts[:limit]) + more


def run_batch_ray(inputs: list[str], root: str | os.PathLike, *, model: str, options: RayOptions = RayOptions(),
                  reconstruct_options: dict | None = None, save_options: dict | None = None,
                  reporter: Reporter | None = None) -> list[RayBatchItem]:
    """Reconstruct every input into ``root/NAME`` on a Ray cluster.

    Args:
        inputs: inputs as given on the command line (expanded with :func:`structsplat.batch.local.expand_inputs`),
            paths the workers can read [inputs]
        root: output root folder (on the driver; shared with the workers unless ``options.gather``)
        model: preset name, checkpoint or hf:// id, as the workers see it (each worker loads it once)
        options: cluster address, worker sizing, retries, gather
        reconstruct_options: keyword arguments for ``reconstruct`` (views, strategy, device, dtype, ...)
        save_options: keyword arguments for ``Reconstruction.save`` (flythrough, ...)
        reporter: progress reporter (one bar over all inputs, with each worker's throughput)

    Returns:
        One item per input, in order; ``root/batch_report.json`` holds the same.

    Raises:
        RayMissingError: Ray is not installed.
        ConnectionError: no cluster answered at ``options.address``.
        StructsplatError: the workers cannot see ``root`` (without ``gather``), no node can hold a worker.
        Exception: the workers' error creating the model, as ``create_model`` raised it.
    """
    ray = import_ray()
    reporter = reporter or Reporter()
    root = Path(root)
    items, todo = plan_batch(inputs, root, RayBatchItem)
    report: dict = {"items": items, "ray": None}
    _write_report(root, report)
    task = reporter.task(f"batch on Ray ({len(todo)} to do, {len(items) - len(todo)} done before)", total=len(todo))
    if todo:
        # Ray's own notes to the driver (a worker that died) go to stderr, so stdout stays the caller's
        with contextlib.redirect_stdout(sys.stderr):
            try:
                _connect(ray, options.address)
                _drive(ray, todo, root, model, options, dict(reconstruct_options or {}), dict(save_options or {}),
                       reporter, task, report)
            finally:
                ray.shutdown()
    reporter.done(task)
    _write_report(root, report)
    return items


def _write_report(root: Path, report: dict) -> None:
    write_json_atomic(root / "batch_report.json", {**report, "items": [asdict(i) for i in report["items"]]})


def _drive(ray, todo: list[RayBatchItem], root: Path, model: str, options: RayOptions, ropts: dict, sopts: dict,
           reporter: Reporter, task, report: dict) -> None:
    """Start the workers, run every input of ``todo``, stop the workers (also on errors and Ctrl-C)."""
    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    plan = plan_workers(nodes, todo=len(todo), cpus_per_worker=options.cpus_per_worker, workers=options.workers)
    actor = ray.remote(SceneWorker).options(num_cpus=plan.num_cpus, num_gpus=plan.num_gpus, max_restarts=0,
                                            max_task_retries=0, scheduling_strategy="SPREAD")
    deaths = _death_types(ray)
    dispatcher = Dispatcher([i.name for i in todo], retries=options.retries)
    by_name = {i.name: i for i in todo}
    pool = _Pool()
    waiting: dict = {}  # ref -> ("info", key, None, t) or ("run", key, name, t)
    probe = None if options.gather else root / f".ray-shared-check.partial-{secrets.token_hex(6)}"
    try:
        address = ray.get_runtime_context().gcs_address
    except Exception:  # not known to every kind of driver (Ray Client)
        address = options.address
    report["ray"] = {"address": address, "plan": asdict(plan),
                     "gather": options.gather, "workers": {}}

    def start() -> None:
        pool.started += 1
        key = pool.started
        pool.handles[key] = actor.remote(model, plan.num_cpus)
        dispatcher.add_worker(key)
        waiting[pool.handles[key].info.remote()] = ("info", key, None, time.time())

    def describe() -> None:
        reporter.describe(task, f"batch on Ray ({dispatcher.alive()} workers): {pool.throughput()}")

    try:
        if probe is not None:
            probe.mkdir()
        for _ in range(plan.count):
            start()
        last_progress = time.monotonic()
        while not dispatcher.done:
            for key in dispatcher.idle():
                name = dispatcher.assign(key)
                if name is not None:
                    t = SceneTask(input=by_name[name].input, name=name, root=None if options.gather else str(root),
                                  probe=str(probe) if probe else None, reconstruct_options=ropts, save_options=sopts)
                    waiting[pool.handles[key].run.remote(t)] = ("run", key, name, time.time())
            if dispatcher.busy() == 0 and not dispatcher.idle():
                if time.monotonic() - last_progress > STALL_SECONDS:
                    raise StructsplatError(f"no Ray worker could start in {STALL_SECONDS:.0f} s ({_plan_line(plan)}); "
                                           "check `ray status` for free resources")
            else:
                last_progress = time.monotonic()
            done, _ = ray.wait(list(waiting), num_returns=1, timeout=1.0)
            for ref in done:
                kind, key, name, t0 = waiting.pop(ref)
                try:
                    value = ray.get(ref)
                except deaths as exc:
                    if kind == "info":
                        _start_failed(pool, dispatcher, key, exc, plan)
                    else:
                        _died(pool, dispatcher, by_name[name], key, exc, t0, reporter, task)
                    if dispatcher.pending and dispatcher.alive() < plan.count:
                        start()  # a replacement, while inputs wait
                except ray.exceptions.RayTaskError as exc:  # run() itself raised (not the input's error)
                    item = by_name[dispatcher.finished(key)]
                    failed = SceneResult(item.name, "failed", _line(exc), started=t0)
                    _attempt(pool, item, key, failed, t0, "failed")
                    _final(pool, item, key, failed, t0)
                    reporter.advance(task)
                else:
                    if kind == "info":
                        dispatcher.ready(key, value.node_id)
                        pool.infos[key], pool.since[key], pool.ever_ready = value, time.monotonic(), True
                        report["ray"]["workers"][pool.label(key)] = asdict(value)
                    else:
                        _finished(pool, dispatcher, by_name[name], key, value, root, t0, reporter, task)
                _write_report(root, report)
            describe()
    except BaseException:
        _stop(ray, pool, waiting, root, probe)
        raise
    _stop(ray, pool, waiting, root, probe)


def _plan_line(plan: WorkerPlan) -> str:
    gpu = f", {plan.num_gpus} GPU" if plan.num_gpus else ""
    return f"{plan.count} worker(s) of {plan.num_cpus} CPU{gpu}; the cluster holds {plan.capacity} now"


def _start_failed(pool: _Pool, dispatcher: Dispatcher, key: int, exc: BaseException, plan: WorkerPlan) -> None:
    """A worker died before it answered: its environment (structsplat not installed there, ...)."""
    dispatcher.died(key)
    pool.handles.pop(key, None)
    pool.start_failures += 1
    if (not pool.ever_ready and pool.start_failures >= plan.count) or pool.start_failures >= 3 * plan.count + 3:
        raise StructsplatError(f"the Ray workers could not start: {_line(exc)}")


def _where(pool: _Pool, key: int) -> dict:
    info = pool.infos.get(key)
    return {"worker": pool.label(key), "node": info.node_ip if info else None,
            "node_id": info.node_id if info else None, "host": info.host if info else None,
            "pid": info.pid if info else None}


def _attempt(pool: _Pool, item: RayBatchItem, key: int, result: SceneResult, t0: float, outcome: str) -> None:
    """Add one attempt to the item's record."""
    where = _where(pool, key)
    where.pop("host")
    item.attempts.append({**where, "started": result.started or t0,
                          "seconds": result.seconds or time.time() - t0, "outcome": outcome, "error": result.error})


def _final(pool: _Pool, item: RayBatchItem, key: int, result: SceneResult, t0: float) -> None:
    """Set the item's answer (status, error, Gaussians) and where it ran."""
    where = _where(pool, key)
    item.status, item.error, item.gaussians = result.status, result.error, result.gaussians
    item.seconds = result.seconds or time.time() - t0
    item.worker, item.node, item.node_id, item.host = where["worker"], where["node"], where["node_id"], where["host"]
    item.started, item.finished = result.started or t0, time.time()


def _finished(pool: _Pool, dispatcher: Dispatcher, item: RayBatchItem, key: int, result: SceneResult, root: Path,
              t0: float, reporter: Reporter, task) -> None:
    """A worker answered for ``item``: publish gathered files, record the answer."""
    if result.fatal is not None:
        raise result.fatal
    dispatcher.finished(key)
    if result.files is not None:
        try:
            publish_scene(result.files, root / item.name)
        except (OSError, ValueError) as exc:
            result.status, result.error = "failed", (str(exc).splitlines() or [type(exc).__name__])[0]
        result.files = None
    _attempt(pool, item, key, result, t0, "resumed" if result.resumed else result.status)
    _final(pool, item, key, result, t0)
    pool.done[key] = pool.done.get(key, 0) + (result.status != "failed")
    reporter.advance(task)


def _died(pool: _Pool, dispatcher: Dispatcher, item: RayBatchItem, key: int, exc: BaseException, t0: float,
          reporter: Reporter, task) -> None:
    """The worker died under ``item``: record the attempt; the item is queued again or, out of retries, failed."""
    where = f"{pool.label(key)} on {pool.infos[key].node_ip if key in pool.infos else '?'}"
    _, again = dispatcher.died(key)
    result = SceneResult(item.name, "failed", f"worker {where} died: {_line(exc)}", started=t0)
    _attempt(pool, item, key, result, t0, "worker died")
    pool.handles.pop(key, None)
    if again:
        reporter.note(f"{item.name}: worker {where} died; running it again on another worker")
        return
    result.error = f"its worker died {len(item.attempts)} time(s), last {where}: {_line(exc)}"
    _final(pool, item, key, result, t0)
    reporter.advance(task)


def _stop(ray, pool: _Pool, waiting: dict, root: Path, probe: Path | None) -> None:
    """Kill the workers, wait for their tasks to end, remove their half-written folders and the probe."""
    for handle in pool.handles.values():
        with contextlib.suppress(Exception):
            ray.kill(handle, no_restart=True)
    pool.handles.clear()
    refs = [r for r, (kind, *_) in waiting.items() if kind == "run"]
    if refs:
        with contextlib.suppress(Exception):
            ray.wait(refs, num_returns=len(refs), timeout=KILL_WAIT_SECONDS)
    waiting.clear()
    if probe is not None:
        shutil.rmtree(probe, ignore_errors=True)
    remove_stale_partials(root)
