"""Headless Chromium driven over the DevTools protocol on a pipe: load a page, wait for it, take a screenshot.

No extra dependency: Chromium's ``--remote-debugging-pipe`` reads protocol commands (JSON, each ended by a
NUL byte) on file descriptor 3 and writes replies and events on descriptor 4, so neither a port nor a
websocket client is needed (puppeteer's and playwright's pipe transport are the same protocol).

WebGL2 without a GPU comes from SwiftShader (``--use-angle=swiftshader --enable-unsafe-swiftshader``).

Used by tests/outputs/test_viewer.py and tools/viewer/compare.py.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    """The first Chromium-like browser on PATH (``STRUCTSPLAT_CHROMIUM`` overrides), or None."""
    named = os.environ.get("STRUCTSPLAT_CHROMIUM")
    if named:
        return named if Path(named).is_file() else shutil.which(named)
    for name in CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    return None


def install_chromium() -> tuple[str | None, str]:
    """Find Chromium, or install Debian's ``chromium`` with apt-get where this process is root.

    Returns:
        (the browser's path or None, why there is none)
    """
    found = find_chromium()
    if found:
        return found, ""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return None, "chromium is not installed and this is not root (apt-get install -y chromium)"
    if shutil.which("apt-get") is None:
        return None, "chromium is not installed and there is no apt-get"
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    for cmd in (["apt-get", "install", "-y", "-q", "chromium"], ["apt-get", "update", "-q"],
                ["apt-get", "install", "-y", "-q", "chromium"]):
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if cmd[1] == "install" and proc.returncode == 0:
            break
    found = find_chromium()
    if found:
        return found, ""
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
    return None, f"apt-get install -y chromium failed: {tail[0]}"


class PageError(RuntimeError):
    """The page did not become ready: it reported an error, or the browser stopped answering."""


class Chromium:
    """One headless Chromium process and its DevTools pipe."""

    def __init__(self, executable: str, *, width: int, height: int, extra_args: tuple[str, ...] = ()):
        self._profile = tempfile.mkdtemp(prefix="structsplat-chromium-")
        cmd_r, cmd_w = os.pipe()  # we write commands, the browser reads them on fd 3
        res_r, res_w = os.pipe()  # the browser writes on fd 4, we read
        # above 4, so that the two dup2 in the child cannot overwrite each other
        hi_cmd = fcntl.fcntl(cmd_r, fcntl.F_DUPFD_CLOEXEC, 10)
        hi_res = fcntl.fcntl(res_w, fcntl.F_DUPFD_CLOEXEC, 10)
        os.close(cmd_r)
        os.close(res_w)

        def child_fds() -> None:
            os.dup2(hi_cmd, 3)
            os.dup2(hi_res, 4)

        args = [executable, "--headless=new", "--remote-debugging-pipe", f"--user-data-dir={self._profile}",
                "--no-first-run", "--no-default-browser-check", "--no-sandbox", "--disable-extensions",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--mute-audio", "--hide-scrollbars", "--force-device-scale-factor=1",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                f"--window-size={width},{height}", *extra_args, "about:blank"]
        self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, close_fds=False, preexec_fn=child_fds)
        os.close(hi_cmd)
        os.close(hi_res)
        self._out = os.fdopen(cmd_w, "wb", buffering=0)
        self._in = os.fdopen(res_r, "rb", buffering=0)
        self._next = 0
        self._replies: dict[int, dict] = {}
        self._cond = threading.Condition()
        self.console: list[str] = []
        self._closed = False
        self._stderr: list[bytes] = []
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=lambda: self._stderr.extend(self.proc.stderr), daemon=True).start()

    def _read(self) -> None:
        buf = b""
        while True:
            chunk = self._in.read(65536)
            if not chunk:
                break
            buf += chunk
            *messages, buf = buf.split(b"\0")
            for raw in messages:
                msg = json.loads(raw)
                with self._cond:
                    if "id" in msg:
                        self._replies[msg["id"]] = msg
                    else:
                        self._event(msg)
                    self._cond.notify_all()
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def _event(self, msg: dict) -> None:
        method, params = msg.get("method"), msg.get("params", {})
        if method == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in params.get("args", []))
            self.console.append(f"console.{params.get('type')}: {text}")
        elif method == "Runtime.exceptionThrown":
            d = params.get("exceptionDetails", {})
            self.console.append(f"exception: {d.get('exception', {}).get('description') or d.get('text')}")

    def call(self, method: str, params: dict | None = None, *, session: str | None = None,
             timeout: float = 120.0) -> dict:
        """Send one protocol command and return its result (raises PageError on an error reply)."""
        with self._cond:
            self._next += 1
            ident = self._next
        msg = {"id": ident, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self._out.write(json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        with self._cond:
            while ident not in self._replies:
                left = deadline - time.monotonic()
                if self._closed or left <= 0:
                    raise PageError(f"{method}: no reply from chromium ({'it exited' if self._closed else 'timeout'}); "
                                    f"stderr: {self.stderr_tail()}")
                self._cond.wait(left)
            reply = self._replies.pop(ident)
        if "error" in reply:
            raise PageError(f"{method}: {reply['error'].get('message')}")
        return reply.get("result", {})

    def stderr_tail(self, lines: int = 5) -> str:
        text = b"".join(self._stderr).decode(errors="replace").strip().splitlines()
        return " | ".join(text[-lines:])

    def close(self) -> None:
        try:
            self._out.close()
        except OSError:
            pass
        try:
            self.proc.terminate()
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        shutil.rmtree(self._profile, ignore_errors=True)


class HeadlessPage:
    """One page of a fresh headless Chromium at a fixed viewport (device scale 1); a context manager.

    Args:
        width: viewport width in pixels
        height: viewport height in pixels
        executable: the browser (default :func:`find_chromium`)
        ready: a JavaScript expression that is true once the page has drawn what it shows
        error: a JavaScript expression that holds the page's error message, if any
    """

    def __init__(self, width: int, height: int, *, executable: str | None = None,
                 ready: str = "window.structsplatReady === true", error: str = "window.structsplatError"):
        exe = executable or find_chromium()
        if exe is None:
            raise PageError("no chromium found")
        self.width, self.height = width, height
        self._probe = f"JSON.stringify({{ready: ({ready}) === true, error: ({error}) || null}})"
        self.browser = Chromium(exe, width=width, height=height)
        try:
            targets = self.browser.call("Target.getTargets")["targetInfos"]
            page = next(t for t in targets if t["type"] == "page")
            self.session = self.browser.call("Target.attachToTarget", {"targetId": page["targetId"],
                                                                       "flatten": True})["sessionId"]
            self.call("Runtime.enable")
            self.call("Page.enable")
            self.call("Emulation.setDeviceMetricsOverride", {"width": width, "height": height,
                                                             "deviceScaleFactor": 1, "mobile": False})
        except BaseException:
            self.browser.close()
            raise

    def __enter__(self) -> HeadlessPage:
        return self

    def __exit__(self, *exc) -> None:
        self.browser.close()

    @property
    def console(self) -> list[str]:
        """Console messages and uncaught exceptions so far, in order."""
        return list(self.browser.console)

    def call(self, method: str, params: dict | None = None) -> dict:
        return self.browser.call(method, params, session=self.session)

    def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page (JSON-like values)."""
        res = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        if "exceptionDetails" in res:
            raise PageError(f"{expression}: {res['exceptionDetails'].get('text')}")
        return res.get("result", {}).get("value")

    def open(self, url: str, *, wait_s: float = 600.0) -> None:
        """Navigate to ``url`` and wait until the page is ready (see :meth:`wait_ready`)."""
        self.call("Page.navigate", {"url": url})
        self.wait_ready(wait_s=wait_s)

    def wait_ready(self, *, wait_s: float = 600.0) -> None:
        """Poll until the ready expression is true.

        Args:
            wait_s: give up after this long (a guard against a hung browser, not a measurement)

        Raises:
            PageError: the page reported an error, or was not ready in ``wait_s``.
        """
        deadline = time.monotonic() + wait_s
        while True:
            state = json.loads(self.evaluate(self._probe) or '{"ready": false, "error": null}')
            if state["error"]:
                raise PageError(f"the page reports: {state['error']}; console: {self.console[-5:]}")
            if state["ready"]:
                return
            if time.monotonic() > deadline:
                raise PageError(f"not ready after {wait_s:.0f} s; console: {self.console[-5:]}")
            time.sleep(0.25)

    def drag(self, start: tuple[float, float], end: tuple[float, float], steps: int = 10) -> None:
        """Press the left mouse button at ``start``, move to ``end`` in ``steps`` moves, release (CSS pixels)."""
        (x0, y0), (x1, y1) = start, end
        self.call("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": x0, "y": y0})
        self.call("Input.dispatchMouseEvent", {"type": "mousePressed", "x": x0, "y": y0, "button": "left",
                                               "buttons": 1, "clickCount": 1})
        for k in range(1, steps + 1):
            x, y = x0 + (x1 - x0) * k / steps, y0 + (y1 - y0) * k / steps
            self.call("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": x, "y": y, "button": "left",
                                                   "buttons": 1})
        self.call("Input.dispatchMouseEvent", {"type": "mouseReleased", "x": x1, "y": y1, "button": "left",
                                               "buttons": 0, "clickCount": 1})

    def screenshot(self) -> bytes:
        """A PNG of the viewport."""
        return base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"})["data"])
