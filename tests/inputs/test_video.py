"""Video writing and reading: round trips, odd sizes, depth side by side, seeking, rotation, errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import av
import numpy as np
import pytest

from structsplat.formats.depth import colorize_depth
from structsplat.inputs.video import (
    VideoError,
    frame_timestamps,
    iter_frames,
    keyframe_indices,
    probe_video,
    read_frames,
)
from structsplat.outputs.video import VideoWriter, write_video

REPO = Path(__file__).resolve().parents[2]
APPLE = REPO / "examples" / "apple_video" / "apple.mp4"


def _colour(i: int) -> tuple[int, int, int]:
    """A distinct, well-separated colour per frame index."""
    return ((37 * i) % 200 + 30, (91 * i) % 200 + 30, (53 * i + 100) % 200 + 30)


def _frames(n: int, h: int, w: int) -> list[np.ndarray]:
    return [np.broadcast_to(np.array(_colour(i), np.uint8), (h, w, 3)).copy() for i in range(n)]


def _write_raw(path: Path, frames: list[np.ndarray], fps: int = 10, gop: int | None = None,
               rotation: int | None = None) -> None:
    """Encode with PyAV directly (to control GOP size and the display matrix)."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        if gop is not None:
            stream.codec_context.gop_size = gop
            stream.options = {"keyint_min": str(gop), "sc_threshold": "0"}
        if rotation is not None:
            stream.set_display_rotation(rotation)
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _count_decodes(monkeypatch) -> list:
    """The pts of every frame PyAV decodes from now on, in decode order (a list that fills as it runs)."""
    decoded = []
    real_decode = av.container.InputContainer.decode

    def counting_decode(self, *args, **kwargs):
        for frame in real_decode(self, *args, **kwargs):
            decoded.append(frame.pts)
            yield frame

    monkeypatch.setattr(av.container.InputContainer, "decode", counting_decode)
    return decoded


def test_round_trip_count_size_and_colour(tmp_path):
    frames = _frames(24, 48, 64)
    out = write_video(tmp_path / "a.mp4", frames, fps=12)
    info = probe_video(out)
    assert (info.n_frames, info.width, info.height, info.rotation, info.codec) == (24, 64, 48, 0, "h264")
    assert info.fps == pytest.approx(12.0)
    assert info.duration == pytest.approx(2.0, abs=1e-6)
    decoded = read_frames(out, list(range(24)))
    assert len(decoded) == 24
    for i, image in enumerate(decoded):
        assert image.shape == (48, 64, 3) and image.dtype == np.uint8
        np.testing.assert_allclose(image.reshape(-1, 3).mean(0), _colour(i), atol=3.0)
    with av.open(str(out)) as c:
        stream = c.streams.video[0]
        assert stream.codec_context.name == "h264"
        assert stream.codec_context.pix_fmt == "yuv420p"


