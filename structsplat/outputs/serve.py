"""Serving a scene folder to a web browser on this machine (``structsplat view``).

The server is Python's own :class:`http.server.ThreadingHTTPServer`, bound to 127.0.0.1 only. No web
framework is needed, so none is a dependency: the viewer page is static (one HTML file with the renderer
inlined), and the rest are the folder's files as they are; a threading server lets the browser fetch the
page and the scene at once.

What it serves:

- ``/`` (and ``/index.html``, ``/viewer.html``): the folder's ``viewer.html`` when it has one (it embeds the
  scene), else a page made when the server starts, which fetches the scene file from the server
  (``scene.spz``, else ``scene.ply`` or ``gaussians.ply``) and lists the cameras found in the folder;
- any other file of the folder (``/scene.spz``, ``/cameras.json``, ...); no folder listings, nothing
  outside the folder.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import partial
from http import HTTPStatus
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import urlsplit

from structsplat.errors import StructsplatError
from structsplat.outputs.viewer import VIEWER_FILE, ViewerScene, scene_target, viewer_html

__all__ = ["SCENE_FILES", "NotASceneError", "ScenePage", "find_scene_file", "scene_page", "make_server"]

SCENE_FILES = ("scene.spz", "scene.ply", "gaussians.ply")  # in the order of preference
PAGE_PATHS = ("/", "/index.html", f"/{VIEWER_FILE}")


class NotASceneError(StructsplatError):
    """The folder holds no scene file (exit 2); the message names the folder."""


@dataclass(frozen=True)
class ScenePage:
    """The page ``/`` serves.

    Args:
        html: the page's bytes (UTF-8)
        origin: where it comes from: the folder's ``viewer.html``, or "generated" (fetches ``scene_file``)
        scene_file: the scene file the folder holds (a name in :data:`SCENE_FILES`)
    """

    html: bytes
    origin: str
    scene_file: str


def find_scene_file(folder: str | os.PathLike[str]) -> str:
    """The name of the folder's scene file (the first of :data:`SCENE_FILES` present).

    Raises:
        NotASceneError: the folder does not exist or holds none of them.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise NotASceneError(f"{folder}: not a scene folder (no such folder)")
    for name in SCENE_FILES:
        if (folder / name).is_file():
            return name
    raise NotASceneError(f"{folder}: not a scene folder (no {', '.join(SCENE_FILES[:-1])} or {SCENE_FILES[-1]})")


def scene_page(folder: str | os.PathLike[str]) -> ScenePage:
    """The page for a scene folder: its ``viewer.html``, or one generated that fetches the scene file.

    Args:
        folder: a scene folder (``reconstruct``'s output, or any folder with a scene file)
    """
    folder = Path(folder)
    name = find_scene_file(folder)
    own = folder / VIEWER_FILE
    if own.is_file():
        return ScenePage(own.read_bytes(), str(own), name)
    from structsplat.formats.cameras import read_scene_cameras

    try:
        cameras = read_scene_cameras(folder).cameras
    except (OSError, ValueError):
        cameras = None  # no cameras: the page starts at the world origin and says so
    gaussians = _read(folder / name)
    page = viewer_html(cameras, ViewerScene(url=name, name=name), title=folder.absolute().name,
                       target=scene_target(gaussians))
    return ScenePage(page.encode("utf-8"), "generated", name)


def _read(path: Path):
    from structsplat.formats.ply import read_ply
    from structsplat.formats.spz import read_spz

    try:
        return read_spz(path) if path.suffix == ".spz" else read_ply(path)
    except ValueError as exc:
        raise StructsplatError(f"{path}: {exc}") from None


class _Handler(SimpleHTTPRequestHandler):
    """The folder's files, and the page at ``/``; quiet (no line per request)."""

    page: ScenePage

    def __init__(self, *args, page: ScenePage, **kwargs):
        self.page = page
        super().__init__(*args, **kwargs)

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        if not self._send_page(head=False):
            super().do_GET()

    def do_HEAD(self) -> None:  # noqa: N802
        if not self._send_page(head=True):
            super().do_HEAD()

    def _send_page(self, head: bool) -> bool:
        if urlsplit(self.path).path not in PAGE_PATHS:
            return False
        body = self.page.html
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/html; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        if not head:
            self.wfile.write(body)
        return True

    def list_directory(self, path):
        self.send_error(HTTPStatus.NOT_FOUND, "no folder listings")
        return None

    def log_message(self, format: str, *args) -> None:  # noqa: A002 (http.server's name)
        pass


def make_server(folder: str | os.PathLike[str], port: int = 0, host: str = "127.0.0.1", *,
                page: ScenePage | None = None) -> ThreadingHTTPServer:
    """A server for the scene folder, bound and listening (call ``serve_forever``; ``server_port`` is the port).

    Args:
        folder: a scene folder
        port: the TCP port (0: a free one the system picks)
        host: the address to bind (127.0.0.1: this machine only)
        page: the page for ``/`` (default :func:`scene_page` of the folder)

    Raises:
        NotASceneError: the folder holds no scene file.
        OSError: the port cannot be bound (in use, or not allowed).
    """
    page = page or scene_page(folder)
    handler = partial(_Handler, page=page, directory=str(Path(folder).absolute()))
    server = ThreadingHTTPServer((host, port), handler)
    server.daemon_threads = True  # Ctrl-C does not wait for a browser's open connections
    return server

