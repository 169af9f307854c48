"""Input gathering, image decoding (EXIF, 16-bit, grey, RGBA), view sampling and its errors."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from structsplat.inputs.frames import (
    Frame,
    FramesError,
    exif_orientation,
    gather_frames,
    load_frames,
    load_image,
)
from structsplat.inputs.selection import sample_views
from structsplat.inputs.video import keyframe_indices
from structsplat.outputs.video import write_video

REPO = Path(__file__).resolve().parents[2]
APPLE = REPO / "examples" / "apple_video" / "apple.mp4"
FOX = REPO / "examples" / "fox"


def _tiff_orientation_block(orientation: int) -> bytes:
    """A minimal big-endian TIFF structure whose IFD0 holds only the Orientation tag (0x0112)."""
    entry = struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0)
    return b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1) + entry + struct.pack(">I", 0)


def _jpeg_with_exif(bgr: np.ndarray, orientation: int) -> bytes:
    """Encode a JPEG and splice an APP1 'Exif' segment right after the SOI marker."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    data = buf.tobytes()
    payload = b"Exif\x00\x00" + _tiff_orientation_block(orientation)
    app1 = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    return data[:2] + app1 + data[2:]


def _png_with_exif(bgr: np.ndarray, orientation: int) -> bytes:
    data = cv2.imencode(".png", bgr)[1].tobytes()
    body = _tiff_orientation_block(orientation)
    chunk = struct.pack(">I", len(body)) + b"eXIf" + body + struct.pack(">I", zlib.crc32(b"eXIf" + body))
    return data[:33] + chunk + data[33:]  # after the signature (8) and IHDR (25)


def _asymmetric_bgr(h: int = 24, w: int = 40) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 1] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    img[..., 0] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
    img[:6, :8, 2] = 255  # red block in the top-left corner
    return img


def _write(path: Path, image: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), image)
    return path


def _textured(seed: int, h: int = 96, w: int = 128) -> np.ndarray:
    """A sharp random-checker texture (BGR uint8)."""
    rng = np.random.default_rng(seed)
    cells = rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)
    return np.kron(cells, np.ones((8, 8, 1), np.uint8))


# --- decoding -------------------------------------------------------------------------------------

@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_matches_opencv(tmp_path, orientation):
    data = _jpeg_with_exif(_asymmetric_bgr(), orientation)
    path = tmp_path / f"o{orientation}.jpg"
    path.write_bytes(data)
    assert exif_orientation(data) == orientation
    ours = load_image(path)
    oracle = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)  # applies EXIF
    assert ours.shape == oracle.shape
    np.testing.assert_allclose(ours * 255.0, oracle, atol=0.51)
    if orientation == 6:  # rotate 90 degrees clockwise: the red corner goes to the top right
        assert ours.shape[:2] == (40, 24)
        assert ours[:5, -5:, 0].mean() > 0.8


def test_exif_orientation_in_png(tmp_path):
    path = tmp_path / "p.png"
    path.write_bytes(_png_with_exif(_asymmetric_bgr(), 8))
    image = load_image(path)
    assert image.shape[:2] == (40, 24)
    assert image[-5:, :5, 0].mean() > 0.9  # rotated 90 degrees counter-clockwise: top-left -> bottom-left


