"""``evaluate(cameras="sfm")``: the sources on their own SfM, each target registered against it, and no
target reaching the sources' SfM or Gaussians.

The scene is built in a temporary folder from five fox photos (``examples/fox``, ground-truth cameras
from its ``cameras.json``) and one uniform grey frame that cannot register.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from structsplat.data.sampling import ViewSample
from structsplat.data.scenes import read_scene
from structsplat.models.presets import LITE_PRESET, create_model
from structsplat.train import eval_cameras as eval_cameras_module
from structsplat.train import evaluate as evaluate_module
from structsplat.train.eval_cases import EvalCase, cases_from_data
from structsplat.train.evaluate import evaluate
from structsplat_cli.app import app

FOX = Path(__file__).resolve().parents[2] / "examples" / "fox"
PHOTOS = ("0004", "0009", "0012", "0014", "0018")  # scene frames 0-4; frame 5 is the grey one


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("fox_sfm")
    (root / "images").mkdir()
    doc = json.loads((FOX / "cameras.json").read_text())
    by_stem = {Path(f["file"]).stem: f for f in doc["frames"]}
    frames = []
    for stem in PHOTOS:
        shutil.copy(FOX / by_stem[stem]["file"], root / "images" / f"{stem}.jpg")
        frames.append(by_stem[stem])
    grey = dict(by_stem[PHOTOS[2]], file="images/9999.png")  # a camera of its own, an image with nothing in it
    cv2.imwrite(str(root / grey["file"]), np.full((grey["h"], grey["w"], 3), 128, np.uint8))
    frames.append(grey)
    (root / "cameras.json").write_text(json.dumps({**doc, "frames": frames}))
    return read_scene(root)


def test_sfm_cameras_register_the_targets_and_leave_the_sources_as_they_are(scene, monkeypatch):
    model = create_model(LITE_PRESET).model
    both = EvalCase("two photos", scene, ViewSample((0, 4), (1, 3)))
    with_grey = EvalCase("a photo and the grey frame", scene, ViewSample((0, 4), (2, 5)))
    rendered, checked = [], []
    real_render, real_register = evaluate_module.render_views, eval_cameras_module.register_image

    def render_spy(means, *args, **kwargs):
        rendered.append(means.detach().clone())
        return real_render(means, *args, **kwargs)

    def register_spy(sfm, image, **kwargs):
        before = copy.deepcopy(sfm)
        out = real_register(sfm, image, **kwargs)
        checked.append(np.array_equal(sfm.points, before.points) and np.array_equal(sfm.extrinsics, before.extrinsics,
                                                                                   equal_nan=True)
                       and all(np.array_equal(a, b) for a, b in zip(sfm.descriptors, before.descriptors, strict=True)))
        return out

    monkeypatch.setattr(evaluate_module, "render_views", render_spy)
    monkeypatch.setattr(eval_cameras_module, "register_image", register_spy)
    report = evaluate(model, [both, with_grey], cameras="sfm", render_backend="cpu")
    first, second = report.cases
    assert first.cameras == second.cameras == "sfm" and report.settings["cameras"] == "sfm"
    assert first.targets_registered == 2 and first.targets == ["0009", "0014"]
    assert second.targets_registered == 1 and second.targets == ["0012", "9999"]  # grey: the alignment's camera
    assert report.summary["targets_registered"] == 3 and report.summary["targets_sfm"] == 4
    assert first.rot_err_deg < 5.0, first.rot_err_deg
    print(f"\nsfm cameras: target rotation error {first.rot_err_deg:.3f} deg, PSNR {first.psnr:.2f} dB "
          f"(nearest source {first.nearest_psnr:.2f} dB)")
    # leakage: the same sources give the same Gaussians, bit for bit, whatever the targets and whether
    # they registered; no registration changed the sources' SfM
    assert len(rendered) == 2 and torch.equal(rendered[0], rendered[1])
    assert checked == [True] * 4


def test_sfm_needs_align_ours_and_photos():
    res = CliRunner().invoke(app, ["eval", LITE_PRESET, str(FOX), "--cameras", "sfm", "--align", "anysplat"])
    assert res.exit_code == 2 and "--cameras sfm solves the target cameras itself" in res.stderr, res.output
    res = CliRunner().invoke(app, ["eval", "--help"])
    assert "--cameras" in res.output and "auto" in res.output
    model = create_model(LITE_PRESET).model
    with pytest.raises(ValueError, match="align 'ours'"):
        evaluate(model, cases_from_data([FOX], gap=5, num_targets=2), cameras="sfm", align="umeyama")
    from structsplat.data.synthetic import SyntheticConfig

    synthetic = cases_from_data(["synthetic:1000000+1"], gap=10, num_targets=2, synthetic=SyntheticConfig(size=(112, 196)))
    with pytest.raises(ValueError, match="no photos for SfM"):
        evaluate(model, synthetic, cameras="sfm")
