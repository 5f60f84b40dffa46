"""A minimal headless-Chromium driver over the DevTools protocol on a pipe (no extra package).

Used by ``tests/test_html.py`` to check the planner's page in a real browser, and to take the
screenshot in docs/explain.md::

    python tests/chromium.py out/sol12/recommendation.html docs/img/recommendation.png 1400 900

Chromium is started with ``--remote-debugging-pipe``: it reads protocol commands (JSON, each ended
by a NUL byte) on file descriptor 3 and writes replies and events on descriptor 4. Every request
the page makes is seen as a ``Network.requestWillBeSent`` event and kept in
:attr:`Chromium.requests`.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

#: Executable names tried in order (``DROID_RL_CHROMIUM`` overrides).
NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")


def find_chromium() -> str | None:
    """Path of a Chromium / Chrome executable, or ``None``."""
    env = os.environ.get("DROID_RL_CHROMIUM")
    if env:
        return shutil.which(env) or (env if Path(env).is_file() else None)
    for n in NAMES:
        p = shutil.which(n)
        if p:
            return p
    return None


class ChromiumError(RuntimeError):
    """The browser did not start, answered with an error, or a wait timed out."""


class Chromium:
    """One headless browser with one page (a context manager).

    Args:
        width, height: viewport in CSS pixels (device scale 1).
        timeout: seconds to wait for any single reply.
    """

    def __init__(self, width: int = 1400, height: int = 1000, timeout: float = 60.0,
                 executable: str | None = None):
        exe = executable or find_chromium()
        if exe is None:
            raise ChromiumError("no Chromium executable found (tried " + ", ".join(NAMES) + ")")
        self.timeout = timeout
        self.requests: list[str] = []
        self.console_errors: list[str] = []
        self._events: queue.Queue = queue.Queue()
        self._replies: dict[int, dict] = {}
        self._cond = threading.Condition()
        self._next_id = 0
        self._profile = tempfile.mkdtemp(prefix="droid-chromium-")
        cmd_r, self._cmd_w = os.pipe()
        self._evt_r, evt_w = os.pipe()

        def fds():  # in the child: the protocol's descriptors 3 (commands in) and 4 (events out)
            # Through fresh copies: dup2 onto the same number would keep close-on-exec, and the
            # copies cannot be 3 or 4 (both are taken by the pipes above).
            a, b = os.dup(cmd_r), os.dup(evt_w)
            os.dup2(a, 3)
            os.dup2(b, 4)

        args = [exe, "--headless=new", "--remote-debugging-pipe", f"--user-data-dir={self._profile}",
                "--no-first-run", "--no-default-browser-check", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--disable-extensions",
                "--disable-default-apps", "--mute-audio", "--hide-scrollbars",
                # WebGL (plotly's 3D scene) on the CPU: SwiftShader, explicitly allowed.
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                f"--window-size={width},{height}", "about:blank"]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            args.insert(1, "--no-sandbox")  # Chromium refuses to run as root with its sandbox
        # preexec_fn only calls dup/dup2 (no lock a parent thread could hold); subprocess has no
        # other way to place descriptors at fixed numbers.
        self._proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, close_fds=False,
                                      preexec_fn=fds)  # noqa: PLW1509
        os.close(cmd_r)
        os.close(evt_w)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        target = self.send("Target.createTarget", {"url": "about:blank"}, session=False)
        self.session = self.send("Target.attachToTarget",
                                 {"targetId": target["targetId"], "flatten": True},
                                 session=False)["sessionId"]
        for domain in ("Page", "Network", "Runtime"):
            self.send(f"{domain}.enable")
        self.send("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})

    # ---- protocol plumbing ----
    def _read(self) -> None:
        buf = b""
        with os.fdopen(self._evt_r, "rb", buffering=0) as f:
            while True:
                chunk = f.read(1 << 16)
                if not chunk:
                    break
                buf += chunk
                *msgs, buf = buf.split(b"\0")
                for m in msgs:
                    self._dispatch(json.loads(m))
        with self._cond:
            self._cond.notify_all()

    def _dispatch(self, msg: dict) -> None:
        if "id" in msg:
            with self._cond:
                self._replies[msg["id"]] = msg
                self._cond.notify_all()
            return
        method = msg.get("method")
        params = msg.get("params", {})
        if method == "Network.requestWillBeSent":
            self.requests.append(params["request"]["url"])
        elif method == "Runtime.exceptionThrown":
            self.console_errors.append(json.dumps(params.get("exceptionDetails", {}))[:500])
        elif method == "Runtime.consoleAPICalled" and params.get("type") == "error":
            self.console_errors.append(json.dumps(params.get("args", []))[:500])
        self._events.put(msg)

    def send(self, method: str, params: dict | None = None, *, session: bool = True) -> dict:
        """Send one command and return its ``result`` (raises :class:`ChromiumError`)."""
        with self._cond:
            self._next_id += 1
            mid = self._next_id
        msg = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self.session
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + self.timeout
        with self._cond:
            while mid not in self._replies:
                left = deadline - time.monotonic()
                if left <= 0 or self._proc.poll() is not None:
                    raise ChromiumError(f"{method}: no reply (browser exit code "
                                        f"{self._proc.poll()})")
                self._cond.wait(min(left, 0.5))
            reply = self._replies.pop(mid)
        if "error" in reply:
            raise ChromiumError(f"{method}: {reply['error']}")
        return reply.get("result", {})

    # ---- page helpers ----
    def open(self, url: str) -> None:
        """Navigate and wait for the load event."""
        while not self._events.empty():
            self._events.get_nowait()
        self.send("Page.navigate", {"url": url})
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                msg = self._events.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise ChromiumError(f"{url}: no load event in {self.timeout} s") from None
            if msg.get("method") == "Page.loadEventFired":
                return

    def evaluate(self, expression: str):
        """The JSON value of a JavaScript expression in the page (promises awaited)."""
        r = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                           "awaitPromise": True})
        if "exceptionDetails" in r:
            raise ChromiumError(f"{expression}: {r['exceptionDetails'].get('text')}")
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout: float | None = None, poll: float = 0.1):
        """Poll ``expression`` until it is truthy; returns its value."""
        deadline = time.monotonic() + (timeout or self.timeout)
        while True:
            v = self.evaluate(expression)
            if v:
                return v
            if time.monotonic() > deadline:
                raise ChromiumError(f"waited {timeout or self.timeout} s for {expression}")
            time.sleep(poll)

    def screenshot(self, selector: str | None = None) -> bytes:
        """PNG bytes of the viewport, or of the element matching ``selector``."""
        params: dict = {"format": "png"}
        if selector is not None:
            rect = self.evaluate(
                f"(() => {{ const r = document.querySelector({json.dumps(selector)})"
                ".getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; })()")
            params["clip"] = {"x": rect[0], "y": rect[1], "width": rect[2], "height": rect[3],
                              "scale": 1}
        return base64.b64decode(self.send("Page.captureScreenshot", params)["data"])

    def close(self) -> None:
        try:
            if self._proc.poll() is None:
                self.send("Browser.close", session=False)
        except (ChromiumError, OSError):
            pass
        try:
            self._proc.wait(10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        os.close(self._cmd_w)
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


if __name__ == "__main__":  # python tests/chromium.py PAGE.html OUT.png [WIDTH HEIGHT]
    page, out = Path(sys.argv[1]).resolve(), Path(sys.argv[2])
    w, h = (int(sys.argv[3]), int(sys.argv[4])) if len(sys.argv) > 4 else (1400, 900)
    with Chromium(w, h) as b:
        b.open(page.as_uri())
        b.wait_for("document.body.dataset.ready")
        time.sleep(0.5)  # let WebGL finish its frame
        out.write_bytes(b.screenshot())
        print(f"{out}: {out.stat().st_size} bytes; requests {b.requests}")
