"""Test-time optimisation of a scene's Gaussians on the frames the input offers.

One loop for every backend (``cpu``, ``torch``, ``gsplat``; :func:`structsplat.render.rasterize`): each
step renders one fitting frame (a seeded permutation, cycled), takes the loss
``(1 − λ)·L1 + λ·(1 − SSIM)`` (λ = ``ssim_weight``, 0.2; SSIM with zero padding, 11×11 window, as 3DGS)
plus, where the frame sees SfM points, ``depth_weight`` times their mean relative depth error
``|ED − z| / z`` (ED the rendered expected depth, read at the point's pixel where the render is
opaque), and takes one Adam step over every Gaussian parameter (:class:`~.params.GaussianParams`) and,
where asked, each frame's pose delta (the reference view's pose stays fixed: it fixes the world).

Learning rates are 3DGS's (Kerbl et al. 2023) in our parameterisation: means 1.6e-4 times the scene
extent, decaying exponentially to a hundredth over the run; log-scales 5e-3; quaternions 1e-3;
opacity logits 5e-2; colours 2.5e-3 on the SH DC coefficient, i.e. ``C₀ · 2.5e-3`` on the linear colour
(``c = C₀·f_dc + ½``), the higher bands a twentieth of that. Poses: 1e-4 rad and 1e-4 extents a step.
The extent is 1.1 times the largest distance of a frame's centre from their mean, at least a tenth of
the median distance from the first frame to the Gaussians (two close frames would otherwise freeze them).

Started wider: the network sizes its pixel-aligned Gaussians for its own grid (σ below half a pixel, the
rasteriser's 0.3 px² dilation filling the rest), so seen larger than that grid they leave gaps (a screen
door in the viewer). Before the first step every axis of every Gaussian is raised to at least
``footprint`` pixels (σ) of the nearest frame in front of it (``docs/refine.md`` has what it measures): the
thinnest axis too, which for many of the network's Gaussians lies in the image plane (needles, seen as
stripes), while along the ray a pixel's footprint is a negligible thickness. The Gaussians as given stay the
state to beat. Where the frames carry SfM points that no model view observes
(``seed_points``), a Gaussian starts at each of them: the model's views may cover a small part of what
the frames show, and no gradient reaches a region that holds no Gaussian.

Kept bounded: every ``prune_every`` steps Gaussians whose opacity fell below ``prune_opacity`` go (with
their Adam moments), and at the end those no frame saw; ``densify`` clones and splits them
(:mod:`.grow`) under ``max_gaussians``. Held back: the validation frames
(:func:`structsplat.refine.frames.split_frames`) are rendered every ``val_every`` steps and the state
with their best PSNR is kept (the start counts: refinement never ends worse than it began on them).
Without validation frames the last state is kept.

Stops after ``steps`` or ``seconds``, whichever comes first; Ctrl-C (``KeyboardInterrupt``) stops it
too, and the state kept is returned as for a normal stop, with ``stopped = "interrupted"``.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field, replace

import torch

from structsplat.geometry.quaternions import quat_to_matrix
from structsplat.render import rasterize, resolve_backend
from structsplat.render.metrics import psnr
from structsplat.runtime.progress import Reporter
from structsplat.types import Gaussians

from .frames import RefineFrames
from .grow import DensifyStats, densify, prune, seed_gaussians
from .loss import photometric_loss
from .params import GaussianParams, apply_pose_delta, axis_angle_to_quat, view_colors

__all__ = ["RefineOptions", "RefineResult", "refine_gaussians", "render_frame"]

_C0 = 0.28209479177387814


@dataclass
class RefineOptions:
    """Settings of a refinement (the module doc).

    Args:
        steps: the most optimisation steps
        seconds: a time budget in seconds (None: none); the run stops at whichever limit comes first
        sh_degree: SH degree optimised (0: DC colour only)
        ssim_weight: λ of the loss
        depth_weight: weight of the depth term towards the SfM points (0: off)
        poses: optimise the frames' pose deltas
        val_every: steps between validation renders
        prune_every: steps between opacity prunings
        prune_opacity: opacity below which a Gaussian is pruned
        lr_scale: factor on every learning rate
        backend: rasteriser backend ("auto", "cpu", "torch", "gsplat")
        seed: seed of the frame order
        log_every: steps between entries of the loss curve
        densify: clone and split Gaussians during the run (:mod:`.grow`)
        densify_every: steps between densifications
        densify_until: the fraction of ``steps`` after which no densification runs (3DGS: half)
        grad_threshold: mean view-space positional gradient (NDC) from which a Gaussian grows
        dense_fraction: largest axis, as a fraction of the scene extent, up to which a growing Gaussian is
            cloned (split beyond)
        max_gaussians: the most Gaussians densification may reach (None: twice the starting count)
        seed_points: start Gaussians from the SfM points that no model view observes
            (``RefineFrames.seeds``; :func:`.grow.seed_gaussians`) besides the given ones, so that what the
            frames see and the views do not can be fitted (``docs/refine.md`` has what it measures)
        footprint: at the start, every axis of every Gaussian is made at least this many pixels
            (σ, at the frames' size) of the nearest frame that sees it in front, so that the pixel-aligned
            Gaussians of the model's grid overlap when seen larger than that grid (no screen door); 0: off
    """

    steps: int = 300
    seconds: float | None = None
    sh_degree: int = 0
    ssim_weight: float = 0.2
    depth_weight: float = 0.0
    poses: bool = True
    val_every: int = 25
    prune_every: int = 50
    prune_opacity: float = 0.005
    lr_scale: float = 1.0
    backend: str = "auto"
    seed: int = 0
    log_every: int = 10
    footprint: float = 1.0
    densify: bool = False
    densify_every: int = 50
    densify_until: float = 0.5
    grad_threshold: float = 2e-4
    dense_fraction: float = 0.01
    max_gaussians: int | None = None
    seed_points: bool = True

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError(f"steps must be at least 0, got {self.steps}")
        if self.seconds is not None and self.seconds < 0:
            raise ValueError(f"seconds must be at least 0, got {self.seconds}")
        if not 0 <= self.ssim_weight <= 1:
            raise ValueError(f"ssim_weight must be in [0, 1], got {self.ssim_weight}")
        for name in ("val_every", "prune_every", "log_every", "densify_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.max_gaussians is not None and self.max_gaussians < 1:
            raise ValueError(f"max_gaussians must be at least 1, got {self.max_gaussians}")


@dataclass
class RefineResult:
    """The refined Gaussians, the frames' refined cameras and what happened.

    Args:
        gaussians: the state kept [M]
        extrinsics: each frame's camera with its pose delta of the state kept [F, 3, 4]
        record: JSON-ready summary (steps, stop reason, time, PSNR before/after, loss curve)
    """

    gaussians: Gaussians
    extrinsics: torch.Tensor
    record: dict = field(default_factory=dict)


def _delta_matrix(delta: torch.Tensor) -> torch.Tensor:
    """exp(δ) as a 4×4 matrix (rotation vector, translation) [4, 4]."""
    m = torch.eye(4, dtype=delta.dtype)
    m[:3, :3] = quat_to_matrix(axis_angle_to_quat(delta[:3]))
    m[:3, 3] = delta[3:]
    return m


def render_frame(params: GaussianParams, w2c: torch.Tensor, k: torch.Tensor, size: tuple[int, int],
                 delta: torch.Tensor | None, backend: str, depth: bool = False,
                 background: torch.Tensor | None = None, visible: torch.Tensor | None = None,
                 ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Render the parameters into one frame.

    Args:
        params: the Gaussians
        w2c: world-to-camera [4, 4]
        k: intrinsics [3, 3]
        size: (height, width)
        delta: the frame's pose delta [6], or None
        backend: rasteriser backend
        depth: render the expected depth too
        background: colour behind the Gaussians [3]
        visible: where given, set True for every Gaussian the frame does not cull [N]

    Returns:
        (image [3, H, W], expected depth [H, W] or None, alpha [H, W])
    """
    means, quats, scales, opac = params.activated()
    if delta is not None:
        means, quats = apply_pose_delta(means, quats, w2c, delta)
    center = torch.linalg.inv(w2c)[:3, 3]
    colors = view_colors(params.colors, params.sh_rest, means, center)
    h, w = size
    out, alpha, meta = rasterize(means, quats, scales, opac, colors, w2c[None], k[None], w, h,
                                 mode="RGB+ED" if depth else "RGB", backend=backend, tile_meta=False,
                                 background=background)
    if visible is not None:
        visible |= (meta.radii[0] > 0).any(-1).to(visible.device)
    image = out[0, ..., :3].permute(2, 0, 1)
    return image, (out[0, ..., 3] if depth else None), alpha[0, ..., 0]


def _extent(frames: RefineFrames, means: torch.Tensor) -> float:
    centers = torch.linalg.inv(frames.w2c_4x4().double())[:, :3, 3]
    radius = float((centers - centers.mean(0)).norm(dim=1).max()) * 1.1
    sub = means[:: max(1, len(means) // 20000)].double()
    typical = float((sub - centers[0]).norm(dim=1).median()) if len(sub) else 1.0
    return max(radius, 0.1 * typical, 1e-6)


@torch.no_grad()
def _floor_scales(g: Gaussians, frames: RefineFrames, pixels: float) -> Gaussians:
    """Gaussians whose every axis is at least ``pixels`` pixels of their nearest frame (RefineOptions)."""
    if pixels <= 0:
        return g
    w2c = frames.w2c_4x4().to(g.means)
    focal = frames.intrinsics[:, :2, :2].diagonal(dim1=1, dim2=2).prod(-1).sqrt().to(g.means)
    best = torch.full((len(g),), float("inf"), dtype=g.means.dtype, device=g.means.device)
    for i in range(len(frames)):
        z = g.means @ w2c[i, 2, :3] + w2c[i, 2, 3]
        best = torch.where(z > 0, torch.minimum(best, z / focal[i]), best)
    floor = torch.where(torch.isfinite(best), pixels * best, torch.zeros_like(best))
    return Gaussians(g.means, g.quats, torch.maximum(g.scales, floor[:, None]), g.opacities, g.colors, g.sh_rest)


def preload_optimizer() -> threading.Thread:
    """Start importing, in a background thread, what the optimiser's first use imports; returns the thread.

    ``torch.optim`` imports ``torch._dynamo`` the first time an optimiser is built (its methods are wrapped
    to keep dynamo out), more than a second on 2 cores. ``reconstruct`` starts this before it decodes the
    frames and runs SfM, whose C++ leaves the interpreter free, so that the import is done when the
    refinement builds its optimiser (figures in docs/benchmarks.md, "Refinement"). A failure here is left
    for that first use to meet and report.
    """

    def run() -> None:
        try:
            import torch._dynamo  # noqa: F401
        except BaseException:  # the optimiser's own import raises it again, where it is reported
            pass

    thread = threading.Thread(target=run, name="structsplat-preload-optimizer", daemon=True)
    thread.start()
    return thread


def _optimizer(params: GaussianParams, extent: float, opts: RefineOptions, deltas: torch.Tensor | None):
    s = opts.lr_scale
    groups = [
        {"params": [params.means], "lr": 1.6e-4 * extent * s, "name": "means"},
        {"params": [params.log_scales], "lr": 5e-3 * s, "name": "log_scales"},
        {"params": [params.quats], "lr": 1e-3 * s, "name": "quats"},
        {"params": [params.logit_opacities], "lr": 5e-2 * s, "name": "logit_opacities"},
        {"params": [params.colors], "lr": _C0 * 2.5e-3 * s, "name": "colors"},
    ]
    if params.sh_rest is not None:
        groups.append({"params": [params.sh_rest], "lr": _C0 * 2.5e-3 / 20 * s, "name": "sh_rest"})
    if deltas is not None:
        groups.append({"params": [deltas], "lr": 1e-4 * s, "name": "poses"})
    return torch.optim.Adam(groups, eps=1e-15, fused=True)


@torch.no_grad()
def _psnr_of(params: GaussianParams, frames: RefineFrames, idx: list[int], deltas, backend: str,
             background, visible: torch.Tensor | None = None) -> float | None:
    if not idx:
        return None
    values = []
    dev = params.means.device
    w2c = frames.w2c_4x4().to(dev)
    for i in idx:
        d = None if deltas is None else deltas[i]
        image, _, _ = render_frame(params, w2c[i], frames.intrinsics[i].to(dev), frames.size, d, backend,
                                   background=background, visible=visible)
        values.append(float(psnr(image.clamp(0, 1)[None], frames.images[i][None].to(dev))[0]))
    return round(sum(values) / len(values), 4)


def _depth_term(ed: torch.Tensor, alpha: torch.Tensor, pts) -> torch.Tensor | None:
    uv, z = pts
    h, w = ed.shape
    col = uv[:, 0].floor().long().clamp(0, w - 1)
    row = uv[:, 1].floor().long().clamp(0, h - 1)
    sel = alpha[row, col] > 0.5
    if not bool(sel.any()):
        return None
    return ((ed[row, col][sel] - z[sel]).abs() / z[sel]).mean()


def _consistent(params: GaussianParams) -> bool:
    n = {p.shape[0] for p in params.parameters()}
    return len(n) == 1 and all(bool(torch.isfinite(p).all()) for p in params.parameters())


@dataclass
class _Run:
    """A refinement under way: what its steps read (the frames on the device, the settings) and the state they
    change (the parameters, the pose deltas, the optimiser, the frame order, the densification statistics).

    ``best`` is the state kept so far (the parameters' state, the pose deltas, the step it was taken at) and
    ``best_layout`` the layout of the Gaussians it was taken in; ``layout`` counts the changes of the
    Gaussians' count (the seeds, a densification, a pruning), so that a pruning carries ``best`` along only
    where it was taken on the Gaussians pruned.
    """

    opts: RefineOptions
    frames: RefineFrames
    reference: int | None
    dev: torch.device
    backend: str
    images: torch.Tensor  # the frames' images on the device [F, 3, H, W]
    w2c: torch.Tensor  # [F, 4, 4]
    ks: torch.Tensor  # [F, 3, 3]
    background: torch.Tensor  # [3]
    fit: list[int]
    val: list[int]
    params: GaussianParams
    deltas: torch.nn.Parameter | None
    opt: torch.optim.Optimizer
    lr0: float  # the means' learning rate at step 0
    gen: torch.Generator  # the frame order and densification's draws
    extent: float
    seeded: int
    layout: int
    cap: int  # the most Gaussians densification may reach
    grow_until: int  # the step after which no densification runs
    stats: DensifyStats | None
    best: tuple[dict[str, torch.Tensor], torch.Tensor | None, int] = field(default_factory=lambda: ({}, None, 0))
    best_psnr: float | None = None
    best_layout: int = 0
    grown: list[list[int]] = field(default_factory=list)  # [step, cloned, split] each time densify ran
    curve: list[list[float]] = field(default_factory=list)  # the loss curve: [step, loss, PSNR]
    order: list[int] = field(default_factory=list)  # the fitting frames still to come in this permutation
    step: int = 0
    running: float | None = None  # the running PSNR of the fitted frames
    stopped: str = "steps"


def refine_gaussians(gaussians: Gaussians, frames: RefineFrames, options: RefineOptions | None = None, *,
                     reference: int | None = 0, reporter: Reporter | None = None) -> RefineResult:
    """Optimise Gaussians on the frames' fitting images (the module doc).

    Args:
        gaussians: the starting Gaussians, on the CPU for ``cpu``, on CUDA for ``gsplat`` [N]
        frames: the frames, with their roles [F]
        options: settings
        reference: the frame whose pose stays fixed (None: all may move, where poses are optimised)
        reporter: progress reporter (a bar with step, loss and running PSNR)

    Returns:
        The state kept, the frames' cameras with it, and the record.
    """
    opts = options or RefineOptions()
    reporter = reporter or Reporter()
    t0 = time.perf_counter()
    run = _start(gaussians, frames, opts, reference)
    record = _before(run, gaussians)
    _steps(run, reporter, t0)
    kept_step = _keep(run)
    ext = _cameras(run)
    g = _after(run, ext, record)
    record.update({
        "steps": run.step, "kept_step": kept_step, "stopped": run.stopped,
        "seconds": round(time.perf_counter() - t0, 3), "gaussians_after": len(g), "loss_curve": run.curve,
    })
    if run.stats is not None or run.grown:
        record["densified"] = run.grown  # [step, cloned, split] each time it ran
    return RefineResult(gaussians=g, extrinsics=ext.cpu(), record=record)


def _start(gaussians: Gaussians, frames: RefineFrames, opts: RefineOptions, reference: int | None) -> _Run:
    """The run at step 0: the Gaussians widened to the ``footprint`` and joined by the seeds, the frames on the
    device, the pose deltas (where optimised), the optimiser and the generator of the frame order."""
    dev = gaussians.means.device
    backend = resolve_backend(opts.backend, dev)
    images = frames.images.to(dev)
    start, seeded = _with_seeds(_floor_scales(gaussians.to(dev), frames, opts.footprint), frames, opts, dev)
    params = GaussianParams(start, opts.sh_degree)
    w2c = frames.w2c_4x4().to(dev)
    ks = frames.intrinsics.to(dev)
    deltas = torch.nn.Parameter(torch.zeros(len(frames), 6, device=dev)) if opts.poses and len(frames) > 1 else None
    background = torch.zeros(3, device=dev)
    extent = _extent(frames, params.means.detach().cpu())
    opt = _optimizer(params, extent, opts, deltas)
    n0 = len(params)
    return _Run(opts=opts, frames=frames, reference=reference, dev=dev, backend=backend, images=images, w2c=w2c,
                ks=ks, background=background, fit=frames.indices("fit"), val=frames.indices("val"),
                params=params, deltas=deltas, opt=opt, lr0=opt.param_groups[0]["lr"],
                gen=torch.Generator().manual_seed(opts.seed), extent=extent, seeded=seeded,
                layout=1 if seeded else 0,  # seeds: not the given Gaussians' layout
                cap=opts.max_gaussians if opts.max_gaussians is not None else 2 * n0,
                grow_until=int(opts.densify_until * opts.steps),
                stats=DensifyStats.zeros(n0, dev) if opts.densify else None)


def _with_seeds(start: Gaussians, frames: RefineFrames, opts: RefineOptions,
                dev: torch.device) -> tuple[Gaussians, int]:
    """``start`` joined by a Gaussian at each of the frames' seed points (``seed_points``), and how many."""
    if not (opts.seed_points and frames.seeds is not None and len(frames.seeds[0])):
        return start, 0
    seeds = seed_gaussians(*frames.seeds).to(dev)
    if start.sh_rest is not None:  # the seeds' higher bands start at zero
        seeds = replace(seeds, sh_rest=start.sh_rest.new_zeros((len(seeds), *start.sh_rest.shape[1:])))
    return Gaussians.cat([start, seeds]), len(seeds)


def _before(run: _Run, gaussians: Gaussians) -> dict:
    """The record's opening: the settings and the PSNRs before, of the given Gaussians; these become the state
    kept at step 0 (the state to beat)."""
    opts, frames = run.opts, run.frames
    given = GaussianParams(gaussians.to(run.dev), opts.sh_degree)
    record: dict = {"backend": run.backend, "frames_fit": [frames.names[i] for i in run.fit],
                    "frames_val": [frames.names[i] for i in run.val], "size": list(frames.size),
                    "poses": run.deltas is not None, "sh_degree": opts.sh_degree, "extent": round(run.extent, 6),
                    "gaussians_before": len(gaussians)}
    if opts.seed_points:
        record["seeded"] = run.seeded
    record["psnr_val_before"] = _psnr_of(given, frames, run.val, None, run.backend, run.background)
    record["psnr_fit_before"] = _psnr_of(given, frames, run.fit, None, run.backend, run.background)
    run.best_psnr = record["psnr_val_before"]
    run.best = (given.state(), None if run.deltas is None else run.deltas.detach().clone(), 0)
    run.best_layout = 0
    return record


def _steps(run: _Run, reporter: Reporter, t0: float) -> None:
    """The step loop with its progress bar, until ``steps`` or ``seconds`` have passed or Ctrl-C comes
    (``run.stopped`` says which; "no frames" where there is nothing to fit)."""
    opts = run.opts
    bar = bool(opts.steps and run.fit)
    task = reporter.task("refining", total=opts.steps) if bar else None
    try:
        while run.step < opts.steps and run.fit:
            if opts.seconds is not None and time.perf_counter() - t0 >= opts.seconds:
                run.stopped = "seconds"
                break
            loss = _step(run)
            if bar:
                reporter.advance(task)
                reporter.describe(task, f"refining: loss {float(loss.detach()):.4f}, PSNR {run.running:.2f} dB")
            _bookkeep(run)
    except KeyboardInterrupt:
        run.stopped = "interrupted"
    if bar:
        reporter.done(task)
    if not run.fit:
        run.stopped = "no frames"


def _step(run: _Run) -> torch.Tensor:
    """One Adam step on the next fitting frame (the learning rate of the means decayed, the reference's pose
    delta held, the densification statistics gathered), logged (running PSNR, loss curve); its loss."""
    opts = run.opts
    if not run.order:
        run.order = [run.fit[int(j)] for j in torch.randperm(len(run.fit), generator=run.gen)]
    i = run.order.pop()
    frac = run.step / max(1, opts.steps - 1)
    run.opt.param_groups[0]["lr"] = run.lr0 * math.exp(math.log(0.01) * frac)
    seen = torch.zeros(len(run.params), dtype=torch.bool, device=run.dev) if run.stats is not None else None
    image, loss = _loss(run, i, seen)
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    if run.deltas is not None and run.reference is not None and run.deltas.grad is not None:
        run.deltas.grad[run.reference] = 0
    if run.stats is not None and run.step < run.grow_until and run.params.means.grad is not None:
        run.stats.add(run.params.means.detach(), run.params.means.grad, run.w2c[i], run.ks[i], run.frames.size,
                      seen)
    run.opt.step()
    run.step += 1
    with torch.no_grad():
        p = float(psnr(image.detach().clamp(0, 1)[None], run.images[i][None])[0])
    run.running = p if run.running is None else 0.9 * run.running + 0.1 * p
    if run.step % opts.log_every == 0 or run.step == 1:
        run.curve.append([run.step, round(float(loss.detach()), 5), round(p, 3)])
    return loss


def _loss(run: _Run, i: int, seen: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Frame ``i`` rendered with its pose delta (``seen``, where given, marks the Gaussians it does not cull),
    and the loss on it: photometric, plus the depth term where ``depth_weight`` asks (image, loss)."""
    opts = run.opts
    pts = run.frames.points[i] if opts.depth_weight > 0 else None
    d = None if run.deltas is None else run.deltas[i]
    image, ed, alpha = render_frame(run.params, run.w2c[i], run.ks[i], run.frames.size, d, run.backend,
                                    depth=pts is not None, background=run.background, visible=seen)
    loss = photometric_loss(image, run.images[i], opts.ssim_weight)
    if pts is not None:
        term = _depth_term(ed, alpha, (pts[0].to(run.dev), pts[1].to(run.dev)))
        if term is not None:
            loss = loss + opts.depth_weight * term
    return image, loss


def _bookkeep(run: _Run) -> None:
    """After a step: validation where due, then densification and pruning where due. A pruning or growing step
    is validated first: the kept state is compared on the same Gaussians."""
    opts, step = run.opts, run.step
    prune_now = step % opts.prune_every == 0 and step < opts.steps
    grow_now = run.stats is not None and step % opts.densify_every == 0 and step <= run.grow_until
    if run.val and (step % opts.val_every == 0 or step == opts.steps or prune_now or grow_now):
        _validate(run)
    if grow_now:
        _grow(run)
    if prune_now:
        _prune(run)


def _validate(run: _Run) -> None:
    """Render the validation frames; where they do better than the state kept, the current state is kept."""
    v = _psnr_of(run.params, run.frames, run.val, run.deltas, run.backend, run.background)
    if v is not None and (run.best_psnr is None or v > run.best_psnr):
        run.best_psnr = v
        run.best = (run.params.state(), None if run.deltas is None else run.deltas.detach().clone(), run.step)
        run.best_layout = run.layout


def _grow(run: _Run) -> None:
    """Clone and split the Gaussians the statistics mark (:func:`.grow.densify`); the statistics restart."""
    opts = run.opts
    counts = densify(run.params, run.opt, run.stats, run.extent, grad_threshold=opts.grad_threshold,
                     dense_fraction=opts.dense_fraction, max_gaussians=run.cap, generator=run.gen)
    run.grown.append([run.step, counts["cloned"], counts["split"]])
    run.stats = DensifyStats.zeros(len(run.params), run.dev)
    run.layout += 1


def _prune(run: _Run) -> None:
    """Drop the Gaussians below ``prune_opacity`` (:func:`.grow.prune`), from the state kept too where it was
    taken on these Gaussians, and from the statistics."""
    keep = prune(run.params, run.opt, run.opts.prune_opacity)
    if keep is None:
        return
    if run.best_layout == run.layout:
        run.best = (_subset_state(run.best[0], keep), run.best[1], run.best[2])
        run.best_layout += 1
    run.layout += 1
    if run.stats is not None:
        run.stats = run.stats.subset(keep)


def _keep(run: _Run) -> int:
    """Put the state kept into the run: the best on validation, else the last (or, where the last is not
    consistent, the state kept at the start); the step it was taken at."""
    if not run.val and _consistent(run.params):
        return run.step
    state, kept_deltas, kept_step = run.best
    if state["means"].shape[0] != len(run.params) or not _consistent(run.params):
        run.params = _params_from_state(state, run.opts.sh_degree)
    else:
        run.params.load_state(state)
    if run.deltas is not None and kept_deltas is not None:
        with torch.no_grad():
            run.deltas.copy_(kept_deltas)
    return kept_step


def _cameras(run: _Run) -> torch.Tensor:
    """Each frame's camera with its pose delta of the state kept [F, 3, 4] (on the device)."""
    ext = run.frames.extrinsics.to(run.dev).clone()
    if run.deltas is not None:
        with torch.no_grad():
            for i in range(len(run.frames)):
                ext[i] = (_delta_matrix(run.deltas[i].detach().cpu()).to(run.dev) @ run.w2c[i])[:3]
    return ext


def _after(run: _Run, ext: torch.Tensor, record: dict) -> Gaussians:
    """The PSNRs after into the record, rendered from the state kept with the cameras ``ext``; the Gaussians
    kept, less those that no frame's render kept (culled in every frame), which changes none of these renders."""
    final = GaussianParams(run.params.gaussians(), run.opts.sh_degree)
    moved = _with_extrinsics(run.frames, ext)
    seen = torch.zeros(len(final), dtype=torch.bool, device=run.dev)
    record["psnr_val_after"] = _psnr_of(final, moved, run.val, None, run.backend, run.background, seen)
    record["psnr_fit_after"] = _psnr_of(final, moved, run.fit, None, run.backend, run.background, seen)
    g = final.gaussians()
    if run.fit and not bool(seen.all()):
        g = g.subset(seen)
    return g


def _subset_state(state: dict[str, torch.Tensor], keep: torch.Tensor) -> dict[str, torch.Tensor]:
    return {k: v[keep] for k, v in state.items()}


def _params_from_state(state: dict[str, torch.Tensor], sh_degree: int) -> GaussianParams:
    o = torch.sigmoid(state["logit_opacities"])
    rest = state.get("sh_rest")
    g = Gaussians(state["means"], state["quats"] / state["quats"].norm(dim=-1, keepdim=True).clamp_min(1e-12),
                  state["log_scales"].exp(), o, state["colors"], rest)
    return GaussianParams(g, sh_degree)


def _with_extrinsics(frames: RefineFrames, ext: torch.Tensor) -> RefineFrames:
    return replace(frames, extrinsics=ext.to(frames.extrinsics))
