"""Training view sampling (official layout, reproducibility) and loading views with GT cameras."""

from __future__ import annotations

import json
import random
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from structsplat.data.sampling import (
    ViewSample,
    load_scene_views,
    sample_training_views,
    step_rng,
    target_offsets,
    views_for_entry,
)
from structsplat.data.scenes import EvalEntry, read_scene
from structsplat.inputs.frames import load_image

REPO = Path(__file__).resolve().parents[2]
DTU = REPO / "tests" / "fixtures" / "scenes" / "dtu_scan24"
FOX = REPO / "examples" / "fox"


def _project(k: torch.Tensor, ext: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Pixels [S, 2] of a world point x [3] in cameras (K [S, 3, 3], [R | t] [S, 3, 4])."""
    p = k.double() @ (ext[:, :, :3].double() @ x.double() + ext[:, :, 3].double())[..., None]
    return p[:, :2, 0] / p[:, 2:, 0]


def test_target_offsets():
    assert target_offsets(10, 4) == (2, 4, 6, 8)
    assert target_offsets(10, 1) == (5,)
    assert target_offsets(7, 2) == (2, 5)  # round(2.33), round(4.67)
    assert target_offsets(3, 0) == ()
    for gap, n in ((5, 4), (9, 8), (13, 4)):
        offs = target_offsets(gap, n)
        assert len(set(offs)) == n and all(0 < o < gap for o in offs)
    with pytest.raises(ValueError, match="cannot hold"):
        target_offsets(4, 4)


def test_official_layout_and_reproducibility():
    for seed in range(20):
        s = sample_training_views(111, rng=seed)
        a, b = s.sources
        assert b - a == 10 and 0 <= a <= 100
        assert s.targets == (a + 2, a + 4, a + 6, a + 8)
        assert s == sample_training_views(111, rng=random.Random(seed))
    starts = {sample_training_views(15, rng=seed).sources[0] for seed in range(200)}
    assert starts == set(range(5))  # every admissible start (0 .. 15 - 11) is drawn


def test_matches_upstream_draw_order():
    # upstream: random.seed(batch_idx); first = random.randint(0, n - span); gap = random.randint(lo, hi)
    for k in (0, 7, 12345):
        random.seed(k)
        first = random.randint(0, 111 - 11)
        gap = random.randint(10, 10)
        s = sample_training_views(111, rng=k)
        assert s.sources == (first, first + gap)


def test_gap_range_more_sources_and_errors():
    for seed in range(30):
        s = sample_training_views(60, gap=(6, 12), num_targets=2, num_sources=3, rng=seed)
        src = s.sources
        assert len(src) == 3 and all(6 <= b - a <= 12 for a, b in zip(src, src[1:], strict=False))
        assert src[0] <= 60 - 25 and src[-1] < 60
        for j in range(2):
            between = [t for t in s.targets if src[j] < t < src[j + 1]]
            assert between == [src[j] + o for o in target_offsets(src[j + 1] - src[j], 2)]
    assert sample_training_views(5, gap=2, num_targets=0, num_sources=3, rng=0).targets == ()
    with pytest.raises(ValueError, match="need 11 frames"):
        sample_training_views(10)
    with pytest.raises(ValueError, match="cannot hold"):
        sample_training_views(100, gap=(4, 10), num_targets=4)
    with pytest.raises(ValueError, match="at least 2"):
        sample_training_views(100, num_sources=1)
    with pytest.raises(ValueError, match="gap range"):
        sample_training_views(100, gap=(12, 10))


def test_view_sample_orders_and_rng():
    s = ViewSample((30, 40), (32, 34, 36, 38))
    assert s.indices == [30, 40, 32, 34, 36, 38]
    assert s.roles == ["source"] * 2 + ["target"] * 4
    assert s.frame_order == [0, 2, 3, 4, 5, 1]
    with pytest.raises(ValueError, match="repeat"):
        ViewSample((1, 2), (2,))
    with pytest.raises(ValueError, match="at least one source"):
        ViewSample(())
    assert step_rng(3, 10).random() == step_rng(3, 10).random()
    assert len({step_rng(3, i).random() for i in range(50)} | {step_rng(4, 0).random()}) == 51


def test_load_views_portrait_fox_transposed_cameras():
    scene = read_scene(FOX)
    sample = ViewSample((0, 6), (2, 4))
    views = load_scene_views(scene, sample)
    assert views.images.shape == (4, 3, 294, 518) and views.transposed and views.rebased
    cams = views.cameras
    assert (cams.width, cams.height) == (518, 294) and cams.roles == sample.roles
    assert cams.names == [scene.names[i] for i in sample.indices] and views.indices == sample.indices
    assert torch.allclose(cams.extrinsics[0], torch.eye(3, 4))
    det = torch.det(cams.extrinsics[:, :, :3].double())
    assert torch.allclose(det, torch.ones(4, dtype=det.dtype), atol=1e-5)
    # inverse of preprocess' mapping back to the original images
    back = views.preprocessed.original_intrinsics(cams.intrinsics)
    assert torch.allclose(back, scene.cameras.intrinsics[sample.indices], rtol=1e-5)
    # a world point seen at (u, v) in an original image is at (v·518/640, u·294/360) in the model image,
    # with the point mirrored (x <-> y) and expressed in the first view's camera frame
    p = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    ext0 = scene.cameras.extrinsics[0].double()
    for x_cam0 in (torch.tensor([0.3, -0.2, 4.0]), torch.tensor([-0.5, 0.4, 6.0])):
        x = ext0[:, :3].T @ (x_cam0.double() - ext0[:, 3])  # world point in front of view 0
        uv = _project(scene.cameras.intrinsics[sample.indices], scene.cameras.extrinsics[sample.indices], x)
        x_model = p @ x_cam0.double()  # mirrored, in the first camera's frame
        uv_model = _project(cams.intrinsics, cams.extrinsics, x_model)
        want = torch.stack([uv[:, 1] * 518 / 640, uv[:, 0] * 294 / 360], dim=1)
        assert torch.allclose(uv_model, want, atol=1e-3)


def test_load_views_square_dtu_and_relative_poses():
    scene = read_scene(DTU)
    views = load_scene_views(scene, [3, 0, 6])
    assert not views.transposed and views.cameras.roles == ["source"] * 3
    k0 = scene.cameras.intrinsics[3].double()
    k = views.cameras.intrinsics[0].double()
    assert k[0, 0].item() == pytest.approx(k0[0, 0].item() * 518 / 384, rel=1e-6)
    assert k[1, 2].item() == pytest.approx(k0[1, 2].item() * 294 / 384, rel=1e-6)
    c2w = scene.cameras.c2w_4x4[[3, 0, 6]].double()
    rel = torch.linalg.inv(c2w[0]) @ c2w
    assert torch.allclose(views.cameras.c2w_4x4.double(), rel, atol=1e-5)
    same = load_scene_views(scene, [3, 0, 6], rebase=False)
    assert torch.allclose(same.cameras.extrinsics, scene.cameras.extrinsics[[3, 0, 6]])
    assert torch.equal(same.images, views.images)
    # the sphere centre still projects inside every model image
    uv = _project(same.cameras.intrinsics, same.cameras.extrinsics, torch.zeros(3))
    assert ((uv[:, 0] > 0) & (uv[:, 0] < 518) & (uv[:, 1] > 0) & (uv[:, 1] < 294)).all()
    with pytest.raises(IndexError, match="out of range"):
        load_scene_views(scene, [0, 12])


def test_views_for_entry():
    scene = read_scene(DTU)
    entry = EvalEntry("dtu_scan24", ("022.png", "025.png"), ("023.png", "024.png"))
    sample = views_for_entry(scene, entry)
    assert sample == ViewSample((0, 3), (1, 2))
    with pytest.raises(KeyError):
        views_for_entry(scene, EvalEntry("dtu_scan24", ("022.png",), ("100.png",)))


def _blob_scene(tmp_path: Path, u0: float, v0: float, h0: int = 60, w0: int = 100):
    """One-frame scene: a Gaussian blob centred at (u0, v0) in pixel-edge coordinates."""
    jj, ii = np.meshgrid(np.arange(w0) + 0.5, np.arange(h0) + 0.5)
    blob = np.exp(-((jj - u0) ** 2 + (ii - v0) ** 2) / (2 * 2.0**2))
    img = np.repeat((blob * 65535).round().astype(np.uint16)[:, :, None], 3, axis=2)
    (tmp_path / "images").mkdir()
    assert cv2.imwrite(str(tmp_path / "images" / "a.png"), img)
    frame = {"file": "images/a.png", "w": w0, "h": h0, "fx": 80.0, "fy": 80.0, "cx": 50.0, "cy": 30.0,
             "c2w": np.eye(4).tolist()}
    (tmp_path / "cameras.json").write_text(json.dumps({"frames": [frame]}))
    return read_scene(tmp_path)


def _centroid(img: torch.Tensor) -> tuple[float, float]:
    g = img[0].double()
    h, w = g.shape
    total = g.sum()
    u = (g.sum(0) * (torch.arange(w, dtype=g.dtype) + 0.5)).sum() / total
    v = (g.sum(1) * (torch.arange(h, dtype=g.dtype) + 0.5)).sum() / total
    return u.item(), v.item()


def test_resample_modes_scale_intrinsics_as_their_pixels_move(tmp_path):
    u0, v0 = 70.3, 20.7
    scene = _blob_scene(tmp_path, u0, v0)
    area = load_scene_views(scene, [0])
    official = load_scene_views(scene, [0], resample="official")
    assert not area.transposed and official.images.shape == (1, 3, 294, 518)
    factors = {"area": (518 / 100, 294 / 60), "official": (517 / 99, 293 / 59)}
    for name, views in (("area", area), ("official", official)):
        ax, ay = factors[name]
        k = views.cameras.intrinsics[0].double()
        assert k[0, 0].item() == pytest.approx(80 * ax) and k[0, 2].item() == pytest.approx(50 * ax)
        assert k[1, 1].item() == pytest.approx(80 * ay) and k[1, 2].item() == pytest.approx(30 * ay)
        u, v = _centroid(views.images[0])
        # the blob is where the scaled K says: pixel-edge coordinates scale by the same factors
        assert u == pytest.approx(u0 * ax, abs=0.15) and v == pytest.approx(v0 * ay, abs=0.15), name
    assert abs(_centroid(area.images[0])[0] - _centroid(official.images[0])[0]) > 2.5
    raw = torch.from_numpy(load_image(scene.frame_paths[0])).permute(2, 0, 1)[None]
    want = F.interpolate(raw, size=(294, 518), mode="bilinear", align_corners=True, antialias=True)
    assert torch.allclose(official.images, want)
    with pytest.raises(ValueError, match="resample"):
        load_scene_views(scene, [0], resample="nearest")
