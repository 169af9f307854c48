"""The paper's evaluation: Gaussians from the sources, aligned target cameras, metrics on targets.

This module runs the cases one by one (:func:`evaluate`). What it uses lives beside it: the cases
(:mod:`structsplat.train.eval_cases`: :func:`~structsplat.train.eval_cases.cases_from_data`,
:func:`~structsplat.train.eval_cases.hold_out_case`), the camera side (:mod:`structsplat.train.eval_cameras`:
SfM placement and target registration, test-time pose refinement, camera and depth errors) and the report
(:mod:`structsplat.train.eval_report`: :class:`~structsplat.train.eval_report.CaseResult`,
:class:`~structsplat.train.eval_report.EvalReport`, :func:`~structsplat.train.eval_report.write_report`).
Their public names are importable from here too.

Per case (a scene with source and target frames): the views are resized to the model size as the
official evaluation loader does (``resample="official"``, the default: ``load_and_preprocess_images`` of
the StructSplat code with ``crop: false``, its evaluation config, i.e. torch bilinear with
``align_corners=True, antialias=True`` straight to 294×518; ``"area"`` is our own preprocessing, that of
``structsplat reconstruct``; :func:`structsplat.data.sampling.load_scene_views`); the Gaussians come from the
sources alone; the target cameras come from one of three alignments;
the targets are rendered at the model size, and renders and ground truth are resized and
centre-cropped to 256×256 (:func:`structsplat.data.eval_crop.target_metrics`) for PSNR, SSIM and
LPIPS-VGG (when its files are given; otherwise reported as unavailable). Only targets count.
The ATE of the target cameras used for rendering against the ground truth is reported too
(:func:`structsplat.geometry.alignment.ate`, degrees and GT units) when a case has at least 3
targets; otherwise it is None. Its Sim(3) is fitted on **all** cameras of the case, the predicted
sources and the target cameras used for rendering against the true sources and targets, on their
centres and orientations (``fit_orientations=True``: the centres of a case, sources included, often
lie close to one line, which leaves a centre-only fit free to turn about it); the errors are those of
the targets under that alignment, the rotation error the geodesic angle between each aligned
predicted and true orientation.

Alignments (``align``):

- ``ours``: the two-stream alignment (:meth:`StructSplat.predict_target_cameras`): rotation delta
  and scale + offset fitted on the sources of the joint and the source-only runs;
- ``anysplat``: AnySplat's scale-only alignment: the joint run's target cameras with their
  translations multiplied by ``Σ|t_B,src| / Σ|t_A,src|`` (source translations of the source-only
  run B over those of the joint run A); rotations and offsets as the joint run has them;
- ``umeyama``: ground-truth target poses brought into the Gaussians' frame by a Sim(3) fitted
  with Umeyama on the centres of **all** cameras (sources of the source-only run, targets of the
  two-stream alignment) against ground truth; needs ground-truth cameras.

Beyond the paper's numbers, each case reports what a trained-from-scratch model is judged by
(``docs/training.md``; :mod:`structsplat.train.eval_cameras` computes them): the rotation error of each
aligned target camera against the ground truth (degrees, geodesic; both are in the first source's camera
frame, so no fit is needed), the error of the target camera centres after one scale fit, as a fraction of
the scene's depth, the depth AbsRel of the sources where ground-truth depth exists (synthetic scenes; the
prediction median-scaled to the truth per case, since the model is scale-free), and the PSNR/SSIM of the
trivial baseline that shows the nearest source image (by frame index) at each target.

Camera sources (``cameras``):

- ``network``: the paper's: the model's source cameras, the targets by ``align``;
- ``sfm``: COLMAP's SfM (:func:`structsplat.cameras.sfm.run_sfm`) on the **source photos alone**,
  decoded at their own size (``run_sfm`` shrinks them to ``SfmOptions.max_side``); the model runs on the
  sources as for ``network`` and :func:`structsplat.cameras.place.place_views` moves its Gaussians onto
  the SfM cameras, depths fitted to the SfM points (two sources take the two-view path, solved again
  with the network's focal length as the prior, as ``reconstruct`` does). Each target photo is then
  registered against that SfM alone (:func:`~structsplat.train.eval_cameras.register_targets`, which says
  how its camera is expressed in the placed scene), never against other targets, and nothing flows back:
  the Gaussians of a case are the same, bit for bit, whatever its targets are. A target that does not
  register keeps the camera ``align`` gives it, relative to the reference source.
  ``CaseResult.targets_registered`` counts the registered ones. Needs ``align="ours"`` and photos (scenes
  from disk or pose-free inputs, not procedural scenes);
- ``auto`` (the default): ``sfm`` for a case whose sources SfM registers, all of them, with
  ``align="ours"`` on photos; ``network`` otherwise (``CaseResult.cameras`` says which);
- ``matched``: a deprecated alias of ``auto`` (a DeprecationWarning; :mod:`structsplat.cameras.choice`).

Hold-out cases (``cases_from_data(hold_every=K)``, :func:`~structsplat.train.eval_cases.hold_out_case`): the
video-to-splat protocol of the 3DGS literature. Frames ``K // 2 + j·K`` of a scene are the targets, every
other frame an input (:func:`~structsplat.data.sampling.hold_out_split`). The case holds the inputs' SfM,
run as ``reconstruct`` runs it, and the model's views chosen on it by ``reconstruct``'s overlap rule, both
made before the model loads (:func:`~structsplat.train.eval_cases.hold_out_case` says how). The Gaussians
are placed on that SfM as ``reconstruct`` places them (:func:`~structsplat.cameras.place.place_views`), so
with ``resample="area"`` they are, bit for bit, those of ``prepare_views`` + the model on the inputs alone.
Each target is then registered against the inputs' SfM
(:func:`~structsplat.train.eval_cameras.register_targets`) and, where it registers, rendered and scored; a
target that does not register is skipped (``CaseResult.targets_registered`` counts the others,
``CaseResult.holdout["skipped"]`` names them). Targets reach neither the SfM, the view choice nor the
Gaussians, and the network never sees them (no two-stream alignment runs). The baseline is the better (by
PSNR) of the two input frames nearest in index to each target, whether or not the model saw them. Scenes
with ground-truth cameras get camera errors as the other cases, with the first view (the placed world) as
the reference; a scene without cameras (a photo folder, a video) gets rendering metrics only. Cameras are
``sfm`` for every hold-out case.

``refine`` adds test-time pose refinement of the target cameras
(:func:`~structsplat.train.eval_cameras.refine_target_poses`); ``scene_refine`` refines a hold-out case's
Gaussians on its inputs (:class:`SceneRefine`, :mod:`structsplat.refine`).
Everything is deterministic: the same checkpoint and data give the same numbers.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from structsplat.cameras.choice import undeprecated_cameras
from structsplat.cameras.place import PlacedScene, place_prediction
from structsplat.cameras.sfm import SfmResult
from structsplat.data.eval_crop import EvalSummary, target_metrics
from structsplat.data.posefree import PoseFreeScene
from structsplat.data.sampling import load_scene_views, nearest_inputs, rebase_on_first
from structsplat.data.synthetic import SyntheticScene
from structsplat.geometry.alignment import ate
from structsplat.geometry.pose_encoding import pose_encoding_to_cameras
from structsplat.geometry.quaternions import matrix_to_quat, quat_angle
from structsplat.inputs.frames import load_frames, load_image
from structsplat.inputs.preprocess import preprocess_images
from structsplat.models.structsplat import StructSplat
from structsplat.refine.loop import RefineOptions
from structsplat.render.metrics import LPIPS
from structsplat.train.eval_cameras import (
    RefineConfig,
    RefineResult,
    SfmCameras,
    _sfm_cameras,
    _umeyama_targets,
    _with_fallback,
    camera_errors,
    depth_absrel,
    identity_rotation_error,
    place_sources,
    refine_target_poses,
    register_targets,
    rotation_6d_to_matrix,
)
from structsplat.train.eval_cases import (
    SFM_OPTIONS,
    EvalCase,
    HoldOut,
    SkippedCase,
    UnscorableCase,
    _scene_frames,
    cases_from_data,
    hold_out_case,
)
from structsplat.train.eval_report import CaseResult, EvalReport, _totals, report_json, write_report
from structsplat.train.step import render_views
from structsplat.types import Gaussians

__all__ = ["ALIGNMENTS", "CAMERA_SOURCES", "RESAMPLE_MODES", "SFM_OPTIONS", "CaseResult", "EvalCase", "EvalReport",
           "HoldOut", "RefineConfig", "RefineResult", "SfmCameras", "SkippedCase", "UnscorableCase", "camera_errors",
           "cases_from_data", "depth_absrel", "evaluate", "hold_out_case", "identity_rotation_error", "place_sources", "refine_target_poses",
           "register_targets", "report_json", "rotation_6d_to_matrix", "write_report"]

ALIGNMENTS = ("ours", "anysplat", "umeyama")
#: where the cameras come from (the module doc); "auto" is the default
CAMERA_SOURCES = ("network", "sfm", "auto")
#: how the frames are resized to the model size: the official loader's resize (default) or ours
RESAMPLE_MODES = ("official", "area")
#: cases with fewer targets report no ATE (None)
MIN_ATE_TARGETS = 3


def _photos(case: EvalCase) -> list[np.ndarray]:
    """The case's photos (sources then targets) decoded at their own size."""
    if isinstance(case.scene, PoseFreeScene):
        return load_frames([case.scene.frames[i] for i in case.views.indices])
    return [load_image(case.scene.frame_paths[i]) for i in case.views.indices]


