"""viewer.html: what the page holds, and what headless Chromium shows compared with our CPU rasteriser.

The browser tests load the page from ``file://`` (and once from ``structsplat.outputs.serve``) in headless Chromium
with SwiftShader's WebGL2 (tests/helpers/headless_chromium.py), wait for ``window.structsplatReady``, take a
screenshot of a known size and compare it with :func:`structsplat.outputs.flythrough.render_frames` (the ``cpu``
backend) of the same camera and size, from the Gaussians decoded from the same SPZ bytes.

Thresholds (docs/viewer.md has the measurements): PSNR >= 35 dB for the right image (measured 47.58 and
47.71 dB on the hand-made scene's two cameras, 44.48 dB on sub-pixel Gaussians, 48.58 dB on the demo's
reconstruction of examples/fox);
the screenshot mirrored left-right, flipped upside down, or a black page all stay below 25 dB (measured
at most 15.05 dB), so a page that mirrors or flips the view, or shows nothing, fails.

Chromium: Debian's ``chromium``, installed by the session fixture with apt-get when missing and root;
skipped, with the reason, only where it cannot be installed.
"""

from __future__ import annotations

import base64
import io
import json
import math
import re
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from headless_chromium import HeadlessPage, install_chromium
from PIL import Image
from typer.testing import CliRunner

from structsplat.formats.cameras import read_cameras_json
from structsplat.formats.spz import SpzFormatError, read_spz, write_spz
from structsplat.geometry.quaternions import quat_normalize, quat_to_matrix
from structsplat.outputs.flythrough import render_frames
from structsplat.outputs.serve import make_server
from structsplat.outputs.viewer import ViewerScene, viewer_html, write_viewer
from structsplat.types import Cameras, Gaussians
from structsplat_cli.app import app

