"""``reconstruct``: the one path from photos or a video to Gaussians, cameras and depths.

The CLI (``structsplat reconstruct`` and ``batch``) and the Python API (``structsplat.reconstruct``)
both call :func:`reconstruct` and :meth:`Reconstruction.save`. Steps: gather candidate frames,
sample views, decode, resize to the model size (portrait sets transposed), one forward pass
(:mod:`structsplat.models.inference`), place the prediction on its cameras, post-process (prune,
transpose back), refine. This module composes the stages; :class:`Reconstruction`, its ``save``
(every output written into a temporary folder that is renamed into place at the end, so a killed run
leaves no half-written output folder) and :func:`load_reconstruction` (such a folder read back, for
``structsplat refine``) are :mod:`structsplat.outputs.reconstruction`'s, imported here as part of
this module's public names.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from structsplat.cameras.choice import CAMERA_CHOICES, choose_cameras, undeprecated_cameras
from structsplat.cameras.place import place_prediction
from structsplat.cameras.prepare import SFM_CAMERAS, PreparedViews, prepare_views
from structsplat.errors import StructsplatError
from structsplat.inputs.frames import Frame
from structsplat.inputs.preprocess import preprocess_images
from structsplat.models.inference import head_view_by_view, run_model
from structsplat.models.postprocess import PruneOptions, prune_mask, transpose_scene
from structsplat.models.presets import AUTO_MODEL, LoadedModel, create_model
from structsplat.models.view_budget import auto_views
from structsplat.outputs.reconstruction import Reconstruction, load_reconstruction, save_reconstruction
from structsplat.refine.loop import RefineOptions, preload_optimizer
from structsplat.refine.scene import FrameSource, may_refine, refine_plan, refine_reconstruction
from structsplat.runtime.allocator import active as active_allocator
from structsplat.runtime.cpu import bf16_slow_note, cpu_info
from structsplat.runtime.device import dtype_choice, resolve_device
from structsplat.runtime.progress import Reporter
from structsplat.types import Cameras, Gaussians

__all__ = ["Reconstruction", "auto_view_limit", "load_reconstruction", "load_views", "reconstruct", "resolve_device",
           "save_reconstruction"]


def _as_loaded(model: str | os.PathLike | LoadedModel | None, weights, progress: bool) -> LoadedModel:
    if isinstance(model, LoadedModel):
        return model
    return create_model(model if model is not None else AUTO_MODEL, weights=weights, progress=progress)


def reconstruct(inputs: str | os.PathLike, *, views: int | str = 2, strategy: str = "auto",
                start: int | float | str | None = None, end: int | float | str | None = None, every: int = 1,
                model: str | os.PathLike | LoadedModel | None = None, weights=None, device: str = "auto",
                dtype: str = "auto", prune: PruneOptions | None = None, skip_bad: bool = False,
                low_memory: bool = False, cameras: str = "auto", max_views: int | None = None,
                refine: str | int = "auto", refine_seconds: float | None = None,
                refine_options: RefineOptions | None = None, reporter: Reporter | None = None,
                prepared: PreparedViews | tuple[list[Frame], list[np.ndarray]] | None = None,
                prepared_seconds: float | None = None) -> Reconstruction:
    """Reconstruct a Gaussian scene from uncalibrated images or a video.

    Args:
        inputs: a folder of images, a glob, a text file of paths, an image list, or a video
        views: number of views fed to the model (the paper uses 2), or "auto": as many as SfM registered,
            up to what the model and the machine take (:mod:`structsplat.models.view_budget`)
        strategy: view sampling: "auto" (by overlap among the frames SfM registered,
            :mod:`structsplat.cameras.views`; uniform where SfM does not run), "uniform", "sharp" or "spread"
        start: first frame or time considered ("2.5s" or 2.5 seconds, or an int frame number)
        end: last frame or time considered
        every: consider only every K-th frame
        model: preset name, checkpoint folder/file, hf:// id, or an already loaded model (reuse it
            in loops to load the weights once)
        weights: weights for a preset (see ``create_model``)
        device: "auto", "cpu" or "cuda[:N]"
        dtype: "auto", "fp32" or "bf16"
        prune: what to drop from the predicted Gaussians
        skip_bad: skip unreadable images instead of failing
        low_memory: decode one view at a time in the Gaussian head (about 3 GB less at the official size;
            outputs within about 1e-6 of the default, not bit-identical); bf16 on the CPU always does
            (see ``head_view_by_view``)
        cameras: "auto" (SfM where it registers, the network's cameras elsewhere), "sfm" (SfM or fail),
            or "network" (:mod:`structsplat.cameras.choice`); "matched" is a deprecated alias of "auto"
            (a DeprecationWarning)
        max_views: the most views ``views="auto"`` gives (None: :func:`auto_view_limit` of the model)
        refine: "auto" (the bundled lite model's output refined for a fixed number of steps where three or
            more frames have cameras; the others as they come, :func:`structsplat.refine.scene.refine_plan`),
            "off", or a step count: the Gaussians optimised on every registered frame
            (:mod:`structsplat.refine`)
        refine_seconds: time budget of the refinement (None: none)
        refine_options: the refinement's other settings (its ``steps`` and ``seconds`` come from the above)
        reporter: progress reporter
        prepared: the views from :func:`load_views` (decoded ahead, e.g. by ``batch``; a plain
            ``(frames, images)`` pair has no SfM)
        prepared_seconds: how long that decoding took, for the report

    Returns:
        The reconstruction; call ``.save(dir)`` to write the files.
    """
    reporter = reporter or Reporter()
    cameras = _camera_choice(cameras)
    timings: dict[str, float] = {}
    loaded = _load_model(model, weights, reporter, timings)
    if may_refine(refine, loaded.name, cameras, refine_seconds):
        preload_optimizer()  # its imports run beside decoding and SfM
    t0 = time.perf_counter()
    if prepared is None:
        limit = max_views if max_views is not None else auto_view_limit(loaded, device, dtype)
        prepared = _decode_views(inputs, cameras, reporter, views=views, strategy=strategy, start=start, end=end,
                                 every=every, skip_bad=skip_bad, max_views=limit)
    if not isinstance(prepared, PreparedViews):
        prepared = PreparedViews(*prepared)
    for line in prepared.notes:
        reporter.note(line)
    chosen, images = prepared
    timings["decode"] = prepared_seconds if prepared_seconds is not None else time.perf_counter() - t0

    net = loaded.model
    pre = preprocess_images(images, net.image_size)
    dev = resolve_device(device)
    dt, dtype_reason = dtype_choice(dtype, dev)
    if dev.type == "cpu" and dt == torch.bfloat16 and bf16_slow_note() is not None:
        reporter.note(bf16_slow_note())
    per_view = head_view_by_view(dev, dt, low_memory)
    pred = _infer(net, pre.images, dev, dt, len(chosen), per_view, reporter, timings)

    t3 = time.perf_counter()
    placed = _place(pred, prepared, pre, cameras, loaded, timings)
    prune = prune or PruneOptions()
    gaussians, cams, depths, views_t = _pruned_and_oriented(placed, pre, prune, net.config.head.gaussians_per_pixel)
    timings["place"] = time.perf_counter() - t3
    names = [f.name for f in chosen]
    settings = {"views": len(chosen), "views_asked": views, "strategy": strategy, "start": start, "end": end, "every": every,
                "device": str(dev), "dtype": str(dt).removeprefix("torch."),
                "dtype_reason": dtype_reason, "prune": prune.__dict__,
                "preprocess": pre.as_dict(), "gaussians_predicted": int(pred.means.shape[1]),
                "allocator": active_allocator(), "low_memory": low_memory,
                "head_views_per_chunk": 1 if per_view else 8,
                "cameras": placed.mode, "cameras_reason": placed.reason, "camera_solve": placed.solve,
                "camera_sources": dict(zip(names, placed.sources, strict=True)),
                "cpu": cpu_info().as_dict() if dev.type == "cpu" else None}
    rec = Reconstruction(gaussians=gaussians, cameras=cams, depths=depths, views=views_t, frames=chosen,
                         model=loaded.name, weights=dict(loaded.weights), transposed=pre.transposed,
                         settings=settings, timings=timings, weights_sha256=dict(loaded.sha256),
                         model_reason=loaded.reason, frame_source=placed.frame_source)
    return _refined(rec, refine, refine_seconds, refine_options, reporter)


def _camera_choice(cameras: str) -> str:
    """``cameras`` with its deprecated name replaced; refused unless a choice or an existing file or folder."""
    cameras = undeprecated_cameras(cameras)
    if cameras not in CAMERA_CHOICES and not Path(cameras).exists():
        raise StructsplatError(f"cameras must be one of {', '.join(CAMERA_CHOICES)} or a camera file or folder, "
                               f"got {cameras!r}")
    return cameras


def _load_model(model: str | os.PathLike | LoadedModel | None, weights, reporter: Reporter,
                timings: dict[str, float]) -> LoadedModel:
    """Stage 1: the model, loaded (or taken as given), with why ``auto`` chose it; ``timings["load_model"]``."""
    t1 = time.perf_counter()
    task = reporter.task("loading model", total=1)
    loaded = _as_loaded(model, weights, progress=True)
    reporter.done(task)
    if loaded.reason is not None and loaded.name != "structsplat-dl3dv":
        reporter.note(f"model auto: {loaded.reason}")
    timings["load_model"] = time.perf_counter() - t1
    return loaded


def _decode_views(inputs: str | os.PathLike, cameras: str, reporter: Reporter, **options) -> PreparedViews:
    """Stage 2: the input's views chosen and decoded, with SfM where ``cameras`` asks for it
    (:func:`structsplat.cameras.prepare.prepare_views`, which takes ``options``)."""
    stage = "structure from motion" if cameras in SFM_CAMERAS else "decoding views"
    task = reporter.task(stage, total=1)
    prepared = prepare_views(inputs, cameras=cameras, **options)
    reporter.done(task)
    return prepared


def _infer(net, images: torch.Tensor, dev: torch.device, dt: torch.dtype, views: int, per_view: bool,
           reporter: Reporter, timings: dict[str, float]):
    """Stage 3: the forward pass (:func:`run_model`) under a progress task; ``timings["inference"]``."""
    t2 = time.perf_counter()
    task = reporter.task(f"inference ({views} views, {dev.type}, {str(dt).removeprefix('torch.')})", total=1)
    pred = run_model(net, images, dev, dt, views, low_memory=per_view)
    reporter.done(task)
    timings["inference"] = time.perf_counter() - t2
    return pred


@dataclass
class _Placed:
    """The prediction in the world of its cameras: the network's, or the SfM (or given) ones it was placed on.

    Args:
        gaussians: world Gaussians, before pruning [N]
        cameras: one camera per view, in the model's orientation [S]
        depths: per-view depth maps [S, H, W]
        own_depth: each Gaussian's depth in its own view, for pruning [N]
        mode: "network", "sfm" or "known" (:func:`structsplat.cameras.choice.choose_cameras`)
        reason: why that mode
        sources: per view, where its camera came from [S]
        solve: the SfM summary and depth fits (None with the network's cameras)
        frame_source: the SfM for refinement (None with the network's cameras)
    """

    gaussians: Gaussians
    cameras: Cameras
    depths: torch.Tensor
    own_depth: torch.Tensor
    mode: str
    reason: str
    sources: list[str]
    solve: dict | None
    frame_source: FrameSource | None


def _place(pred, prepared: PreparedViews, pre, cameras: str, loaded: LoadedModel,
           timings: dict[str, float]) -> _Placed:
    """Stage 4: the cameras chosen (network, SfM or given) and the prediction placed on them; the cameras
    checked (:func:`_check_cameras`); ``timings["sfm"]`` where SfM ran."""
    chosen = prepared.frames
    s = len(chosen)
    h, w = pre.size
    g_per_pixel = loaded.model.config.head.gaussians_per_pixel
    gaussians = pred.gaussians(0).to(torch.float32)
    own_depth = _own_view_depths(pred, s, g_per_pixel, h, w)
    names = [f.name for f in chosen]
    camera_mode, camera_reason = choose_cameras(cameras, loaded.name, sfm=prepared.sfm is not None)
    extrinsics, intrinsics, depths, solve = pred.extrinsics[0].float(), pred.intrinsics[0].float(), pred.depth[0], None
    camera_sources = ["network"] * s
    source = None
    if camera_mode in ("sfm", "known"):
        sfm, placed = place_prediction(pred, prepared.sfm, prepared.positions, pre.transposed)
        source = FrameSource(sfm, list(prepared.sfm_frames), placed.reference, placed.units_per_sfm,
                             list(prepared.positions), given=camera_mode == "known")
        gaussians = replace(gaussians, means=placed.means.to(gaussians.means), quats=placed.quats.to(gaussians.quats),
                            scales=placed.scales.to(gaussians.scales))
        extrinsics, intrinsics, depths = placed.extrinsics, placed.intrinsics, placed.depth
        own_depth = _depths_in_own_view(gaussians.means, extrinsics.to(gaussians.means), s)
        camera_sources = ["given"] * s if camera_mode == "known" else placed.camera_sources
        solve = {"sfm": sfm.summary(), "depth_fits": placed.fits, "units_per_sfm_unit": placed.units_per_sfm,
                 "seconds": round(prepared.seconds, 3),
                 "distortion": _distortion_note(sfm, prepared.positions)}
        timings["sfm"] = prepared.seconds
    cams = Cameras(extrinsics.float(), intrinsics.float(), w, h, names, ["source"] * s)
    _check_cameras(cams, loaded.name)
    return _Placed(gaussians, cams, depths, own_depth, camera_mode, camera_reason, camera_sources, solve, source)


def _pruned_and_oriented(placed: _Placed, pre, prune: PruneOptions,
                         g_per_pixel: int) -> tuple[Gaussians, Cameras, torch.Tensor, torch.Tensor]:
    """Stage 5: the Gaussians pruned (:func:`structsplat.models.postprocess.prune_mask`), and a portrait set
    turned back to portrait (:func:`structsplat.models.postprocess.transpose_scene`).

    Returns:
        (gaussians, cameras, depths [S, H, W], views [S, 3, H, W]) in the output orientation.
    """
    gaussians, cameras = placed.gaussians, placed.cameras
    s, (h, w) = len(cameras), pre.size
    if not prune.is_noop():
        keep = prune_mask(gaussians.opacities, placed.own_depth, (s, g_per_pixel, h, w), prune)
        gaussians = gaussians.subset(keep)
    depths = placed.depths.float()
    views_t = pre.images
    if pre.transposed:
        gaussians, cameras = transpose_scene(gaussians, cameras)
        depths = depths.transpose(1, 2).contiguous()
        views_t = views_t.transpose(2, 3).contiguous()
    return gaussians, cameras, depths, views_t


def _refined(rec: Reconstruction, refine: str | int, seconds: float | None, options: RefineOptions | None,
             reporter: Reporter) -> Reconstruction:
    """The reconstruction refined as ``refine`` says (:func:`structsplat.refine.scene.refine_plan`); the plan's
    reason is in ``settings["refine_plan"]``."""
    src = rec.frame_source
    with_cameras = sum(src.sfm.registered) if src is not None else len(rec.cameras)
    plan = refine_plan(refine, rec.model, with_cameras, seconds)
    rec.settings["refine_plan"] = plan.reason
    if plan.steps is None:
        rec.settings["refine"] = None
        return rec
    if src is None:
        reporter.note("refine: no SfM frames; the views alone are fitted (nothing is held back to validate)")
    opts = replace(options or RefineOptions(), steps=plan.steps, seconds=plan.seconds)
    return refine_reconstruction(rec, options=opts, source=src, reporter=reporter)


def _check_cameras(cameras: Cameras, model_name: str) -> None:
    """Refuse predicted cameras that no reader (ours, nerfstudio, COLMAP) would accept.

    A focal length that is not positive and finite means a field of view of 180° or more: weights that
    do not belong to the model (or were never trained), not a scene.
    """
    k = cameras.intrinsics
    for i in range(len(cameras)):
        fx, fy = float(k[i, 0, 0]), float(k[i, 1, 1])
        if not (np.isfinite(fx) and np.isfinite(fy) and fx > 0 and fy > 0):
            raise StructsplatError(f"model {model_name}: predicted camera {cameras.names[i]!r} has focal lengths "
                                   f"fx={fx:.4g}, fy={fy:.4g} (a field of view of 180 degrees or more); "
                                   "are these the model's trained weights?")
        if not bool(torch.isfinite(cameras.extrinsics[i]).all()):
            raise StructsplatError(f"model {model_name}: predicted camera {cameras.names[i]!r} has a non-finite "
                                   "pose; are these the model's trained weights?")


def auto_view_limit(model: str | os.PathLike | LoadedModel | None, device: str = "auto", dtype: str = "auto") -> int:
    """The most views ``--views auto`` gives this model on this device (:func:`structsplat.models.view_budget.auto_views`).

    Args:
        model: a preset or checkpoint name ("auto" or None as ``--model auto``), or a loaded model
        device: "auto", "cpu" or "cuda[:N]"
        dtype: "auto", "fp32" or "bf16"
    """
    name = model.name if isinstance(model, LoadedModel) else str(model if model is not None else AUTO_MODEL)
    dev = resolve_device(device)
    return auto_views(name, str(dev), str(dtype_choice(dtype, dev)[0]).removeprefix("torch."))[0]


def load_views(inputs: str | os.PathLike, *, views: int | str = 2, strategy: str = "auto",
               start: int | float | str | None = None, end: int | float | str | None = None, every: int = 1,
               skip_bad: bool = False, cameras: str = "auto", max_views: int = 8) -> PreparedViews:
    """Gather candidate frames, run SfM where the cameras come from it, choose and decode the views
    (arguments as ``reconstruct``; :func:`structsplat.cameras.prepare.prepare_views`).

    Returns:
        The views (unpacks as ``frames, images``: RGB float32 [H, W, 3] in [0, 1]) and their SfM.
    """
    return prepare_views(inputs, views=views, strategy=strategy, start=start, end=end, every=every,
                         skip_bad=skip_bad, cameras=cameras, max_views=max_views)


def _depths_in_own_view(means: torch.Tensor, extrinsics: torch.Tensor, s: int) -> torch.Tensor:
    """Depth of every Gaussian in its own view's camera, flat official order (view-major) [N]."""
    view = torch.arange(means.shape[0], device=means.device) // (means.shape[0] // s)
    return torch.einsum("nj,nj->n", extrinsics[view, 2, :3], means) + extrinsics[view, 2, 3]


def _distortion_note(sfm, positions: list[int]) -> str | None:
    """What report.json says of the lens distortion SfM estimated for the views (None: none estimated)."""
    found = {k: v for i in positions for k, v in (sfm.distortion[i] or {}).items()}
    if not found:
        return None
    coeffs = ", ".join(f"{k}={v:.4g}" for k, v in found.items())
    return f"ignored: SfM estimated {coeffs}; the views are used as decoded, not undistorted"


def _own_view_depths(pred, s: int, g: int, h: int, w: int) -> torch.Tensor:
    """Depth of every Gaussian in its own view, in the flat official order [N]."""
    ext = pred.extrinsics[0].float()
    means = pred.means[0].float().view(s, g * h * w, 3)
    z = torch.einsum("sj,snj->sn", ext[:, 2, :3], means) + ext[:, 2, 3:4]
    return z.reshape(-1)
