"""Scene reading (every camera form, image-folder paths, rescaled intrinsics, order) and annotations."""

from __future__ import annotations

import json
import shutil
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from structsplat.data.scenes import (
    EvalEntry,
    eval_entries_from_json,
    read_eval_annotations,
    read_scene,
    read_train_annotations,
    write_eval_annotations,
)
from structsplat.formats.cameras import CamerasFileError, ViewMeta, write_cameras_json
from structsplat.formats.colmap import write_colmap_text
from structsplat.formats.nerfstudio import write_transforms_json
from structsplat.inputs.frames import FramesError, _encoded_size, image_size, load_image
from structsplat.types import Cameras

REPO = Path(__file__).resolve().parents[2]
DTU = REPO / "tests" / "fixtures" / "scenes" / "dtu_scan24"
FOX = REPO / "examples" / "fox"


def _cameras(s: int, width: int, height: int, seed: int = 0) -> Cameras:
    g = torch.Generator().manual_seed(seed)
    q = torch.nn.functional.normalize(torch.randn(s, 4, generator=g, dtype=torch.float64), dim=1)
    w, x, y, z = q.unbind(1)
    r = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).view(s, 3, 3)
    t = torch.randn(s, 3, 1, generator=g, dtype=torch.float64)
    k = torch.zeros(s, 3, 3, dtype=torch.float64)
    k[:, 0, 0] = 50 + torch.arange(s)
    k[:, 1, 1] = 55 + torch.arange(s)
    k[:, 0, 2], k[:, 1, 2], k[:, 2, 2] = width / 2 + 0.5, height / 2 - 0.5, 1
    return Cameras(torch.cat([r, t], 2).float(), k.float(), width, height,
                   names=[f"frame_{i:05d}" for i in range(1, s + 1)])


def _png(path: Path, h: int, w: int, value: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((h, w, 3), value, np.uint8)
    img[0, 0] = 255
    assert cv2.imwrite(str(path), img)
    return path


def test_dtu_fixture_scene():
    scene = read_scene(DTU)
    doc = json.loads((DTU / "cameras.json").read_text())
    assert scene.name == "dtu_scan24" and len(scene) == 12 and scene.source == DTU / "cameras.json"
    assert [p.name for p in scene.frame_paths] == [f"{v:03d}.png" for v in range(22, 34)]
    assert scene.image_sizes == [(384, 384)] * 12 and not scene.notes
    for i, fr in enumerate(doc["frames"]):
        k = scene.cameras.intrinsics[i].double()
        assert k[0, 0].item() == pytest.approx(fr["fx"], rel=1e-6) and k[1, 2].item() == pytest.approx(fr["cy"], rel=1e-6)
        c2w = scene.cameras.c2w_4x4[i].double()
        assert torch.allclose(c2w, torch.tensor(fr["c2w"], dtype=torch.float64), atol=1e-5)
    # README check: the unit-sphere centre (world origin) lies in front of every camera, inside the image
    p = scene.cameras.intrinsics @ scene.cameras.extrinsics[:, :, 3:]
    z = p[:, 2, 0]
    u, v = p[:, 0, 0] / z, p[:, 1, 0] / z
    assert (z > 0).all() and ((u > 0) & (u < 384) & (v > 0) & (v < 384)).all()
    assert scene.index_of("025.png") == 3 and scene.index_of("images/025.png") == 3 and scene.index_of("025") == 3
    with pytest.raises(KeyError, match="no frame"):
        scene.index_of("999.png")


def test_fox_cameras_json_agrees_with_transforms_json(tmp_path):
    (tmp_path / "fox").mkdir()
    shutil.copy(FOX / "transforms.json", tmp_path / "fox" / "transforms.json")
    (tmp_path / "fox" / "images").symlink_to(FOX / "images")
    with pytest.raises(CamerasFileError, match="distortion"):
        read_scene(tmp_path / "fox")
    ns = read_scene(tmp_path / "fox", allow_distortion=True)
    assert any("distortion ignored" in n for n in ns.notes)
    ours = read_scene(FOX)
    assert [p.name for p in ns.frame_paths] == [p.name for p in ours.frame_paths]
    assert ours.image_sizes == [(640, 360)] * 12 == ns.image_sizes
    assert (ours.cameras.width, ours.cameras.height) == (360, 640)
    assert torch.allclose(ns.cameras.intrinsics, ours.cameras.intrinsics)
    assert torch.allclose(ns.cameras.extrinsics, ours.cameras.extrinsics, atol=1e-5)


def test_image_folder_path_and_downscaled_images(tmp_path):
    cams = _cameras(3, 80, 60)
    write_transforms_json(tmp_path / "transforms.json", cams, [f"images/{n}.png" for n in cams.names])
    for n in cams.names:
        _png(tmp_path / "images_4" / f"{n}.png", 15, 20)
    for scene in (read_scene(tmp_path / "images_4"), read_scene(tmp_path, images="images_4")):
        assert scene.root == tmp_path and scene.name == tmp_path.name
        assert all(p.parent == tmp_path / "images_4" for p in scene.frame_paths)
        assert scene.image_sizes == [(15, 20)] * 3
        assert (scene.cameras.width, scene.cameras.height) == (20, 15)
        want = cams.intrinsics.clone()
        want[:, :2, :] *= 0.25
        want[:, 2, 2] = 1
        assert torch.allclose(scene.cameras.intrinsics, want)
        assert torch.allclose(scene.cameras.extrinsics, cams.extrinsics, atol=1e-6)
        assert any("rescaled" in n for n in scene.notes)
    with pytest.raises(FileNotFoundError, match="no cameras"):
        read_scene(tmp_path / "images_4" / "nothing_here")


def test_structsplat_cameras_json_and_colmap(tmp_path):
    cams = _cameras(2, 32, 24, seed=1)
    a = tmp_path / "ours"
    views = [ViewMeta(n, source_file=f"rgb/{n}.png") for n in cams.names]
    a.mkdir()
    write_cameras_json(a / "cameras.json", cams, views)
    for n in cams.names:
        _png(a / "rgb" / f"{n}.png", 24, 32)
    scene = read_scene(a)
    assert scene.source == a / "cameras.json" and scene.names == cams.names
    assert torch.equal(scene.cameras.intrinsics, cams.intrinsics)
    b = tmp_path / "colmap_scene"
    write_colmap_text(b / "sparse" / "0", cams, image_names=[f"{n}.jpg" for n in cams.names])
    for n in cams.names:
        (b / "images").mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(b / "images" / f"{n}.jpg"), np.zeros((48, 64, 3), np.uint8))
    scene = read_scene(b)
    assert scene.source == b / "sparse" / "0"
    assert scene.image_sizes == [(48, 64)] * 2  # twice the size the model was written for
    assert torch.allclose(scene.cameras.intrinsics[:, :2], 2 * cams.intrinsics[:, :2])
    assert torch.allclose(scene.cameras.extrinsics, cams.extrinsics, atol=1e-6)


