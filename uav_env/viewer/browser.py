"""A headless Chromium driven over the DevTools protocol, to screenshot and script viewer pages.

Chromium talks the protocol over a pair of pipes (``--remote-debugging-pipe``: it reads
NUL-terminated JSON messages on fd 3 and writes them on fd 4), so no WebSocket client and no
network port are needed: the standard library is enough. The tests use it to load a generated
page from disk, collect its console errors, seek its timeline and take screenshots;
``uav-env view --screenshot`` uses it to save a picture of a replay.
"""

from __future__ import annotations

import base64
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from types import TracebackType
from typing import Any

from uav_env.errors import StateError

__all__ = ["BROWSER_NAMES", "Browser", "find_chromium"]

#: Executables tried, in order, by :func:`find_chromium`.
BROWSER_NAMES: tuple[str, ...] = (
    "chromium",
    "chromium-headless-shell",
    "chromium-browser",
    "google-chrome",
    "google-chrome-stable",
)

# Software WebGL (SwiftShader) works on machines without a GPU or display; the rest keeps a
# headless run quiet and offline (no first-run UI, no background downloads or sync).
_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--use-gl=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--hide-scrollbars",
    "--mute-audio",
)


def find_chromium() -> str | None:
    """Path of a Chromium-family browser on PATH (``$UAV_ENV_CHROMIUM`` first), or None."""
    env = os.environ.get("UAV_ENV_CHROMIUM")
    if env:
        return shutil.which(env) or (env if Path(env).is_file() else None)
    for name in BROWSER_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class Browser:
    """One headless Chromium with one page, scripted over the DevTools pipe.

    Use as a context manager::

        with Browser(width=1000, height=800) as b:
            b.open("file:///tmp/replay.html")
            b.evaluate("uavViewer.seek(10)")
            png = b.screenshot()

    Console errors, uncaught exceptions and error log entries of the page are collected in
    :attr:`errors` (strings).

    Args:
        width, height: viewport size in CSS pixels (device scale factor 1).
        executable: the browser (None: :func:`find_chromium`).
        timeout: seconds to wait for any one reply.
    """

    def __init__(
        self,
        width: int = 1000,
        height: int = 800,
        executable: str | None = None,
        timeout: float = 60.0,
    ) -> None:
        exe = executable or find_chromium()
        if exe is None:
            raise StateError(
                "no Chromium found on PATH (tried "
                + ", ".join(BROWSER_NAMES)
                + "); install one (Debian: apt-get install chromium) or set UAV_ENV_CHROMIUM"
            )
        self.timeout = float(timeout)
        self.errors: list[str] = []
        self._events: list[dict[str, Any]] = []
        self._next_id = 0
        self._buffer = b""
        self._profile = tempfile.TemporaryDirectory(prefix="uav_env_chromium_")
        args = [
            exe,
            *_FLAGS,
            "--remote-debugging-pipe",
            f"--user-data-dir={self._profile.name}",
            f"--window-size={int(width)},{int(height)}",
            "about:blank",
        ]
        # The pipe protocol needs the browser's fd 3 (its input) and fd 4 (its output): the
        # shell moves our stdin/stdout pipes there, so no fd juggling happens in this process.
        script = 'exec "$@" 3<&0 4>&1 0</dev/null 1>/dev/null'
        self._proc = subprocess.Popen(
            ["/bin/sh", "-c", script, "sh", *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
        )
        try:
            target = self._call("Target.createTarget", {"url": "about:blank"})["targetId"]
            self._session = self._call(
                "Target.attachToTarget", {"targetId": target, "flatten": True}
            )["sessionId"]
            for method in ("Runtime.enable", "Log.enable", "Page.enable"):
                self.call(method)
            self.call(
                "Emulation.setDeviceMetricsOverride",
                {
                    "width": int(width),
                    "height": int(height),
                    "deviceScaleFactor": 1,
                    "mobile": False,
                },
            )
        except BaseException:
            self.close()
            raise

    # --- protocol -------------------------------------------------------------------------

    def _send(self, message: dict[str, Any]) -> None:
        assert self._proc.stdin is not None
        self._proc.stdin.write(json.dumps(message).encode() + b"\0")
        self._proc.stdin.flush()

    def _read(self, deadline: float) -> dict[str, Any]:
        assert self._proc.stdout is not None
        fd = self._proc.stdout.fileno()
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise StateError(f"the browser did not answer within {self.timeout:.0f} s")
            ready, _, _ = select.select([fd], [], [], left)
            if ready:
                chunk = os.read(fd, 1 << 20)
                if not chunk:
                    raise StateError(
                        f"the browser exited (code {self._proc.poll()}) during a DevTools call"
                    )
                self._buffer += chunk
        raw, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(raw)

    def _call(
        self, method: str, params: dict[str, Any] | None = None, session: str | None = None
    ) -> dict[str, Any]:
        self._next_id += 1
        msg: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        self._send(msg)
        deadline = time.monotonic() + self.timeout
        while True:
            reply = self._read(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise StateError(f"DevTools {method} failed: {reply['error']}")
                return reply.get("result", {})
            if "method" in reply:
                self._event(reply)

    def _event(self, event: dict[str, Any]) -> None:
        self._events.append(event)
        method, p = event["method"], event.get("params", {})
        if method == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            args = p.get("args", [])
            self.errors.append(
                "console." + p["type"] + ": " + " ".join(str(a.get("value", a)) for a in args)
            )
        elif method == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            exc = d.get("exception", {})
            self.errors.append(f"uncaught: {exc.get('description') or d.get('text')}")
        elif method == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            self.errors.append(f"log: {p['entry'].get('text')}")

    def call(self, method: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
        """Send one DevTools command to the page and return its result."""
        return self._call(method, params, self._session)

    def wait_event(self, method: str, timeout: float | None = None) -> dict[str, Any]:
        """Wait for the page's next event `method` (events already received count)."""
        for k, e in enumerate(self._events):
            if e["method"] == method:
                return self._events.pop(k)
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            e = self._read(deadline)
            if "method" in e:
                self._event(e)
                if e["method"] == method:
                    self._events.remove(e)
                    return e

    # --- page -----------------------------------------------------------------------------

    def open(self, url: str, ready: str | None = None) -> None:
        """Load `url` and wait for its load event, then until the JavaScript expression
        `ready` (a value or a promise) is truthy, if given.

        The page is always loaded afresh: a URL that differs from the current one only in
        its fragment (``#t=5``) would otherwise just scroll the open document.
        """
        for target in ("about:blank", url):
            self._events = [e for e in self._events if e["method"] != "Page.loadEventFired"]
            result = self.call("Page.navigate", {"url": target})
            if result.get("errorText"):
                raise StateError(f"could not open {target}: {result['errorText']}")
            self.wait_event("Page.loadEventFired")
        if ready is not None:
            deadline = time.monotonic() + self.timeout
            while not self.evaluate(ready):
                if time.monotonic() > deadline:
                    raise StateError(
                        f"{url} was not ready ({ready}) after {self.timeout:.0f} s; "
                        f"page errors: {self.errors}"
                    )
                time.sleep(0.05)

    def evaluate(self, expression: str) -> Any:
        """Evaluate a JavaScript expression in the page (promises are awaited) and return its
        JSON value; an exception in the page raises :class:`~uav_env.StateError`."""
        r = self.call(
            "Runtime.evaluate",
            {"expression": expression, "returnByValue": True, "awaitPromise": True},
        )
        if "exceptionDetails" in r:
            d = r["exceptionDetails"]
            text = d.get("exception", {}).get("description") or d.get("text")
            raise StateError(f"JavaScript error in {expression!r}: {text}")
        return r.get("result", {}).get("value")

    def click(self, x: float, y: float) -> None:
        """A left mouse click at viewport position (x, y), CSS pixels."""
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.call(
                "Input.dispatchMouseEvent",
                {"type": kind, "x": x, "y": y, "button": "left", "clickCount": 1},
            )

    def screenshot(self) -> bytes:
        """A PNG of the viewport."""
        return base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"})["data"])

    # --- lifetime -------------------------------------------------------------------------

    def close(self) -> None:
        """Quit the browser and delete its temporary profile (safe to call twice)."""
        proc = getattr(self, "_proc", None)
        if proc is not None and proc.poll() is None:
            try:
                self._send({"id": 0, "method": "Browser.close"})
            except OSError:
                pass
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for f in (proc.stdin, proc.stdout) if proc is not None else ():
            if f is not None:
                f.close()
        self._profile.cleanup()

    def __enter__(self) -> Browser:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
