"""A simulated electrosense sensor board (protocol EBP/1, ``hardware/PROTOCOL.md``).

Readings come from any :class:`electrolocation.estimator.backend.Backend`'s ``measure(n)``:
the twin's field solver and electronics chain, wherever the simulated gantry
has put the carriage. Faults for the tests (:class:`BoardQuirks`): corrupted
reply lines, a wrong protocol version, an error reply.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from electrolocation.hardware.board import MAX_READINGS, PROTOCOL, PROTOCOL_VERSION, frame_line

RAIL_V = 10.0  # the amplifier output saturates at +/-10 V (paper III-B)


@dataclass
class BoardQuirks:
    corrupt_next: int = 0            # flip one character in each of the next N reply lines
    corrupt_line: int = 0            # which line of a reply to corrupt (0 = first)
    version: str = f"{PROTOCOL}/{PROTOCOL_VERSION}"
    error_next: int | None = None    # answer the next command with ERR code
    silent: bool = False             # answer nothing


@dataclass
class BoardSimLog:
    lines: list = field(default_factory=list)


class BoardSim:
    """Device side of the sensor board.

    Args:
        backend: gives ``measure(n)`` where the carriage is.
        gain: the amplifier gain the board has (the only one a ``GAIN`` command may ask for).
    """

    def __init__(self, backend, *, gain: float, name: str = "electrosense-virtual",
                 quirks: BoardQuirks | None = None, rail_v: float = RAIL_V, realtime: bool = False):
        self.backend, self.gain, self.name, self.rail_v = backend, float(gain), name, float(rail_v)
        self.realtime = bool(realtime)       # a measurement takes as long as the backend says it does
        self.quirks = quirks or BoardQuirks()
        self.log = BoardSimLog()
        self._write = None
        self._buf = bytearray()
        self._lock = threading.Lock()

    def attach(self, write) -> None:
        self._write = write

    def stop(self) -> None:
        pass

    def receive(self, data: bytes) -> None:
        for b in data:
            if b in (0x0A, 0x0D):
                if self._buf:
                    line = self._buf.decode("ascii", "replace")
                    self._buf.clear()
                    self.log.lines.append(line)
                    with self._lock:
                        self._handle(line)
            elif len(self._buf) < 256:
                self._buf.append(b)
            else:
                self._buf.clear()
                self._reply(["ERR 6 line too long"])

    def _reply(self, bodies: list[str]) -> None:
        q = self.quirks
        if q.silent or self._write is None:
            return
        out = []
        for i, body in enumerate(bodies):
            line = bytearray(frame_line(body))
            if q.corrupt_next > 0 and i == min(q.corrupt_line, len(bodies) - 1):
                q.corrupt_next -= 1
                k = len(line) // 2
                line[k] = ord("#") if line[k] != ord("#") else ord("%")   # one character changed in transit
            out.append(bytes(line))
        self._write(b"".join(out))

    def _handle(self, line: str) -> None:
        q = self.quirks
        if q.error_next is not None:
            code, q.error_next = q.error_next, None
            self._reply([f"ERR {code} injected fault"])
            return
        words = line.strip().split()
        if not words:
            return
        verb, args = words[0], words[1:]
        if verb == "ID" and not args:
            self._reply([f"ID proto={q.version} board={self.name} fw=1.0 rail_v={self.rail_v!r} gain={self.gain!r}"])
        elif verb == "GAIN" and len(args) == 1:
            try:
                g = float(args[0])
            except ValueError:
                self._reply([f"ERR 2 bad gain {args[0][:20]}"])
                return
            if g != self.gain and not (hasattr(self.backend, "set_gain") and np.isfinite(g) and g > 0):
                self._reply([f"ERR 3 the virtual board has gain {self.gain!r} only"])
            else:
                if g != self.gain:       # a backend that can switch its amplifier (gain switching)
                    settle = self.backend.set_gain(g)
                    self.gain = g
                    if self.realtime:
                        time.sleep(max(0.0, float(settle)))
                self._reply([f"OK GAIN {self.gain!r}"])
        elif verb == "MEAS" and len(args) == 1:
            if not args[0].isdigit():
                self._reply([f"ERR 2 bad count {args[0][:20]}"])
                return
            n = int(args[0])
            if not 1 <= n <= MAX_READINGS:
                self._reply(["ERR 4 n out of range"])
                return
            t0 = time.monotonic()
            m = self.backend.measure(n)
            if self.realtime and np.isfinite(m.duration_s):
                time.sleep(max(0.0, float(m.duration_s) - (time.monotonic() - t0)))
            r = np.asarray(m.readings_v, float)
            sat = int(np.sum(np.abs(r) >= self.rail_v - 1e-9))
            var = float(r.var(ddof=1)) if n > 1 else 0.0
            bodies = [f"R {i} {float(v)!r}" for i, v in enumerate(r)]
            bodies.append(f"MEAS n={n} mean={float(r.mean())!r} var={var!r} sat={sat}")
            self._reply(bodies)
        else:
            self._reply([f"ERR 1 unknown command {verb[:20]}"])