def test_frames_form_natural_order_missing_images_and_sizes(tmp_path):
    cams = _cameras(4, 40, 30, seed=2)
    files = ["images/f10.png", "images/f9.png", "images/f100.png", "images/f11.png"]
    sizes = [(30, 40), (30, 40), (60, 80), (30, 40)]
    frames = []
    for i, (f, (h, w)) in enumerate(zip(files, sizes, strict=True)):
        k = cams.intrinsics[i].double()
        frames.append({"file": f, "w": 40, "h": 30, "fx": k[0, 0].item(), "fy": k[1, 1].item(),
                       "cx": k[0, 2].item(), "cy": k[1, 2].item(), "c2w": cams.c2w_4x4[i].double().tolist()})
        if i != 3:
            _png(tmp_path / f, h, w)
    (tmp_path / "cameras.json").write_text(json.dumps({"frames": frames}))
    with pytest.raises(FileNotFoundError, match="1 of 4 frames"):
        read_scene(tmp_path)
    scene = read_scene(tmp_path, skip_missing=True)
    assert [p.name for p in scene.frame_paths] == ["f9.png", "f10.png", "f100.png"]
    assert scene.names == ["f9", "f10", "f100"]
    order = [1, 0, 2]
    assert torch.allclose(scene.cameras.extrinsics, cams.extrinsics[order], atol=1e-6)
    assert scene.image_sizes == [(30, 40), (30, 40), (60, 80)]
    assert torch.allclose(scene.cameras.intrinsics[2, :2], 2 * cams.intrinsics[2, :2])
    assert torch.allclose(scene.cameras.intrinsics[:2], cams.intrinsics[[1, 0]])
    assert (scene.cameras.width, scene.cameras.height) == (40, 30)  # the most common size
    assert any("dropped" in n for n in scene.notes)
    frames[0]["c2w"][0][0] = 2.0
    (tmp_path / "cameras.json").write_text(json.dumps({"frames": frames}))
    with pytest.raises(CamerasFileError, match="frame 0 'c2w' rotation"):
        read_scene(tmp_path, skip_missing=True)


def test_image_size_from_headers_with_exif(tmp_path):
    img = np.zeros((24, 40, 3), np.uint8)
    img[:5, :7] = 200
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    entry = struct.pack(">HHIHH", 0x0112, 3, 1, 6, 0)
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1) + entry + struct.pack(">I", 0)
    payload = b"Exif\x00\x00" + tiff
    data = buf.tobytes()
    rotated = data[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + data[2:]
    (tmp_path / "rot.jpg").write_bytes(rotated)
    (tmp_path / "plain.jpg").write_bytes(data)
    _png(tmp_path / "a.png", 13, 17)
    assert cv2.imwrite(str(tmp_path / "b.bmp"), np.zeros((9, 11, 3), np.uint8))
    # a PNG whose eXIf chunk sits behind 300 KB of text, past the header bytes read first
    png = cv2.imencode(".png", img)[1].tobytes()

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    big = png[:33] + chunk(b"tEXt", b"note\x00" + b"x" * 300_000) + chunk(b"eXIf", tiff) + png[33:]
    (tmp_path / "big.png").write_bytes(big)
    assert image_size(tmp_path / "big.png") == (40, 24)
    for name in ("rot.jpg", "plain.jpg", "a.png", "b.bmp", "big.png"):
        assert image_size(tmp_path / name) == load_image(tmp_path / name).shape[:2], name
    assert image_size(tmp_path / "rot.jpg") == (40, 24)


def _with_exif(jpeg: bytes, orientation: int) -> bytes:
    """The JPEG with an APP1 EXIF segment holding ``orientation`` right after its SOI (before its SOF)."""
    entry = struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0)
    payload = b"Exif\x00\x00MM\x00\x2a" + struct.pack(">IH", 8, 1) + entry + struct.pack(">I", 0)
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]


