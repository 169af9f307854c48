"""Known cameras: nerfstudio, COLMAP (text and binary) and cameras.json read back, matched to images."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from random_objects import random_cameras

from structsplat.cameras.known import KnownCameras, KnownCamerasError, match_known_cameras, read_known_cameras
from structsplat.formats.cameras import ViewMeta, write_cameras_json
from structsplat.formats.colmap import write_colmap_text
from structsplat.formats.nerfstudio import write_transforms_json
from structsplat.types import Cameras

W, H = 518, 294
FILES = ["0001.jpg", "0002.jpg", "0003.jpg", "0004.jpg"]


@pytest.fixture
def cams() -> Cameras:
    return random_cameras(4, seed=7, width=W, height=H)  # random rotations, distinct intrinsics


def _k(cams: Cameras) -> np.ndarray:
    return cams.intrinsics.double().numpy()


def _w2c(cams: Cameras) -> np.ndarray:
    return cams.w2c_4x4.double().numpy()


def _inputs(tmp_path: Path, names=FILES) -> list[Path]:
    return [tmp_path / "photos" / n for n in names]


def _assert_cameras(known: KnownCameras, cams: Cameras, order=range(4)) -> None:
    idx = list(order)
    np.testing.assert_allclose(known.intrinsics, _k(cams)[idx], atol=1e-6, rtol=0)
    np.testing.assert_allclose(known.extrinsics, _w2c(cams)[idx], atol=1e-6, rtol=0)
    assert known.intrinsics.dtype == known.extrinsics.dtype == np.float64


def _assert_error(excinfo: pytest.ExceptionInfo, source: Path | str, *words: str) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg and str(source) in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


def _write_colmap(folder: Path, cams: Cameras, names=FILES) -> Path:
    return write_colmap_text(folder, cams, image_names=list(names))


# ---- reading each format ----------------------------------------------------------------------


def test_nerfstudio_file_and_folder(tmp_path: Path, cams: Cameras) -> None:
    (tmp_path / "scene").mkdir()
    path = write_transforms_json(tmp_path / "scene" / "transforms.json", cams,
                                 [f"images/{n}" for n in FILES])
    for given in (path, tmp_path / "scene"):
        known = read_known_cameras(given)
        assert known.kind == "nerfstudio" and known.source == str(path)
        assert known.names == [f"images/{n}" for n in FILES]
        assert known.sizes == [(W, H)] * 4 and known.distortion == [None] * 4
        _assert_cameras(known, cams)


def test_nerfstudio_per_frame_intrinsics_and_distortion(tmp_path: Path, cams: Cameras) -> None:
    c2w_gl = cams.c2w_4x4.double() @ torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
    k = _k(cams)
    frames = []
    for i in range(4):
        frame = {"file_path": f"./images/{FILES[i]}", "fl_x": k[i, 0, 0], "fl_y": k[i, 1, 1],
                 "cx": k[i, 0, 2], "cy": k[i, 1, 2], "transform_matrix": c2w_gl[i].tolist()}
        if i == 1:
            frame.update(w=640, h=480, k1=-0.1, k2=0.02, p1=0.0, p2=0.001)
        frames.append(frame)
    doc = {"camera_model": "OPENCV", "w": W, "h": H, "k1": 0.0, "k3": 0.005, "frames": frames}
    (tmp_path / "t.json").write_text(json.dumps(doc))
    known = read_known_cameras(tmp_path / "t.json")
    _assert_cameras(known, cams)
    assert known.sizes == [(W, H), (640, 480), (W, H), (W, H)]
    assert known.distortion[0] == {"k3": 0.005}
    assert known.distortion[1] == {"k1": -0.1, "k2": 0.02, "k3": 0.005, "p2": 0.001}


def test_colmap_text_binary_and_folder_forms(tmp_path: Path, cams: Cameras) -> None:
    text = _write_colmap(tmp_path / "scene" / "sparse" / "0", cams)
    (text / "points3D.txt").unlink()  # not needed
    binary = tmp_path / "bin"
    binary.mkdir()
    pycolmap.Reconstruction(_write_colmap(tmp_path / "again", cams)).write_binary(binary)
    assert (binary / "images.bin").is_file() and not (binary / "images.txt").exists()
    for given, source in ((text, text), (tmp_path / "scene", text), (text / "images.txt", text),
                          (binary, binary)):
        known = read_known_cameras(given)
        assert known.kind == "colmap" and known.source == str(source)
        assert known.names == FILES and known.sizes == [(W, H)] * 4 and known.distortion == [None] * 4
        _assert_cameras(known, cams)
    (tmp_path / "plain" / "sparse").mkdir(parents=True)
    _write_colmap(tmp_path / "plain" / "sparse", cams)
    assert read_known_cameras(tmp_path / "plain").source == str(tmp_path / "plain" / "sparse")


def test_colmap_models_and_distortion(tmp_path: Path, cams: Cameras) -> None:
    model = _write_colmap(tmp_path / "m", cams)
    k = _k(cams)
    kl = k.tolist()
    f = [kl[i][0][0] for i in range(4)]
    c = [(kl[i][0][2], kl[i][1][2]) for i in range(4)]
    (model / "cameras.txt").write_text(
        f"1 SIMPLE_PINHOLE {W} {H} {f[0]!r} {c[0][0]!r} {c[0][1]!r}\n"
        f"2 SIMPLE_RADIAL {W} {H} {f[1]!r} {c[1][0]!r} {c[1][1]!r} -0.05\n"
        f"3 RADIAL 640 480 {f[2]!r} {c[2][0]!r} {c[2][1]!r} 0.1 0.0\n"
        f"4 OPENCV {W} {H} {kl[3][0][0]!r} {kl[3][1][1]!r} {c[3][0]!r} {c[3][1]!r} 0.1 -0.2 0.003 0.0\n")
    known = read_known_cameras(model)
    expected = k.copy()
    expected[:3, 1, 1] = expected[:3, 0, 0]  # single-focal models
    np.testing.assert_allclose(known.intrinsics, expected, atol=1e-6, rtol=0)
    np.testing.assert_allclose(known.extrinsics, _w2c(cams), atol=1e-6, rtol=0)
    assert known.sizes == [(W, H), (W, H), (640, 480), (W, H)]
    assert known.distortion == [None, {"k1": -0.05}, {"k1": 0.1}, {"k1": 0.1, "k2": -0.2, "p1": 0.003}]


def test_colmap_unsupported_model_fails(tmp_path: Path, cams: Cameras) -> None:
    model = _write_colmap(tmp_path / "m", cams)
    (model / "cameras.txt").write_text("".join(
        f"{i} OPENCV_FISHEYE {W} {H} 400 400 259 147 0.1 0 0 0\n" for i in range(1, 5)))
    with pytest.raises(KnownCamerasError) as e:
        read_known_cameras(model)
    _assert_error(e, model, "OPENCV_FISHEYE", "PINHOLE")


def test_cameras_json_file_and_folder(tmp_path: Path, cams: Cameras) -> None:
    views = [ViewMeta(n, source_file=f"in/{FILES[i]}") for i, n in enumerate(cams.names[:3])]
    views.append(ViewMeta(cams.names[3]))  # no source file: the view name is used
    (tmp_path / "out").mkdir()
    path = write_cameras_json(tmp_path / "out" / "cameras.json", cams, views)
    for given in (path, tmp_path / "out"):
        known = read_known_cameras(given)
        assert known.kind == "cameras.json" and known.source == str(path)
        assert known.names == [f"in/{n}" for n in FILES[:3]] + [cams.names[3]]
        assert known.sizes == [(W, H)] * 4
        _assert_cameras(known, cams)


# ---- matching ---------------------------------------------------------------------------------


def test_match_follows_input_order(tmp_path: Path, cams: Cameras) -> None:
    known = read_known_cameras(write_transforms_json(tmp_path / "transforms.json", cams,
                                                     [f"images/{n}" for n in FILES]))
    order = [2, 0, 3, 1]
    k, w2c = match_known_cameras(known, _inputs(tmp_path, [FILES[i] for i in order]), [(W, H)] * 4)
    assert k.shape == (4, 3, 3) and w2c.shape == (4, 4, 4)
    np.testing.assert_allclose(k, _k(cams)[order], atol=1e-6, rtol=0)
    np.testing.assert_allclose(w2c, _w2c(cams)[order], atol=1e-6, rtol=0)


def test_match_by_stem_when_extensions_differ(tmp_path: Path, cams: Cameras) -> None:
    known = read_known_cameras(_write_colmap(tmp_path / "m", cams, [n.replace(".jpg", ".png") for n in FILES]))
    k, w2c = match_known_cameras(known, _inputs(tmp_path)[::-1], [(W, H)] * 4)
    np.testing.assert_allclose(k, _k(cams)[::-1], atol=1e-6, rtol=0)
    np.testing.assert_allclose(w2c, _w2c(cams)[::-1], atol=1e-6, rtol=0)
    # cameras.json view names without an extension match by stem too
    known = read_known_cameras(write_cameras_json(tmp_path / "cameras.json", cams))
    k, _ = match_known_cameras(known, _inputs(tmp_path, [f"{n}.jpg" for n in cams.names]), [(W, H)] * 4)
    np.testing.assert_allclose(k, _k(cams), atol=1e-6, rtol=0)


def test_match_errors(tmp_path: Path, cams: Cameras) -> None:
    path = write_transforms_json(tmp_path / "transforms.json", cams, [f"images/{n}" for n in FILES])
    known = read_known_cameras(path)
    with pytest.raises(KnownCamerasError) as e:  # an image without a camera
        match_known_cameras(known, _inputs(tmp_path, FILES + ["0005.jpg"]), [(W, H)] * 5)
    _assert_error(e, path, "no camera for 1 of 5", "0005.jpg")
    with pytest.raises(KnownCamerasError) as e:  # a camera without an image
        match_known_cameras(known, _inputs(tmp_path, FILES[:2]), [(W, H)] * 2)
    _assert_error(e, path, "2 of 4 cameras", "images/0003.jpg", "images/0004.jpg")
    sizes = [(W, H), (W, H), (W + 2, H), (W, H)]
    with pytest.raises(KnownCamerasError) as e:  # a size mismatch
        match_known_cameras(known, _inputs(tmp_path), sizes)
    _assert_error(e, path, str(_inputs(tmp_path)[2]), f"{W + 2}×{H}", f"{W}×{H}")
    ambiguous = write_transforms_json(tmp_path / "amb.json", cams,
                                      ["a/0001.jpg", "b/0001.jpg", "0003.jpg", "0004.jpg"])
    with pytest.raises(KnownCamerasError) as e:  # two cameras with the same basename
        match_known_cameras(read_known_cameras(ambiguous), _inputs(tmp_path, ["0001.jpg", "0003.jpg",
                                                                              "0004.jpg"]), [(W, H)] * 3)
    _assert_error(e, ambiguous, "a/0001.jpg", "b/0001.jpg", "ambiguous")
    with pytest.raises(KnownCamerasError) as e:  # two images on one camera
        match_known_cameras(known, _inputs(tmp_path, FILES + ["0001.png"]), [(W, H)] * 5)
    _assert_error(e, path, "0001.png", "both match")


def test_many_missing_names_are_capped(tmp_path: Path, cams: Cameras) -> None:
    known = read_known_cameras(_write_colmap(tmp_path / "m", cams))
    names = [f"x{i}.jpg" for i in range(6)]
    with pytest.raises(KnownCamerasError) as e:
        match_known_cameras(known, _inputs(tmp_path, names), [(W, H)] * 6)
    msg = _assert_error(e, tmp_path / "m", "no camera for 6 of 6", "x0.jpg, x1.jpg, x2.jpg and 3 more")
    assert "x3.jpg" not in msg


# ---- unreadable and malformed files -----------------------------------------------------------


@pytest.mark.parametrize("text,words", [
    ('{"frames": [', "not valid JSON"),
    ("[1, 2]", "JSON object"),
    ('{"hello": 1}', "neither"),
    ('{"frames": [{"file_path": "a.jpg", "fl_x": 400, "w": 10, "h": 10}]}', "transform_matrix"),
    ('{"frames": [{"file_path": "a.jpg", "transform_matrix": [[1, 0, 0, 0]]}]}', "positive integer"),
    ('{"format": "structsplat.cameras", "format_version": 1}', "conventions"),
])
def test_malformed_json(tmp_path: Path, text: str, words: str) -> None:
    path = tmp_path / "cams.json"
    path.write_text(text)
    with pytest.raises(KnownCamerasError) as e:
        read_known_cameras(path)
    _assert_error(e, path, words)


def test_bad_paths_and_models(tmp_path: Path, cams: Cameras) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(KnownCamerasError) as e:
        read_known_cameras(tmp_path / "empty")
    _assert_error(e, tmp_path / "empty", "transforms.json", "cameras.txt", "sparse/0")
    with pytest.raises(KnownCamerasError) as e:
        read_known_cameras(tmp_path / "nope")
    _assert_error(e, tmp_path / "nope", "no such file")
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(KnownCamerasError) as e:
        read_known_cameras(tmp_path / "bin.json")
    _assert_error(e, tmp_path / "bin.json", "UTF-8")
    model = _write_colmap(tmp_path / "m", cams)
    (model / "images.txt").write_text("1 1 0 0 0 x 0 0 1 a.jpg\n\n")
    with pytest.raises(KnownCamerasError) as e:
        read_known_cameras(model)
    _assert_error(e, model, "COLMAP text model")
    (model / "images.txt").write_text("1 1 0 0 0 0 0 0 9 a.jpg\n\n")  # unknown camera id
    with pytest.raises(KnownCamerasError) as e:
        read_known_cameras(model)
    _assert_error(e, model, "COLMAP text model")
    binary = tmp_path / "b"
    binary.mkdir()
    (binary / "cameras.bin").write_bytes(b"\xff" * 20)
    (binary / "images.bin").write_bytes(b"\x00" * 3)
    with pytest.raises(KnownCamerasError) as e:
        read_known_cameras(binary)
    _assert_error(e, binary, "COLMAP binary model")