def test_sixteen_bit_grey_rgba_and_channel_order(tmp_path):
    v16 = np.full((8, 10, 3), 0, np.uint16)
    v16[..., 2] = 65535  # BGR: red channel full
    v16[..., 1] = 1000
    img = load_image(_write(tmp_path / "a16.png", v16))
    assert img.dtype == np.float32 and img.shape == (8, 10, 3)
    np.testing.assert_allclose(img[0, 0], [1.0, 1000 / 65535, 0.0], atol=1e-6)

    grey = np.arange(80, dtype=np.uint8).reshape(8, 10)
    img = load_image(_write(tmp_path / "g.png", grey))
    np.testing.assert_allclose(img, np.repeat(grey[..., None] / 255.0, 3, axis=2), atol=1e-6)

    grey16 = (np.arange(80, dtype=np.uint16) * 800).reshape(8, 10)
    img = load_image(_write(tmp_path / "g16.png", grey16))
    np.testing.assert_allclose(img[..., 1], grey16 / 65535.0, atol=1e-6)

    rgba = np.zeros((8, 10, 4), np.uint8)
    rgba[..., 1] = 200  # green
    rgba[:, :5, 3] = 255
    rgba[:, 5:, 3] = 0  # right half transparent -> black
    img = load_image(_write(tmp_path / "rgba.png", rgba))
    np.testing.assert_allclose(img[:, :5], np.broadcast_to([0, 200 / 255, 0], (8, 5, 3)), atol=1e-6)
    assert img[:, 5:].max() == 0.0

    for ext in (".bmp", ".tiff", ".webp"):
        bgr = _asymmetric_bgr()
        params = [cv2.IMWRITE_WEBP_QUALITY, 101] if ext == ".webp" else []
        assert cv2.imwrite(str(tmp_path / f"x{ext}"), bgr, params)
        np.testing.assert_allclose(load_image(tmp_path / f"x{ext}") * 255, bgr[..., ::-1], atol=0.51)


# --- gathering ------------------------------------------------------------------------------------

def test_folder_glob_and_list(tmp_path):
    for name in ("img10.png", "img2.png", "img1.jpg"):
        _write(tmp_path / name, _textured(1, 16, 16))
    (tmp_path / "notes.md").write_text("not an image")
    frames = gather_frames(tmp_path)
    assert [f.source.name for f in frames] == ["img1.jpg", "img2.png", "img10.png"]  # natural order
    assert [f.index for f in frames] == [0, 1, 2] and not any(f.video for f in frames)
    assert [f.name for f in frames] == ["img1", "img2", "img10"]
    assert frames[0].load().shape == (16, 16, 3)

    globbed = gather_frames(str(tmp_path / "img*.png"))
    assert [f.source.name for f in globbed] == ["img2.png", "img10.png"]

    (tmp_path / "sub").mkdir()
    listing = tmp_path / "sub" / "views.txt"
    listing.write_text("# chosen views\n../img10.png\n\n../img1.jpg\n")
    listed = gather_frames(listing)
    assert [f.source.name for f in listed] == ["img10.png", "img1.jpg"]

    _write(tmp_path / "img1.png", _textured(2, 16, 16))
    names = [f.name for f in gather_frames(tmp_path)]
    assert len(set(names)) == len(names)  # img1.jpg and img1.png get distinct names


def test_bundled_examples():
    fox = gather_frames(FOX, min_frames=12)  # scene/images/ layout
    assert len(fox) == 12 and fox[0].source.name == "0004.jpg"
    assert fox[0].load().shape == (640, 360, 3)  # portrait
    video = gather_frames(APPLE)
    assert len(video) == 50 and all(f.video for f in video)
    assert video[10].timestamp == pytest.approx(1.0) and video[10].name == "apple_00010"
    images = load_frames([video[49], fox[1], video[0]], size=(72, 128))
    assert [im.shape for im in images] == [(72, 128, 3)] * 3
    full = [cv2.resize(f.load(), (128, 72), interpolation=cv2.INTER_AREA) for f in (video[49], video[0])]
    assert np.abs(images[0] - full[0]).mean() < 0.02  # order kept, decoder scaling ~ INTER_AREA
    assert np.abs(images[2] - full[1]).mean() < 0.02
    assert np.abs(images[0] - images[2]).mean() > 0.03


