"""Measure viewer.html in headless Chromium against our CPU render, and write the pictures of docs/viewer.md.

For each source camera of a scene folder (``reconstruct``'s output with ``viewer.html``, ``scene.spz`` and
``cameras.json``), or of the hand-made scene of tests/outputs/test_viewer.py (``--handmade``): the page's
screenshot at ``--scale`` times the views' size, our CPU render of the same camera and size, their PSNR,
and the PSNR of the screenshot mirrored, flipped and of a black image. With ``--images DIR``: camera 0's
screenshot and CPU render side by side (``PREFIX_compare.png``), and the page with its panel in a
``--window`` sized window (``PREFIX_page.png``), both in 256 colours to keep them small.

    .venv/bin/python tools/viewer/compare.py outputs/fox-demo --scale 2 --images docs/images --prefix viewer_fox
    .venv/bin/python tools/viewer/compare.py --handmade
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "helpers"))
sys.path.insert(0, str(REPO / "tests" / "outputs"))

from headless_chromium import HeadlessPage  # noqa: E402
from sheet import labelled, small  # noqa: E402
from test_viewer import cpu_render, handmade_scene, psnr  # noqa: E402

from structsplat.formats.cameras import ViewMeta, read_cameras_json, write_cameras_json  # noqa: E402
from structsplat.formats.spz import read_spz, write_spz  # noqa: E402
from structsplat.outputs.viewer import write_viewer  # noqa: E402
from structsplat.types import Cameras  # noqa: E402


def scaled(cameras: Cameras, s: int) -> Cameras:
    """The cameras with images ``s`` times larger (K scaled; the principal point stays at the same place)."""
    k = cameras.intrinsics.clone()
    k[:, :2] *= s
    return Cameras(cameras.extrinsics, k, cameras.width * s, cameras.height * s, cameras.names, cameras.roles)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", type=Path, help="a scene folder with viewer.html")
    ap.add_argument("--handmade", action="store_true", help="the hand-made scene of tests/outputs/test_viewer.py")
    ap.add_argument("--scale", type=int, default=1, help="window = this times the views' size")
    ap.add_argument("--images", type=Path, help="write the pictures into this folder")
    ap.add_argument("--prefix", default="viewer", help="picture names: PREFIX_compare.png, PREFIX_page.png")
    ap.add_argument("--window", default="720x440", help="the window of PREFIX_page.png, WIDTHxHEIGHT")
    args = ap.parse_args()
    tmp = tempfile.TemporaryDirectory()
    if args.handmade:
        folder = Path(tmp.name)
        gaussians, cameras = handmade_scene()
        write_spz(folder / "scene.spz", gaussians)
        write_cameras_json(folder / "cameras.json", cameras, [ViewMeta(name=n, source_file=n) for n in cameras.names])
        write_viewer(folder / "viewer.html", folder / "scene.spz", cameras)
    elif args.scene is not None:
        folder = args.scene
    else:
        ap.error("give a scene folder or --handmade")
    gaussians = read_spz(folder / "scene.spz")
    cameras = scaled(read_cameras_json(folder / "cameras.json")[0], args.scale)
    page_url = (folder / "viewer.html").absolute().as_uri()
    print(f"{folder}: {len(gaussians):,} Gaussians, window {cameras.width}x{cameras.height}")
    print("camera  PSNR dB  mirrored  flipped  blank  mean|diff|  >4 levels")
    first = None
    with HeadlessPage(cameras.width, cameras.height) as page:
        for i, name in enumerate(cameras.names):
            if i == 0:
                page.open(page_url + "#ui=0")
            else:
                page.evaluate(f"window.structsplat.setCamera({i})")
                page.wait_ready()
            shot = np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB"))
            ref = cpu_render(gaussians, cameras, i)
            diff = np.abs(shot.astype(np.int16) - ref)
            print(f"{name:>6}  {psnr(shot, ref):7.2f}  {psnr(shot[:, ::-1], ref):8.2f}  {psnr(shot[::-1], ref):7.2f}  "
                  f"{psnr(np.zeros_like(ref), ref):5.2f}  {diff.mean():10.2f}  {(diff.max(-1) > 4).mean():8.1%}")
            if first is None:
                first = (shot, ref)
    if args.images is not None:
        args.images.mkdir(parents=True, exist_ok=True)
        shot, ref = first
        small(labelled([("browser (Spark, SwiftShader)", shot), ("our CPU rasteriser", ref)])).save(
            args.images / f"{args.prefix}_compare.png", optimize=True)
        w, h = (int(v) for v in args.window.split("x"))
        with HeadlessPage(w, h) as page:
            page.open(page_url)
            small(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).save(
                args.images / f"{args.prefix}_page.png", optimize=True)
        print(f"wrote {args.images / (args.prefix + '_compare.png')} and {args.images / (args.prefix + '_page.png')}")


if __name__ == "__main__":
    main()
