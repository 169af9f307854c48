"""Which frames a training example or an evaluation case uses, and loading them at the model size.

Training views follow the official setup (``TrainDataSet`` in the StructSplat code, config
``dl3dv.yaml``): 2 sources a gap of 10 frames apart and 4 targets between them. The first source
is drawn uniformly from ``0 .. n − ((S_src − 1)·gap_max + 1)``; each next source is a gap further
(the gap drawn from ``[gap_min, gap_max]``, 10 both in the official config); the targets between
two sources sit at ``round(i·gap / (T + 1))``, i = 1..T (Python's ``round``, as upstream), i.e. at
offsets 2, 4, 6, 8 for the official numbers. The draws are made with ``random.Random`` in the
same order as upstream, so ``random.Random(k)`` picks exactly what upstream's ``random.seed(k)``
picks for the same scene length. Views are given to the model sources first, then targets;
``ViewSample.frame_order`` sorts them back into frame order (upstream's ``sorting_idx``).
Evaluation cases without annotations (:func:`evaluation_views`) put N sources ``gap`` frames apart
from the start and T targets spread evenly between the first and the last, none on a source; with
2 sources those are the training positions above. The hold-out protocol (:func:`hold_out_split`)
makes every K-th frame a target and every other frame an input.

:func:`load_scene_views` decodes the chosen frames and resizes them with
:func:`structsplat.inputs.preprocess.preprocess_images` (resize, never crop; a mostly-portrait set is
transposed to landscape), and returns the matching ground-truth cameras for the model images:

- intrinsics scaled from each frame's image size to the model size, per axis
  (``fx, cx`` by ``W / W₀``, ``fy, cy`` by ``H / H₀``): the inverse of
  ``Preprocessed.original_intrinsics``;
- for a transposed set, K's x and y swap (``fx ↔ fy``, ``cx ↔ cy``) and the cameras are given in
  the mirrored world ``X' = P·X`` (``P`` swaps x and y), where they are proper rotations:
  ``R' = P R P``, ``t' = P t``. This is the scene the model reconstructs from transposed images
  (see :mod:`structsplat.inputs.preprocess`); map points back with ``X = P·X'``;
- with ``rebase=True`` (default) the world is the first view's camera (the first source), as the
  model's predictions are (``docs/conventions.md``); scale stays the dataset's.

``resample="official"`` swaps the resize for the official loader's (torch bilinear with
``align_corners=True`` and antialiasing), to reproduce the paper's numbers; K then scales by
``(n − 1)/(n₀ − 1)`` (see :func:`load_scene_views`). The official loader decides the transposition per
image; here it is decided for the set in both modes, so that all views share one geometry.
"""

from __future__ import annotations

import random
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from structsplat.data.scenes import EvalEntry, Scene
from structsplat.inputs.frames import load_image
from structsplat.inputs.preprocess import MODEL_SIZE, Preprocessed, preprocess_images
from structsplat.types import Cameras

__all__ = [
    "OFFICIAL_GAP",
    "OFFICIAL_NUM_SOURCES",
    "OFFICIAL_NUM_TARGETS",
    "ViewSample",
    "Views",
    "evaluation_views",
    "hold_out_split",
    "load_scene_views",
    "load_views",
    "nearest_inputs",
    "rebase_on_first",
    "sample_training_views",
    "spread_targets",
    "step_rng",
    "target_offsets",
    "transpose_cameras",
    "views_for_entry",
]

OFFICIAL_GAP = 10
OFFICIAL_NUM_SOURCES = 2
OFFICIAL_NUM_TARGETS = 4
_SWAP_XY = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


@dataclass(frozen=True)
class ViewSample:
    """Frame indices of one example: sources (given to the model) and targets (rendered).

    Args:
        sources: frame indices of the sources, in model order [S_src]
        targets: frame indices of the targets [S_tar]
    """

    sources: tuple[int, ...]
    targets: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not self.sources:
            raise ValueError("a view sample needs at least one source")
        every = self.sources + self.targets
        if len(set(every)) != len(every):
            raise ValueError(f"frame indices repeat in sources {self.sources} / targets {self.targets}")
        if min(every) < 0:
            raise ValueError(f"negative frame index in {every}")

    @property
    def indices(self) -> list[int]:
        """Sources then targets: the order of the loaded views [S]."""
        return list(self.sources + self.targets)

    @property
    def roles(self) -> list[str]:
        """"source" or "target" per loaded view [S]."""
        return ["source"] * len(self.sources) + ["target"] * len(self.targets)

    @property
    def frame_order(self) -> list[int]:
        """Positions in ``indices`` sorted by frame index (upstream's ``sorting_idx``) [S]."""
        idx = self.indices
        return sorted(range(len(idx)), key=idx.__getitem__)


