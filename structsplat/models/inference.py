"""One forward pass of the network on a device, in a precision, with a clear error when memory runs out.

:func:`run_model` moves the network, casts it (bf16 on the CPU) or runs it under autocast (elsewhere),
and returns the prediction in float32; :func:`head_view_by_view` says whether the Gaussian head decodes
one view at a time. An out-of-memory error becomes :class:`OutOfMemory`, whose one line names the
options that would fit.
"""

from __future__ import annotations

import torch

from structsplat.errors import StructsplatError
from structsplat.runtime.cpu import cpu_info

__all__ = ["OutOfMemory", "head_view_by_view", "run_model"]


class OutOfMemory(StructsplatError, MemoryError):
    """The forward pass ran out of memory; the message names what would fit."""


def _out_of_memory(views: int, device: torch.device, dtype: torch.dtype, low_memory: bool) -> OutOfMemory:
    """The one-line error naming the options that lower the memory, those not in use already."""
    options = [] if low_memory else ["--low-memory"]
    if views > 2:
        options.append(f"--views {max(2, views // 2)}")
    if dtype != torch.bfloat16 and (device.type != "cpu" or cpu_info().bf16_native):
        options.append("--dtype bf16")
    if device.type != "cpu":
        options.append("--device cpu")
    hint = ("try " + ", ".join(options[:-1]) + (" or " if len(options) > 1 else "") + options[-1]) if options \
        else "use a machine with more memory"
    return OutOfMemory(f"out of memory running {views} views on {device}: {hint}")


def head_view_by_view(device: torch.device, dtype: torch.dtype, low_memory: bool) -> bool:
    """Whether the Gaussian head decodes one view at a time: when asked, and always for bf16 on the CPU.

    float32 keeps all views in one chunk by default, as the official code does (its outputs then match
    the official fixture within tolerance; one view at a time changes oneDNN's rounding by about 1e-6).
    bfloat16 on the CPU rounds far more than that anyway, and there one view at a time holds half the
    full-resolution maps at 2 views (1.8 GB less anonymous memory at the official size, outputs within
    about 1e-7 of the all-views chunk) and made a fresh process's pass 3–5 s faster on the 2-core
    machine, where touching new memory is slow (docs/benchmarks.md); a second pass in the same process
    is about 1 s slower.

    Args:
        device: where the model runs
        dtype: float32 or bfloat16
        low_memory: the user asked for one view at a time
    """
    return low_memory or (device.type == "cpu" and dtype == torch.bfloat16)


def run_model(net, images: torch.Tensor, device: torch.device, dtype: torch.dtype, views: int,
              low_memory: bool = False):
    """One forward pass with the chosen device and precision, turning OOM into a clear error.

    Args:
        net: the StructSplat network
        images: model inputs [S, 3, H, W]
        device: where to run
        dtype: float32, or bfloat16: on the CPU ``net.to_inference(bfloat16)`` (aggregator, semantic
            encoder and Gaussian head cast to bfloat16 in place, the camera head in float32 as
            officially), elsewhere ``torch.autocast`` as in the official demo
        views: number of views (for the message)
        low_memory: one view at a time through the Gaussian head
    """
    net.to(device)
    cast = device.type == "cpu"
    if cast:
        net.to_inference(dtype)
    else:
        net.eval()
    try:
        with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16,
                                                    enabled=not cast and dtype == torch.bfloat16):
            pred = net(images[None].to(device), head_views_per_chunk=1 if low_memory else 8)
        return _settle(pred, device)
    except torch.OutOfMemoryError:
        raise _out_of_memory(views, device, dtype, low_memory) from None
    except RuntimeError as exc:
        if "out of memory" in str(exc).lower() or "can't allocate memory" in str(exc).lower():
            raise _out_of_memory(views, device, dtype, low_memory) from None
        raise


def _settle(pred, device: torch.device):
    """The prediction in float32 on the device it was made on; on CUDA, finished (so its time is the pass's)."""
    for name in ("means", "quats", "scales", "opacities", "colors", "extrinsics", "intrinsics", "pose_enc",
                 "depth", "depth_opacity"):
        setattr(pred, name, getattr(pred, name).detach().float())
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return pred
