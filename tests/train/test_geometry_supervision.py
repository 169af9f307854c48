"""Camera and depth supervision from ground truth, the held-out metrics, and a run on procedural scenes."""

from __future__ import annotations

import math

import pytest
import torch

from structsplat.data.synthetic import SKY_SPAN
from structsplat.geometry.pose_encoding import cameras_to_pose_encoding
from structsplat.train.config import load_config
from structsplat.train.eval_cameras import camera_errors, depth_absrel, identity_rotation_error
from structsplat.train.loop import train
from structsplat.train.losses import (
    GeometryLoss,
    LossTerms,
    camera_loss,
    depth_loss,
    log_depth_spread,
)
from structsplat.train.runtime import read_metrics


def _rot_y(deg: float) -> torch.Tensor:
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _enc(rot: torch.Tensor, t: torch.Tensor, h: int = 56, w: int = 98) -> torch.Tensor:
    k = torch.tensor([[100.0 * h / 56, 0, w / 2], [0, 100.0 * h / 56, h / 2], [0, 0, 1]])
    return cameras_to_pose_encoding(torch.cat([rot, t[:, None]], 1)[None], k[None], h, w)[0]


def test_camera_loss_is_zero_at_the_truth_and_blind_to_the_quaternion_sign():
    gt = _enc(_rot_y(20), torch.tensor([0.3, 0.0, -0.1]))
    flipped = gt.clone()
    flipped[3:7] = -flipped[3:7]
    assert float(camera_loss(gt[None], gt[None])) == 0.0
    assert float(camera_loss(flipped[None], gt[None])) == 0.0
    worse = [float(camera_loss(_enc(_rot_y(20 + d), torch.tensor([0.3, 0.0, -0.1]))[None], gt[None]))
             for d in (1, 5, 20)]
    assert 0 < worse[0] < worse[1] < worse[2]


def test_depth_loss_measures_relative_error_and_ignores_nothing():
    gt = torch.rand(2, 8, 10) + 0.5
    assert float(depth_loss(gt, gt)) == pytest.approx(0.0, abs=1e-7)
    # 10 % too far everywhere: relative error 0.1, gradients of log depth unchanged
    assert float(depth_loss(gt * 1.1, gt)) == pytest.approx(0.1, rel=1e-4)
    bumpy = gt.clone()
    bumpy[:, ::2] *= 1.1
    assert float(depth_loss(bumpy, gt)) > float(depth_loss(gt * 1.05, gt))


def test_log_depth_spread_ignores_scale_and_charges_missing_contrast():
    gt = torch.rand(2, 3, 8, 10) + 0.5
    assert float(log_depth_spread(gt, gt)) == pytest.approx(0.0, abs=1e-7)
    # one factor per view costs nothing, whatever it is
    factors = torch.tensor([0.3, 2.0, 7.0])[None, :, None, None]
    assert float(log_depth_spread(gt * factors, gt)) == pytest.approx(0.0, abs=1e-6)
    # a flattened map (log contrast times 0.6, as the lite model's rooms) pays 0.4² of the log variance
    lg = gt.log()
    flat = torch.exp(lg.mean(dim=(-2, -1), keepdim=True) + 0.6 * (lg - lg.mean(dim=(-2, -1), keepdim=True)))
    expected = (0.4**2 * lg.flatten(-2).var(dim=-1, unbiased=False)).mean()
    torch.testing.assert_close(log_depth_spread(flat, gt), expected, rtol=1e-4, atol=1e-6)


def test_the_spread_term_joins_the_total_with_its_weight():
    zero = torch.zeros(())
    terms = LossTerms(total=torch.tensor(1.0), mse=zero, ssim=zero, lpips=None, depth=zero, psnr=zero)
    gt = torch.rand(1, 2, 4, 4) + 1.0
    pred = gt * torch.exp(0.2 * torch.randn(1, 2, 4, 4, generator=torch.Generator().manual_seed(0)))
    off = GeometryLoss(camera=0.0, depth=1.0).add_to(terms, [], None, pred, None, gt)
    on = GeometryLoss(camera=0.0, depth=1.0, spread=5.0).add_to(terms, [], None, pred, None, gt)
    assert off.depth_spread is None and "depth_spread" not in off.as_floats()
    torch.testing.assert_close(on.depth_spread, log_depth_spread(pred, gt))
    torch.testing.assert_close(on.total, off.total + 5.0 * on.depth_spread)
    assert on.as_floats()["depth_spread"] > 0


