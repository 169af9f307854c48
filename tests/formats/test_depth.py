"""Depth maps: .npy exactness, 16-bit PNG quantisation and scale, turbo previews."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from structsplat.formats.depth import (
    PNG_MAX,
    DepthFileError,
    colorize_depth,
    decode_depth_png16,
    depth_png_scale,
    encode_depth_png16,
    read_depth_npy,
    read_depth_png16,
    robust_near_far,
    write_depth_maps,
    write_depth_npy,
    write_depth_png16,
    write_depth_preview,
)


def _depth(h: int = 60, w: int = 80, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = (0.5 + 20.0 * rng.random((h, w))).astype(np.float32)
    d[0, 0] = np.nan
    d[0, 1] = np.inf
    d[0, 2] = 0.0
    d[0, 3] = -1.0
    return d


def test_npy_round_trip_is_exact_including_invalid(tmp_path: Path) -> None:
    d = _depth()
    back = read_depth_npy(write_depth_npy(tmp_path / "d.npy", torch.from_numpy(d)))
    assert back.dtype == np.float32 and back.shape == d.shape
    assert np.array_equal(back, d, equal_nan=True)
    assert np.isposinf(back[0, 1])


def test_npy_reader_rejects_wrong_arrays(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", np.zeros((2, 3, 4), np.float32))
    with pytest.raises(DepthFileError, match="2-D float"):
        read_depth_npy(tmp_path / "a.npy")
    np.save(tmp_path / "b.npy", np.zeros((2, 3), np.int32))
    with pytest.raises(DepthFileError, match="2-D float"):
        read_depth_npy(tmp_path / "b.npy")


def test_png16_scale_quantisation_and_invalid(tmp_path: Path) -> None:
    d = _depth(seed=1)
    valid = np.isfinite(d) & (d > 0)
    scale = write_depth_png16(tmp_path / "d.png", d)
    assert scale == pytest.approx(float(d[valid].max()) / PNG_MAX, rel=1e-12)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)  # an independent reader
    assert raw.dtype == np.uint16 and raw.shape == d.shape
    assert raw.max() == PNG_MAX
    assert np.all(raw[~valid] == 0) and np.all(raw[valid] >= 1)
    back = read_depth_png16(tmp_path / "d.png", scale)
    assert back.dtype == np.float32
    assert np.all(np.isnan(back[~valid]))
    err = np.abs(back[valid].astype(np.float64) - d[valid])
    assert err.max() <= scale / 2 + float(d[valid].max()) * 2.0**-23  # + float32 rounding
    assert err.max() > 0  # it really is quantised
    zero = read_depth_png16(tmp_path / "d.png", scale, invalid=0.0)
    assert np.all(zero[~valid] == 0.0)


def test_png16_small_valid_depth_never_becomes_invalid() -> None:
    d = np.array([[1000.0, 1e-6, 0.0]], dtype=np.float32)
    q, scale = encode_depth_png16(d)
    assert q.tolist() == [[PNG_MAX, 1, 0]]
    assert decode_depth_png16(q, scale)[0, 1] == pytest.approx(scale)


def test_png16_explicit_scale_clips_and_validates() -> None:
    q, scale = encode_depth_png16(np.array([[1.0, 1e9]], np.float32), scale=0.001)
    assert scale == 0.001 and q.tolist() == [[1000, PNG_MAX]]
    with pytest.raises(ValueError, match="scale"):
        encode_depth_png16(np.ones((2, 2), np.float32), scale=0.0)
    with pytest.raises(ValueError, match="scale"):
        decode_depth_png16(np.ones((2, 2), np.uint16), scale=float("nan"))


def test_png16_all_invalid_uses_unit_scale(tmp_path: Path) -> None:
    d = np.full((4, 5), np.nan, np.float32)
    assert depth_png_scale(d) == 1.0
    scale = write_depth_png16(tmp_path / "n.png", d)
    assert np.all(np.isnan(read_depth_png16(tmp_path / "n.png", scale)))


def test_png16_reader_rejects_8bit(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(DepthFileError, match="16-bit"):
        read_depth_png16(tmp_path / "rgb.png", 1.0)
    with pytest.raises(DepthFileError, match="cannot be read"):
        read_depth_png16(tmp_path / "missing.png", 1.0)


def test_robust_near_far_ignores_outliers_and_invalid() -> None:
    d = np.linspace(1.0, 2.0, 10000, dtype=np.float32).reshape(100, 100)
    d[0, :10] = 1e6
    d[1, :10] = np.nan
    near, far = robust_near_far(d)
    assert 1.0 < near < 1.05 and 1.95 < far < 2.0
    assert robust_near_far(np.full((3, 3), np.nan, np.float32)) == (0.0, 1.0)
    n, f = robust_near_far(np.full((3, 3), 5.0, np.float32))
    assert n < 5.0 < f


def test_colorize_depth_turbo_near_red_far_blue_invalid_black() -> None:
    d = np.array([[1.0, 2.0, 3.0, np.nan]], np.float32)
    rgb = colorize_depth(d, near=1.0, far=3.0)
    assert rgb.shape == (1, 4, 3) and rgb.dtype == np.uint8
    turbo = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None], cv2.COLORMAP_TURBO)[0, :, ::-1]
    assert rgb[0, 0].tolist() == turbo[255].tolist()  # near: the red end
    assert rgb[0, 2].tolist() == turbo[0].tolist()  # far: the blue end
    assert rgb[0, 0, 0] > rgb[0, 0, 2] and rgb[0, 2, 2] > rgb[0, 2, 0]
    assert rgb[0, 3].tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match="far"):
        colorize_depth(d, near=2.0, far=1.0)


def test_preview_file_and_batch_writer(tmp_path: Path) -> None:
    d = _depth(seed=2)
    near, far = write_depth_preview(tmp_path / "p.png", d)
    assert (near, far) == robust_near_far(d)
    img = cv2.imread(str(tmp_path / "p.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (*d.shape, 3) and img.dtype == np.uint8
    assert np.array_equal(img[..., ::-1], colorize_depth(d, near, far))

    depths = torch.from_numpy(np.stack([_depth(seed=3), _depth(seed=4) * 2]))
    scales = write_depth_maps(tmp_path / "depth", ["v0", "v1"], depths, preview=True)
    assert sorted(p.name for p in (tmp_path / "depth").iterdir()) == [
        "v0.npy", "v0.png", "v0_preview.png", "v1.npy", "v1.png", "v1_preview.png"]
    assert scales["v1"] == pytest.approx(2 * scales["v0"], rel=0.01)
    assert np.array_equal(read_depth_npy(tmp_path / "depth" / "v1.npy"), depths[1].numpy(), equal_nan=True)
    with pytest.raises(ValueError, match="unique"):
        write_depth_maps(tmp_path / "depth", ["a", "a"], depths)


def test_depth_shape_checked() -> None:
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        encode_depth_png16(np.zeros((2, 3, 4), np.float32))
    q, _ = encode_depth_png16(torch.ones(1, 3, 4))  # [1, H, W] is accepted
    assert q.shape == (3, 4)
