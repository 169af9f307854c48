"""``eval`` resizes frames as the official evaluation loader does by default; ``--resample area`` is ours."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from typer.testing import CliRunner

from structsplat.data.scenes import read_scene
from structsplat.inputs.frames import load_image
from structsplat.models.presets import create_model
from structsplat.train import evaluate as evaluate_module
from structsplat.train.eval_cases import cases_from_data
from structsplat.train.evaluate import evaluate
from structsplat_cli.app import app

ROOT = Path(__file__).resolve().parents[2]
WEIGHTS = ROOT / "tests/fixtures/structsplat_small/weights.safetensors"
FOX = ROOT / "examples/fox"


@pytest.fixture(scope="module")
def model():
    return create_model("structsplat-small", weights=WEIGHTS).model


def test_evaluate_feeds_the_model_and_the_metrics_the_official_loaders_images(model, monkeypatch):
    """What the default mode gives the model and compares with is the official loader's resize of the frames:
    ``interpolate(bilinear, align_corners=True, antialias=True)`` of each decoded frame, portrait frames
    transposed first (``load_and_preprocess_images`` with ``crop: false``)."""
    seen = []
    real = evaluate_module.load_scene_views

    def spy(*args, **kwargs):
        views = real(*args, **kwargs)
        seen.append((kwargs.get("resample"), views.images.clone()))
        return views

    monkeypatch.setattr(evaluate_module, "load_scene_views", spy)
    cases = cases_from_data([FOX], gap=10, num_targets=2)
    report = evaluate(model, cases, render_backend="cpu")
    assert report.settings["resample"] == "official"
    (mode, images), = seen
    assert mode == "official"
    scene = read_scene(FOX)
    h, w = model.image_size
    for k, frame in enumerate(cases[0].views.indices):
        img = torch.from_numpy(np.ascontiguousarray(load_image(scene.frame_paths[frame]))).permute(2, 0, 1)[None]
        if img.shape[-2] > img.shape[-1]:
            img = img.transpose(-1, -2)
        want = F.interpolate(img.float(), size=(h, w), mode="bilinear", align_corners=True, antialias=True)[0]
        torch.testing.assert_close(images[k], want, rtol=0, atol=1e-6)


def test_area_stays_an_option_and_gives_other_numbers(model):
    cases = cases_from_data([FOX], gap=10, num_targets=2)
    official = evaluate(model, cases, render_backend="cpu")
    area = evaluate(model, cases, render_backend="cpu", resample="area")
    assert area.settings["resample"] == "area"
    assert area.summary["psnr"] != official.summary["psnr"]
    assert official.summary == evaluate(model, cases, render_backend="cpu", resample="official").summary
    with pytest.raises(ValueError, match="resample must be one of official, area"):
        evaluate(model, cases, render_backend="cpu", resample="nearest")


def test_cli_resample_option(tmp_path, model):
    runner = CliRunner()
    common = ["eval", "structsplat-small", str(FOX), "--weights", str(WEIGHTS), "--gap", "10", "--targets", "2",
              "--backend", "cpu", "--quiet"]
    summaries = {}
    for mode in ("official", "area", None):
        out = tmp_path / str(mode)
        res = runner.invoke(app, common + (["--resample", mode] if mode else []) + ["--out", str(out)])
        assert res.exit_code == 0, res.output
        data = json.loads((out / "metrics.json").read_text())
        summaries[mode] = data["summary"]
        assert data["settings"]["resample"] == (mode or "official")
    assert summaries[None] == summaries["official"] != summaries["area"]
    api = evaluate(model, cases_from_data([FOX], gap=10, num_targets=2), render_backend="cpu", resample="area")
    assert summaries["area"] == api.summary
    res = runner.invoke(app, common + ["--resample", "nearest"])
    assert res.exit_code == 2 and "--resample must be one of official, area, got 'nearest'" in res.output
