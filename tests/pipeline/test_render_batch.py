"""``render`` and ``batch`` from the CLI, and ``info`` listing presets."""

import json
import shutil

import av
import cv2
import numpy as np
import pytest
import torch
from plyfile import PlyData
from typer.testing import CliRunner

from structsplat.batch.local import expand_inputs, output_names
from structsplat.render import rasterize
from structsplat_cli.app import app

runner = CliRunner()


@pytest.fixture(scope="module")
def scene(tmp_path_factory, fox, small_checkpoint):
    out = tmp_path_factory.mktemp("scene") / "fox"
    result = runner.invoke(app, ["reconstruct", str(fox), "--out", str(out), "--model", str(small_checkpoint),
                                 "--no-flythrough", "--quiet", "--dtype", "fp32"])  # the same scene on every CPU kind
    assert result.exit_code == 0, result.output
    return out


def _independent_views(scene) -> dict[str, np.ndarray]:
    """Each saved camera rendered straight from the files, without our readers: the PLY's INRIA fields
    activated here (sigmoid, exp, C0 * f_dc + 0.5), K and w2c from cameras.json, the numba ``cpu``
    backend in float64, rounded as the renderer writes PNGs. {view name: RGB uint8 [H, W, 3]}."""
    v = PlyData.read(str(scene / "gaussians.ply"))["vertex"]

    def cols(*names):
        return torch.tensor(np.stack([np.asarray(v[n], np.float64) for n in names], axis=1))

    means = cols("x", "y", "z")
    quats = cols("rot_0", "rot_1", "rot_2", "rot_3")
    scales = cols("scale_0", "scale_1", "scale_2").exp()
    opacities = torch.sigmoid(cols("opacity")[:, 0])
    colors = cols("f_dc_0", "f_dc_1", "f_dc_2") * 0.28209479177387814 + 0.5
    meta = json.loads((scene / "cameras.json").read_text())
    out = {}
    for view in meta["views"]:
        viewmat = torch.tensor(view["w2c"], dtype=torch.float64)[None]
        k = torch.tensor(view["K"], dtype=torch.float64)[None]
        img, _, _ = rasterize(means, quats, scales, opacities, colors, viewmat, k, meta["width"], meta["height"],
                              backend="cpu", tile_meta=False)
        out[view["name"]] = (img[0].clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()
    return out


def test_render_views_reproduces_the_saved_cameras(scene, tmp_path):
    out = tmp_path / "renders"
    result = runner.invoke(app, ["render", str(scene), "--out", str(out), "--json", "--backend", "torch"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["cameras"] == 2
    want = _independent_views(scene)
    names = [f["name"] for f in json.loads((scene / "report.json").read_text())["frames"]]
    assert sorted(want) == sorted(names) and len(names) == 2
    for name in names:
        img = cv2.cvtColor(cv2.imread(str(out / f"{name}.png")), cv2.COLOR_BGR2RGB)
        assert img.shape == (98, 56, 3)  # portrait, as the views
        assert (out / f"{name}_depth.png").is_file()
        assert want[name].std() > 10  # a picture with content, not a flat colour both sides could agree on
        # torch backend in float32 vs cpu backend in float64: at most one level where a value sits on a
        # rounding boundary, and on few pixels
        diff = np.abs(img.astype(np.int16) - want[name].astype(np.int16))
        assert diff.max() <= 1 and (diff > 0).mean() < 0.01, (name, diff.max(), (diff > 0).mean())
    # the two views differ: each file is its own camera's render
    assert np.abs(want[names[0]].astype(np.int16) - want[names[1]].astype(np.int16)).mean() > 5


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


def test_batch_resumes_and_isolates_failures(tmp_path, fox, apple_clip, small_checkpoint):
    a = tmp_path / "in" / "scene_a"
    a.mkdir(parents=True)
    for p in sorted(fox.iterdir())[:2]:
        shutil.copy(p, a / p.name)
    bad = tmp_path / "in" / "broken.mp4"
    bad.write_bytes(b"")
    manifest = tmp_path / "in" / "list.txt"
    manifest.write_text(f"# scenes\nscene_a\n{apple_clip}\nbroken.mp4\n")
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
    assert (root / "scene_a" / "viewer.html").is_file() and (root / "scene_a" / "preview.png").is_file()


def test_batch_can_leave_out_the_preview_and_the_viewer(tmp_path, fox, small_checkpoint):
    a = tmp_path / "scene_a"
    a.mkdir()
    for p in sorted(fox.iterdir())[:2]:
        shutil.copy(p, a / p.name)
    root = tmp_path / "out"
    result = runner.invoke(app, ["batch", str(a), "--out", str(root), "--model", str(small_checkpoint),
                                 "--no-flythrough", "--no-preview", "--no-viewer", "-q"])
    assert result.exit_code == 0, result.output
    assert (root / "scene_a" / "gaussians.ply").is_file() and (root / "scene_a" / "scene.spz").is_file()
    assert not (root / "scene_a" / "preview.png").exists() and not (root / "scene_a" / "viewer.html").exists()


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
    assert {"structsplat-dl3dv", "structsplat-small", "structsplat-cpu", "structsplat-lite"} <= set(presets)
    assert presets["structsplat-dl3dv"]["weights"].startswith(("missing", "present"))
    from structsplat.models.presets import BUNDLED_DIR

    record = json.loads((BUNDLED_DIR / "structsplat-lite.json").read_text())
    assert presets["structsplat-lite"]["weights"] == (f"bundled ({record['bytes'] / 1e6:.0f} MB, trained "
                                                      f"{record['training']['step']} steps, "
                                                      f"sha256 {record['sha256'][:12]})")
