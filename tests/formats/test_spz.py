"""SPZ (``structsplat.formats.spz``): the bytes we write, our reader on our writer, and real clients.

Quantisation bounds (what a reader gets back against what we wrote; ``structsplat/formats/spz.py``
derives them):

- positions: ``2**-(fractionalBits + 1)`` per coordinate (rounding to the 2**-fractionalBits grid)
- opacity: ``0.5 / 255`` after the sigmoid
- colour: ``C0 * 0.5 / (0.15 * 255) ~ 0.00369`` in linear RGB, inside [-0.440, 1.440]
- log scale: ``1/32`` (half the 1/16 step), inside [-10, 5.9375]
- rotation: 0.28 degrees between the rotations
- SH rest: ``1/32`` for degree 1 (5 bits), ``1/16`` for degrees 2-4 (4 bits), inside [-1, 1]

Clients: PlayCanvas ``@playcanvas/splat-transform`` (its own JavaScript SPZ reader: converts our
SPZ to PLY, which our PLY reader reads back) and Niantic's C++ library compiled to WebAssembly
(``@adobe/spz``, installed with splat-transform; ``spz_niantic_dump.mjs`` decodes with its
``loadSpzFromBuffer``), plus Niantic's encoder (splat-transform's ``--spz-version 3`` output),
whose bytes we compare with ours. All come from ``tools/npm`` (``make install``); without node
these tests are skipped, with node but without the packages they fail and say how to install them.
"""

from __future__ import annotations

import gzip
import json
import math
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from random_objects import random_gaussians
from typer.testing import CliRunner

from structsplat.formats.ply import C0, logit_to_opacity, read_ply, read_ply_array, write_ply
from structsplat.formats.spz import (
    SpzFormatError,
    decode_spz,
    encode_spz,
    fractional_bits_for,
    gzip_parallel,
    read_spz,
    read_spz_header,
    write_spz,
)
from structsplat.outputs.exports import parse_export, write_exports
from structsplat.types import Gaussians
from structsplat_cli.app import app

REPO = Path(__file__).resolve().parents[2]
NPM = REPO / "tools" / "npm"
CLI = NPM / "node_modules" / ".bin" / "splat-transform"
NIANTIC = NPM / "node_modules" / "@adobe" / "spz" / "package.json"
DUMP = Path(__file__).resolve().parent / "spz_niantic_dump.mjs"

ALPHA_BOUND = 0.5 / 255
COLOR_BOUND = C0 * 0.5 / (0.15 * 255)
COLOR_RANGE = (0.5 - C0 * 0.5 / 0.15, 0.5 + C0 * 0.5 / 0.15)
LOG_SCALE_BOUND = 1 / 32
LOG_SCALE_RANGE = (-10.0, 255 / 16 - 10.0)
ROTATION_BOUND_DEG = 0.28
SH1_BOUND, SH_REST_BOUND = 1 / 32, 1 / 16
EPS = 2e-6  # float32 arithmetic on top of the quantisation


# --- helpers -------------------------------------------------------------------------------------

