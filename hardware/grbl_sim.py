"""A simulated GRBL 1.1h controller driving any :class:`electrolocation.estimator.backend.Backend`.

It is built like the firmware (``docs/rig.md`` lists what it leaves out): a receive "interrupt"
(:meth:`GrblSim.receive`) that picks the real-time bytes off and sets flags; a main program (one
thread) that reads lines, runs them through the firmware's filter and parser
(:mod:`~electrolocation.hardware.grbl_gcode`) and answers ``ok``/``error:N``, and that services the
flags only at the firmware's check points, so that a ``?`` is answered when the firmware would
answer it (never during homing or a critical alarm, every 50 ms in a dwell, one report for any
number of ``?`` in between); and a stepper (:mod:`~electrolocation.hardware.grbl_stepper`) that
carries the planned blocks out in whole steps. Alarms print ``ALARM:N`` and pause the main program
(``alarm_pause_s``, the firmware's 500 ms); after ALARM:1 or 2 a reset is heard only once
``[MSG:Reset to continue]`` has been printed, and the pending line's ``ok`` comes after it, before
the banner. Homing runs the firmware's four phases per cycle and ends at MPos = -$27.

With ``GrblQuirks.realtime`` motion takes the firmware's time (trapezoids at ``$110``-``$122``,
homing at ``$24``/``$25`` with the ``$26`` debounces, the ``$1`` delay at the end of each motion);
without it motion is instant. The other quirks switch on behaviours a naive client trips over.

The world follows the step counters: each block moves the backend to its end (tank frame through
``frame``); status reports give the counters, as the firmware does, not the world's own position.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from electrolocation.hardware import grbl_format as fmt
from electrolocation.hardware import grbl_gcode as gc
from electrolocation.hardware.config import MachineFrame
from electrolocation.hardware.grbl_motion import axis_settings, mm_of, parse_homing_cycles, steps_of
from electrolocation.hardware.grbl_stepper import PLANNER_BLOCKS, Stepper
from electrolocation.hardware.grbl_control import Abort
from electrolocation.hardware.grbl_system import execute_gcode, system_line

DEFAULT_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0, 20: 1, 21: 0, 22: 1,
    23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0, 30: 1000, 31: 0, 32: 0,
    100: 80.0, 101: 80.0, 102: 400.0, 110: 5000.0, 111: 5000.0, 112: 500.0,
    120: 500.0, 121: 500.0, 122: 10.0, 130: 400.0, 131: 400.0, 132: 50.0,
}
RX_BUFFER_SIZE = 128
JOG_CANCEL_BYTE = 0x85
HOLD_COMPLETE, MOTION_CANCEL, JOG_CANCEL = 1, 2, 4     # sys.suspend bits used here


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
    realtime: bool = False               # motion takes the firmware's time (accelerated, homing phases, $1, $26)
    version: str = "1.1h"
    empty_line_ok: bool = True           # an empty line gets its own ok (real GRBL)
    alarm_pause_s: float = 0.5           # report_alarm_message's delay_ms(500) after every ALARM:N
    homing_cycles: str = "XY"            # HOMING_CYCLE_0, _1, ... (stock 1.1h: "Z,XY"; an XY table: "XY")
    missing_switch: str = ""             # axes without a limit switch: homing fails with ALARM:9


@dataclass
class GrblSimLog:
    received: bytearray = field(default_factory=bytearray)   # every byte that came in
    lines: list = field(default_factory=list)                 # every complete line that came in
    realtime: list = field(default_factory=list)              # real-time bytes in order
    dropped: int = 0                                          # bytes lost to a full receive buffer
    holds: list = field(default_factory=list)                 # (time, MPos) where each feed hold was taken


class GrblSim:
    """Device side of a GRBL 1.1h controller.

    Args:
        backend: the world (``move_to``, ``position``, ``limits``; tank frame, m).
        frame: tank <-> machine mapping.
        settings: ``$`` settings overriding DEFAULT_SETTINGS.
        wco_mm: the G54 work offset stored in "EEPROM" (WPos = MPos - WCO).
        homed: start Idle (as if homed); otherwise, with $22=1, in Alarm as after power-up.
    """

    def __init__(self, backend, frame: MachineFrame, *, settings: dict | None = None,
                 quirks: GrblQuirks | None = None, wco_mm=(0.0, 0.0, 0.0), homed: bool = False):
        self.backend, self.frame = backend, frame
        self.settings = {**DEFAULT_SETTINGS, **(settings or {})}
        self.quirks = quirks or GrblQuirks()
        parse_homing_cycles(self.quirks.homing_cycles)          # a bad value is an error now, not at $H
        self.log = GrblSimLog()
        self._write = None
        self._wlock = threading.Lock()
        self._lock = threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._stopped = False
        self._stop_evt = threading.Event()
        # "EEPROM": coordinate data 0-5 G54-G59, 6 G28, 7 G30; startup lines; build info
        self.coords = {i: np.zeros(3) for i in range(8)}
        self.coords[0] = np.array([float(v) for v in wco_mm])
        self.startup_lines = ["", ""]
        self.build_info = ""
        # RX: complete lines waiting for the main program, the line being received
        self._lines: deque = deque()
        self._linebuf = bytearray()
        self._rx_pending = 0
        self._main_idle = False
        self._gen = 0
        self._rt_flags: set[str] = set()
        self._exec_reset = False
        self._exec_alarm = 0
        self._suspend = 0
        self._step_control_hold = False
        self._soft_limit = False
        self._mcu_blocked = False
        self._mcu_blocked_until = 0.0          # an interrupt's delay (st_go_idle's $1 in mc_reset) ends then
        self.blocked = False                   # in the critical-alarm lock, waiting for a reset
        self.faults: list[Exception] = []      # simulator bugs met while running a line (said on the port too)
        self.state = "Alarm" if (int(self.settings[22]) and not homed) else "Idle"
        self._offset_mm = np.zeros(3)          # where the carriage physically is, less the counters
        self.parser = self._fresh_parser()
        self.counters = fmt.ReportCounters()
        self.spindle_rpm = 0.0
        self._stale_run = 0
        self._banner_timer = None
        start_mm = np.zeros(3)
        start_mm[:2] = frame.to_machine_mm(backend.position())
        steps = steps_of(start_mm, self._spm())
        # the world is where it is; the counters start on the nearest step (it is not moved there)
        self.stepper = Stepper(self, steps, world_at=tuple(float(v) for v in self._phys_mm(steps)[:2]))
        self._sync_positions()
        self._main = threading.Thread(target=self._main_program, name="grbl-sim", daemon=True)
        self._main.start()

    # --- wiring -------------------------------------------------------------------------------------

    def attach(self, write) -> None:
        """Give the simulator its output (``write(bytes)``); prints the boot banner if the quirk says so."""
        self._write = write
        if self.quirks.boot_banner:
            self._banner()

    def stop(self) -> None:
        with self._cv:
            self._stopped = True
            self._stop_evt.set()
            self._cv.notify_all()
        if self._banner_timer is not None:
            self._banner_timer.cancel()

    def _out(self, text: str) -> None:
        if self._write is not None:
            with self._wlock:
                self._write(text.encode("ascii") + b"\r\n")

    def _banner(self) -> None:
        self._out("")
        self._out(f"Grbl {self.quirks.version} ['$' for help]")
        if self.state == "Alarm":
            self._out(f"[MSG:{fmt.MESSAGES['lock']}]")

    # --- positions ----------------------------------------------------------------------------------

    def _spm(self) -> np.ndarray:
        return axis_settings(self.settings, 100)

    def _phys_mm(self, steps) -> np.ndarray:
        """Where the carriage physically is for these counters (machine mm; they differ after a reset in homing)."""
        return np.asarray(steps, float) / self._spm() + self._offset_mm

    def mpos_mm(self) -> np.ndarray:
        """(3,) machine position now [mm], from the step counters."""
        with self._lock:
            return np.asarray(self.stepper.position_mm(time.monotonic()), float)

    @property
    def moving(self) -> bool:
        st = self.stepper
        return st.leg is not None or st.stepping or st.busy_world or not st.world_synced()

    @property
    def hold(self) -> bool:
        return self.state == "Hold"

    def _sync_positions(self) -> None:
        """``gc_sync_position`` and ``plan_sync_position``: parser and planner to the counters."""
        self.parser.position = np.asarray(mm_of(self.stepper.steps, self._spm()), float)
        self._plan_steps = self.stepper.steps

    def _fresh_parser(self) -> gc.ParserState:
        p = gc.ParserState()
        p.coord_system = np.array(self.coords[0], float)
        return p

    # --- receive "interrupt" ------------------------------------------------------------------------

    def receive(self, data: bytes) -> None:
        """Bytes from the host, as they arrive."""
        if self.quirks.late_boot_banner_s is not None and not self.log.received:
            self._banner_timer = threading.Timer(self.quirks.late_boot_banner_s, self._banner)
            self._banner_timer.daemon = True
            self._banner_timer.start()
        with self._cv:
            for b in data:
                self.log.received.append(b)
                if b == 0x18:
                    self.log.realtime.append(b"\x18")
                    self._mc_reset(time.monotonic())
                elif b in b"?!~":
                    c = bytes([b])
                    self.log.realtime.append(c)
                    if c == b"?" and self.quirks.drop_status > 0:
                        self.quirks.drop_status -= 1
                        continue
                    self._rt_flags.add({b"?": "status", b"!": "hold", b"~": "cycle_start"}[c])
                elif b >= 0x80:                 # extended real-time commands; only jog cancel is modelled
                    if b == JOG_CANCEL_BYTE and self.state == "Jog":
                        self.log.realtime.append(bytes([b]))
                        self._rt_flags.add("motion_cancel")
                elif self._rx_used() >= RX_BUFFER_SIZE:
                    self.log.dropped += 1       # the firmware's ring buffer is full: the byte is lost
                elif b in (0x0A, 0x0D):
                    raw = bytes(self._linebuf)
                    self._linebuf.clear()
                    self.log.lines.append(raw.decode("ascii", "replace"))
                    self._lines.append((self._gen, raw))
                    self._rx_pending += len(raw) + 1
                else:
                    self._linebuf.append(b)
            self._cv.notify_all()

    def _rx_used(self) -> int:
        """Bytes in the firmware's 128-byte receive ring: the lines not yet taken by the main program, and
        the line coming in unless the main program is idle (then it reads each byte as it arrives)."""
        return self._rx_pending + (0 if self._main_idle else len(self._linebuf))

    def _mc_reset(self, now: float) -> None:
        """``mc_reset``: only the first reset counts; motion is killed at once (ALARM:3, or 6 in homing)."""
        if self._exec_reset:
            return
        self._exec_reset = True
        st = self.stepper
        if self.state in ("Run", "Home", "Jog") or self._step_control_hold or st.leg is not None:
            if self.state == "Home":
                if not self._exec_alarm:
                    self._exec_alarm = 6
            else:
                self._exec_alarm = 3
                # st_go_idle, called from mc_reset inside the serial interrupt: with an alarm set it
                # waits the $1 step-idle delay (even $1 = 255: the alarm forces it), not in homing.
                # Nothing else runs meanwhile, so ALARM:3 comes $1 ms after the reset (25.8 ms measured
                # on the firmware with $1 = 25). Realtime only, as every other motion delay.
                if self.quirks.realtime:
                    self._mcu_blocked_until = now + int(self.settings[1]) / 1000.0
            st.kill(now)
        self._cv.notify_all()

    def _raise_alarm(self, code: int, *, now: float) -> None:
        """A limit (or an injected fault) from the stepper: reset, then the alarm's own code (the last writer wins)."""
        self._mc_reset(now)
        self.stepper.kill(now)
        self._exec_alarm = code
        self._cv.notify_all()

    # --- main program ------------------------------------------------------------------------------

    def _main_program(self) -> None:
        reinit = False
        while not self._stopped:
            try:
                if reinit:
                    reinit = False
                    self._reinit()
                self._main_loop()
            except Abort:
                reinit = True

    def _main_loop(self) -> None:
        while not self._stopped:
            raw = self._next_line()
            if raw is None:
                return
            self._checkpoint()                     # at every end of line, before the line runs
            try:
                status = self._run_line(raw)
            except Abort:
                self._out("ok")                    # the pending line's own ok, after the reset
                raise
            except Exception as exc:  # noqa: BLE001 - a bug in the simulator must not kill the port silently
                self.faults.append(exc)
                self._out(f"[MSG:simulator fault: {type(exc).__name__}: {str(exc)[:60]}]")
                status = 20
            if status is not None:
                self._out("ok" if status == 0 else f"error:{status}")

    def _next_line(self):
        """The main loop between lines: it takes each byte as it comes (``_main_idle``), starts queued motion
        when nothing more is waiting (auto cycle start) and services the real-time flags."""
        with self._cv:
            self._main_idle = True
        while not self._stopped:
            with self._cv:
                while self._lines and self._lines[0][0] != self._gen:
                    self._lines.popleft()
                if self._lines:
                    self._main_idle = False
                    _, raw = self._lines.popleft()
                    self._rx_pending = max(0, self._rx_pending - len(raw) - 1)
                    return raw
            self._auto_cycle_start()
            self._checkpoint()
            with self._cv:
                if not self._lines and not self._rt_flags and not self._exec_reset and not self._exec_alarm:
                    self._cv.wait(0.02)
        return None

    def _auto_cycle_start(self) -> None:
        with self._cv:
            q = self.stepper.queue
            if q and time.monotonic() - q[0][1] >= self.quirks.idle_before_motion_s:
                self._rt_flags.add("cycle_start")

    def _checkpoint(self) -> None:
        """``protocol_execute_realtime``."""
        self._rt_system()
        if self._suspend:
            self._rt_suspend()

    def _rt_system(self) -> None:
        """``protocol_exec_rt_system``: alarms, reset, status report, hold, cycle start and stop."""
        while True:
            with self._cv:           # the alarm and the reset read together: an alarm raised with its reset
                # must not slip between the two; and nothing runs while an interrupt waits ($1 delays)
                while (self._mcu_blocked or time.monotonic() < self._mcu_blocked_until) and not self._stopped:
                    self._cv.wait(0.005)
                alarm = self._exec_alarm
                if alarm:
                    self.state = "Alarm"
                else:
                    if self._exec_reset or self._stopped:
                        raise Abort
                    flags = set(self._rt_flags)
                    self._rt_flags.clear()
                    break
            self._out(f"ALARM:{alarm}")
            self._stop_evt.wait(self.quirks.alarm_pause_s)       # nothing else runs; a reset now is lost
            if alarm in (1, 2):
                self._out(f"[MSG:{fmt.MESSAGES['reset']}]")
                with self._cv:
                    self._exec_reset = False                      # "Disable any existing reset"
                    self.blocked = True
                    while not self._exec_reset and not self._stopped:
                        self._cv.wait(0.05)
                    self.blocked = False
            with self._cv:
                self._exec_alarm = 0
        if "status" in flags:
            self._out(self.status_report())
        with self._cv:
            self._rt_state_machine(flags)

    def _rt_state_machine(self, flags: set) -> None:
        now = time.monotonic()
        st = self.stepper
        if flags & {"motion_cancel", "hold", "sleep"}:
            if self.state not in ("Alarm", "Check"):
                if self.state in ("Run", "Jog") and not self._suspend & (MOTION_CANCEL | JOG_CANCEL):
                    st.hold(now)
                    self._step_control_hold = True
                    if self.state == "Jog" and "sleep" not in flags:
                        self._suspend |= JOG_CANCEL
                if self.state == "Idle":
                    self._suspend = HOLD_COMPLETE
                if "motion_cancel" in flags and self.state != "Jog":
                    self._suspend |= MOTION_CANCEL
                if "hold" in flags and self.state not in ("Jog", "Sleep"):
                    self.state = "Hold"
            if "sleep" in flags:
                if self.state == "Alarm":
                    self._suspend |= HOLD_COMPLETE
                self.state = "Sleep"
        if "cycle_start" in flags and not flags & {"motion_cancel", "hold"}:
            if self.state == "Idle" or (self.state == "Hold" and self._suspend & HOLD_COMPLETE):
                self._step_control_hold = False
                if st.queue and not self._suspend & MOTION_CANCEL:
                    self._suspend, self.state = 0, "Run"
                    st.start()
                else:
                    self._suspend, self.state = 0, "Idle"
        if "cycle_stop" in flags:
            if self.state in ("Hold", "Sleep") and not self._soft_limit and not self._suspend & JOG_CANCEL:
                if self._step_control_hold:
                    self._suspend |= HOLD_COMPLETE
                self._step_control_hold = False
            else:
                if self._suspend & JOG_CANCEL:
                    self._step_control_hold = False
                    st.flush()
                    self._sync_positions()
                self._suspend, self.state = 0, "Idle"

    def _rt_suspend(self) -> None:
        """``protocol_exec_rt_suspend``: held (Hold:0, a jog being cancelled, sleep) until resumed or reset."""
        slept = False
        while self._suspend and not self._stopped:
            if self.state == "Sleep" and not slept:
                self._out(f"[MSG:{fmt.MESSAGES['sleep']}]")
                slept = True
            self._rt_system()
            with self._cv:
                if self._suspend and not self._rt_flags and not self._exec_reset:
                    self._cv.wait(0.02)

    def _reinit(self) -> None:
        """What ``main`` does after an abort: everything re-initialised but the counters and the Alarm state."""
        with self._cv:
            prior = self.state
            self._gen += 1
            self._lines.clear()
            self._linebuf.clear()
            self._rx_pending = 0
            self._rt_flags.clear()
            self._exec_reset = False
            self._exec_alarm = 0
            self._suspend = 0
            self._step_control_hold = self._soft_limit = self.blocked = False
            self.stepper.kill(time.monotonic())
            self.stepper.flush()
            self.stepper.world_paused = False
            self.parser = self._fresh_parser()
            self._sync_positions()
            self.counters = fmt.ReportCounters()
            self.spindle_rpm = 0.0
            self._stale_run = 0
            self.state = "Alarm" if prior in ("Alarm", "Sleep") else "Idle"
        self._step_idle_delay()                                      # st_reset -> st_go_idle
        self._banner()
        if self.state != "Alarm":
            self._run_startup_lines()

    # --- lines ---------------------------------------------------------------------------------------

    def _run_line(self, raw: bytes):
        line, overflow = gc.preprocess(raw)
        if overflow:
            return 11
        if line == "":
            return 0 if self.quirks.empty_line_ok else None
        if line[0] == "$":
            return self._system_line(line)
        if self.state in ("Alarm", "Jog"):
            return 9
        return self._gcode_line(line)

    def _system_line(self, line: str) -> int:
        return system_line(self, line)

    def _gcode_line(self, line: str) -> int:
        return execute_gcode(self, line)

    def _run_startup_lines(self) -> None:
        """``system_execute_startup``: each stored ``$N`` line, reported as ``>line:ok``."""
        for text in self.startup_lines:
            if text:
                try:
                    status = self._gcode_line(text)
                except Abort:
                    raise
                except Exception as exc:  # noqa: BLE001 - as in _main_loop
                    self.faults.append(exc)
                    self._out(f"[MSG:simulator fault: {type(exc).__name__}: {str(exc)[:60]}]")
                    status = 20
                self._out(f">{text}:" + ("ok" if status == 0 else f"error:{status}"))

    def _mc_reset_now(self) -> None:
        self._mc_reset(time.monotonic())

    def _step_idle_delay(self) -> None:
        """``st_go_idle``'s ``$1`` ms (realtime only; ``$1=255`` keeps the motors on without a delay)."""
        if self.quirks.realtime and int(self.settings[1]) != 255:
            self._stop_evt.wait(int(self.settings[1]) / 1000.0)

    # --- reports ---------------------------------------------------------------------------------------

    def _state_word(self) -> str:
        if self.state == "Hold":
            if self._suspend & JOG_CANCEL:
                return "Jog"
            return "Hold:0" if self._suspend & HOLD_COMPLETE else "Hold:1"
        if self.state == "Idle" and self._stale_run > 0:
            self._stale_run -= 1
            return "Run"
        return self.state

    def status_report(self) -> str:
        """One status report, as ``report_realtime_status`` makes it now (advances the WCO/Ov counters)."""
        with self._lock:
            now = time.monotonic()
            st = self.stepper
            p = self.parser
            accessories = {1: "S", 2: "C"}.get(p.modal.spindle, "") + ("F" if p.modal.coolant else "")
            return fmt.status_report(
                state=self._state_word(), mpos_mm=st.position_mm(now), wco_mm=p.wco(), settings=self.settings,
                counters=self.counters, feed_mm_per_min=st.speed_now(now) * 60.0, spindle_rpm=self.spindle_rpm,
                planner_free=PLANNER_BLOCKS - len(st.queue), rx_free=RX_BUFFER_SIZE - self._rx_used(),
                accessories=accessories)

    # --- motion, as the main program waits for it ----------------------------------------------------

    def _wait(self, timeout_s: float) -> None:
        with self._cv:
            if not self._rt_flags and not self._exec_reset and not self._exec_alarm:
                self._cv.wait(timeout_s)
