"""Can the structsplat-lite geometry towers learn a relative pose from scratch, and how fast?

The smallest pose problem there is: view 1 is view 0 (smooth colour noise) shifted sideways by k
whole patches, k in -3..3, labelled as a turn of 4°·k about the camera's y axis (no translation,
fixed field of view). The aggregator and camera head start from random weights (LayerScales 0.1)
and train with the training loop's own step (:class:`structsplat.train.step.TrainStep`, geometry
stage, bf16 autocast on CPUs with native bf16): with ``--match 0`` on the camera loss alone, with
``--match 1`` also with the attention-matching loss (``loss.attention_match``). Every 100 steps it
prints the rotation error of view 1 on 32 fixed held-out pairs against the no-rotation baseline, the
spread of the predicted turn and, with matching, how often the supervised head attends to the right
patch. ``--content scenes`` shifts landscape frames of procedural scenes instead of noise (a pool
rendered once, ``--pool`` frames from training seeds; held-out pairs from seeds 5 000 000 on): the
same motion, the scenes' textures, flat walls and sky.

    python bench/pose_learnability.py --match 0 --steps 1500
    python bench/pose_learnability.py --match 1 --steps 1500
    python bench/pose_learnability.py --match 1 --steps 1500 --content scenes
    python bench/pose_learnability.py --match 1 --steps 1500 --content scenes --subpatch 7

Measured (docs/training.md, "Can the towers learn a pose at all?").
"""

from __future__ import annotations

import argparse
import math
import time

import torch
import torch.nn.functional as F

from structsplat.geometry.pose_encoding import camera_quats_from_pose_encoding
from structsplat.geometry.quaternions import quat_angle, quat_canonical
from structsplat.models.presets import create_model
from structsplat.runtime.cpu import cpu_info
from structsplat.train.correspondence import patch_centres
from structsplat.train.loop import set_layer_scale
from structsplat.train.losses import GeometryLoss
from structsplat.train.step import TrainStep

H, W, PATCH = 112, 196, 14
MARGIN = 4 * PATCH
DEG_PER_PATCH = 4.0


