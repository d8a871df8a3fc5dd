"""Everything the simulated GRBL 1.1h controller knows, in one public :class:`GrblState`.

The firmware keeps its state in a few globals (``sys``, ``gc_state``, ``settings``, the serial ring,
the ``sys_rt_exec_*`` flags); so does the simulator, gathered here. Every other module of the
simulator takes a ``GrblState`` explicitly (``g``): the receive interrupt and the main program
(:mod:`~electrolocation.hardware.grbl_sim`), the real-time check points
(:mod:`~electrolocation.hardware.grbl_realtime`), motion control
(:mod:`~electrolocation.hardware.grbl_control`), the ``$`` and G-code commands
(:mod:`~electrolocation.hardware.grbl_system`) and the stepper
(:mod:`~electrolocation.hardware.grbl_stepper`). ``g.cv`` (a condition on ``g.lock``) guards it:
the receive interrupt, the main program and the stepper thread each take it to read or change it.

This module imports only the simulator's pure pieces (the parser state, the report counters, step
arithmetic), so each of the others can import it without a cycle.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from electrolocation.hardware import grbl_format as fmt
from electrolocation.hardware import grbl_gcode as gc
from electrolocation.hardware.grbl_motion import axis_settings, mm_of

if TYPE_CHECKING:                     # for the annotation only: the stepper is built on a GrblState
    from electrolocation.hardware.grbl_stepper import Stepper

# The default build's compiled-in settings (defaults.h), restored by $RST=$ and $RST=*.
DEFAULT_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0, 20: 1, 21: 0, 22: 1,
    23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0, 30: 1000, 31: 0, 32: 0,
    100: 80.0, 101: 80.0, 102: 400.0, 110: 5000.0, 111: 5000.0, 112: 500.0,
    120: 500.0, 121: 500.0, 122: 10.0, 130: 400.0, 131: 400.0, 132: 50.0,
}
RX_BUFFER_SIZE = 128
JOG_CANCEL_BYTE = 0x85
HOLD_COMPLETE, MOTION_CANCEL, JOG_CANCEL = 1, 2, 4     # sys.suspend bits used here
N_STARTUP_LINE = 2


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


def _zeros3() -> np.ndarray:
    return np.zeros(3)


@dataclass(eq=False)
class GrblState:
    """The simulated controller's state. Field names follow the firmware's where it has one."""

    settings: dict                                  # $n -> value (settings.c)
    quirks: GrblQuirks
    machine_state: str = "Idle"                     # sys.state: Idle, Run, Hold, Jog, Alarm, Check, Home, Sleep
    log: GrblSimLog = field(default_factory=GrblSimLog)
    # "EEPROM": coordinate data 0-5 G54-G59, 6 G28, 7 G30; startup lines; build info
    coords: dict = field(default_factory=lambda: {i: np.zeros(3) for i in range(8)})
    startup_lines: list = field(default_factory=lambda: [""] * N_STARTUP_LINE)
    build_info: str = ""
    parser: gc.ParserState = field(default_factory=gc.ParserState)     # gc_state
    plan_steps: tuple = (0, 0, 0)                   # the planner's position (pl.position), steps
    offset_mm: np.ndarray = field(default_factory=_zeros3)   # where the carriage physically is, less the counters
    counters: fmt.ReportCounters = field(default_factory=fmt.ReportCounters)
    spindle_rpm: float = 0.0                        # sys.spindle_speed
    stale_run: int = 0                              # quirk run_reports_after_dwell: reports still to say Run
    # the receive ring: complete lines waiting for the main program, the line coming in
    lines: deque = field(default_factory=deque)     # (generation, raw line)
    linebuf: bytearray = field(default_factory=bytearray)
    rx_pending: int = 0                             # bytes of the waiting lines
    main_idle: bool = False                         # the main program reads each byte as it arrives
    gen: int = 0                                    # lines received before the last reset are dropped
    # the real-time flags (sys_rt_exec_state, _alarm) and sys.suspend, sys.step_control, sys.soft_limit
    rt_flags: set = field(default_factory=set)      # "status", "hold", "cycle_start", "cycle_stop", ...
    exec_reset: bool = False
    exec_alarm: int = 0
    suspend: int = 0
    step_control_hold: bool = False
    soft_limit: bool = False
    mcu_blocked: bool = False                       # an interrupt's delay (st_go_idle's $1) is running
    mcu_blocked_until: float = 0.0                  # ... or ends then (mc_reset's st_go_idle)
    blocked: bool = False                           # in the critical-alarm lock, waiting for a reset
    faults: list = field(default_factory=list)      # simulator bugs met while running a line (said on the port)
    stopped: bool = False                           # the simulator was stopped: every thread ends
    stop_evt: threading.Event = field(default_factory=threading.Event)
    lock: threading.RLock = field(default_factory=threading.RLock)
    cv: threading.Condition = None                  # on ``lock``; made in __post_init__
    write: Callable[[bytes], None] | None = None    # the serial port's output (PtyDevice)
    wlock: threading.Lock = field(default_factory=threading.Lock)
    stepper: "Stepper | None" = None                # the planner queue and stepper (grbl_stepper)

    def __post_init__(self):
        if self.cv is None:
            self.cv = threading.Condition(self.lock)

    # --- output -------------------------------------------------------------------------------------

    def out(self, text: str) -> None:
        """One line to the host, with the firmware's CR LF."""
        if self.write is not None:
            with self.wlock:
                self.write(text.encode("ascii") + b"\r\n")

    # --- positions ----------------------------------------------------------------------------------

    def spm(self) -> np.ndarray:
        """Steps per mm, $100-$102."""
        return axis_settings(self.settings, 100)

    def phys_mm(self, steps) -> np.ndarray:
        """Where the carriage physically is for these counters (machine mm; they differ after a reset in homing)."""
        return np.asarray(steps, float) / self.spm() + self.offset_mm

    def sync_positions(self) -> None:
        """``gc_sync_position`` and ``plan_sync_position``: parser and planner to the step counters."""
        self.parser.position = np.asarray(mm_of(self.stepper.steps, self.spm()), float)
        self.plan_steps = self.stepper.steps

    def fresh_parser(self) -> gc.ParserState:
        """``gc_init``: a parser state with the G54 offsets reloaded."""
        p = gc.ParserState()
        p.coord_system = np.array(self.coords[0], float)
        return p

    def rx_used(self) -> int:
        """Bytes in the firmware's 128-byte receive ring: the lines not yet taken by the main program, and
        the line coming in unless the main program is idle (then it reads each byte as it arrives)."""
        return self.rx_pending + (0 if self.main_idle else len(self.linebuf))
