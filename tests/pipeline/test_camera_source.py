"""Which cameras a reconstruction uses: auto, sfm, network, matched or a file (structsplat.camera_source)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import structsplat
from structsplat.camera_source import choose_cameras
from structsplat.errors import StructsplatError
from structsplat.models.presets import LITE_PRESET

FOX = Path(__file__).resolve().parents[2] / "examples" / "fox"


def test_auto_is_sfm_where_it_registers_and_the_network_elsewhere_for_every_model():
    for model in (LITE_PRESET, "structsplat-dl3dv", "/some/checkpoint"):
        assert choose_cameras("auto", model, sfm=True)[0] == "sfm"
        mode, reason = choose_cameras("auto", model, sfm=False)
        assert mode == "network" and "registered no two frames" in reason
    assert choose_cameras("sfm", LITE_PRESET, sfm=True) == ("sfm", "asked for")
    assert choose_cameras("network", LITE_PRESET, sfm=True) == ("network", "asked for")
    assert choose_cameras("matched", "structsplat-dl3dv") == ("matched", "asked for")
    assert choose_cameras("scene/transforms.json", LITE_PRESET, sfm=True) == ("known", "given: scene/transforms.json")
    with pytest.raises(ValueError, match="did not register"):
        choose_cameras("sfm", LITE_PRESET, sfm=False)
    with pytest.raises(ValueError, match="cameras must be one of"):
        choose_cameras("colmap", LITE_PRESET)


def _pixels(rec) -> torch.Tensor:
    """Where each Gaussian lands in the view it came from (view-major order) [N, 2]."""
    s = len(rec.cameras)
    ext, k = rec.cameras.extrinsics.double(), rec.cameras.intrinsics.double()
    means = rec.gaussians.means.double().view(s, -1, 3)
    cam = torch.einsum("sij,snj->sni", ext[:, :, :3], means) + ext[:, None, :, 3]
    uv = torch.einsum("sij,snj->sni", k, cam)
    return (uv[..., :2] / uv[..., 2:]).reshape(-1, 2)


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """Two photos of a textured procedural room, 6 frames apart, at twice the model size."""
    import shutil

    from structsplat.data.synthetic import SyntheticConfig, SyntheticScene, write_scene_folder

    folder = write_scene_folder(SyntheticScene(1_000_001, SyntheticConfig(size=(224, 392))),
                                tmp_path_factory.mktemp("scene"))
    pair = tmp_path_factory.mktemp("walk")
    for i in (0, 6):
        shutil.copy(folder / "images" / f"frame_{i:05d}.png", pair)
    return pair


def test_matched_cameras_move_the_gaussians_along_their_own_pixels_rays(tmp_path, walk):
    net = structsplat.reconstruct(walk, views=2, model=LITE_PRESET, cameras="network")
    auto = structsplat.reconstruct(walk, views=2, model=LITE_PRESET, cameras="matched")
    assert net.settings["cameras"] == "network" and net.settings["camera_solve"] is None
    assert auto.settings["cameras"] == "matched" and auto.settings["cameras_reason"] == "asked for"
    solve = auto.settings["camera_solve"]
    assert solve["solved"] == [True, True] and solve["inliers"][1] >= 15 and solve["depth_scale"][0] == 1.0
    assert solve["method"][0] == "reference" and solve["method"][1] in ("pnp", "essential")
    assert not torch.allclose(auto.cameras.extrinsics, net.cameras.extrinsics, atol=1e-3)
    # every Gaussian still covers the pixel it was predicted for, in its own view
    torch.testing.assert_close(_pixels(auto), _pixels(net), atol=2e-3, rtol=0)
    # and the depth maps written are those of the moved Gaussians (the first view is the reference)
    torch.testing.assert_close(auto.depths[0], net.depths[0])
    ratio = float((auto.depths[1] / net.depths[1]).median())
    assert ratio == pytest.approx(solve["depth_scale"][1], rel=1e-4)
    auto.save(tmp_path / "out", flythrough=None, preview=False)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["settings"]["cameras"] == "matched" and report["settings"]["camera_solve"] == solve
    with pytest.raises(StructsplatError, match="cameras must be one of"):
        structsplat.reconstruct(walk, views=2, model=LITE_PRESET, cameras="colmap")


def test_views_without_matches_keep_the_network_camera_and_say_so(tmp_path):
    """A fox photo and a smooth gradient of the same size: nothing in the second to match on, whichever
    processor runs it (the fox's own second view, across 80° of floral wallpaper, is left unplaced on
    some and placed by a false consensus on others: a RANSAC on repeated texture)."""
    import shutil

    from PIL import Image

    from structsplat.progress import Reporter

    shutil.copy(FOX / "images" / "0004.jpg", tmp_path / "0004.jpg")
    w, h = Image.open(tmp_path / "0004.jpg").size
    ramp = torch.linspace(40, 220, w).expand(h, w)
    rgb = torch.stack([ramp, ramp.flip(-1), torch.full((h, w), 128.0)], dim=-1).round().to(torch.uint8)
    Image.fromarray(rgb.numpy()).save(tmp_path / "0005.png")
    notes = []

    class Notes(Reporter):
        def note(self, text: str) -> None:
            notes.append(text)

    net = structsplat.reconstruct(tmp_path, views=2, model=LITE_PRESET, cameras="network")
    auto = structsplat.reconstruct(tmp_path, views=2, model=LITE_PRESET, cameras="matched", reporter=Notes())
    assert auto.settings["camera_solve"]["solved"] == [True, False]
    torch.testing.assert_close(auto.cameras.extrinsics, net.cameras.extrinsics)
    assert auto.settings["camera_solve"]["method"] == ["reference", "network"]
    assert any("1 of 2 views could not be placed from feature matches" in n and "0005" in n for n in notes), notes


def test_a_bad_cameras_option_is_one_line_before_anything_runs(tmp_path):
    from typer.testing import CliRunner

    from structsplat_cli.main import app

    for command in (["reconstruct", str(FOX), "--out", str(tmp_path / "a")], ["batch", str(FOX), "--out", str(tmp_path / "b")]):
        result = CliRunner().invoke(app, [*command, "--cameras", "colmap"])
        assert result.exit_code == 2, result.output
        assert "--cameras colmap: not auto, sfm, network or matched, and no such camera file or folder" in result.stderr
        assert "Traceback" not in result.output and not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_eval_takes_matched_cameras_only_with_its_own_target_solve():
    from typer.testing import CliRunner

    from structsplat_cli.main import app

    result = CliRunner().invoke(app, ["eval", LITE_PRESET, str(FOX), "--cameras", "matched", "--align", "anysplat"])
    assert result.exit_code == 2 and "needs --align ours" in result.stderr, result.output
    result = CliRunner().invoke(app, ["eval", LITE_PRESET, str(FOX), "--cameras", "colmap"])
    assert result.exit_code == 2 and "--cameras must be one of network, matched" in result.stderr, result.output


def test_evaluate_with_matched_cameras_reports_how_many_views_solved():
    from structsplat.data.synthetic import SyntheticConfig
    from structsplat.models.presets import create_model
    from structsplat.train.evaluate import cases_from_data, evaluate

    model = create_model(LITE_PRESET).model
    cases = cases_from_data(["synthetic:1000001+1"], gap=10, num_targets=3, synthetic=SyntheticConfig(size=(112, 196)))
    net = evaluate(model, cases, render_backend="cpu")
    matched = evaluate(model, cases, render_backend="cpu", cameras="matched")
    assert matched.settings["cameras"] == "matched" and "matched_solved" not in net.summary
    assert matched.summary["matched_solved"] == 1.0  # a textured walk: the second source and every target
    # measured (the step-3700 weights): target rotation error 2.5° -> 0.8°, PSNR 25.1 -> 32.6 dB
    assert matched.summary["rot_err_deg"] < 0.6 * net.summary["rot_err_deg"]
    assert matched.summary["psnr"] > net.summary["psnr"] + 1.0
    with pytest.raises(ValueError, match="align 'ours'"):
        evaluate(model, cases, render_backend="cpu", cameras="matched", align="anysplat")


def test_batch_passes_the_cameras_choice_to_each_scene(tmp_path):
    from typer.testing import CliRunner

    from structsplat_cli.main import app

    out = tmp_path / "scenes"
    result = CliRunner().invoke(app, ["batch", str(FOX), "--out", str(out), "--model", LITE_PRESET, "--cameras",
                                      "network", "--no-flythrough", "--no-preview", "--no-viewer", "--quiet"])
    assert result.exit_code == 0, result.output
    reports = list(out.glob("*/report.json"))
    assert len(reports) == 1
    settings = json.loads(reports[0].read_text())["settings"]
    assert settings["cameras"] == "network" and settings["cameras_reason"] == "asked for"


def test_eval_runs_the_bundled_model_without_weights_and_with_matched_cameras(tmp_path):
    from typer.testing import CliRunner

    from structsplat_cli.main import app

    result = CliRunner().invoke(app, ["eval", LITE_PRESET, str(FOX), "--cameras", "matched", "--targets", "2",
                                      "--out", str(tmp_path / "eval"), "--quiet"])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert report["settings"]["cameras"] == "matched" and "matched_solved" in report["summary"]