def test_errors_are_one_clear_line(tmp_path):
    def check(exc_info, *words):
        msg = str(exc_info.value)
        assert "\n" not in msg
        for w in words:
            assert w in msg

    with pytest.raises(FramesError) as e:
        gather_frames(tmp_path / "nope")
    check(e, "nope", "no such file")

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FramesError) as e:
        gather_frames(empty)
    check(e, "empty", "no images")

    with pytest.raises(FramesError) as e:
        gather_frames(str(tmp_path / "*.jpg"))
    check(e, "matches no image")

    good = tmp_path / "good"
    good.mkdir()
    for i in range(3):
        _write(good / f"{i}.png", _textured(i, 16, 16))
    with pytest.raises(FramesError) as e:
        gather_frames(good, min_frames=4)
    check(e, "3 usable images", "4 views")

    fake = good / "fake.jpg"
    fake.write_text("hello, I am text")
    with pytest.raises(FramesError) as e:
        gather_frames(good)
    check(e, "fake.jpg", "not an image")
    skipped: list[str] = []
    assert len(gather_frames(good, skip_bad=True, skipped=skipped)) == 3
    assert len(skipped) == 1 and "fake.jpg" in skipped[0]
    with pytest.raises(FramesError) as e:
        gather_frames(good, min_frames=4, skip_bad=True)
    check(e, "3 usable images", "1 unusable skipped")
    with pytest.raises(FramesError) as e:
        load_image(fake)
    check(e, "fake.jpg")
    fake.unlink()

    data = cv2.imencode(".jpg", _textured(5))[1].tobytes()
    (good / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(FramesError) as e:
        gather_frames(good)
    check(e, "cut.jpg", "truncated")
    with pytest.raises(FramesError) as e:
        load_image(good / "cut.jpg")
    check(e, "cut.jpg", "truncated")
    (good / "cut.jpg").unlink()

    png = cv2.imencode(".png", _textured(5))[1].tobytes()
    (good / "cut.png").write_bytes(png[: len(png) // 2])
    with pytest.raises(FramesError) as e:
        load_image(good / "cut.png")
    check(e, "cut.png", "truncated")
    (good / "cut.png").unlink()
    (good / "named.jpg").write_bytes(png)
    with pytest.raises(FramesError) as e:
        gather_frames(good)
    check(e, "named.jpg", "PNG")
    (good / "named.jpg").unlink()

    short = write_video(tmp_path / "short.mp4", [np.zeros((16, 16, 3), np.uint8)] * 5, fps=10)
    with pytest.raises(FramesError) as e:
        gather_frames(short, min_frames=8)
    check(e, "short.mp4", "5 frames", "8 views")
    with pytest.raises(FramesError) as e:
        sample_views(gather_frames(short), 8)
    check(e, "short.mp4", "5 frames", "8 views")
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"\x00" * 1000)
    with pytest.raises(FramesError) as e:
        gather_frames(broken)
    check(e, "broken.mp4")
    with pytest.raises(FramesError) as e:
        sample_views(gather_frames(good), 2, "best")
    check(e, "unknown sampling strategy")
    assert issubclass(FramesError, ValueError)


# --- sampling -------------------------------------------------------------------------------------

def _image_frames(tmp_path: Path, images: list[np.ndarray]) -> list[Frame]:
    for i, image in enumerate(images):
        _write(tmp_path / f"{i:03d}.png", image)
    return gather_frames(tmp_path)


def test_uniform_exact_indices_range_and_every():
    video = gather_frames(APPLE)
    chosen = sample_views(video, 5, "uniform")
    assert [f.index for f in chosen] == [0, 12, 24, 37, 49]  # round(linspace(0, 49, 5))
    assert all(f.reason.startswith("uniform") for f in chosen)
    assert [f.index for f in sample_views(video, 3, start=10, end=20)] == [10, 15, 20]
    assert [f.index for f in sample_views(video, 3, start=1.0, end="2s")] == [10, 15, 20]  # seconds
    assert [f.index for f in sample_views(video, 3, every=10)] == [0, 20, 40]
    with pytest.raises(FramesError, match="between start=45"):
        sample_views(video, 10, start=45)
    with pytest.raises(FramesError, match="start='oops'"):
        sample_views(video, 2, start="oops")


def test_sharp_picks_the_sharp_frame(tmp_path):
    """Windows of 4 images each: one sharp image per window among blurred copies, and vice versa."""
    images, sharp_at = [], [1, 6, 11]
    for i in range(12):
        base = _textured(i // 4)
        images.append(base if i in sharp_at else cv2.GaussianBlur(base, (0, 0), 3.0))
    (tmp_path / "a").mkdir()
    frames = _image_frames(tmp_path / "a", images)
    chosen = sample_views(frames, 3, "sharp")
    assert [f.index for f in chosen] == sharp_at
    assert all("sharpest" in f.reason and f.score > 0 for f in chosen)

    blurred_one = [_textured(100 + i) for i in range(8)]
    blurred_one[2] = cv2.GaussianBlur(blurred_one[2], (0, 0), 4.0)
    (tmp_path / "b").mkdir()
    frames = _image_frames(tmp_path / "b", blurred_one)
    assert 2 not in [f.index for f in sample_views(frames, 8 // 2, "sharp")]


def test_sharp_on_a_video_avoids_blurred_frames(tmp_path):
    texture = cv2.cvtColor(_textured(7, 96, 128), cv2.COLOR_BGR2RGB)
    frames = [texture if i % 5 == 3 else cv2.GaussianBlur(texture, (0, 0), 3.0) for i in range(20)]
    path = write_video(tmp_path / "blur.mp4", frames, fps=10, crf=10)
    chosen = sample_views(gather_frames(path), 4, "sharp")
    assert [f.index for f in chosen] == [3, 8, 13, 18]


def test_spread_picks_distinct_frames(tmp_path):
    textures = [_textured(40), _textured(41), np.full((96, 128, 3), 128, np.uint8)]
    order = [0] * 6 + [1] * 6 + [2] * 6
    frames = _image_frames(tmp_path, [textures[k] for k in order])
    chosen = sample_views(frames, 3, "spread")
    assert sorted({order[f.index] for f in chosen}) == [0, 1, 2]
    assert chosen[0].index == 0 and "seed" in chosen[0].reason
    assert all(f.score > 0.05 for f in chosen[1:])
    uniform = sample_views(frames, 3, "uniform")
    assert [f.index for f in uniform] == [0, 8, 17]


def test_spread_on_the_real_video_is_in_time_order():
    chosen = sample_views(gather_frames(APPLE), 6, "spread", max_candidates=25)
    idx = [f.index for f in chosen]
    assert idx == sorted(idx) and len(set(idx)) == 6 and idx[0] == 0
    assert all(f.reason for f in chosen)
    record = chosen[1].as_dict()
    assert record["video"] is True and record["reason"] and record["score"] > 0


def test_jpeg_end_marker_is_found_past_appended_data(tmp_path):
    """Data after the image (a phone's motion photo) is fine; a thumbnail's end marker is not the image's."""
    data = cv2.imencode(".jpg", _textured(9))[1].tobytes()
    motion = tmp_path / "motion.jpg"
    motion.write_bytes(data + b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    assert len(gather_frames(motion)) == 1
    assert load_image(motion).shape == (96, 128, 3)
    thumb = b"Exif\x00\x00" + b"\xff\xd8 fake thumbnail \xff\xd9"
    with_thumb = data[:2] + b"\xff\xe1" + struct.pack(">H", len(thumb) + 2) + thumb + data[2:]
    cut = tmp_path / "cut_thumb.jpg"
    cut.write_bytes(with_thumb[: len(with_thumb) - 200])
    with pytest.raises(FramesError, match="cut_thumb.jpg.*truncated"):
        gather_frames(cut)


def test_sharp_scores_a_centred_run_when_the_budget_is_small(tmp_path):
    base = _textured(11)
    images = [base if i in (2, 10) else cv2.GaussianBlur(base, (0, 0), 3.0) for i in range(40)]
    frames = _image_frames(tmp_path, images)
    chosen = sample_views(frames, 2, "sharp", max_candidates=4)  # 2 consecutive frames per window
    assert chosen[0].index == 10 and chosen[1].index in (29, 30)
    assert "of 2 candidates in window 0-19" in chosen[0].reason


def test_spread_uses_keyframes_when_there_are_enough(tmp_path):
    rgb = [cv2.cvtColor(_textured(200 + i // 6, 32, 32), cv2.COLOR_BGR2RGB) for i in range(60)]
    path = write_video(tmp_path / "gop5.mp4", rgb, fps=10, gop=5)
    keys = set(keyframe_indices(path).tolist())
    assert 10 <= len(keys) <= 20
    chosen = sample_views(gather_frames(path), 2, "spread")
    assert all(f.index in keys and f.reason.startswith("keyframe") for f in chosen)
    assert f"{len(keys)} candidates" in chosen[1].reason
    few = gather_frames(write_video(tmp_path / "gop50.mp4", rgb, fps=10, gop=50))
    chosen = sample_views(few, 2, "spread")
    assert not chosen[1].reason.startswith("keyframe") and "60 candidates" in chosen[1].reason
