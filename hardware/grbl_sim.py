"""A simulated GRBL 1.1 controller driving any :class:`electrolocation.estimator.backend.Backend`.

It speaks the subset the client uses (``$$``, ``$H``, ``$X``, ``G21``, ``G90``,
``G53``, ``G0``/``G1`` with X, Y, F, ``G4 P``, the real-time bytes ``?``, ``!``,
``~`` and 0x18) and reproduces, switchable per test (:class:`GrblQuirks`), the
behaviours of real firmware a naive client trips over:

* no boot banner (it was printed before the port was opened);
* a status report right after a move's ``ok`` still reads Idle, motion starting
  ``idle_before_motion_s`` later;
* ``?`` left unanswered on demand;
* soft limits (``$20=1``, travel ``$130``/``$131``): a target outside gives
  ``ALARM:2`` and then nothing, not even ``?``, is answered until a soft reset,
  after which the controller stays in Alarm until ``$X`` or ``$H``;
* an empty line (as from ``\\r\\n``) answered with its own ``ok``.

Motion really runs in the backend: each move calls ``backend.move_to`` with
the target mapped to the tank frame, and status reports give the backend's
position mapped back to machine coordinates, to 3 decimals as GRBL prints them.
The virtual homing cycle leaves the carriage where it is (the backend's
workspace does not reach the home corner) and only re-establishes coordinates.
"""

from __future__ import annotations

import queue
import re
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from electrolocation.hardware.config import MachineFrame
from electrolocation.hardware.grbl_protocol import FEED_HOLD, CYCLE_START, SOFT_RESET, STATUS_QUERY, travel_time_s

DEFAULT_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0, 20: 1, 21: 0, 22: 1,
    23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0, 30: 1000, 31: 0, 32: 0,
    100: 80.0, 101: 80.0, 102: 400.0, 110: 5000.0, 111: 5000.0, 112: 500.0,
    120: 500.0, 121: 500.0, 122: 10.0, 130: 400.0, 131: 400.0, 132: 50.0,
}


@dataclass
class GrblQuirks:
    """Behaviours of real firmware, each switchable (mutable: a test may flip one mid-run)."""

    boot_banner: bool = False            # False: the banner was printed before anyone listened
    late_boot_banner_s: float | None = None  # a boot banner this long after the host's first byte
    idle_before_motion_s: float = 0.0    # after a move's ok, motion starts this much later (reads Idle)
    min_move_s: float = 0.0              # a move lasts at least this long (Run visible in reports)
    drop_status: int = 0                 # the next N '?' go unanswered
    error_on_move: int | None = None     # answer the next G0/G1 with error:N
    alarm_mid_move: int | None = None    # raise ALARM:N in the middle of the next move
    run_reports_after_dwell: int = 0     # the next N reports after a dwell's ok still say Run (made before it)
    realtime: bool = False               # a move lasts its length at the feed, capped at $110/$111 (no accel.)
    version: str = "1.1h"
    empty_line_ok: bool = True           # an empty line gets its own ok (real GRBL)


@dataclass
class GrblSimLog:
    received: bytearray = field(default_factory=bytearray)   # every byte that came in
    lines: list = field(default_factory=list)                 # every complete line that came in
    realtime: list = field(default_factory=list)              # real-time bytes in order


_WORD_RE = re.compile(r"([A-Z])([-+]?\d*\.?\d+)")


