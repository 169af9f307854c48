"""The evaluation's cases: which frames of which scene are the sources and which the targets.

:func:`cases_from_data` makes them from scene folders, an official annotation file or procedural scenes
(``synthetic:FIRST+COUNT``); :func:`hold_out_case` makes a hold-out case (``hold_every``), whose inputs'
SfM and view choice run here, before any model loads. How a case is evaluated is the doc of
:mod:`structsplat.train.evaluate`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from structsplat.cameras.prepare import MAX_SFM_FRAMES, cached_sfm
from structsplat.cameras.sfm import SfmError, SfmOptions, SfmResult
from structsplat.cameras.views import choose_overlapping
from structsplat.data.posefree import PoseFreeScene, read_pose_free
from structsplat.data.sampling import ViewSample, evaluation_views, hold_out_split, views_for_entry
from structsplat.data.scenes import Scene, read_eval_annotations, read_scene
from structsplat.data.synthetic import SPEC_PREFIX, SyntheticConfig, SyntheticScene, parse_synthetic_spec
from structsplat.inputs.frames import Frame
from structsplat.inputs.selection import sample_views

__all__ = ["SFM_OPTIONS", "EvalCase", "HoldOut", "SkippedCase", "UnscorableCase", "cases_from_data", "hold_out_case"]

#: SfM settings of ``cameras="sfm"`` and of hold-out cases: reconstruct's (one thread, so that runs repeat:
#: ``SfmOptions.threads``)
SFM_OPTIONS = SfmOptions()


class UnscorableCase(ValueError):
    """A case its data cannot score, although nothing was asked wrong: SfM placed too few of its inputs, or
    none of its targets registered against them. A run over many scenes skips it (``skipped``)."""


@dataclass
class SkippedCase:
    """A case left out of the figures, and why (one line).

    Args:
        name: the case's name (its scene)
        reason: what its data did not allow
    """

    name: str
    reason: str


@dataclass
class HoldOut:
    """The inputs' SfM of a hold-out case and the views chosen on it (see :mod:`~structsplat.train.evaluate`).

    Args:
        every: K: frames ``K // 2 + j·K`` are the targets
        inputs: the input frames, every frame that is not a target [I]
        sfm_frames: the input frames SfM saw (all inputs up to ``MAX_SFM_FRAMES``) [F]
        sfm: SfM over ``sfm_frames``, in their order
        positions: each model view's position in ``sfm_frames`` [S]
        reasons: why each view was chosen [S]
        seconds: time of the SfM stage (decode and SfM)
    """

    every: int
    inputs: tuple[int, ...]
    sfm_frames: tuple[int, ...]
    sfm: SfmResult
    positions: tuple[int, ...]
    reasons: list[str]
    seconds: float


@dataclass
class EvalCase:
    """One evaluation case.

    Args:
        name: case name (scene path, or scene and frames)
        scene: the scene (a :class:`~structsplat.data.posefree.PoseFreeScene` has no cameras: its
            camera errors are None and only the ``ours`` alignment runs)
        views: frame indices of sources and targets
        holdout: for a hold-out case (:func:`hold_out_case`), its inputs' SfM and view choice; None otherwise
    """

    name: str
    scene: Scene | SyntheticScene | PoseFreeScene
    views: ViewSample
    holdout: HoldOut | None = None


def cases_from_data(roots: Sequence[str | os.PathLike[str]], *, annotations: str | os.PathLike[str] | None = None,
                    gap: int = 10, num_targets: int = 4, num_sources: int = 2, allow_distortion: bool = True,
                    synthetic: SyntheticConfig | None = None, pose_free: bool = False, hold_every: int | None = None,
                    views: int = 2, skipped: list[SkippedCase] | None = None) -> list[EvalCase]:
    """Evaluation cases from an official annotation file, or one per scene with the official spacing.

    Without annotations the frames are :func:`~structsplat.data.sampling.evaluation_views`: sources at
    0, ``gap``, 2·``gap``, … and the targets spread evenly between the first and the last source,
    none on a source (with 2 sources: ``round(i·gap/(T+1))``, i = 1..T, the official spacing). With
    ``hold_every`` each scene gives one hold-out case (:func:`hold_out_case`; SfM runs here, before
    any model loads); ``gap``, ``num_targets`` and ``num_sources`` are then unused, and a root without
    cameras is read as a :class:`~structsplat.data.posefree.PoseFreeScene` whatever ``pose_free`` says.

    Args:
        roots: with ``annotations``: the dataset root (first entry); otherwise scene folders or
            ``synthetic:FIRST+COUNT`` seed ranges (one case per seed) [R]
        annotations: official evaluation JSON (``[{path, src, tar}]``)
        gap: without annotations: frames between consecutive sources (on scenes from disk clamped so
            that the last source is in the scene; a procedural scene must hold them)
        num_targets: without annotations: targets between the first and the last source (0 on
            ``synthetic:`` roots: 2 to 4 by seed)
        num_sources: without annotations: number of sources (at least 2)
        allow_distortion: ignore lens distortion in camera files
        synthetic: settings of procedural scenes (their size must be the model's)
        pose_free: take a root without cameras (a video, a folder of photos) as a
            :class:`~structsplat.data.posefree.PoseFreeScene` (rendering metrics only) instead of refusing it
        hold_every: K of the hold-out protocol (frames ``K // 2 + j·K`` are the targets), or None
        views: with ``hold_every``: the model's views, chosen among the registered inputs
        skipped: where given, a hold-out case its data cannot score (:class:`UnscorableCase`) is appended
            here instead of raising

    Returns:
        The cases, in file / root order.
    """
    if hold_every is not None:
        if annotations is not None:
            raise ValueError("hold-every takes its targets from the scenes: it cannot use annotations")
        cases = []
        for r in roots:
            if str(r).startswith(SPEC_PREFIX):
                raise ValueError(f"{r}: a procedural scene has no photos for SfM; hold-every needs photos or a video")
            try:
                scene = read_scene(r, allow_distortion=allow_distortion)
            except FileNotFoundError:
                if not Path(r).exists():
                    raise
                scene = read_pose_free(r)
            try:
                cases.append(hold_out_case(str(r), scene, hold_every, views))
            except UnscorableCase as exc:
                if skipped is None:
                    raise
                skipped.append(SkippedCase(str(r), str(exc)))
        return cases
    if num_sources < 2:
        raise ValueError(f"an evaluation case needs at least 2 sources, got {num_sources}")
    if annotations is not None:
        root = Path(roots[0]) if roots else Path(".")
        cases = []
        for entry in read_eval_annotations(annotations):
            scene = read_scene(entry.scene_dir(root), allow_distortion=allow_distortion)
            cases.append(EvalCase(entry.path, scene, views_for_entry(scene, entry)))
        return cases
    cases = []
    for r in roots:
        if str(r).startswith(SPEC_PREFIX):
            first, count = parse_synthetic_spec(str(r))
            for seed in range(first, first + count):
                scene = SyntheticScene(seed, synthetic or SyntheticConfig())
                t = num_targets if num_targets > 0 else 2 + seed % 3  # 0: 2 to 4 targets, by seed
                sample = evaluation_views(gap, t, num_sources)
                if sample.sources[-1] >= len(scene):
                    raise ValueError(f"{num_sources} sources {gap} frames apart need {sample.sources[-1] + 1} frames, "
                                     f"the procedural scene {scene.name!r} has {len(scene)}")
                cases.append(EvalCase(scene.name, scene, sample))
            continue
        try:
            scene = read_scene(r, allow_distortion=allow_distortion)
        except FileNotFoundError:
            if not pose_free or not Path(r).exists():
                raise
            scene = read_pose_free(r)
        g = min(gap, (len(scene) - 1) // (num_sources - 1))
        if g < 1:
            raise ValueError(f"{r}: {len(scene)} frames cannot hold {num_sources} sources")
        cases.append(EvalCase(str(r), scene, evaluation_views(g, num_targets, num_sources)))
    return cases


def _scene_frames(scene: Scene | PoseFreeScene) -> list[Frame]:
    """The scene's frames as ``gather_frames`` lists them (a scene on disk: one image file a frame)."""
    if isinstance(scene, PoseFreeScene):
        return list(scene.frames)
    return [Frame(source=Path(p), index=i, timestamp=None, name=n)
            for i, (p, n) in enumerate(zip(scene.frame_paths, scene.names, strict=True))]


def hold_out_case(name: str, scene: Scene | PoseFreeScene, every: int, views: int = 2, *,
                  max_frames: int = MAX_SFM_FRAMES, options: SfmOptions | None = None) -> EvalCase:
    """A hold-out case: the inputs' SfM and the model's views chosen on it (see :mod:`~structsplat.train.evaluate`).

    SfM sees the inputs as ``prepare_views`` gives ``reconstruct``'s frames to it (up to ``max_frames``,
    evenly chosen beyond, decoded at most ``options.max_side`` pixels on the longer side; results
    remembered in the process as there); the views are ``choose_overlapping`` on that SfM.

    Args:
        name: the case's name
        scene: a scene with cameras or a pose-free one
        every: K, at least 2: frames ``K // 2 + j·K`` are the targets
        views: the model's views (at most the registered inputs)
        max_frames: most input frames SfM sees
        options: SfM settings (default :data:`SFM_OPTIONS`: one thread, repeatable)

    Returns:
        The case: sources the chosen views in input order, targets every held-out frame.

    Raises:
        UnscorableCase: SfM failed on the inputs or placed fewer than ``views`` of them
        ValueError: ``every`` leaves no target, or too few inputs for ``views``
    """
    opts = options or SFM_OPTIONS
    inputs, targets = hold_out_split(len(scene), every)
    if not targets:
        raise ValueError(f"{name}: {len(scene)} frames hold no target at hold-every {every}")
    if len(inputs) < views:
        raise ValueError(f"{name}: {len(inputs)} input frames at hold-every {every} cannot give {views} views")
    frames = _scene_frames(scene)
    where = {(f.source, f.index): i for i, f in enumerate(frames)}
    seen = sample_views([frames[i] for i in inputs], min(max_frames, len(inputs)), "uniform")
    seen_idx = tuple(where[(f.source, f.index)] for f in seen)
    t0 = time.perf_counter()
    try:
        sfm = cached_sfm(seen, opts)
    except SfmError as exc:
        raise UnscorableCase(f"{name}: {exc}") from None
    registered = sum(sfm.registered)
    if registered < views:
        raise UnscorableCase(f"{name}: SfM registered {registered} of the {len(seen)} input frames, fewer than the "
                         f"{views} views asked; ask fewer views")
    picks = choose_overlapping(sfm, views)
    positions = tuple(p.index for p in picks)
    hold = HoldOut(every, inputs, seen_idx, sfm, positions, [p.reason for p in picks], time.perf_counter() - t0)
    return EvalCase(name, scene, ViewSample(tuple(seen_idx[p] for p in positions), targets), hold)
