"""Option checks that run before any input is decoded or any model is loaded.

Each check raises :class:`~structsplat_cli.errors.UsageError` with one line that names the option, the
value and what would be accepted (exit 2). They read no input and no weights.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

from structsplat_cli.errors import UsageError

#: ``structsplat.cameras.choice.MATCHED_NOTICE`` (not imported: cv2)
MATCHED_NOTICE = "--cameras matched is deprecated: the cameras come from structure from motion (auto)"


def choice(option: str, value: str, choices: tuple[str, ...]) -> str:
    """``value`` when it is one of ``choices``."""
    if value not in choices:
        raise UsageError(f"{option} must be one of {', '.join(choices)}, got {value!r}")
    return value


def at_least(option: str, value: int | None, low: int, what: str) -> None:
    """An integer option that must be >= ``low`` (None passes)."""
    if value is not None and value < low:
        raise UsageError(f"{option} {value}: give at least {low} {what}")


def positive_number(option: str, value: float | None) -> None:
    """A float option that must be finite and above zero (None passes)."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UsageError(f"{option} {value}: give a number above 0")


def in_range(option: str, value: float | None, low: float, high: float, *, low_open: bool = False) -> None:
    """A float option in [low, high] ((low, high] with ``low_open``); None passes."""
    if value is None:
        return
    ok = math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
    if not ok:
        bracket = "(" if low_open else "["
        raise UsageError(f"{option} {value}: give a number in {bracket}{low:g}, {high:g}]")


def size(value: str | None) -> tuple[int, int] | None:
    """``--size WIDTHxHEIGHT`` -> (width, height), both at least 2 pixels; None stays None."""
    if value is None:
        return None
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size {value!r}: give WIDTHxHEIGHT, e.g. 960x540") from None
    if w < 2 or h < 2:
        raise UsageError(f"--size {value!r}: width and height must be at least 2 pixels")
    return w, h


