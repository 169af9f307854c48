"""``structsplat view SCENE``: show a scene folder in the web browser, served from this machine.

The server is :mod:`structsplat.outputs.serve`: Python's ``http.server`` (``ThreadingHTTPServer``) on 127.0.0.1,
so the command needs no dependency beyond Python itself; the page is the folder's ``viewer.html`` (or one
made on the fly that fetches the scene file). The URL goes to stdout; Ctrl-C stops the server (exit 0).
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import typer

from structsplat_cli import options as opt
from structsplat_cli.errors import fail, guarded


@guarded
def view(
    scene: Path = typer.Argument(..., help="A scene folder (scene.spz, scene.ply or gaussians.ply; "
                                 "viewer.html and cameras.json when there)."),
    port: int = typer.Option(0, "--port", help="Port on 127.0.0.1 (0: a free one)."),
    no_browser: bool = typer.Option(False, "--no-browser", help="Only print the URL; do not open a browser."),
    debug: bool = opt.DEBUG,
) -> None:
    """Serve a scene folder on 127.0.0.1 and open its viewer page in the browser (Ctrl-C stops)."""
    if not 0 <= port <= 65535:
        raise fail(f"--port {port}: give 0 (a free port) or 1-65535")
    from structsplat.outputs.serve import make_server, scene_page

    page = scene_page(scene)  # a folder without a scene file: one line naming it, exit 2
    try:
        server = make_server(scene, port, page=page)
    except OSError as exc:
        raise fail(f"--port {port}: cannot listen on 127.0.0.1:{port} ({exc.strerror or exc})") from None
    url = f"http://127.0.0.1:{server.server_port}/"
    print(url, flush=True)
    shown = "its viewer.html" if page.origin != "generated" else f"a page made here that fetches {page.scene_file}"
    print(f"serving {scene} ({shown}) at {url}; Ctrl-C stops", file=sys.stderr, flush=True)
    if not no_browser:
        import webbrowser

        if not webbrowser.open(url):
            print(f"no browser could be opened here; open {url}", file=sys.stderr, flush=True)
    # Ctrl-C stops the server even where SIGINT came in ignored (a job started with & by a script)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    print("stopped", file=sys.stderr)
