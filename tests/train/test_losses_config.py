"""Training config (YAML + dotted overrides), the WSD schedule, the loss and its LPIPS switch."""

from __future__ import annotations

import logging
import math

import pytest
import torch

from structsplat.render.metrics import ssim
from structsplat.train.config import (
    ConfigError,
    LossConfig,
    ScheduleConfig,
    apply_overrides,
    dump_config,
    load_config,
)
from structsplat.train.losses import StructSplatLoss, depth_penalty, wsd_factor

_ALEX = {0: (64, 3, 11), 3: (192, 64, 5), 6: (384, 192, 3), 8: (256, 384, 3), 10: (256, 256, 3)}


def test_defaults_are_the_official_recipe():
    c = load_config()
    assert (c.data.gap, c.data.num_sources, c.data.num_targets) == (10, 2, 4)
    assert (c.loss.mse, c.loss.ssim, c.loss.lpips, c.loss.depth, c.loss.depth_max) == (1.0, 0.1, 0.1, 0.1, 20.0)
    assert c.optim.lr == 1e-5 and c.optim.grad_clip == 1.0
    assert (c.schedule.warmup_steps, c.schedule.stable_ratio, c.schedule.decay_ratio) == (100, 0.9, 0.05)
    assert (c.steps, c.batch_size) == (60000, 4)
    assert c.model.unfreeze == []


def test_yaml_and_overrides(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("data: {roots: [a, b], gap: 6}\noptim: {lr: 2.0e-5}\nsteps: 30\n")
    c = load_config(p, ["data.gap=5", "--optim.betas=[0.8,0.9]", "model.unfreeze=[camera_head]",
                        "loss.lpips=0", "precision=fp32"])
    assert c.data.roots == ["a", "b"] and c.data.gap == 5 and c.steps == 30
    assert c.optim.lr == 2e-5 and c.optim.betas == [0.8, 0.9]
    assert c.model.unfreeze == ["camera_head"] and c.loss.lpips == 0.0 and c.precision == "fp32"
    again = tmp_path / "again.yaml"
    again.write_text(dump_config(c))
    assert load_config(again).to_dict() == c.to_dict()


@pytest.mark.parametrize("override, words", [
    (["data.gapp=3"], "unknown config key 'data.gapp'"),
    (["steps=abc"], "'steps' must be an integer"),
    (["steps=0"], "'steps'"),
    (["model.unfreeze=[decoder]"], "'decoder' is not one of"),
    (["precision=fp16"], "'precision'"),
    (["data.gap"], "not KEY=VALUE"),
    (["tensorboard=3"], "true or false"),
    (["data.synthetic_scale=sky"], "'data.synthetic_scale' has an invalid value 'sky'"),
])
def test_bad_overrides_name_the_key(override, words):
    with pytest.raises(ConfigError, match=words):
        apply_overrides(load_config(), override)


def test_bad_yaml_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("optim: [1, 2]\n")
    with pytest.raises(ConfigError, match="bad.yaml.*'optim' must be a mapping"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")


def test_wsd_schedule_official_ratios():
    cfg = ScheduleConfig()
    f = [wsd_factor(s, 60000, cfg) for s in range(60000)]
    assert f[0] == 0.0 and f[50] == pytest.approx(0.5) and f[99] == pytest.approx(0.99)
    assert f[100] == 1.0 and f[54099] == 1.0  # 100 warm-up + 54 000 stable
    assert f[54100] == 1.0 and f[55600] == pytest.approx(0.5)  # cosine decay over 3 000 steps
    assert 0 < f[57099] < 1e-5 and f[57100] == 0.0 and f[59999] == 0.0
    assert all(a >= b for a, b in zip(f[100:], f[101:], strict=False))  # never rises after the warm-up
    lin = ScheduleConfig(warmup_steps=0, stable_ratio=0.5, decay_ratio=0.5, decay_type="linear", min_lr_ratio=0.1)
    assert [round(wsd_factor(s, 4, lin), 6) for s in range(4)] == [1.0, 1.0, 1.0, 0.55]


def test_depth_penalty():
    d = torch.tensor([1.0, 20.0, 21.0, 20.0 + math.e - 1.0])
    assert depth_penalty(d).item() == pytest.approx((math.log(2.0) ** 2 + 1.0) / 4)
    assert depth_penalty(torch.full((5,), 3.0)).item() == 0.0
    x = torch.tensor([25.0], requires_grad=True)
    depth_penalty(x).backward()
    assert x.grad.item() > 0  # pulls far Gaussians closer


def test_loss_terms_without_lpips(caplog):
    torch.manual_seed(0)
    pred, gt = torch.rand(3, 3, 24, 30, requires_grad=True), torch.rand(3, 3, 24, 30)
    depth = torch.tensor([5.0, 30.0])
    with caplog.at_level(logging.INFO, logger="structsplat.train"):
        loss = StructSplatLoss(LossConfig())
    assert loss.lpips is None and loss.lpips_weight == 0.0
    assert "w3 = 0" in loss.note and [r.message for r in caplog.records] == [loss.note]
    t = loss(pred, gt, depth)
    mse = (pred - gt).square().mean()
    want = mse + 0.1 * (1 - ssim(pred, gt).mean()) + 0.1 * torch.log1p(torch.tensor(10.0)) ** 2 / 2
    assert t.total.item() == pytest.approx(want.item(), rel=1e-6)
    assert t.lpips is None and "lpips" not in t.as_floats()
    assert t.psnr.item() == pytest.approx(-10 * math.log10(mse.item()), rel=1e-5)
    t.total.backward()
    assert pred.grad is not None and pred.grad.abs().sum() > 0


def test_loss_with_lpips_files(tmp_path):
    g = torch.Generator().manual_seed(0)
    backbone = {}
    for i, (o, c, k) in _ALEX.items():
        backbone[f"features.{i}.weight"] = torch.randn(o, c, k, k, generator=g) * (2 / (c * k * k)) ** 0.5
        backbone[f"features.{i}.bias"] = torch.zeros(o)
    linear = {f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1, generator=g)
              for i, c in enumerate((64, 192, 384, 256, 256))}
    torch.save(backbone, tmp_path / "alex_backbone.pth")
    torch.save(linear, tmp_path / "alex.pth")
    cfg = LossConfig(lpips_backbone=str(tmp_path / "alex_backbone.pth"), lpips_linear=str(tmp_path / "alex.pth"))
    with_lp = StructSplatLoss(cfg, announce=False)
    without = StructSplatLoss(LossConfig(lpips=0.0), announce=False)
    assert with_lp.lpips is not None and with_lp.lpips_weight == 0.1
    torch.manual_seed(1)
    pred, gt = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    a, b = with_lp(pred, gt, torch.ones(3)), without(pred, gt, torch.ones(3))
    assert a.lpips is not None and a.lpips.item() > 0
    assert a.total.item() == pytest.approx(b.total.item() + 0.1 * a.lpips.item(), rel=1e-6)
    missing = StructSplatLoss(LossConfig(lpips_backbone=str(tmp_path / "nope.pth"),
                                         lpips_linear=str(tmp_path / "alex.pth")), announce=False)
    assert missing.lpips is None and "nope.pth" in missing.note and "w3 = 0" in missing.note


def test_every_example_training_config_loads():
    from pathlib import Path

    from structsplat.train.config import load_config

    root = Path(__file__).resolve().parents[2]
    configs = sorted([*root.glob("examples/*.yaml"), *root.glob("recipes/*/*.yaml")])
    assert len(configs) >= 4
    for path in configs:
        cfg = load_config(path)
        assert cfg.steps > 0 and cfg.model.preset, path.name
