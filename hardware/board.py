"""The electrosense sensor board: its line protocol (``hardware/PROTOCOL.md``) and a client.

Every reply line is ``BODY*CCCC`` where CCCC is the CRC-16/CCITT-FALSE of BODY
in four upper-case hex digits. :func:`parse_board_line` turns any byte string
into a message or raises :class:`BoardParseError` (a property test feeds it
arbitrary bytes). :class:`BoardClient` retries a command whose reply came back
corrupted, a bounded number of times.
"""

from __future__ import annotations

import binascii
import math
import re
from dataclasses import dataclass

import numpy as np

from electrolocation.hardware.link import LineLink, ProtocolError, ReplyTimeout, RigError, describe

PROTOCOL = "EBP"          # electrosense board protocol
PROTOCOL_VERSION = 1
MAX_READINGS = 10000

BOARD_ERRORS: dict[int, str] = {
    1: "unknown command",
    2: "bad argument",
    3: "gain not available",
    4: "reading count out of range (1..10000)",
    5: "ADC fault",
    6: "command line too long",
    7: "busy",
}


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF): ``crc16(b"123456789") == 0x29B1``."""
    return binascii.crc_hqx(data, 0xFFFF)


def frame_line(body: str) -> bytes:
    """A reply line as the board sends it: ``BODY*CCCC\\r\\n``."""
    b = body.encode("ascii")
    return b + b"*%04X\r\n" % crc16(b)


class BoardParseError(ValueError):
    def __init__(self, problem: str, line: str):
        self.line = line
        super().__init__(f"{problem}: {line!r}")


class ChecksumError(BoardParseError):
    pass


@dataclass(frozen=True)
class Ident:
    protocol: str          # "EBP"
    version: int           # 1
    fields: tuple[tuple[str, str], ...]

    def get(self, key: str, default: str | None = None) -> str | None:
        return dict(self.fields).get(key, default)


@dataclass(frozen=True)
class GainSet:
    gain: float


@dataclass(frozen=True)
class Reading:
    index: int
    value_v: float


@dataclass(frozen=True)
class Summary:
    n: int
    mean_v: float
    var_v: float
    saturated: int     # how many readings were at the rail


@dataclass(frozen=True)
class BoardErrorReply:
    code: int
    text: str

    @property
    def meaning(self) -> str:
        return BOARD_ERRORS.get(self.code, f"unknown board error code {self.code}")


_FLOAT = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d{1,3})?"
_FLOAT_RE = re.compile(_FLOAT + r"\Z")
_INT_RE = re.compile(r"\d{1,9}\Z")
_KV_RE = re.compile(r"([a-z_]+)=([!-~]*)\Z")


def _float(text: str, line: str) -> float:
    if not _FLOAT_RE.match(text):
        raise BoardParseError(f"bad number {text!r}", line)
    v = float(text)
    if not math.isfinite(v):
        raise BoardParseError(f"number out of range {text!r}", line)
    return v


def _int(text: str, line: str) -> int:
    if not _INT_RE.match(text):
        raise BoardParseError(f"bad integer {text!r}", line)
    return int(text)


def _kv(words: list[str], line: str) -> dict[str, str]:
    out = {}
    for w in words:
        m = _KV_RE.match(w)
        if not m:
            raise BoardParseError(f"bad field {w!r}", line)
        out[m.group(1)] = m.group(2)
    return out


def parse_board_line(raw: bytes):
    """One reply line (without its newline) -> Ident | GainSet | Reading | Summary | BoardErrorReply.

    Raises ChecksumError if the CRC does not match, BoardParseError for anything else malformed.
    """
    try:
        line = raw.decode("ascii").rstrip("\r")
    except UnicodeDecodeError:
        raise BoardParseError("non-ASCII bytes", raw.decode("ascii", "backslashreplace")) from None
    body, star, crc = line.rpartition("*")
    if not star or len(crc) != 4 or not all(c in "0123456789ABCDEF" for c in crc):
        raise BoardParseError("no *CCCC checksum at the end of the line", line)
    if not body.isprintable():
        raise BoardParseError("control characters in line", line)
    if crc16(body.encode("ascii")) != int(crc, 16):
        raise ChecksumError(f"checksum mismatch (line says {crc}, body gives {crc16(body.encode('ascii')):04X})",
                            line)
    words = body.split(" ")
    verb = words[0]
    if verb == "ID":
        f = _kv(words[1:], line)
        proto, _, ver = f.get("proto", "").partition("/")
        if not proto or not _INT_RE.match(ver):
            raise BoardParseError("ID line without proto=NAME/VERSION", line)
        return Ident(proto, int(ver), tuple(f.items()))
    if verb == "OK" and len(words) == 3 and words[1] == "GAIN":
        return GainSet(_float(words[2], line))
    if verb == "R" and len(words) == 3:
        return Reading(_int(words[1], line), _float(words[2], line))
    if verb == "MEAS":
        f = _kv(words[1:], line)
        if set(f) != {"n", "mean", "var", "sat"}:
            raise BoardParseError("MEAS line needs exactly n, mean, var and sat", line)
        s = Summary(_int(f["n"], line), _float(f["mean"], line), _float(f["var"], line), _int(f["sat"], line))
        if s.var_v < 0 or s.saturated > s.n:
            raise BoardParseError("MEAS line with negative variance or more saturated readings than n", line)
        return s
    if verb == "ERR" and len(words) >= 2:
        return BoardErrorReply(_int(words[1], line), " ".join(words[2:]))
    raise BoardParseError("not an EBP/1 reply", line)


class BoardError(RigError):
    """The board answered ``ERR code text``."""

    def __init__(self, reply: BoardErrorReply, *, port: str, command: str):
        self.code, self.meaning = reply.code, reply.meaning
        text = f" ({reply.text})" if reply.text else ""
        super().__init__(f"sensor board error {reply.code}: {reply.meaning}{text}", port=port, command=command)


class BoardVersionError(ProtocolError):
    """The board speaks another protocol or another major version."""


@dataclass(frozen=True)
class BoardMeasurement:
    readings_v: np.ndarray
    mean_v: float
    var_v: float
    n: int
    saturated: int


class _Corrupt(Exception):
    def __init__(self, line: bytes, problem: str):
        self.line, self.problem = line, problem


class BoardClient:
    """The sensor board on one serial port.

    Args:
        url: port for ``serial.serial_for_url``.
        timeout_s: wait for each reply line.
        retries: re-sends of a command whose reply was corrupted (checksum or garbage).
    """

    def __init__(self, url: str, *, baud: int = 115200, timeout_s: float = 5.0, retries: int = 3):
        self.url, self.baud, self.timeout_s, self.retries = url, baud, timeout_s, int(retries)
        self.link: LineLink | None = None
        self.ident: Ident | None = None
        self.rail_v: float | None = None
        self.corrupted_replies = 0   # count over the session, for diagnostics

    def connect(self) -> Ident:
        if self.link is None:
            self.link = LineLink(self.url, baud=self.baud, name="sensor board")
        self.link.drain(quiet_s=0.05, max_s=0.5)
        ident = self._transact("ID", lambda msg, got: msg if isinstance(msg, Ident) else None)
        if ident.protocol != PROTOCOL or ident.version != PROTOCOL_VERSION:
            raise BoardVersionError(f"the sensor board speaks {ident.protocol}/{ident.version}; this client "
                                    f"speaks {PROTOCOL}/{PROTOCOL_VERSION}", port=self.url, command="ID")
        self.ident = ident
        rail = ident.get("rail_v")
        self.rail_v = float(rail) if rail and _FLOAT_RE.match(rail) else 10.0
        return ident

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
            self.link = None

    def set_gain(self, gain: float) -> float:
        line = f"GAIN {float(gain)!r}"
        got = self._transact(line, lambda msg, got: msg if isinstance(msg, GainSet) else None)
        return got.gain

    def measure(self, n: int) -> BoardMeasurement:
        """Take n readings; returns them with the board's mean, variance and saturated count."""
        n = int(n)
        if not 1 <= n <= MAX_READINGS:
            raise ValueError(f"measure: n must be in 1..{MAX_READINGS}, got {n}")
        command = f"MEAS {n}"

        def step(msg, got):
            if isinstance(msg, Reading):
                if msg.index != len(got):
                    raise _Corrupt(b"", f"reading index {msg.index} where {len(got)} was expected")
                got.append(msg.value_v)
                return None
            if isinstance(msg, Summary):
                return msg
            raise _Corrupt(b"", f"unexpected {type(msg).__name__} in a measurement")

        summary, values = self._transact(command, step, collect=True)
        r = np.array(values, float)
        if summary.n != n or len(r) != n:
            raise ProtocolError(f"asked for {n} readings, the board sent {len(r)} and says n={summary.n}",
                                port=self.url, command=command)
        if abs(summary.mean_v - r.mean()) > 1e-6 * (1 + abs(summary.mean_v)):
            raise ProtocolError(f"the board's mean {summary.mean_v!r} V does not match its readings' "
                                f"{r.mean()!r} V", port=self.url, command=command)
        return BoardMeasurement(r, summary.mean_v, summary.var_v, summary.n, summary.saturated)

    def _transact(self, command: str, step, *, collect: bool = False):
        """Send ``command``; feed each parsed reply line to ``step(msg, got)`` until it returns a value.

        A corrupted line (bad checksum, garbage, out-of-order readings) makes the client
        drain the port and re-send, at most ``retries`` times.
        """
        if self.link is None:
            raise RigError("the sensor board is not connected (call connect())", port=self.url, command=command)
        last = None
        for _ in range(self.retries + 1):
            got: list = []
            self.link.write_line(command)
            try:
                while True:
                    raw = self.link.read_line(self.timeout_s, command=command)
                    if raw is None:
                        raise ReplyTimeout(f"no reply from the sensor board within {self.timeout_s:g} s",
                                           port=self.url, command=command)
                    try:
                        msg = parse_board_line(raw)
                    except BoardParseError as exc:
                        raise _Corrupt(raw, str(exc)) from None
                    if isinstance(msg, BoardErrorReply):
                        raise BoardError(msg, port=self.url, command=command)
                    out = step(msg, got)
                    if out is not None:
                        return (out, got) if collect else out
            except _Corrupt as exc:
                self.corrupted_replies += 1
                last = exc
                self.link.drain(quiet_s=0.05, max_s=1.0)
        raise ProtocolError(f"{self.retries + 1} corrupted replies in a row from the sensor board "
                            f"(last: {last.problem})", port=self.url, command=command,
                            reply=describe(last.line) if last and last.line else "")
