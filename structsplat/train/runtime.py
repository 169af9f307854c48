"""Where a run executes and what it records: processes, device, precision, metric logs.

- Processes: a run started by ``torchrun`` (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
  ``MASTER_ADDR`` in the environment) joins a process group, nccl on CUDA and gloo on CPU, and
  trains with ``DistributedDataParallel``. Without those variables it is one process.
- Precision: "auto" is bf16 autocast on CUDA devices that support bf16 and fp32 elsewhere (CPU
  bf16 autocast is correct but rarely faster); "bf16" forces autocast, "fp32" disables it.
  Rendering and the loss are always float32.
- Logs (rank 0 only): ``metrics.jsonl`` (one JSON object per logged step), TensorBoard scalars
  when ``torch.utils.tensorboard`` is importable (otherwise one note says it is skipped).
- Data: the next batch is drawn in one background thread while a step computes, by default where
  torch's threads leave a core free (:class:`BatchPrefetch`, ``data.prefetch``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

import torch
import torch.distributed as dist

__all__ = ["BatchPrefetch", "DistInfo", "MetricsLog", "autocast_dtype", "init_distributed", "pick_device",
           "prefetch_wanted", "shutdown_distributed"]

T = TypeVar("T")


@dataclass(frozen=True)
class DistInfo:
    """This process's place in the run.

    Args:
        rank: global rank
        world_size: number of processes
        local_rank: rank on this machine
        initialized: whether this module started the process group (and must end it)
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    initialized: bool = False

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()


def pick_device(name: str, local_rank: int = 0) -> torch.device:
    """The training device: "auto" takes CUDA (this process's local GPU) when present.

    Args:
        name: "auto", "cpu", "cuda" or "cuda:N"
        local_rank: rank on this machine (the GPU index for "auto" and "cuda")
    """
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError(f"device {name!r} requested but CUDA is not available")
        if device.index is None:
            device = torch.device("cuda", local_rank % torch.cuda.device_count())
        torch.cuda.set_device(device)
    return device


def init_distributed(device_name: str) -> DistInfo:
    """Join the torchrun process group when the environment says so (gloo on CPU, nccl on CUDA).

    Args:
        device_name: the configured device (decides the backend)

    Returns:
        The :class:`DistInfo`; one process when not launched by torchrun.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    if dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), local, False)
    uses_cuda = device_name.startswith("cuda") or (device_name == "auto" and torch.cuda.is_available())
    dist.init_process_group(backend="nccl" if uses_cuda else "gloo", rank=rank, world_size=world)
    return DistInfo(rank, world, local, True)


def shutdown_distributed(info: DistInfo) -> None:
    """End the process group if :func:`init_distributed` started it."""
    if info.initialized and dist.is_initialized():
        dist.destroy_process_group()


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """bf16 or None (full precision) for a precision setting on a device."""
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.bfloat16
    return None


class MetricsLog:
    """Appends metric records to ``metrics.jsonl`` and, when available, TensorBoard.

    Args:
        run_dir: the run folder
        resume_step: when resuming, records after this step (from the interrupted run) are dropped
        tensorboard: try TensorBoard
        enabled: False on non-zero ranks (records nothing)
    """

    def __init__(self, run_dir: str | os.PathLike[str], resume_step: int | None = None, tensorboard: bool = True,
                 enabled: bool = True) -> None:
        self.path = Path(run_dir) / "metrics.jsonl"
        self.enabled = enabled
        self.writer = None
        self.notes: list[str] = []
        if not enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resume_step is None:
            self.path.write_text("")
        elif self.path.is_file():
            kept = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("step", 0) <= resume_step]
            self.path.write_text("".join(line + "\n" for line in kept))
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                self.notes.append("TensorBoard is not installed: skipping it (metrics.jsonl has everything)")
            else:
                self.writer = SummaryWriter(str(Path(run_dir) / "tensorboard"))

    def write(self, record: dict[str, Any]) -> None:
        """Append one record (must hold ``step``)."""
        if not self.enabled:
            return
        with self.path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
        if self.writer is not None:
            for key, value in record.items():
                if key != "step" and isinstance(value, (int, float)):
                    self.writer.add_scalar(f"train/{key}", value, record["step"])

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def read_metrics(run_dir: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The records of a run's ``metrics.jsonl``, in order."""
    path = Path(run_dir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def prefetch_wanted(setting: bool | None) -> bool:
    """Whether to draw batches ahead: ``setting``, or where None, whether torch's threads leave a core free."""
    if setting is not None:
        return setting
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return torch.get_num_threads() < cores


class BatchPrefetch(Generic[T]):
    """Draws the batch of the next index in one background thread while the current step computes.

    Procedural scenes are ray-cast on the CPU: a batch of ``structsplat-lite``'s recipe (2 sources +
    4 targets at 112×196) takes 0.38 s to draw against a 2.9 s step at one thread, so drawn in line it
    adds 13 % to every step, while the second core of a 2-core machine waits. A batch is a function of
    its index alone (:meth:`structsplat.train.training_data.TrainingData.batch`), so drawing it ahead changes
    when it is drawn, nothing else; at most one draw runs at a time. Written here rather than with
    torch's ``DataLoader``, whose workers are processes fed from a sampler: the loop's indices are its
    own (:func:`~structsplat.train.training_data.example_index`) and one thread is all this needs.

    Args:
        draw: the batch of an index
        enabled: False draws every batch in line, when it is asked for
    """

    def __init__(self, draw: Callable[[int], T], enabled: bool = True) -> None:
        self._draw = draw
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="structsplat-data") if enabled else None
        self._ahead: tuple[int, Future[T]] | None = None

    def get(self, index: int, next_index: int | None = None) -> T:
        """The batch of ``index`` (drawn ahead if it was the one announced), then start on ``next_index``."""
        ahead, self._ahead = self._ahead, None
        if ahead is not None and ahead[0] == index:
            item = ahead[1].result()
        else:
            if ahead is not None:
                ahead[1].result()  # a draw announced but not asked for: let it end before the next one
            item = self._draw(index)
        if self._pool is not None and next_index is not None:
            self._ahead = (next_index, self._pool.submit(self._draw, next_index))
        return item

    def close(self) -> None:
        """Wait for a draw under way and stop the thread."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._ahead = None
