"""``--serve-web``: rerun's web viewer and the run's gRPC proxy, watched from a browser.

The browser test runs ``electrolocate locate ... --serve-web`` as a person would (stdin a
terminal, so the page stays up after the run until Ctrl-C), opens the printed URL in headless
Chromium (Debian's ``chromium``), waits for the viewer to start, and takes back what the page
holds: the viewer's own encoding of its active recording (``save_recording()`` of the handle the
served page keeps in ``window._handle``), read with rerun's reader. That is the data that came
through the gRPC stream the page reads (the URL's only source); it is checked against two
independent records of the same run: the ``--rrd`` file written beside it and the command's
JSON result. Set ``WEB_VIEWER_SCREENSHOT=docs/web-viewer.png`` to keep the screenshot.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import pty
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np
import pytest

from electrolocation.lab import rerun_scene as rs
from electrolocation.lab.web import DEFAULT_WEB_PORT, parse_serve_web, port_in_use, this_machine_address
from tests.browser import INSTALL, Chromium, chromium_path
from tests.helpers import CLI, cli, run_cli
from tests.helpers import no_work  # noqa: F401 (a fixture)
from tests.rrd_read import read_rrd



def _free_pair() -> int:
    """A port P with P and P+1 free on every interface."""
    for _ in range(200):
        with socket.socket() as s:
            s.bind(("0.0.0.0", 0))
            p = s.getsockname()[1]
        if p < 65534 and port_in_use(p) is None and port_in_use(p + 1) is None:
            return p
    raise RuntimeError("no two free ports next to each other")


# ------------------------------------------------------------------- the address
@pytest.mark.parametrize("text, host, port", [
    ("", None, DEFAULT_WEB_PORT), ("9191", None, 9191), (":9191", None, 9191),
    ("0.0.0.0:9191", None, 9191), ("lab-pc.local:8000", "lab-pc.local", 8000),
    ("192.168.1.20", "192.168.1.20", DEFAULT_WEB_PORT), ("[fe80::1]:9000", "fe80::1", 9000)])
def test_the_address_names_the_page_and_its_proxy(text, host, port):
    """The URL's host is the one given (by default this machine's address, never 0.0.0.0), the
    page is on PORT and its ?url= names the proxy on the same host at PORT+1."""
    addr = parse_serve_web(text)
    assert addr.host == (host or this_machine_address()) and addr.host != "0.0.0.0"
    page = urlsplit(addr.page_url)
    assert page.scheme == "http" and page.hostname == addr.host and page.port == port
    (proxy,) = parse_qs(page.query)["url"]          # decoded as the page's URLSearchParams decodes it
    proxy = urlsplit(proxy)
    assert proxy.scheme == "rerun+http" and proxy.hostname == addr.host and proxy.port == port + 1
    assert proxy.path == "/proxy"
    assert addr.local_grpc_url == f"rerun+http://127.0.0.1:{port + 1}/proxy"


@pytest.mark.parametrize("text, says", [
    ("host:abc", "port"), ("host:0", "1..65534"), ("host:65535", "1..65534"), ("fe80::1:9000", "brackets"),
    ("[fe80::1", "closing"), ("under_score!", "host name"), ("large-delrin-fresh", "after SCENE"),
    ("my-scene.toml", "after SCENE")])
def test_a_bad_address_is_refused_naming_the_problem(text, says):
    with pytest.raises(argparse.ArgumentTypeError, match=says):
        parse_serve_web(text)


def test_an_address_in_use_is_refused_in_one_line_before_any_work(capsys, tmp_path, no_work):
    """A port another program listens on, on either of the two ports and on any address (rerun
    listens on all), gets one line naming it and exit 2; no run starts, nothing is written (the
    command run in this process, as a child would run it)."""
    for busy_offset, what in ((0, "web viewer"), (1, "gRPC proxy")):
        port = _free_pair()
        with socket.socket() as other:
            other.bind(("127.0.0.1", port + busy_offset))      # loopback only still blocks 0.0.0.0
            other.listen(1)
            code, out, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--image", "model",
                                 "--rrd", str(tmp_path / "run.rrd"), "--serve-web", f"127.0.0.1:{port}")
        assert code == 2, err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and f"{what}'s port {port + busy_offset} cannot be listened on" in lines[0], err
        assert "in use" in lines[0] and "--serve-web 127.0.0.1:" in lines[0]      # the HOST given, another port
        assert out == "" and not (tmp_path / "run.rrd").exists()      # no run started


@pytest.mark.filterwarnings("ignore:RRD file has no footer")   # a server's --save writes none
def test_a_table_with_serve_web_exits_when_its_run_ends(tmp_path):
    """Without a terminal (CI, a pipe) the run does not wait for Ctrl-C: it serves while it runs,
    then exits with the run's status. With --connect beside it, that viewer gets the stream too."""
    from tests.lab.test_recorder_live import rerun_server
    saved = tmp_path / "server.rrd"
    port = _free_pair()
    with rerun_server(saved) as url:
        p = run_cli("table1", "--backend", "model", "--trials", "1", "--particles", "300",
                    "--conditions", "large-delrin-fresh", "--controllers", "min-variance",
                    "--out", str(tmp_path / "t1"), "--no-progress", "--connect", url,
                    "--serve-web", f"127.0.0.1:{port}", stdin=subprocess.DEVNULL)
        assert p.returncode == 0, p.stderr
        assert f"http://127.0.0.1:{port}/?url=" in p.stderr
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and rs.VOLTS not in _entities(saved):
            time.sleep(0.2)
    assert rs.VOLTS in _entities(saved)
    assert port_in_use(port) is None and port_in_use(port + 1) is None      # the servers went with it