def _noise(gen: torch.Generator) -> torch.Tensor:
    width = W + 2 * MARGIN
    x = torch.zeros(3, H, width)
    for s in (4, 8, 16, 32):
        coarse = torch.rand(1, 3, H // s + 2, width // s + 2, generator=gen)
        x += F.interpolate(coarse, size=(H, width), mode="bilinear", align_corners=False)[0] / 4
    return x.clamp(0, 1)


def scene_frames(count: int, first_seed: int) -> list[torch.Tensor]:
    """``count`` landscape frames of procedural scenes from ``first_seed`` on, ``W + 2·MARGIN`` wide [3, H, W']."""
    from structsplat.data.synthetic import SyntheticConfig, SyntheticScene

    cfg = SyntheticConfig(num_frames=24, size=(H, W + 2 * MARGIN))
    frames, seed = [], first_seed
    while len(frames) < count:
        scene = SyntheticScene(seed, cfg)
        seed += 1
        if not scene.portrait:
            for f in (seed % 24, (seed + 12) % 24)[:count - len(frames)]:  # two frames 12 apart
                frames.append(torch.from_numpy(scene.render(f)[0]).permute(2, 0, 1).contiguous())
    return frames


def pairs(gen: torch.Generator, n: int, pool: list[torch.Tensor] | None = None, subpatch: int = 0):
    """n toy pairs: images [n, 2, 3, H, W], pose encodings [n, 2, 9], positions [n, 2, P, 2], visibility [n, 2, P].

    ``pool``: frames to shift (``W + 2·MARGIN`` wide), drawn at random; None draws colour noise.
    ``subpatch``: the shift also moves by a random whole number of pixels in ±subpatch (the turn and
    the positions with it), so patches no longer line up with the reference's.
    """
    _, _, own = patch_centres(H, W, PATCH)
    images, poses, pos, vis = [], [], [], []
    for _ in range(n):
        x = _noise(gen) if pool is None else pool[int(torch.randint(len(pool), (1,), generator=gen))]
        k = int(torch.randint(-3, 4, (1,), generator=gen))
        px = k * PATCH + (int(torch.randint(-subpatch, subpatch + 1, (1,), generator=gen)) if subpatch else 0)
        images.append(torch.stack([x[:, :, MARGIN:MARGIN + W], x[:, :, MARGIN + px:MARGIN + px + W]]))
        turn = math.radians(DEG_PER_PATCH * px / PATCH)
        pe = torch.zeros(2, 9)
        pe[:, 6] = 1.0
        pe[:, 7:] = 1.0
        pe[1, 4], pe[1, 6] = math.sin(turn / 2), math.cos(turn / 2)
        poses.append(pe)
        shifted = own.clone()
        shifted[:, 0] += px / W  # view 1's patch at column c shows what view 0 has px pixels to the right
        pos.append(torch.stack([own, shifted]))
        vis.append(torch.stack([torch.ones(len(own)), ((shifted[:, 0] >= 0) & (shifted[:, 0] < 1)).float()]))
    return torch.stack(images), torch.stack(poses), torch.stack(pos), torch.stack(vis)


def rotation_error(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between the rotations of two pose encodings, degrees [...]."""
    return torch.rad2deg(quat_angle(camera_quats_from_pose_encoding(pred.double()),
                                    camera_quats_from_pose_encoding(gt.double())))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--match", type=int, default=1, help="attention-matching loss weight (0: camera loss alone)")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--content", choices=("noise", "scenes"), default="noise", help="what the views show")
    ap.add_argument("--pool", type=int, default=1500, help="procedural frames to draw from (--content scenes)")
    ap.add_argument("--subpatch", type=int, default=0, help="add a random shift of up to this many pixels")
    ap.add_argument("--corr", type=float, default=0.0,
                    help="weight of the dense correspondence loss (loss.correspondence: each patch's position "
                         "in the reference regressed from the last layer)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    model = create_model("structsplat-lite", random_init=True).model
    set_layer_scale(model, 0.1)
    amp = torch.bfloat16 if cpu_info().bf16_native else None
    step = TrainStep(model, torch.nn.Module(), autocast_dtype=amp, geometry_loss=GeometryLoss(1.0, 0.0),
                     geometry_only=True, attention_match=float(args.match), attention_match_layer=1,
                     correspondence=args.corr)
    params = list(model.aggregator.parameters()) + list(model.camera_head.parameters())
    if step.correspondence_head is not None:
        params += list(step.correspondence_head.parameters())
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=0.0)
    pool = held_out = None
    if args.content == "scenes":
        t0 = time.perf_counter()
        pool, held_out = scene_frames(args.pool, 0), scene_frames(32, 5_000_000)
        print(f"{len(pool)} training frames and 32 held-out frames rendered in {time.perf_counter() - t0:.0f} s")
    ev_im, ev_pe, _, _ = pairs(torch.Generator().manual_seed(99), 32, held_out, args.subpatch)
    ident = ev_pe.clone()
    ident[..., 4], ident[..., 6] = 0.0, 1.0
    baseline = float(rotation_error(ident, ev_pe)[:, 1].mean())
    gen = torch.Generator().manual_seed(args.seed)
    order = torch.tensor([0, 1])
    print(f"content {args.content}  subpatch {args.subpatch}  match {args.match}  corr {args.corr}  batch {args.batch}  lr {args.lr}  autocast {amp}  no-rotation baseline {baseline:.2f} deg")
    print("step   rot_err_deg  baseline  pred_turn_std_deg  attention_acc  s/step")
    t0, accs = time.perf_counter(), []
    step.train()
    for i in range(args.steps):
        for g in opt.param_groups:
            g["lr"] = args.lr * min(1.0, (i + 1) / 100)
        im, pe, pos, vis = pairs(gen, args.batch, pool, args.subpatch)
        terms = step(im[:, :1], im[:, 1:], order, pe, None, pos, vis)
        opt.zero_grad()
        terms.total.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if terms.attention_match_acc is not None:
            accs.append(float(terms.attention_match_acc))
        if (i + 1) % 100 == 0:
            model.eval()
            ctx = torch.autocast("cpu", dtype=amp) if amp is not None else torch.autocast("cpu", enabled=False)
            with torch.no_grad(), ctx:
                pred = torch.cat([model.encode_geometry(ev_im[j:j + 8])[1][-1].float() for j in range(0, 32, 8)])
            model.train()
            err = float(rotation_error(pred, ev_pe)[:, 1].mean())
            q = quat_canonical(camera_quats_from_pose_encoding(pred[:, 1]))  # w, x, y, z with w >= 0
            turn = torch.rad2deg(2 * torch.atan2(q[:, 2], q[:, 0])).std()
            acc = f"{sum(accs) / len(accs):.3f}" if accs else "-"
            print(f"{i + 1:5d}  {err:11.2f}  {baseline:8.2f}  {float(turn):17.2f}  {acc:>13}  "
                  f"{(time.perf_counter() - t0) / (i + 1):6.2f}", flush=True)
            accs = []


if __name__ == "__main__":
    main()
