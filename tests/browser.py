"""Headless Chromium driven through its DevTools protocol (for the ``--serve-web`` tests).

Debian's ``chromium`` (``apt-get install -y chromium``) is started with a fresh profile, no
network of its own (background networking, sync, component updates, QUIC off) and
``--remote-debugging-port=0``; the port it picks is read from ``DevToolsActivePort`` in the
profile. The protocol is spoken over one websocket (``websockets``, a rerun-sdk dependency).
Every wait is bounded.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

INSTALL = "apt-get update && apt-get install -y chromium"


def chromium_path() -> str | None:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return None


class DevToolsError(RuntimeError):
    pass


class Chromium:
    """One headless Chromium with one page; ``close()`` ends it (it is a context manager)."""

    def __init__(self, profile_dir: Path, *, width: int = 1280, height: int = 800, timeout_s: float = 20.0):
        from websockets.sync.client import connect
        exe = chromium_path()
        if exe is None:
            raise DevToolsError(f"chromium is not installed ({INSTALL})")
        self.profile = Path(profile_dir)
        self.profile.mkdir(parents=True, exist_ok=True)
        self.log_path = self.profile.parent / f"{self.profile.name}.log"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             # WebGL on the CPU (SwiftShader): the viewer draws with WebGL where there is no GPU
             "--enable-unsafe-swiftshader",
             f"--user-data-dir={self.profile}", "--remote-debugging-port=0", f"--window-size={width},{height}",
             "about:blank"],
            # its own process group: Chromium's helpers (the network service holds the page's sockets)
            # go with it at close()
            stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)
        self._id = 0
        self.events: list[dict] = []
        try:
            port = self._devtools_port(timeout_s)
            page = self._page_target(port, timeout_s)
            self._connection = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=timeout_s)
            self.ws = self._connection.__enter__()
        except BaseException:
            self.close()
            raise

    def _devtools_port(self, timeout_s: float) -> int:
        active = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise DevToolsError(f"chromium exited ({self.proc.returncode}); see {self.log_path}")
            try:
                return int(active.read_text().split()[0])
            except (OSError, ValueError, IndexError):
                time.sleep(0.05)
        raise DevToolsError(f"chromium gave no DevTools port in {timeout_s:g} s; see {self.log_path}")

    @staticmethod
    def _page_target(port: int, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=timeout_s) as r:
                pages = [t for t in json.load(r) if t.get("type") == "page"]
            if pages:
                return pages[0]
            time.sleep(0.05)
        raise DevToolsError("chromium has no page")

    # ------------------------------------------------------------------ protocol
    def send(self, method: str, timeout_s: float = 10.0, **params):
        """Call ``method``; its result. Events that arrive meanwhile go to ``self.events``."""
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DevToolsError(f"{method}: no answer in {timeout_s:g} s")
            try:
                msg = json.loads(self.ws.recv(timeout=left))
            except TimeoutError:
                continue
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise DevToolsError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if "method" in msg:
                self.events.append(msg)

    def evaluate(self, expression: str, *, await_promise: bool = False, timeout_s: float = 10.0):
        """The JSON value of ``expression`` in the page."""
        res = self.send("Runtime.evaluate", timeout_s=timeout_s, expression=expression,
                        returnByValue=True, awaitPromise=await_promise)
        if "exceptionDetails" in res:
            raise DevToolsError(f"{expression[:60]!r}: {res['exceptionDetails'].get('text')} "
                                f"{res['exceptionDetails'].get('exception', {}).get('description', '')}")
        return res.get("result", {}).get("value")

    def wait_for(self, expression: str, *, timeout_s: float, every_s: float = 0.2):
        """Poll ``expression`` until it is truthy; its value, or DevToolsError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < deadline:
            last = self.evaluate(expression)
            if last:
                return last
            time.sleep(every_s)
        raise DevToolsError(f"{expression[:80]!r} still {last!r} after {timeout_s:g} s")

    def screenshot(self, path: Path) -> Path:
        data = self.send("Page.captureScreenshot", timeout_s=20.0, format="png")["data"]
        Path(path).write_bytes(base64.b64decode(data))
        return Path(path)

    def console_messages(self) -> list[str]:
        return [" ".join(str(a.get("value", a.get("description", ""))) for a in e["params"].get("args", []))
                for e in self.events if e.get("method") == "Runtime.consoleAPICalled"]

    def close(self) -> None:
        ws = getattr(self, "ws", None)
        if ws is not None:
            try:
                ws.close()
            except Exception:  # noqa: BLE001 - the browser goes anyway
                pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        # any helper process left (a renderer, the network service with the page's connections open)
        # would keep a server the test then stops waiting for its clients: the whole group goes
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self._log.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