class GrblSim:
    """Device side of a GRBL 1.1 controller.

    Args:
        backend: moves and reports the carriage (tank frame, m).
        frame: tank <-> machine mapping.
        settings: ``$`` settings overriding DEFAULT_SETTINGS.
        wco_mm: work coordinate offset (WPos = MPos - WCO), shown in WPos reports.
    """

    def __init__(self, backend, frame: MachineFrame, *, settings: dict | None = None,
                 quirks: GrblQuirks | None = None, wco_mm=(0.0, 0.0, 0.0), homed: bool = False):
        self.backend, self.frame = backend, frame
        self.settings = {**DEFAULT_SETTINGS, **(settings or {})}
        self.quirks = quirks or GrblQuirks()
        self.wco_mm = tuple(float(v) for v in wco_mm)
        self.log = GrblSimLog()
        self._write = None
        self._wlock = threading.Lock()
        self._lock = threading.RLock()
        self._lines: queue.Queue = queue.Queue()
        self._linebuf = bytearray()
        self._gen = 0                  # bumped by every reset; stale work is dropped
        self.state = "Alarm" if (self.settings[22] and not homed) else "Idle"
        self.hold = False
        self.blocked = False           # after a critical alarm: only 0x18 is heard
        self.moving = False
        self._stale_run = 0                  # reports still to say Run (quirk run_reports_after_dwell)
        self._motion_done = threading.Condition(self._lock)
        self._paused = False           # a move stopped by a feed hold, waiting for a cycle start
        self._stopping = False         # a move ended by a reset, its thread not yet done
        self._held_at = 0.0            # since when
        self._move_from = self._move_to = None
        self._move_t0 = self._move_dur = 0.0
        self.feed = 0.0
        self._modal_feed = None
        self._reports = 0
        self._stop = threading.Event()
        self._exec = threading.Thread(target=self._executor, name="grbl-sim", daemon=True)
        self._exec.start()

    # --- wiring ----------------------------------------------------------------

    def attach(self, write) -> None:
        """Give the simulator its output (``write(bytes)``); prints the boot banner if the quirk says so."""
        self._write = write
        if self.quirks.boot_banner:
            self._banner()

    def stop(self) -> None:
        self._stop.set()
        self._lines.put(None)

    def _out(self, text: str) -> None:
        if self._write is not None:
            with self._wlock:
                self._write(text.encode("ascii") + b"\r\n")

    def _banner(self) -> None:
        self._out("")
        self._out(f"Grbl {self.quirks.version} ['$' for help]")
        if self.state == "Alarm":
            self._out("[MSG:'$H'|'$X' to unlock]")

    def mpos_mm(self) -> np.ndarray:
        """(3,) machine position now [mm] (linear interpolation while a move runs)."""
        with self._lock:
            if self.moving and self._move_from is not None:
                now = self._held_at if self._paused else time.monotonic()
                f = min(1.0, (now - self._move_t0) / max(self._move_dur, 1e-9))
                xy = self._move_from + f * (self._move_to - self._move_from)
            else:
                xy = self.frame.to_machine_mm(self.backend.position())
            return np.array([xy[0], xy[1], 0.0])

    # --- input -----------------------------------------------------------------

    def receive(self, data: bytes) -> None:
        """Bytes from the host, as they arrive."""
        if self.quirks.late_boot_banner_s is not None and not self.log.received:
            threading.Timer(self.quirks.late_boot_banner_s, self._banner).start()
        for b in data:
            c = bytes([b])
            self.log.received += c
            if c == SOFT_RESET:
                self.log.realtime.append(c)
                self._reset()
            elif self.blocked:
                continue
            elif c in (STATUS_QUERY, FEED_HOLD, CYCLE_START):
                self.log.realtime.append(c)
                self._realtime(c)
            elif c in (b"\n", b"\r"):
                line = self._linebuf.decode("ascii", "replace")
                self._linebuf.clear()
                self.log.lines.append(line)
                self._lines.put((self._gen, line))
            else:
                self._linebuf += c

    def _realtime(self, c: bytes) -> None:
        if c == STATUS_QUERY:
            if self.quirks.drop_status > 0:
                self.quirks.drop_status -= 1
                return
            with self._lock:      # written before any later change of state (a move's end, a dwell's ok)
                self._out(self.status_report())
        elif c == FEED_HOLD:
            with self._lock:                     # (ignored in Alarm, as by GRBL, and by a reset move)
                if (self.moving or self.state == "Run") and self.state != "Alarm" and not self._stopping:
                    self.hold = True
                    self.state = "Hold"
        elif c == CYCLE_START:
            with self._lock:
                if self.hold:
                    self.hold = False
                    self.state = "Run" if self.moving else "Idle"
                    self._motion_done.notify_all()

    def status_report(self) -> str:
        with self._lock:
            state = self.state
            if self._stale_run > 0 and state == "Idle":
                self._stale_run -= 1
                state = "Run"
            if state == "Hold":
                state = "Hold:1" if self.moving and not self._paused else "Hold:0"
            m = self.mpos_mm()
            self._reports += 1
            if int(self.settings[10]) & 1:
                pos = "MPos:" + ",".join(f"{v:.3f}" for v in m)
                wco = ""
            else:
                pos = "WPos:" + ",".join(f"{v - o:.3f}" for v, o in zip(m, self.wco_mm))
                wco = ("|WCO:" + ",".join(f"{v:.3f}" for v in self.wco_mm)) if self._reports % 10 == 1 else ""
            feed = self.feed if self.moving and not self._stopping else 0
            return f"<{state}|{pos}|Bf:15,128|FS:{feed:.0f},0{wco}>"

    def _reset(self) -> None:
        with self._lock:
            self._gen += 1
            self._linebuf.clear()
            while True:
                try:
                    self._lines.get_nowait()
                except queue.Empty:
                    break
            alarm3 = self.moving and not self.hold and not self._stopping
            if self.moving:
                self._stopping = True        # the move thread is stopping it (see _wait_out_move)
            self.blocked = False
            self.hold = False
            self._modal_feed = None
            if alarm3:
                self.state = "Alarm"
            elif self.state not in ("Alarm",):
                self.state = "Idle"
            self._motion_done.notify_all()
        if alarm3:
            self._out("ALARM:3")
        self._banner()

    # --- execution -------------------------------------------------------------------

    def _executor(self) -> None:
        while not self._stop.is_set():
            item = self._lines.get()
            if item is None:
                return
            gen, line = item
            if gen != self._gen:
                continue
            try:
                reply = self._execute(line.strip().upper().replace(" ", ""), gen)
            except Exception as exc:  # a bug in the simulator must not kill the port silently
                reply = "error:20"
                self._out(f"[MSG:simulator fault: {exc}]")
            if reply is not None and gen == self._gen and not self.blocked:
                self._out(reply)

    def _execute(self, line: str, gen: int) -> str | None:
        if line == "":
            return "ok" if self.quirks.empty_line_ok else None
        if line.startswith("$"):
            return self._dollar(line)
        if self.state == "Alarm":
            return "error:9"
        return self._gcode(line, gen)

    def _dollar(self, line: str) -> str:
        if line == "$$":
            for k in sorted(self.settings):
                v = self.settings[k]
                self._out(f"${k}={int(v)}" if float(v).is_integer() and k < 100 else f"${k}={v:.3f}")
            return "ok"
        if line == "$X":
            with self._lock:
                if self.state == "Alarm":
                    self.state = "Idle"
                    self._out("[MSG:Caution: Unlocked]")
            return "ok"
        if line == "$H":
            if not int(self.settings[22]):
                return "error:5"
            self._wait_idle()
            with self._lock:
                self.state = "Idle"
            return "ok"
        if line in ("$RST=$", "$RST=*"):    # settings back to the firmware's defaults
            self.settings = dict(DEFAULT_SETTINGS)
            return "ok"
        m = re.fullmatch(r"\$(\d+)=(-?\d*\.?\d+)", line)
        if m:
            self.settings[int(m.group(1))] = float(m.group(2))
            return "ok"
        return "error:3"

    def _wait_idle(self) -> None:
        with self._lock:
            while (self.moving or self.hold) and not self._stop.is_set():
                self._motion_done.wait(0.05)

    def _gcode(self, line: str, gen: int) -> str | None:
        words = _WORD_RE.findall(line)
        if "".join(a + b for a, b in words) != line:
            return "error:1"
        g = [float(v) for k, v in words if k == "G"]
        vals = {k: float(v) for k, v in words if k != "G"}
        for code in g:
            if code not in (0, 1, 4, 21, 53, 90):
                return "error:20"
        if 4 in g:
            self._wait_idle()      # GRBL's dwell synchronises with the planner: ok only after motion
            time.sleep(vals.get("P", 0.0))
            with self._lock:
                self._stale_run = self.quirks.run_reports_after_dwell
            return "ok"
        if "F" in vals:
            if vals["F"] <= 0:
                return "error:4"
            self._modal_feed = vals["F"]
        if "X" not in vals and "Y" not in vals:
            return "ok"
        if not (0 in g or 1 in g):
            return "error:31"
        if 1 in g and self._modal_feed is None:
            return "error:22"
        if self.quirks.error_on_move is not None:
            code, self.quirks.error_on_move = self.quirks.error_on_move, None
            return f"error:{code}"
        self._wait_idle()
        if gen != self._gen:
            return None
        cur = self.mpos_mm()
        offset = np.zeros(2) if 53 in g else np.asarray(self.wco_mm[:2])
        target = np.array([vals.get("X", cur[0] - offset[0]), vals.get("Y", cur[1] - offset[1])]) + offset
        if int(self.settings[20]) and not (-self.settings[130] <= target[0] <= 0
                                           and -self.settings[131] <= target[1] <= 0):
            self._critical_alarm(2)
            return None
        feed = self._modal_feed if 1 in g else self.settings[110]
        self._start_move(cur[:2], target, feed, gen)
        return "ok"

    def _critical_alarm(self, code: int) -> None:
        with self._lock:
            self.state = "Alarm"
            self.moving = False
        self._out(f"ALARM:{code}")
        self._out("[MSG:Reset to continue]")
        with self._lock:
            self.blocked = True

    def _start_move(self, start_mm, target_mm, feed_mm_per_min: float, gen: int) -> None:
        with self._lock:
            self.moving = True
            self.feed = feed_mm_per_min
        threading.Thread(target=self._run_move, args=(np.array(start_mm, float), np.array(target_mm, float),
                                                      feed_mm_per_min, gen), daemon=True).start()

    def _travel_s(self, start_mm, target_mm, feed_mm_per_min: float) -> float:
        """How long the move takes at ``feed_mm_per_min``, capped at $110 / $111."""
        return travel_time_s(start_mm, target_mm, feed_mm_per_min, self.settings[110], self.settings[111])

    def _wait_out_move(self, gen: int) -> None:
        """Until the move's duration is over, in short slices: a reset ends it at once, the
        carriage where it had got to, and a feed hold stops it where it is (the reported
        position stands still, ``Hold:0``) until a cycle start resumes it."""
        with self._lock:
            while gen == self._gen:
                if self.hold:
                    if not self._paused:
                        self._paused, self._held_at = True, time.monotonic()
                    self._motion_done.wait(0.01)
                    continue
                if self._paused:                 # resumed: the time held does not count
                    self._move_t0 += time.monotonic() - self._held_at
                    self._paused = False
                left = self._move_t0 + self._move_dur - time.monotonic()
                if left <= 0:
                    break
                self._motion_done.wait(min(left, 0.01))
            stopped = None
            if gen != self._gen:                 # reset mid-move: the carriage stops where it is
                stopped = self.mpos_mm()[:2]     # (at the hold's point if it was held)
                self._move_from = self._move_to = stopped
            self._paused = False
        if stopped is not None:                  # the world goes there too (it went to the target)
            try:
                self.backend.move_to(self.frame.to_tank_m(stopped))
            except Exception as exc:  # noqa: BLE001 - said, as a failed move is
                self._out(f"[MSG:backend fault: {str(exc)[:80]}]")

    def _run_move(self, start_mm, target_mm, feed, gen) -> None:
        q = self.quirks
        if q.idle_before_motion_s > 0:
            time.sleep(q.idle_before_motion_s)   # state still Idle: the planner has not started
        with self._lock:
            if gen != self._gen:
                self.moving = self._stopping = False
                self._motion_done.notify_all()
                return
            if not self.hold:
                self.state = "Run"
            self._move_from, self._move_to = start_mm, target_mm
            self._move_t0 = time.monotonic()
            self._move_dur = max(q.min_move_s, self._travel_s(start_mm, target_mm, feed) if q.realtime else 0.0,
                                 1e-3)
        alarm = None
        if q.alarm_mid_move is not None:
            alarm, q.alarm_mid_move = q.alarm_mid_move, None
            time.sleep(self._move_dur / 2)
        else:
            try:
                self.backend.move_to(self.frame.to_tank_m(target_mm))
            except ValueError:   # the backend's own travel refused it: as a hard limit switch would
                alarm = 1
            except Exception as exc:   # the world failed (a twin that did not settle): stop as at a limit
                self._out(f"[MSG:backend fault: {str(exc)[:80]}]")
                alarm = 1
        if alarm is None:
            self._wait_out_move(gen)
        else:
            self._critical_alarm(alarm)
        with self._lock:
            self.moving = self._stopping = False
            self._move_from = None
            if self.state == "Run":
                self.state = "Idle"
            self._motion_done.notify_all()