def target_offsets(gap: int, num_targets: int = OFFICIAL_NUM_TARGETS) -> tuple[int, ...]:
    """Offsets of the targets after a source, ``round(i·gap / (T + 1))`` for i = 1..T.

    Args:
        gap: frames between the two sources
        num_targets: targets between them (T)

    Returns:
        T distinct offsets strictly between 0 and ``gap``; needs ``gap > T``.
    """
    if num_targets < 0:
        raise ValueError(f"num_targets must be >= 0, got {num_targets}")
    if gap <= num_targets:
        raise ValueError(f"a gap of {gap} frames cannot hold {num_targets} distinct targets (needs gap > targets)")
    return tuple(round(i * gap / (num_targets + 1)) for i in range(1, num_targets + 1))


def spread_targets(sources: Sequence[int], num_targets: int) -> tuple[int, ...]:
    """Target frames spread evenly between the first and the last source, none on a source.

    With ``a`` the first source and ``L`` the frames from it to the last, the targets sit at
    ``a + round(i·L / (T + 1))``, i = 1..T (Python's ``round``; for two sources
    :func:`target_offsets` after the first). A position that falls on a source moves to the
    nearest frame strictly between the first and the last source that is neither a source nor
    another target (the earlier of two equally near).

    Args:
        sources: source frame indices, in increasing order [S]
        num_targets: targets to place (T)

    Returns:
        T distinct frame indices in increasing order [T].
    """
    if num_targets < 0:
        raise ValueError(f"num_targets must be >= 0, got {num_targets}")
    if list(sources) != sorted(set(sources)):
        raise ValueError(f"sources must be distinct and increasing, got {tuple(sources)}")
    if num_targets == 0:
        return ()
    if len(sources) < 2:
        raise ValueError(f"{len(sources)} source cannot enclose targets; use at least 2")
    first, last = sources[0], sources[-1]
    taken = set(sources)
    free = last - first - 1 - (len(sources) - 2)
    if free < num_targets:
        raise ValueError(f"sources {', '.join(map(str, sources))} leave {free} free frames between the first and "
                         f"the last, fewer than the {num_targets} targets (a larger gap or fewer targets)")
    span = last - first
    wanted = [first + round(i * span / (num_targets + 1)) for i in range(1, num_targets + 1)]
    targets = {p for p in wanted if p not in taken}
    for p in wanted:
        if p not in taken:
            continue
        for d in range(1, span):
            near = [q for q in (p - d, p + d) if first < q < last and q not in taken and q not in targets]
            if near:
                targets.add(near[0])
                break
    return tuple(sorted(targets))


def evaluation_views(gap: int, num_targets: int = OFFICIAL_NUM_TARGETS, num_sources: int = OFFICIAL_NUM_SOURCES,
                     start: int = 0) -> ViewSample:
    """An evaluation case's frames: sources ``gap`` frames apart, targets spread between them.

    The sources are at ``start + j·gap``, j = 0..N−1; the targets come from :func:`spread_targets`.
    With two sources the targets are ``start + target_offsets(gap, T)``.

    Args:
        gap: frames between consecutive sources
        num_targets: targets between the first and the last source (T)
        num_sources: number of sources (N >= 2)
        start: frame of the first source

    Returns:
        The :class:`ViewSample` (sources in increasing order, then the targets in increasing order).
    """
    if num_sources < 2:
        raise ValueError(f"an evaluation case needs at least 2 sources, got {num_sources}")
    if gap < 1:
        raise ValueError(f"gap must be >= 1, got {gap}")
    sources = tuple(start + j * gap for j in range(num_sources))
    return ViewSample(sources, spread_targets(sources, num_targets))


