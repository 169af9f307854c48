"""Which cameras a reconstruction uses: auto, sfm, network or a file (structsplat.cameras.choice); matched,
deprecated, runs as auto."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import structsplat
from structsplat.cameras.choice import MATCHED_NOTICE, choose_cameras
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
    assert choose_cameras("scene/transforms.json", LITE_PRESET, sfm=True) == ("known", "given: scene/transforms.json")
    with pytest.raises(ValueError, match="did not register"):
        choose_cameras("sfm", LITE_PRESET, sfm=False)
    with pytest.raises(ValueError, match="cameras must be one of auto, sfm, network or a camera file"):
        choose_cameras("colmap", LITE_PRESET)
    with pytest.raises(ValueError, match="cameras must be one of"):
        choose_cameras("matched", LITE_PRESET)  # the alias is resolved before: reconstruct, eval, the CLI


def test_the_cli_notice_is_the_librarys():
    from structsplat_cli.checks import MATCHED_NOTICE as CLI_NOTICE

    assert CLI_NOTICE == MATCHED_NOTICE


def test_cameras_matched_is_a_deprecated_alias_of_auto_on_the_command_line(tmp_path, fox, small_checkpoint):
    from typer.testing import CliRunner

    from structsplat_cli.app import app

    outs = {}
    for cameras in ("matched", "auto"):
        out = outs[cameras] = tmp_path / cameras
        result = CliRunner().invoke(app, ["reconstruct", str(fox), "--out", str(out), "--model", str(small_checkpoint),
                                          "--cameras", cameras, "--refine", "off", "--no-flythrough", "--no-preview",
                                          "--no-viewer", "--quiet"])
        assert result.exit_code == 0, result.output
        lines = [line for line in result.stderr.splitlines() if "deprecated" in line]
        assert lines == ([MATCHED_NOTICE] if cameras == "matched" else []), result.stderr
    matched, auto = (json.loads((outs[c] / "report.json").read_text())["settings"] for c in ("matched", "auto"))
    assert matched["cameras"] == auto["cameras"] == "sfm" and matched["cameras_reason"] == auto["cameras_reason"]
    assert matched["camera_sources"] == auto["camera_sources"]
    assert (outs["matched"] / "cameras.json").read_bytes() == (outs["auto"] / "cameras.json").read_bytes()


def test_reconstruct_takes_cameras_matched_as_auto_with_a_deprecation_warning(fox, small_checkpoint):
    auto = structsplat.reconstruct(fox, views=2, model=str(small_checkpoint), cameras="auto", refine="off")
    with pytest.warns(DeprecationWarning, match="cameras='matched' is deprecated"):
        matched = structsplat.reconstruct(fox, views=2, model=str(small_checkpoint), cameras="matched", refine="off")
    assert matched.settings["cameras"] == auto.settings["cameras"] == "sfm"
    torch.testing.assert_close(matched.cameras.extrinsics, auto.cameras.extrinsics, atol=0, rtol=0)
    torch.testing.assert_close(matched.gaussians.means, auto.gaussians.means, atol=0, rtol=0)
    with pytest.raises(StructsplatError, match="cameras must be one of auto, sfm, network or a camera file"):
        structsplat.reconstruct(fox, views=2, model=str(small_checkpoint), cameras="colmap")


def test_a_bad_cameras_option_is_one_line_before_anything_runs(tmp_path):
    from typer.testing import CliRunner

    from structsplat_cli.app import app

    for command in (["reconstruct", str(FOX), "--out", str(tmp_path / "a")], ["batch", str(FOX), "--out", str(tmp_path / "b")]):
        result = CliRunner().invoke(app, [*command, "--cameras", "colmap"])
        assert result.exit_code == 2, result.output
        assert "--cameras colmap: not auto, sfm or network, and no such camera file or folder" in result.stderr
        assert "Traceback" not in result.output and not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_eval_refuses_an_unknown_camera_source():
    from typer.testing import CliRunner

    from structsplat_cli.app import app

    result = CliRunner().invoke(app, ["eval", LITE_PRESET, str(FOX), "--cameras", "colmap"])
    assert result.exit_code == 2 and "--cameras must be one of network, sfm, auto" in result.stderr, result.output


def test_evaluate_takes_cameras_matched_as_auto_with_a_deprecation_warning():
    from structsplat.data.synthetic import SyntheticConfig
    from structsplat.models.presets import create_model
    from structsplat.train.eval_cases import cases_from_data
    from structsplat.train.evaluate import evaluate

    model = create_model(LITE_PRESET).model
    cases = cases_from_data(["synthetic:1000001+1"], gap=10, num_targets=3, synthetic=SyntheticConfig(size=(112, 196)))
    auto = evaluate(model, cases, render_backend="cpu")
    with pytest.warns(DeprecationWarning, match="cameras='matched' is deprecated"):
        matched = evaluate(model, cases, render_backend="cpu", cameras="matched")
    assert matched.settings["cameras"] == "auto" and "matched_solved" not in matched.summary
    assert matched.summary == auto.summary and matched.cases[0].cameras == "network"


def test_batch_passes_the_cameras_choice_to_each_scene(tmp_path):
    from typer.testing import CliRunner

    from structsplat_cli.app import app

    out = tmp_path / "scenes"
    result = CliRunner().invoke(app, ["batch", str(FOX), "--out", str(out), "--model", LITE_PRESET, "--cameras",
                                      "network", "--no-flythrough", "--no-preview", "--no-viewer", "--quiet"])
    assert result.exit_code == 0, result.output
    reports = list(out.glob("*/report.json"))
    assert len(reports) == 1
    settings = json.loads(reports[0].read_text())["settings"]
    assert settings["cameras"] == "network" and settings["cameras_reason"] == "asked for"


def test_eval_takes_cameras_matched_as_auto_with_one_notice(tmp_path):
    from typer.testing import CliRunner

    from structsplat_cli.app import app

    result = CliRunner().invoke(app, ["eval", LITE_PRESET, str(FOX), "--cameras", "matched", "--targets", "2",
                                      "--out", str(tmp_path / "eval"), "--quiet"])
    assert result.exit_code == 0, result.output
    assert [line for line in result.stderr.splitlines() if "deprecated" in line] == [MATCHED_NOTICE], result.stderr
    report = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert report["settings"]["cameras"] == "auto" and "matched_solved" not in report["summary"]
