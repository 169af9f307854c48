"""Shared helpers for the render tests: fixture loading and the README's tolerance checks."""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import load_file

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "raster"
SCENES = ("tiny", "small", "medium", "pixel_aligned")
INPUTS = ("means", "quats", "scales", "opacities", "colors")


def load_scene(name: str) -> dict[str, torch.Tensor]:
    return load_file(str(FIXTURES / f"{name}.safetensors"))


_CACHE: dict[str, dict[str, torch.Tensor]] = {}


def get_scene(name: str) -> dict[str, torch.Tensor]:
    """A fixture scene, loaded once per test session."""
    if name not in _CACHE:
        _CACHE[name] = load_scene(name)
    return _CACHE[name]


def scene_args(s: dict[str, torch.Tensor], dtype=torch.float32, requires_grad: bool = False):
    """Inputs of ``rasterize`` from a fixture scene (leaf tensors)."""
    ins = [s[k].to(dtype).clone().requires_grad_(requires_grad) for k in INPUTS]
    return ins, s["viewmats"].to(dtype), s["Ks"].to(dtype), int(s["width"]), int(s["height"])


def fixture_loss(s: dict[str, torch.Tensor], renders: torch.Tensor, alphas: torch.Tensor) -> torch.Tensor:
    """The README's loss, for mode RGB+ED renders."""
    dt = renders.dtype
    return (
        (renders[..., :3] * s["loss_w_colors"].to(dt)).sum()
        + (renders[..., 3:] * s["loss_w_depths"].to(dt)).sum()
        + (alphas * s["loss_w_alphas"].to(dt)).sum()
    )


def image_diffs(
    s: dict[str, torch.Tensor], renders: torch.Tensor, alphas: torch.Tensor, n_contrib: torch.Tensor | None,
    suffix: str = "",
) -> dict[str, float]:
    """Max differences against the stored images, split by ``robust_mask``; asserts the README tolerances."""
    robust = s["robust_mask"].bool()
    knife = ~robust
    col = (renders[..., :3].double() - s["render_colors" + suffix].double()).abs().amax(-1)
    alp = (alphas[..., 0].double() - s["render_alphas" + suffix].double()[..., 0]).abs()
    ed_ref = s["render_depths" + suffix].double()[..., 0]
    ed = renders[..., 3].double()
    ed_rel = (ed - ed_ref).abs() / ed_ref.abs().clamp_min(1e-6)
    ed_rel = torch.where(ed_ref.abs() > 0, ed_rel, (ed - ed_ref).abs())
    a_ref = s["render_alphas" + suffix].double()[..., 0]
    ed_alpha = (ed * alphas[..., 0].double() - ed_ref * a_ref).abs()
    max_depth = float(s["depths"].abs().amax())
    out = {
        "colors_robust": float(col[robust].max()),
        "alphas_robust": float(alp[robust].max()),
        "ed_rel_robust": float(ed_rel[robust].max()),
        "colors_knife": float(col[knife].max()) if knife.any() else 0.0,
        "alphas_knife": float(alp[knife].max()) if knife.any() else 0.0,
        "ed_alpha_knife": float(ed_alpha[knife].max()) if knife.any() else 0.0,
    }
    assert out["colors_robust"] <= 5e-5, out
    assert out["alphas_robust"] <= 5e-5, out
    assert out["ed_rel_robust"] <= 1e-4, out
    assert out["colors_knife"] <= 6e-3, out
    assert out["alphas_knife"] <= 6e-3, out
    assert out["ed_alpha_knife"] <= 6e-3 * max_depth, out
    if n_contrib is not None:
        dn = (n_contrib.long() - s["n_contrib"].long()).abs()
        out["n_contrib_robust"] = int(dn[robust].max())
        out["n_contrib_knife"] = int(dn[knife].max()) if knife.any() else 0
        assert out["n_contrib_robust"] == 0, out
        assert out["n_contrib_knife"] <= 1, out
    return out


def projection_diffs(s: dict[str, torch.Tensor], meta, covars2d: torch.Tensor | None = None) -> dict[str, float]:
    """Max differences of the projection against the stored tensors, on visible entries; asserts tolerances."""
    vis = (s["radii"] > 0).all(-1) & (meta.radii > 0).all(-1)
    m_ref = s["means2d"].double()[vis]
    dm = (meta.means2d.detach().double()[vis] - m_ref).abs()
    tol_m = 1e-4 + 2e-5 * m_ref.abs()
    z_ref = s["depths"].double()[vis]
    dz = (meta.depths.detach().double()[vis] - z_ref).abs()
    c_ref = s["conics"].double()[vis]
    dc = (meta.conics.detach().double()[vis] - c_ref).abs() / c_ref.abs().amax(-1, keepdim=True)
    rad_diff = (meta.radii.long() - s["radii"].long()).abs()
    n_vis = int((s["radii"] > 0).all(-1).sum())
    n_off = int((rad_diff > 0).any(-1).sum())
    out = {
        "means2d": float(dm.max()),
        "depths_rel": float((dz / z_ref.abs().clamp_min(1)).max()),
        "conics_rel": float(dc.max()),
        "radii_max_diff": int(rad_diff.max()),
        "radii_mismatched": n_off,
    }
    assert bool((dm <= tol_m).all()), out
    assert out["depths_rel"] <= 1e-5, out
    assert out["conics_rel"] <= 2e-4, out
    assert out["radii_max_diff"] <= 1 and n_off <= max(1, int(0.001 * n_vis)), out
    if covars2d is not None:
        v_ref = s["covars2d"].double()[vis]
        dv = (covars2d.detach().double()[vis] - v_ref).abs().flatten(1) / v_ref.abs().flatten(1).amax(-1, keepdim=True)
        out["covars2d_rel"] = float(dv.max())
        assert out["covars2d_rel"] <= 2e-4, out
    return out
