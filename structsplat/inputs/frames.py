"""Input gathering for ``reconstruct``: image folders, globs, path lists and videos, and view sampling.

``gather_frames`` turns INPUT into ``Frame`` records without decoding any pixels (image files are
checked by their signature and ending, videos are probed); ``Frame.load`` and ``load_frames``
decode lazily. ``sample_views`` picks the views the model sees and records why each was chosen.

Images are decoded with OpenCV with ``IMREAD_UNCHANGED`` (so alpha and 16-bit survive), and the
EXIF orientation (JPEG APP1, PNG eXIf, WebP EXIF, TIFF IFD0) is read here and applied with the
same transforms OpenCV uses, since ``IMREAD_UNCHANGED`` makes OpenCV ignore it. Output is RGB
float32 in [0, 1]: grey is replicated, 16-bit is divided by 65535, alpha is composited over black
(the renderer's background). ``load_image(path, min_side=N)`` decodes a large photo at 1/2, 1/4 or
1/8 scale (inside libjpeg for a JPEG, so a 12000x9000 photo never becomes a full-size array) while
its longer side stays at least N; ``reconstruct`` decodes with ``min_side=DECODE_MIN_SIDE``.
"""

from __future__ import annotations

import glob
import os
import re
import struct
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from structsplat.inputs.video import VIDEO_EXTENSIONS, VideoError, frame_timestamps, probe_video, read_frames

__all__ = [
    "IMAGE_EXTENSIONS",
    "Frame",
    "FramesError",
    "exif_orientation",
    "gather_frames",
    "image_size",
    "load_frames",
    "load_image",
    "natural_key",
]

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".webp", ".tif", ".tiff", ".bmp")
LIST_EXTENSIONS = (".txt", ".lst", ".list")
#: reconstruct decodes photos reduced (1/2, 1/4, 1/8) as far as their longer side stays this long:
#: 4x the official model's width, so the model inputs do not change for any photo below 4096 pixels
DECODE_MIN_SIDE = 2048


class FramesError(ValueError):
    """An input that cannot give the views asked for; the message names it and says what to do."""


@dataclass(frozen=True)
class Frame:
    """One candidate view: an image file, or one frame of a video.

    Args:
        source: the image or video file
        index: frame number in the video, or position in the gathered image list
        timestamp: seconds from the video's first frame (None for images)
        name: unique name used for output files
        video: whether ``source`` is a video
        reason: why ``sample_views`` chose this frame (empty before sampling)
        score: the number behind that choice (sharpness, distance), if any
    """

    source: Path
    index: int
    timestamp: float | None
    name: str
    video: bool = False
    reason: str = ""
    score: float | None = None

    def load(self) -> np.ndarray:
        """Decode this view: RGB float32 in [0, 1] [H, W, 3]."""
        return load_frames([self])[0]

    def as_dict(self) -> dict:
        """JSON-ready record (for report.json)."""
        return {"source": str(self.source), "index": self.index, "timestamp": self.timestamp,
                "name": self.name, "video": self.video, "reason": self.reason, "score": self.score}


# --- image decoding -----------------------------------------------------------------------------

#: The kind of image each file ending promises (:func:`_kind_of` says what the bytes are).
_EXTENSION_KINDS = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png", ".webp": "webp", ".tif": "tiff",
                    ".tiff": "tiff", ".bmp": "bmp"}


def _kind_of(data: bytes) -> str | None:
    """The image kind of a file from its signature (its first 12 bytes suffice), or None."""
    if data.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return "tiff"
    if data.startswith(b"BM"):
        return "bmp"
    return None


def _jpeg_segments(data: bytes):
    """The marker segments of a JPEG's header in file order, as (marker, offset of its FF byte).

    The one walk over a JPEG's header (size, EXIF orientation, end marker). Segments are skipped by their
    lengths; fill bytes (FF FF) and the markers that have no length (TEM, RST0-7, SOI) are stepped over.
    The walk ends after the first start of scan (SOS, FF DA) or end of image (EOI, FF D9), both yielded,
    at a byte that is no marker, or where the data runs out (a truncated file, or the head of one).
    """
    pos = 2
    while pos + 4 <= len(data) and data[pos] == 0xFF:
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # no length follows
            pos += 2
            continue
        yield marker, pos
        if marker in (0xD9, 0xDA):
            return
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        pos += 2 + length


