"""PSNR, SSIM (against a float64 numpy reference by direct window sums) and LPIPS (structure)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from structsplat.render.metrics import (
    LPIPS,
    LPIPS_FILES,
    LpipsUnavailable,
    gaussian_window,
    load_lpips,
    lpips_available,
    lpips_from_features,
    lpips_missing_message,
    lpips_paths,
    psnr,
    ssim,
)

# --- reference SSIM: float64, explicit 11×11 windows, no convolution routine ---------------------


def _ref_window(size=11, sigma=1.5):
    x = np.arange(size, dtype=np.float64) - (size - 1) / 2
    g = np.exp(-0.5 * (x / sigma) ** 2)
    w = np.outer(g, g)
    return w / w.sum()


def _ref_ssim(a, b, *, padding="valid", data_range=1.0, sample_cov=False):
    """SSIM of two [C, H, W] arrays by weighted sums over every window position."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    w = _ref_window()
    k = w.shape[0]
    r = k // 2
    if padding == "same":
        a = np.pad(a, ((0, 0), (r, r), (r, r)))
        b = np.pad(b, ((0, 0), (r, r), (r, r)))
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    norm = k * k / (k * k - 1) if sample_cov else 1.0
    vals = []
    for ch in range(a.shape[0]):
        for i in range(a.shape[1] - k + 1):
            for j in range(a.shape[2] - k + 1):
                pa = a[ch, i:i + k, j:j + k]
                pb = b[ch, i:i + k, j:j + k]
                ma, mb = (w * pa).sum(), (w * pb).sum()
                va = norm * ((w * pa * pa).sum() - ma * ma)
                vb = norm * ((w * pb * pb).sum() - mb * mb)
                cov = norm * ((w * pa * pb).sum() - ma * mb)
                vals.append(((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2)))
    return float(np.mean(vals))