def _entities(path) -> set:
    try:
        return read_rrd(path, complete=False).entities()
    except Exception:  # noqa: BLE001 - absent or still being written
        return set()


@pytest.mark.parametrize("refused", ["a folder with trials", "a scene of the other task"])
def test_a_refused_table_serves_no_page_and_spawns_no_viewer(capsys, tmp_path, monkeypatch, no_work, refused):
    """The table's own checks (its folder, its conditions) come before any viewer starts: a refused
    run says one line, and neither serves a page nor spawns a viewer (both started before them)."""
    from electrolocation.lab import recording, web
    from tests.helpers import cli

    def started(*a, **k):
        raise AssertionError("a viewer or a web page was started before the run's checks")
    monkeypatch.setattr(recording, "spawn_viewer", started)
    monkeypatch.setattr(web, "serve", started)
    out = tmp_path / "t1"
    cond = "large-delrin-fresh"
    if refused == "a folder with trials":
        out.mkdir()
        (out / "trials.jsonl").write_text(json.dumps({"key": "large-delrin-fresh/min-variance/0"}) + "\n")
    else:
        cond = "global-six-cylinders"
    code, stdout, err = cli(capsys, "table1", "--backend", "model", "--trials", "1", "--conditions", cond,
                            "--out", str(out), "--no-progress", "--spawn", "--serve-web", f"127.0.0.1:{_free_pair()}")
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "watch in a browser" not in err, err


def test_serve_web_with_rrd_dir_is_refused(capsys, no_work):
    code, _, err = cli(capsys, "table1", "--backend", "model", "--trials", "1", "--rrd-dir", "x",
                       "--serve-web", f"127.0.0.1:{_free_pair()}")
    assert code == 2 and "--rrd-dir" in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------- in a browser
_SAVE_RECORDING = """(() => {
  try {
    const a = window._handle.save_recording();
    let s = '';
    for (let i = 0; i < a.length; i += 8192) s += String.fromCharCode.apply(null, a.subarray(i, i + 8192));
    return {rrd: btoa(s)};
  } catch (e) { return {error: String(e)}; }
})()"""


