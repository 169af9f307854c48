"""Training checkpoints: the model in our safetensors format plus the state to resume exactly.

A run folder holds ``checkpoints/step_NNNNNNN/`` folders, each with

- ``structsplat.json`` + ``model.safetensors``: :func:`structsplat.models.presets.save_checkpoint`
  (loadable by ``create_model(folder)`` and ``structsplat eval``, with the step in the JSON);
- ``training_state.pt``: optimizer state, schedule state, step and the config, written by rank 0;
- ``rng_rank{R}.pt``: each process's torch RNG state (and CUDA's where used);
- ``correspondence_head.safetensors``: the training-only head of the correspondence loss, when the
  run has one (:mod:`structsplat.train.correspondence`; never part of the exported model).

The ``.pt`` files hold only tensors, numbers, strings, lists and dicts, so they load with
``torch.load(weights_only=True)`` (no pickled code runs on resume). ``checkpoints/latest`` is a
text file naming the newest complete folder; it is replaced atomically after the folder is
complete, so a run killed while saving resumes from the previous checkpoint.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from structsplat.errors import CheckpointError
from structsplat.models.presets import save_checkpoint
from structsplat.models.structsplat import StructSplat
from structsplat.runtime.atomic import atomic_path

__all__ = ["ResumeState", "find_latest", "load_correspondence_head", "load_training_state", "prune_checkpoints",
           "save_correspondence_head", "save_training_checkpoint", "step_folder"]

STATE_FILE = "training_state.pt"
LATEST = "latest"
CORRESPONDENCE_HEAD = "correspondence_head.safetensors"


def step_folder(run_dir: str | os.PathLike[str], step: int) -> Path:
    """The checkpoint folder of a step: ``RUN/checkpoints/step_NNNNNNN``."""
    return Path(run_dir) / "checkpoints" / f"step_{step:07d}"


def _rng_state(device: torch.device) -> dict[str, Any]:
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _atomic_save(obj: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def save_training_checkpoint(run_dir: str | os.PathLike[str], step: int, model: StructSplat,
                             optimizer_state: dict[str, Any], schedule_state: dict[str, Any],
                             config: dict[str, Any], *, rank: int = 0, world_size: int = 1,
                             device: torch.device | None = None, preset: str | None = None,
                             barrier=None, save_extra=None) -> Path:
    """Write the checkpoint of ``step`` (every rank calls this; rank 0 writes the shared files).

    Args:
        run_dir: the run folder
        step: optimizer steps done
        model: the network (unwrapped)
        optimizer_state: the optimizer's state dict (rank 0's is written)
        schedule_state: the schedule's state (plain numbers)
        config: the run's configuration as a dict
        rank: this process's rank
        world_size: number of processes
        device: the training device (for the CUDA RNG)
        preset: preset name recorded in ``structsplat.json``
        barrier: callable that waits for every rank (None on one process)
        save_extra: callable(folder) every rank runs to save engine state (DeepSpeed), or None

    Returns:
        The checkpoint folder.
    """
    folder = step_folder(run_dir, step)
    if rank == 0:
        folder.mkdir(parents=True, exist_ok=True)
    if barrier is not None:
        barrier()
    _atomic_save(_rng_state(device or torch.device("cpu")), folder / f"rng_rank{rank}.pt")
    if save_extra is not None:
        save_extra(folder)
    if rank == 0:
        save_checkpoint(model, folder, preset=preset, extra={"training_step": step})
        _atomic_save({"step": step, "world_size": world_size, "optimizer": optimizer_state,
                      "schedule": dict(schedule_state), "config": config}, folder / STATE_FILE)
    if barrier is not None:
        barrier()
    if rank == 0:
        with atomic_path(folder.parent / LATEST) as tmp:
            Path(tmp).write_text(folder.name + "\n")
    if barrier is not None:
        barrier()
    return folder


def save_correspondence_head(head: torch.nn.Module, folder: str | os.PathLike[str]) -> Path:
    """Write the correspondence head's weights into a checkpoint folder (atomically)."""
    from safetensors.torch import save_file

    path = Path(folder) / CORRESPONDENCE_HEAD
    with atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous().cpu() for k, v in head.state_dict().items()}, str(tmp))
    return path


