"""Screenshots of the page by a headless chromium driven over the DevTools protocol (tests, docs' figure).

One browser for many screenshots: :class:`HeadlessChromium` starts ``chromium --headless`` with WebGL on
SwiftShader (no GPU, no display) and a DevTools port, opens the page and takes PNGs on request. Uses the
``websockets`` package (a dependency of viser).
"""

from __future__ import annotations

import base64
import itertools
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

__all__ = ["HeadlessChromium", "find_chromium"]


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        exe = shutil.which(name)
        if exe:
            return exe
    return None


class HeadlessChromium:
    """``with HeadlessChromium(url) as b: png = b.screenshot()``; ``FileNotFoundError`` without chromium."""

    def __init__(self, url: str, size=(800, 600), exe: str | None = None, timeout: float = 30.0):
        exe = exe or find_chromium()
        if exe is None:
            raise FileNotFoundError("chromium not found (apt-get install chromium)")
        self._profile = tempfile.TemporaryDirectory()
        self._ids = itertools.count(1)
        self.proc = subprocess.Popen(
            [exe, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--hide-scrollbars", "--no-first-run", "--remote-debugging-port=0", "--remote-allow-origins=*",
             f"--user-data-dir={self._profile.name}", f"--window-size={size[0]},{size[1]}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            port = self._devtools_port(timeout)
            self.ws = self._connect(port, timeout)
            self.call("Page.enable")
            self.call("Emulation.setDeviceMetricsOverride", width=int(size[0]), height=int(size[1]),
                      deviceScaleFactor=1, mobile=False)
            self.call("Page.navigate", url=url)
        except BaseException:
            self.close()
            raise

    def _devtools_port(self, timeout: float) -> int:
        f = Path(self._profile.name) / "DevToolsActivePort"
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if f.is_file() and f.read_text().strip():
                return int(f.read_text().split()[0])
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited with {self.proc.returncode} before it opened DevTools")
            time.sleep(0.05)
        raise TimeoutError("chromium did not open its DevTools port")

    def _connect(self, port: int, timeout: float):
        import urllib.request

        from websockets.sync.client import connect

        end = time.monotonic() + timeout
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                if pages:
                    return connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=timeout)
            except OSError:
                pass
            if time.monotonic() > end:
                raise TimeoutError("no page target in chromium's DevTools")
            time.sleep(0.1)

    def call(self, method: str, timeout: float = 30.0, **params) -> dict:
        """One DevTools command; its result (events in between are dropped)."""
        i = next(self._ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        end = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, end - time.monotonic())))
            if msg.get("id") == i:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True).get("result", {}).get("value")

    def screenshot(self, path: str | Path | None = None, timeout: float = 60.0) -> bytes:
        png = base64.b64decode(self.call("Page.captureScreenshot", timeout=timeout, format="png")["data"])
        if path is not None:
            Path(path).write_bytes(png)
        return png

    def close(self) -> None:
        ws = getattr(self, "ws", None)
        if ws is not None:
            try:
                ws.close()
            except Exception:
                pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._profile.cleanup()

    def __enter__(self) -> HeadlessChromium:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
