"""End to end through the CLI: every input kind, every output file, the JSON summary."""

import json

import av
import numpy as np
import torch
from plyfile import PlyData
from typer.testing import CliRunner

from structsplat.formats.cameras import read_cameras_json
from structsplat.formats.colmap import read_colmap_text
from structsplat.formats.depth import read_depth_npy, read_depth_png16
from structsplat.formats.nerfstudio import read_transforms_json
from structsplat.formats.ply import read_ply
from structsplat_cli.app import app

runner = CliRunner()


def _run(*args):
    return runner.invoke(app, ["reconstruct", *map(str, args)])


def test_folder_to_every_output(tmp_path, fox, small_checkpoint):
    out = tmp_path / "fox"
    result = _run(fox, "--out", out, "--model", small_checkpoint, "--frames", 6, "--json", "--depth-video")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["gaussians"] == 2 * 7 * 56 * 98
    assert summary["transposed"] is True  # the fox photos are portrait
    for name in ("gaussians.ply", "cameras.json", "transforms.json", "report.json", "flythrough.mp4",
                 "colmap/cameras.txt", "colmap/images.txt", "colmap/points3D.txt"):
        assert (out / name).is_file(), name
    views = summary["views"]
    for v in views:
        for suffix in (".npy", ".png", "_preview.png"):
            assert (out / "depth" / f"{v}{suffix}").is_file()
        assert (out / "views" / f"{v}.png").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left

    cams, meta = read_cameras_json(out / "cameras.json")
    assert (cams.width, cams.height) == (56, 98)  # back in portrait orientation
    assert cams.names == views
    ply = PlyData.read(str(out / "gaussians.ply"))
    assert ply["vertex"].count == summary["gaussians"]
    g = read_ply(out / "gaussians.ply")
    assert torch.isfinite(g.means).all()
    tcams, paths = read_transforms_json(out / "transforms.json")
    assert torch.allclose(tcams.extrinsics, cams.extrinsics, atol=1e-5)
    assert paths == [f"views/{v}.png" for v in views]
    ccams, names = read_colmap_text(out / "colmap")
    assert torch.allclose(ccams.extrinsics, cams.extrinsics, atol=1e-5)
    depth = read_depth_npy(out / "depth" / f"{views[0]}.npy")
    assert depth.shape == (98, 56)
    scale = next(v.depth_png_scale for v in meta.views if v.name == views[0])
    png = read_depth_png16(out / "depth" / f"{views[0]}.png", scale)
    assert np.allclose(png, depth, rtol=1e-3, atol=2 * scale)
    with av.open(str(out / "flythrough.mp4")) as container:
        stream = container.streams.video[0]
        frames = list(container.decode(stream))
    assert len(frames) == 6
    assert stream.codec_context.name == "h264"
    # views under 200 px on the shorter side: a whole multiple (56 -> 224, factor 4), RGB beside depth
    assert (frames[0].width, frames[0].height) == (2 * 4 * 56, 4 * 98)
    report = json.loads((out / "report.json").read_text())
    assert [f["name"] for f in report["frames"]] == views
    assert all(f["reason"] for f in report["frames"])
    assert report["weights"]["model"]["sha256"] and report["versions"]["torch"]
    assert set(report["timings"]) >= {"decode", "inference", "write", "flythrough"}


def test_video_input_with_sharp_sampling_and_pruning(tmp_path, apple_clip, small_checkpoint):
    out = tmp_path / "apple"
    result = _run(apple_clip, "--out", out, "--model", small_checkpoint, "--views", 3, "--strategy", "sharp",
                  "--no-flythrough", "--no-colmap", "--max-gaussians", 5000, "--border", 2, "--quiet")
    assert result.exit_code == 0, result.output
    assert not (out / "flythrough.mp4").exists() and not (out / "colmap").exists()
    report = json.loads((out / "report.json").read_text())
    assert len(report["frames"]) == 3
    assert all("sharp" in f["reason"] for f in report["frames"])
    assert report["counts"]["gaussians"] == 5000
    assert report["transposed"] is False


