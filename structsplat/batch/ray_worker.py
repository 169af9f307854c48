"""The worker of ``batch --ray``: one per GPU (or per few cores), the model loaded once, one input a call.

:class:`SceneWorker` is a plain class; :mod:`structsplat.batch.ray_driver` makes it a Ray actor
(``ray.remote(SceneWorker)``), so this module imports no Ray and runs the same steps as the local
batch (:func:`structsplat.batch.local.run_batch`): decode the input, create the model on first use, run
``reconstruct`` and ``Reconstruction.save``. A failure of the input is returned as its one-line
error (the other inputs go on); an error creating the model, or an output folder the worker cannot
see, is returned as ``fatal`` (the batch stops, as the local batch does).

Where the output root is on storage the worker shares with the driver, the worker publishes the
folder there itself (atomically, by ``save``). With ``gather`` it saves into a private temporary
folder and returns the files (:func:`structsplat.batch.transfer.pack_scene`) for the driver to write.
"""

from __future__ import annotations

import os
import pickle
import shutil
import socket
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from structsplat.batch.transfer import SceneFiles, pack_scene
from structsplat.errors import PartialOutputError, StructsplatError, first_line

__all__ = ["SceneResult", "SceneTask", "SceneWorker", "WorkerInfo"]

_GATHER_PREFIX = "structsplat-gather-"


@dataclass(frozen=True)
class SceneTask:
    """One input for a worker.

    Args:
        input: the input as the worker reads it (folder, video, image list)
        name: its folder name under the output root
        root: the output root where the worker publishes the folder itself, or None to return the files
        probe: a folder the driver made under ``root``; a worker that cannot see it does not share the root
        reconstruct_options: keyword arguments for ``reconstruct`` and ``load_views`` (views, strategy,
            device, dtype, low_memory, ...)
        save_options: keyword arguments for ``Reconstruction.save`` (flythrough, ...)
    """

    input: str
    name: str
    root: str | None
    probe: str | None = None
    reconstruct_options: dict = field(default_factory=dict)
    save_options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class WorkerInfo:
    """Where a worker runs.

    Args:
        node_id: Ray's node id (hex)
        node_ip: the node's IP address
        host: the node's host name
        pid: the worker process
    """

    node_id: str
    node_ip: str
    host: str
    pid: int


@dataclass
class SceneResult:
    """What a worker made of one input.

    Args:
        name: the input's folder name
        status: "done", "partial" (saved without an optional output) or "failed"
        error: the one-line reason when failed or partial
        gaussians: Gaussians written
        seconds: time on the worker, decoding to publishing
        started: wall-clock start on the worker (seconds since the epoch)
        files: the scene's files (``gather`` only) [files]
        fatal: an error that stops the batch (the model could not be created, the root is not shared)
        resumed: the folder was complete already (an earlier attempt of this input published it)
    """

    name: str
    status: str
    error: str | None = None
    gaussians: int | None = None
    seconds: float = 0.0
    started: float = 0.0
    files: SceneFiles | None = None
    fatal: BaseException | None = None
    resumed: bool = False


def _portable(exc: BaseException) -> BaseException:
    """The exception itself when it survives pickling (its type picks the exit code), else a RuntimeError
    with its line."""
    try:
        back = pickle.loads(pickle.dumps(exc))
        return back if type(back) is type(exc) else RuntimeError(first_line(exc))
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {first_line(exc)}")