def _pair(seed, shape=(2, 3, 16, 19)):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(shape, generator=g, dtype=torch.float64)
    b = (a + 0.2 * torch.randn(shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    return a, b


@pytest.mark.parametrize("padding", ["valid", "same"])
@pytest.mark.parametrize("sample_cov", [False, True])
def test_ssim_matches_reference(padding, sample_cov):
    a, b = _pair(0)
    got = ssim(a, b, padding=padding, sample_covariance=sample_cov)
    assert got.shape == (2,)
    for n in range(2):
        want = _ref_ssim(a[n].numpy(), b[n].numpy(), padding=padding, sample_cov=sample_cov)
        assert got[n].item() == pytest.approx(want, abs=1e-10)


def test_ssim_large_images_take_the_convolution_path():
    # a side above 1024 switches from banded matrix products to convolution; both must agree
    from structsplat.render.metrics import _blur

    a, b = _pair(6, (1, 3, 12, 1030))
    got = ssim(a, b, sample_covariance=True)
    assert got.item() == pytest.approx(_ref_ssim(a[0].numpy(), b[0].numpy(), sample_cov=True), abs=1e-10)
    g = gaussian_window(11, 1.5, dtype=torch.float64)
    x = a[..., :40]
    for same in (False, True):
        assert torch.allclose(_blur(x, g, same, "matmul"), _blur(x, g, same, "conv"), atol=1e-14)


def test_ssim_float32_close_to_reference():
    a, b = _pair(1, (1, 3, 14, 14))
    got = ssim(a.float(), b.float())
    assert got.dtype == torch.float32
    assert got.item() == pytest.approx(_ref_ssim(a[0].numpy(), b[0].numpy()), abs=2e-5)


def test_ssim_identity_symmetry_and_bounds():
    a, b = _pair(2)
    for padding in ("valid", "same"):
        assert torch.allclose(ssim(a, a, padding=padding), torch.ones(2, dtype=a.dtype), atol=1e-12)
        assert torch.allclose(ssim(a, b, padding=padding), ssim(b, a, padding=padding), atol=1e-14)
        assert (ssim(a, b, padding=padding) < 1).all()
    # anti-correlated images score below zero
    assert (ssim(a, 1 - a) < 0).all()


def test_ssim_constant_images_closed_form():
    # no variance anywhere: SSIM = (2 m1 m2 + C1) / (m1² + m2² + C1)
    m1, m2 = 0.3, 0.7
    a = torch.full((1, 3, 12, 12), m1, dtype=torch.float64)
    b = torch.full((1, 3, 12, 12), m2, dtype=torch.float64)
    c1 = 0.01**2
    assert ssim(a, b).item() == pytest.approx((2 * m1 * m2 + c1) / (m1**2 + m2**2 + c1), rel=1e-12)


def test_ssim_data_range_and_leading_dims():
    a, b = _pair(3)
    base = ssim(a, b)
    assert torch.allclose(ssim(255 * a, 255 * b, data_range=255.0), base, atol=1e-12)
    stacked = ssim(a.reshape(1, 2, 3, 16, 19), b.reshape(1, 2, 3, 16, 19))
    assert stacked.shape == (1, 2) and torch.allclose(stacked[0], base)


def test_ssim_same_differs_from_valid_and_errors():
    a, b = _pair(4)
    assert not torch.allclose(ssim(a, b, padding="same"), ssim(a, b, padding="valid"))
    with pytest.raises(ValueError, match="smaller than"):
        ssim(a[..., :8, :8], b[..., :8, :8])
    with pytest.raises(ValueError, match="padding"):
        ssim(a, b, padding="reflect")
    with pytest.raises(ValueError, match="differ in shape"):
        ssim(a, b[..., :15])


def test_ssim_is_differentiable():
    a, b = _pair(5, (1, 1, 12, 13))
    a.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: ssim(x, b, padding="valid"), (a,), fast_mode=True)
    assert torch.autograd.gradcheck(lambda x: ssim(x, b, padding="same"), (a,), fast_mode=True)


def test_gaussian_window():
    g = gaussian_window(11, 1.5, dtype=torch.float64)
    assert g.sum().item() == pytest.approx(1.0, abs=1e-15)
    assert torch.allclose(torch.outer(g, g), torch.from_numpy(_ref_window()))
    with pytest.raises(ValueError):
        gaussian_window(10)


def test_psnr_values():
    t = torch.zeros(2, 3, 4, 5, dtype=torch.float64)
    p = t.clone()
    p[0] += 0.1  # MSE 0.01 -> 20 dB
    p[1, :, :2] += 0.5  # MSE 0.25 * 2/4 = 0.125
    got = psnr(p, t)
    assert got[0].item() == pytest.approx(20.0, abs=1e-12)
    assert got[1].item() == pytest.approx(-10 * math.log10(0.125), abs=1e-12)
    assert psnr(255 * p, 255 * t, data_range=255.0)[0].item() == pytest.approx(20.0, abs=1e-9)
    assert torch.isinf(psnr(t, t)).all()


# --- LPIPS ------------------------------------------------------------------------------------

_ALEX_CONVS = {0: (64, 3, 11), 3: (192, 64, 5), 6: (384, 192, 3), 8: (256, 384, 3), 10: (256, 256, 3)}
_VGG_CONVS = {0: (64, 3), 2: (64, 64), 5: (128, 64), 7: (128, 128), 10: (256, 128), 12: (256, 256),
              14: (256, 256), 17: (512, 256), 19: (512, 512), 21: (512, 512), 24: (512, 512),
              26: (512, 512), 28: (512, 512)}


def _alex_files(tmp_path, seed=0):
    """Random weights under the real files' key names (torchvision alexnet, lpips alex.pth)."""
    g = torch.Generator().manual_seed(seed)
    backbone = {}
    for i, (o, c, k) in _ALEX_CONVS.items():
        backbone[f"features.{i}.weight"] = torch.randn(o, c, k, k, generator=g) * (2 / (c * k * k)) ** 0.5
        backbone[f"features.{i}.bias"] = 0.01 * torch.randn(o, generator=g)
    backbone["classifier.1.weight"] = torch.zeros(4, 9216)  # real files carry the classifier too
    backbone["classifier.1.bias"] = torch.zeros(4)
    linear = {f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1, generator=g)
              for i, c in enumerate((64, 192, 384, 256, 256))}
    bp, lp = tmp_path / LPIPS_FILES["alex"][0], tmp_path / LPIPS_FILES["alex"][1]
    torch.save(backbone, bp)
    torch.save(linear, lp)
    return bp, lp, backbone, linear