def test_existing_output_needs_force(tmp_path, fox, small_checkpoint):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "precious.txt").write_text("user data")
    result = _run(fox, "--out", out, "--model", small_checkpoint, "--no-flythrough")
    assert result.exit_code == 2
    assert "output folder exists; pass --force" in result.stderr
    assert (out / "precious.txt").read_text() == "user data"
    result = _run(fox, "--out", out, "--model", small_checkpoint, "--no-flythrough", "--force", "--quiet")
    assert result.exit_code == 0, result.output
    assert not (out / "precious.txt").exists() and (out / "gaussians.ply").is_file()


def test_rerun_recording_holds_views_cameras_gaussians_and_flythrough(tmp_path, fox, small_checkpoint):
    import rerun as rr

    out = tmp_path / "rr"
    result = _run(fox, "--out", out, "--model", small_checkpoint, "--frames", 4, "--rerun", "save", "--quiet")
    assert result.exit_code == 0, result.output
    reader = rr.chunk.RrdReader(out / "scene.rrd")
    reader.store()  # complete file (footer written before the rename)
    entities: dict[str, set] = {}
    frames = set()
    for chunk in reader.stream():
        rb = chunk.to_record_batch()
        entities.setdefault(chunk.entity_path, set()).update(n for n in rb.schema.names if ":" in n)
        if chunk.entity_path == "/world/flythrough" and "frame" in rb.schema.names:
            frames.update(rb.column("frame").to_pylist())
    cams, _ = read_cameras_json(out / "cameras.json")
    for name in cams.names:
        path = "/world/cameras/" + rr.escape_entity_path_part(name)
        assert any("Pinhole" in c for c in entities[path])
        assert any("Transform3D" in c for c in entities[path])
        assert any("Image" in c for c in entities[path + "/image"])
        assert any("DepthImage" in c for c in entities[path + "/depth"])
    assert any("Points3D" in c for c in entities["/world/gaussians/points"])
    assert any("Ellipsoids3D" in c for c in entities["/world/gaussians/ellipsoids"])
    assert frames == {0, 1, 2, 3}
    report = json.loads((out / "report.json").read_text())
    assert report["outputs"]["rerun"] == "scene.rrd"


def test_glob_list_file_and_bf16(tmp_path, fox, small_checkpoint):
    names = sorted(p.name for p in fox.iterdir())
    result = _run(f"{fox}/00[12]*.jpg", "--out", tmp_path / "g", "--model", small_checkpoint, "--no-flythrough",
                  "--json")
    assert result.exit_code == 0, result.output
    chosen = json.loads(result.stdout)["views"]
    assert all(n[:3] in ("001", "002") for n in chosen)
    listing = tmp_path / "shots.txt"
    listing.write_text(f"{fox / names[3]}\n{fox / names[7]}\n")
    result = _run(listing, "--out", tmp_path / "l", "--model", small_checkpoint, "--no-flythrough", "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["views"] == [names[3][:-4], names[7][:-4]]
    result = _run(listing, "--out", tmp_path / "b", "--model", small_checkpoint, "--no-flythrough", "--json",
                  "--dtype", "bf16")
    assert result.exit_code == 0, result.output
    fp32 = read_ply(tmp_path / "l" / "gaussians.ply")
    bf16 = read_ply(tmp_path / "b" / "gaussians.ply")
    assert json.loads((tmp_path / "b" / "report.json").read_text())["settings"]["dtype"] == "bfloat16"
    # the same scene, at bf16 precision: positions agree to a few percent of the scene's extent
    extent = (fp32.means.max(0).values - fp32.means.min(0).values).norm()
    assert (fp32.means - bf16.means).norm(dim=1).median() < 0.05 * extent
