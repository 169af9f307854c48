"""Rendering metrics on inputs without ground-truth cameras (a video, a photo folder)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from structsplat.data.posefree import PoseFreeScene
from structsplat.inputs.frames import gather_frames, load_frames
from structsplat.inputs.preprocess import preprocess_images
from structsplat.models.presets import create_model
from structsplat.train.eval_cases import cases_from_data
from structsplat.train.evaluate import evaluate

ROOT = Path(__file__).resolve().parents[2]
VIDEO = ROOT / "examples/apple_video/apple.mp4"
FRAMES = ROOT / "examples/apple_video/frames"


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return create_model("structsplat-small", random_init=True).model


def test_a_folder_without_cameras_is_refused_unless_pose_free():
    with pytest.raises(FileNotFoundError, match="no cameras"):
        cases_from_data([FRAMES], gap=7, num_targets=2)
    (case,) = cases_from_data([FRAMES], gap=7, num_targets=2, pose_free=True)
    assert isinstance(case.scene, PoseFreeScene) and len(case.scene) == 8
    assert case.views.sources == (0, 7) and len(case.views.targets) == 2


def test_pose_free_cases_get_rendering_metrics_only_from_the_inputs_reconstruct_reads(model):
    (case,) = cases_from_data([VIDEO], gap=10, num_targets=2, pose_free=True)
    # the images are the CLI's: gathered, decoded and resized as reconstruct does
    frames = gather_frames(VIDEO)
    want = preprocess_images(load_frames([frames[i] for i in case.views.indices]), model.image_size).images
    assert torch.equal(case.scene.images(case.views.indices, model.image_size), want)
    report = evaluate(model, [case], align="ours", render_backend="cpu")
    res = report.cases[0]
    assert res.sources == ["apple_00000", "apple_00010"] and 0 < res.psnr < 60 and res.nearest_psnr > 0
    assert res.rot_err_deg is None and res.trans_err_rel is None and res.rot_identity_deg is None
    assert report.summary["rot_err_deg"] is None and report.summary["psnr"] == pytest.approx(res.psnr)
    with pytest.raises(ValueError, match="no ground-truth cameras"):
        evaluate(model, [case], align="umeyama", render_backend="cpu")


def test_cli_pose_free_flag(tmp_path):
    import json

    from typer.testing import CliRunner

    from structsplat_cli.app import app

    runner = CliRunner()
    weights = ROOT / "tests/fixtures/structsplat_small/weights.safetensors"
    common = ["eval", "structsplat-small", str(FRAMES), "--weights", str(weights), "--gap", "7", "--targets", "2",
              "--backend", "cpu", "--quiet"]
    refused = runner.invoke(app, common)
    assert refused.exit_code == 2 and "no cameras" in refused.stderr
    wrong = runner.invoke(app, [*common, "--pose-free", "--align", "umeyama"])
    assert wrong.exit_code == 2 and "--align ours" in wrong.stderr
    ok = runner.invoke(app, [*common, "--pose-free", "--out", str(tmp_path / "m")])
    assert ok.exit_code == 0, ok.output
    summary = json.loads((tmp_path / "m" / "metrics.json").read_text())["summary"]
    assert summary["psnr"] > 0 and summary["rot_err_deg"] is None