def _alex_reference(x, backbone, linear, normalize=True):
    """LPIPS written out with functional ops, independent of the module's layer list."""
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)

    def feats(img):
        h = ((2 * img - 1 if normalize else img) - shift) / scale
        out = []
        h = F.relu(F.conv2d(h, backbone["features.0.weight"], backbone["features.0.bias"], stride=4, padding=2))
        out.append(h)
        h = F.max_pool2d(h, 3, 2)
        h = F.relu(F.conv2d(h, backbone["features.3.weight"], backbone["features.3.bias"], padding=2))
        out.append(h)
        h = F.max_pool2d(h, 3, 2)
        for i in (6, 8, 10):
            h = F.relu(F.conv2d(h, backbone[f"features.{i}.weight"], backbone[f"features.{i}.bias"], padding=1))
            out.append(h)
        return out

    a, b = x
    total = 0
    for i, (fa, fb) in enumerate(zip(feats(a), feats(b), strict=True)):
        na = fa / (fa.norm(dim=1, keepdim=True) + 1e-10)
        nb = fb / (fb.norm(dim=1, keepdim=True) + 1e-10)
        total = total + F.conv2d((na - nb) ** 2, linear[f"lin{i}.model.1.weight"]).mean(dim=(1, 2, 3))
    return total


def test_lpips_alex_from_files_matches_functional_reference(tmp_path):
    bp, lp, backbone, linear = _alex_files(tmp_path)
    model = LPIPS.from_files(bp, lp)
    assert model.net == "alex"
    g = torch.Generator().manual_seed(1)
    a = torch.rand(2, 3, 64, 72, generator=g)
    b = torch.rand(2, 3, 64, 72, generator=g)
    got = model(a, b)
    assert got.shape == (2,)
    assert torch.allclose(got, _alex_reference((a, b), backbone, linear), rtol=1e-5, atol=1e-7)
    assert torch.allclose(model(2 * a - 1, 2 * b - 1, normalize=False), got, rtol=1e-5, atol=1e-7)
    assert torch.equal(model(a, a), torch.zeros(2))
    feats = model.features_of(a)
    assert [tuple(f.shape[1:]) for f in feats] == [(64, 15, 17), (192, 7, 8), (384, 3, 3), (256, 3, 3), (256, 3, 3)]


def test_lpips_gradients_reach_the_images_not_the_weights(tmp_path):
    bp, lp, *_ = _alex_files(tmp_path)
    model = LPIPS.from_files(bp, lp, net="alex")
    model.train()
    assert not model.training
    a = torch.rand(1, 3, 64, 64, requires_grad=True)
    model(a, torch.rand(1, 3, 64, 64)).sum().backward()
    assert a.grad is not None and a.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in model.parameters())


def test_lpips_vgg_loads_by_torchvision_keys(tmp_path):
    g = torch.Generator().manual_seed(2)
    backbone = {}
    for i, (o, c) in _VGG_CONVS.items():
        backbone[f"features.{i}.weight"] = torch.randn(o, c, 3, 3, generator=g) * (2 / (9 * c)) ** 0.5
        backbone[f"features.{i}.bias"] = torch.zeros(o)
    linear = {f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1, generator=g)
              for i, c in enumerate((64, 128, 256, 512, 512))}
    torch.save(backbone, tmp_path / "vgg16.pth")
    torch.save(linear, tmp_path / "vgg.pth")
    model = LPIPS.from_files(tmp_path / "vgg16.pth", tmp_path / "vgg.pth")
    assert model.net == "vgg"
    assert torch.equal(model.features[28].weight, backbone["features.28.weight"])
    a = torch.rand(1, 3, 32, 32, generator=g)
    feats = model.features_of(a)
    assert [tuple(f.shape[1:]) for f in feats] == [(64, 32, 32), (128, 16, 16), (256, 8, 8), (512, 4, 4), (512, 2, 2)]
    # the first tap is relu(conv2(relu(conv1(x)))) with the loaded weights
    h = model.scale_input(a)
    for i in (0, 2):
        h = F.relu(F.conv2d(h, backbone[f"features.{i}.weight"], backbone[f"features.{i}.bias"], padding=1))
    assert torch.allclose(feats[0], h, atol=1e-6)
    assert model(a, a).item() == 0.0
    assert model(a, torch.rand(1, 3, 32, 32, generator=g)).item() > 0


