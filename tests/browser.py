"""A headless Chromium driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``), for page tests.

No driver download and no websocket: Chromium reads CDP messages (JSON, NUL-terminated)
on fd 3 and writes them on fd 4. ``Browser.open(url)`` gives a ``Page`` that can
evaluate JavaScript, click at an element's centre with real mouse events and take a
screenshot. The browser runs in its own process group and ``close()`` ends it.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time

from shared.priority import follow_nice

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-extensions", "--mute-audio", "--window-size=1100,1000"]


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


class CDPError(RuntimeError):
    pass


class Browser:
    def __init__(self, exe: str | None = None, nice: int = 0):
        exe = exe or chromium()
        if exe is None:
            raise CDPError("no chromium on PATH")
        self.profile = tempfile.mkdtemp(prefix="softstewart-chromium-")
        to_chrome_r, self._w = os.pipe()
        self._r, from_chrome_w = os.pipe()

        def child_fds():  # Chromium's pipe is fds 3 (in) and 4 (out); move both out of the way first
            a, b = os.dup(to_chrome_r), os.dup(from_chrome_w)
            os.dup2(a, 3)
            os.dup2(b, 4)
            if nice:  # the browser as a lab runs it beside the rig's services (`nice -n 10 chromium`)
                os.nice(nice)

        self.log = tempfile.NamedTemporaryFile(prefix="softstewart-chromium-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(
            [exe, *FLAGS, f"--user-data-dir={self.profile}", "--remote-debugging-pipe", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.STDOUT,
            preexec_fn=child_fds, pass_fds=(3, 4), start_new_session=True,
        )
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        if nice:  # it leads its own session: without this its nice would not count against the services'
            follow_nice(self.proc.pid)
        self._id = 0
        self._lock = threading.Lock()
        self._cond = threading.Condition()
        self._replies: dict[int, dict] = {}
        self.events: list[dict] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._r, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                with self._cond:
                    self._replies[-1] = {}
                    self._cond.notify_all()
                return
            buf += chunk
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                msg = json.loads(raw)
                with self._cond:
                    if "id" in msg:
                        self._replies[msg["id"]] = msg
                    else:
                        self.events.append(msg)
                    self._cond.notify_all()

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             timeout_s: float = 15.0) -> dict:
        with self._lock:
            self._id += 1
            i = self._id
            msg = {"id": i, "method": method, "params": params or {}}
            if session:
                msg["sessionId"] = session
            os.write(self._w, json.dumps(msg).encode() + b"\0")
        with self._cond:
            if not self._cond.wait_for(lambda: i in self._replies or -1 in self._replies, timeout=timeout_s):
                raise CDPError(f"{method}: no answer within {timeout_s} s")
            if i not in self._replies:
                raise CDPError(f"{method}: chromium closed the pipe")
            rep = self._replies.pop(i)
        if "error" in rep:
            raise CDPError(f"{method}: {rep['error']}")
        return rep.get("result", {})

    def open(self, url: str) -> Page:
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        sid = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        page = Page(self, sid)
        page.call("Page.enable")
        page.call("Runtime.enable")
        page.call("Page.navigate", {"url": url})
        return page

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout_s=3.0)
        except CDPError:
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(timeout=5)
        for fd in (self._w, self._r):
            try:
                os.close(fd)
            except OSError:
                pass
        shutil.rmtree(self.profile, ignore_errors=True)


class Page:
    def __init__(self, browser: Browser, session: str):
        self.browser = browser
        self.session = session

    def call(self, method: str, params: dict | None = None, timeout_s: float = 15.0) -> dict:
        return self.browser.call(method, params, self.session, timeout_s)

    def eval(self, expr: str):
        """The value of JavaScript ``expr`` (JSON-able), or CDPError with the page's exception."""
        r = self.call("Runtime.evaluate", {"expression": expr, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in r:
            raise CDPError(f"{expr}: {r['exceptionDetails'].get('exception', {}).get('description')}")
        return r["result"].get("value")

    def wait(self, expr: str, timeout_s: float, what: str = ""):
        deadline = time.monotonic() + timeout_s
        v = None
        while time.monotonic() < deadline:
            try:
                v = self.eval(expr)
            except CDPError:
                v = None
            if v:
                return v
            time.sleep(0.1)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what or expr} (last {v!r})")

    def click(self, selector: str) -> None:
        """Press and release the left mouse button at the centre of ``selector``'s element."""
        box = self.eval(f"(() => {{ const r = document.querySelector({json.dumps(selector)})"
                        ".getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; })()")
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent",
                      {"type": kind, "x": box[0], "y": box[1], "button": "left", "clickCount": 1})

    def screenshot(self, path) -> None:
        data = self.call("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True})["data"]
        with open(path, "wb") as f:
            f.write(base64.b64decode(data))
