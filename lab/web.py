"""Watching a run in a browser: ``--serve-web [HOST][:PORT]``.

The process serves rerun's web viewer over HTTP on PORT (default 9090) and a gRPC proxy on
PORT+1 (default 9091), both with rerun-sdk's public API (``rr.serve_web_viewer``,
``rr.serve_grpc``). Every recording the command opens streams to that proxy (an
``rr.GrpcSink``, beside a ``--rrd`` file or a ``--connect`` viewer if those are given too); the
proxy keeps what it received (up to 1 GiB) for a browser that connects late, and sends it on to
every browser watching. One proxy serves the whole process, so the recordings of a table's
conditions, written by its worker processes, all arrive at the same page.

rerun-sdk 0.41's ``serve_grpc`` and ``serve_web_viewer`` take a port, not an address: both
listen on every interface of this machine (0.0.0.0). Anyone who can reach the two ports can
watch the run, and, as with any rerun proxy, log into it; nothing asks for a password. HOST is
therefore only the name printed in the URL, the one another machine uses to reach this one
(default: this machine's address on its network).

When the run ends the process keeps serving until Ctrl-C if its input is a terminal (a person
is there to read the page), and exits with the run's status otherwise (CI, a pipe, a batch job).
"""

from __future__ import annotations

import argparse
import re
import signal
import socket
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from importlib import resources
from urllib.parse import quote

from electrolocation.estimator.backend import UsageError

DEFAULT_WEB_PORT = 9090            # rerun's own default for its web viewer
SERVER_MEMORY_LIMIT = "1GiB"       # what the proxy keeps for a late browser (rerun's default)
# how long the gRPC proxy may take to listen: its server starts on a thread of its own, which a busy
# machine can keep waiting for seconds; the wait ends as soon as it listens, so only a port taken
# since the check waits this long before it is said
GRPC_START_TIMEOUT_S = 30.0
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")
_ALL_INTERFACES = ("0.0.0.0", "::", "[::]", "*")


@dataclass(frozen=True)
class WebAddress:
    """Where a browser finds the run: ``http://host:web_port`` and the proxy on ``grpc_port``."""

    host: str
    web_port: int
    host_given: bool = field(default=False, compare=False)   # HOST was typed (a hint keeps it)

    @property
    def grpc_port(self) -> int:
        return self.web_port + 1

    def grpc_url(self, host: str | None = None) -> str:
        """The proxy's URL as a rerun client names it (``host`` defaults to this address's)."""
        return f"rerun+http://{_url_host(host or self.host)}:{self.grpc_port}/proxy"

    @property
    def local_grpc_url(self) -> str:
        """The proxy as this machine's own recordings reach it."""
        return self.grpc_url("127.0.0.1")

    @property
    def page_url(self) -> str:
        """The page to open: the web viewer, told (``?url=``) which proxy to read."""
        return f"http://{_url_host(self.host)}:{self.web_port}/?url={quote(self.grpc_url(), safe='')}"


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def this_machine_address() -> str:
    """This machine's address on its network (the interface of its default route), else its
    host name, else 127.0.0.1. Nothing is sent: connecting a UDP socket only picks a route."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.254.254.254", 9))
            addr = s.getsockname()[0]
            if not addr.startswith("127."):
                return addr
    except OSError:
        pass
    name = socket.gethostname()
    return name if name and _HOSTNAME.match(name) and name != "localhost" else "127.0.0.1"


def parse_serve_web(text: str) -> WebAddress:
    """``--serve-web``'s value: empty, ``HOST``, ``PORT``, ``:PORT`` or ``HOST:PORT``
    (an IPv6 host in brackets). Raises argparse.ArgumentTypeError naming what is wrong."""
    text = (text or "").strip()
    host, port_text = "", ""
    if text.startswith("["):                                   # [v6]:PORT or [v6]
        end = text.find("]")
        if end < 0:
            raise argparse.ArgumentTypeError(f"{text!r}: an IPv6 host needs its closing ']'")
        host, rest = text[1:end], text[end + 1:]
        if rest and not rest.startswith(":"):
            raise argparse.ArgumentTypeError(f"{text!r}: expected [HOST]:PORT")
        port_text = rest[1:]
    elif text.isdigit():
        port_text = text
    elif text.count(":") == 1:
        host, port_text = text.split(":")
    elif ":" in text:
        raise argparse.ArgumentTypeError(f"{text!r}: write an IPv6 host in brackets, e.g. [::1]:9090")
    else:
        host = text
    if port_text:
        if not port_text.isdigit() or not 1 <= int(port_text) <= 65534:
            raise argparse.ArgumentTypeError(f"{text!r}: the port must be a whole number in 1..65534 "
                                             f"(the gRPC proxy takes the next one), got {port_text!r}")
    if host and not port_text and _names_a_scene(host):
        raise argparse.ArgumentTypeError(f"{text!r} is a scene, not a host: put a bare --serve-web after SCENE, "
                                         f"or give HOST:PORT")
    if host and host not in _ALL_INTERFACES and not (_HOSTNAME.match(host) or _is_ip(host)):
        raise argparse.ArgumentTypeError(f"{text!r}: {host!r} is not a host name or an IP address")
    given = bool(host) and host not in _ALL_INTERFACES
    if not given:
        host = this_machine_address()
    return WebAddress(host, int(port_text) if port_text else DEFAULT_WEB_PORT, host_given=given)


def _names_a_scene(text: str) -> bool:
    """Whether a bare ``--serve-web`` value is the command's SCENE, taken as the option's value
    (``locate --serve-web large-delrin-fresh``): a built-in scene's name or a scene file."""
    if text.endswith(".toml"):
        return True
    return resources.files("electrolocation.models.scenes").joinpath(f"{text}.toml").is_file()


