"""The bad-input corpus: every case run through the CLI, its input made here in ``tmp_path``.

A case that must fail checks: the exit code (2 bad input, 1 failure while running), one line
``structsplat: error: ...`` naming the input and what is wrong, no traceback (the command runs
without ``--debug``), no output folder and no hidden partial folder, and every file and folder that
existed before the run is still there with the same bytes (nothing of the user's overwritten, nothing
new left behind). A valid-but-unusual input (grey, RGBA, CMYK, palette, 16-bit, EXIF-rotated, mixed
sizes, a 12000x9000 photo, non-ASCII and space paths, variable frame rate) must succeed, and its
``views/*.png`` (the exact model inputs) must match what an independent decoder (Pillow, or the
arrays the test wrote) gives for the same file.

Reconstructions use the bundled ``structsplat-lite`` (112x196, loads in a fraction of a second)
without the fly-through. The cases that need a real process (SIGINT, SIGKILL, a read-only mount, a
full tmpfs) run ``python -m structsplat_cli`` in a subprocess.
"""

from __future__ import annotations

import errno
import fractions
import hashlib
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from PIL import Image, ImageOps
from typer.testing import CliRunner

from structsplat_cli.app import app

runner = CliRunner()
LITE = ["--model", "structsplat-lite", "--no-flythrough", "--no-preview", "-q"]
LITE_SIZE = (112, 196)  # (height, width) of structsplat-lite's inputs
REPO = Path(__file__).parents[2]


# --- inputs ------------------------------------------------------------------------------------

def texture(h: int, w: int, seed: int) -> np.ndarray:
    """A smooth random colour texture, uint8 RGB [h, w, 3]."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (max(2, h // 8), max(2, w // 8), 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def write_rgb(path: Path, rgb: np.ndarray, **params) -> Path:
    """Write an RGB uint8/uint16 array with OpenCV (format from the suffix)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(path.suffix if path.suffix != ".jpeg" else ".jpg", rgb[..., ::-1].copy(), *params.values())
    assert ok
    path.write_bytes(buf.tobytes())
    return path


def photos(folder: Path, n: int = 2, size: tuple[int, int] = (60, 80), suffix: str = ".png",
           seed: int = 0) -> list[Path]:
    """``n`` different textured photos ``shot_1``..``shot_n``."""
    return [write_rgb(folder / f"shot_{k + 1}{suffix}", texture(*size, seed + k)) for k in range(n)]