def test_same_frames_same_video_whatever_was_allocated_before(tmp_path):
    """A fly-through is rendered between the frames' writes; what the renderer allocates must not change the
    video: the same frames give the same bytes."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:392, 0:224]
    frames = [(127 + 100 * np.sin((x + 3 * i) / 9.0)[..., None] * np.cos((y - 2 * i) / 13.0)[..., None]
               * np.array([1.0, 0.6, -0.8])).clip(0, 255).astype(np.uint8) for i in range(24)]
    digests = []
    for run in range(2):
        path = tmp_path / f"run{run}.mp4"
        with VideoWriter(path, 30.0) as writer:
            for frame in frames:
                churn = [rng.integers(0, 255, size=int(rng.integers(1_000, 400_000)), dtype=np.uint8)
                         for _ in range(5)]
                del churn
                writer.write(frame.copy())
        digests.append(path.read_bytes())
    assert digests[0] == digests[1]


def test_float_frames_and_writer_class(tmp_path):
    path = tmp_path / "f.mp4"
    with VideoWriter(path, fps=5) as writer:
        for v in (0.0, 0.5, 1.0):
            writer.write(np.full((16, 16, 3), v, np.float32))
        assert not path.exists()  # only the temporary file exists while writing
    assert writer.n_written == 3
    means = [f.mean() for f in read_frames(path, [0, 1, 2])]
    np.testing.assert_allclose(means, [0, 127.5, 255], atol=4)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("pad", ["edge", "black"])
def test_odd_size_is_padded(tmp_path, pad):
    frame = np.zeros((31, 45, 3), np.uint8)
    frame[:, -1] = 200  # last column bright, last row dark
    frame[-1, :] = 10
    out = write_video(tmp_path / "odd.mp4", [frame] * 3, fps=10, pad=pad, crf=0)
    info = probe_video(out)
    assert (info.width, info.height) == (46, 32)
    image = read_frames(out, [1])[0].astype(float)
    np.testing.assert_allclose(image[:31, :45].mean(), frame.astype(float).mean(), atol=3)
    extra_col = image[5:25, 45].mean()
    assert extra_col == pytest.approx(200 if pad == "edge" else 0, abs=25)


def test_depth_side_by_side_and_png_frames(tmp_path):
    rgb = np.full((20, 30, 3), 90, np.uint8)
    depth = np.tile(np.linspace(1.0, 3.0, 30, dtype=np.float32), (20, 1))
    valid = np.ones_like(depth, bool)
    valid[:, :5] = False
    out = write_video(tmp_path / "d.mp4", [rgb, rgb], fps=4, depths=[depth, depth], valids=[valid, valid],
                      frames_dir=tmp_path / "png", crf=0)
    assert probe_video(out).width == 60
    pngs = sorted((tmp_path / "png").glob("*.png"))
    assert [p.name for p in pngs] == ["00000.png", "00001.png"]
    import cv2

    png = cv2.cvtColor(cv2.imread(str(pngs[0])), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(png[:, :30], rgb)
    np.testing.assert_array_equal(png[:, 30:], colorize_depth(np.where(valid, depth, np.nan)))
    assert png[:, 30:35].max() == 0  # invalid depth is black
    near, far = png[10, 36].astype(int), png[10, 59].astype(int)
    assert near[0] > near[2] and far[2] > far[0]  # near is red, far is blue
    decoded = read_frames(out, [0])[0]
    np.testing.assert_allclose(decoded[:, :30].mean(), 90, atol=3)


def test_failed_block_leaves_no_file(tmp_path):
    path = tmp_path / "x.mp4"
    with pytest.raises(RuntimeError), VideoWriter(path) as writer:
        writer.write(np.zeros((8, 8, 3), np.uint8))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="is 10x8"), VideoWriter(tmp_path / "y.mp4") as writer:
        writer.write(np.zeros((8, 8, 3), np.uint8))
        writer.write(np.zeros((8, 10, 3), np.uint8))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(VideoError, match="no frames"), VideoWriter(tmp_path / "z.mp4"):
        pass


def test_seeking_returns_exact_frames_in_requested_order(tmp_path):
    frames = _frames(60, 32, 32)
    path = tmp_path / "gop.mp4"
    _write_raw(path, frames, gop=10)
    wanted = [57, 3, 30, 31, 3, 45]
    for image, i in zip(read_frames(path, wanted), wanted, strict=True):
        np.testing.assert_allclose(image.reshape(-1, 3).mean(0), _colour(i), atol=3.0)
    got = [i for i, _ in iter_frames(path, [50, 2, 12])]
    assert got == [2, 12, 50]
    small = read_frames(path, [5], size=(8, 16))[0]
    assert small.shape == (8, 16, 3)
    np.testing.assert_allclose(frame_timestamps(path)[:3], [0.0, 0.1, 0.2], atol=1e-6)


def test_seeking_decodes_only_near_the_targets(tmp_path, monkeypatch):
    """Asking for the last frame of a 10-GOP video decodes one GOP, not the whole file."""
    path = tmp_path / "gop.mp4"
    _write_raw(path, _frames(100, 16, 16), gop=10)
    probe_video(path)  # fill the frame table cache
    decoded = _count_decodes(monkeypatch)
    image = read_frames(path, [95])[0]
    np.testing.assert_allclose(image.reshape(-1, 3).mean(0), _colour(95), atol=3.0)
    assert 1 <= len(decoded) <= 12


def test_rotation_metadata_is_applied(tmp_path):
    frame = np.zeros((16, 32, 3), np.uint8)
    frame[:, :16] = 255  # left half white
    path = tmp_path / "rot.mp4"
    _write_raw(path, [frame] * 3, rotation=90)
    info = probe_video(path)
    assert (info.rotation, info.width, info.height) == (90, 16, 32)
    image = read_frames(path, [0])[0]
    assert image.shape == (32, 16, 3)
    # 90 degrees counter-clockwise: the left half ends up at the bottom.
    assert image[20:, :, 0].mean() > 200 and image[:12, :, 0].mean() < 50
    assert read_frames(path, [0], size=(8, 4))[0].shape == (8, 4, 3)


def test_real_apple_video():
    info = probe_video(APPLE)
    assert (info.n_frames, info.width, info.height) == (50, 1296, 720)
    assert info.fps == pytest.approx(10.0)
    assert info.duration == pytest.approx(5.0)
    first, last = read_frames(APPLE, [0, 49])
    assert first.shape == (720, 1296, 3)
    # The apple is red: in the middle of the frame red dominates.
    centre = first[260:460, 500:800].reshape(-1, 3).mean(0)
    assert centre[0] > centre[1] + 20
    assert np.abs(first.astype(float) - last.astype(float)).mean() > 5  # the camera moves


def test_errors_name_the_file(tmp_path):
    with pytest.raises(VideoError, match="no such video"):
        probe_video(tmp_path / "missing.mp4")
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(VideoError, match="empty.mp4.*0 bytes"):
        probe_video(empty)
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video at all" * 100)
    with pytest.raises(VideoError, match="junk.mp4"):
        probe_video(junk)
    good = write_video(tmp_path / "good.mp4", _frames(40, 64, 64), fps=10)
    data = good.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(VideoError, match="cut.mp4.*truncated"):
        probe_video(cut)
    with pytest.raises(VideoError, match="frame 40 requested"):
        read_frames(good, [40])
    with pytest.raises(ValueError):
        VideoWriter(tmp_path / "p.mp4", pad="mirror")
    assert issubclass(VideoError, ValueError)


def test_cache_sees_a_replaced_file(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, _frames(5, 16, 16), fps=10)
    assert probe_video(path).n_frames == 5
    other = write_video(tmp_path / "w.mp4", _frames(9, 16, 16), fps=10)
    shutil.copyfile(other, path)
    assert probe_video(path).n_frames == 9


@pytest.mark.parametrize(("ext", "codec"), [("avi", "mpeg4"), ("mkv", "libx264"), ("webm", "libvpx-vp9"),
                                            ("mov", "libx264")])
def test_other_containers(tmp_path, ext, codec):
    path = tmp_path / f"clip.{ext}"
    frames = _frames(30, 32, 32)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=10)
        stream.width = stream.height = 32
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    info = probe_video(path)
    assert info.n_frames == 30 and info.fps == pytest.approx(10.0)
    for image, i in zip(read_frames(path, [29, 3, 17]), [29, 3, 17], strict=True):
        np.testing.assert_allclose(image.reshape(-1, 3).mean(0), _colour(i), atol=4.0)


def test_keyframes_only_skip_the_frames_between(tmp_path, monkeypatch):
    path = tmp_path / "gop.mp4"
    _write_raw(path, _frames(100, 16, 16), gop=10)
    keys = keyframe_indices(path)
    assert keys.tolist() == list(range(0, 100, 10))
    decoded = _count_decodes(monkeypatch)
    wanted = [90, 10, 40, 0]
    for image, i in zip(read_frames(path, wanted), wanted, strict=True):
        np.testing.assert_allclose(image.reshape(-1, 3).mean(0), _colour(i), atol=3.0)
    assert len(decoded) <= 10  # only keyframes came out of the decoder
