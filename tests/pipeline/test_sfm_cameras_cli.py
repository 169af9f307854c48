"""``reconstruct`` with cameras from SfM and from camera files, through the CLI, on the real fox photos.

The fox photos come with COLMAP's poses (``examples/fox/transforms.json``); the outputs' cameras are
checked against them by relative rotation (every output is in its own world and scale).
"""

import json
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from structsplat.cameras.agreement import depth_disagreement
from structsplat.formats.cameras import read_cameras_json, write_cameras_json
from structsplat.formats.colmap import write_colmap_text
from structsplat.formats.depth import read_depth_npy
from structsplat.formats.nerfstudio import opengl_c2w_to_opencv
from structsplat.types import Cameras
from structsplat_cli.app import app

runner = CliRunner()


def _run(*args):
    return runner.invoke(app, ["reconstruct", *map(str, args)])


@pytest.fixture(scope="module")
def fox_truth(fox):
    doc = json.loads((fox.parent / "transforms.json").read_text())
    out = {}
    for f in doc["frames"]:
        c2w = opengl_c2w_to_opencv(torch.tensor(f["transform_matrix"], dtype=torch.float64)).numpy()
        out[f["file_path"].split("/")[-1].rsplit(".", 1)[0]] = c2w
    return doc, out


def _rotation_error(w2c_a, w2c_b, c2w_a, c2w_b) -> float:
    r_est = w2c_b[:3, :3] @ w2c_a[:3, :3].T
    r_true = np.linalg.inv(c2w_b)[:3, :3] @ c2w_a[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(r_est.T @ r_true) - 1) / 2, -1, 1))))


def _check_against_truth(out, truth, tol_deg):
    cams, _ = read_cameras_json(out / "cameras.json")
    w2c = cams.extrinsics.double().numpy()
    names = cams.names
    errors = [_rotation_error(w2c[0], w2c[i], truth[names[0]], truth[names[i]]) for i in range(1, len(names))]
    assert max(errors) < tol_deg, errors
    return cams


def test_default_cameras_come_from_sfm_and_match_the_true_poses(tmp_path, fox, fox_truth, small_checkpoint):
    out = tmp_path / "fox"
    result = _run(fox, "--out", out, "--model", small_checkpoint, "--views", 3, "--no-flythrough", "--quiet")
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    settings = report["settings"]
    assert settings["cameras"] == "sfm"
    assert set(settings["camera_sources"].values()) == {"sfm"}
    solve = settings["camera_solve"]
    assert solve["sfm"]["registered"] == 12 and solve["sfm"]["frames"] == 12
    assert all(fit["points"] > 100 for fit in solve["depth_fits"])
    assert all(f["reason"].startswith("overlap:") for f in report["frames"])
    cams = _check_against_truth(out, fox_truth[1], 1.5)
    # the views' fitted depths agree where they overlap (the small fixture model's own do not)
    depths = np.stack([read_depth_npy(out / "depth" / f"{n}.npy") for n in cams.names])
    score = depth_disagreement(depths, cams.intrinsics.double().numpy(), cams.extrinsics.double().numpy())
    assert score is not None and score < 0.25, score


def _write_known(kind: str, folder, doc, truth):
    names = [f["file_path"].split("/")[-1] for f in doc["frames"]]
    w, h = int(doc["w"]), int(doc["h"])
    k = torch.tensor([[doc["fl_x"], 0, doc["cx"]], [0, doc["fl_y"], doc["cy"]], [0, 0, 1]], dtype=torch.float32)
    w2c = torch.stack([torch.from_numpy(np.linalg.inv(truth[n.rsplit(".", 1)[0]])[:3]).float() for n in names])
    cams = Cameras(w2c, k.expand(len(names), 3, 3).clone(), w, h, names, ["source"] * len(names))
    folder.mkdir()
    if kind == "transforms":
        (folder / "transforms.json").write_text(json.dumps(doc))
        return folder / "transforms.json"
    if kind == "colmap":
        write_colmap_text(folder / "sparse" / "0", cams, image_names=names)
        return folder
    write_cameras_json(folder / "cameras.json", cams)
    return folder / "cameras.json"


@pytest.mark.parametrize("kind", ["transforms", "colmap", "cameras"])
def test_given_cameras_are_used_as_given(tmp_path, fox, fox_truth, small_checkpoint, kind):
    doc, truth = fox_truth
    given = _write_known(kind, tmp_path / "given", doc, truth)
    out = tmp_path / "out"
    result = _run(fox, "--out", out, "--model", small_checkpoint, "--cameras", given, "--no-flythrough", "--quiet")
    assert result.exit_code == 0, result.output
    settings = json.loads((out / "report.json").read_text())["settings"]
    assert settings["cameras"] == "known" and set(settings["camera_sources"].values()) == {"given"}
    _check_against_truth(out, truth, 0.05)  # cameras.json holds float32


