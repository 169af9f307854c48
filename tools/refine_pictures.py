"""Write the before/after pictures of docs/refine.md from two reconstructions of one input.

``BEFORE`` and ``AFTER`` are ``reconstruct`` output folders of the same input, the first with
``--refine off``, the second with the settings to show (the default). Two pictures, each a labelled pair:

- ``refine_flythrough_before_after.png``: frame ``--frame`` of each folder's ``flythrough.mp4``;
- ``refine_viewer_before_after.png``: the centre ``--crop`` pixels of each folder's ``viewer.html`` in a
  ``--window`` sized headless Chromium window (panel hidden, the first camera), where the Gaussians are
  seen larger than the model's pixels.

    structsplat reconstruct examples/fox --out outputs/fox-refine-off --refine off
    structsplat reconstruct examples/fox --out outputs/fox-refine-auto
    .venv/bin/python tools/refine_pictures.py outputs/fox-refine-off outputs/fox-refine-auto --images docs/images

The pictures are stored in 256 colours to keep them small (what ``tools/viewer/compare.py`` does). It
prints, for each viewer crop (before it is stored), the share of its luminance variance at the model's
pixel period as the window shows it (window height over the views' height): the screen door's frequency.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests" / "helpers"))
sys.path.insert(0, str(REPO / "tools" / "viewer"))

from headless_chromium import HeadlessPage  # noqa: E402
from sheet import labelled, small  # noqa: E402

from structsplat.formats.cameras import read_cameras_json  # noqa: E402
from structsplat.inputs.video import read_frames  # noqa: E402


def flythrough_frame(folder: Path, index: int) -> np.ndarray:
    """Frame ``index`` of ``folder/flythrough.mp4`` (RGB uint8 [H, W, 3])."""
    path = folder / "flythrough.mp4"
    if not path.is_file():
        raise SystemExit(f"{path}: no fly-through (reconstruct it without --no-flythrough)")
    (frame,) = read_frames(path, [index])
    return np.asarray(frame)


def viewer_crop(folder: Path, window: tuple[int, int], crop: int) -> np.ndarray:
    """The centre ``crop``×``crop`` pixels of ``folder/viewer.html`` at its first camera, in a ``window``
    (width, height) sized page without the panel (RGB uint8 [crop, crop, 3])."""
    page_file = folder / "viewer.html"
    if not page_file.is_file():
        raise SystemExit(f"{page_file}: no viewer page (reconstruct it without --no-viewer)")
    w, h = window
    with HeadlessPage(w, h) as page:
        page.open(page_file.absolute().as_uri() + "#ui=0")
        shot = np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB"))
    top, left = (shot.shape[0] - crop) // 2, (shot.shape[1] - crop) // 2
    return shot[top:top + crop, left:left + crop]


def grid_energy(crop: np.ndarray, period: float, width: float = 0.02) -> float:
    """The share of the crop's luminance variance at the model's pixel period (a screen door's frequency):
    the power spectrum within ``width`` cycles a pixel of ``1 / period`` along either image axis, over the
    whole non-constant power. A grid of gaps shows as a peak there; a smooth picture has almost none."""
    lum = crop.astype(np.float64).mean(-1)
    power = np.abs(np.fft.fft2(lum - lum.mean())) ** 2
    fy, fx = np.meshgrid(np.fft.fftfreq(lum.shape[0]), np.fft.fftfreq(lum.shape[1]), indexing="ij")
    f0 = 1.0 / period
    ring = ((np.abs(np.abs(fy) - f0) < width) & (np.abs(fx) < width)) | \
        ((np.abs(np.abs(fx) - f0) < width) & (np.abs(fy) < width))
    return float(power[ring].sum() / max(power.sum(), 1e-12))


def view_height(folder: Path) -> int:
    """The views' height in pixels (cameras.json), what the viewer scales to the window's height."""
    return read_cameras_json(folder / "cameras.json")[0].height


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path, help="reconstruct's folder with --refine off")
    ap.add_argument("after", type=Path, help="reconstruct's folder with the refinement to show")
    ap.add_argument("--images", type=Path, default=REPO / "docs" / "images", help="where the pictures go")
    ap.add_argument("--frame", type=int, default=20, help="the fly-through frame shown")
    ap.add_argument("--window", default="800x600", help="the viewer's window, WIDTHxHEIGHT")
    ap.add_argument("--crop", type=int, default=300, help="side of the viewer's centre crop, in pixels")
    ap.add_argument("--labels", nargs=2, default=("--refine off", "--refine auto (default)"),
                    metavar=("BEFORE", "AFTER"), help="the captions")
    args = ap.parse_args()
    window = tuple(int(v) for v in args.window.split("x"))
    args.images.mkdir(parents=True, exist_ok=True)
    pairs = {
        "refine_flythrough_before_after.png": [flythrough_frame(f, args.frame) for f in (args.before, args.after)],
        "refine_viewer_before_after.png": [viewer_crop(f, window, args.crop) for f in (args.before, args.after)],
    }
    for name, (before, after) in pairs.items():
        small(labelled([(args.labels[0], before), (args.labels[1], after)])).save(args.images / name, optimize=True)
        print(f"wrote {args.images / name}")
    crops = pairs["refine_viewer_before_after.png"]
    energy = [grid_energy(c, window[1] / view_height(f)) for c, f in zip(crops, (args.before, args.after), strict=True)]
    print(f"viewer crop, share of its variance at the model's pixel period: {args.labels[0]} {energy[0]:.4f}, "
          f"{args.labels[1]} {energy[1]:.4f}")


if __name__ == "__main__":
    main()