def hold_out_split(num_frames: int, every: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The video-to-splat split of the 3DGS literature: every K-th frame a target, every other an input.

    The targets are frames ``K // 2 + j·K`` (j = 0, 1, …), so they sit mid-way between inputs.

    Args:
        num_frames: frames in the scene (indices 0..num_frames−1, in time order)
        every: K, at least 2

    Returns:
        ``(inputs, targets)``: frame indices in increasing order [I], [T].
    """
    if every < 2:
        raise ValueError(f"hold-every must be at least 2, got {every}")
    targets = tuple(range(every // 2, num_frames, every))
    held = set(targets)
    return tuple(i for i in range(num_frames) if i not in held), targets


def nearest_inputs(target: int, inputs: Sequence[int], count: int = 2) -> tuple[int, ...]:
    """The ``count`` input frames nearest in index to ``target`` (the earlier of two equally near first).

    Args:
        target: the target's frame index
        inputs: input frame indices [I]
        count: how many

    Returns:
        Frame indices, nearest first [min(count, I)].
    """
    return tuple(sorted(inputs, key=lambda i: (abs(i - target), i))[:count])


def step_rng(seed: int, index: int) -> random.Random:
    """An independent, reproducible generator for example ``index`` of a run seeded with ``seed``.

    Args:
        seed: the run's seed
        index: the example's index (e.g. global step × batch size + position)
    """
    return random.Random(f"structsplat:{seed}:{index}")


def sample_training_views(num_frames: int, *, gap: int | tuple[int, int] = OFFICIAL_GAP,
                          num_targets: int = OFFICIAL_NUM_TARGETS, num_sources: int = OFFICIAL_NUM_SOURCES,
                          rng: random.Random | int | None = None) -> ViewSample:
    """Draw sources ``gap`` frames apart and targets between each pair, as the official training.

    Args:
        num_frames: frames in the scene (indices 0..num_frames−1, in time order)
        gap: frames between consecutive sources, or an inclusive range (gap_min, gap_max)
        num_targets: targets between each pair of consecutive sources
        num_sources: number of sources (>= 2 when there are targets)
        rng: a ``random.Random``, a seed, or None (fresh entropy)

    Returns:
        The :class:`ViewSample` (sources in increasing order, then the targets).
    """
    lo, hi = (gap, gap) if isinstance(gap, int) else (int(gap[0]), int(gap[1]))
    if not 1 <= lo <= hi:
        raise ValueError(f"gap range must satisfy 1 <= min <= max, got {gap}")
    if num_sources < 1 or (num_targets > 0 and num_sources < 2):
        raise ValueError(f"{num_sources} sources cannot enclose targets; use at least 2")
    target_offsets(lo, num_targets)  # validates that the smallest gap holds the targets
    span = (num_sources - 1) * hi + 1
    if num_frames < span:
        raise ValueError(f"{num_sources} sources {hi} frames apart need {span} frames, the scene has {num_frames}")
    if not isinstance(rng, random.Random):
        rng = random.Random(rng)
    sources = [rng.randint(0, num_frames - span)]
    targets: list[int] = []
    for _ in range(num_sources - 1):
        d = rng.randint(lo, hi)
        targets.extend(sources[-1] + o for o in target_offsets(d, num_targets))
        sources.append(sources[-1] + d)
    return ViewSample(tuple(sources), tuple(targets))


def views_for_entry(scene: Scene, entry: EvalEntry) -> ViewSample:
    """The frame indices of an evaluation entry's sources and targets in a scene.

    Args:
        scene: the scene read from ``entry.scene_dir(root)``
        entry: the annotation entry
    """
    return ViewSample(tuple(scene.index_of(n) for n in entry.src), tuple(scene.index_of(n) for n in entry.tar))


@dataclass
class Views:
    """Loaded views at the model size with their ground-truth cameras.

    Args:
        images: RGB in [0, 1] at the model size, sources then targets [S, 3, H, W]
        cameras: ground-truth cameras of the model images (roles set; see the module doc) [S]
        indices: frame index of each view in the scene [S]
        preprocessed: the resize/transpose record (original sizes, ``transposed``)
        rebased: whether the world is the first view's camera
    """

    images: torch.Tensor
    cameras: Cameras
    indices: list[int]
    preprocessed: Preprocessed
    rebased: bool

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def transposed(self) -> bool:
        """Whether the views were transposed to landscape (cameras then in the mirrored world)."""
        return self.preprocessed.transposed


def _official_resize(images: list, size: tuple[int, int], transpose_portrait: bool) -> Preprocessed:
    """Upstream's ``load_and_preprocess_images`` resampling: torch bilinear, align_corners=True,
    antialias=True, to ``size``; the transposition is decided for the set as ``preprocess_images``."""
    sizes = [(int(im.shape[0]), int(im.shape[1])) for im in images]
    portrait = sum(h > w for h, w in sizes)
    transposed = transpose_portrait and portrait * 2 > len(images)
    out = []
    for im in images:
        t = torch.from_numpy(im).permute(2, 0, 1)[None].float()
        if transposed:
            t = t.transpose(-1, -2)
        out.append(F.interpolate(t, size=size, mode="bilinear", align_corners=True, antialias=True))
    return Preprocessed(images=torch.cat(out).contiguous(), original_sizes=sizes, transposed=transposed,
                        size=tuple(size), notes=["resampled as the official loader (bilinear, align_corners, "
                                                 "antialias); K scaled by (n - 1) / (n0 - 1)"])


def transpose_cameras(k: torch.Tensor, ext: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cameras of transposed images, in the mirrored world ``X' = P·X`` (``P`` swaps x and y).

    Args:
        k: intrinsics [S, 3, 3]
        ext: world-to-camera [S, 3, 4]

    Returns:
        (``P K P``: fx <-> fy and cx <-> cy, ``[P R P | P t]``: proper rotations again).
    """
    p = _SWAP_XY.to(k.dtype)
    return p @ k @ p, torch.cat([p @ ext[:, :, :3] @ p, p @ ext[:, :, 3:]], dim=2)


def rebase_on_first(ext: torch.Tensor) -> torch.Tensor:
    """World-to-camera matrices re-expressed with the first view's camera as the world [S, 3, 4]
    (that view's own is set to the exact identity)."""
    first = torch.eye(4, dtype=ext.dtype)
    first[:3] = ext[0]
    out = ext @ torch.linalg.inv(first)
    out[0, :, :3] = torch.eye(3, dtype=ext.dtype)
    out[0, :, 3] = 0.0
    return out


def load_scene_views(scene: Scene, views: ViewSample | Sequence[int], size: tuple[int, int] = MODEL_SIZE, *,
               rebase: bool = True, transpose_portrait: bool = True, resample: str = "area") -> Views:
    """Decode frames, resize them to the model size and give their ground-truth cameras there.

    ``resample="area"`` (default) is :func:`preprocess_images` (INTER_AREA down, bicubic up), the
    resize of ``structsplat reconstruct``; its pixels scale about the image corner, so K scales by
    ``n / n₀`` per axis. ``resample="official"`` is the official loader's torch call (bilinear,
    ``align_corners=True``, ``antialias=True``), for reproducing the paper's numbers; that
    kernel maps input edge coordinate x to ``x·(n − 1)/(n₀ − 1)`` (see
    :mod:`structsplat.data.eval_crop`), so K scales by ``(n − 1)/(n₀ − 1)`` instead, and
    ``Views.preprocessed.original_intrinsics`` (which assumes ``n / n₀``) does not apply.

    Args:
        scene: the scene
        views: a :class:`ViewSample` (roles from it) or frame indices (all sources) [S]
        size: model (height, width), multiples of 14
        rebase: express poses in the first view's camera frame
        transpose_portrait: transpose a mostly-portrait set to landscape (as ``preprocess_images``)
        resample: ``"area"`` (our preprocessing) or ``"official"`` (the official loader's resize)

    Returns:
        :class:`Views` with images [S, 3, size[0], size[1]] and cameras of that size.
    """
    if resample not in ("area", "official"):
        raise ValueError(f"resample must be 'area' or 'official', got {resample!r}")
    sample = views if isinstance(views, ViewSample) else ViewSample(tuple(int(i) for i in views))
    idx = sample.indices
    if max(idx) >= len(scene):
        raise IndexError(f"frame {max(idx)} is out of range: scene {scene.name!r} has {len(scene)} frames")
    images = []
    for i in idx:
        img = load_image(scene.frame_paths[i])
        if tuple(img.shape[:2]) != tuple(scene.image_sizes[i]):
            raise ValueError(f"{scene.frame_paths[i]}: decoded {img.shape[1]}×{img.shape[0]} but the scene "
                             f"says {scene.image_sizes[i][1]}×{scene.image_sizes[i][0]}")
        images.append(img)
    if resample == "area":
        pre = preprocess_images(images, size, transpose_portrait=transpose_portrait)
    else:
        if size[0] % 14 or size[1] % 14:
            raise ValueError(f"model size {size[0]}x{size[1]} must be multiples of 14")
        pre = _official_resize(images, size, transpose_portrait)
    h, w = pre.size
    k = scene.cameras.intrinsics[idx].double()
    ext = scene.cameras.extrinsics[idx].double()
    sizes = [tuple(s) for s in pre.original_sizes]
    if pre.transposed:
        k, ext = transpose_cameras(k, ext)
        sizes = [(w0, h0) for h0, w0 in sizes]
    for s, (h0, w0) in enumerate(sizes):
        if resample == "area":
            k[s, 0, :] *= w / w0
            k[s, 1, :] *= h / h0
        else:
            k[s, 0, :] *= (w - 1) / max(w0 - 1, 1)
            k[s, 1, :] *= (h - 1) / max(h0 - 1, 1)
    k[:, 2] = torch.tensor([0.0, 0.0, 1.0], dtype=k.dtype)
    if rebase:
        ext = rebase_on_first(ext)
    cameras = Cameras(extrinsics=ext.float(), intrinsics=k.float(), width=w, height=h,
                      names=[scene.cameras.names[i] for i in idx], roles=sample.roles)
    return Views(images=pre.images, cameras=cameras, indices=idx, preprocessed=pre, rebased=rebase)


def load_views(*args, **kwargs) -> Views:
    """Deprecated name of :func:`load_scene_views` (``structsplat.pipeline.load_views`` is the input's views);
    removed in the next release."""
    warnings.warn("structsplat.data.sampling.load_views is deprecated: use load_scene_views (removed in the next "
                  "release)", DeprecationWarning, stacklevel=2)
    return load_scene_views(*args, **kwargs)