def video(path: Path, frames: list[np.ndarray], *, fps: int = 10, pts_ms: list[int] | None = None,
          faststart: bool = False) -> Path:
    """An H.264 mp4 of RGB frames; ``pts_ms`` gives each frame's time in milliseconds (variable rate)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", options={"movflags": "+faststart"} if faststart else {}) as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        if pts_ms is not None:
            s.time_base = s.codec_context.time_base = fractions.Fraction(1, 1000)
        for k, f in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            if pts_ms is not None:
                frame.pts, frame.time_base = pts_ms[k], fractions.Fraction(1, 1000)
            for p in s.encode(frame):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def panning(n: int, h: int = 64, w: int = 96) -> list[np.ndarray]:
    """Frames of a camera panning over a texture, 3 pixels a frame."""
    wide = texture(h, w + 3 * n, 7)
    return [wide[:, 3 * k:3 * k + w] for k in range(n)]


# --- what the outputs must be --------------------------------------------------------------------

def reference_views(refs: list[np.ndarray]) -> list[np.ndarray]:
    """The model inputs the CLI must write for these decoded images (RGB float in [0, 1]), as views/*.png."""
    from structsplat.inputs.preprocess import preprocess_images

    pre = preprocess_images([np.asarray(r, np.float32) for r in refs], LITE_SIZE)
    out = pre.images.permute(0, 2, 3, 1).numpy()
    if pre.transposed:
        out = out.transpose(0, 2, 1, 3)
    return [np.round(np.clip(v, 0, 1) * 255) for v in out]


def written_view(out: Path, name: str) -> np.ndarray:
    img = cv2.imread(str(out / "views" / f"{name}.png"), cv2.IMREAD_COLOR)
    assert img is not None, f"views/{name}.png missing"
    return img[..., ::-1].astype(np.float64)


def check_views(out: Path, refs: dict[str, np.ndarray], mean_tol: float = 1.0, max_tol: float = 6.0) -> None:
    """views/NAME.png equal the model inputs made from ``refs`` (within ``mean_tol``/``max_tol`` of 255)."""
    report = json.loads((out / "report.json").read_text())
    names = [f["name"] for f in report["frames"]]
    assert sorted(names) == sorted(refs), names
    for name, expected in zip(names, reference_views([refs[n] for n in names]), strict=True):
        got = written_view(out, name)
        assert got.shape == expected.shape, (name, got.shape, expected.shape)
        diff = np.abs(got - expected)
        assert diff.mean() <= mean_tol and diff.max() <= max_tol, (name, diff.mean(), diff.max())


def pil_rgb(path: Path) -> np.ndarray:
    """Pillow's decode (EXIF orientation applied), RGB float in [0, 1]."""
    with Image.open(path) as im:
        return np.asarray(ImageOps.exif_transpose(im).convert("RGB"), np.float32) / 255.0


def f32(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float32) / (65535.0 if rgb.dtype == np.uint16 else 255.0)


# --- the generic run and checks ------------------------------------------------------------------

def tree(root: Path) -> dict[str, str | None]:
    """Every path under ``root`` (symlinks not followed) -> sha256 of a file, the target of a link, None."""
    out: dict[str, str | None] = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            p = Path(folder) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "-> " + os.readlink(p)
            elif p.is_file():
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            else:
                out[rel] = None
    return out


@dataclass
class Ctx:
    """Where a case builds its input (``src``) and where its output goes (``out``, parent absent)."""

    src: Path
    out: Path
    monkeypatch: pytest.MonkeyPatch
    request: pytest.FixtureRequest


@dataclass
class Case:
    build: Callable[[Ctx], list | tuple[list, Callable[[], None]]]
    code: int
    needles: tuple[str, ...]
    model_may_load: bool  # False: the input or option is at fault and must be found before any model is made


CASES: dict[str, Case] = {}


def case(code: int, *needles: str, model_may_load: bool | None = None):
    """Register ``build(ctx) -> CLI arguments`` as a corpus case; it may return (args, check) where
    ``check()`` asserts more after the run. By default a case exiting 2 must stop before the model."""

    def register(build):
        CASES[build.__name__] = Case(build, code, needles, code != 2 if model_may_load is None else model_may_load)
        return build

    return register


def run_case(name: str, tmp_path: Path, monkeypatch, request) -> None:
    c = CASES[name]
    ctx = Ctx(tmp_path / "in", tmp_path / "results" / "scene", monkeypatch, request)
    ctx.src.mkdir()
    built = c.build(ctx)
    args, check = built if isinstance(built, tuple) else (built, None)
    import structsplat.models.presets as presets
    import structsplat.pipeline as pipeline

    made = []

    def create_model(*args, **kwargs):
        made.append(args)
        return real_create(*args, **kwargs)

    real_create = presets.create_model
    monkeypatch.setattr(presets, "create_model", create_model)
    monkeypatch.setattr(pipeline, "create_model", create_model)
    before = tree(tmp_path)
    with warnings.catch_warnings(record=True) as caught:  # a warning would be more lines on the user's stderr
        warnings.simplefilter("always")
        result = runner.invoke(app, [str(a) for a in args])
    after = tree(tmp_path)
    hidden = (ResourceWarning, DeprecationWarning, PendingDeprecationWarning, ImportWarning)  # Python hides these
    shown = [f"{w.category.__name__}: {w.message}" for w in caught if not issubclass(w.category, hidden)]
    assert not shown, shown
    assert "Traceback" not in result.output, result.output
    assert result.exit_code == c.code, (result.output, repr(result.exception))
    changed = [p for p, h in before.items() if after.get(p, "gone") != h]
    assert not changed, f"the run changed or removed what was there: {changed}"
    if c.code == 0:
        assert check is not None
        assert result.stderr.strip() == "", result.stderr  # -q: nothing to say
        assert (ctx.out / "report.json").is_file()
        check()
        return
    if check is not None:
        check()
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("structsplat: error: "), result.stderr
    for needle in c.needles:
        assert needle in lines[0], lines[0]
    # the line names the input at fault: a path given on the command line (or a file in it), the INPUT
    # argument (a glob), or the model
    named = [str(a) for a in args if isinstance(a, Path)] + [str(args[1])]
    named += [str(args[k + 1]) for k, a in enumerate(args[:-1]) if a == "--model" and args[k + 1] != "structsplat-lite"]
    assert any(n in lines[0] for n in named), (lines[0], named)
    new = sorted(set(after) - set(before))
    assert not new, f"a failed run left {new}"
    assert c.model_may_load or not made, "the model was made before the error was found"


# --- images: bad -----------------------------------------------------------------------------------

@case(2, "holds no images")
def empty_folder(t):
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(2, "1 usable images", "2 views")
def folder_with_one_image(t):
    photos(t.src, 1)
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(2, "shot_3.jpg", "the file is empty (0 bytes)")
def zero_byte_file(t):
    photos(t.src, 2, suffix=".jpg")
    (t.src / "shot_3.jpg").write_bytes(b"")
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(2, "shot_2.jpg", "JPEG is truncated")
def truncated_jpeg(t):
    victim = photos(t.src, 3, suffix=".jpg")[1]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(2, "shot_2.png", "PNG is truncated")
def truncated_png(t):
    victim = photos(t.src, 3)[1]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(2, "shot_3.jpg", "its content is PNG but its name says .jpg")
def png_named_jpg(t):
    photos(t.src, 2, suffix=".jpg")
    write_rgb(t.src / "shot_3.png", texture(60, 80, 5)).rename(t.src / "shot_3.jpg")
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(2, "notes.png", "not an image despite its .png name")
def text_named_png(t):
    photos(t.src, 2)
    (t.src / "notes.png").write_text("shopping list: eggs, milk\n")
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(2, "loop.jpg", "symbolic links")
def symlink_loop_in_folder(t):
    photos(t.src, 2, suffix=".jpg")
    (t.src / "loop.jpg").symlink_to("loop.jpg")
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(2, "gone.jpg", "cannot be read")
def dangling_symlink_in_folder(t):
    photos(t.src, 2, suffix=".jpg")
    (t.src / "gone.jpg").symlink_to(t.src / "deleted_long_ago.jpg")
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(2, "1 usable images", "2 views")
def recursive_glob_through_a_folder_loop(t):
    """``sub/up -> ..``: the glob reaches shot_1.jpg under 40 names; it is still one image."""
    photos(t.src, 1, suffix=".jpg")
    (t.src / "sub").mkdir()
    (t.src / "sub" / "up").symlink_to("..")
    return ["reconstruct", f"{t.src}/**/*.jpg", "--out", t.out, *LITE]