def _jpeg_has_end(data: bytes) -> bool:
    """Whether the main image of a JPEG ends with its EOI marker, wherever that is in the file.

    Segments are skipped by their lengths up to the first start-of-scan (so an EXIF thumbnail's
    own EOI is not mistaken for the image's); after it, entropy-coded data never holds FF D9, so
    the first FF D9 is the image's end. Data after it (e.g. a phone's motion-photo video) is fine.
    """
    for marker, pos in _jpeg_segments(data):
        if marker == 0xDA:
            return data.find(b"\xff\xd9", pos) != -1
    return False


def _check_image_bytes(path: Path, head: bytes, tail: bytes, size: int, read_all=None) -> str | None:
    """Why the file is not a usable image (None when it looks whole), from its first and last bytes.

    ``read_all`` returns the whole file; it is called only for a JPEG whose last bytes are not its
    end marker (a truncated file, or data appended after the image).
    """
    if size == 0:
        return "the file is empty (0 bytes)"
    kind = _kind_of(head)
    if kind is None:
        return f"it is not an image despite its {path.suffix} name (unknown file signature)"
    expected = _EXTENSION_KINDS.get(path.suffix.lower())
    if expected is not None and expected != kind:
        return f"its content is {kind.upper()} but its name says {path.suffix}"
    if kind == "jpeg" and b"\xff\xd9" not in tail.rstrip(b"\x00\r\n ") and (
            read_all is None or not _jpeg_has_end(read_all())):
        return "the JPEG is truncated (no end-of-image marker)"
    if kind == "png" and b"IEND" not in tail:
        return "the PNG is truncated (no IEND chunk)"
    if kind == "webp" and size < struct.unpack("<I", head[4:8])[0] + 8:
        return "the WebP is truncated (shorter than its RIFF header says)"
    return None


def _tiff_orientation(tiff: bytes) -> int:
    if len(tiff) < 8 or tiff[:2] not in (b"II", b"MM"):
        return 1
    end = "<" if tiff[:2] == b"II" else ">"
    (ifd,) = struct.unpack(end + "I", tiff[4:8])
    if ifd + 2 > len(tiff):
        return 1
    (count,) = struct.unpack(end + "H", tiff[ifd:ifd + 2])
    for k in range(count):
        entry = tiff[ifd + 2 + 12 * k: ifd + 14 + 12 * k]
        if len(entry) < 12:
            break
        tag, typ = struct.unpack(end + "HH", entry[:4])
        if tag == 0x0112 and typ == 3:
            (value,) = struct.unpack(end + "H", entry[8:10])
            return value if 1 <= value <= 8 else 1
    return 1