def test_lpips_head_hand_computed():
    # one layer, 2 channels, 1×2 positions
    fa = torch.tensor([[[[3.0, 1.0]], [[4.0, 0.0]]]])  # pixel 0: (3, 4); pixel 1: (1, 0)
    fb = torch.tensor([[[[0.0, 0.0]], [[2.0, 0.0]]]])  # pixel 0: (0, 2); pixel 1: (0, 0)
    w = torch.tensor([1.0, 2.0])
    # pixel 0: (0.6, 0.8) vs (0, 1): diff² (0.36, 0.04), weighted 0.36 + 0.08 = 0.44
    # pixel 1: (1, 0) vs (0, 0) (zero stays zero): diff² (1, 0), weighted 1; mean = 0.72
    got = lpips_from_features([fa], [fb], [w])
    assert got.shape == (1,) and got.item() == pytest.approx(0.72, abs=1e-6)
    # layers add up
    assert lpips_from_features([fa, fa], [fb, fb], [w, w.view(1, 2, 1, 1)]).item() == pytest.approx(1.44, abs=1e-6)


def test_lpips_input_scaling():
    model = LPIPS("alex")
    x = torch.tensor([1.0, 0.5, 0.0]).view(1, 3, 1, 1)
    want = torch.tensor([(1 + 0.030) / 0.458, (0 + 0.088) / 0.448, (-1 + 0.188) / 0.450]).view(1, 3, 1, 1)
    assert torch.allclose(model.scale_input(x), want)


def test_lpips_bad_files(tmp_path):
    bp, lp, backbone, linear = _alex_files(tmp_path)
    bad = dict(linear)
    bad.pop("lin4.model.1.weight")
    torch.save(bad, tmp_path / "bad_lin.pth")
    with pytest.raises(ValueError, match="lin4.model.1.weight"):
        LPIPS.from_files(bp, tmp_path / "bad_lin.pth")
    short = {k: v for k, v in backbone.items() if k != "features.8.bias"}
    torch.save(short, tmp_path / "short.pth")
    with pytest.raises(ValueError, match="features.8.bias"):
        LPIPS.from_files(tmp_path / "short.pth", lp)
    torch.save({"features.0.weight": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(ValueError, match="neither"):
        LPIPS.from_files(tmp_path / "other.pth", lp)
    # the vgg linear layers do not fit an AlexNet backbone
    torch.save({f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1) for i, c in enumerate((64, 128, 256, 512, 512))},
               tmp_path / "vgg.pth")
    with pytest.raises(ValueError, match="shape"):
        LPIPS.from_files(bp, tmp_path / "vgg.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="weights_only"):
        LPIPS.from_files(tmp_path / "junk.pth", lp)


def test_lpips_missing_files_message_once(tmp_path):
    bp, lp, *_ = _alex_files(tmp_path)
    gone = tmp_path / "absent" / "alex.pth"
    assert lpips_available([bp, lp])
    assert not lpips_available([bp, gone])
    assert not lpips_available([None, lp])
    with pytest.raises(LpipsUnavailable, match="absent"):
        LPIPS.from_files(bp, gone)
    msg = lpips_missing_message([bp, gone], "alex")
    assert str(gone) in msg and str(bp) not in msg and "weight is 0" in msg
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert load_lpips(bp, gone, net="alex") is None
        assert load_lpips(bp, gone, net="alex") is None
    assert len([w for w in caught if "unavailable" in str(w.message)]) == 1
    assert isinstance(load_lpips(bp, lp), LPIPS)


def test_lpips_paths(tmp_path, monkeypatch):
    assert lpips_paths("vgg", tmp_path) == (tmp_path / "vgg16-397923af.pth", tmp_path / "vgg.pth")
    monkeypatch.setenv("STRUCTSPLAT_LPIPS_DIR", str(tmp_path / "env"))
    assert lpips_paths("alex") == (tmp_path / "env" / "alexnet-owt-7be5be79.pth", tmp_path / "env" / "alex.pth")
    monkeypatch.delenv("STRUCTSPLAT_LPIPS_DIR")
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    assert lpips_paths("alex")[0] == tmp_path / "th" / "hub" / "checkpoints" / "alexnet-owt-7be5be79.pth"
    with pytest.raises(ValueError, match="net"):
        lpips_paths("squeeze")
    bp, lp, *_ = _alex_files(tmp_path)
    assert (bp, lp) == lpips_paths("alex", tmp_path) and lpips_available(lpips_paths("alex", tmp_path))