def _hold_out_images(case: EvalCase, size: tuple[int, int], resample: str, rest: list[int],
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, bool]:
    """A hold-out case's views and ``rest`` frames at the model size, the transposition decided on the
    views alone; ground-truth cameras of views then ``rest`` in the first view's camera (None without).

    Returns:
        ``(views [S, 3, H, W], rest [R, 3, H, W], w2c [S + R, 3, 4] or None, transposed)``.
    """
    views = list(case.views.sources)
    scene = case.scene
    if isinstance(scene, PoseFreeScene):
        a = preprocess_images(load_frames([scene.frames[i] for i in views]), size)
        b = preprocess_images(load_frames([scene.frames[i] for i in rest]), size, transpose_portrait=a.transposed)
        images, others, gt, transposed, other_transposed = a.images, b.images, None, a.transposed, b.transposed
    else:
        va = load_scene_views(scene, views, size, rebase=False, resample=resample)
        vb = load_scene_views(scene, rest, size, rebase=False, resample=resample, transpose_portrait=va.transposed)
        gt = rebase_on_first(torch.cat([va.cameras.extrinsics, vb.cameras.extrinsics]).double()).float()
        images, others, transposed, other_transposed = va.images, vb.images, va.transposed, vb.transposed
    if other_transposed != transposed:
        raise ValueError(f"case {case.name!r}: the views are {'portrait' if transposed else 'landscape'} and the "
                         "targets mostly not; hold-every needs frames of one orientation")
    return images, others, gt, transposed


