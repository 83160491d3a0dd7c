"""A minimal headless-Chromium driver over the DevTools protocol (no new dependency).

Chromium is started with `--remote-debugging-port=0`; it writes the port it chose to
`<user-data-dir>/DevToolsActivePort`. We attach to the page target's WebSocket with the
`websockets` package (already a splatpilot dependency) and send CDP commands: navigate,
evaluate JavaScript, dispatch real mouse and keyboard input, take screenshots.

Why not selenium/playwright: neither is a declared dependency, and Playwright's own
browser download does not work offline; Debian's chromium plus this ~100-line client
drives the real browser with real input events (Input.dispatchMouseEvent goes through
Chromium's hit testing and event dispatch exactly like a user's click).
"""

from __future__ import annotations

import base64
import contextlib
import itertools
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

from websockets.sync.client import connect as ws_connect

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    env = os.environ.get("SPLATPILOT_CHROMIUM")
    if env and shutil.which(env):
        return shutil.which(env)
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class CDPError(RuntimeError):
    pass


class Browser:
    """One headless Chromium with one page. Use as a context manager."""

    def __init__(self, executable: str, width: int = 1400, height: int = 1300, log_path: Path | None = None) -> None:
        self.user_data = tempfile.mkdtemp(prefix="splatpilot-chromium-")
        self._log = open(log_path, "wb") if log_path else subprocess.DEVNULL
        args = [executable, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-extensions", "--no-first-run", "--no-default-browser-check",
                "--remote-debugging-port=0", "--remote-allow-origins=*", f"--user-data-dir={self.user_data}",
                f"--window-size={width},{height}", "about:blank"]
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self._ids = itertools.count(1)
        self.events: list[dict] = []
        self._stack = contextlib.ExitStack()
        try:
            port = self._port(timeout=30)
            self.ws = self._stack.enter_context(
                ws_connect(self._page_ws(port, timeout=15), max_size=64 * 2**20, open_timeout=10))
            self.send("Page.enable")
            self.send("Runtime.enable")
        except BaseException:
            self.close()
            raise

    def _port(self, timeout: float) -> int:
        f = Path(self.user_data) / "DevToolsActivePort"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise CDPError(f"chromium exited rc={self.proc.returncode} before opening the DevTools port")
            if f.exists():
                lines = f.read_text().split()
                if lines:
                    return int(lines[0])
            time.sleep(0.05)  # polling for the file Chromium writes, with a deadline
        raise CDPError(f"chromium wrote no DevToolsActivePort in {timeout} s")

    def _page_ws(self, port: int, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while True:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                targets = json.loads(r.read())
            pages = [t for t in targets if t.get("type") == "page" and t.get("webSocketDebuggerUrl")]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
            if time.monotonic() > deadline:
                raise CDPError(f"no page target: {targets}")
            time.sleep(0.1)

    # -- protocol
    def send(self, method: str, params: dict | None = None, timeout: float = 30.0) -> dict:
        mid = next(self._ids)
        self.ws.send(json.dumps({"id": mid, "method": method, "params": params or {}}))
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise CDPError(f"{method}: no answer in {timeout} s")
            msg = json.loads(self.ws.recv(timeout=remaining))
            if msg.get("id") == mid:
                if "error" in msg:
                    raise CDPError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if "method" in msg:
                self.events.append(msg)
                del self.events[:-500]

    def eval(self, expression: str, timeout: float = 30.0) -> Any:
        """Evaluate JavaScript in the page (promises awaited); return its JSON value."""
        r = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True},
                      timeout)
        if "exceptionDetails" in r:
            d = r["exceptionDetails"]
            raise CDPError(f"JS exception: {d.get('exception', {}).get('description') or d.get('text')}")
        return r.get("result", {}).get("value")

    def navigate(self, url: str, timeout: float = 30.0) -> None:
        self.send("Page.navigate", {"url": url})
        self.wait_for("document.readyState === 'complete'", timeout, f"page {url} loaded")

    def wait_for(self, expression: str, timeout: float = 20.0, what: str | None = None) -> Any:
        deadline = time.monotonic() + timeout
        last = None
        while True:
            try:
                value = self.eval(expression)
                if value:
                    return value
                last = value
            except CDPError as e:
                last = str(e)
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for {what or expression} (last: {last!r})")
            time.sleep(0.1)  # polling a page condition, with a deadline

    def click(self, x: float, y: float) -> None:
        """A real left click at viewport CSS pixel (x, y): move, press, release."""
        self.send("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": x, "y": y})
        for kind in ("mousePressed", "mouseReleased"):
            self.send("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left", "clickCount": 1})

    def click_selector(self, selector: str) -> None:
        box = self.eval(f"""(() => {{ const el = document.querySelector({json.dumps(selector)});
            if (!el) return null; el.scrollIntoView({{block: 'center'}}); const r = el.getBoundingClientRect();
            return [r.left + r.width / 2, r.top + r.height / 2]; }})()""")
        if box is None:
            raise CDPError(f"no element {selector!r}")
        self.click(*box)

    def type_into(self, selector: str, text: str, clear: bool = True) -> None:
        """Focus an input by clicking it, select its content, and type `text` as key input."""
        self.click_selector(selector)
        if clear:
            self.eval(f"document.querySelector({json.dumps(selector)}).select()")
        self.send("Input.insertText", {"text": text})

    def screenshot(self, path: Path, full_page: bool = True) -> Path:
        """A PNG of the page; full_page: the viewport is grown to the page height first
        (no scrollbar, nothing cut off), then restored."""
        if full_page:
            w, h = self.eval("[window.innerWidth, Math.max(document.documentElement.scrollHeight, window.innerHeight)]")
            self.send("Emulation.setDeviceMetricsOverride", {"width": w, "height": h, "deviceScaleFactor": 1,
                                                             "mobile": False})
            self.eval("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        try:
            data = self.send("Page.captureScreenshot", {"format": "png"})["data"]
        finally:
            if full_page:
                self.send("Emulation.clearDeviceMetricsOverride")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(data))
        return path

    def console_errors(self) -> list[str]:
        out = []
        for e in self.events:
            if e.get("method") == "Runtime.exceptionThrown":
                out.append(str(e["params"]["exceptionDetails"].get("exception", {}).get("description")))
            elif e.get("method") == "Runtime.consoleAPICalled" and e["params"].get("type") == "error":
                out.append(" ".join(str(a.get("value", a.get("description"))) for a in e["params"].get("args", [])))
        return out

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._stack.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self._log is not subprocess.DEVNULL:
            self._log.close()
        shutil.rmtree(self.user_data, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