@case(2, "*.jpeg", "the glob matches no image files")
def glob_matching_nothing(t):
    photos(t.src, 2, suffix=".jpg")
    return ["reconstruct", f"{t.src}/*.jpeg", "--out", t.out, *LITE]


@case(2, "shots.txt", "listed file", "missing.jpg", "does not exist")
def list_file_with_missing_entry(t):
    photos(t.src, 2, suffix=".jpg")
    (t.src / "shots.txt").write_text("shot_1.jpg\n# a comment\nmissing.jpg\nshot_2.jpg\n")
    return ["reconstruct", t.src / "shots.txt", "--out", t.out, *LITE]


@case(2, "shots.txt", "names no images")
def list_file_with_only_comments(t):
    (t.src / "shots.txt").write_text("# to do: add the photos\n\n")
    return ["reconstruct", t.src / "shots.txt", "--out", t.out, *LITE]


@case(2, "drawing.gif", "not a supported input")
def unsupported_single_file(t):
    Image.fromarray(texture(60, 80, 0)).save(t.src / "drawing.gif")
    return ["reconstruct", t.src / "drawing.gif", "--out", t.out, *LITE]


@case(2, "nothing_here", "no such file or folder")
def missing_input(t):
    return ["reconstruct", t.src / "nothing_here", "--out", t.out, *LITE]


@case(2, "holds no images", "clip.mp4", "pass the video itself")
def folder_holding_only_a_video(t):
    video(t.src / "clip.mp4", panning(5))
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(2, "shot_2.png", "the same picture")
def duplicate_photos(t):
    first = photos(t.src, 1)[0]
    shutil.copy(first, t.src / "shot_2.png")
    return ["reconstruct", t.src, "--out", t.out, *LITE]


# --- images: valid but unusual, must succeed ---------------------------------------------------------