def exif_orientation(data: bytes) -> int:
    """The EXIF orientation (1..8, 1 when absent) of an encoded JPEG, PNG, WebP or TIFF file.

    Args:
        data: the whole encoded file

    Returns:
        The orientation tag value.
    """
    kind = _kind_of(data[:16])
    if kind == "tiff":
        return _tiff_orientation(data)
    if kind == "jpeg":  # EXIF sits in an APP1 segment before the first scan
        for marker, pos in _jpeg_segments(data):
            if marker == 0xE1 and data[pos + 4:pos + 10] == b"Exif\x00\x00":
                (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
                return _tiff_orientation(data[pos + 10:pos + 2 + length])
        return 1
    if kind == "png":
        pos = 8
        while pos + 8 <= len(data):
            length, ctype = struct.unpack(">I4s", data[pos:pos + 8])
            if ctype == b"eXIf":
                return _tiff_orientation(data[pos + 8:pos + 8 + length])
            if ctype in (b"IDAT", b"IEND"):
                break
            pos += 12 + length
        return 1
    if kind == "webp":
        pos = 12
        while pos + 8 <= len(data):
            ctype, length = struct.unpack("<4sI", data[pos:pos + 8])
            if ctype == b"EXIF":
                payload = data[pos + 8:pos + 8 + length]
                return _tiff_orientation(payload[6:] if payload.startswith(b"Exif\x00\x00") else payload)
            pos += 8 + length + (length & 1)
    return 1


def _apply_orientation(image: np.ndarray, orientation: int) -> np.ndarray:
    """Undo an EXIF orientation, with the same steps as OpenCV's ApplyExifOrientation."""
    if orientation == 2:
        return image[:, ::-1]
    if orientation == 3:
        return image[::-1, ::-1]
    if orientation == 4:
        return image[::-1]
    if orientation in (5, 6, 7, 8):
        t = image.swapaxes(0, 1)
        return {5: t, 6: t[:, ::-1], 7: t[::-1, ::-1], 8: t[::-1]}[orientation]
    return image


def _encoded_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) as stored (before EXIF orientation), from a JPEG's SOF or a PNG's IHDR.

    None for other kinds, and where ``data`` (a whole file or its head) holds no such header: a JPEG's
    start of frame comes before its first scan (baseline SOF0, progressive SOF2, ...; DHT, JPG and DAC
    share the marker range and are not frames).
    """
    kind = _kind_of(data[:16])
    if kind == "png" and data[12:16] == b"IHDR" and len(data) >= 24:
        w, h = struct.unpack(">II", data[16:24])
        return h, w
    if kind == "jpeg":
        for marker, pos in _jpeg_segments(data):
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                if pos + 9 > len(data):
                    return None
                h, w = struct.unpack(">HH", data[pos + 5:pos + 9])
                return h, w
    return None


def _reduction(size: tuple[int, int] | None, min_side: int | None) -> int:
    """The largest of 8, 4, 2 that keeps the longer side at least ``min_side`` (1: decode full size)."""
    if size is None or min_side is None:
        return 1
    return next((k for k in (8, 4, 2) if -(-max(size) // k) >= min_side), 1)


_REDUCED_COLOR = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def load_image(path: str | os.PathLike, *, min_side: int | None = None) -> np.ndarray:
    """Decode an image file to RGB float32 in [0, 1], EXIF orientation applied.

    Args:
        path: jpg, png, webp, tiff or bmp file (8 or 16 bit; grey, RGB or RGBA)
        min_side: decode a large image at 1/2, 1/4 or 1/8 scale as far as its longer side stays at
            least this long (a JPEG in the decoder, other formats by area averaging before the float
            conversion); None decodes the full size

    Returns:
        RGB image float32 [H, W, 3]; raises ``FramesError`` for unreadable or truncated files.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FramesError(f"{path}: cannot read the image ({exc.strerror}); check the path and permissions") from exc
    problem = _check_image_bytes(path, data[:32], data[-64:], len(data), lambda: data)
    if problem:
        raise FramesError(f"{path}: {problem}; remove it from the input or replace it")
    reduce = _reduction(_encoded_size(data), min_side)
    buf = np.frombuffer(data, dtype=np.uint8)
    if reduce > 1 and _kind_of(data[:16]) == "jpeg":  # JPEGs hold no alpha and no 16-bit samples
        raw = cv2.imdecode(buf, _REDUCED_COLOR[reduce] | cv2.IMREAD_IGNORE_ORIENTATION)
        reduce = 1
    else:
        raw = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.size == 0:
        raise FramesError(f"{path}: OpenCV cannot decode this image; re-save it as PNG or JPEG")
    if reduce > 1:
        raw = cv2.resize(raw, (-(-raw.shape[1] // reduce), -(-raw.shape[0] // reduce)), interpolation=cv2.INTER_AREA)
    if raw.dtype == np.uint8:
        scale = 1.0 / 255.0
    elif raw.dtype == np.uint16:
        scale = 1.0 / 65535.0
    elif np.issubdtype(raw.dtype, np.floating):
        scale = 1.0
    else:
        raise FramesError(f"{path}: unsupported pixel type {raw.dtype}; convert it to 8 or 16 bit")
    if raw.ndim == 2:
        raw = raw[:, :, None]
    channels = raw.shape[2]
    if channels not in (1, 2, 3, 4):
        raise FramesError(f"{path}: {channels} channels are not supported; save it as RGB")
    # channels and orientation as views of the decoded samples; one float32 array is made, at the end
    orientation = exif_orientation(data)
    colour = _apply_orientation(raw[:, :, 2::-1] if channels >= 3 else raw[:, :, :1], orientation)
    rgb = np.empty((*colour.shape[:2], 3), np.float32)
    np.multiply(colour, np.float32(scale), out=rgb, casting="unsafe")  # grey [H, W, 1] broadcasts to 3
    if channels in (2, 4):  # composited over black
        rgb *= _apply_orientation(raw[:, :, channels - 1:], orientation).astype(np.float32) * np.float32(scale)
    if scale == 1.0:
        np.clip(rgb, 0.0, 1.0, out=rgb)
    return rgb


def load_frames(frames: list[Frame], *, size: tuple[int, int] | None = None,
                min_side: int | None = None) -> list[np.ndarray]:
    """Decode several views, one decoder pass per video (seeking), in the order given.

    Args:
        frames: the views [N]
        size: optional (height, width) to resize every view to, with area averaging
        min_side: decode large photos reduced while their longer side stays at least this long
            (see :func:`load_image`); video frames are decoded at their size

    Returns:
        RGB float32 images in [0, 1] [H, W, 3], one per frame.
    """
    out: list[np.ndarray | None] = [None] * len(frames)
    by_video: dict[Path, list[int]] = {}
    for k, frame in enumerate(frames):
        if frame.video:
            by_video.setdefault(frame.source, []).append(k)
        else:
            image = load_image(frame.source, min_side=min_side)
            if size is not None and image.shape[:2] != tuple(size):
                image = cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_AREA)
            out[k] = image
    for source, ks in by_video.items():
        try:
            decoded = read_frames(source, [frames[k].index for k in ks], size=size)
        except VideoError as exc:
            raise FramesError(str(exc)) from exc
        for k, image in zip(ks, decoded, strict=True):
            out[k] = image.astype(np.float32) / 255.0
    return out  # type: ignore[return-value]


# --- gathering ----------------------------------------------------------------------------------

def natural_key(text: str) -> list:
    """Sort key that orders digit runs by value: ``frame_9`` before ``frame_10``; case-insensitive."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", text)]


def _by_name(path: Path) -> list:
    return natural_key(path.name)


def _image_problem(path: Path) -> str | None:
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(32)
            f.seek(max(0, size - 64))
            tail = f.read(64)
    except OSError as exc:
        return f"cannot be read ({exc.strerror})"
    return _check_image_bytes(path, head, tail, size, path.read_bytes)


def _unique_names(paths: list[Path]) -> list[str]:
    """Output names (views/NAME.png, depth/NAME.npy, COLMAP image names): the file stems, whitespace
    replaced by ``_`` (COLMAP's text format splits on it), de-duplicated."""
    names, seen = [], set()
    for p in paths:
        name = re.sub(r"\s+", "_", p.stem.strip()) or "view"
        if name in seen:
            name = re.sub(r"\s+", "_", p.name.strip()).replace(".", "_")
        while name in seen:
            name += "_"
        seen.add(name)
        names.append(name)
    return names


def _video_frames(path: Path, min_frames: int) -> list[Frame]:
    try:
        with path.open("rb") as f:
            kind = _kind_of(f.read(16))
    except OSError:
        kind = None  # the video reader says why
    if kind is not None:
        raise FramesError(f"{path}: its content is a {kind.upper()} image, not a video, despite its "
                          f"{path.suffix} name; rename it or give the folder of images")
    try:
        info = probe_video(path)
        times = frame_timestamps(path)
    except VideoError as exc:
        raise FramesError(f"{exc}; check that the file plays, or re-encode it (e.g. to H.264 mp4)") from exc
    if info.n_frames < min_frames:
        raise FramesError(f"{path}: the video has {info.n_frames} frames but {min_frames} views were asked; "
                          "ask for fewer views or use a longer video")
    stem = path.stem
    return [Frame(source=path, index=i, timestamp=round(float(t), 6), name=f"{stem}_{i:05d}", video=True)
            for i, t in enumerate(times)]


def _list_inputs(text: str) -> list[Path]:
    path = Path(text)
    if path.is_dir() and (path / "images").is_dir() and not any(
            p.suffix.lower() in IMAGE_EXTENSIONS for p in path.iterdir()):
        path = path / "images"  # dataset layout: scene/images/*.jpg (fox, COLMAP, nerfstudio)
    if path.is_dir():
        # symlinks too when they do not lead to a file (a loop, a dangling link): they are reported, not
        # silently dropped
        files = [p for p in path.iterdir() if not p.name.startswith(".") and (
            p.is_file() or (p.is_symlink() and not p.is_dir()))]
        images = sorted((p for p in files if p.suffix.lower() in IMAGE_EXTENSIONS), key=_by_name)
        if not images:
            videos = [p for p in files if p.suffix.lower() in VIDEO_EXTENSIONS]
            hint = f" (it holds a video, {videos[0].name}: pass the video itself)" if videos else ""
            raise FramesError(f"{path}: the folder holds no images ({', '.join(IMAGE_EXTENSIONS)}){hint}; "
                              "point INPUT at a folder of photos, a glob, a list file or a video")
        return images
    if path.is_file() and path.suffix.lower() in LIST_EXTENSIONS:
        entries = []
        for line in path.read_text(encoding="utf-8").splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                p = Path(line).expanduser()
                entries.append(p if p.is_absolute() else path.parent / p)
        if not entries:
            raise FramesError(f"{path}: the list file names no images; write one image path per line")
        missing = [p for p in entries if not p.is_file()]
        if missing:
            raise FramesError(f"{path}: listed file {missing[0]} does not exist ({len(missing)} missing); "
                              "fix the list (relative paths are relative to the list file)")
        return entries
    if path.exists():
        return [path]
    if any(c in text for c in "*?["):
        matches = sorted((Path(p) for p in glob.glob(text, recursive=True)), key=_by_name)
        images, seen = [], set()
        for p in matches:  # each file once, however many names a folder symlink (or loop) gives it
            real = os.path.realpath(p)
            if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and real not in seen:
                seen.add(real)
                images.append(p)
        if not images:
            raise FramesError(f"{text}: the glob matches no image files; check the pattern (quote it in the shell)")
        return images
    raise FramesError(f"{text}: no such file or folder; give a folder of images, a glob, a list file or a video")


def gather_frames(
    input: str | os.PathLike,
    *,
    min_frames: int = 1,
    skip_bad: bool = False,
    skipped: list[str] | None = None,
) -> list[Frame]:
    """List the candidate views of INPUT without decoding pixels.

    Args:
        input: a folder of images, a glob (``"shots/*.jpg"``), a text file with one image path per
            line, a single image, or a video (mp4, mov, mkv, avi, webm)
        min_frames: fewest usable views needed (checked here so the error comes early)
        skip_bad: drop unreadable, truncated or mislabelled images instead of failing
        skipped: if given, receives ``"path: reason"`` for every dropped image

    Returns:
        Frames in order (natural file-name order, list order, or video order).
    """
    text = os.fspath(input)
    paths = _list_inputs(text)
    if len(paths) == 1 and paths[0].suffix.lower() in VIDEO_EXTENSIONS:
        return _video_frames(paths[0], min_frames)
    if len(paths) == 1 and paths[0].suffix.lower() not in IMAGE_EXTENSIONS:
        raise FramesError(f"{paths[0]}: not a supported input ({paths[0].suffix or 'no extension'}); "
                          f"use images ({', '.join(IMAGE_EXTENSIONS)}) or a video ({', '.join(VIDEO_EXTENSIONS)})")
    usable = []
    for p in paths:
        problem = _image_problem(p)
        if problem is None:
            usable.append(p)
        elif skip_bad:
            if skipped is not None:
                skipped.append(f"{p}: {problem}")
        else:
            raise FramesError(f"{p}: {problem}; remove it from the input or pass skip_bad to ignore it")
    if len(usable) < min_frames:
        dropped = len(paths) - len(usable)
        extra = f" ({dropped} unusable skipped)" if dropped else ""
        raise FramesError(f"{text}: {len(usable)} usable images{extra} but {min_frames} views are needed; "
                          "add images or ask for fewer views")
    return [Frame(source=p, index=i, timestamp=None, name=n)
            for i, (p, n) in enumerate(zip(usable, _unique_names(usable), strict=True))]


def with_reason(frame: Frame, reason: str, score: float | None = None) -> Frame:
    """A copy of ``frame`` recording why it was chosen."""
    return replace(frame, reason=reason, score=None if score is None else float(score))


_HEAD_BYTES = 1 << 18  # image_size reads this much first; headers and EXIF sit there


def image_size(path: str | os.PathLike[str]) -> tuple[int, int]:
    """(height, width) of an image as :func:`load_image` returns it, from the header where possible.

    Args:
        path: image file

    Returns:
        (height, width), EXIF orientation applied (orientations 5–8 swap the axes).
    """
    with open(path, "rb") as f:
        data = f.read(_HEAD_BYTES)
        size = _encoded_size(data)
        # complete: every part that may hold EXIF is in the head. A JPEG's SOF found there follows its
        # EXIF segment; a PNG's eXIf chunk comes before its first IDAT.
        complete = len(data) < _HEAD_BYTES or _kind_of(data[:16]) == "jpeg" or b"IDAT" in data
        if size is not None and not complete:
            data += f.read()
    if size is None:
        return tuple(load_image(path).shape[:2])  # type: ignore[return-value]
    return (size[1], size[0]) if exif_orientation(data) in (5, 6, 7, 8) else size
