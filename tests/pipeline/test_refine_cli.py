"""Refinement through the product: ``reconstruct --refine``, the Python API, ``structsplat refine SCENE`` on a
saved scene (its frames brought back onto it exactly), Ctrl-C mid-refine, and the one-line errors."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

import structsplat
from structsplat.formats.ply import read_ply
from structsplat.runtime.progress import Reporter
from structsplat_cli.app import app

runner = CliRunner()


class _CtrlC(Reporter):
    """Raises KeyboardInterrupt on the given step of the refinement bar (as Ctrl-C would there)."""

    def __init__(self, at: int):
        self.at, self.n, self.refining = at, 0, None

    def task(self, description: str, total=None):
        if description == "refining":
            self.refining = object()
            return self.refining
        return None

    def advance(self, task, amount: float = 1.0) -> None:
        if task is self.refining and task is not None:
            self.n += 1
            if self.n == self.at:
                raise KeyboardInterrupt


@pytest.fixture(scope="module")
def refined_scene(tmp_path_factory, fox):
    rec = structsplat.reconstruct(fox, views=2, refine=8)
    out = tmp_path_factory.mktemp("refined") / "fox"
    rec.save(out, flythrough=None)
    return rec, out


def test_reconstruct_refines_on_every_registered_frame(refined_scene):
    rec, out = refined_scene
    record = json.loads((out / "report.json").read_text())["settings"]["refine"]
    assert record["steps"] == 8 and record["stopped"] == "steps" and record["frames"] == 12
    assert set(record["frames_val"]).isdisjoint(rec.cameras.names)  # views always fit, never held back
    assert len(record["frames_fit"]) + len(record["frames_val"]) == 12
    assert record["psnr_fit_after"] > record["psnr_fit_before"]
    assert len(read_ply(out / "gaussians.ply")) == len(rec.gaussians) == record["gaussians_after"]
    # the views' depth maps are rendered from the refined Gaussians
    assert rec.depths.shape == (2, rec.cameras.height, rec.cameras.width) and bool((rec.depths > 0).any())


def test_refine_command_brings_the_frames_back_onto_a_saved_scene(refined_scene, tmp_path):
    rec, scene = refined_scene
    out = tmp_path / "again"
    res = runner.invoke(app, ["refine", str(scene), "--out", str(out), "--steps", "4", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    record = summary["refine"]
    first = rec.settings["refine"]
    # the same 12 frames, placed by the views' saved cameras, see the saved Gaussians as the first run left them
    assert record["frames_input"].endswith("images") and record["frames"] == 12
    assert record["psnr_fit_before"] == pytest.approx(first["psnr_fit_after"], abs=0.05)
    assert record["steps"] == 4
    again = json.loads((out / "report.json").read_text())
    assert again["settings"]["refine"]["steps"] == 4 and (out / "gaussians.ply").is_file()
    assert (out / "flythrough.mp4").is_file()  # a new scene with every output, unless --no-flythrough


def test_refine_command_densifies_under_the_cap(refined_scene, tmp_path):
    rec, scene = refined_scene
    cap = len(rec.gaussians) + 500
    res = runner.invoke(app, ["refine", str(scene), "--out", str(tmp_path / "dense"), "--steps", "100", "--scale", "0.5",
                              "--densify", "--max-gaussians", str(cap), "--no-flythrough", "--json", "--quiet"])
    assert res.exit_code == 0, res.output
    record = json.loads(res.stdout)["refine"]
    ((step, cloned, split),) = record["densified"]  # every 50 steps, in the first half of the run
    assert step == 50 and 0 < cloned + split <= 500
    assert record["gaussians_after"] <= cap
    assert len(read_ply(tmp_path / "dense" / "gaussians.ply")) == record["gaussians_after"]
    assert not (tmp_path / "dense" / "flythrough.mp4").exists() and "flythrough" not in json.loads(res.stdout)["outputs"]


def test_ctrl_c_mid_refine_leaves_a_complete_readable_scene(fox, tmp_path):
    rec = structsplat.reconstruct(fox, views=2, refine=50, reporter=_CtrlC(3))
    record = rec.settings["refine"]
    assert record["stopped"] == "interrupted" and record["steps"] == 3
    rec.save(tmp_path / "out", flythrough=None)
    back = read_ply(tmp_path / "out" / "gaussians.ply")
    assert len(back) == len(rec.gaussians) and torch.isfinite(back.means).all()
    assert json.loads((tmp_path / "out" / "report.json").read_text())["settings"]["refine"]["stopped"] == "interrupted"


def test_python_api_refines_a_reconstruction(refined_scene):
    rec, _ = refined_scene
    again = structsplat.refine(rec, steps=3)
    assert again is not rec and again.settings["refine"]["steps"] == 3
    assert again.settings["refine"]["frames"] == 12  # the SfM frames reconstruct placed it with
    assert rec.settings["refine"]["steps"] == 8  # the input is left as it was


@pytest.mark.parametrize(("args", "says"), [
    (["refine", "NOSCENE", "--out", "OUT"], "not a scene folder"),
    (["refine", "SCENE", "--out", "SCENE"], "is the scene itself"),
    (["refine", "SCENE", "--out", "OUT", "--seconds", "0"], "--seconds 0"),
    (["reconstruct", "FOX", "--out", "OUT", "--refine", "lots"], "--refine lots"),
    (["reconstruct", "FOX", "--out", "OUT", "--refine-seconds", "-1"], "--refine-seconds -1"),
])
def test_refine_errors_are_one_line(args, says, refined_scene, fox, tmp_path):
    _, scene = refined_scene
    subst = {"NOSCENE": str(tmp_path / "none"), "SCENE": str(scene), "OUT": str(tmp_path / "out"), "FOX": str(fox)}
    res = runner.invoke(app, [subst.get(a, a) for a in args])
    assert res.exit_code != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], res.stderr
    assert not (tmp_path / "out").exists()
