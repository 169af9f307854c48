"""The ``rasterize`` interface: dispatch, modes, background, meta, errors, probes."""

from __future__ import annotations

import importlib.util

import pytest
import torch
from raster_helpers import get_scene, random_scene, scene_args

from structsplat.render import RasterMeta, backend_status, rasterize, resolve_backend
from structsplat.render.gsplat_backend import GsplatUnavailableError

HAS_GSPLAT = torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


def _tiny():
    return scene_args(get_scene("tiny"))


def test_auto_picks_cpu_here_and_meta_says_so():
    ins, vm, K, W, H = _tiny()
    r, a, meta = rasterize(*ins, vm, K, W, H)
    assert isinstance(meta, RasterMeta)
    expected = "gsplat" if HAS_GSPLAT and ins[0].is_cuda else "cpu"
    assert meta.backend == expected == resolve_backend("auto", ins[0].device)
    assert r.shape == (1, H, W, 3) and a.shape == (1, H, W, 1)
    assert meta.radii.shape == (1, 8, 2) and meta.means2d.shape == (1, 8, 2)
    assert meta.depths.shape == (1, 8) and meta.conics.shape == (1, 8, 3)
    assert meta.n_isects == int(get_scene("tiny")["n_isects"])
    assert meta.visible.all()


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_modes_are_consistent(backend):
    ins, vm, K, W, H = _tiny()
    with torch.no_grad():
        rgbd, a, _ = rasterize(*ins, vm, K, W, H, mode="RGB+D", backend=backend)
        rgbed, a2, _ = rasterize(*ins, vm, K, W, H, mode="RGB+ED", backend=backend)
        d, _, _ = rasterize(*ins, vm, K, W, H, mode="D", backend=backend)
        ed, _, _ = rasterize(*ins, vm, K, W, H, mode="ED", backend=backend)
        rgb, _, _ = rasterize(*ins, vm, K, W, H, mode="RGB", backend=backend)
    assert rgbd.shape[-1] == 4 and d.shape[-1] == 1 and ed.shape[-1] == 1 and rgb.shape[-1] == 3
    assert torch.equal(a, a2)
    assert torch.allclose(rgb, rgbd[..., :3]) and torch.allclose(d, rgbd[..., 3:])
    assert torch.allclose(ed, d / a.clamp_min(1e-10), rtol=1e-6, atol=1e-6)
    assert torch.allclose(rgbed[..., 3:], ed, rtol=1e-6, atol=1e-6)
    covered = a[..., 0] > 0.5
    assert bool(((ed[..., 0][covered] > 2.0) & (ed[..., 0][covered] < 4.5)).all())  # depths of the scene


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_background_goes_on_colour_channels_only(backend):
    ins, vm, K, W, H = _tiny()
    bg = torch.tensor([0.2, 0.5, 0.9])
    with torch.no_grad():
        plain, a, _ = rasterize(*ins, vm, K, W, H, mode="RGB+ED", backend=backend)
        withbg, a2, _ = rasterize(*ins, vm, K, W, H, mode="RGB+ED", background=bg, backend=backend)
        percam, _, _ = rasterize(*ins, vm, K, W, H, mode="RGB+ED", background=bg[None], backend=backend)
    assert torch.equal(a, a2)
    assert torch.allclose(withbg[..., :3], plain[..., :3] + (1 - a) * bg)
    assert torch.equal(withbg[..., 3], plain[..., 3])
    assert torch.equal(withbg, percam)
    empty = a[..., 0] == 0
    assert empty.any() and torch.allclose(withbg[..., :3][empty], bg.expand(int(empty.sum()), 3))


def test_cpu_partial_gradients_and_dtype():
    ins, vm, K = random_scene(11, ["bulk"] * 4, 24, 20, dtype=torch.float32)
    colors = ins[4].clone().requires_grad_(True)
    r, a, _ = rasterize(ins[0], ins[1], ins[2], ins[3], colors, vm, K, 24, 20, backend="cpu")
    assert r.dtype == torch.float32 and r.requires_grad
    r.sum().backward()
    assert colors.grad is not None and colors.grad.abs().sum() > 0
    # d(sum of colour)/d colour_i = total weight of Gaussian i, which is in [0, pixels]
    assert bool((colors.grad >= 0).all())


def test_errors_are_clear():
    ins, vm, K, W, H = _tiny()
    with pytest.raises(ValueError, match="mode"):
        rasterize(*ins, vm, K, W, H, mode="RGBA")
    with pytest.raises(ValueError, match="backend"):
        rasterize(*ins, vm, K, W, H, backend="vulkan")
    with pytest.raises(ValueError, match="quats"):
        rasterize(ins[0], ins[1][:, :3], *ins[2:], vm, K, W, H)
    with pytest.raises(ValueError, match="viewmats"):
        rasterize(*ins, vm.clone().requires_grad_(True), K, W, H, backend="cpu")