class _Lines(threading.Thread):
    """A child's stream read line by line in the background (so a wait for a line is bounded)."""

    def __init__(self, stream):
        super().__init__(daemon=True)
        self.stream, self.lines, self.cond = stream, [], threading.Condition()
        self.start()

    def run(self):
        for line in iter(self.stream.readline, ""):
            with self.cond:
                self.lines.append(line)
                self.cond.notify_all()

    def wait_for(self, text: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                hit = next((ln for ln in self.lines if text in ln), None)
                if hit is not None:
                    return hit
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no line with {text!r} in {timeout_s:g} s; got {''.join(self.lines)!r}")
                self.cond.wait(left)


def _page_recording(browser, path: Path, done, timeout_s: float):
    """The page's active recording, read back, once ``done(recording)`` holds."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        got = browser.evaluate(_SAVE_RECORDING, timeout_s=30)
        if "rrd" in got:
            path.write_bytes(base64.b64decode(got["rrd"]))
            try:
                last = read_rrd(path, complete=False)
            except ValueError as exc:     # the active recording is not the run's (yet): no data in it
                last = str(exc)
            else:
                if done(last):
                    return last
        else:
            last = got["error"]
        time.sleep(2.0)                   # each look costs the page a frame or two
    raise AssertionError(f"the page's recording is not all there after {timeout_s:g} s; last: "
                         f"{dict((k, len(v)) for k, v in last.rows.items()) if hasattr(last, 'rows') else last}")


def test_a_run_served_to_a_browser_arrives_there(tmp_path):
    if chromium_path() is None:
        pytest.skip(f"headless Chromium is needed for the browser test: {INSTALL} (as root)")
    port = _free_pair()
    # the page as another machine opens it: from an origin other than localhost (the proxy must
    # accept a page of another origin, which rerun's does not by default). 127.0.0.2 is such an
    # origin and still this machine's loopback (the servers listen on every interface), so the
    # test's traffic never leaves the loopback range
    host = "127.0.0.2"
    rrd = tmp_path / "run.rrd"
    primary, replica = pty.openpty()          # stdin a terminal: the page stays up until Ctrl-C
    # the run stops at Ctrl-C as a foreground process does: a SIGINT this process ignores (SIG_IGN, which
    # an exec keeps; seen in a test worker, the child's /proc status then has SIGINT and SIGQUIT in
    # SigIgn, as C's system() leaves them while it runs) would leave the child deaf to it
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        proc = subprocess.Popen([*CLI, "locate", "large-delrin-fresh", "--backend", "model", "--image", "model",
                                 "--particles", "500", "--start", "30,-25", "--json", "--rrd", str(rrd),
                                 "--serve-web", f"{host}:{port}"],
                                stdin=replica, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
    finally:
        signal.signal(signal.SIGINT, previous)
    os.close(replica)
    out, err = _Lines(proc.stdout), _Lines(proc.stderr)
    browser = None
    try:
        browser = Chromium(tmp_path / "chromium-profile", width=640, height=400)   # starts beside the run
        url = err.wait_for("watch in a browser: ", 60).split("watch in a browser: ", 1)[1].strip()
        assert url.startswith(f"http://{host}:{port}/?url=")
        import psutil       # the docs' word: both servers listen on every interface, whatever HOST is
        listening = {c.laddr.port: c.laddr.ip for c in psutil.Process(proc.pid).net_connections(kind="tcp")
                     if c.status == psutil.CONN_LISTEN}
        assert listening.get(port) == "0.0.0.0" and listening.get(port + 1) == "0.0.0.0", listening
        browser.send("Page.enable")
        browser.send("Network.enable")
        browser.send("Page.navigate", url=url)
        browser.wait_for("typeof window._handle === 'object'", timeout_s=30)   # the viewer started
        err.wait_for("the run is over", 90)                 # the whole run is at the proxy now
        res = json.loads(out.wait_for('"steps"', 5))
        n = res["steps"]
        # the page takes what the proxy kept at its own pace (a software rasteriser here): bounded
        page = _page_recording(browser, tmp_path / "page.rrd", timeout_s=90,
                               done=lambda r: len(r.rows.get(rs.VOLTS, [])) >= n
                               and len(r.rows.get(rs.PARTICLES, [])) >= n + 1)
        shot = browser.screenshot(tmp_path / "web-viewer.png")
        if os.environ.get("WEB_VIEWER_SCREENSHOT"):
            shutil.copyfile(shot, os.environ["WEB_VIEWER_SCREENSHOT"])
        proxied = [e["params"]["request"]["url"] for e in browser.events
                   if e.get("method") == "Network.requestWillBeSent"
                   and f"{host}:{port + 1}/" in e["params"]["request"]["url"]]
    finally:
        if browser is not None:
            browser.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)                   # Ctrl-C
        try:
            code = proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            raise
        finally:
            os.close(primary)
    assert code == 0, "".join(err.lines)
    assert proxied, "the page made no request to the gRPC proxy"
    assert shot.stat().st_size > 10_000
    # what the page holds is what the run measured (its JSON) ...
    assert sorted(page.steps(rs.VOLTS)) == list(range(1, n + 1))
    volts = [v[0] for v in page.column(rs.VOLTS, "Scalars:scalars")]
    np.testing.assert_allclose(volts, [np.mean(v) for v in res["readings_v"]], rtol=1e-12)
    assert [len(p) for p in page.column(rs.PARTICLES, "Points2D:positions")] == [500] * (n + 1)
    # ... and the recording the --rrd file beside it holds: every entity, every row
    filed = read_rrd(rrd)                                     # complete: it has its footer
    assert {k: len(v) for k, v in page.rows.items()} == {k: len(v) for k, v in filed.rows.items()}
    assert set(filed.static) <= set(page.static)
    for entity in (rs.CARRIAGE, rs.PATH, rs.ESTIMATE):
        assert page.column(entity, next(iter(filed.rows[entity][0].values))) == \
            filed.column(entity, next(iter(filed.rows[entity][0].values)))
    assert port_in_use(port) is None and port_in_use(port + 1) is None     # Ctrl-C stopped both servers


@pytest.mark.parametrize("busy_offset, says", [(0, "web viewer's port"), (1, "gRPC proxy did not start")])
def test_a_port_taken_after_the_check_is_said_in_one_line(busy_offset, says, monkeypatch):
    """Between the check and the start another program may take a port: rerun's web server
    raises, its gRPC server only logs from its thread; both become one UsageError line."""
    from electrolocation.estimator.backend import UsageError
    from electrolocation.lab import web
    from electrolocation.lab.web import WebServer
    monkeypatch.setattr(web, "GRPC_START_TIMEOUT_S", 2.0)    # the port is held: waiting longer changes nothing
    port = _free_pair()
    holder = subprocess.Popen([sys.executable, "-c", "import socket, sys, time; s = socket.socket(); "
                               f"s.bind(('127.0.0.1', {port + busy_offset})); s.listen(); print(1, flush=True); "
                               "sys.stdin.read()"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "1"
        with pytest.raises(UsageError, match=says):
            WebServer(parse_serve_web(f"127.0.0.1:{port}"))
    finally:
        holder.stdin.close()
        holder.wait(timeout=10)


@pytest.mark.parametrize("typed, hint", [("127.0.0.1:{port}", "--serve-web 127.0.0.1:"), (":{port}", "--serve-web :"),
                                         ("0.0.0.0:{port}", "--serve-web :")])
def test_the_hint_for_a_port_in_use_keeps_the_host_typed(typed, hint):
    from electrolocation.estimator.backend import UsageError
    from electrolocation.lab.web import check_serve_web
    port = _free_pair()
    with socket.socket() as other:
        other.bind(("127.0.0.1", port))
        other.listen(1)
        with pytest.raises(UsageError) as caught:
            check_serve_web(parse_serve_web(typed.format(port=port)))
    said = str(caught.value)
    assert hint in said and f"{hint}{port}" not in said     # another port, the host as typed (or none)