def _target_photos(case: EvalCase) -> list[np.ndarray]:
    """A case's target photos decoded at their own size (for registration)."""
    if isinstance(case.scene, PoseFreeScene):
        return load_frames([case.scene.frames[i] for i in case.views.targets])
    return [load_image(case.scene.frame_paths[i]) for i in case.views.targets]


def _evaluate_hold_out(model: StructSplat, case: EvalCase, hold: HoldOut, summary: EvalSummary, *,
                       lpips: LPIPS | None, render_backend: str, device: torch.device, resample: str,
                       refine: RefineConfig | None, scene_refine: SceneRefine | None = None) -> CaseResult:
    """One hold-out case (the module doc): the views placed on the inputs' SfM, the targets registered
    against it, the Gaussians refined on the inputs where asked, the registered targets rendered and scored."""
    n_src, targets, names = len(case.views.sources), list(case.views.targets), case.scene.names
    near = [nearest_inputs(t, hold.inputs) for t in targets]
    extra = sorted({i for pair in near for i in pair} - set(case.views.sources))
    views, rest, gt, transposed = _hold_out_images(case, model.image_size, resample, targets + extra)
    image_of = {f: views[j] for j, f in enumerate(case.views.sources)}
    image_of.update({f: rest[j] for j, f in enumerate(targets + extra)})
    seconds = {"sfm": round(hold.seconds, 3)}
    t0 = time.perf_counter()
    src = views[None].to(device)
    with torch.no_grad():
        pred = model(src)
    seconds["model"] = round(time.perf_counter() - t0, 3)
    ref = hold.positions[0]
    sfm, placed = place_prediction(pred, hold.sfm, list(hold.positions), transposed)
    t0 = time.perf_counter()
    ext, k, registered, inliers = register_targets(sfm, placed, _target_photos(case), model.image_size, transposed,
                                                   SFM_OPTIONS, reference=ref)
    seconds["register"] = round(time.perf_counter() - t0, 3)
    keep = [t for t, ok in enumerate(registered) if ok]
    if not keep:
        raise UnscorableCase(f"case {case.name!r}: none of its {len(targets)} targets registered against the "
                             "inputs' SfM")
    g = (placed.means.to(device), placed.quats.to(device), placed.scales.to(device), pred.opacities[0],
         pred.colors[0])
    ext, k = ext[keep].to(device), k[keep].to(device)
    tar = torch.stack([image_of[targets[t]] for t in keep]).to(device)
    refined = None
    if scene_refine is not None:
        g, refined = _refine_on_inputs(case, hold, sfm, placed, g, transposed, model.image_size, scene_refine)
        seconds["refine"] = refined["seconds"]
    refine_loss = None
    if refine is not None:
        r = refine_target_poses(*g, ext, k, tar, config=refine, lpips=lpips, backend=render_backend)
        ext, refine_loss = r.extrinsics, [r.losses[0], r.losses[-1]] if r.losses else None
    h, w = model.image_size
    t0 = time.perf_counter()
    with torch.no_grad():
        rgb, _ = render_views(*g, ext, k, h, w, render_backend)
        m = target_metrics(rgb, tar, lpips)
    seconds["render"] = round(time.perf_counter() - t0, 3)
    means = summary.add(case.name, m)
    base_psnr, base_ssim = [], []
    for t in keep:  # the better of the two nearest inputs, by PSNR
        shown = torch.stack([image_of[f] for f in near[t]])
        b = target_metrics(shown, image_of[targets[t]][None].expand_as(shown), None)
        best = int(b.psnr.argmax())
        base_psnr.append(float(b.psnr[best]))
        base_ssim.append(float(b.ssim[best]))
    rot_err = pos_err = ident = None
    geo: tuple[float | None, float | None] = (None, None)
    per_target = None
    if gt is not None:  # both in the first view's camera: the placed world, all views being registered
        gt_used = torch.cat([gt[:n_src], gt[n_src:][keep]]).double().cpu()
        used = torch.cat([placed.extrinsics, ext.cpu()]).double()
        if len(keep) >= MIN_ATE_TARGETS:
            errors = ate(used, gt_used, report=slice(n_src, None), fit_orientations=True)
            rot_err, pos_err = float(errors.rotation_deg), float(errors.position)
        geo = camera_errors(used, gt_used, n_src)
        ident = identity_rotation_error(gt_used, n_src)
        angles = quat_angle(matrix_to_quat(used[n_src:, :, :3]), matrix_to_quat(gt_used[n_src:, :, :3]))
        per_target = [round(float(a), 4) for a in torch.rad2deg(angles)]
    record = {"every": hold.every, "inputs": len(hold.inputs), "sfm_frames": len(hold.sfm_frames),
              "sfm_registered": int(sum(hold.sfm.registered)), "view_reasons": list(hold.reasons),
              "skipped": [names[targets[t]] for t, ok in enumerate(registered) if not ok],
              "inliers": [int(i) for i in inliers], "rot_err_deg": per_target, "seconds": seconds,
              "refine": refined}
    return CaseResult(case.name, [names[i] for i in case.views.sources], [names[i] for i in targets],
                      means["psnr"], means["ssim"], means["lpips"], rot_err, pos_err, refine_loss, geo[0], geo[1],
                      None, sum(base_psnr) / len(base_psnr), sum(base_ssim) / len(base_ssim), ident, None, "sfm",
                      len(keep), record)


