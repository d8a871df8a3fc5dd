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

All the controller's state is one public :class:`~electrolocation.hardware.grbl_state.GrblState`
(``GrblSim.gstate``), which the other modules take explicitly; this module holds the receive
interrupt and the main program's loop (``docs/rig.md`` lists which module owns which idea).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from electrolocation.hardware import grbl_format as fmt
from electrolocation.hardware import grbl_realtime as rt
from electrolocation.hardware import grbl_system as system
from electrolocation.hardware.config import MachineFrame
from electrolocation.hardware.grbl_motion import parse_homing_cycles, steps_of
from electrolocation.hardware.grbl_realtime import Abort
from electrolocation.hardware.grbl_state import (DEFAULT_SETTINGS, JOG_CANCEL_BYTE, RX_BUFFER_SIZE, GrblQuirks,
                                                 GrblSimLog, GrblState)
from electrolocation.hardware.grbl_stepper import Stepper

__all__ = ["DEFAULT_SETTINGS", "RX_BUFFER_SIZE", "GrblQuirks", "GrblSim", "GrblSimLog", "GrblState"]


class GrblSim:
    """Device side of a GRBL 1.1h controller.

    Args:
        backend: the world (``move_to``, ``position``, ``limits``; tank frame, m).
        frame: tank <-> machine mapping.
        settings: ``$`` settings overriding DEFAULT_SETTINGS.
        wco_mm: the G54 work offset stored in "EEPROM" (WPos = MPos - WCO).
        homed: start Idle (as if homed); otherwise, with $22=1, in Alarm as after power-up.

    Its state is ``self.gstate`` (a :class:`GrblState`); the attributes below read it.
    """

    def __init__(self, backend, frame: MachineFrame, *, settings: dict | None = None,
                 quirks: GrblQuirks | None = None, wco_mm=(0.0, 0.0, 0.0), homed: bool = False):
        self.backend, self.frame = backend, frame
        g = GrblState(settings={**DEFAULT_SETTINGS, **(settings or {})}, quirks=quirks or GrblQuirks())
        parse_homing_cycles(g.quirks.homing_cycles)          # a bad value is an error now, not at $H
        g.coords[0] = np.array([float(v) for v in wco_mm])
        g.machine_state = "Alarm" if (int(g.settings[22]) and not homed) else "Idle"
        g.parser = g.fresh_parser()
        self.gstate = g
        self._banner_timer = None
        start_mm = np.zeros(3)
        start_mm[:2] = frame.to_machine_mm(backend.position())
        steps = steps_of(start_mm, g.spm())
        # the world is where it is; the counters start on the nearest step (it is not moved there)
        g.stepper = Stepper(g, backend, frame, steps, world_at=tuple(float(v) for v in g.phys_mm(steps)[:2]),
                            on_alarm=lambda code, now: rt.raise_alarm(g, code, now))
        g.sync_positions()
        self._main = threading.Thread(target=self._main_program, name="grbl-sim", daemon=True)
        self._main.start()

    # --- the state, read through the simulator ------------------------------------------------------

    @property
    def state(self) -> str:
        """The machine state (``sys.state``)."""
        return self.gstate.machine_state

    @state.setter
    def state(self, value: str) -> None:
        self.gstate.machine_state = value

    settings = property(lambda self: self.gstate.settings, doc="The $ settings.")
    quirks = property(lambda self: self.gstate.quirks)
    log = property(lambda self: self.gstate.log)
    stepper = property(lambda self: self.gstate.stepper)
    coords = property(lambda self: self.gstate.coords, doc="Stored offsets: 0-5 G54-G59, 6 G28, 7 G30.")
    parser = property(lambda self: self.gstate.parser)
    counters = property(lambda self: self.gstate.counters)
    faults = property(lambda self: self.gstate.faults, doc="Simulator bugs met while running a line.")
    blocked = property(lambda self: self.gstate.blocked, doc="In the critical-alarm lock, waiting for a reset.")
    spindle_rpm = property(lambda self: self.gstate.spindle_rpm)
    startup_lines = property(lambda self: self.gstate.startup_lines)
    build_info = property(lambda self: self.gstate.build_info)

    @property
    def alive(self) -> bool:
        """The main program and the stepper are running (neither died of an exception)."""
        return self._main.is_alive() and self.gstate.stepper.thread.is_alive()

    # --- wiring -------------------------------------------------------------------------------------

    def attach(self, write) -> None:
        """Give the simulator its output (``write(bytes)``); prints the boot banner if the quirk says so."""
        self.gstate.write = write
        if self.quirks.boot_banner:
            self._banner()

    def stop(self) -> None:
        g = self.gstate
        with g.cv:
            g.stopped = True
            g.stop_evt.set()
            g.cv.notify_all()
        if self._banner_timer is not None:
            self._banner_timer.cancel()

    def _banner(self) -> None:
        g = self.gstate
        g.out("")
        g.out(f"Grbl {g.quirks.version} ['$' for help]")
        if g.machine_state == "Alarm":
            g.out(f"[MSG:{fmt.MESSAGES['lock']}]")

    # --- positions ----------------------------------------------------------------------------------

    def mpos_mm(self) -> np.ndarray:
        """(3,) machine position now [mm], from the step counters."""
        with self.gstate.lock:
            return np.asarray(self.stepper.position_mm(time.monotonic()), float)

    @property
    def moving(self) -> bool:
        st = self.stepper
        return st.leg is not None or st.stepping or st.busy_world or not st.world_synced()

    @property
    def hold(self) -> bool:
        return self.state == "Hold"

    def status_report(self) -> str:
        """One status report, as ``report_realtime_status`` makes it now (advances the WCO/Ov counters)."""
        return rt.status_report(self.gstate)

    # --- receive "interrupt" ------------------------------------------------------------------------

    def receive(self, data: bytes) -> None:
        """Bytes from the host, as they arrive."""
        g = self.gstate
        if g.quirks.late_boot_banner_s is not None and not g.log.received:
            self._banner_timer = threading.Timer(g.quirks.late_boot_banner_s, self._banner)
            self._banner_timer.daemon = True
            self._banner_timer.start()
        with g.cv:
            for b in data:
                g.log.received.append(b)
                if b == 0x18:
                    g.log.realtime.append(b"\x18")
                    rt.mc_reset(g, time.monotonic())
                elif b in b"?!~":
                    c = bytes([b])
                    g.log.realtime.append(c)
                    if c == b"?" and g.quirks.drop_status > 0:
                        g.quirks.drop_status -= 1
                        continue
                    g.rt_flags.add({b"?": "status", b"!": "hold", b"~": "cycle_start"}[c])
                elif b >= 0x80:                 # extended real-time commands; only jog cancel is modelled
                    if b == JOG_CANCEL_BYTE and g.machine_state == "Jog":
                        g.log.realtime.append(bytes([b]))
                        g.rt_flags.add("motion_cancel")
                elif g.rx_used() >= RX_BUFFER_SIZE:
                    g.log.dropped += 1          # the firmware's ring buffer is full: the byte is lost
                elif b in (0x0A, 0x0D):
                    raw = bytes(g.linebuf)
                    g.linebuf.clear()
                    g.log.lines.append(raw.decode("ascii", "replace"))
                    g.lines.append((g.gen, raw))
                    g.rx_pending += len(raw) + 1
                else:
                    g.linebuf.append(b)
            g.cv.notify_all()

    # --- main program ------------------------------------------------------------------------------

    def _main_program(self) -> None:
        reinit = False
        while not self.gstate.stopped:
            try:
                if reinit:
                    reinit = False
                    self._reinit()
                self._main_loop()
            except Abort:
                reinit = True

    def _main_loop(self) -> None:
        g = self.gstate
        while not g.stopped:
            raw = self._next_line()
            if raw is None:
                return
            rt.checkpoint(g)                       # at every end of line, before the line runs
            try:
                status = system.run_line(g, raw)
            except Abort:
                g.out("ok")                        # the pending line's own ok, after the reset
                raise
            except Exception as exc:  # noqa: BLE001 - a bug in the simulator must not kill the port silently
                status = system.fault(g, exc)
            if status is not None:
                g.out("ok" if status == 0 else f"error:{status}")

    def _next_line(self):
        """The main loop between lines: it takes each byte as it comes (``main_idle``), starts queued motion
        when nothing more is waiting (auto cycle start) and services the real-time flags."""
        g = self.gstate
        with g.cv:
            g.main_idle = True
        while not g.stopped:
            with g.cv:
                while g.lines and g.lines[0][0] != g.gen:
                    g.lines.popleft()
                if g.lines:
                    g.main_idle = False
                    _, raw = g.lines.popleft()
                    g.rx_pending = max(0, g.rx_pending - len(raw) - 1)
                    return raw
            rt.auto_cycle_start(g)
            rt.checkpoint(g)
            with g.cv:
                if not g.lines and not g.rt_flags and not g.exec_reset and not g.exec_alarm:
                    g.cv.wait(0.02)
        return None

    def _reinit(self) -> None:
        """What ``main`` does after an abort: everything re-initialised but the counters and the Alarm state."""
        g = self.gstate
        with g.cv:
            prior = g.machine_state
            g.gen += 1
            g.lines.clear()
            g.linebuf.clear()
            g.rx_pending = 0
            g.rt_flags.clear()
            g.exec_reset = False
            g.exec_alarm = 0
            g.suspend = 0
            g.step_control_hold = g.soft_limit = g.blocked = False
            g.stepper.kill(time.monotonic())
            g.stepper.flush()
            g.stepper.world_paused = False
            g.parser = g.fresh_parser()
            g.sync_positions()
            g.counters = fmt.ReportCounters()
            g.spindle_rpm = 0.0
            g.stale_run = 0
            g.machine_state = "Alarm" if prior in ("Alarm", "Sleep") else "Idle"
        rt.step_idle_delay(g)                                        # st_reset -> st_go_idle
        self._banner()
        if g.machine_state != "Alarm":
            system.run_startup_lines(g)