REPO = Path(__file__).resolve().parents[2]
PSNR_MIN = 35.0  # the page's screenshot against our CPU render of the same camera
WRONG_MAX = 25.0  # mirrored, flipped or blank: clearly below PSNR_MIN
W, H = 320, 240  # the hand-made scene's image size (and the browser window's)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two uint8 images [H, W, 3]."""
    mse = float(((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean())
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def handmade_scene() -> tuple[Gaussians, Cameras]:
    """3000 Gaussians in front of camera 0 with colours that change left to right (red, and blue stripes) and
    top to bottom (green), so a mirrored or flipped view differs; two cameras: the world frame, and one
    rotated about all three axes (roll included) and moved, with fx != fy and an off-centre principal point.

    Returns:
        (the Gaussians [3000], the cameras [2])
    """
    g = torch.Generator().manual_seed(0)
    n = 3000
    xy = torch.rand(n, 2, generator=g) * 2 - 1
    z = 3.0 + torch.rand(n, generator=g) * 1.5
    means = torch.stack([xy[:, 0] * 2.2 * z / 3, xy[:, 1] * 1.7 * z / 3, z], 1)
    colors = torch.stack([(xy[:, 0] + 1) / 2, (1 - xy[:, 1]) / 2 * 0.8 + 0.1,
                          ((xy[:, 0] * 3).floor() % 2) * 0.6 + 0.2], 1)
    gaussians = Gaussians(means=means, quats=quat_normalize(torch.randn(n, 4, generator=g)),
                          scales=torch.exp(torch.randn(n, 3, generator=g) * 0.4 - 3.0),
                          opacities=torch.rand(n, generator=g) * 0.5 + 0.45, colors=colors)
    k0 = torch.tensor([[300.0, 0, W / 2], [0, 300.0, H / 2], [0, 0, 1]])
    k1 = torch.tensor([[280.0, 0, 170.0], [0, 290.0, 110.0], [0, 0, 1]])
    r1 = quat_to_matrix(quat_normalize(torch.tensor([[1.0, 0.05, -0.08, 0.12]])))[0]
    ext = torch.stack([torch.cat([torch.eye(3), torch.zeros(3, 1)], 1),
                       torch.cat([r1, torch.tensor([[0.3], [-0.2], [0.4]])], 1)])
    return gaussians, Cameras(ext, torch.stack([k0, k1]), W, H, ["front", "turned"])


def cpu_render(gaussians: Gaussians, cameras: Cameras, i: int) -> np.ndarray:
    """Our CPU rasteriser's image of camera ``i`` [H, W, 3] uint8."""
    return next(render_frames(gaussians, cameras.subset([i]), backend="cpu"))[0]


def png_rgb(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def check_against(shot: np.ndarray, ref: np.ndarray, what: str) -> float:
    """Assert the screenshot matches the CPU render and that mirrored, flipped and blank images do not."""
    assert shot.shape == ref.shape, f"{what}: screenshot {shot.shape}, CPU render {ref.shape}"
    score = psnr(shot, ref)
    assert score >= PSNR_MIN, f"{what}: {score:.2f} dB against the CPU render (need {PSNR_MIN})"
    wrong = {"mirrored": psnr(shot[:, ::-1], ref), "flipped": psnr(shot[::-1], ref),
             "blank": psnr(np.zeros_like(shot), ref)}
    assert max(wrong.values()) <= WRONG_MAX, f"{what}: the wrong images score too high: {wrong}"
    return score


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, Gaussians, Cameras]:
    """The hand-made scene as ``scene.spz`` + ``cameras.json`` + ``viewer.html``; the Gaussians as the page gets
    them (decoded from the SPZ)."""
    from structsplat.formats.cameras import ViewMeta, write_cameras_json

    folder = tmp_path_factory.mktemp("handmade")
    gaussians, cameras = handmade_scene()
    write_spz(folder / "scene.spz", gaussians)
    write_cameras_json(folder / "cameras.json", cameras, [ViewMeta(name=n, source_file=f"{n}.png")
                                                          for n in cameras.names])
    write_viewer(folder / "viewer.html", folder / "scene.spz", cameras)
    return folder, read_spz(folder / "scene.spz"), cameras


@pytest.fixture(scope="session")
def chromium() -> str:
    exe, why = install_chromium()
    if exe is None:
        pytest.skip(why)
    return exe


# ------------------------------------------------------------------------------------- the page's content
def _script(page: str, ident: str) -> str:
    m = re.search(rf'<script type="[^"]+" id="{ident}">(.*?)</script>', page, flags=re.S)
    assert m, f"no script #{ident}"
    return m.group(1)


def test_page_embeds_the_scene_cameras_and_renderer(scene) -> None:
    folder, _, cameras = scene
    page = (folder / "viewer.html").read_text(encoding="utf-8")
    assert base64.b64decode(_script(page, "structsplat-scene")) == (folder / "scene.spz").read_bytes()
    config = json.loads(_script(page, "structsplat-config"))
    assert [c["name"] for c in config["cameras"]] == ["front", "turned"]
    for i, c in enumerate(config["cameras"]):
        assert np.allclose(c["K"], cameras.intrinsics[i].numpy()) and np.allclose(c["w2c"], cameras.w2c_4x4[i].numpy())
        assert (c["width"], c["height"]) == (W, H)
    assert config["scene"] == {"url": None, "name": "scene.spz"} and len(config["target"]) == 3
    # offline: four inline scripts, nothing loaded from anywhere (no src=, no <link>, no import)
    assert page.lower().count("<script") == page.lower().count("</script>") == 4
    assert not re.search(r"<script[^>]*\ssrc=|<link\b|<iframe\b", page, flags=re.I)
    assert "var StructsplatViewerLib=" in page  # the vendored renderer, inlined


def test_page_by_url_embeds_no_scene_and_escapes_the_title() -> None:
    page = viewer_html(None, ViewerScene(url="gaussians.ply", name="gaussians.ply"), title="a <b> & c")
    assert _script(page, "structsplat-scene") == ""
    config = json.loads(_script(page, "structsplat-config"))
    assert config["cameras"] == [] and config["scene"] == {"url": "gaussians.ply", "name": "gaussians.ply"}
    assert "<title>a &lt;b&gt; &amp; c</title>" in page


def test_write_viewer_refuses_what_is_not_an_spz(tmp_path) -> None:
    with pytest.raises(SpzFormatError, match="not an SPZ file"):
        write_viewer(tmp_path / "viewer.html", b"ply\nformat binary_little_endian 1.0\n", None)
    assert not (tmp_path / "viewer.html").exists()
    with pytest.raises(ValueError, match="exactly one"):
        ViewerScene(data=b"x", url="scene.spz")


def test_render_viewer_writes_the_page_into_the_output_folder(scene, tmp_path) -> None:
    folder, gaussians, _ = scene
    out = tmp_path / "renders"
    result = CliRunner().invoke(app, ["render", str(folder), "--no-views", "--viewer", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["written"] == [str(out / "viewer.html")]
    page = (out / "viewer.html").read_text(encoding="utf-8")
    # no scene.spz was exported: the page holds one encoded from the scene's Gaussians
    assert read_spz_bytes(base64.b64decode(_script(page, "structsplat-scene"))).means.equal(gaussians.means)
    assert [c["name"] for c in json.loads(_script(page, "structsplat-config"))["cameras"]] == ["front", "turned"]


def read_spz_bytes(data: bytes) -> Gaussians:
    from structsplat.formats.spz import decode_spz, gunzip_spz

    return decode_spz(gunzip_spz(data))[1]


# --------------------------------------------------------------------------------------------- the browser
def test_file_page_matches_the_cpu_render_at_both_cameras(scene, chromium, tmp_path) -> None:
    folder, gaussians, cameras = scene
    with HeadlessPage(W, H, executable=chromium) as page:
        page.open((folder / "viewer.html").as_uri() + "#camera=1&ui=0")  # the hash picks the camera
        turned = png_rgb(page.screenshot())
        assert page.evaluate("window.structsplat.cameras") == ["front", "turned"]
        assert page.evaluate("document.querySelectorAll('#cameras button').length") == 2
        page.evaluate("window.structsplat.setCamera(0)")  # a jump, as the camera buttons do
        page.wait_ready()
        front = png_rgb(page.screenshot())
        page.drag((W / 2, H / 2), (W / 2 + 60, H / 2 + 20))  # orbit: the view turns
        assert page.evaluate("window.structsplatReady") is False
        page.wait_ready()
        orbited = png_rgb(page.screenshot())
        page.evaluate("window.structsplat.mode('fly'); window.structsplat.setCamera(0)")  # fly controls, back at 0
        page.wait_ready()
        back = png_rgb(page.screenshot())
        assert page.evaluate("window.structsplatError") is None, page.console
    ref0 = cpu_render(gaussians, cameras, 0)
    check_against(turned, cpu_render(gaussians, cameras, 1), "camera 1 (hash)")
    check_against(front, ref0, "camera 0 (jump)")
    assert psnr(orbited, ref0) < WRONG_MAX, "dragging did not turn the view"
    check_against(back, ref0, "camera 0 again, fly controls")


def test_served_page_fetches_the_scene_and_matches(scene, chromium, tmp_path) -> None:
    folder, gaussians, cameras = scene
    served = tmp_path / "served"
    served.mkdir()
    for name in ("scene.spz", "cameras.json"):  # no viewer.html: the server makes a page that fetches scene.spz
        (served / name).write_bytes((folder / name).read_bytes())
    server = make_server(served, 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        with HeadlessPage(W, H, executable=chromium) as page:
            page.open(f"http://127.0.0.1:{server.server_port}/#ui=0")  # no camera in the hash: the first
            shot = png_rgb(page.screenshot())
    finally:
        server.shutdown()
        server.server_close()
    check_against(shot, cpu_render(gaussians, cameras, 0), "served page, camera 0")


def sub_pixel_scene() -> tuple[Gaussians, Cameras]:
    """40,000 Gaussians of 0.1-0.4 px (scales about 1e-3 at depth 3-4.5, f = 300), as a trained model's
    fine detail is: their image is set by the 0.3 px² low-pass alone, at full opacity in gsplat's
    classic mode (an antialiased renderer would scale their opacities down by about half)."""
    gaussians, cameras = handmade_scene()
    g = torch.Generator().manual_seed(1)
    n = 40_000
    xy = torch.rand(n, 2, generator=g) * 2 - 1
    z = 3.0 + torch.rand(n, generator=g) * 1.5
    means = torch.stack([xy[:, 0] * 1.8 * z / 3, xy[:, 1] * 1.4 * z / 3, z], 1)
    colors = torch.stack([(xy[:, 0] + 1) / 2, (1 - xy[:, 1]) / 2 * 0.8 + 0.1, torch.rand(n, generator=g)], 1)
    tiny = Gaussians(means=means, quats=quat_normalize(torch.randn(n, 4, generator=g)),
                     scales=torch.exp(torch.randn(n, 3, generator=g) * 0.3 - 7.0),
                     opacities=torch.rand(n, generator=g) * 0.4 + 0.6, colors=colors)
    return tiny, cameras


def test_sub_pixel_gaussians_match_the_cpu_render(chromium, tmp_path) -> None:
    """Classic mode for splats smaller than a pixel. Measured at cameras 0 and 1: 44.48 and 45.91 dB; with
    Spark's default ``blurAmount`` (a second 0.3 px² blur with its opacity compensation, on top of the page's
    0.3 px² pre-blur: Mip-Splatting's antialiased mode) 22.81 and 24.50 dB."""
    from structsplat.formats.cameras import ViewMeta, write_cameras_json

    gaussians, cameras = sub_pixel_scene()
    write_spz(tmp_path / "scene.spz", gaussians)
    write_cameras_json(tmp_path / "cameras.json", cameras,
                       [ViewMeta(name=n, source_file=f"{n}.png") for n in cameras.names])
    write_viewer(tmp_path / "viewer.html", tmp_path / "scene.spz", cameras)
    with HeadlessPage(W, H, executable=chromium) as page:
        page.open((tmp_path / "viewer.html").as_uri() + "#ui=0")
        shot = png_rgb(page.screenshot())
    check_against(shot, cpu_render(read_spz(tmp_path / "scene.spz"), cameras, 0), "sub-pixel Gaussians, camera 0")


@pytest.fixture(scope="module")
def fox_scene(default_fox) -> Path:
    """examples/fox reconstructed with the defaults (the bundled structsplat-lite, refined; its viewer.html)."""
    _, out, paths = default_fox
    assert paths["viewer"] == str(out / "viewer.html")
    assert json.loads((out / "report.json").read_text())["outputs"]["viewer"] == "viewer.html"
    return out


def test_no_viewer_writes_no_page(tmp_path) -> None:
    out = tmp_path / "fox"
    result = CliRunner().invoke(app, ["reconstruct", str(REPO / "examples" / "fox"), "--out", str(out),
                                      "--model", "structsplat-lite", "--no-flythrough", "--no-preview",
                                      "--no-colmap", "--no-depth", "--no-viewer", "--refine", "off", "-q"])
    assert result.exit_code == 0, result.output
    assert not (out / "viewer.html").exists() and (out / "scene.spz").is_file()
    assert "viewer" not in json.loads((out / "report.json").read_text())["outputs"]


@pytest.mark.slow
def test_reconstruction_page_matches_the_cpu_render(fox_scene, chromium) -> None:
    gaussians = read_spz(fox_scene / "scene.spz")
    cameras = read_cameras_json(fox_scene / "cameras.json")[0]
    s = 2  # the window is twice the views' size: the page scales K to fill the window's height
    k = cameras.intrinsics.clone()
    k[:, :2] *= s
    big = Cameras(cameras.extrinsics, k, cameras.width * s, cameras.height * s, cameras.names)
    with HeadlessPage(big.width, big.height, executable=chromium) as page:
        page.open(fox_scene.joinpath("viewer.html").as_uri() + "#ui=0")  # the first source camera by default
        shot = png_rgb(page.screenshot())
    check_against(shot, cpu_render(gaussians, big, 0), "examples/fox, camera 0")