def test_geometry_loss_adds_its_terms_to_the_total():
    zero = torch.zeros(())
    terms = LossTerms(total=torch.tensor(1.0), mse=zero, ssim=zero, lpips=None, depth=zero, psnr=zero)
    gt = torch.stack([_enc(torch.eye(3), torch.zeros(3)), _enc(_rot_y(10), torch.tensor([0.5, 0, 0]))])[None]
    pred = gt + 0.1
    out = GeometryLoss(camera=2.0, depth=3.0).add_to(terms, [pred, pred], pred, torch.ones(1, 2, 4, 4),
                                                     gt, torch.full((1, 2, 4, 4), 2.0))
    cam = (0.6 + 1.0) * camera_loss(pred, gt) + camera_loss(pred, gt)
    torch.testing.assert_close(out.camera, cam)
    torch.testing.assert_close(out.depth_gt, depth_loss(torch.ones(1, 2, 4, 4), torch.full((1, 2, 4, 4), 2.0)))
    torch.testing.assert_close(out.total, 1.0 + 2.0 * cam + 3.0 * out.depth_gt)
    assert set(out.as_floats()) >= {"camera", "depth_gt"}


def test_camera_errors_and_absrel_are_the_textbook_numbers():
    gt = torch.stack([torch.cat([_rot_y(0), torch.tensor([[1.0], [0], [0]])], 1),
                      torch.cat([_rot_y(30), torch.tensor([[0.0], [0], [2.0]])], 1)])
    pred = gt.clone()
    pred[:, :, :3] = gt[:, :, :3] @ _rot_y(10).T  # the world turned by 10° about y: x' = Q x
    pred[:, :, 3:] = gt[:, :, 3:] * 3.0  # and scaled: centres C' = 3 Q C (C in the xz plane)
    rot, trans = camera_errors(pred, gt, 1)
    assert rot == pytest.approx(10.0, abs=1e-4)
    # centres: the best scale is cos(10°)/3, which cannot undo the turn: the error is |C| sin(10°), |C| = 2
    size = 4.0
    assert camera_errors(pred, gt, 1, size)[1] == pytest.approx(2 * math.sin(math.radians(10)) / size, rel=1e-6)
    assert camera_errors(gt, gt, 1, size) == (pytest.approx(0.0, abs=1e-6), pytest.approx(0.0, abs=1e-9))
    depth = torch.rand(2, 6, 7) + 1.0
    assert depth_absrel(depth * 4.0, depth) == pytest.approx(0.0, abs=1e-7)  # median scaling
    assert depth_absrel(depth * torch.tensor([1.0, 1.2])[:, None, None], depth) > 0.05


def test_absrel_scores_only_the_valid_pixels_and_scales_on_them():
    depth = torch.rand(2, 6, 7) + 1.0
    sky = torch.zeros(2, 6, 7, dtype=torch.bool)
    sky[:, :2] = True
    pred = depth.clone()
    pred[sky] = 0.1  # a sky far off the truth: invisible to the score, and to its median scale
    assert depth_absrel(pred * 3.0, depth, ~sky) == pytest.approx(0.0, abs=1e-7)
    assert depth_absrel(pred, depth) > 0.2
    # a view that is all sky is scored over every pixel rather than over none
    assert depth_absrel(pred, depth, torch.zeros_like(sky)) == depth_absrel(pred, depth)


