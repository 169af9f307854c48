"""End to end on real photos (examples/fox): CLI training lowers the loss, resumes exactly, and
``structsplat eval`` reproduces its numbers from the checkpoint, equal to the Python API's."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from structsplat.models.presets import create_model
from structsplat.train.eval_cases import cases_from_data
from structsplat.train.evaluate import evaluate
from structsplat.train.runtime import read_metrics
from structsplat_cli.app import app

ROOT = Path(__file__).resolve().parents[2]
WEIGHTS = ROOT / "tests/fixtures/structsplat_small/weights.safetensors"
FOX = ROOT / "examples/fox"
DTU = ROOT / "tests/fixtures/scenes/dtu_scan24"


def _config(tmp_path: Path) -> Path:
    # gap 10 on 12 frames leaves two windows: a near-overfit setting, so 4 steps lower the loss surely.
    # The schedule decays in the last half, so a resume that lost the step would use other learning rates.
    cfg = tmp_path / "fox.yaml"
    cfg.write_text(textwrap.dedent(f"""
        model: {{preset: structsplat-small, weights: {WEIGHTS}, render_backend: cpu}}
        data: {{roots: [{FOX}], gap: 10, num_targets: 1, seed: 0}}
        optim: {{lr: 1.0e-4, weight_decay: 0.01}}
        schedule: {{warmup_steps: 0, stable_ratio: 0.5, decay_ratio: 0.5, decay_type: linear}}
        steps: 4
        batch_size: 1
        log_every: 1
        ckpt_every: 2
        device: cpu
        precision: fp32
    """))
    return cfg


def _invoke(args: list[str]):
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, (result.output, repr(result.exception))
    return result


@pytest.mark.slow
def test_train_resume_eval_from_cli(tmp_path):
    cfg = _config(tmp_path)
    straight, split = tmp_path / "straight", tmp_path / "split"
    _invoke(["train", str(cfg), f"--output_dir={straight}", "--quiet"])
    records = read_metrics(straight)
    assert [r["step"] for r in records] == [1, 2, 3, 4]
    assert records[-1]["loss"] < records[0]["loss"] and records[-1]["mse"] < records[0]["mse"]
    assert [r["lr"] for r in records] == pytest.approx([1e-4, 1e-4, 1e-4, 5e-5])
    assert "lpips" not in records[0] and records[0]["images_per_s"] > 0

    # stop after step 3 of a run resumed from the straight run's step-2 checkpoint, then --resume to 4
    _invoke(["train", str(cfg), f"--output_dir={split}", "--resume-from", str(straight / "checkpoints/step_0000002"),
             "stop_after=3", "--quiet"])
    assert (split / "checkpoints/latest").read_text().strip() == "step_0000003"
    _invoke(["train", str(cfg), f"--output_dir={split}", "--resume", "--quiet"])
    a = load_file(straight / "checkpoints/step_0000004/model.safetensors")
    b = load_file(split / "checkpoints/step_0000004/model.safetensors")
    init = create_model("structsplat-small", weights=WEIGHTS).model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=0, atol=1e-6), k
        if not k.startswith("gaussian_predictor."):
            assert torch.equal(a[k], init[k]), f"frozen {k} changed"
    assert sum(not torch.equal(a[k], init[k]) for k in a) > 50
    assert [r["step"] for r in read_metrics(split)] == [3, 4]
    assert read_metrics(split)[-1]["loss"] == pytest.approx(records[-1]["loss"], abs=1e-6)
    state = torch.load(straight / "checkpoints/step_0000004/training_state.pt", weights_only=True)
    assert state["step"] == 4 and state["schedule"]["step"] == 4 and state["optimizer"]["state"]

    ckpt = straight / "checkpoints/step_0000004"
    outs = []
    for i in range(2):
        out = tmp_path / f"eval{i}"
        res = _invoke(["eval", str(ckpt), str(FOX), "--gap", "10", "--targets", "2", "--backend", "cpu",
                       "--out", str(out)])
        assert "PSNR" in res.output and "n/a" in res.output  # LPIPS unavailable here, never invented
        outs.append(json.loads((out / "metrics.json").read_text()))
        assert (out / "metrics.csv").read_text().splitlines()[0].startswith("name,sources,targets,psnr")
    assert outs[0]["summary"] == outs[1]["summary"] and outs[0]["cases"] == outs[1]["cases"]
    case = outs[0]["cases"][0]
    assert case["sources"] == ["0004", "0030"] and case["targets"] == ["0012", "0022"] and case["lpips"] is None
    assert case["ate_pos"] is None and outs[0]["summary"]["ate_pos"] is None  # 2 targets: no meaningful ATE

    # a run folder evaluates its latest checkpoint; resuming with a changed key says so in run.json
    res = _invoke(["eval", str(straight), str(FOX), "--gap", "10", "--targets", "2", "--backend", "cpu", "--quiet",
                   "--out", str(tmp_path / "eval_run")])
    assert json.loads((tmp_path / "eval_run/metrics.json").read_text())["summary"] == outs[0]["summary"]
    notes = json.loads((split / "run.json").read_text())["notes"]
    assert not any("changed config keys" in n for n in notes)

    model = create_model(ckpt).model
    api = evaluate(model, cases_from_data([FOX], gap=10, num_targets=2), render_backend="cpu")
    assert api.summary == outs[0]["summary"]


@pytest.mark.slow
def test_eval_alignments_and_refinement(tmp_path):
    model = create_model("structsplat-small", weights=WEIGHTS).model
    cases = cases_from_data([DTU], gap=6, num_targets=3)  # 3 targets: ATE reported
    from structsplat.train.eval_cameras import RefineConfig

    ours = evaluate(model, cases, align="ours", render_backend="cpu")
    anysplat = evaluate(model, cases, align="anysplat", render_backend="cpu")
    umeyama = evaluate(model, cases, align="umeyama", render_backend="cpu")
    # umeyama renders from the ground-truth targets (Sim(3)-mapped); the ATE's fit on all cameras includes
    # the predicted sources, so they are not exact there, but nearer the truth than the model's targets
    assert 0 < umeyama.summary["ate_pos"] < ours.summary["ate_pos"]
    assert 0 < umeyama.summary["ate_rot_deg"] < ours.summary["ate_rot_deg"]
    assert ours.summary["ate_pos"] > 1e-4 and ours.summary["psnr"] != anysplat.summary["psnr"]
    refined = evaluate(model, cases, align="ours", render_backend="cpu", refine=RefineConfig(iterations=4))
    before, after = refined.cases[0].refine_loss
    assert after < before
    assert refined.settings["refine"]["iterations"] == 4 and refined.summary["psnr"] != ours.summary["psnr"]
    res = CliRunner().invoke(app, ["eval", "structsplat-small", str(DTU), "--align", "umeyama"])
    assert res.exit_code == 2 and "needs --weights" in res.output
    res = CliRunner().invoke(app, ["eval", "structsplat-small", str(DTU), "--weights", str(WEIGHTS), "--align", "x"])
    assert res.exit_code == 2 and "--align must be one of" in res.output


def test_cli_config_errors_exit_2(tmp_path):
    cfg = _config(tmp_path)
    res = CliRunner().invoke(app, ["train", str(cfg), "--data.gapp=3", "--quiet"])
    assert res.exit_code == 2 and "unknown config key 'data.gapp'" in res.output
    res = CliRunner().invoke(app, ["train", str(cfg), f"--output_dir={tmp_path / 'none'}", "--resume", "--quiet"])
    assert res.exit_code == 2 and "no checkpoint to resume from" in res.output
    res = CliRunner().invoke(app, ["train", str(tmp_path / "missing.yaml")])
    assert res.exit_code == 2


def test_eval_cases_from_annotations(tmp_path):
    from structsplat.data.scenes import EvalEntry, write_eval_annotations

    ann = tmp_path / "eval.json"
    write_eval_annotations(ann, [EvalEntry("dtu_scan24", ("022.png", "028.png"), ("024.png", "026.png"))])
    (case,) = cases_from_data([DTU.parent], annotations=ann)
    assert case.name == "dtu_scan24" and case.views.sources == (0, 6) and case.views.targets == (2, 4)
    (default,) = cases_from_data([DTU], gap=20, num_targets=2)  # the gap is clamped to the scene
    assert default.views.sources == (0, 11) and default.views.targets == (4, 7)


_VGG = {0: (64, 3), 2: (64, 64), 5: (128, 64), 7: (128, 128), 10: (256, 128), 12: (256, 256), 14: (256, 256),
        17: (512, 256), 19: (512, 512), 21: (512, 512), 24: (512, 512), 26: (512, 512), 28: (512, 512)}


@pytest.mark.slow
def test_eval_reports_lpips_when_its_files_are_given(tmp_path):
    g = torch.Generator().manual_seed(0)
    backbone = {}
    for i, (o, c) in _VGG.items():
        backbone[f"features.{i}.weight"] = torch.randn(o, c, 3, 3, generator=g) * (2 / (9 * c)) ** 0.5
        backbone[f"features.{i}.bias"] = torch.zeros(o)
    linear = {f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1, generator=g)
              for i, c in enumerate((64, 128, 256, 512, 512))}
    torch.save(backbone, tmp_path / "vgg16.pth")
    torch.save(linear, tmp_path / "vgg.pth")
    out = tmp_path / "eval"
    res = _invoke(["eval", "structsplat-small", str(DTU), "--weights", str(WEIGHTS), "--gap", "4", "--targets", "1",
                   "--backend", "cpu", "--lpips-backbone", str(tmp_path / "vgg16.pth"), "--lpips-linear",
                   str(tmp_path / "vgg.pth"), "--out", str(out), "--quiet"])
    assert res.output == ""
    report = json.loads((out / "metrics.json").read_text())
    assert report["settings"]["lpips"] == "vgg" and report["summary"]["lpips"] > 0
    assert report["cases"][0]["lpips"] == report["summary"]["lpips"]