def _is_ip(text: str) -> bool:
    for family in (socket.AF_INET, socket.AF_INET6):
        try:
            socket.inet_pton(family, text)
            return True
        except OSError:
            pass
    return False


def port_in_use(port: int) -> str | None:
    """Why ``port`` cannot be listened on by every interface (as rerun does), or None if it can.

    The socket is bound as rerun's servers bind theirs (0.0.0.0, SO_REUSEADDR), so a port that
    only lingers in TIME_WAIT counts as free and one a program listens on, on any address, not."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("0.0.0.0", port))
            s.listen(1)
        except OSError as exc:
            return exc.strerror or str(exc)
    return None


def check_serve_web(addr: WebAddress) -> None:
    """Raise UsageError if the web viewer's port or the proxy's is taken (nothing is served)."""
    for what, port in (("the web viewer's port", addr.web_port), ("the gRPC proxy's port", addr.grpc_port)):
        why = port_in_use(port)
        if why is not None:
            raise UsageError(f"--serve-web: {what} {port} cannot be listened on ({why}); "
                             f"choose another, e.g. --serve-web "
                             f"{_url_host(addr.host) if addr.host_given else ''}:{_free_pair_hint(addr.web_port)}")


def _free_pair_hint(port: int) -> int:
    for p in range(port + 2, min(port + 200, 65534), 2):
        if port_in_use(p) is None and port_in_use(p + 1) is None:
            return p
    return port + 2


class WebServer:
    """The web viewer and the gRPC proxy of this process (start it with :func:`serve`)."""

    def __init__(self, addr: WebAddress):
        import rerun as rr
        self.addr = addr
        # the proxy belongs to a stream of its own that logs nothing and lives as long as the
        # process: the runs' recordings come and go (a table opens one per condition) and
        # rerun shuts a proxy down when the stream that serves it is disconnected
        self._hub = rr.RecordingStream("electrolocation-web", recording_id=uuid.uuid4())
        rr.serve_grpc(grpc_port=addr.grpc_port, recording=self._hub, server_memory_limit=SERVER_MEMORY_LIMIT,
                      cors_allow_origin=[f"http://*:{addr.web_port}"])   # the page, from any host name
        # the ports were free when checked; a program that took one since is said in one line
        # (serve_grpc only logs a failure to listen, from its own thread, so it is looked for)
        try:
            rr.serve_web_viewer(web_port=addr.web_port, open_browser=False)
        except RuntimeError as exc:
            raise UsageError(f"--serve-web: the web viewer's port {addr.web_port}: {exc}") from None
        if not _listening(addr.grpc_port, timeout_s=GRPC_START_TIMEOUT_S):
            raise UsageError(f"--serve-web: the gRPC proxy did not start on port {addr.grpc_port} "
                             f"(rerun's log line above says why)")

    @property
    def url(self) -> str:
        """What a recording of this process streams to."""
        return self.addr.local_grpc_url


def _listening(port: int, *, timeout_s: float) -> bool:
    """Whether this process listens on ``port`` within ``timeout_s`` (psutil, a rerun-sdk
    dependency, lists the process's own sockets; another program's listener does not count)."""
    import psutil
    me = psutil.Process()
    deadline = time.monotonic() + timeout_s
    while True:
        if any(c.status == psutil.CONN_LISTEN and c.laddr and c.laddr.port == port
               for c in me.net_connections(kind="tcp")):
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)


_SERVER: WebServer | None = None


def serve(addr: WebAddress) -> WebServer:
    """Start serving (once per process; a second call with the same address returns the first
    server) and print the page's URL in one line on stderr."""
    global _SERVER
    if _SERVER is not None:
        if _SERVER.addr != addr:
            raise RuntimeError(f"already serving at {_SERVER.addr.page_url}")
        return _SERVER
    check_serve_web(addr)
    _SERVER = WebServer(addr)
    print(f"electrolocate: watch in a browser: {addr.page_url}", file=sys.stderr, flush=True)
    return _SERVER


def serving() -> WebServer | None:
    return _SERVER


def keep_serving(*, wait: bool | None = None) -> None:
    """After the run: keep the page and the proxy up until Ctrl-C (or SIGTERM) when ``wait``
    (default: stdin is a terminal); else return at once. Nothing happens if nothing is served."""
    if _SERVER is None:
        return
    if wait is None:
        wait = sys.stdin is not None and sys.stdin.isatty()
    if not wait:
        return
    print(f"electrolocate: the run is over; still serving {_SERVER.addr.page_url} (Ctrl-C to stop)",
          file=sys.stderr, flush=True)
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
