"""nerfstudio transforms.json and COLMAP text: axes, layout, and conversion back to Cameras."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from random_objects import random_cameras, random_gaussians

from structsplat.formats.cameras import CamerasFileError
from structsplat.formats.colmap import (
    read_colmap_points3d,
    read_colmap_text,
    select_points,
    write_colmap_text,
)
from structsplat.formats.nerfstudio import read_transforms_json, write_transforms_json
from structsplat.types import Cameras


def _identity_cameras(t=(0.0, 0.0, 0.0)) -> Cameras:
    ext = torch.zeros(1, 3, 4)
    ext[0, :, :3] = torch.eye(3)
    ext[0, :, 3] = torch.tensor(t)
    k = torch.tensor([[[400.0, 0.0, 259.0], [0.0, 410.0, 147.0], [0.0, 0.0, 1.0]]])
    return Cameras(ext, k, 518, 294, names=["a"])


# ---- nerfstudio -------------------------------------------------------------------------------


def test_transforms_axes_are_opengl_camera_to_world(tmp_path: Path) -> None:
    # Camera at world (1, 2, 3) looking down world +z (OpenCV identity rotation): w2c t = -C.
    cams = _identity_cameras(t=(-1.0, -2.0, -3.0))
    doc = json.loads(write_transforms_json(tmp_path / "transforms.json", cams).read_text())
    m = np.array(doc["frames"][0]["transform_matrix"])
    # OpenGL camera: x right, y up, z backwards, so its z column points to world -z, y to world -y.
    np.testing.assert_array_equal(m, [[1, 0, 0, 1], [0, -1, 0, 2], [0, 0, -1, 3], [0, 0, 0, 1]])
    assert doc["camera_model"] == "OPENCV"
    assert (doc["w"], doc["h"], doc["fl_x"], doc["fl_y"], doc["cx"], doc["cy"]) == (518, 294, 400, 410, 259, 147)
    assert doc["frames"][0]["file_path"] == "views/a.png"
    assert "scale-free" in doc["structsplat"]["units"]


def test_transforms_general_formula_and_round_trip(tmp_path: Path) -> None:
    cams = random_cameras(5, seed=11, roles=["source", "target", "source", "target", "source"])
    path = write_transforms_json(tmp_path / "transforms.json", cams)
    doc = json.loads(path.read_text())
    c2w_gl = torch.tensor([f["transform_matrix"] for f in doc["frames"]], dtype=torch.float64)
    expected = cams.c2w_4x4.double() @ torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(c2w_gl, expected, atol=1e-6, rtol=0)
    # Different intrinsics per view: written per frame, with w and h.
    assert "fl_x" not in doc and all({"fl_x", "fl_y", "cx", "cy", "w", "h"} <= set(f) for f in doc["frames"])
    assert doc["train_filenames"] == [f"views/{cams.names[i]}.png" for i in (0, 2, 4)]
    assert doc["test_filenames"] == doc["val_filenames"] == [f"views/{cams.names[i]}.png" for i in (1, 3)]
    back, paths = read_transforms_json(path)
    assert torch.equal(back.intrinsics, cams.intrinsics)
    torch.testing.assert_close(back.extrinsics, cams.extrinsics, atol=2e-6, rtol=0)
    assert back.names == cams.names and back.roles == cams.roles
    assert paths == [f"views/{n}.png" for n in cams.names]


def test_transforms_shared_intrinsics_written_once(tmp_path: Path) -> None:
    cams = random_cameras(3, seed=12, shared_k=True)
    doc = json.loads(write_transforms_json(tmp_path / "t.json", cams, ["a.png", "b.png", "c.png"]).read_text())
    assert doc["fl_x"] == float(cams.intrinsics[0, 0, 0])
    assert all("fl_x" not in f for f in doc["frames"])
    assert "train_filenames" not in doc  # no targets: nerfstudio picks its own split
    back, paths = read_transforms_json(tmp_path / "t.json")
    assert torch.equal(back.intrinsics, cams.intrinsics) and paths == ["a.png", "b.png", "c.png"]
    assert back.roles == ["source"] * 3


def _ns_doc(**top) -> dict:
    frame = {"file_path": "images/x_1.png", "transform_matrix": np.eye(4).tolist()}
    return {"w": 200, "h": 100, "frames": [frame, dict(frame, file_path="images/x_2.png")], **top}


def test_transforms_reader_handles_blender_style_and_defaults(tmp_path: Path) -> None:
    p = tmp_path / "transforms.json"
    p.write_text(json.dumps(_ns_doc(camera_angle_x=2 * math.atan(0.5))))
    cams, paths = read_transforms_json(p)
    assert cams.intrinsics[0].tolist() == [[200.0, 0.0, 100.0], [0.0, 200.0, 50.0], [0.0, 0.0, 1.0]]
    assert cams.names == ["x_1", "x_2"] and paths == ["images/x_1.png", "images/x_2.png"]
    # OpenGL identity = camera looking down world -z, so the OpenCV rotation is diag(1, -1, -1).
    assert cams.extrinsics[0, :, :3].tolist() == [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]


@pytest.mark.parametrize(
    ("top", "frame_patch", "match"),
    [
        ({"fl_x": 100.0, "k1": 0.1}, {}, "distortion k1"),
        ({"fl_x": 100.0, "camera_model": "OPENCV_FISHEYE"}, {}, "not a pinhole model"),
        ({}, {}, "neither 'fl_x' nor 'camera_angle_x'"),
        ({"fl_x": 100.0}, {"w": 300}, "frame 1 is 300×100 but frame 0 is 200×100"),
        ({"fl_x": 100.0}, {"transform_matrix": [[1, 0, 0], [0, 1, 0]]}, "frame 1 'transform_matrix' must be 4×4"),
        ({"fl_x": 100.0}, {"transform_matrix": (2 * np.eye(4)).tolist()}, "not orthonormal"),
        ({"fl_x": -1.0}, {}, "focal lengths must be positive"),
        ({"fl_x": 100.0}, {"file_path": 3}, "frame 1 'file_path'"),
    ],
)
def test_transforms_reader_errors(tmp_path: Path, top, frame_patch, match) -> None:
    doc = _ns_doc(**top)
    doc["frames"][1].update(frame_patch)
    p = tmp_path / "transforms.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(CamerasFileError, match=match) as e:
        read_transforms_json(p)
    assert str(e.value).startswith(str(p))


# ---- COLMAP -----------------------------------------------------------------------------------


def _data(path: Path) -> list[str]:
    return [ln for ln in path.read_text().split("\n") if not ln.startswith("#")]


def test_colmap_text_layout(tmp_path: Path) -> None:
    # 90° about z: qvec = (cos 45°, 0, 0, sin 45°) in w, x, y, z.
    ext = torch.tensor([[[0.0, -1.0, 0.0, 0.5], [1.0, 0.0, 0.0, -0.25], [0.0, 0.0, 1.0, 2.0]]])
    k = torch.tensor([[[400.0, 0.0, 259.0], [0.0, 410.0, 147.0], [0.0, 0.0, 1.0]]])
    cams = Cameras(ext, k, 518, 294, names=["v0"])
    out = write_colmap_text(tmp_path / "colmap", cams)
    assert _data(out / "cameras.txt") == ["1 PINHOLE 518 294 400.0 410.0 259.0 147.0", ""]
    lines = _data(out / "images.txt")
    assert lines[1] == "" and lines[2] == ""  # the empty 2D-points line, then the end of the file
    parts = lines[0].split()
    assert parts[0] == "1" and parts[8] == "1" and parts[9] == "v0.png"
    q = [float(x) for x in parts[1:5]]
    assert q == pytest.approx([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], abs=1e-7)
    assert [float(x) for x in parts[5:8]] == [0.5, -0.25, 2.0]
    assert _data(out / "points3D.txt") == [""]


def test_colmap_round_trip_and_camera_sharing(tmp_path: Path) -> None:
    cams = random_cameras(6, seed=13)
    out = write_colmap_text(tmp_path / "a", cams, image_names=[f"img/{n}.jpg" for n in cams.names])
    assert len([ln for ln in _data(out / "cameras.txt") if ln]) == 6
    back, names = read_colmap_text(out)
    assert names == [f"img/{n}.jpg" for n in cams.names] and back.names == cams.names
    assert torch.equal(back.intrinsics, cams.intrinsics)
    assert torch.equal(back.extrinsics[:, :, 3], cams.extrinsics[:, :, 3])
    torch.testing.assert_close(back.extrinsics, cams.extrinsics, atol=1e-6, rtol=0)
    shared = random_cameras(4, seed=14, shared_k=True)
    out = write_colmap_text(tmp_path / "b", shared)
    assert len([ln for ln in _data(out / "cameras.txt") if ln]) == 1
    assert all(ln.split()[8] == "1" for ln in _data(out / "images.txt") if ln)
    back, _ = read_colmap_text(out)
    assert torch.equal(back.intrinsics, shared.intrinsics)


def test_colmap_points_subset_capped_and_coloured(tmp_path: Path) -> None:
    g = random_gaussians(5000, seed=15)
    cams = random_cameras(2, seed=15)
    out = write_colmap_text(tmp_path / "c", cams, g, max_points=700, min_opacity=0.2, seed=3)
    xyz, rgb = read_colmap_points3d(out / "points3D.txt")
    idx = select_points(g, 700, min_opacity=0.2, seed=3)
    assert len(xyz) == len(idx) == 700
    assert torch.all(g.opacities[idx] >= 0.2) and torch.all(idx[1:] > idx[:-1])
    assert np.array_equal(xyz.astype(np.float32), g.means[idx].numpy())  # exact float32 values
    expected = np.rint(np.clip(g.colors[idx].numpy().astype(np.float64), 0, 1) * 255).astype(np.uint8)
    assert np.array_equal(rgb, expected) and rgb.min() == 0 and rgb.max() == 255
    assert torch.equal(select_points(g, 700, min_opacity=0.2, seed=3), idx)  # deterministic
    assert len(select_points(g, 10**6)) == 5000
    header = (out / "points3D.txt").read_text().split("\n")[2]
    assert header == "# Number of points: 700, mean track length: 0"
    wide = replace(g, means=g.means.double() + 1e-12)  # float64 centres come back to the last bit too
    xyz64, _ = read_colmap_points3d(write_colmap_text(tmp_path / "d", cams, wide, max_points=700) / "points3D.txt")
    assert np.array_equal(xyz64, wide.means[select_points(wide, 700)].numpy())


@pytest.mark.parametrize(
    ("camera_line", "match"),
    [
        ("1 SIMPLE_RADIAL 518 294 400 259 147 0.01", "non-zero distortion"),
        ("1 OPENCV_FISHEYE 518 294 400 400 259 147 0 0 0 0", "not supported"),
        ("1 PINHOLE 518 294 400 400 259", "takes 4 parameters"),
        ("1 PINHOLE 518", "expected 'CAMERA_ID MODEL"),
    ],
)
def test_colmap_reader_refuses_unsupported_cameras(tmp_path: Path, camera_line, match) -> None:
    out = write_colmap_text(tmp_path / "m", random_cameras(1, seed=16))
    (out / "cameras.txt").write_text(f"# header\n{camera_line}\n")
    with pytest.raises(CamerasFileError, match=match):
        read_colmap_text(out)


def test_colmap_reader_accepts_simple_models_with_zero_distortion_and_sorts_ids(tmp_path: Path) -> None:
    d = tmp_path / "m"
    d.mkdir()
    (d / "cameras.txt").write_text("2 SIMPLE_RADIAL 64 48 50 32 24 0\n1 SIMPLE_PINHOLE 64 48 60 31.5 23.5\n")
    (d / "images.txt").write_text(
        "# comment\n"
        "7 1 0 0 0 0 0 1 2 b.png\n"
        "10.0 20.0 -1\n"
        "3 0 0 0 1 1 2 3 1 a.png\n"
        "\n"
    )
    cams, names = read_colmap_text(d)
    assert names == ["a.png", "b.png"] and cams.names == ["a", "b"]
    assert cams.intrinsics[0].tolist() == [[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]]
    assert cams.intrinsics[1, 0, 0] == 50.0
    # qvec (0, 0, 0, 1) is 180° about z.
    assert cams.extrinsics[0].tolist() == [[-1.0, 0.0, 0.0, 1.0], [0.0, -1.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0]]
    (d / "images.txt").write_text("1 1 0 0 0 0 0 0 9 a.png\n\n")
    with pytest.raises(CamerasFileError, match="uses camera 9"):
        read_colmap_text(d)


def test_colmap_writer_refuses_names_with_spaces(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="spaces"):
        write_colmap_text(tmp_path / "x", random_cameras(1), image_names=["my image.png"])


def test_distortion_can_be_ignored_explicitly(tmp_path: Path) -> None:
    p = tmp_path / "transforms.json"
    p.write_text(json.dumps(_ns_doc(fl_x=100.0, k1=0.05, p1=0.001, w=200.0)))  # float w as some tools write
    with pytest.raises(CamerasFileError, match="allow_distortion"):
        read_transforms_json(p)
    with pytest.warns(UserWarning, match="distortion ignored"):
        cams, _ = read_transforms_json(p, allow_distortion=True)
    assert cams.width == 200 and cams.intrinsics[0, 0, 0] == 100.0
    out = write_colmap_text(tmp_path / "m", random_cameras(1, seed=17))
    (out / "cameras.txt").write_text("1 OPENCV 518 294 400 401 259 147 0.1 0 0 0\n")
    with pytest.raises(CamerasFileError, match="allow_distortion"):
        read_colmap_text(out)
    with pytest.warns(UserWarning, match="distortion of camera 1 ignored"):
        cams, _ = read_colmap_text(out, allow_distortion=True)
    assert cams.intrinsics[0].tolist() == [[400.0, 0.0, 259.0], [0.0, 401.0, 147.0], [0.0, 0.0, 1.0]]
