"""``structsplat view SCENE``: the served page and files, the browser it opens, Ctrl-C, and what it refuses.

The command runs as a subprocess (``python -m structsplat_cli view ... --port 0``): the URL it prints on
stdout is fetched with urllib, then SIGINT must stop it with exit code 0 and no traceback.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from random_objects import random_cameras, random_gaussians
from typer.testing import CliRunner

from structsplat.formats.cameras import ViewMeta, write_cameras_json
from structsplat.formats.spz import write_spz
from structsplat.outputs.viewer import write_viewer
from structsplat_cli.app import app

runner = CliRunner()


@pytest.fixture
def scene(tmp_path) -> Path:
    folder = tmp_path / "scene"
    folder.mkdir()
    cameras = random_cameras(2, width=64, height=48)
    write_spz(folder / "scene.spz", random_gaussians(500))
    write_cameras_json(folder / "cameras.json", cameras, [ViewMeta(name=n, source_file=f"{n}.png")
                                                          for n in cameras.names])
    return folder


def _start(folder: Path, *args: str, env: dict | None = None) -> tuple[subprocess.Popen, str]:
    """Start ``structsplat view`` and return it with the URL it printed (killed if none comes in 120 s)."""
    cmd = [sys.executable, "-m", "structsplat_cli", "view", str(folder), "--port", "0", *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})
    watchdog = threading.Timer(120, proc.kill)  # a guard against a hung server, not a measurement
    watchdog.start()
    try:
        url = proc.stdout.readline().strip()
    finally:
        watchdog.cancel()
    assert url.startswith("http://127.0.0.1:") and url.endswith("/"), (url, proc.stderr.read() if not url else "")
    return proc, url


def _stop(proc: subprocess.Popen) -> tuple[int, str, str]:
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    return proc.returncode, out, err


def _get(url: str) -> tuple[int, bytes, str]:
    try:
        with urllib.request.urlopen(url, timeout=30) as r:
            return r.status, r.read(), r.headers.get("Content-Type", "")
    except urllib.error.HTTPError as exc:
        return exc.code, b"", ""


def test_view_serves_the_folders_page_and_scene_and_stops_on_ctrl_c(scene) -> None:
    write_viewer(scene / "viewer.html", scene / "scene.spz", None)
    proc, url = _start(scene, "--no-browser")
    try:
        status, page, kind = _get(url)
        assert status == 200 and kind.startswith("text/html")
        assert page == (scene / "viewer.html").read_bytes()  # the folder's own page, as it is
        assert _get(url + "viewer.html")[1] == page
        status, spz, _ = _get(url + "scene.spz")
        assert status == 200 and spz == (scene / "scene.spz").read_bytes()
        assert _get(url + "cameras.json")[0] == 200
        assert _get(url + "nothing.here")[0] == 404
        assert _get(url + "../" * 4 + "etc/passwd")[0] == 404  # nothing outside the folder
    finally:
        code, out, err = _stop(proc)
    assert code == 0, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "stopped"
    assert out == ""  # after the URL (read by _start) nothing more goes to stdout


def test_view_makes_a_page_that_fetches_the_scene_and_opens_the_browser(scene, tmp_path) -> None:
    record = tmp_path / "opened.txt"
    browser = tmp_path / "browser.sh"
    browser.write_text(f'#!/bin/sh\necho "$1" > {record}\n')
    browser.chmod(0o755)
    proc, url = _start(scene, env={"BROWSER": str(browser)})  # webbrowser runs $BROWSER with the URL
    try:
        status, page, _ = _get(url)
        text = page.decode("utf-8")
        config = json.loads(text.split('id="structsplat-config">', 1)[1].split("</script>", 1)[0])
    finally:
        code, _, err = _stop(proc)
    assert code == 0, err
    assert status == 200 and "var StructsplatViewerLib=" in text
    assert config["scene"] == {"url": "scene.spz", "name": "scene.spz"}
    assert [c["name"] for c in config["cameras"]] == ["frame_0000", "frame_0001"]
    assert "a page made here that fetches scene.spz" in err
    assert record.read_text().strip() == url


def test_view_refuses_a_folder_without_a_scene(tmp_path) -> None:
    (tmp_path / "cameras.json").write_text("{}")
    result = runner.invoke(app, ["view", str(tmp_path), "--no-browser"])
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        f"structsplat: error: {tmp_path}: not a scene folder (no scene.spz, scene.ply or gaussians.ply)"]
    result = runner.invoke(app, ["view", str(tmp_path / "nope"), "--no-browser"])
    assert result.exit_code == 2 and f"{tmp_path / 'nope'}: not a scene folder (no such folder)" in result.stderr


def test_view_refuses_a_port_it_cannot_use(scene) -> None:
    result = runner.invoke(app, ["view", str(scene), "--port", "70000", "--no-browser"])
    assert result.exit_code == 2 and "--port 70000: give 0 (a free port) or 1-65535" in result.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = runner.invoke(app, ["view", str(scene), "--port", str(port), "--no-browser"])
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        f"structsplat: error: --port {port}: cannot listen on 127.0.0.1:{port} (Address already in use)"]
