"""``render`` and ``batch`` from the CLI, and ``info`` listing presets."""

import json
import shutil

import av
import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from structsplat.batch import expand_inputs, output_names
from structsplat_cli.main import app

runner = CliRunner()


@pytest.fixture(scope="module")
def scene(tmp_path_factory, fox, small_checkpoint):
    out = tmp_path_factory.mktemp("scene") / "fox"
    result = runner.invoke(app, ["reconstruct", str(fox), "--out", str(out), "--model", str(small_checkpoint),
                                 "--no-flythrough", "--quiet"])
    assert result.exit_code == 0, result.output
    return out


def test_render_views_reproduces_the_inputs_geometry(scene, tmp_path):
    out = tmp_path / "renders"
    result = runner.invoke(app, ["render", str(scene), "--out", str(out), "--json", "--backend", "torch"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["cameras"] == 2
    for name in json.loads((scene / "report.json").read_text())["frames"]:
        img = cv2.imread(str(out / f"{name['name']}.png"))
        assert img.shape == (98, 56, 3)  # portrait, as the views
        assert (out / f"{name['name']}_depth.png").is_file()
        assert img.mean() > 1  # something was rendered


def test_render_from_ply_and_transforms_and_flythrough(scene, tmp_path):
    out = tmp_path / "fly"
    result = runner.invoke(app, ["render", "--ply", str(scene / "gaussians.ply"), "--cameras",
                                 str(scene / "transforms.json"), "--out", str(out), "--no-views", "--flythrough",
                                 "--frames", "5", "--trajectory", "orbit", "--size", "64x48", "--quiet"])
    assert result.exit_code == 0, result.output
    with av.open(str(out / "flythrough.mp4")) as c:
        frames = list(c.decode(c.streams.video[0]))
    assert len(frames) == 5 and (frames[0].width, frames[0].height) == (64, 48)


def test_render_refuses_to_overwrite_and_reports_missing_scene(scene, tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "keep.png").write_bytes(b"x")
    result = runner.invoke(app, ["render", str(scene), "--out", str(out)])
    assert result.exit_code == 2 and "pass --force" in result.stderr
    result = runner.invoke(app, ["render", str(tmp_path / "nothing"), "--out", str(tmp_path / "o2"), "-q"])
    assert result.exit_code == 2 and "not a scene folder" in result.stderr


def test_batch_resumes_and_isolates_failures(tmp_path, fox, apple_video, small_checkpoint):
    a = tmp_path / "in" / "scene_a"
    a.mkdir(parents=True)
    for p in sorted(fox.iterdir())[:2]:
        shutil.copy(p, a / p.name)
    bad = tmp_path / "in" / "broken.mp4"
    bad.write_bytes(b"")
    manifest = tmp_path / "in" / "list.txt"
    manifest.write_text(f"# scenes\nscene_a\n{apple_video}\nbroken.mp4\n")
    root = tmp_path / "out"
    (root / ".scene_a.partial-99999").mkdir(parents=True)  # left by a killed run
    args = ["batch", str(manifest), "--out", str(root), "--model", str(small_checkpoint), "--no-flythrough",
            "--workers", "2", "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 1
    assert "1 input(s) failed" in result.stderr and "broken.mp4" in result.stderr
    items = {i["name"]: i for i in json.loads(result.stdout)["items"]}
    assert items["scene_a"]["status"] == "done" and items["apple"]["status"] == "done"
    assert items["broken"]["status"] == "failed" and "broken.mp4" in items["broken"]["error"]
    assert (root / "scene_a" / "gaussians.ply").is_file() and (root / "apple" / "report.json").is_file()
    assert not (root / "broken").exists()
    assert not [p for p in root.iterdir() if p.name.startswith(".")]
    stamp = (root / "scene_a" / "report.json").stat().st_mtime_ns
    again = runner.invoke(app, args)
    items = {i["name"]: i for i in json.loads(again.stdout)["items"]}
    assert items["scene_a"]["status"] == "skipped" and items["apple"]["status"] == "skipped"
    assert (root / "scene_a" / "report.json").stat().st_mtime_ns == stamp
    assert json.loads((root / "batch_report.json").read_text())["items"][2]["status"] == "failed"


def test_expand_inputs_and_names(tmp_path):
    (tmp_path / "s1").mkdir()
    (tmp_path / "s2").mkdir()
    (tmp_path / "v.mp4").write_bytes(b"")
    assert expand_inputs([str(tmp_path / "*")]) == [str(tmp_path / "s1"), str(tmp_path / "s2"), str(tmp_path / "v.mp4")]
    imgs = tmp_path / "shots.txt"
    imgs.write_text("a.jpg\nb.png\n")
    assert expand_inputs([str(imgs)]) == [str(imgs)]  # a list of images is one scene
    assert output_names(["x/scene", "y/scene", "clip.mp4"]) == ["scene", "scene-2", "clip"]


def test_info_lists_presets_and_weights():
    result = runner.invoke(app, ["info", "--json"])
    assert result.exit_code == 0
    presets = json.loads(result.stdout)["presets"]
    assert {"structsplat-dl3dv", "structsplat-small", "structsplat-cpu"} <= set(presets)
    assert presets["structsplat-dl3dv"]["weights"].startswith(("missing", "present"))
    np.testing.assert_equal(len(presets) >= 3, True)