@dataclass
class SceneRefine:
    """Refinement of a hold-out case's Gaussians on its inputs (:mod:`structsplat.refine`).

    Args:
        options: the optimisation's settings
        scale: refinement image size over the model size
        val: input frames held back from the fit to choose the state kept
        max_frames: the most input frames fitted
    """

    options: RefineOptions
    scale: float = 2.0
    val: int = 1
    max_frames: int | None = None


def _refine_on_inputs(case: EvalCase, hold: HoldOut, sfm: SfmResult, placed: PlacedScene, g: tuple, transposed: bool,
                      size: tuple[int, int], config: SceneRefine) -> tuple[tuple, dict]:
    """The placed Gaussians refined on the registered input frames of the case (never a target: SfM saw the
    inputs only); returns the Gaussians as ``g`` is laid out and the refinement's record."""
    from structsplat.refine import frames_from_sfm, refine_gaussians, split_frames

    frames = _scene_frames(case.scene)
    seen = [frames[i] for i in hold.sfm_frames]
    h, w = size
    rsize = (max(16, round(h * config.scale)), max(16, round(w * config.scale)))
    rf = frames_from_sfm(sfm, seen, hold.positions[0], placed.units_per_sfm, rsize, transposed=transposed,
                         view_positions=list(hold.positions), max_frames=config.max_frames)
    rf = split_frames(rf, config.val)
    dev = g[0].device
    start = Gaussians(g[0], g[1], g[2], g[3].float(), g[4].float())
    ref = rf.names.index(seen[hold.positions[0]].name)
    res = refine_gaussians(start.to(dev), rf, config.options, reference=ref)
    out = res.gaussians.to(dev)
    return (out.means, out.quats, out.scales, out.opacities, out.colors), res.record