@pytest.mark.skipif(HAS_GSPLAT, reason="gsplat is usable on this machine")
def test_gsplat_without_cuda_raises():
    ins, vm, K, W, H = _tiny()
    with pytest.raises(GsplatUnavailableError, match="CUDA|gsplat"):
        rasterize(*ins, vm, K, W, H, backend="gsplat")


@pytest.mark.gpu
@pytest.mark.skipif(not HAS_GSPLAT, reason="needs CUDA and gsplat")
def test_gsplat_matches_fixture_on_gpu():
    from raster_helpers import image_diffs

    s = get_scene("small")
    ins, vm, K, W, H = scene_args(s)
    ins = [t.cuda() for t in ins]
    r, a, meta = rasterize(*ins, vm.cuda(), K.cuda(), W, H, mode="RGB+ED", backend="gsplat")
    assert meta.backend == "gsplat"
    image_diffs(s, r.cpu(), a.cpu(), None)


def test_backend_status_lists_all_three():
    names = [b.name for b in backend_status()]
    assert names == ["gsplat", "cpu", "torch"]
    status = {b.name: b for b in backend_status()}
    assert status["torch"].usable and status["cpu"].usable


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_empty_and_all_culled_scenes(backend):
    vm = torch.eye(4)[None]
    K = torch.tensor([[[20.0, 0, 10], [0, 20, 8], [0, 0, 1]]])
    z = torch.zeros(0, 3)
    r, a, meta = rasterize(
        z, torch.zeros(0, 4), z, torch.zeros(0), z, vm, K, 20, 16, mode="RGB+ED", backend=backend
    )
    assert r.shape == (1, 16, 20, 4) and float(r.abs().sum()) == 0.0 and meta.n_isects == 0
    behind = [torch.tensor([[0, 0, -1.0]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.1)]
    leaves = [t.requires_grad_(True) for t in (*behind, torch.tensor([0.5]), torch.rand(1, 3))]
    r, a, meta = rasterize(*leaves, vm, K, 20, 16, mode="RGB+ED", backend=backend)
    (r.sum() + a.sum()).backward()
    assert float(a.detach().sum()) == 0.0 and not meta.visible.any()
    assert all(t.grad is not None and float(t.grad.abs().sum()) == 0.0 for t in leaves)


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_background_gradient(backend):
    ins, vm, K, W, H = _tiny()
    bg = torch.tensor([0.1, 0.2, 0.3], requires_grad=True)
    r, a, _ = rasterize(*ins, vm, K, W, H, mode="RGB", background=bg, backend=backend)
    r.sum().backward()
    assert torch.allclose(bg.grad, (1 - a.detach()).sum().expand(3), rtol=1e-5)


def test_any_number_of_feature_channels():
    ins, vm, K = random_scene(4, ["bulk"] * 6, 26, 19)
    g = torch.Generator().manual_seed(1)
    for d in (1, 5):
        feats = torch.randn(ins[0].shape[0], d, generator=g, dtype=torch.float64)
        out = {}
        for backend in ("torch", "cpu"):
            f = feats.clone().requires_grad_(True)
            r, a, _ = rasterize(*ins[:4], f, vm, K, 26, 19, mode="RGB+D", backend=backend)
            (r * torch.arange(d + 1, dtype=r.dtype)).sum().backward()
            out[backend] = (r.detach(), f.grad)
        assert out["cpu"][0].shape == (2, 19, 26, d + 1)
        assert torch.allclose(out["cpu"][0], out["torch"][0], atol=1e-10)
        assert torch.allclose(out["cpu"][1], out["torch"][1], atol=1e-9)


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_tile_meta_off_gives_the_same_images_and_no_tile_tensors(backend):
    s = get_scene("small")
    ins, vm, K, W, H = scene_args(s)
    with torch.no_grad():
        r1, a1, m1 = rasterize(*ins, vm, K, W, H, mode="RGB+ED", backend=backend)
        r2, a2, m2 = rasterize(*ins, vm, K, W, H, mode="RGB+ED", backend=backend, tile_meta=False)
    assert torch.equal(r1, r2) and torch.equal(a1, a2)
    assert m1.isect_ids is not None and m1.flatten_ids is not None and m1.tiles_per_gauss is not None
    assert m2.isect_ids is None and m2.flatten_ids is None and m2.tiles_per_gauss is None
    assert m2.isect_offsets is None
    assert torch.equal(m1.radii, m2.radii) and m1.n_isects == m2.n_isects


def test_cpu_images_are_the_same_with_and_without_gradients():
    """Without gradients the cpu backend skips the backward's bookkeeping; the images must not change."""
    s = get_scene("small")
    ins, vm, K, W, H = scene_args(s, requires_grad=True)
    r1, a1, _ = rasterize(*ins, vm, K, W, H, mode="RGB+ED", backend="cpu")
    with torch.no_grad():
        r2, a2, _ = rasterize(*ins, vm, K, W, H, mode="RGB+ED", backend="cpu", tile_meta=False)
    assert torch.equal(r1.detach(), r2) and torch.equal(a1.detach(), a2)
    r1.sum().backward()
    assert ins[0].grad is not None and torch.isfinite(ins[0].grad).all()
