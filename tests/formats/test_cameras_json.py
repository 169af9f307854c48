"""cameras.json: exact round trip, content, validation messages, and scene-folder loading."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch
from random_objects import random_cameras

from structsplat.formats.cameras import (
    CONVENTIONS,
    CamerasFileError,
    ViewMeta,
    cameras_to_json,
    read_cameras_json,
    read_scene_cameras,
    write_cameras_json,
)
from structsplat.formats.colmap import write_colmap_text
from structsplat.formats.nerfstudio import write_transforms_json


def _views(cams) -> list[ViewMeta]:
    return [ViewMeta(name, source_file="input/clip.mp4", frame_index=10 * i,
                     depth_png_scale=1e-4 * (i + 1) if i % 2 == 0 else None)
            for i, name in enumerate(cams.names)]


def test_round_trip_is_exact(tmp_path: Path) -> None:
    cams = random_cameras(4, seed=1, roles=["source", "target", "target", "source"])
    views = _views(cams)
    path = write_cameras_json(tmp_path / "cameras.json", cams, views, model_id="structsplat-official",
                              weights_id="hf://DazzlingSun/structsplat")
    back, meta = read_cameras_json(path)
    assert torch.equal(back.extrinsics, cams.extrinsics)
    assert torch.equal(back.intrinsics, cams.intrinsics)
    assert (back.width, back.height, back.names, back.roles) == (cams.width, cams.height, cams.names, cams.roles)
    assert meta.views == views
    assert (meta.model_id, meta.weights_id, meta.format_version) == (
        "structsplat-official", "hf://DazzlingSun/structsplat", 1)
    assert meta.conventions == CONVENTIONS


def test_file_content_states_everything(tmp_path: Path) -> None:
    cams = random_cameras(2, seed=2)
    doc = json.loads(write_cameras_json(tmp_path / "c.json", cams, _views(cams), model_id="m",
                                        weights_id="w").read_text())
    assert doc["format"] == "structsplat.cameras" and doc["format_version"] == 1
    conv = doc["conventions"]
    assert conv["axes"] == "opencv" and conv["quaternion_order"] == "wxyz"
    assert "scale-free" in conv["units"] and "world-to-camera" in conv["w2c"]
    v = doc["views"][0]
    assert set(v) == {"name", "source_file", "frame_index", "role", "width", "height", "K", "w2c", "c2w",
                      "qvec_w2c", "depth_png_scale"}
    assert "depth_png_scale" not in doc["views"][1]
    w2c, c2w = torch.tensor(v["w2c"], dtype=torch.float64), torch.tensor(v["c2w"], dtype=torch.float64)
    torch.testing.assert_close(w2c @ c2w, torch.eye(4, dtype=torch.float64), atol=1e-6, rtol=0)
    assert w2c[:3].float().tolist() == cams.extrinsics[0].tolist()
    q = torch.tensor(v["qvec_w2c"])
    assert q[0] >= 0 and abs(q.norm() - 1) < 1e-6
    assert v["K"] == cams.intrinsics[0].double().tolist()


def test_defaults_without_metadata(tmp_path: Path) -> None:
    cams = random_cameras(3, seed=3)
    back, meta = read_cameras_json(write_cameras_json(tmp_path / "c.json", cams))
    assert [v.name for v in meta.views] == cams.names
    assert all(v.source_file is None and v.frame_index is None and v.depth_png_scale is None
               for v in meta.views)
    assert meta.model_id is None and meta.weights_id is None


def test_writer_rejects_mismatched_metadata(tmp_path: Path) -> None:
    cams = random_cameras(2, seed=4)
    with pytest.raises(ValueError, match="named"):
        write_cameras_json(tmp_path / "c.json", cams, [ViewMeta("a"), ViewMeta("b")])
    with pytest.raises(ValueError, match="1 ViewMeta for 2"):
        write_cameras_json(tmp_path / "c.json", cams, [ViewMeta(cams.names[0])])
    assert list(tmp_path.iterdir()) == []


def _set(doc, keys, value):
    node = doc
    for k in keys[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value


_DELETE = object()

CASES = [
    (("views", 2, "K"), [[1.0, 0.0, 2.0], [0.0, 1.0, 2.0]], "view 2 'K' must be 3×3"),
    (("views", 1, "K"), [[0.0, 0.0, 2.0], [0.0, 1.0, 2.0], [0.0, 0.0, 1.0]], "view 1 'K' must have positive focal"),
    (("views", 1, "K"), [[1.0, 0.5, 2.0], [0.0, 1.0, 2.0], [0.0, 0.0, 1.0]], "view 1 'K' must be [[fx, 0, cx]"),
    (("views", 0, "w2c"), [[1.0, 0, 0, 0]] * 4, "view 0 'w2c' last row must be [0, 0, 0, 1]"),
    (("views", 0, "w2c"), [[2.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]],
     "view 0 'w2c' rotation is not a rotation matrix"),
    (("views", 0, "w2c"), [[-1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]],
     "view 0 'w2c' rotation is not a rotation matrix"),
    (("views", 1, "c2w"), [[1.0, 0, 0, 5], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]],
     "view 1 'c2w' is not the inverse of 'w2c'"),
    (("views", 1, "w2c", 0, 3), float("nan"), "view 1 'w2c' must hold finite numbers"),
    (("views", 1, "w2c", 0, 3), "1.0", "view 1 'w2c' must hold finite numbers"),
    (("views", 2, "role"), "train", "view 2 'role' must be 'source' or 'target'"),
    (("views", 2, "width"), 100, "view 2 is 100×294 but the file says 518×294"),
    (("views", 2, "height"), 0, "view 2 'height' must be an integer >= 1"),
    (("views", 1, "name"), "frame_0000", "view 1 'name' 'frame_0000' repeats view 0"),
    (("views", 1, "name"), "", "view 1 'name' must be a non-empty string"),
    (("views", 0, "frame_index"), -1, "view 0 'frame_index' must be an integer >= 0"),
    (("views", 0, "depth_png_scale"), -2.0, "view 0 'depth_png_scale' must be a positive number"),
    (("views", 0, "qvec_w2c"), "xyzw", "view 0 'qvec_w2c' must be 4 numbers [w, x, y, z]"),
    (("views", 0, "K"), _DELETE, "view 0 lacks 'K'"),
    (("views",), [], "'views' must be a non-empty list"),
    (("format_version",), 2, "unsupported format_version 2"),
    (("format",), "something", "'format' must be 'structsplat.cameras'"),
    (("conventions", "axes"), "opengl", "conventions.axes is 'opengl'; only 'opencv' is supported"),
    (("conventions", "quaternion_order"), "xyzw", "conventions.quaternion_order is 'xyzw'"),
    (("conventions",), _DELETE, "lacks the 'conventions' object"),
    (("model_id",), 3, "'model_id' must be a string"),
]


@pytest.mark.parametrize(("keys", "value", "message"), CASES, ids=[c[2][:40] for c in CASES])
def test_validation_errors_name_file_and_problem(tmp_path: Path, keys, value, message) -> None:
    cams = random_cameras(3, seed=5)
    doc = cameras_to_json(cams, _views(cams), model_id="m", weights_id="w")
    bad = copy.deepcopy(doc)
    _set(bad, keys, value)
    path = tmp_path / "cameras.json"
    path.write_text(json.dumps(bad))
    with pytest.raises(CamerasFileError) as e:
        read_cameras_json(path)
    assert isinstance(e.value, ValueError)
    assert str(e.value).startswith(f"{path}: ")
    assert message in str(e.value), str(e.value)


def test_quaternion_in_wrong_order_is_detected(tmp_path: Path) -> None:
    cams = random_cameras(2, seed=6)
    doc = cameras_to_json(cams)
    w, x, y, z = doc["views"][1]["qvec_w2c"]
    doc["views"][1]["qvec_w2c"] = [x, y, z, w]
    path = tmp_path / "cameras.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(CamerasFileError, match="view 1 'qvec_w2c' does not match"):
        read_cameras_json(path)


def test_invalid_json_reports_position(tmp_path: Path) -> None:
    path = tmp_path / "cameras.json"
    path.write_text('{"format": "structsplat.cameras",\n  "views": [}')
    with pytest.raises(CamerasFileError, match=r"cameras.json: not valid JSON: .* line 2"):
        read_cameras_json(path)
    path.write_text("[1, 2]")
    with pytest.raises(CamerasFileError, match="top level must be a JSON object"):
        read_cameras_json(path)


def test_scene_folder_loads_from_each_format(tmp_path: Path) -> None:
    cams = random_cameras(3, seed=7, shared_k=True, roles=["source", "source", "target"])
    a = tmp_path / "ours"
    a.mkdir()
    write_cameras_json(a / "cameras.json", cams, [ViewMeta(n, source_file=f"src/{n}.jpg") for n in cams.names])
    (a / "views").mkdir()
    (a / "views" / f"{cams.names[0]}.png").write_bytes(b"")
    s = read_scene_cameras(a)
    assert torch.equal(s.cameras.extrinsics, cams.extrinsics) and s.source == a / "cameras.json"
    assert s.image_paths[0] == a / "views" / f"{cams.names[0]}.png"
    assert s.image_paths[1] == a / "src" / f"{cams.names[1]}.jpg"

    b = tmp_path / "ns"
    b.mkdir()
    write_transforms_json(b / "transforms.json", cams, [f"images/{n}.jpg" for n in cams.names])
    s = read_scene_cameras(b)
    assert s.cameras.roles == cams.roles and s.image_paths[2] == b / "images" / f"{cams.names[2]}.jpg"
    torch.testing.assert_close(s.cameras.extrinsics, cams.extrinsics, atol=2e-6, rtol=0)

    c = tmp_path / "colmap_scene"
    write_colmap_text(c / "sparse" / "0", cams, image_names=[f"{n}.jpg" for n in cams.names])
    s = read_scene_cameras(c)
    assert s.source == c / "sparse" / "0" / "images.txt"
    assert s.image_paths[1] == c / "images" / f"{cams.names[1]}.jpg"
    torch.testing.assert_close(s.cameras.extrinsics, cams.extrinsics, atol=2e-6, rtol=0)
    assert torch.equal(s.cameras.intrinsics, cams.intrinsics)

    with pytest.raises(FileNotFoundError, match="no cameras.json, transforms.json or COLMAP"):
        read_scene_cameras(tmp_path / "ours" / "views")
