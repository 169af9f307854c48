"""``viewer.html``: one self-contained page that shows a scene in a web browser, offline.

The page opens from disk (``file://``, by double-click): no server and no network. Everything it needs
is inside it:

- the scene, as the bytes of ``scene.spz`` in base64 (or, for a page that a server hands out, the URL
  of the scene file next to it: ``structsplat view``);
- the source cameras (``K``, world-to-camera ``w2c``, OpenCV axes; see docs/conventions.md) as JSON;
- the renderer, vendored and inlined: three.js and World Labs' Spark (``@sparkjsdev/spark``), built
  into ``viewer_assets/viewer-lib.min.js`` by ``tools/viewer/build.sh`` (versions and licences in
  ``viewer_assets/README.md``);
- the page's own script, ``viewer_assets/viewer.js`` (camera conversion, controls, camera buttons).

The view starts at the first source camera; buttons jump to the others (URL hash ``#camera=I``; ``ui=0``
hides the panel). A test waits for ``window.structsplatReady`` (docs/viewer.md).
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import torch

import structsplat
from structsplat.formats.spz import block_strategies, decode_spz, encode_spz, gunzip_spz, gzip_parallel
from structsplat.runtime.atomic import write_text_atomic
from structsplat.types import Cameras, Gaussians

__all__ = ["VIEWER_FILE", "ViewerScene", "viewer_config", "viewer_html", "write_viewer", "scene_target", "spz_bytes"]

VIEWER_FILE = "viewer.html"
_ASSETS = "viewer_assets"
NEAR, FAR = 0.01, 1e6  # clipping planes, camera z in model units (near: our rasteriser's)
_TOKEN = re.compile(r"@@([A-Z]+)@@")
_SCENE_TYPES = {".spz": "scene.spz", ".ply": "scene.ply"}


@dataclass(frozen=True)
class ViewerScene:
    """Where the page gets its Gaussians: embedded bytes, or a URL next to the page.

    Args:
        data: the bytes of an SPZ (gzip) or PLY file, embedded in the page (None: use ``url``)
        url: a URL relative to the page (``scene.spz``), fetched when the page is served
        name: a file name whose extension tells the renderer the format (``scene.spz``, ``x.ply``)
    """

    data: bytes | None = None
    url: str | None = None
    name: str = "scene.spz"

    def __post_init__(self) -> None:
        if (self.data is None) == (self.url is None):
            raise ValueError("ViewerScene: give exactly one of data and url")


def _asset(name: str) -> str:
    return resources.files("structsplat.outputs").joinpath(_ASSETS, name).read_text(encoding="utf-8")


def _inline_script(code: str) -> str:
    """JavaScript safe inside ``<script>``: no ``</script`` (escaped in strings as ``<\\/script``)."""
    return re.sub(r"</(script)", r"<\\/\1", code, flags=re.IGNORECASE)


def _matrix(m: torch.Tensor) -> list[list[float]]:
    return [[float(v) for v in row] for row in m.double().tolist()]


def viewer_config(cameras: Cameras | None, *, scene: ViewerScene, title: str,
                  target: Sequence[float] | None = None) -> dict:
    """The JSON the page reads: source cameras (OpenCV, row-major ``w2c`` 4×4 and ``K``), orbit target, clipping
    planes, scene.

    Args:
        cameras: the cameras to list (their first one is where the view starts) [S], or None
        scene: where the Gaussians come from (embedded bytes or a URL)
        title: the page's title
        target: the world point the orbit controls turn around [3] (None: one unit ahead)
    """
    views = []
    if cameras is not None:
        w2c = cameras.w2c_4x4.detach().cpu()
        k = cameras.intrinsics.detach().cpu()
        for i, name in enumerate(cameras.names):
            views.append({"name": name, "role": cameras.roles[i], "width": cameras.width,
                          "height": cameras.height, "K": _matrix(k[i]), "w2c": _matrix(w2c[i])})
    return {
        "format": "structsplat.viewer", "version": 1, "title": title,
        "axes": "opencv (x right, y down, z forward); w2c world-to-camera",
        "cameras": views,
        "target": [float(v) for v in target] if target is not None else None,
        "near": NEAR, "far": FAR,
        "scene": {"url": scene.url, "name": scene.name},
    }


def viewer_html(cameras: Cameras | None, scene: ViewerScene, *, title: str = "structsplat scene",
                target: Sequence[float] | None = None) -> str:
    """The page as text (see the module doc).

    Args:
        cameras: source cameras [S], or None
        scene: the Gaussians, embedded or by URL
        title: page title
        target: the orbit target in world coordinates [3]
    """
    config = json.dumps(viewer_config(cameras, scene=scene, title=title, target=target), separators=(",", ":"))
    fields = {
        "GENERATOR": f"structsplat {structsplat.__version__}",
        "TITLE": html.escape(title),
        "CONFIG": config.replace("</", "<\\/"),  # JSON with "<\/" still parses to the same strings
        "SCENE": base64.b64encode(scene.data).decode("ascii") if scene.data is not None else "",
        "LIBRARY": _inline_script(_asset("viewer-lib.min.js")),
        "APP": _inline_script(_asset("viewer.js")),
    }
    # one pass over the template: the inserted text (the library, the data) is never scanned for tokens
    return _TOKEN.sub(lambda m: fields[m.group(1)], _asset("viewer.html"))


def scene_target(gaussians: Gaussians) -> list[float]:
    """The orbit target: :func:`structsplat.outputs.flythrough.gaussians_center` of the Gaussians [3]."""
    from structsplat.outputs.flythrough import gaussians_center

    return [float(v) for v in gaussians_center(gaussians).cpu()]


def spz_bytes(gaussians: Gaussians) -> bytes:
    """The bytes of the SPZ file :func:`structsplat.formats.spz.write_spz` would write, in memory.

    Args:
        gaussians: the scene [N]
    """
    header, stream = encode_spz(gaussians)
    return b"".join(gzip_parallel(stream, strategies=block_strategies(header)))


def _scene_bytes(spz: bytes | str | os.PathLike[str]) -> bytes:
    if isinstance(spz, (bytes, bytearray, memoryview)):
        return bytes(spz)
    return Path(spz).read_bytes()


def write_viewer(path: str | os.PathLike[str], spz: bytes | str | os.PathLike[str], cameras: Cameras | None, *,
                 title: str | None = None, target: Sequence[float] | None = None) -> Path:
    """Write ``viewer.html`` with the scene embedded, atomically.

    Args:
        path: the page to write (conventionally ``SCENE/viewer.html``)
        spz: the bytes of an SPZ file (gzip, as :func:`structsplat.formats.spz.write_spz` writes), or its path
        cameras: the source cameras [S] (the view starts at the first), or None
        title: page title (default: the folder's name)
        target: orbit target in world coordinates [3] (default: the centre of the SPZ's Gaussians)

    Returns:
        ``path`` as a ``Path``.
    """
    path = Path(path)
    data = _scene_bytes(spz)
    source = "SPZ bytes" if isinstance(spz, (bytes, bytearray, memoryview)) else str(spz)
    stream = gunzip_spz(data, source=source)  # an SPZ file, checked before the page is written
    if target is None:
        target = scene_target(decode_spz(stream, source=source)[1])
    text = viewer_html(cameras, ViewerScene(data=data, name="scene.spz"),
                       title=title or path.absolute().parent.name or "structsplat scene", target=target)
    return write_text_atomic(path, text)