def test_given_cameras_that_do_not_match_the_images_fail_before_the_model(tmp_path, fox, fox_truth, model_calls):
    doc, truth = fox_truth
    fewer = dict(doc, frames=doc["frames"][1:])
    (tmp_path / "fewer.json").write_text(json.dumps(fewer))
    result = _run(fox, "--out", tmp_path / "o1", "--cameras", tmp_path / "fewer.json")
    assert result.exit_code == 2
    line = result.output.strip().splitlines()[-1]
    assert line.startswith("structsplat: error:") and "fewer.json" in line and "no camera" in line and "0004" in line
    # a size that differs: the images halved
    small = tmp_path / "small"
    small.mkdir()
    import cv2

    for p in sorted(fox.glob("*.jpg")):
        img = cv2.imread(str(p))
        cv2.imwrite(str(small / p.name), cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2)))
    (tmp_path / "t.json").write_text(json.dumps(doc))
    result = _run(small, "--out", tmp_path / "o2", "--cameras", tmp_path / "t.json")
    assert result.exit_code == 2 and "180×320" in result.output and "360×640" in result.output
    result = _run(fox, "--out", tmp_path / "o3", "--cameras", tmp_path / "missing.json")
    assert result.exit_code == 2 and "no such camera file" in result.output
    assert model_calls == [] and not (tmp_path / "o1").exists()


def _textureless_pair(folder):
    folder.mkdir()
    import cv2

    y, x = np.mgrid[0:240, 0:320]
    for i, angle in enumerate((0.0, 1.0)):
        g = (np.cos(angle) * x + np.sin(angle) * y) / 400.0
        img = np.stack([g, 0.5 * g + 0.2, 1 - g], axis=2)
        cv2.imwrite(str(folder / f"{i}.png"), (np.clip(img, 0, 1) * 255).astype(np.uint8))
    return folder


def test_sfm_that_registers_nothing_falls_back_to_the_network_or_fails_when_asked(tmp_path, small_checkpoint):
    pair = _textureless_pair(tmp_path / "pair")
    out = tmp_path / "out"
    result = _run(pair, "--out", out, "--model", small_checkpoint, "--no-flythrough")
    assert result.exit_code == 0, result.output
    assert "network's cameras" in " ".join(result.output.split())
    settings = json.loads((out / "report.json").read_text())["settings"]
    assert settings["cameras"] == "network" and set(settings["camera_sources"].values()) == {"network"}
    result = _run(pair, "--out", tmp_path / "out2", "--model", small_checkpoint, "--cameras", "sfm")
    assert result.exit_code == 2
    line = result.output.strip().splitlines()[-1]
    assert line.startswith("structsplat: error:") and "structure from motion" in line and "--cameras network" in line
    shutil.rmtree(out)


def test_views_auto_takes_as_many_registered_frames_as_the_model_allows(tmp_path, fox):
    out = tmp_path / "auto"
    result = _run(fox, "--out", out, "--model", "structsplat-lite", "--views", "auto", "--refine", "off",
                  "--no-flythrough", "--no-viewer", "--quiet")  # the views' count is what is asked here
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    assert report["settings"]["views_asked"] == "auto" and report["settings"]["views"] == 8  # lite's limit
    assert len({f["name"] for f in report["frames"]}) == 8
    result = _run(fox, "--out", tmp_path / "bad", "--views", "many")
    assert result.exit_code == 2 and "--views many: give a whole number of views or auto" in result.output


def test_auto_view_budget_by_model_and_memory(monkeypatch):
    from structsplat.models import view_budget

    assert view_budget.auto_views("structsplat-lite")[0] == view_budget.LITE_MAX_VIEWS
    assert view_budget.auto_views("/a/checkpoint")[0] == 2
    monkeypatch.setattr(view_budget, "free_memory_gb", lambda device="cpu": 20.0)
    n, reason = view_budget.auto_views("structsplat-dl3dv", "cpu", "float32")
    assert n == int((20.0 - 5.0) // 3.8) == 3 and "20.0 GB free" in reason
    monkeypatch.setattr(view_budget, "free_memory_gb", lambda device="cpu": 4.0)
    assert view_budget.auto_views("structsplat-dl3dv")[0] == 2  # never below the paper's two
    monkeypatch.setattr(view_budget, "free_memory_gb", lambda device="cpu": 500.0)
    assert view_budget.auto_views("structsplat-dl3dv")[0] == view_budget.OFFICIAL_MAX_VIEWS