def _remove_stale_gather_folders() -> None:
    """Remove this node's gather folders whose worker process is gone (a worker killed mid-save)."""
    base = Path(tempfile.gettempdir())
    for p in base.glob(f"{_GATHER_PREFIX}*"):
        try:
            pid = int(p.name[len(_GATHER_PREFIX):].split("-")[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(p, ignore_errors=True)
        except (ValueError, PermissionError, OSError):
            continue


class SceneWorker:
    """Loads the model once (on its first input) and reconstructs one input per :meth:`run` call.

    Args:
        model: preset name, checkpoint folder or file, or hf:// id (``--model``), as this node sees it
        threads: torch CPU threads (the cores the actor reserved); None leaves torch's default
    """

    def __init__(self, model: str, threads: int | None = None) -> None:
        import torch

        self._spec = model
        self._model = None
        if threads:
            torch.set_num_threads(threads)
        _remove_stale_gather_folders()

    def info(self) -> WorkerInfo:
        """Where this worker runs (the driver waits for this before handing it inputs)."""
        import ray  # only ever called inside a Ray actor

        ctx = ray.get_runtime_context()
        return WorkerInfo(node_id=ctx.get_node_id(), node_ip=ray.util.get_node_ip_address(),
                          host=socket.gethostname(), pid=os.getpid())

    def _loaded(self):
        if self._model is None:
            from structsplat.models.presets import create_model

            self._model = create_model(self._spec)
        return self._model

    def run(self, task: SceneTask) -> SceneResult:
        """Reconstruct ``task.input`` into ``task.root/task.name`` (or into files, for ``gather``).

        Args:
            task: the input and the options

        Returns:
            The result; exceptions of the input are in it as one line, not raised.
        """
        from structsplat.pipeline import load_views, reconstruct

        started, t0 = time.time(), time.perf_counter()
        result = SceneResult(task.name, "failed", started=started)
        if task.root is not None:
            if task.probe is not None and not Path(task.probe).is_dir():
                result.fatal = StructsplatError(
                    f"{task.root}: the output folder is not visible on worker node {socket.gethostname()} "
                    "(not shared storage); pass --gather to write the scenes through the driver")
                return result
            report = Path(task.root) / task.name / "report.json"
            if report.is_file():  # an earlier attempt published it, then its worker died before answering
                return _resumed(result, report, t0)
        ropts = dict(task.reconstruct_options)
        view_keys = ("views", "strategy", "start", "end", "every", "skip_bad", "cameras", "max_views")
        try:
            t = time.perf_counter()
            prepared = load_views(task.input, **{k: ropts[k] for k in view_keys if k in ropts})
            seconds = time.perf_counter() - t
        except Exception as exc:  # the input's own failure
            result.error = first_line(exc)
            result.seconds = time.perf_counter() - t0
            return result
        try:
            net = self._loaded()
        except Exception as exc:  # as the local batch: a model that cannot be made stops the batch
            result.fatal = _portable(exc)
            return result
        scratch = None
        try:
            if task.root is not None:
                out = Path(task.root) / task.name
            else:
                scratch = Path(tempfile.mkdtemp(prefix=f"{_GATHER_PREFIX}{os.getpid()}-"))
                out = scratch / task.name
            try:
                rec = reconstruct(task.input, model=net, prepared=prepared, prepared_seconds=seconds, **ropts)
                rec.save(out, force=True, **task.save_options)
                result.status, result.gaussians = "done", len(rec.gaussians)
            except PartialOutputError as exc:  # saved, without an optional output (done on a resume)
                result.status, result.gaussians, result.error = "partial", len(rec.gaussians), first_line(exc)
            except Exception as exc:
                result.error = first_line(exc)
            if scratch is not None and result.status != "failed":
                result.files = pack_scene(out)
        finally:
            if scratch is not None:
                shutil.rmtree(scratch, ignore_errors=True)
        result.seconds = time.perf_counter() - t0
        return result


def _resumed(result: SceneResult, report: Path, t0: float) -> SceneResult:
    """The result for a folder that is complete already."""
    import json

    try:
        data = json.loads(report.read_text())
        result.gaussians = int(data["counts"]["gaussians"])
        result.status = "partial" if data.get("failed") else "done"
        if data.get("failed"):
            result.error = "; ".join(f"{k} failed: {v}" for k, v in data["failed"].items())
    except (OSError, ValueError, KeyError, TypeError):
        result.status = "done"
    result.resumed = True
    result.seconds = time.perf_counter() - t0
    return result