def _device_type(device: str) -> str | None:
    """"cuda" or "cpu" for a ``--device`` value ("auto": CUDA when present); None when malformed (the
    device check reports that)."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        return torch.device(device).type
    except RuntimeError:
        return None


def backend(value: str, device: str | None = None, option: str = "--backend",
            device_option: str = "--device") -> str:
    """``--backend``: a known name, usable on this machine unless ``auto``, and able to render where the
    Gaussians will be.

    Args:
        value: the backend name
        device: the ``--device`` the Gaussians are made on or moved to (None: not known here); gsplat
            renders CUDA tensors only, so a CPU device refuses it (``auto`` takes gsplat on CUDA and the
            cpu backend on the CPU by itself)
        option: the backend option's name in the message (``model.render_backend`` in a training config)
        device_option: the device option's name in the message
    """
    from structsplat.render.meta import BACKENDS
    from structsplat.render.probe import backend_status

    choice(option, value, BACKENDS)
    if value != "auto":
        status = {b.name: b for b in backend_status()}[value]
        if not status.usable:
            usable = [b.name for b in backend_status() if b.usable]
            raise UsageError(f"{option} {value}: not usable here ({status.detail}); "
                             f"use auto or {' or '.join(usable)}")
    if value == "gsplat" and device is not None and _device_type(device) == "cpu":
        raise UsageError(f"{option} gsplat: renders CUDA tensors only, and {device_option} {device} keeps the "
                         f"Gaussians on the CPU; use {device_option} cuda, or {option} auto or cpu")
    return value


def flythrough(trajectory: str, frames: int, fps: float, size_text: str | None, backend_name: str,
               device: str | None = None) -> tuple[int, int] | None:
    """The fly-through options of ``reconstruct`` and ``render`` (``device``: their ``--device``, see
    :func:`backend`); returns the parsed ``--size``."""
    from structsplat.geometry.trajectory import KINDS

    choice("--trajectory", trajectory, KINDS)
    at_least("--frames", frames, 1, "frame")
    positive_number("--fps", fps)
    parsed = size(size_text)
    backend(backend_name, device)
    return parsed


def _bound(option: str, value: str | None) -> tuple[str, float] | None:
    if value is None:
        return None
    text = value.strip().lower()
    try:
        bound = ("seconds", float(text[:-1])) if text.endswith("s") else ("frame", float(int(text)))
    except ValueError:
        raise UsageError(f"{option} {value!r}: give a frame number (30) or seconds (2.5s)") from None
    if not math.isfinite(bound[1]) or bound[1] < 0:
        raise UsageError(f"{option} {value!r}: must not be negative")
    return bound


def views(value: str | int) -> int | str:
    """``--views``: a whole number of at least 1, or "auto" -> the number, or "auto"."""
    if isinstance(value, int):
        at_least("--views", value, 1, "view")
        return value
    if value.strip().lower() == "auto":
        return "auto"
    try:
        n = int(value)
    except ValueError:
        raise UsageError(f"--views {value}: give a whole number of views or auto") from None
    at_least("--views", n, 1, "view")
    return n


def sampling(views_value: int | str, strategy: str, start: str | None = None, end: str | None = None,
             every: int = 1) -> None:
    """``--views``, ``--strategy``, ``--start``/``--end`` and ``--every``."""
    from structsplat.inputs.selection import STRATEGIES

    views(views_value)
    choice("--strategy", strategy, ("auto", *STRATEGIES))
    at_least("--every", every, 1, "(keep every K-th frame)")
    lo, hi = _bound("--start", start), _bound("--end", end)
    if lo is not None and hi is not None and lo[0] == hi[0] and lo[1] > hi[1]:
        raise UsageError(f"--start {start} is after --end {end}")


def prune(min_opacity: float, border: int, far_percentile: float | None, max_gaussians: int | None) -> None:
    """``--min-opacity``, ``--border``, ``--far-percentile``, ``--max-gaussians``."""
    in_range("--min-opacity", min_opacity, 0.0, 1.0)
    at_least("--border", border, 0, "pixels")
    in_range("--far-percentile", far_percentile, 0.0, 100.0, low_open=True)
    at_least("--max-gaussians", max_gaussians, 1, "Gaussian")


def device_and_dtype(device: str, dtype: str = "auto") -> None:
    """``--device`` and ``--dtype`` (CUDA must be present when asked for)."""
    from structsplat.errors import StructsplatError
    from structsplat.runtime.device import resolve_device, resolve_dtype

    try:
        resolve_dtype(dtype, resolve_device(device))
    except StructsplatError as exc:
        raise UsageError(str(exc)) from None
    except RuntimeError:  # torch.device() on a malformed string
        raise UsageError(f"--device {device!r}: use auto, cpu, cuda or cuda:N") from None


def cameras(value: str) -> str:
    """``--cameras``: auto, sfm, network (``structsplat.cameras.choice.CAMERA_CHOICES``, not imported: cv2)
    or an existing camera file or folder (read once the input is found). Returns the value to run with:
    ``matched``, deprecated for one release, prints one notice line on stderr and runs as ``auto``."""
    if value == "matched":
        print(MATCHED_NOTICE, file=sys.stderr)
        return "auto"
    if value in ("auto", "sfm", "network"):
        return value
    if not Path(value).exists():
        raise UsageError(f"--cameras {value}: not auto, sfm or network, and no such camera file or folder")
    return value


def rerun(value: str | None) -> None:
    """``--rerun``: save, spawn or connect[=ADDR] (None passes)."""
    if value is not None and not (value in ("save", "spawn", "connect")
                                  or (value.startswith("connect=") and value[len("connect="):].strip())):
        raise UsageError(f"--rerun {value!r}: use save, spawn or connect[=ADDR]")


def export(value: str) -> tuple[str, ...]:
    """``--export``: a comma list of Gaussian file formats (ply, spz) -> the formats."""
    from structsplat.outputs.exports import parse_export

    try:
        return parse_export(value)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def output_folder(out: Path, force: bool) -> None:
    """``--out``: refused when it exists (without ``force``) or cannot be made; creates nothing."""
    from structsplat.outputs.reconstruction import OutputExistsError

    if out.exists() and not force:
        raise OutputExistsError(f"{out}: output folder exists; pass --force to replace it or choose another --out")
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"{out}: exists and is not a folder")
    ancestor = out.absolute().parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise UsageError(f"{out}: cannot create the output folder ({ancestor} is not a folder)")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise UsageError(f"{out}: cannot create the output folder ({ancestor} is not writable)")


def refine(value: str, seconds: float | None) -> str | int:
    """``--refine``: auto, off or a step count (returned as an int); ``--refine-seconds`` above 0."""
    if seconds is not None and not (math.isfinite(seconds) and seconds > 0):
        raise UsageError(f"--refine-seconds {seconds}: give a number of seconds above 0")
    if value in ("auto", "off"):
        return value
    try:
        steps = int(value)
    except ValueError:
        raise UsageError(f"--refine {value}: give auto, off or a number of steps") from None
    if steps < 0:
        raise UsageError(f"--refine {value}: give auto, off or a number of steps (0 or more)")
    return steps