def _f64(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().numpy()


def rotation_error_deg(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """Angle of the rotation between quaternions a and b (any norm, w x y z) [N], degrees."""
    qa, qb = _f64(a), _f64(b)
    qa /= np.linalg.norm(qa, axis=1, keepdims=True)
    qb /= np.linalg.norm(qb, axis=1, keepdims=True)
    return np.degrees(2 * np.arccos(np.clip(np.abs((qa * qb).sum(axis=1)), 0.0, 1.0)))


def spz_errors(got: Gaussians, ref: Gaussians, fractional_bits: int) -> dict[str, tuple[float, float]]:
    """Per attribute: (largest error of ``got`` against ``ref``, the bound it must keep)."""
    err = {
        "positions": (np.abs(_f64(got.means) - _f64(ref.means)).max(initial=0), 2.0 ** -(fractional_bits + 1)),
        "opacity": (np.abs(_f64(got.opacities) - _f64(ref.opacities)).max(initial=0), ALPHA_BOUND + EPS),
        "colour": (np.abs(_f64(got.colors) - np.clip(_f64(ref.colors), *COLOR_RANGE)).max(initial=0),
                   COLOR_BOUND + EPS),
        "log scale": (np.abs(np.log(_f64(got.scales)) - np.clip(np.log(_f64(ref.scales)), *LOG_SCALE_RANGE))
                      .max(initial=0), LOG_SCALE_BOUND + EPS),
        "rotation": (rotation_error_deg(got.quats, ref.quats).max(initial=0), ROTATION_BOUND_DEG),
    }
    if ref.sh_rest is not None:
        assert got.sh_rest is not None and got.sh_rest.shape == ref.sh_rest.shape
        d = np.abs(_f64(got.sh_rest) - np.clip(_f64(ref.sh_rest), -1.0, 1.0))
        err["SH degree 1"] = (d[:, :3].max(initial=0), SH1_BOUND + EPS)
        if d.shape[1] > 3:
            err["SH degrees 2+"] = (d[:, 3:].max(initial=0), SH_REST_BOUND + EPS)
    return err


def assert_within_spz_bounds(got: Gaussians, ref: Gaussians, fractional_bits: int, who: str, *,
                             sh_slack: float = 0.0) -> dict[str, float]:
    """Assert every attribute keeps its bound (SH ones widened by ``sh_slack``); return error / bound."""
    assert len(got) == len(ref), who
    err = spz_errors(got, ref, fractional_bits)
    for k in ("SH degree 1", "SH degrees 2+"):
        if k in err:
            err[k] = (err[k][0], err[k][1] + sh_slack)
    over = {k: v for k, v in err.items() if not v[0] <= v[1]}
    assert not over, f"{who}: errors beyond the SPZ bounds (error, bound): {over}"
    return {k: e / b for k, (e, b) in err.items()}


def _node_tools() -> None:
    if shutil.which("node") is None:
        pytest.skip("node not installed")
    for path in (CLI, NIANTIC):
        if not path.exists():
            pytest.fail(f"{path} is missing: run `make install` (npm install --no-audit --no-fund "
                        "--prefix tools/npm) to install @playcanvas/splat-transform and @adobe/spz")


def _splat_transform(*args: str) -> str:
    _node_tools()
    proc = subprocess.run([str(CLI), "-q", *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"splat-transform {' '.join(args)} failed:\n{proc.stderr}\n{proc.stdout}"
    return proc.stdout


def _niantic_load(path: Path, out: Path) -> tuple[dict, Gaussians]:
    """Niantic's loader (WebAssembly): its header fields and what it decodes, as activated Gaussians."""
    _node_tools()
    proc = subprocess.run(["node", str(DUMP), str(NPM), str(path), str(out)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, f"Niantic's loader failed on {path}:\n{proc.stderr}\n{proc.stdout}"
    info = json.loads(Path(f"{out}.json").read_text())
    n = info["numPoints"]

    def attr(name: str, width: int) -> np.ndarray:
        return np.fromfile(f"{out}.{name}.f32", dtype="<f4").reshape(n, width)

    k = (info["shDegree"] + 1) ** 2 - 1
    xyzw = attr("rotations", 4)
    g = Gaussians(
        means=torch.from_numpy(attr("positions", 3).copy()),
        quats=torch.from_numpy(np.ascontiguousarray(xyzw[:, [3, 0, 1, 2]])),
        scales=torch.from_numpy(np.exp(attr("scales", 3).astype(np.float64)).astype(np.float32)),
        opacities=torch.from_numpy(logit_to_opacity(attr("alphas", 1)[:, 0])),
        colors=torch.from_numpy((attr("colors", 3).astype(np.float64) * C0 + 0.5).astype(np.float32)),
        sh_rest=torch.from_numpy(attr("sh", 3 * k).reshape(n, k, 3).copy()) if k else None,
    )
    return info, g


def _blocks(stream: np.ndarray, n: int, sh_degree: int, version: int = 3) -> dict[str, np.ndarray]:
    """The attribute blocks of an uncompressed SPZ stream, as byte arrays [N, bytes per point]."""
    out, off = {}, 16
    for name, per in (("positions", 9), ("alphas", 1), ("colors", 3), ("scales", 3),
                      ("rotations", 3 if version == 2 else 4), ("sh", 3 * ((sh_degree + 1) ** 2 - 1))):
        out[name] = stream[off:off + n * per].reshape(n, per)
        off += n * per
    assert off == stream.size
    return out


# --- the bytes -----------------------------------------------------------------------------------

def _two_gaussians() -> Gaussians:
    """Two Gaussians whose every byte is worked out by hand in test_bytes_of_two_gaussians."""
    e = math.exp
    return Gaussians(
        means=torch.tensor([[1.5 + 3 * 2.0**-21, -2.0 - 258 * 2.0**-21, 0.25], [-3.0, 0.0, 2.0]]),
        # G0: 60 degrees about x, given with norm 2; G1: 120 degrees about -y (|y| largest, negative)
        # with w = +0.5, so after the sign flip w is stored negative
        quats=torch.tensor([[math.sqrt(3.0), 1.0, 0.0, 0.0], [0.5, 0.0, -math.sqrt(3.0) / 2, 0.0]]),
        scales=torch.tensor([[1.0, e(-2.0), 0.01], [e(-12.0), 1000.0, e(-1.0)]]),
        opacities=torch.tensor([0.2, 0.95]),
        colors=torch.tensor([[1.0, 0.0, 0.25], [0.75, 1.2, -0.3]]),
        sh_rest=torch.tensor([[[0.0, 0.5, -1.0], [0.3, -0.3, 0.97], [1.5, -1.5, 0.06]],
                              [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]]),
    )


def test_bytes_of_two_gaussians(tmp_path: Path) -> None:
    path = write_spz(tmp_path / "two.spz", _two_gaussians())
    raw = path.read_bytes()
    assert raw[:3] == b"\x1f\x8b\x08"  # one gzip member (deflate)
    stream = np.frombuffer(gzip.decompress(raw), dtype=np.uint8)
    # magic "NGSP", version 3, 2 points, SH degree 1, 21 fractional bits (max |x| = 3:
    # floor(log2((2**23 - 1) / 3)) = 21), flags 0 (not antialiased), reserved 0
    assert stream[:16].tobytes() == b"NGSP" + bytes([3, 0, 0, 0, 2, 0, 0, 0, 1, 21, 0, 0])
    b = _blocks(stream, 2, 1)
    assert b["positions"].tobytes() == bytes([
        0x03, 0x00, 0x30, 0xFE, 0xFE, 0xBF, 0x00, 0x00, 0x08,  # 0x300003, -0x400102, 0x080000
        0x00, 0x00, 0xA0, 0x00, 0x00, 0x00, 0x00, 0x00, 0x40,  # -0x600000, 0, 0x400000
    ])
    assert b["alphas"].ravel().tolist() == [51, 242]  # round(0.2 * 255), round(0.95 * 255)
    # round(((rgb - 0.5) / C0) * 0.15 * 255 + 127.5)
    assert b["colors"].tolist() == [[195, 60, 94], [161, 222, 19]]
    # round((log s + 10) * 16), clamped: e^-12 -> 0 and log(1000) -> 270.5 -> 255
    assert b["scales"].tolist() == [[160, 128, 86], [0, 255, 144]]
    rot = b["rotations"].copy().view("<u4").ravel().tolist()
    # G0 (x, y, z, w) = (0.5, 0, 0, 0.866): largest w (index 3); x -> round(511 * 0.5 / sqrt(1/2)) = 361
    # G1 (0, -0.866, 0, 0.5): largest y (index 1), negative, so flipped: w = -0.5 -> sign bit + 361
    assert rot == [(3 << 30) | (361 << 20), (1 << 30) | (1 << 9) | 361]
    # 5 bits for degree 1: round(c * 128 + 128) to a multiple of 8, clamped to 0..255
    assert b["sh"].tolist() == [[128, 192, 0, 168, 88, 255, 255, 0, 136], [128] * 9]


def test_colours_are_the_ply_f_dc_quantised(tmp_path: Path) -> None:
    g = random_gaussians(2000, seed=3)
    f_dc = read_ply_array(write_ply(tmp_path / "g.ply", g))
    f_dc = np.stack([f_dc[f"f_dc_{i}"] for i in range(3)], axis=1)
    _, stream = encode_spz(g)
    expected = np.clip(np.rint(f_dc * np.float32(0.15 * 255) + np.float32(127.5)), 0, 255)
    np.testing.assert_array_equal(_blocks(stream, len(g), 0)["colors"], expected)


# --- our reader on our writer --------------------------------------------------------------------

@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_round_trip_within_the_quantisation_bounds(tmp_path: Path, degree: int) -> None:
    g = random_gaussians(20_000, sh_degree=degree, seed=10 + degree)
    path = write_spz(tmp_path / "scene.spz", g)
    header = read_spz_header(path)
    assert (header.version, header.num_points, header.sh_degree, header.flags) == (3, len(g), degree, 0)
    assert header.fractional_bits == fractional_bits_for(g.means)
    back = read_spz(path)
    assert back.sh_degree == degree
    ratio = assert_within_spz_bounds(back, g, header.fractional_bits, "read_spz")
    # The bounds are tight: 20 000 random values come close to each of them (the worst rotation
    # needs more samples to approach its bound; see the next test).
    assert min(v for k, v in ratio.items() if k != "rotation") > 0.95, ratio
    assert ratio["rotation"] > 0.6, ratio


def test_encoding_does_not_depend_on_the_thread_count() -> None:
    g = random_gaussians(150_000, sh_degree=2, seed=9)  # three blocks of rows
    _, one = encode_spz(g, threads=1)
    _, three = encode_spz(g, threads=3)
    np.testing.assert_array_equal(one, three)


def test_rotation_error_over_a_million_rotations() -> None:
    q = torch.nn.functional.normalize(torch.randn(1_000_000, 4, generator=torch.Generator().manual_seed(1)), dim=1)
    g = Gaussians(means=torch.zeros(len(q), 3), quats=q, scales=torch.ones(len(q), 3),
                  opacities=torch.full((len(q),), 0.5), colors=torch.full((len(q), 3), 0.5))
    _, back = decode_spz(encode_spz(g)[1])
    err = rotation_error_deg(back.quats, q)
    assert err.max() <= ROTATION_BOUND_DEG, err.max()
    assert err.max() > 0.15 and np.median(err) < 0.1, (err.max(), np.median(err))


def test_fractional_bits_rule() -> None:
    assert fractional_bits_for(np.array([[3.0, -1.0, 0.0]])) == 21
    assert fractional_bits_for(np.array([[0.0, -3.0, 0.0]])) == 21  # |x|, either sign
    assert fractional_bits_for(np.array([[0.75, 0.0, 0.0]])) == 23
    edge = np.float32((2**23 - 1) / 2**21)
    assert fractional_bits_for(np.array([[edge, 0, 0]])) == 21  # exactly the largest int24
    assert fractional_bits_for(np.array([[np.nextafter(edge, np.float32(4)), 0, 0]])) == 20
    assert fractional_bits_for(np.array([[2.0**23 - 1, 0, 0]])) == 0
    assert fractional_bits_for(np.zeros((0, 3))) == 30 and fractional_bits_for(np.zeros((4, 3))) == 30
    assert fractional_bits_for(np.array([[1e-9, 0, 0]])) == 30
    with pytest.raises(ValueError, match="24-bit range"):
        fractional_bits_for(np.array([[2.0**23, 0, 0]]))
    g = random_gaussians(100, seed=2)
    with pytest.raises(ValueError, match="do not fit 24 bits"):
        encode_spz(g, fractional_bits=fractional_bits_for(g.means) + 1)
    h, _ = encode_spz(g, fractional_bits=12)  # Niantic's fixed choice, where the scene fits it
    assert h.fractional_bits == 12


def test_large_scene_keeps_the_grid() -> None:
    g = random_gaussians(1000, seed=4)
    g.means[0] = torch.tensor([5000.0, -20.0, 1.0])  # one far Gaussian sets the grid for all
    h, stream = encode_spz(g)
    assert h.fractional_bits == 10  # floor(log2(8388607 / 5000))
    _, back = decode_spz(stream)
    assert_within_spz_bounds(back, g, 10, "far scene")


def test_empty_scene(tmp_path: Path) -> None:
    g = random_gaussians(0, sh_degree=2)
    back = read_spz(write_spz(tmp_path / "empty.spz", g))
    assert len(back) == 0 and back.sh_degree == 2


def test_version_2_is_read() -> None:
    """A hand-made version-2 stream (rotations as x, y, z bytes, b / 127.5 - 1) decodes."""
    stream = (b"NGSP" + struct.pack("<II", 2, 1) + bytes([0, 12, 0, 0])
              + bytes([0x00, 0x10, 0x00, 0x00, 0xF0, 0xFF, 0x00, 0x00, 0x00])  # x = 1, y = -1, z = 0
              + bytes([255]) + bytes([128, 128, 128]) + bytes([160, 160, 160])
              + bytes([191, 128, 128]))  # x = 0.498, y = z = 0.004 (w derived, >= 0)
    header, g = decode_spz(stream)
    assert header.version == 2 and header.fractional_bits == 12
    assert g.means.tolist() == [[1.0, -1.0, 0.0]]
    assert g.opacities.item() == 1.0 and torch.allclose(g.scales, torch.ones(1, 3))
    xyz = np.array([191, 128, 128]) / 127.5 - 1.0
    expected = torch.tensor([[math.sqrt(1 - (xyz**2).sum()), *xyz]])
    assert rotation_error_deg(g.quats, expected).max() < 1e-3


def test_refuses_bad_gaussians_and_leaves_the_target(tmp_path: Path) -> None:
    target = tmp_path / "scene.spz"
    target.write_bytes(b"previous")
    good = random_gaussians(10, seed=5)
    cases = {
        "non-finite": Gaussians(good.means.clone().fill_(math.nan), good.quats, good.scales, good.opacities,
                                good.colors),
        "opacities must lie": Gaussians(good.means, good.quats, good.scales, good.opacities * 2, good.colors),
        "scales must be": Gaussians(good.means, good.quats, -good.scales, good.opacities, good.colors),
        "zero quaternion": Gaussians(good.means, torch.zeros(10, 4), good.scales, good.opacities, good.colors),
        "SH degree 5": Gaussians(good.means, good.quats, good.scales, good.opacities, good.colors,
                                 torch.zeros(10, 35, 3)),
    }
    for needle, g in cases.items():
        with pytest.raises(ValueError, match=needle):
            write_spz(target, g)
    assert target.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.spz"]  # no temporary file left


def test_reader_errors(tmp_path: Path) -> None:
    def bad(name: str, data: bytes, needle: str) -> None:
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(SpzFormatError, match=needle):
            read_spz(p)

    good = write_spz(tmp_path / "good.spz", random_gaussians(500, seed=6)).read_bytes()
    bad("text.spz", b"hello world", "no gzip stream")
    bad("v4.spz", b"NGSP" + struct.pack("<I", 4) + bytes(24), "version 4")
    bad("magic.spz", gzip.compress(b"PLY!" + bytes(12)), "not an SPZ file")
    bad("v9.spz", gzip.compress(b"NGSP" + struct.pack("<II", 9, 0) + bytes(4)), "version 9")
    bad("short.spz", gzip.compress(gzip.decompress(good)[:-5]), "truncated")
    bad("cut.spz", good[: len(good) // 2], "truncated gzip|corrupt gzip")
    with pytest.raises(SpzFormatError, match="not a gzip"):
        read_spz_header(tmp_path / "text.spz")


@pytest.mark.parametrize("size", [0, 1, 1000, 3 * 65536, 3 * 65536 + 7, 200_001])
def test_parallel_gzip_is_one_ordinary_member(size: int) -> None:
    rng = np.random.default_rng(size)
    data = np.repeat(rng.integers(0, 8, size // 3 + 1, dtype=np.uint8), 3)[:size]  # compressible
    one = b"".join(gzip_parallel(data, threads=1, chunk_size=65536))
    three = b"".join(gzip_parallel(data, threads=3, chunk_size=65536))
    assert one == three  # the bytes do not depend on the thread count
    assert gzip.decompress(one) == data.tobytes()
    d = zlib.decompressobj(wbits=31)  # a single member: nothing after its end
    assert d.decompress(one) == data.tobytes() and d.eof and d.unused_data == b""


def test_parallel_gzip_strategies_by_part() -> None:
    data = np.random.default_rng(1).integers(0, 4, 300_000, dtype=np.uint8).tobytes()
    parts = [(100_000, zlib.Z_RLE), (100_003, zlib.Z_DEFAULT_STRATEGY), (300_000, zlib.Z_HUFFMAN_ONLY)]
    packed = gzip_parallel(data, threads=2, chunk_size=65536, strategies=parts)
    assert gzip.decompress(b"".join(packed)) == data
    assert len(packed) == 2 + 2 + 1 + 4  # header, trailer; pieces cut at every end as well
    for bad in ([(10, zlib.Z_RLE)], [(200_000, 0), (100_000, 0), (300_000, 0)]):
        with pytest.raises(ValueError, match="increasing ends"):
            gzip_parallel(data, strategies=bad)


def test_parallel_gzip_pieces_reach_into_the_piece_before() -> None:
    """Each piece is primed with the 32 KiB before it, so a pattern repeated across pieces is
    stored once: unprimed pieces would each hold the 1000 random bytes again."""
    block = np.random.default_rng(0).integers(0, 256, 1000, dtype=np.uint8)
    data = np.tile(block, 300).tobytes()  # 300 kB, 5 pieces of 64 KiB
    packed = b"".join(gzip_parallel(data, threads=2, chunk_size=65536))
    assert gzip.decompress(packed) == data
    unprimed = 0
    for lo in range(0, len(data), 65536):
        c = zlib.compressobj(1, zlib.DEFLATED, -15)
        unprimed += len(c.compress(data[lo:lo + 65536]) + c.flush(zlib.Z_SYNC_FLUSH))
    assert len(packed) < unprimed - 4 * 900, (len(packed), unprimed)


def test_parse_export_and_write_exports(tmp_path: Path) -> None:
    assert parse_export("ply,spz") == ("ply", "spz") == parse_export(" SPZ , ply,spz")
    assert parse_export("spz") == ("spz",)
    for text, needle in (("", "at least one"), (",", "at least one"), ("ply,obj", "unknown format obj")):
        with pytest.raises(ValueError, match=needle):
            parse_export(text)
    g = random_gaussians(300, sh_degree=1, seed=7)
    assert write_exports(tmp_path, g, ["spz", "ply"]) == {"gaussians": "gaussians.ply", "spz": "scene.spz"}
    assert_within_spz_bounds(read_spz(tmp_path / "scene.spz"), read_ply(tmp_path / "gaussians.ply"),
                             fractional_bits_for(g.means), "exports")


# --- real clients --------------------------------------------------------------------------------

@pytest.mark.parametrize("degree", [0, 3])
def test_splat_transform_reads_our_spz(tmp_path: Path, degree: int) -> None:
    g = random_gaussians(3000, sh_degree=degree, seed=20 + degree)
    path = write_spz(tmp_path / "scene.spz", g, chunk_size=65536)  # several gzip pieces
    header = read_spz_header(path)
    stats = json.loads(_splat_transform(str(path), "--stats", "json", "null"))
    assert stats["format"] == "spz" and stats["numGaussians"] == len(g) and stats["shBands"] == degree
    assert stats["model"] == "default"  # the antialiased flag is off
    out = tmp_path / "from_spz.ply"
    _splat_transform(str(path), str(out))
    theirs = read_ply(out)  # splat-transform's decoding, in the order of the file
    assert_within_spz_bounds(theirs, g, header.fractional_bits, "splat-transform")
    ours = read_spz(path)  # and the two decoders agree to float32 rounding
    assert torch.equal(theirs.means, ours.means)
    for name in ("opacities", "colors", "scales", "sh_rest"):
        a, b = getattr(theirs, name), getattr(ours, name)
        if a is not None:
            assert torch.allclose(a, b, rtol=1e-5, atol=1.5e-6), name
    assert rotation_error_deg(theirs.quats, ours.quats).max() < 1e-3


@pytest.mark.parametrize("degree", [0, 3])
def test_niantic_loader_reads_our_spz(tmp_path: Path, degree: int) -> None:
    g = random_gaussians(3000, sh_degree=degree, seed=30 + degree)
    path = write_spz(tmp_path / "scene.spz", g, chunk_size=65536)
    info, theirs = _niantic_load(path, tmp_path / "niantic")
    assert info == {"numPoints": len(g), "shDegree": degree, "antialiased": False}
    assert_within_spz_bounds(theirs, g, read_spz_header(path).fractional_bits, "Niantic's loader")


def test_niantic_encoder_writes_what_we_write(tmp_path: Path) -> None:
    """Niantic's own encoder (WebAssembly, via splat-transform --spz-version 3) on the same scene.

    It always uses 12 fractional bits, so ours is asked for 12 too. It rounds SH to 8 bits and then
    to the 5- or 4-bit level (we round once), so SH bytes may differ by one level.
    """
    g = random_gaussians(5000, sh_degree=3, seed=40)
    ply = write_ply(tmp_path / "g.ply", g)
    theirs_path = tmp_path / "niantic.spz"
    _splat_transform("--spz-version", "3", str(ply), str(theirs_path))
    # its double rounding of SH adds up to half an 8-bit step to our SH bounds
    assert_within_spz_bounds(read_spz(theirs_path), g, 12, "Niantic's encoder, read by us", sh_slack=1 / 256)

    theirs = np.frombuffer(gzip.decompress(theirs_path.read_bytes()), dtype=np.uint8)
    ours = np.frombuffer(gzip.decompress(write_spz(tmp_path / "ours.spz", g, fractional_bits=12).read_bytes()),
                         dtype=np.uint8)
    assert theirs[:16].tobytes() == ours[:16].tobytes()
    a, b = _blocks(theirs, len(g), 3), _blocks(ours, len(g), 3)

    def int24(x: np.ndarray) -> np.ndarray:
        v = x.reshape(-1, 3, 3).astype(np.int64)
        return ((v[..., 0] | v[..., 1] << 8 | v[..., 2] << 16) ^ 0x800000) - 0x800000

    dp = np.abs(int24(a["positions"]) - int24(b["positions"]))
    assert dp.max() <= 1 and (dp > 0).mean() < 1e-3  # rounding float32 products vs float64
    for name in ("alphas", "colors", "scales"):
        d = np.abs(a[name].astype(int) - b[name].astype(int))
        assert d.max() <= 1 and (d > 0).mean() < 1e-3, name
    ra, rb = a["rotations"].copy().view("<u4").ravel(), b["rotations"].copy().view("<u4").ravel()
    assert (ra != rb).mean() < 1e-3
    ds = np.abs(a["sh"].astype(int) - b["sh"].astype(int))
    assert ds[:, :9].max() <= 8 and ds[:, 9:].max() <= 16 and (ds > 0).mean() < 0.1


# --- end to end ----------------------------------------------------------------------------------

runner = CliRunner()


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory):
    from structsplat.models.presets import create_model, save_checkpoint

    fixtures = REPO / "tests" / "fixtures"
    model = create_model("structsplat-small", weights=fixtures / "structsplat_small" / "weights.safetensors").model
    return save_checkpoint(model, tmp_path_factory.mktemp("ckpt") / "small", preset="structsplat-small")


def _reconstruct(out: Path, checkpoint, *extra: str):
    args = ["reconstruct", str(REPO / "examples" / "fox" / "images"), "--out", str(out), "--model",
            str(checkpoint), "--no-flythrough", "--no-preview", "--no-colmap", "--no-depth", "--json", *extra]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_reconstruct_writes_scene_spz(tmp_path: Path, small_checkpoint) -> None:
    out = tmp_path / "fox"
    summary = _reconstruct(out, small_checkpoint)
    assert summary["outputs"]["spz"] == str(out / "scene.spz")
    report = json.loads((out / "report.json").read_text())
    assert report["outputs"]["spz"] == "scene.spz" and report["outputs"]["gaussians"] == "gaussians.ply"
    ply, spz = read_ply(out / "gaussians.ply"), read_spz(out / "scene.spz")
    assert len(spz) == summary["gaussians"] > 0
    assert_within_spz_bounds(spz, ply, read_spz_header(out / "scene.spz").fractional_bits, "reconstruct")
    assert (out / "scene.spz").stat().st_size < (out / "gaussians.ply").stat().st_size / 3


def test_export_choices_and_render_export(tmp_path: Path, small_checkpoint) -> None:
    only_ply = tmp_path / "ply"
    summary = _reconstruct(only_ply, small_checkpoint, "--export", "ply")
    assert "spz" not in summary["outputs"] and not (only_ply / "scene.spz").exists()

    only_spz = tmp_path / "spz"
    summary = _reconstruct(only_spz, small_checkpoint, "--export", "spz")
    assert "gaussians" not in summary["outputs"] and not (only_spz / "gaussians.ply").exists()
    assert "ply_file_path" not in json.loads((only_spz / "transforms.json").read_text())
    # render finds scene.spz when there is no gaussians.ply, and --export writes the chosen files
    renders = tmp_path / "renders"
    result = runner.invoke(app, ["render", str(only_spz), "--out", str(renders), "--no-views",
                                    "--export", "ply,spz", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["written"] == [str(renders / "gaussians.ply"), str(renders / "scene.spz")]
    source, again = read_spz(only_spz / "scene.spz"), read_spz(renders / "scene.spz")
    for name in ("means", "opacities", "colors", "scales"):  # values on the grid encode to themselves
        assert torch.equal(getattr(source, name), getattr(again, name)), name
    # a rotation whose two largest components are within a step may be stored the other way round
    assert rotation_error_deg(source.quats, again.quats).max() <= ROTATION_BOUND_DEG
    assert_within_spz_bounds(read_ply(renders / "gaussians.ply"), source, 30, "render --export ply")


def test_bad_export_is_refused_before_the_model_loads(tmp_path: Path, monkeypatch) -> None:
    import structsplat.models.presets as presets
    import structsplat.pipeline as pipeline

    def spy(*args, **kwargs):
        raise AssertionError("the model was loaded")

    monkeypatch.setattr(presets, "create_model", spy)
    monkeypatch.setattr(pipeline, "create_model", spy)
    out = tmp_path / "results" / "scene"
    for cmd in (["reconstruct", str(REPO / "examples" / "fox" / "images"), "--out", str(out)],
                ["render", str(tmp_path / "missing"), "--out", str(tmp_path / "r")]):
        result = runner.invoke(app, [*cmd, "--export", "ply,obj"])
        assert result.exit_code == 2, result.output
        err = result.stderr.strip()
        assert len(err.splitlines()) == 1 and "--export 'ply,obj': unknown format obj" in err, err
    assert not out.parent.exists() and not (tmp_path / "r").exists()