@case(0)
def png_16_bit(t):
    deep = [(texture(60, 80, k).astype(np.uint16) * 257 + np.uint16(k * 97)) for k in range(2)]
    for k, rgb in enumerate(deep):
        write_rgb(t.src / f"deep_{k}.png", rgb)
        assert cv2.imread(str(t.src / f"deep_{k}.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    return ["reconstruct", t.src, "--out", t.out, *LITE], lambda: check_views(
        t.out, {f"deep_{k}": f32(rgb) for k, rgb in enumerate(deep)})


@case(0)
def grayscale(t):
    grey = [cv2.cvtColor(texture(60, 80, k), cv2.COLOR_RGB2GRAY) for k in range(2)]
    cv2.imwrite(str(t.src / "grey_0.png"), grey[0])
    Image.fromarray(grey[1], "L").save(t.src / "grey_1.jpg", quality=95)
    refs = {"grey_0": f32(np.repeat(grey[0][..., None], 3, 2)), "grey_1": pil_rgb(t.src / "grey_1.jpg")}
    return ["reconstruct", t.src, "--out", t.out, *LITE], lambda: check_views(t.out, refs)


@case(0)
def rgba(t):
    refs = {}
    for k in range(2):
        rgb = texture(60, 80, k)
        alpha = np.full((60, 80), 255, np.uint8)
        alpha[:, :20] = 0  # a transparent strip: composited over black
        alpha[:, 20:40] = 128
        Image.fromarray(np.dstack([rgb, alpha]), "RGBA").save(t.src / f"cutout_{k}.png")
        refs[f"cutout_{k}"] = f32(rgb) * (alpha[..., None] / 255.0)
    return ["reconstruct", t.src, "--out", t.out, *LITE], lambda: check_views(t.out, refs)


@case(0)
def cmyk_jpeg(t):
    for k in range(2):
        Image.fromarray(texture(60, 80, k)).convert("CMYK").save(t.src / f"print_{k}.jpg", quality=95)
        with Image.open(t.src / f"print_{k}.jpg") as im:
            assert im.mode == "CMYK"
    refs = {f"print_{k}": pil_rgb(t.src / f"print_{k}.jpg") for k in range(2)}
    return ["reconstruct", t.src, "--out", t.out, *LITE], lambda: check_views(t.out, refs, 1.5, 12)


@case(0)
def palette_png(t):
    for k in range(2):
        Image.fromarray(texture(60, 80, k)).quantize(64).save(t.src / f"indexed_{k}.png")
        with Image.open(t.src / f"indexed_{k}.png") as im:
            assert im.mode == "P"
    refs = {f"indexed_{k}": pil_rgb(t.src / f"indexed_{k}.png") for k in range(2)}
    return ["reconstruct", t.src, "--out", t.out, *LITE], lambda: check_views(t.out, refs)


@case(0)
def exif_rotated_phone_photos(t):
    """Stored landscape, EXIF orientation 6 (rotate 90 degrees clockwise to show): upright is portrait,
    red on top."""
    refs = {}
    for k in range(2):
        upright = texture(96, 64, k)
        upright[:48, :, 0] = 255  # the top half is red
        upright[48:, :, 0] = 0
        stored = np.ascontiguousarray(np.rot90(upright, 1))  # the sensor's rows
        exif = Image.Exif()
        exif[0x0112] = 6
        Image.fromarray(stored).save(t.src / f"IMG_{k}.jpg", quality=95, exif=exif)
        refs[f"IMG_{k}"] = pil_rgb(t.src / f"IMG_{k}.jpg")
        assert refs[f"IMG_{k}"].shape == (96, 64, 3)

    def check():
        check_views(t.out, refs, 1.5, 12)
        for name in refs:
            view = written_view(t.out, name)
            assert view.shape[0] > view.shape[1], "the view is not upright (portrait)"
            h = view.shape[0]
            assert view[: h // 2, :, 0].mean() > 200 and view[h // 2:, :, 0].mean() < 60, "red is not on top"

    return ["reconstruct", t.src, "--out", t.out, *LITE], check


@case(0)
def exif_rotated_large_photos(t):
    """Photos decoded reduced (1/2 inside libjpeg) with EXIF orientation 8: still upright. The reduction
    threshold is lowered to 256 pixels so that 600x450 photos take that path."""
    t.monkeypatch.setattr("structsplat.cameras.prepare.DECODE_MIN_SIDE", 256)  # where the views are decoded
    refs = {}
    for k in range(2):
        upright = texture(600, 450, k)
        upright[:300, :, 0] = 255  # the top half is red
        upright[300:, :, 0] = 0
        exif = Image.Exif()
        exif[0x0112] = 8  # rotate 90 degrees counter-clockwise to show
        Image.fromarray(np.ascontiguousarray(np.rot90(upright, -1))).save(t.src / f"DSC_{k}.jpg", quality=90,
                                                                          exif=exif)
        refs[f"DSC_{k}"] = pil_rgb(t.src / f"DSC_{k}.jpg")
        assert refs[f"DSC_{k}"].shape == (600, 450, 3)

    def check():
        check_views(t.out, refs, 1.5, 32)  # the scaled DCT differs from full decode + area at hard edges
        report = json.loads((t.out / "report.json").read_text())
        assert report["settings"]["preprocess"]["original_sizes"] == [[300, 225]] * 2  # decoded at 1/2
        for name in refs:
            view = written_view(t.out, name)
            h = view.shape[0]
            assert view.shape[0] > view.shape[1] and view[: h // 2, :, 0].mean() > 200 > 60 > view[h // 2:, :, 0].mean()

    return ["reconstruct", t.src, "--out", t.out, *LITE], check


@case(0)
def mixed_sizes_and_orientations(t):
    sizes = {"wide": (60, 80), "tall": (120, 90), "pano": (90, 200)}
    refs = {}
    for k, (name, size) in enumerate(sizes.items()):
        refs[name] = f32(texture(*size, k))
        write_rgb(t.src / f"{name}.png", texture(*size, k))

    def check():
        check_views(t.out, refs)
        report = json.loads((t.out / "report.json").read_text())
        assert report["settings"]["preprocess"]["original_sizes"] == [[90, 200], [120, 90], [60, 80]]  # pano, tall, wide
        assert report["transposed"] is False  # two of three are landscape

    # three views have cameras, so --refine auto would refine them; it changes no view this checks
    return ["reconstruct", t.src, "--out", t.out, "--views", 3, "--refine", "off", *LITE], check


@case(0)
def non_ascii_paths(t):
    folder = t.src / "Fotos für Jürgen — 東京"
    paths = [write_rgb(folder / f"café {k}.png", texture(60, 80, k)) for k in range(2)]
    out = t.out.parent / "Ausgabe ñ 出力"

    def check():
        check_views(out, {f"café_{k}": f32(texture(60, 80, k)) for k in range(2)})  # COLMAP names: no spaces
        report = json.loads((out / "report.json").read_text(encoding="utf-8"))
        assert report["inputs"] == [str(p) for p in paths]

    t.out = out
    return ["reconstruct", folder, "--out", out, *LITE], check


@case(0)
def space_in_paths(t):
    folder = t.src / "my photos" / "trip 1"
    for k in range(2):
        write_rgb(folder / f"shot {k}.jpg", texture(60, 80, k))
    out = t.out.parent / "my scene"
    t.out = out
    return ["reconstruct", f"{folder}/shot *.jpg", "--out", out, *LITE], lambda: check_views(
        out, {f"shot_{k}": pil_rgb(folder / f"shot {k}.jpg") for k in range(2)}, 1.5, 12)


@case(0)
def huge_photo_12000x9000(t):
    """Decoded at a reduced size inside the JPEG decoder: no 1 GB array (the peak is measured)."""
    with Image.new("RGB", (12000, 9000), (40, 80, 160)) as im:
        im.paste((220, 40, 30), (0, 0, 12000, 4500))  # red above, blue below
        im.paste((30, 200, 60), (0, 0, 6000, 9000))
        im.save(t.src / "huge.jpg", quality=60)
    write_rgb(t.src / "small.jpg", texture(60, 80, 1))
    peaks = []
    import structsplat.pipeline as pipeline

    real = pipeline.load_views

    def measured(*args, **kwargs):
        import tracemalloc

        tracemalloc.start()
        try:
            result = real(*args, **kwargs)
            peaks.append(tracemalloc.get_traced_memory()[1])
        finally:
            tracemalloc.stop()
        return result

    t.monkeypatch.setattr(pipeline, "load_views", measured)

    def check():
        assert peaks and peaks[0] < 160 * 2**20, f"decoding peaked at {peaks[0] / 2**20:.0f} MiB"
        view = written_view(t.out, "huge")
        assert view.shape == (LITE_SIZE[0], LITE_SIZE[1], 3)
        assert np.allclose(view[10, 10], (30, 200, 60), atol=12)  # top left green
        assert np.allclose(view[10, -10], (220, 40, 30), atol=12)  # top right red
        assert np.allclose(view[-10, -10], (40, 80, 160), atol=12)  # bottom right blue

    return ["reconstruct", t.src, "--out", t.out, *LITE], check


# --- videos ------------------------------------------------------------------------------------------

@case(2, "voice.mp4", "the file has no video stream")
def video_with_no_video_stream(t):
    with av.open(str(t.src / "voice.mp4"), "w") as c:
        s = c.add_stream("aac", rate=16000)
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 16000), np.float32), format="fltp", layout="mono")
        frame.sample_rate = 16000
        for p in [*s.encode(frame), *s.encode()]:
            c.mux(p)
    return ["reconstruct", t.src / "voice.mp4", "--out", t.out, *LITE]