@torch.no_grad()
def _target_cameras(model: StructSplat, src: torch.Tensor, tar: torch.Tensor, pred, order: list[int], align: str,
                    gt: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    h, w = src.shape[-2:]
    tc = model.predict_target_cameras(src, tar, frame_order=torch.tensor(order), source_pose_enc=pred.pose_enc)
    if align == "ours":
        return tc.extrinsics[0], tc.intrinsics[0]
    s = src.shape[1]
    if align == "anysplat":
        joint_ext, joint_k = pose_encoding_to_cameras(tc.joint_pose_enc, h, w)
        t_b, t_a = pred.pose_enc[0, :, :3], tc.joint_pose_enc[0, :s, :3]
        ratio = t_b.norm(dim=-1).sum() / t_a.norm(dim=-1).sum().clamp_min(1e-12)
        ext = joint_ext[0, s:].clone()
        ext[:, :, 3] *= ratio
        return ext, joint_k[0, s:]
    if gt is None:
        raise ValueError("align 'umeyama' needs ground-truth cameras of the case")
    return _umeyama_targets(pred.extrinsics[0], tc.extrinsics[0], gt, s), tc.intrinsics[0]


def evaluate(model: StructSplat, cases: Sequence[EvalCase], *, align: str = "ours", refine: RefineConfig | None = None,
             lpips: LPIPS | None = None, render_backend: str = "auto", device: str | torch.device = "cpu",
             progress=None, resample: str = "official", cameras: str = "auto",
             scene_refine: SceneRefine | None = None, skip_unscorable: bool = False) -> EvalReport:
    """Evaluate a model on cases with the paper's protocol (see the module doc).

    Args:
        model: the network (put in eval mode here)
        cases: the evaluation cases [K]
        align: "ours", "anysplat" or "umeyama"
        refine: test-time pose refinement settings, or None
        lpips: LPIPS-VGG for the metric (and the refinement's perceptual term), or None
        render_backend: rasterizer backend
        device: where the model runs
        progress: callable(case_index, case_result) called after each case
        resample: resize of the frames to the model size: "official" (the official evaluation loader's
            bilinear, align_corners, antialias) or "area" (our preprocessing); the 256×256 metric crop is
            the official ``rescale_and_crop`` either way
        cameras: "auto" (the default: "sfm" where SfM registers every source of a case of photos
            with ``align="ours"``, "network" otherwise), "sfm" (the module doc: the sources' SfM, the
            targets registered against it; needs ``align="ours"`` and photos; a case whose sources SfM
            cannot register is an error), "network" (the paper: the predicted cameras, targets by
            ``align``); "matched" is a deprecated alias of "auto" (a DeprecationWarning). With "sfm" the
            depth AbsRel is that of the depths the Gaussians are placed with
        scene_refine: refinement of the Gaussians on the input frames of hold-out cases
            (:mod:`structsplat.refine`; never on a target), or None
        skip_unscorable: a case its data cannot score (:class:`~.eval_cases.UnscorableCase`: no target
            registered) goes to the report's ``skipped`` instead of raising; ``progress`` gets None for it.
            Where no case is left to score, the run raises all the same

    Returns:
        The :class:`EvalReport`.
    """
    cameras, held = _checked_options(cases, align, resample, cameras)
    device = torch.device(device)
    model = model.eval().to(device)
    summary = EvalSummary()
    results: list[CaseResult] = []
    skipped: list[SkippedCase] = []
    for ci, case in enumerate(cases):
        if not case.views.targets:
            raise ValueError(f"case {case.name!r} has no target views")
        if case.holdout is not None:
            try:
                res = _evaluate_hold_out(model, case, case.holdout, summary, lpips=lpips,
                                         render_backend=render_backend, device=device, resample=resample,
                                         refine=refine, scene_refine=scene_refine)
            except UnscorableCase as exc:
                if not skip_unscorable:
                    raise
                skipped.append(SkippedCase(case.name, str(exc)))
                if progress is not None:
                    progress(ci, None)
                continue
        else:
            res = _evaluate_case(model, case, summary, align=align, cameras=cameras, refine=refine, lpips=lpips,
                                 render_backend=render_backend, device=device, resample=resample)
        results.append(res)
        if progress is not None:
            progress(ci, res)
    if not results:
        raise ValueError(f"no case could be scored ({'; '.join(c.reason for c in skipped)})")
    totals = _totals(summary, results, cameras)
    settings = {"align": align, "refine": None if refine is None else asdict(refine),
                "scene_refine": None if scene_refine is None else {"scale": scene_refine.scale, "val": scene_refine.val,
                                                                   "options": asdict(scene_refine.options)},
                "model_size": list(model.image_size), "eval_size": [256, 256], "resample": resample,
                "lpips": "vgg" if lpips is not None else "unavailable (no LPIPS weight files given)",
                "render_backend": render_backend, "cameras": "sfm" if held and len(held) == len(cases) else cameras}
    if held:  # one value, or the sorted values where the cases differ
        for key, values in (("hold_every", {c.holdout.every for c in held}), ("views", {len(c.views.sources) for c in held})):
            settings[key] = min(values) if len(values) == 1 else sorted(values)
    return EvalReport(results, totals, settings, skipped)


def _checked_options(cases: Sequence[EvalCase], align: str, resample: str,
                     cameras: str) -> tuple[str, list[EvalCase]]:
    """The options of :func:`evaluate` refused where they do not fit together or the cases; returns the camera
    source (its deprecated name replaced) and the hold-out cases."""
    if align not in ALIGNMENTS:
        raise ValueError(f"align must be one of {', '.join(ALIGNMENTS)}, got {align!r}")
    if resample not in RESAMPLE_MODES:
        raise ValueError(f"resample must be one of {', '.join(RESAMPLE_MODES)}, got {resample!r}")
    if not cases:
        raise ValueError("no evaluation cases")
    cameras = undeprecated_cameras(cameras)
    if cameras not in CAMERA_SOURCES:
        raise ValueError(f"cameras must be one of {', '.join(CAMERA_SOURCES)}, got {cameras!r}")
    if cameras == "sfm" and align != "ours":
        raise ValueError("cameras 'sfm' registers the target cameras itself: use align 'ours'")
    held = [c for c in cases if c.holdout is not None]
    if held and cameras not in ("sfm", "auto"):
        raise ValueError(f"hold-out cases register their targets with SfM: use cameras 'sfm', not {cameras!r}")
    if held and align != "ours":
        raise ValueError("hold-out cases register their targets with SfM: use align 'ours'")
    return cameras, held


def _case_images(model: StructSplat, case: EvalCase, photos, align: str, resample: str, device: torch.device):
    """The model-size images of a case's views [S, 3, H, W] on ``device``, with what the scene knows of them.

    Returns:
        (images, ground-truth extrinsics [S, 3, 4] or None, ground-truth depths or None, the sky's near
        mask or None (procedural scenes), whether the views were transposed)
    """
    gt_depth = gt = sky_near = None
    transposed = False
    if isinstance(case.scene, PoseFreeScene):
        if align != "ours":
            raise ValueError(f"case {case.name!r} has no ground-truth cameras: only align 'ours' can run")
        if photos is None:
            images = case.scene.images(case.views.indices, model.image_size).to(device)
        else:  # what PoseFreeScene.images gives, from the photos already decoded
            pre = preprocess_images(photos, model.image_size)
            images, transposed = pre.images.to(device), pre.transposed
    else:
        if isinstance(case.scene, SyntheticScene):
            views, gt_depth, sky_near = case.scene.views(case.views, model.image_size, with_sky=True)
        else:
            views = load_scene_views(case.scene, case.views, model.image_size, resample=resample)
            transposed = views.transposed
        images = views.images.to(device)
        gt = views.cameras.extrinsics.to(device)
    return images, gt, gt_depth, sky_near, transposed


def _evaluate_case(model: StructSplat, case: EvalCase, summary: EvalSummary, *, align: str, cameras: str,
                   refine: RefineConfig | None, lpips: LPIPS | None, render_backend: str, device: torch.device,
                   resample: str) -> CaseResult:
    """One case that is not a hold-out: the sources through the model, the targets' cameras by ``align`` (or
    registered with SfM), optionally refined, the targets rendered and measured (added to ``summary``)."""
    n_src = len(case.views.sources)
    synthetic = isinstance(case.scene, SyntheticScene)
    if cameras == "sfm" and synthetic:
        raise ValueError(f"case {case.name!r}: a procedural scene has no photos for SfM; use cameras 'network'")
    use_sfm = cameras == "sfm" or (cameras == "auto" and align == "ours" and not synthetic)
    photos = _photos(case) if use_sfm else None
    images, gt, gt_depth, sky_near, transposed = _case_images(model, case, photos, align, resample, device)
    src, tar = images[None, :n_src], images[None, n_src:]
    with torch.no_grad():
        pred = model(src)
    ext, k = _target_cameras(model, src, tar, pred, case.views.frame_order, align, gt)
    g = (pred.means[0], pred.quats[0], pred.scales[0], pred.opacities[0], pred.colors[0])
    src_ext, src_depth = pred.extrinsics[0], pred.depth[0]
    on_sfm = None
    if photos is not None:
        on_sfm = _sfm_cameras(case, pred, photos, model.image_size, transposed, strict=cameras == "sfm")
    if on_sfm is not None:
        placed = on_sfm.placed
        g = (placed.means.to(device), placed.quats.to(device), placed.scales.to(device), pred.opacities[0],
             pred.colors[0])
        src_ext, src_depth = placed.extrinsics.to(device), placed.depth.to(device)
        ext, k = _with_fallback(on_sfm, pred, ext, k)
    refine_loss = None
    if refine is not None:
        r = refine_target_poses(*g, ext, k, tar[0], config=refine, lpips=lpips, backend=render_backend)
        ext, refine_loss = r.extrinsics, [r.losses[0], r.losses[-1]] if r.losses else None
    h, w = model.image_size
    with torch.no_grad():
        rgb, _ = render_views(*g, ext, k, h, w, render_backend)
        m = target_metrics(rgb, tar[0], lpips)
    means = summary.add(case.name, m)
    rot_err = pos_err = None
    used = torch.cat([src_ext, ext]).double()
    if on_sfm is not None and on_sfm.reference != 0:  # the camera errors' world: the first source's camera, as gt's
        used = rebase_on_first(used.cpu()).to(used.device)
    if gt is not None and len(case.views.targets) >= MIN_ATE_TARGETS:
        # fitted on all cameras (centres and orientations), reported on the targets
        errors = ate(used, gt.double(), report=slice(n_src, None), fit_orientations=True)
        rot_err, pos_err = float(errors.rotation_deg), float(errors.position)
    names = case.scene.names
    nearest = [min(range(n_src), key=lambda j, f=f: abs(case.views.sources[j] - f)) for f in case.views.targets]
    base = target_metrics(src[0, nearest], tar[0], None).means()
    absrel = absrel_all = None
    if gt_depth is not None:
        absrel_all = depth_absrel(src_depth.float().cpu(), gt_depth[:n_src])
        absrel = depth_absrel(src_depth.float().cpu(), gt_depth[:n_src], sky_near[:n_src] == 0)
    size = None if gt_depth is None else float(gt_depth[:n_src].median())
    geo = (None, None) if gt is None else camera_errors(used, gt, n_src, size)
    used_cameras = "sfm" if on_sfm is not None else "network"
    return CaseResult(case.name, [names[i] for i in case.views.sources], [names[i] for i in case.views.targets],
                      means["psnr"], means["ssim"], means["lpips"], rot_err, pos_err, refine_loss,
                      geo[0], geo[1], absrel, base["psnr"], base["ssim"],
                      None if gt is None else identity_rotation_error(gt, n_src), absrel_all, used_cameras,
                      None if on_sfm is None else sum(on_sfm.registered))