def test_depth_terms_leave_out_pixels_without_depth():
    gt = torch.rand(2, 8, 10) + 0.5
    pred = gt * torch.exp(0.1 * torch.randn(2, 8, 10, generator=torch.Generator().manual_seed(1)))
    holed = gt.clone()
    holed[:, :3] = 0.0  # no depth there
    wild = pred.clone()
    wild[:, :3] = 50.0  # whatever is predicted there costs nothing
    for term in (depth_loss, log_depth_spread):
        torch.testing.assert_close(term(wild, holed), term(pred[:, 3:], gt[:, 3:]), rtol=1e-5, atol=1e-7)
        assert torch.isfinite(term(wild, torch.zeros_like(gt)))
    # a band (d* < 0: between |d*| and SKY_SPAN·|d*|) costs nothing inside and the log distance outside
    banded = holed.clone()
    banded[:, :3] = -40.0
    torch.testing.assert_close(depth_loss(wild, banded), depth_loss(pred[:, 3:], gt[:, 3:]), rtol=1e-5, atol=1e-7)
    for value, cost in ((20.0, math.log(2.0)), (40.0 * SKY_SPAN * 3, math.log(3.0))):
        off = wild.clone()
        off[:, :3] = value
        torch.testing.assert_close(depth_loss(off, banded) - depth_loss(wild, banded), torch.tensor(cost),
                                   rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(log_depth_spread(wild, banded), log_depth_spread(wild, holed), rtol=1e-5, atol=1e-7)


def test_the_no_rotation_baseline_is_the_targets_turn_from_the_first_source():
    t = torch.zeros(3, 1)
    gt = torch.stack([torch.cat([_rot_y(a), t], 1) for a in (0, 40, 10, -30)])  # 2 sources, 2 targets
    assert identity_rotation_error(gt, 2) == pytest.approx(20.0, abs=1e-4)
    # it is what camera_errors gives for a head that answers the identity for every target
    ident = gt.clone()
    ident[:, :, :3] = torch.eye(3)
    assert camera_errors(ident, gt, 2)[0] == pytest.approx(identity_rotation_error(gt, 2), abs=1e-4)


def _synthetic_run(tmp_path, *overrides: str):
    """A 2-step structsplat-small run on procedural scenes, with these overrides."""
    return load_config(None, [
        "model.preset=structsplat-small", "model.weights=random", "model.render_backend=cpu",
        "data.roots=[synthetic:0-99]", "data.gap=6", "data.num_targets=2", "data.synthetic_frames=12",
        "loss.lpips=0", "loss.camera=1", "steps=2", "log_every=1", "ckpt_every=2", "device=cpu",
        "precision=fp32", "tensorboard=false", f"output_dir={tmp_path / 'run'}", *overrides])


def _changed(after: dict, before: dict, prefix: str) -> list[str]:
    return [k for k in after if k.startswith(prefix) and after[k].is_floating_point()
            and not torch.equal(after[k], before[k])]


@pytest.mark.slow
def test_training_on_procedural_scenes_supervises_geometry_and_logs_held_out_metrics(tmp_path):
    torch.manual_seed(0)
    cfg = _synthetic_run(tmp_path, "model.unfreeze=[aggregator,camera_head,sem_encoder]",
                         "model.render_camera_grad=false", "loss.depth_gt=1", "batch_size=1", "eval_every=2",
                         "eval_data=[synthetic:1000000+1]", "eval_gap=6")
    from structsplat.models.presets import create_model

    before = {k: v.clone() for k, v in create_model("structsplat-small", random_init=True).model.state_dict().items()}
    torch.manual_seed(0)
    result = train(cfg, quiet=True)
    records = read_metrics(tmp_path / "run")
    trained = [r for r in records if "loss" in r]
    evals = [r for r in records if "eval_psnr" in r]
    assert [r["step"] for r in trained] == [1, 2] and all({"camera", "depth_gt"} <= set(r) for r in trained)
    assert [r["step"] for r in evals] == [2]
    assert {"eval_nearest_psnr", "eval_depth_absrel", "eval_rot_err_deg", "eval_rot_identity_deg",
            "eval_trans_err_rel"} <= set(evals[0])
    after = result.model.state_dict()
    for prefix in ("aggregator.", "camera_head.", "sem_encoder.", "gaussian_predictor."):
        assert _changed(after, before, prefix), f"nothing under {prefix} trained"


def test_a_geometry_only_stage_trains_the_geometry_towers_alone_on_the_camera_loss(tmp_path):
    torch.manual_seed(0)
    cfg = _synthetic_run(tmp_path, "model.unfreeze=[aggregator,camera_head]", "model.geometry_only=true",
                         "batch_size=2")
    from structsplat.models.presets import create_model

    before = {k: v.clone() for k, v in create_model("structsplat-small", random_init=True).model.state_dict().items()}
    torch.manual_seed(0)
    result = train(cfg, quiet=True)
    rows = [r for r in read_metrics(tmp_path / "run") if "loss" in r]
    assert [r["step"] for r in rows] == [1, 2]
    assert all("camera" in r and "psnr" not in r and r["loss"] == pytest.approx(r["camera"]) for r in rows)
    after = result.model.state_dict()
    for prefix, trains in (("aggregator.", True), ("camera_head.", True), ("sem_encoder.", False),
                           ("gaussian_predictor.", False)):
        changed = _changed(after, before, prefix)
        assert bool(changed) == trains, (prefix, changed[:3])


def test_geometry_only_without_poses_or_camera_loss_is_refused(tmp_path):
    from structsplat.models.presets import create_model
    from structsplat.train.step import TrainStep

    model = create_model("structsplat-small", random_init=True).model
    with pytest.raises(ValueError, match="loss.camera"):
        TrainStep(model, torch.nn.Module(), geometry_only=True)
    step = TrainStep(model, torch.nn.Module(), geometry_loss=GeometryLoss(1.0, 0.0), geometry_only=True)
    views = torch.rand(1, 2, 3, *model.image_size)
    with pytest.raises(ValueError, match="ground-truth poses"):
        step(views, views[:, :0], torch.arange(2)[None], None)


def test_from_scratch_options_layer_scale_and_decay_on_matrices_only():
    from types import SimpleNamespace

    from structsplat.models.presets import create_model
    from structsplat.train.config import ConfigError
    from structsplat.train.engines import param_groups
    from structsplat.train.loop import _load_model, set_layer_scale

    model = create_model("structsplat-small", random_init=True).model
    assert set_layer_scale(model, 0.5) > 0
    for tower in (model.aggregator, model.camera_head):
        for name, p in tower.named_parameters():
            if name.endswith(".gamma"):
                assert torch.all(p == (1.0 if name.startswith("patch_embed.") else 0.5)), name
    params = [p for _, p in model.named_parameters()]
    named = dict(model.named_parameters())
    decay, rest = param_groups(model, params, SimpleNamespace(decay_matrices_only=True, weight_decay=0.01))
    assert rest["weight_decay"] == 0.0 and len(decay["params"]) + len(rest["params"]) == len(params)
    ids = {id(p) for p in rest["params"]}
    for name in ("aggregator.camera_token", "aggregator.frame_blocks.0.ls1.gamma", "aggregator.frame_blocks.0.norm1.weight"):
        assert id(named[name]) in ids, name
    assert id(named["aggregator.frame_blocks.0.attn.qkv.weight"]) not in ids
    assert len(param_groups(model, params, SimpleNamespace(decay_matrices_only=False, weight_decay=0.01))) == 1
    cfg = load_config(None, ["model.preset=structsplat-small", "model.layer_scale=0.1"])  # released weights
    with pytest.raises(ConfigError, match="weights: random"):
        _load_model(cfg, None)
    cfg = load_config(None, ["model.preset=structsplat-small", "model.weights=random", "model.layer_scale=0.1"])
    assert float(_load_model(cfg, None).aggregator.frame_blocks[0].ls1.gamma[0].detach()) == pytest.approx(0.1)


def test_rendering_with_ground_truth_cameras_ignores_the_camera_head():
    """``model.render_cameras: ground_truth``: the rendering loss sees the data's cameras, not the head's."""
    from structsplat.models.presets import create_model
    from structsplat.train.config import LossConfig
    from structsplat.train.losses import StructSplatLoss
    from structsplat.train.step import TrainStep

    torch.manual_seed(0)
    model = create_model("structsplat-lite", progress=False).model  # trained: its Gaussians are in view
    loss = StructSplatLoss(LossConfig(lpips=0.0), announce=False)
    h, w = model.image_size
    views = torch.nn.functional.interpolate(torch.rand(4, 3, h // 14, w // 14), size=(h, w), mode="bilinear")[None]
    poses = [(0, (0.0, 0.0, 0.0)), (12, (0.4, 0.0, 0.1)), (4, (0.1, 0.0, 0.0)), (8, (0.3, 0.0, 0.0))]
    gt = torch.stack([_enc(_rot_y(a), torch.tensor(t), h, w) for a, t in poses])[None]
    order = torch.tensor([[0, 2, 3, 1]])

    def mse(mode: str) -> float:
        with torch.no_grad():
            step = TrainStep(model, loss, "cpu", render_cameras=mode).eval()
            return float(step(views[:, :2], views[:, 2:], order, gt).mse)

    before = {mode: mse(mode) for mode in ("predicted", "ground_truth")}
    assert before["predicted"] != pytest.approx(before["ground_truth"], rel=1e-3)
    with torch.no_grad():  # another camera head: every predicted camera moves
        for p in model.camera_head.parameters():
            p.add_(0.05 * torch.randn_like(p))
    after = {mode: mse(mode) for mode in ("predicted", "ground_truth")}
    assert after["ground_truth"] == pytest.approx(before["ground_truth"], rel=1e-5)
    assert after["predicted"] != pytest.approx(before["predicted"], rel=1e-3)
    step = TrainStep(model, loss, "cpu", render_cameras="ground_truth")
    with pytest.raises(ValueError, match="ground-truth poses"):
        step(views[:, :2], views[:, 2:], order, None)
    with pytest.raises(ValueError, match="render_cameras"):
        TrainStep(model, loss, "cpu", render_cameras="oracle")
    with pytest.raises(Exception, match="model.render_cameras"):
        load_config(None, ["model.render_cameras=oracle"])