@case(2, "cut.mp4", "not a readable video")
def truncated_mp4(t):
    """Cut in half: the index (moov, written last) is gone."""
    data = video(t.src / "full.mp4", panning(30)).read_bytes()
    (t.src / "full.mp4").unlink()
    (t.src / "cut.mp4").write_bytes(data[: len(data) // 2])
    return ["reconstruct", t.src / "cut.mp4", "--out", t.out, *LITE]


@case(2, "cut.mp4", "the file is truncated")
def truncated_mp4_faststart(t):
    """Cut in half with the index first (+faststart): the index promises frames the file lacks."""
    data = video(t.src / "full.mp4", panning(30), faststart=True).read_bytes()
    (t.src / "full.mp4").unlink()
    (t.src / "cut.mp4").write_bytes(data[: len(data) // 2])
    return ["reconstruct", t.src / "cut.mp4", "--out", t.out, *LITE]


@case(2, "still.mp4", "the video has 1 frames but 2 views were asked")
def one_frame_video(t):
    video(t.src / "still.mp4", panning(1))
    return ["reconstruct", t.src / "still.mp4", "--out", t.out, *LITE]


@case(2, "tripod.mp4", "the same picture")
def static_video(t):
    video(t.src / "tripod.mp4", panning(1) * 30)
    return ["reconstruct", t.src / "tripod.mp4", "--out", t.out, *LITE]


@case(2, "clip.mp4", "start=100s")
def start_past_the_end(t):
    video(t.src / "clip.mp4", panning(20))
    return ["reconstruct", t.src / "clip.mp4", "--out", t.out, "--start", "100s", *LITE]


@case(2, "photo.mp4", "its content is a JPEG image, not a video")
def jpeg_named_mp4(t):
    write_rgb(t.src / "photo.jpg", texture(60, 80, 0)).rename(t.src / "photo.mp4")
    return ["reconstruct", t.src / "photo.mp4", "--out", t.out, *LITE]


@case(0)
def variable_frame_rate(t):
    """Frames at irregular times; --start in seconds is measured on the real timestamps."""
    pts = [0, 40, 80, 300, 340, 700, 720, 1500, 1540, 1600]
    video(t.src / "phone.mp4", panning(len(pts)), pts_ms=pts)

    def check():
        frames = json.loads((t.out / "report.json").read_text())["frames"]
        assert [f["index"] for f in frames] == [5, 9]  # uniform over the frames from 0.5 s: 5..9
        assert [f["timestamp"] for f in frames] == pytest.approx([0.7, 1.6])

    # the network's cameras: uniform sampling over the range, no SfM choosing among its frames
    return ["reconstruct", t.src / "phone.mp4", "--out", t.out, "--start", "0.5s", "--cameras", "network", *LITE], check


# --- models and checkpoints ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def lite_checkpoint(tmp_path_factory):
    """structsplat-lite's weights in our checkpoint format (a folder the tests copy and damage)."""
    from structsplat.models.presets import create_model, save_checkpoint

    model = create_model("structsplat-lite").model
    return save_checkpoint(model, tmp_path_factory.mktemp("ckpt") / "lite", preset="structsplat-lite")


def _checkpoint(t: Ctx) -> Path:
    folder = t.src / "my-checkpoint"
    shutil.copytree(t.request.getfixturevalue("lite_checkpoint"), folder)
    photos(t.src / "photos", 2)
    return folder


@case(2, "unknown model 'structsplat-huge'", "presets:", model_may_load=True)
def unknown_preset(t):
    photos(t.src, 2)
    return ["reconstruct", t.src, "--out", t.out, "--model", "structsplat-huge", "--no-flythrough", "-q"]


@case(2, "model.safetensors", "keys do not fit", "wrong shape", "expected [32], found [31]", model_may_load=True)
def checkpoint_with_a_wrong_shape(t):
    from safetensors.torch import load_file, save_file

    folder = _checkpoint(t)
    state = load_file(str(folder / "model.safetensors"))
    key = "aggregator.frame_blocks.0.attn.q_norm.bias"
    state[key] = state[key][:31].clone()
    save_file(state, str(folder / "model.safetensors"))
    return ["reconstruct", t.src / "photos", "--out", t.out, "--model", folder, "--no-flythrough", "-q"]


@case(2, "model.safetensors", "not a readable safetensors file", model_may_load=True)
def truncated_safetensors(t):
    folder = _checkpoint(t)
    data = (folder / "model.safetensors").read_bytes()
    (folder / "model.safetensors").write_bytes(data[: len(data) // 2])
    return ["reconstruct", t.src / "photos", "--out", t.out, "--model", folder, "--no-flythrough", "-q"]


@case(2, "my-checkpoint", "not a structsplat checkpoint", "structsplat.json missing", model_may_load=True)
def checkpoint_folder_without_config(t):
    folder = _checkpoint(t)
    (folder / "structsplat.json").unlink()
    return ["reconstruct", t.src / "photos", "--out", t.out, "--model", folder, "--no-flythrough", "-q"]


@case(2, "predicted camera", "are these the model's trained weights?", model_may_load=True)
def checkpoint_with_nan_weights(t):
    from safetensors.torch import load_file, save_file

    folder = _checkpoint(t)
    state = load_file(str(folder / "model.safetensors"))
    for key in state:
        if key.startswith("camera_head."):
            state[key] = state[key].float().fill_(float("nan")).to(state[key].dtype)
    save_file(state, str(folder / "model.safetensors"))
    return ["reconstruct", t.src / "photos", "--out", t.out, "--model", folder, "--no-flythrough", "-q"]


class _RunsCode:
    """Unpickling this calls os.system: what a malicious checkpoint does."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch '{self.marker}'",)


@case(2, "evil.bin", "refused: loading it would unpickle code", "posix.system", model_may_load=True)
def pickle_that_would_run_code(t):
    marker = t.src / "code-ran"
    with open(t.src / "evil.bin", "wb") as f:
        pickle.dump({"gaussian_predictor.weight": _RunsCode(marker)}, f)
    return ["eval", "structsplat-small", REPO / "examples" / "fox", "--weights", t.src / "evil.bin", "-q"], \
        lambda: not marker.exists() or pytest.fail("the pickle ran code")


# --- the output folder ---------------------------------------------------------------------------------

def _users_scene(t: Ctx) -> None:
    """A folder of the user's where the output would go."""
    t.out.mkdir(parents=True)
    (t.out / "notes.txt").write_text("my notes, not to be lost\n")
    (t.out / "gaussians.ply").write_bytes(b"ply\nthe user's own splats\n")


@case(2, "scene", "output folder exists; pass --force")
def output_folder_exists(t):
    photos(t.src, 2)
    _users_scene(t)
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(2, "scene", "exists and is not a folder")
def output_is_a_file(t):
    photos(t.src, 2)
    t.out.parent.mkdir()
    t.out.write_text("a file of the user's\n")
    return ["reconstruct", t.src, "--out", t.out, "--force", *LITE]


@case(2, "cannot create the output folder", "is not a folder")
def output_under_a_file(t):
    photos(t.src, 2)
    t.out.parent.mkdir()
    (t.out.parent / "file").write_text("x\n")
    t.out = t.out.parent / "file" / "scene"
    return ["reconstruct", t.src, "--out", t.out, *LITE]


def _disk_full_at(t: Ctx, victim: str) -> None:
    """Every write into the output's temporary file for ``victim`` fails with ENOSPC (the atomic writers'
    file objects are wrapped: the first ``write`` to that file raises, as a full disk does)."""
    import structsplat.runtime.atomic as atomic

    real_open = open
    folder, base = os.path.split(victim)
    stem, suffix = os.path.splitext(base)

    class Full:
        def __init__(self, f, name):
            self._f, self._name = f, name

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device", self._name)

        def __getattr__(self, attr):
            return getattr(self._f, attr)

    def opener(file, mode="r", *args, **kwargs):
        f = real_open(file, mode, *args, **kwargs)
        path = Path(os.fspath(file))
        hit = (path.name.startswith(f".{stem}.") and path.name.endswith(f".tmp{suffix}")
               and (not folder or path.parent.name == folder))
        return Full(f, str(file)) if "w" in mode and hit else f

    t.monkeypatch.setattr(atomic, "open", opener, raising=False)


@case(1, "scene/gaussians.ply: No space left on device", "nothing was written to")
def disk_full_writing_the_splats(t):
    photos(t.src, 2)
    _disk_full_at(t, "gaussians.ply")
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(1, "scene/depth/shot_2.npy: No space left on device", "nothing was written to")
def disk_full_writing_a_depth_map(t):
    photos(t.src, 2)
    _disk_full_at(t, "depth/shot_2.npy")
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(1, "scene/report.json: No space left on device", "nothing was written to")
def disk_full_writing_the_last_file(t):
    photos(t.src, 2)
    _disk_full_at(t, "report.json")
    return ["reconstruct", t.src, "--out", t.out, *LITE]


@case(1, "scene/report.json: No space left on device", "scene is unchanged")
def disk_full_replacing_a_scene_with_force(t):
    """--force over the user's scene, and the disk fills: the old scene stays as it was."""
    photos(t.src, 2)
    _users_scene(t)
    _disk_full_at(t, "report.json")
    return ["reconstruct", t.src, "--out", t.out, "--force", *LITE]


# --- render and batch ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def lite_scene(tmp_path_factory):
    """A scene written by reconstruct with structsplat-lite."""
    root = tmp_path_factory.mktemp("scene")
    photos(root / "photos", 2)
    result = runner.invoke(app, ["reconstruct", str(root / "photos"), "--out", str(root / "scene"), *LITE])
    assert result.exit_code == 0, result.output
    return root / "scene"


@case(2, "gaussians.ply")
def render_a_scene_with_truncated_splats(t):
    scene = t.src / "scene"
    shutil.copytree(t.request.getfixturevalue("lite_scene"), scene)
    data = (scene / "gaussians.ply").read_bytes()
    (scene / "gaussians.ply").write_bytes(data[: len(data) // 3])
    t.out = t.src / "renders"
    return ["render", scene, "--out", t.out, "--backend", "torch", "-q"]


@case(2, "photos/gaussians.ply", "Gaussians file not found")
def render_a_folder_that_is_not_a_scene(t):
    photos(t.src / "photos", 2)
    t.out = t.src / "renders"
    return ["render", t.src / "photos", "--out", t.out, "--backend", "torch", "-q"]


# --- the parametrized run ----------------------------------------------------------------------------

@pytest.mark.parametrize("name", list(CASES))
def test_case(name, tmp_path, monkeypatch, request):
    run_case(name, tmp_path, monkeypatch, request)


# --- batch -----------------------------------------------------------------------------------------------

def test_batch_one_unusable_input_among_good_ones(tmp_path):
    """The good scene is written, the bad input is recorded with its reason, exit 1; again: nothing redone."""
    photos(tmp_path / "in" / "garden", 2)
    (tmp_path / "in" / "attic").mkdir()
    root = tmp_path / "scenes"
    args = ["batch", tmp_path / "in" / "garden", tmp_path / "in" / "attic", "--out", root, "--workers", 0,
            "--model", "structsplat-lite", "--no-flythrough", "-q"]
    for attempt in range(2):
        result = runner.invoke(app, [str(a) for a in args])
        assert result.exit_code == 1, (result.output, repr(result.exception))
        assert "Traceback" not in result.output
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("structsplat: error: 1 input(s) failed, first: "), lines
        assert "attic" in lines[0] and "holds no images" in lines[0]
        items = {i["name"]: i for i in json.loads((root / "batch_report.json").read_text())["items"]}
        assert items["garden"]["status"] == ("done" if attempt == 0 else "skipped")
        assert items["attic"]["status"] == "failed"
        assert sorted(p.name for p in root.iterdir()) == ["batch_report.json", "garden"]
        if attempt == 0:
            first = (root / "garden" / "report.json").read_bytes()
    assert (root / "garden" / "report.json").read_bytes() == first


# --- real processes: signals, a read-only mount, a full disk --------------------------------------------

def _python_cli(args: list, patch: str = "") -> list[str]:
    """``python -c`` running the CLI's entry point after ``patch`` (the allocator re-run is off so the
    patch stays in the process). Ctrl-C is Python's KeyboardInterrupt in it even where the test runner
    was started in the background (``make test &``), whose children inherit SIGINT ignored."""
    code = "import signal, sys\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n" + textwrap.dedent(patch) + (
        "\nfrom structsplat_cli.main import main\n"
        f"sys.argv = ['structsplat', *{[str(a) for a in args]!r}]\nmain()\n")
    return [sys.executable, "-c", code]


def _env(**extra) -> dict[str, str]:
    env = dict(os.environ, STRUCTSPLAT_ALLOCATOR="system", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", **extra)
    env["PYTHONPATH"] = os.pathsep.join(p for p in [str(REPO), env.get("PYTHONPATH", "")] if p)
    return env


def _wait_for(path: Path, proc: subprocess.Popen, seconds: float = 180) -> None:
    deadline = time.monotonic() + seconds
    while not path.exists():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the command ended ({proc.returncode}) before {path.name}: {err[-2000:]}")
        assert time.monotonic() < deadline, f"{path.name} did not appear"
        time.sleep(0.05)


def _one_error_line(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("structsplat: error: "), stderr
    return lines[0]


def test_sigint_during_inference(tmp_path):
    """Ctrl-C while the network runs: exit 1, one line, nothing written."""
    photos(tmp_path / "in", 2)
    started = tmp_path / "inference-started"
    patch = f"""
        from pathlib import Path
        from structsplat.models.structsplat import StructSplat
        _forward = StructSplat.forward
        def forward(self, *args, **kwargs):
            Path({str(started)!r}).touch()
            while True:  # an inference that lasts until the interrupt
                _forward(self, *args, **kwargs)
        StructSplat.forward = forward
    """
    out = tmp_path / "results" / "scene"
    before = tree(tmp_path)
    proc = subprocess.Popen(_python_cli(["reconstruct", tmp_path / "in", "--out", out, *LITE], patch),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        _wait_for(started, proc)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 1, err
    assert _one_error_line(err) == "structsplat: error: interrupted; nothing was written under the output name"
    assert tree(tmp_path) == {**before, "inference-started": tree(tmp_path)["inference-started"]}


def test_sigkill_of_batch_while_writing_then_the_same_command_again(tmp_path):
    """kill -9 while the second scene is being written (its report.json, the last file); the same batch
    command again finishes the rest: every scene done exactly once, none half-written counted as done."""
    names = ("alpha", "beta", "gamma")
    for k, name in enumerate(names):
        photos(tmp_path / "in" / name, 2, seed=10 * k)
    root = tmp_path / "scenes"
    stuck = tmp_path / "stuck-writing-beta"
    patch = f"""
        import time
        from pathlib import Path
        import structsplat.outputs.reconstruction as scene_folder
        _write = scene_folder.write_json_atomic
        def write_json_atomic(path, obj, **kwargs):
            marker = Path({str(stuck)!r})
            if ".beta.partial-" in str(path) and not marker.exists():
                marker.touch()
                time.sleep(600)  # killed here, the scene half-written
            return _write(path, obj, **kwargs)
        scene_folder.write_json_atomic = write_json_atomic
    """
    command = _python_cli(["batch", *(tmp_path / "in" / n for n in names), "--out", root, "--workers", 0,
                           "--model", "structsplat-lite", "--no-flythrough", "-q"], patch)
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        _wait_for(stuck, proc)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert (root / "alpha" / "report.json").is_file() and not (root / "beta").exists()
    assert [p.name for p in root.iterdir() if p.name.startswith(".beta.partial-")], "not killed mid-write"
    status = {i["name"]: i["status"] for i in json.loads((root / "batch_report.json").read_text())["items"]}
    assert status == {"alpha": "done", "beta": "pending", "gamma": "pending"}
    alpha = tree(root / "alpha")

    again = subprocess.run(command, capture_output=True, text=True, env=_env(), timeout=300)
    assert again.returncode == 0, again.stderr
    assert "Traceback" not in again.stderr
    status = {i["name"]: i["status"] for i in json.loads((root / "batch_report.json").read_text())["items"]}
    assert status == {"alpha": "skipped", "beta": "done", "gamma": "done"}
    assert tree(root / "alpha") == alpha  # not redone
    assert sorted(p.name for p in root.iterdir()) == ["alpha", "batch_report.json", "beta", "gamma"]  # no partials
    for name in names:
        report = json.loads((root / name / "report.json").read_text())
        assert report["inputs"] == [str(tmp_path / "in" / name / f"shot_{k}.png") for k in (1, 2)]
        assert (root / name / "gaussians.ply").is_file()


def _namespaces_work() -> bool:
    """Whether this machine lets us make private mounts (unprivileged user + mount namespaces, or root)."""
    if not sys.platform.startswith("linux") or shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=4k tmpfs /mnt || "
                            "mount -t tmpfs -o size=4k tmpfs /tmp"], capture_output=True)
    return probe.returncode == 0


def test_output_under_a_read_only_folder(tmp_path):
    photos(tmp_path / "in", 2)
    ro = tmp_path / "readonly"
    ro.mkdir()
    (ro / "keep.txt").write_text("the user's\n")
    out = ro / "results" / "scene"
    args = ["reconstruct", tmp_path / "in", "--out", out, *LITE]
    before = tree(tmp_path)
    if os.geteuid() != 0:  # the permission bits are enough
        ro.chmod(0o555)
        try:
            result = runner.invoke(app, [str(a) for a in args])
        finally:
            ro.chmod(0o755)
        code, err = result.exit_code, result.stderr
    else:  # root ignores permission bits: a read-only bind mount in a private mount namespace
        if not _namespaces_work():
            pytest.skip("running as root without mount namespaces: no way to make a folder read-only here")
        script = 'ro=$1; shift; mount --bind "$ro" "$ro" && mount -o remount,bind,ro "$ro" && exec "$@"'
        proc = subprocess.run(["unshare", "-rm", "sh", "-c", script, "sh", str(ro), sys.executable, "-m",
                               "structsplat_cli", *map(str, args)], capture_output=True, text=True, env=_env(),
                              timeout=300)
        code, err = proc.returncode, proc.stderr
    assert code == 2, err
    line = _one_error_line(err)
    assert f"{out}: cannot create the output folder ({ro} is not writable)" in line, line
    assert tree(tmp_path) == before


def test_disk_full_on_a_real_small_filesystem(tmp_path):
    """A 256 KiB tmpfs (a private mount): the kernel's ENOSPC, wherever it comes; exit 1, the filesystem empty."""
    if not _namespaces_work():
        pytest.skip("no private mounts here (needs user + mount namespaces, or root); the injected ENOSPC "
                    "cases above cover the write calls")
    photos(tmp_path / "in", 2)
    disk = tmp_path / "disk"
    disk.mkdir()
    script = ('d=$1; shift; mount -t tmpfs -o size=256k tmpfs "$d" || exit 99; "$@"; rc=$?; '
              'echo "left on the disk: [$(ls -A "$d")]"; exit $rc')
    proc = subprocess.run(["unshare", "-rm", "sh", "-c", script, "sh", str(disk), sys.executable, "-m",
                           "structsplat_cli", "reconstruct", str(tmp_path / "in"), "--out",
                           str(disk / "results" / "scene"), *LITE], capture_output=True, text=True, env=_env(),
                          timeout=300)
    assert proc.returncode == 1, proc.stderr
    line = _one_error_line(proc.stderr)
    assert "No space left on device while writing the outputs; nothing was written to" in line, line
    assert "left on the disk: []" in proc.stdout, proc.stdout
