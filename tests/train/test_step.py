"""The training step: frozen towers get no gradient, ``unfreeze`` opens them, bf16 autocast runs,
the decoder never sees target images, and checkpoints load with ``weights_only=True``."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from structsplat.errors import CheckpointError
from structsplat.models.presets import create_model
from structsplat.train.checkpoint import load_training_state, save_training_checkpoint
from structsplat.train.config import ConfigError, DataConfig, LossConfig, load_config
from structsplat.train.loop import train
from structsplat.train.losses import StructSplatLoss
from structsplat.train.step import TrainStep, freeze, trainable_parameters
from structsplat.train.training_data import TrainingData, example_index

ROOT = Path(__file__).resolve().parents[2]
WEIGHTS = ROOT / "tests/fixtures/structsplat_small/weights.safetensors"


@pytest.fixture(scope="module")
def batch():
    data = TrainingData.from_config(DataConfig(roots=[str(ROOT / "examples/fox")], gap=4, num_targets=1), (56, 98))
    return data.batch(0, 1)


def _grads(model, prefix):
    return [p.grad for n, p in model.named_parameters() if n.startswith(prefix)]


@pytest.mark.slow
def test_frozen_unfrozen_and_bf16(batch):
    torch.manual_seed(0)
    model = create_model("structsplat-small", weights=WEIGHTS).model
    assert freeze(model, ["camera_head"]) == ["aggregator", "sem_encoder"]
    names = [n for n, _ in trainable_parameters(model)]
    assert names and all(n.startswith(("gaussian_predictor.", "camera_head.")) for n in names)
    step = TrainStep(model, StructSplatLoss(LossConfig(), announce=False), "cpu").train()
    assert not model.aggregator.training and model.camera_head.training and model.gaussian_predictor.training
    step(batch.sources, batch.targets, batch.frame_order).total.backward()
    assert all(g is None for g in _grads(model, "aggregator.") + _grads(model, "sem_encoder."))
    assert any(g is not None and g.abs().sum() > 0 for g in _grads(model, "camera_head."))
    assert any(g is not None and g.abs().sum() > 0 for g in _grads(model, "gaussian_predictor."))

    # the Gaussians do not depend on the targets: other target images change only the target cameras
    model.zero_grad(set_to_none=True)
    freeze(model)
    with torch.no_grad():
        a = model(batch.sources)
        swapped = torch.rand_like(batch.targets)
        ca = model.predict_target_cameras(batch.sources, batch.targets, frame_order=batch.frame_order)
        cb = model.predict_target_cameras(batch.sources, swapped, frame_order=batch.frame_order)
        b = model(batch.sources)
    assert torch.equal(a.means, b.means) and not torch.equal(ca.extrinsics, cb.extrinsics)

    bf16 = TrainStep(model, StructSplatLoss(LossConfig(), announce=False), "cpu", torch.bfloat16).train()
    terms = bf16(batch.sources, batch.targets, batch.frame_order)
    assert terms.total.dtype == torch.float32 and torch.isfinite(terms.total)
    terms.total.backward()
    assert any(g is not None for g in _grads(model, "gaussian_predictor."))


def test_example_indices_are_disjoint():
    seen = {example_index(s, m, r, b, grad_accum=2, world_size=3, batch_size=4)
            for s in range(5) for m in range(2) for r in range(3) for b in range(4)}
    assert seen == set(range(5 * 2 * 3 * 4))


def test_checkpoint_round_trip_weights_only(tmp_path):
    model = create_model("structsplat-small", weights=WEIGHTS).model
    freeze(model)
    params = [p for _, p in trainable_parameters(model)]
    opt = torch.optim.AdamW(params, lr=1e-3)
    for p in params:
        p.grad = torch.ones_like(p)
    opt.step()
    folder = save_training_checkpoint(tmp_path, 7, model, opt.state_dict(), {"kind": "wsd", "step": 7}, {"steps": 9})
    state = load_training_state(tmp_path)  # the run folder resolves to its latest checkpoint
    assert state.folder == folder and state.step == 7 and state.schedule["step"] == 7 and state.rng is not None
    fresh = torch.optim.AdamW(params, lr=1e-3)
    fresh.load_state_dict(state.optimizer)
    for a, b in zip(opt.state.values(), fresh.state.values(), strict=True):
        assert torch.equal(a["exp_avg"], b["exp_avg"])
    reloaded = create_model(folder).model
    for (n, a), b in zip(model.state_dict().items(), reloaded.state_dict().values(), strict=True):
        assert torch.equal(a, b), n
    # a pickle with code is refused by weights_only loading
    torch.save({"step": 1, "optimizer": {}, "schedule": {}, "config": {}, "bad": Path("x")},
               folder / "training_state.pt")
    with pytest.raises(CheckpointError, match="cannot read the training state"):
        load_training_state(folder)
    with pytest.raises(CheckpointError, match="no training_state.pt"):
        load_training_state(tmp_path / "elsewhere")


def test_deepspeed_and_resume_errors_are_clear(tmp_path):
    cfg = load_config(None, {"strategy": "deepspeed", "data.roots": [str(ROOT / "examples/fox")],
                             "output_dir": str(tmp_path / "r")})
    try:
        import deepspeed  # noqa: F401
    except ImportError:
        with pytest.raises(ConfigError, match="needs the deepspeed package"):
            train(cfg, quiet=True)
    cfg.strategy = "ddp"
    with pytest.raises(ConfigError, match="no checkpoint to resume from"):
        train(cfg, resume=True, quiet=True)


@pytest.mark.slow
def test_grad_accumulation_equals_the_bigger_batch():
    from structsplat.train.engines import TorchEngine
    from structsplat.train.runtime import DistInfo

    data = TrainingData.from_config(DataConfig(roots=[str(ROOT / "examples/fox")], gap=4, num_targets=1), (56, 98))
    grads = []
    for accum, bs in ((2, 1), (1, 2)):
        model = create_model("structsplat-small", weights=WEIGHTS).model
        freeze(model)
        cfg = load_config(None, {"grad_accum": accum, "batch_size": bs, "optim.grad_clip": 0.0})
        params = [p for _, p in trainable_parameters(model)]
        step = TrainStep(model, StructSplatLoss(LossConfig(), announce=False), "cpu").train()
        engine = TorchEngine(step, params, cfg, DistInfo(), torch.device("cpu"))
        engine.zero_grad()
        for micro in range(accum):
            first = example_index(0, micro, 0, 0, grad_accum=accum, world_size=1, batch_size=bs)
            engine.micro_step(data.batch(first, bs), micro)
        grads.append(torch.cat([p.grad.flatten() for p in params]))
        assert engine.finish() == pytest.approx(float(grads[-1].norm()), rel=1e-5)
    # equal up to float reassociation (batched vs. separate convolutions); a wrong 1/grad_accum is off by 2x
    assert float((grads[0] - grads[1]).norm() / grads[1].norm()) < 1e-3
