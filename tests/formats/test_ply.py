"""3DGS PLY: layout, conversions, round trips, INRIA files, clamps, and errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.lib.recfunctions as rfn
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from plyfile import PlyData, PlyElement
from random_objects import random_gaussians, ulp32

from structsplat.formats.ply import (
    C0,
    OPACITY_MAX,
    OPACITY_MIN,
    PlyFormatError,
    gaussians_to_ply_array,
    ply_array_to_gaussians,
    ply_property_names,
    read_ply,
    read_ply_array,
    write_ply,
    write_ply_array,
)
from structsplat.types import Gaussians

INRIA_DC = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
            "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def test_c0_is_the_degree0_sh_constant() -> None:
    assert C0 == pytest.approx(0.5 / np.sqrt(np.pi), rel=1e-15)


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_layout_seen_by_plyfile(tmp_path: Path, degree: int) -> None:
    g = random_gaussians(257, sh_degree=degree, seed=degree)
    path = write_ply(tmp_path / "g.ply", g)
    ply = PlyData.read(str(path))
    assert not ply.text and ply.byte_order == "<"
    assert [e.name for e in ply.elements] == ["vertex"]
    v = ply["vertex"]
    k = (degree + 1) ** 2 - 1
    expected = INRIA_DC[:9] + [f"f_rest_{i}" for i in range(3 * k)] + INRIA_DC[9:]
    assert [p.name for p in v.properties] == expected == ply_property_names(3 * k)
    assert all(np.dtype(p.val_dtype) == np.float32 for p in v.properties)
    d = v.data
    assert len(d) == 257
    # Independent float64 conversions (torch), compared with what is on disk.
    p = g.opacities.double()
    np.testing.assert_allclose(d["opacity"], torch.logit(p).numpy(), rtol=1e-6, atol=1e-6)
    for i in range(3):
        np.testing.assert_allclose(d[f"scale_{i}"], torch.log(g.scales[:, i].double()).numpy(), rtol=1e-6)
        np.testing.assert_allclose(d[f"f_dc_{i}"], ((g.colors[:, i].double() - 0.5) / C0).numpy(),
                                   rtol=1e-6, atol=1e-6)
        assert np.array_equal(d["xyz"[i]], g.means[:, i].numpy())
        assert np.all(d[f"n{'xyz'[i]}"] == 0)
    for i in range(4):  # rot_0..3 = w, x, y, z, unchanged
        assert np.array_equal(d[f"rot_{i}"], g.quats[:, i].numpy())
    if k:  # channel-major: f_rest_{c*K + k} = sh_rest[:, k, c]
        for c in range(3):
            for j in range(k):
                assert np.array_equal(d[f"f_rest_{c * k + j}"], g.sh_rest[:, j, c].numpy())


@pytest.mark.parametrize("degree", [0, 3])
def test_on_disk_values_round_trip_exactly(tmp_path: Path, degree: int) -> None:
    g = random_gaussians(1000, sh_degree=degree, seed=10 + degree)
    a = write_ply(tmp_path / "a.ply", g)
    raw = read_ply_array(a)
    expected = gaussians_to_ply_array(g)
    assert raw.dtype == expected.dtype
    assert raw.tobytes() == expected.tobytes()
    b = write_ply_array(tmp_path / "b.ply", raw)
    assert b.read_bytes() == a.read_bytes()
    # Read -> activated -> write again: the stored numbers may move by at most an ulp or so
    # (logit/sigmoid and log/exp are not exact inverses in float32), and plyfile agrees with us.
    again = gaussians_to_ply_array(read_ply(a))
    for name in raw.dtype.names:
        np.testing.assert_array_max_ulp(again[name], raw[name], maxulp=2)
    np.testing.assert_array_equal(PlyData.read(str(a))["vertex"].data, raw)


def _assert_activated_close(h: Gaussians, g: Gaussians) -> None:
    """The activated values within the error of storing a float32 logit / log (see ply.py)."""
    eps = 2.0**-24
    assert torch.equal(h.means, g.means)
    p, q = g.opacities.double(), h.opacities.double()
    bound = p * (1 - p) * torch.logit(p).abs() * eps * 1.01 + 2 * ulp32(p)
    assert torch.all((q - p).abs() <= bound), float(((q - p).abs() / bound).max())
    s, t = g.scales.double(), h.scales.double()
    bound = s * torch.log(s).abs() * eps * 1.01 + 2 * ulp32(s)
    assert torch.all((t - s).abs() <= bound), float(((t - s).abs() / bound).max())
    c, d = g.colors.double(), h.colors.double()
    assert torch.all((d - c).abs() <= 4 * ulp32(torch.maximum(c.abs(), torch.full_like(c, 0.5))))
    assert torch.all((h.quats.double() - g.quats.double()).abs() <= 2 * ulp32(torch.ones(1)))
    if g.sh_rest is not None:
        assert torch.equal(h.sh_rest, g.sh_rest)


@pytest.mark.parametrize("degree", [0, 2, 3])
def test_activated_round_trip_within_float32_tolerance(tmp_path: Path, degree: int) -> None:
    g = random_gaussians(5000, sh_degree=degree, seed=20 + degree)
    h = read_ply(write_ply(tmp_path / "g.ply", g))
    assert h.sh_degree == degree and len(h) == len(g)
    assert all(t.dtype == torch.float32 for t in (h.means, h.quats, h.scales, h.opacities, h.colors))
    _assert_activated_close(h, g)


finite32 = st.floats(min_value=-(2.0**20), max_value=2.0**20, allow_nan=False, width=32)


@settings(max_examples=60, deadline=None)
@given(
    opacity=st.floats(min_value=2.0**-20, max_value=1 - 2.0**-20, width=32),
    scale=st.floats(min_value=2.0**-20, max_value=1024.0, width=32),
    color=finite32,
    mean=finite32,
)
def test_single_gaussian_round_trip_property(tmp_path_factory, opacity, scale, color, mean) -> None:
    g = Gaussians(
        means=torch.tensor([[mean, -mean, 0.0]]),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        scales=torch.tensor([[scale, scale, scale]]),
        opacities=torch.tensor([opacity]),
        colors=torch.tensor([[color, 0.5, 1.0]]),
    )
    path = tmp_path_factory.mktemp("prop") / "one.ply"
    _assert_activated_close(read_ply(write_ply(path, g)), g)


def test_opacity_zero_one_and_scale_zero_are_clamped_finite(tmp_path: Path) -> None:
    g = random_gaussians(4, seed=3)
    g.opacities = torch.tensor([0.0, 1.0, 0.5, OPACITY_MIN / 2])
    g.scales = torch.tensor([[0.0, 1.0, 1.0]] * 4)
    raw = read_ply_array(write_ply(tmp_path / "c.ply", g))
    assert np.all(np.isfinite(raw["opacity"])) and np.all(np.isfinite(raw["scale_0"]))
    lo = np.log(OPACITY_MIN) - np.log1p(-OPACITY_MIN)
    hi = np.log(OPACITY_MAX) - np.log1p(-OPACITY_MAX)
    assert raw["opacity"][0] == np.float32(lo) and raw["opacity"][3] == np.float32(lo)
    assert raw["opacity"][1] == np.float32(hi)
    assert -87.4 < lo < -87.3 and 16.6 < hi < 16.7
    assert raw["opacity"][2] == 0.0
    h = read_ply(tmp_path / "c.ply")
    assert h.opacities[0] <= 1.2e-38 and h.opacities[1] >= 1 - 6e-8 and h.opacities[2] == 0.5
    assert h.scales[0, 0] <= 1.2e-38 and h.scales[0, 1] == 1.0


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("opacities", torch.tensor([1.5, 0.5]), "opacities must lie in"),
        ("opacities", torch.tensor([-0.1, 0.5]), "opacities must lie in"),
        ("scales", torch.tensor([[-1.0, 1, 1], [1, 1, 1]]), "scales must be >= 0"),
        ("means", torch.tensor([[float("nan"), 0, 0], [0, 0, 0]]), "means has 1 non-finite"),
        ("colors", torch.tensor([[float("inf"), 0, 0], [0, 0, 0]]), "colors has 1 non-finite"),
        ("quats", torch.tensor([[0.0, 0, 0, 0], [1, 0, 0, 0]]), "zero quaternion"),
    ],
)
def test_invalid_gaussians_refused_and_no_file_written(tmp_path: Path, field, value, match) -> None:
    g = random_gaussians(2, seed=4)
    setattr(g, field, value)
    with pytest.raises(ValueError, match=match):
        write_ply(tmp_path / "bad.ply", g)
    assert list(tmp_path.iterdir()) == []


def _inria_records(n: int, seed: int) -> np.ndarray:
    """Raw records as the INRIA trainer writes them for SH degree 3 (45 f_rest)."""
    rng = np.random.default_rng(seed)
    names = INRIA_DC[:9] + [f"f_rest_{i}" for i in range(45)] + INRIA_DC[9:]
    rec = np.zeros(n, dtype=[(nm, "f4") for nm in names])
    for nm in names:
        if not nm.startswith("n"):
            rec[nm] = rng.normal(size=n).astype(np.float32)
    rec["rot_0"] += 2.0  # raw, unnormalised quaternions as the INRIA optimiser leaves them
    return rec


def test_reads_inria_sh3_file_made_with_plyfile(tmp_path: Path) -> None:
    rec = _inria_records(300, seed=5)
    path = tmp_path / "point_cloud.ply"
    PlyData([PlyElement.describe(rec, "vertex")], byte_order="<").write(str(path))
    g = read_ply(path)
    assert g.sh_degree == 3 and tuple(g.sh_rest.shape) == (300, 15, 3)
    for c in range(3):
        for k in range(15):
            assert np.array_equal(g.sh_rest[:, k, c].numpy(), rec[f"f_rest_{c * 15 + k}"])
    x = rec["opacity"].astype(np.float64)
    np.testing.assert_allclose(g.opacities.numpy(), 1 / (1 + np.exp(-x)), rtol=1e-6)
    np.testing.assert_allclose(g.scales[:, 1].numpy(), np.exp(rec["scale_1"].astype(np.float64)), rtol=1e-6)
    np.testing.assert_allclose(g.colors[:, 2].numpy(), rec["f_dc_2"] * C0 + 0.5, rtol=1e-6, atol=1e-7)
    q = np.stack([rec[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
    np.testing.assert_allclose(g.quats.numpy(), q / np.linalg.norm(q, axis=1, keepdims=True), atol=1e-7)
    raw = read_ply(path, normalize_quats=False)
    assert np.array_equal(raw.quats[:, 0].numpy(), rec["rot_0"])


def test_fallback_reader_ascii_big_endian_reordered_and_double(tmp_path: Path) -> None:
    rec = _inria_records(50, seed=6)
    ref = read_ply_array_from(rec, tmp_path / "ref.ply", byte_order="<")
    ascii_path = tmp_path / "ascii.ply"
    PlyData([PlyElement.describe(rec, "vertex")], text=True).write(str(ascii_path))
    big_path = tmp_path / "big.ply"
    PlyData([PlyElement.describe(rec, "vertex")], byte_order=">").write(str(big_path))
    # Reordered properties, float64 positions and an extra element after the vertices (fast path).
    names = list(rec.dtype.names)[::-1]
    dt = [(nm, "f8" if nm in "xyz" else "f4") for nm in names]
    shuffled = np.zeros(50, dtype=dt)
    for nm in names:
        shuffled[nm] = rec[nm]
    faces = np.zeros(2, dtype=[("vertex_indices", "i4", (3,))])
    mixed_path = tmp_path / "mixed.ply"
    PlyData([PlyElement.describe(shuffled, "vertex"), PlyElement.describe(faces, "face")],
            byte_order="<").write(str(mixed_path))
    for p in (ascii_path, big_path, mixed_path):
        g = read_ply(p)
        assert torch.equal(g.means, ref.means) and torch.equal(g.sh_rest, ref.sh_rest), p
        torch.testing.assert_close(g.opacities, ref.opacities, rtol=0, atol=0)


def read_ply_array_from(rec: np.ndarray, path: Path, byte_order: str) -> Gaussians:
    PlyData([PlyElement.describe(rec, "vertex")], byte_order=byte_order).write(str(path))
    return read_ply(path)


def test_empty_set_round_trips(tmp_path: Path) -> None:
    g = random_gaussians(0)
    h = read_ply(write_ply(tmp_path / "e.ply", g))
    assert len(h) == 0 and h.sh_rest is None


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda p: p.write_bytes(b"not a ply at all\n"), "no 'ply' magic"),
        (lambda p: p.write_bytes(p.read_bytes()[:-10]), "truncated"),
        (lambda p: p.write_bytes(p.read_bytes().replace(b"end_header", b"end_headxr")), "end_header"),
    ],
)
def test_broken_files_raise_ply_format_error(tmp_path: Path, mutate, match) -> None:
    p = write_ply(tmp_path / "g.ply", random_gaussians(10))
    mutate(p)
    with pytest.raises(PlyFormatError, match=match) as e:
        read_ply(p)
    assert str(p) in str(e.value)


def test_missing_properties_and_bad_sh_count_are_reported(tmp_path: Path) -> None:
    rec = _inria_records(5, seed=7)
    no_opacity = rfn.drop_fields(rec, ["opacity", "scale_2"], usemask=False)
    p = tmp_path / "a.ply"
    PlyData([PlyElement.describe(no_opacity, "vertex")]).write(str(p))
    with pytest.raises(PlyFormatError, match="lacks opacity, scale_2"):
        read_ply(p)
    bad_sh = rfn.drop_fields(rec, ["f_rest_44", "f_rest_43", "f_rest_42"], usemask=False)
    PlyData([PlyElement.describe(bad_sh, "vertex")]).write(str(p))
    with pytest.raises(PlyFormatError, match="42 f_rest"):
        read_ply(p)
    gap = rfn.drop_fields(rec, ["f_rest_3"], usemask=False)
    PlyData([PlyElement.describe(gap, "vertex")]).write(str(p))
    with pytest.raises(PlyFormatError, match="not numbered"):
        read_ply(p)


def test_array_conversion_without_files_matches() -> None:
    g = random_gaussians(100, sh_degree=1, seed=8)
    h = ply_array_to_gaussians(gaussians_to_ply_array(g))
    _assert_activated_close(h, g)


def test_header_comments_state_parameterisation_and_units(tmp_path: Path) -> None:
    p = write_ply(tmp_path / "g.ply", random_gaussians(3))
    comments = " ".join(PlyData.read(str(p)).comments)
    assert "opacity=logit" in comments and "scale=log" in comments and "rot=wxyz" in comments
    assert "scale-free" in comments
