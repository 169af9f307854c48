"""``structsplat eval --hold-every K``: every K-th frame a target, SfM and the views on the other frames
alone, each target registered against that SfM; and the options it refuses.

The scene is a copy of ``examples/fox`` (12 photos with cameras) in a temporary folder; at K = 3 its
targets are frames 1, 4, 7 and 10 and its inputs the other 8. The pose-free case is the 8 frames of
``examples/apple_video/frames`` with its last target made a uniform grey image that cannot register.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import structsplat.cameras.prepare as prepare_module
from structsplat.cameras.place import place_views
from structsplat.cameras.prepare import prepare_views
from structsplat.data.sampling import hold_out_split, nearest_inputs
from structsplat.data.scenes import read_scene
from structsplat.inputs.preprocess import preprocess_images
from structsplat.models.presets import LITE_PRESET, create_model
from structsplat.train import evaluate as evaluate_module
from structsplat.train.eval_cases import SFM_OPTIONS, SkippedCase, UnscorableCase, cases_from_data
from structsplat.train.evaluate import evaluate
from structsplat_cli.app import app

FOX = Path(__file__).resolve().parents[2] / "examples" / "fox"
APPLE_FRAMES = Path(__file__).resolve().parents[2] / "examples" / "apple_video" / "frames"


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fox_hold") / "fox"
    shutil.copytree(FOX, root)
    return root


def test_hold_every_splits_and_baseline_neighbours():
    assert hold_out_split(12, 3) == ((0, 2, 3, 5, 6, 8, 9, 11), (1, 4, 7, 10))
    assert hold_out_split(7, 2) == ((0, 2, 4, 6), (1, 3, 5))
    assert nearest_inputs(1, (0, 2, 3, 5)) == (0, 2) and nearest_inputs(10, (0, 8, 9, 11)) == (9, 11)
    with pytest.raises(ValueError, match="at least 2"):
        hold_out_split(12, 1)


HOLD_EVERY_ARGS = ["eval", LITE_PRESET, "--hold-every", "3", "--views", "2", "--resample", "area", "--backend", "cpu",
                   "--quiet"]


@pytest.fixture(scope="module")
def hold_every_run(scene_dir, tmp_path_factory) -> tuple[Path, list, list]:
    """``eval --hold-every 3`` on the fox copy, watched: (its output folder, the frame names each SfM run was
    given, the Gaussians each render was given)."""
    sfm_names, rendered = [], []
    real_sfm, real_render = prepare_module.run_sfm, evaluate_module.render_views

    def sfm_spy(images, frame_names, **kwargs):
        sfm_names.append(list(frame_names))
        return real_sfm(images, frame_names, **kwargs)

    def render_spy(*args, **kwargs):
        rendered.append([a.detach().clone() for a in args[:5]])
        return real_render(*args, **kwargs)

    out = tmp_path_factory.mktemp("hold_every") / "metrics"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(prepare_module, "run_sfm", sfm_spy)
        mp.setattr(evaluate_module, "render_views", render_spy)
        res = CliRunner().invoke(app, [*HOLD_EVERY_ARGS, str(scene_dir), "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out, sfm_names, rendered


def test_hold_every_registers_the_targets_and_keeps_them_out_of_sfm_and_gaussians(scene_dir, hold_every_run, tmp_path):
    names = read_scene(scene_dir).names
    inputs, targets = hold_out_split(len(names), 3)
    out, sfm_names, rendered = hold_every_run
    doc = json.loads((out / "metrics.json").read_text())
    (case,) = doc["cases"]
    assert doc["settings"]["hold_every"] == 3 and doc["settings"]["cameras"] == "sfm"
    assert case["targets"] == [names[t] for t in targets] == ["0007", "0014", "0022", "0030"]
    input_names = {names[i] for i in inputs}
    assert len(case["sources"]) == 2 and set(case["sources"]) <= input_names
    assert not set(case["targets"]) & (input_names | set(case["sources"]))
    # the targets never reach the SfM: it saw the 8 inputs, once
    assert sfm_names == [[names[i] for i in inputs]]
    assert case["targets_registered"] >= 3 and case["holdout"]["inputs"] == 8
    errors = case["holdout"]["rot_err_deg"]
    assert len(errors) == case["targets_registered"] and max(errors) < 3.0, errors
    assert case["rot_err_deg"] < 3.0 and case["nearest_psnr"] > 0
    print(f"\nhold-every 3: views {case['sources']}, target PSNR {case['psnr']:.2f} dB (nearest input "
          f"{case['nearest_psnr']:.2f} dB), SSIM {case['ssim']:.3f}, {case['targets_registered']}/4 registered, "
          f"rotation errors {errors} deg")
    # leakage: the Gaussians are, bit for bit, reconstruct's from the 8 input photos alone
    alone = tmp_path / "inputs"
    alone.mkdir()
    for i in inputs:
        shutil.copy(scene_dir / "images" / f"{names[i]}.jpg", alone)
    prepared = prepare_views(alone, views=2, cameras="sfm", sfm_options=SFM_OPTIONS)
    assert [f.name for f in prepared.frames] == case["sources"]
    model = create_model(LITE_PRESET).model.eval()
    pre = preprocess_images(prepared.images, model.image_size)
    with torch.no_grad():
        pred = model(pre.images[None])
    placed = place_views(pred, prepared.sfm, prepared.positions, pre.transposed)
    want = [placed.means, placed.quats, placed.scales, pred.opacities[0], pred.colors[0]]
    assert len(rendered) == 1 and all(torch.equal(a, b) for a, b in zip(rendered[0], want, strict=True))


def test_hold_every_without_cameras_skips_a_target_that_does_not_register(tmp_path):
    frames = tmp_path / "frames"
    shutil.copytree(APPLE_FRAMES, frames)
    cv2.imwrite(str(frames / "frame_049.jpg"), np.full((356, 640, 3), 128, np.uint8))  # target 7: nothing in it
    (case,) = cases_from_data([frames], hold_every=3, views=2)  # no cameras, no pose_free needed
    assert case.views.targets == (1, 4, 7) and set(case.views.sources) <= {0, 2, 3, 5, 6}
    report = evaluate(create_model(LITE_PRESET).model, [case], render_backend="cpu")
    res = report.cases[0]
    assert res.cameras == "sfm" and res.targets_registered == 2 and res.holdout["skipped"] == ["frame_049"]
    assert report.summary["targets_registered"] == 2 and report.summary["targets_sfm"] == 3
    assert res.rot_err_deg is None and res.holdout["rot_err_deg"] is None and 0 < res.psnr < 60
    print(f"\npose-free hold-every 3: PSNR {res.psnr:.2f} dB (nearest input {res.nearest_psnr:.2f} dB)")


def test_a_scene_that_cannot_be_scored_is_skipped_among_many_and_fails_alone(tmp_path):
    """Among many scenes, one whose photos SfM cannot place is left out with a line and listed in
    metrics.json; alone, it fails with that line."""
    good = tmp_path / "apple"
    shutil.copytree(APPLE_FRAMES, good)
    flat = tmp_path / "flat"
    flat.mkdir()
    for i in range(8):  # grey photos: no feature for SfM to match
        cv2.imwrite(str(flat / f"{i:03d}.jpg"), np.full((120, 160, 3), 100 + i, np.uint8))
    out = tmp_path / "metrics"
    args = ["eval", LITE_PRESET, "--hold-every", "3", "--backend", "cpu", "--quiet"]
    res = CliRunner().invoke(app, [*args[:2], str(flat), str(good), *args[2:], "--out", str(out)])
    assert res.exit_code == 0, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"skipped {flat}: "), res.stderr
    doc = json.loads((out / "metrics.json").read_text())
    assert [c["name"] for c in doc["cases"]] == [str(good)] and doc["summary"]["cases"] == 1
    assert [c["name"] for c in doc["skipped"]] == [str(flat)] and doc["skipped"][0]["reason"] == lines[0][8:]
    alone = CliRunner().invoke(app, [*args[:2], str(flat), *args[2:]])
    assert alone.exit_code == 2, alone.output
    assert alone.stderr.strip().splitlines() == [f"structsplat: error: {lines[0][8:]}"], alone.output


def test_evaluate_skips_a_case_whose_targets_do_not_register_where_asked(monkeypatch):
    """``skip_unscorable``: a hold-out case none of whose targets registers goes to ``skipped`` and the others
    are scored; with no case left, or without the option, the run raises."""
    (case,) = cases_from_data([APPLE_FRAMES], hold_every=3, views=2)
    other = replace(case, name="other")
    real = evaluate_module._evaluate_hold_out

    def other_unregistered(model, c, *args, **kwargs):
        if c.name == "other":
            raise UnscorableCase(f"case {c.name!r}: none of its 3 targets registered against the inputs' SfM")
        return real(model, c, *args, **kwargs)

    monkeypatch.setattr(evaluate_module, "_evaluate_hold_out", other_unregistered)
    model = create_model(LITE_PRESET).model
    with pytest.raises(UnscorableCase, match="'other': none of its 3 targets"):
        evaluate(model, [other], render_backend="cpu")
    calls = []
    report = evaluate(model, [other, case], render_backend="cpu", skip_unscorable=True,
                      progress=lambda i, res: calls.append((i, res)))
    assert [c.name for c in report.cases] == [case.name] and report.summary["cases"] == 1
    assert report.skipped == [SkippedCase("other", "case 'other': none of its 3 targets registered against the "
                                                   "inputs' SfM")]
    assert report.to_dict()["skipped"] == [{"name": "other", "reason": report.skipped[0].reason}]
    assert calls == [(0, None), (1, report.cases[0])]
    with pytest.raises(ValueError, match=r"no case could be scored \(case 'other': none"):
        evaluate(model, [other], render_backend="cpu", skip_unscorable=True)


@pytest.mark.parametrize(("extra", "says"), [
    (["--gap", "5"], "drop --gap"),
    (["--sources", "3"], "drop --sources"),
    (["--targets", "2"], "drop --targets"),
    (["--cameras", "network"], "not network"),
    (["--align", "umeyama"], "--align ours"),
    (["--views", "1"], "--views 1"),
])
def test_hold_every_refuses_the_options_it_cannot_take(extra, says):
    res = CliRunner().invoke(app, ["eval", LITE_PRESET, str(FOX), "--hold-every", "3", *extra])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], res.stderr


def test_views_needs_hold_every():
    res = CliRunner().invoke(app, ["eval", LITE_PRESET, str(FOX), "--views", "4"])
    assert res.exit_code == 2 and "--views is for --hold-every" in res.stderr, res.output


def test_hold_every_refine_fits_the_inputs_only_and_raises_the_targets(scene_dir, hold_every_run, tmp_path, monkeypatch):
    """``eval --hold-every 3 --refine``: the refinement sees the input frames and never a target (a refinement
    that fitted or validated on a target fails here), and it raises the targets' PSNR."""
    import structsplat.refine.loop as loop_module

    names = read_scene(scene_dir).names
    inputs, targets = hold_out_split(len(names), 3)
    seen = []
    real = loop_module.refine_gaussians

    def spy(gaussians, frames, options=None, **kwargs):
        seen.append((list(frames.names), list(frames.roles)))
        return real(gaussians, frames, options, **kwargs)

    monkeypatch.setattr(loop_module, "refine_gaussians", spy)
    import structsplat.refine as refine_package

    monkeypatch.setattr(refine_package, "refine_gaussians", spy)
    out = tmp_path / "metrics"
    res = CliRunner().invoke(app, [*HOLD_EVERY_ARGS, str(scene_dir), "--out", str(out), "--refine",
                                   "--refine-steps", "30"])
    assert res.exit_code == 0, res.output
    (names_seen, roles), = seen
    assert set(names_seen) == {names[i] for i in inputs}  # all 8 inputs registered, no target
    assert not set(names_seen) & {names[t] for t in targets}
    assert roles.count("val") == 1
    before = json.loads((hold_every_run[0] / "metrics.json").read_text())["cases"][0]  # the same run, unrefined
    after = json.loads((out / "metrics.json").read_text())["cases"][0]
    record = after["holdout"]["refine"]
    assert record["steps"] == 30 and record["psnr_fit_after"] > record["psnr_fit_before"] + 1.0
    assert after["psnr"] > before["psnr"] + 0.5, (before["psnr"], after["psnr"])
    print(f"\nhold-every 3 --refine 30 steps: target PSNR {before['psnr']:.2f} -> {after['psnr']:.2f} dB")