def load_correspondence_head(head: torch.nn.Module, folder: str | os.PathLike[str]) -> None:
    """Restore the correspondence head from a checkpoint folder.

    Raises:
        CheckpointError: the folder has no head (its run trained without ``loss.correspondence``: the
            optimizer state would not match) or the file does not fit the head.
    """
    from safetensors.torch import load_file

    path = Path(folder) / CORRESPONDENCE_HEAD
    if not path.is_file():
        raise CheckpointError(f"{folder}: no {CORRESPONDENCE_HEAD}; this run trained without loss.correspondence, "
                              "so it cannot be resumed with it (start a new run warm-started from its weights)")
    try:
        head.load_state_dict(load_file(str(path)))
    except (RuntimeError, OSError) as exc:
        raise CheckpointError(f"{path}: does not fit the correspondence head ({exc})") from None


def find_latest(run_dir: str | os.PathLike[str]) -> Path | None:
    """The newest complete checkpoint folder of a run, or None."""
    marker = Path(run_dir) / "checkpoints" / LATEST
    if not marker.is_file():
        return None
    folder = marker.parent / marker.read_text().strip()
    return folder if (folder / STATE_FILE).is_file() else None


@dataclass
class ResumeState:
    """What a checkpoint restores.

    Args:
        folder: the checkpoint folder
        step: optimizer steps done
        optimizer: the optimizer's state dict
        schedule: the schedule's state
        config: the configuration of the run that wrote it
        rng: this rank's RNG state, or None when the checkpoint has none for this rank
        world_size: processes of the run that wrote it
    """

    folder: Path
    step: int
    optimizer: dict[str, Any]
    schedule: dict[str, Any]
    config: dict[str, Any]
    rng: dict[str, Any] | None
    world_size: int


def load_training_state(folder: str | os.PathLike[str], rank: int = 0) -> ResumeState:
    """Read ``training_state.pt`` and this rank's RNG file with ``weights_only=True``.

    Args:
        folder: a checkpoint folder (``step_NNNNNNN``) or a run folder (its latest checkpoint)
        rank: this process's rank

    Returns:
        The :class:`ResumeState`; the model weights are in the same folder (``model.safetensors``).
    """
    folder = Path(folder)
    if not (folder / STATE_FILE).is_file():
        latest = find_latest(folder)
        if latest is None:
            raise CheckpointError(f"{folder}: no {STATE_FILE} here and no checkpoints/{LATEST} of a run")
        folder = latest
    try:
        state = torch.load(folder / STATE_FILE, map_location="cpu", weights_only=True)
        rng_file = folder / f"rng_rank{rank}.pt"
        rng = torch.load(rng_file, map_location="cpu", weights_only=True) if rng_file.is_file() else None
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad checkpoint
        raise CheckpointError(f"{folder}: cannot read the training state ({type(exc).__name__}: {exc})") from None
    for key in ("step", "optimizer", "schedule", "config"):
        if key not in state:
            raise CheckpointError(f"{folder / STATE_FILE}: lacks {key!r}")
    return ResumeState(folder, int(state["step"]), state["optimizer"], state["schedule"], state["config"], rng,
                       int(state.get("world_size", 1)))


def restore_rng(rng: dict[str, Any] | None, device: torch.device) -> None:
    """Set this process's RNG state from a checkpoint (no-op when None)."""
    if rng is None:
        return
    torch.set_rng_state(rng["torch"])
    if device.type == "cuda" and "cuda" in rng:
        torch.cuda.set_rng_state(rng["cuda"], device)


def prune_checkpoints(run_dir: str | os.PathLike[str], keep: int) -> list[Path]:
    """Delete all but the ``keep`` newest step folders (never the one ``latest`` names).

    Args:
        run_dir: the run folder
        keep: step folders to keep (0 keeps only the latest)

    Returns:
        The deleted folders.
    """
    root = Path(run_dir) / "checkpoints"
    latest = find_latest(run_dir)
    folders = sorted(p for p in root.glob("step_*") if p.is_dir())
    doomed = [p for p in folders[:max(len(folders) - max(keep, 1), 0)] if p != latest]
    for p in doomed:
        shutil.rmtree(p, ignore_errors=True)
    return doomed