def test_jpeg_size_progressive_fill_bytes_and_truncated(tmp_path):
    img = np.zeros((24, 40, 3), np.uint8)
    img[:5, :7] = 200
    progressive = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    sof2 = progressive.find(b"\xff\xc2")
    assert sof2 > 0 and b"\xff\xc0" not in progressive[:sof2]  # SOF2, no baseline frame header
    (tmp_path / "prog.jpg").write_bytes(_with_exif(progressive, 6))
    assert image_size(tmp_path / "prog.jpg") == (40, 24) == load_image(tmp_path / "prog.jpg").shape[:2]
    # fill bytes and a marker without a length (TEM) between segments are stepped over
    assert _encoded_size(progressive[:2] + b"\xff\xff\xff\x01" + progressive[2:]) == (24, 40)
    exif = _with_exif(progressive, 6)
    at = exif.find(b"\xff\xc2")
    assert _encoded_size(exif[:at + 9]) == (24, 40)  # the head up to the SOF's size fields is enough
    for cut in (at + 8, at + 3, 20):  # inside the SOF, at its marker, inside the EXIF segment
        assert _encoded_size(exif[:cut]) is None, cut
    (tmp_path / "cut.jpg").write_bytes(exif[:at + 3])
    with pytest.raises(FramesError, match="cut.jpg: the JPEG is truncated"):
        image_size(tmp_path / "cut.jpg")  # no size in the header: decoded, and refused as load_image does
    png = cv2.imencode(".png", img)[1].tobytes()
    assert _encoded_size(png[:24]) == (24, 40) and _encoded_size(png[:20]) is None


def test_eval_annotations_official_form(tmp_path):
    doc = [
        {"path": "data/dl3dv/2K/032dee9f/images_4", "src": ["frame_00001.png", "frame_00010.png"],
         "tar": ["frame_00004.png", "frame_00006.png"]},
        {"path": "data/dl3dv/5K/0a485338/images_4", "src": ["frame_00006.png", "frame_00010.png"],
         "tar": ["frame_00003.png", "frame_00005.png"]},
    ]
    (tmp_path / "eva.json").write_text(json.dumps(doc, indent=4))
    entries = read_eval_annotations(tmp_path / "eva.json")
    assert entries[1] == EvalEntry("data/dl3dv/5K/0a485338/images_4", ("frame_00006.png", "frame_00010.png"),
                                   ("frame_00003.png", "frame_00005.png"))
    assert entries[0].scene_dir("/data") == Path("/data/data/dl3dv/2K/032dee9f/images_4")
    write_eval_annotations(tmp_path / "again.json", entries)
    assert json.loads((tmp_path / "again.json").read_text()) == doc
    keyed = eval_entries_from_json({"sceneA": {"src": ["a.png", "b.png"], "tar": ["c.png"]}})
    assert keyed == [EvalEntry("sceneA", ("a.png", "b.png"), ("c.png",))]
    bad = [
        ({"x": 1}, "entry 'x' must be an object"),
        ([{"path": "p", "src": ["a"], "tar": []}], "'tar' must be a non-empty list"),
        ([{"path": "p", "src": ["a", "b"], "tar": ["b"]}], "both source and target"),
        ([{"path": "", "src": ["a"], "tar": ["b"]}], "'path'"),
        ([{"path": "p", "src": ["a", "a"], "tar": ["b"]}], "repeats"),
        ([], "no entries"),
        ("text", "JSON list"),
    ]
    for value, message in bad:
        with pytest.raises(ValueError, match=message):
            eval_entries_from_json(value)
    (tmp_path / "broken.json").write_text("[{")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_eval_annotations(tmp_path / "broken.json")


def test_train_annotations(tmp_path):
    (tmp_path / "train.json").write_text(json.dumps([{"path": "data/dl3dv/1K/58d4/images_4", "length": 308}]))
    (entry,) = read_train_annotations(tmp_path / "train.json")
    assert entry.path.endswith("images_4") and entry.length == 308
    (tmp_path / "bad.json").write_text(json.dumps([{"path": "x", "length": 0}]))
    with pytest.raises(ValueError, match="entry 0"):
        read_train_annotations(tmp_path / "bad.json")
