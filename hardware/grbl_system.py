"""The simulated controller's commands: ``$`` lines (``system.c``, ``settings.c``) and the execution of a
checked G-code block (step 4 of ``gcode.c``), in the firmware's order, with its error codes.

Functions of the simulator's :class:`~electrolocation.hardware.grbl_state.GrblState` (``g``); the
waits they make (planner space, synchronisation, dwells) go through the simulator's check points, so
a reset or a status request is serviced there as the firmware services it.
"""

from __future__ import annotations

import math
import time

import numpy as np

from electrolocation.hardware import grbl_control as mc
from electrolocation.hardware import grbl_format as fmt
from electrolocation.hardware import grbl_gcode as gc
from electrolocation.hardware import grbl_realtime as rt
from electrolocation.hardware.grbl_realtime import Abort
from electrolocation.hardware.grbl_state import DEFAULT_SETTINGS, N_STARTUP_LINE, GrblState


# --- settings (settings_store_global_setting) ----------------------------------------------------------

def store_setting(settings: dict, parameter: int, value: float) -> int:
    """``$n=value``: 0 if stored, else the firmware's error code."""
    if value < 0.0:
        return 4
    if parameter >= 100:
        axis, kind = (parameter - 100) % 10, (parameter - 100) // 10
        if axis >= 3 or kind >= 4:
            return 3
        settings[parameter] = float(np.float32(value))
        return 0
    int_value = math.trunc(value) & 0xFF                 # uint8_t
    if parameter == 0 and int_value < 3:
        return 6
    if parameter in (0, 1, 2, 3, 10, 23, 26):
        settings[parameter] = int_value
    elif parameter in (4, 5, 6, 13, 21, 32):
        settings[parameter] = 1 if int_value else 0
    elif parameter == 20:
        if int_value and not int(settings[22]):
            return 10
        settings[20] = 1 if int_value else 0
    elif parameter == 22:
        settings[22] = 1 if int_value else 0
        if not int_value:
            settings[20] = 0                             # soft limits need homing
    elif parameter in (11, 12, 24, 25, 27, 30, 31):
        settings[parameter] = float(np.float32(value))
    else:
        return 3
    return 0


# --- $ lines ----------------------------------------------------------------------------------------------

def system_line(g: GrblState, line: str) -> int:
    """``system_execute_line`` for a pre-processed line starting with ``$``."""
    state = g.machine_state
    c1 = line[1] if len(line) > 1 else ""
    if c1 == "":
        g.out(fmt.HELP)
        return 0
    if c1 == "J":
        if state not in ("Idle", "Jog"):
            return 8
        if line[2:3] != "=":
            return 3
        return execute_gcode(g, line, jog=True)
    if c1 in "$GCX":
        if len(line) != 2:
            return 3
        return _any_state_command(g, c1)
    if state not in ("Idle", "Alarm"):
        return 8
    if c1 in "#HSIR":
        return {"#": _ngc_report, "H": _home, "S": _sleep, "I": _build_info, "R": _restore}[c1](g, line)
    return _store_line_or_setting(g, line)


def _any_state_command(g: GrblState, c1: str) -> int:
    """``$$``, ``$G``, ``$C`` and ``$X``: the commands heard in any state (``$$`` not in motion)."""
    state = g.machine_state
    if c1 == "$":
        if state in ("Run", "Hold"):
            return 8
        for text in fmt.setting_lines(g.settings):
            g.out(text)
    elif c1 == "G":
        g.out(fmt.gcode_modes_line(g.parser, bool(int(g.settings[13]))))
    elif c1 == "C":
        if state == "Check":
            with g.cv:
                rt.mc_reset(g, time.monotonic())
            g.out(f"[MSG:{fmt.MESSAGES['disabled']}]")
        else:
            if state != "Idle":
                return 8
            g.machine_state = "Check"
            g.out(f"[MSG:{fmt.MESSAGES['enabled']}]")
    elif c1 == "X":
        if state == "Alarm":
            g.out(f"[MSG:{fmt.MESSAGES['unlock']}]")
            g.machine_state = "Idle"
    return 0


def _ngc_report(g: GrblState, line: str) -> int:
    """``$#``: the stored offsets."""
    if len(line) != 2:
        return 3
    for text in fmt.ngc_lines(g.coords, g.parser, bool(int(g.settings[13]))):
        g.out(text)
    return 0


def _home(g: GrblState, line: str) -> int:
    """``$H``: the homing cycle, then the startup lines."""
    if not int(g.settings[22]):
        return 5
    if len(line) != 2:                             # HOMING_SINGLE_AXIS_COMMANDS is off
        return 3
    g.machine_state = "Home"
    mc.home(g)
    g.machine_state = "Idle"
    rt.step_idle_delay(g)
    run_startup_lines(g)
    return 0


def _sleep(g: GrblState, line: str) -> int:
    """``$SLP``."""
    if line != "$SLP":
        return 3
    with g.cv:
        g.rt_flags.add("sleep")
    return 0


def _build_info(g: GrblState, line: str) -> int:
    """``$I`` (report) and ``$I=text`` (store)."""
    if len(line) == 2:
        for text in fmt.build_info_lines(g.quirks.version, g.build_info):
            g.out(text)
        return 0
    if line[2] != "=":
        return 3
    g.build_info = line[3:]
    return 0


def _restore(g: GrblState, line: str) -> int:
    """``$RST=$`` (settings), ``$RST=#`` (offsets), ``$RST=*`` (everything); then a reset."""
    if not (line.startswith("$RST=") and len(line) == 6) or line[5] not in "$#*":
        return 3
    if line[5] in "$*":
        g.settings.clear()
        g.settings.update(DEFAULT_SETTINGS)
    if line[5] in "#*":
        for i in g.coords:
            g.coords[i] = np.zeros(3)
    if line[5] == "*":
        g.startup_lines = [""] * N_STARTUP_LINE
        g.build_info = ""
    g.out(f"[MSG:{fmt.MESSAGES['restore']}]")
    with g.cv:
        rt.mc_reset(g, time.monotonic())
    return 0


def _store_line_or_setting(g: GrblState, line: str) -> int:
    """``$N`` (list the startup lines), ``$Nn=line`` (store one, checked first) and ``$n=value``."""
    store_line = False
    i = 1
    if line[1] == "N":
        if len(line) == 2:
            for n, text in enumerate(g.startup_lines):
                g.out(f"$N{n}={text}")
            return 0
        if g.machine_state != "Idle":
            return 8
        store_line, i = True, 2
    got = gc.read_float(line, i)
    if got is None:
        return 2
    parameter, i = got
    if line[i:i + 1] != "=":
        return 3
    i += 1
    if store_line:
        text = line[i:]
        status = execute_gcode(g, text)
        if status:
            return status
        n = math.trunc(parameter)
        if not 0 <= n < N_STARTUP_LINE:
            return 3                       # (the firmware would write past its two slots)
        g.startup_lines[n] = text
        return 0
    got = gc.read_float(line, i)
    if got is None:
        return 2
    value, i = got
    if i != len(line) or parameter > 255:
        return 3
    before = dict(g.settings)
    status = store_setting(g.settings, int(parameter), value)
    if status == 0 and int(parameter) == 13 and before[13] != g.settings[13]:
        wco_change(g)
    return status


# --- G-code execution (gc_execute_line step 4) -------------------------------------------------------------

def wco_change(g: GrblState) -> None:
    """``system_flag_wco_change``: synchronise (FORCE_BUFFER_SYNC_DURING_WCO_CHANGE), then WCO on the next report."""
    mc.buffer_synchronize(g)
    g.counters.wco = 0


def _spindle_sync(g: GrblState, spindle: int, rpm: float) -> None:
    if g.machine_state == "Check":
        return
    mc.buffer_synchronize(g)
    _spindle_set(g, spindle, rpm)


def _spindle_set(g: GrblState, spindle: int, rpm: float) -> None:
    """``spindle_set_state``: the speed reported (``sys.spindle_speed``) is clamped to [$31, $30]."""
    lo, hi = float(g.settings[31]), float(g.settings[30])
    if spindle == 0:
        g.spindle_rpm = 0.0
    elif lo >= hi or rpm >= hi:
        g.spindle_rpm = hi
    elif rpm <= lo:
        g.spindle_rpm = 0.0 if rpm == 0.0 else lo
    else:
        g.spindle_rpm = rpm
    g.counters.ovr = 0


def execute_gcode(g: GrblState, line: str, *, jog: bool = False) -> int:
    """``gc_execute_line``: parse and check the block, then carry it out (step 4, in the firmware's order)."""
    b = gc.parse_block(line, g.parser, g.coords, jog=jog)
    if isinstance(b, int):
        return b
    if isinstance(b, gc.NotModelled):
        g.out(f"[MSG:virtual controller: {b.what} not modelled]")
        return 20
    q = g.quirks
    if q.error_on_move is not None and b.axis_command == gc.AXIS_MOTION and not jog:
        code, q.error_on_move = q.error_on_move, None
        return code
    if jog:
        return _execute_jog(g, b)
    check = g.machine_state == "Check"
    _execute_modes(g, b, check)
    _execute_non_modal(g, b)
    p = g.parser
    p.modal.motion = b.modal.motion                                         # [20]
    if p.modal.motion != gc.MOTION_NONE and b.axis_command == gc.AXIS_MOTION:
        if p.modal.motion == gc.LINEAR:
            mc.mc_line(g, b.xyz, feed_mm_per_min=b.f, inverse_time=bool(p.modal.feed_mode))
        else:
            mc.mc_line(g, b.xyz, rapid=True)
        p.position = b.xyz.copy()
    if b.modal.program_flow:                                                # [21]
        _execute_program_flow(g, b, check)
    return 0


def _execute_jog(g: GrblState, b: gc.ParsedBlock) -> int:
    """``$J=``: the travel check ($20), then the jog's one block, started at once."""
    if int(g.settings[20]) and mc.outside_travel(g, b.xyz):
        return 15
    mc.mc_line(g, b.xyz, feed_mm_per_min=b.f, jog=True)
    with g.cv:
        if g.machine_state == "Idle" and g.stepper.queue:
            g.machine_state = "Jog"
            g.stepper.start()
    g.parser.position = b.xyz.copy()
    return 0


def _execute_modes(g: GrblState, b: gc.ParsedBlock, check: bool) -> None:
    """Step 4's [2]-[17]: feed mode and rate, spindle, tool, coolant, dwell, plane, units, tool length
    offset, coordinate system, distance mode."""
    p = g.parser
    p.modal.feed_mode = b.modal.feed_mode                                  # [2]
    p.feed_rate = b.f                                                       # [3]
    if p.spindle_speed != b.s:                                              # [4]
        if p.modal.spindle != 0:
            _spindle_sync(g, p.modal.spindle, b.s)
        p.spindle_speed = b.s
    p.tool = b.t                                                            # [5] (0 when no T word)
    if p.modal.spindle != b.modal.spindle:                                  # [7]
        _spindle_sync(g, b.modal.spindle, p.spindle_speed)
        p.modal.spindle = b.modal.spindle
    if p.modal.coolant != b.modal.coolant:                                  # [8]
        if not check:
            mc.buffer_synchronize(g)
            g.counters.ovr = 0
        p.modal.coolant = b.modal.coolant
    if b.non_modal == gc.DWELL:                                             # [10]
        mc.dwell(g, b.p)
        with g.cv:
            g.stale_run = g.quirks.run_reports_after_dwell
    p.modal.plane, p.modal.units = b.modal.plane, b.modal.units             # [11], [12]
    if b.axis_command == gc.AXIS_TLO:                                       # [14]
        p.modal.tool_length = b.modal.tool_length
        z = 0.0 if b.modal.tool_length == 0 else float(b.xyz[gc.TLO_AXIS])
        if p.tool_length_offset != z:
            p.tool_length_offset = z
            wco_change(g)
    if p.modal.coord_select != b.modal.coord_select:                        # [15]
        p.modal.coord_select = b.modal.coord_select
        p.coord_system = b.coord_system.copy()
        wco_change(g)
    p.modal.distance = b.modal.distance                                     # [17]


def _execute_non_modal(g: GrblState, b: gc.ParsedBlock) -> None:
    """Step 4's [19]: G10, G28/G30 (go and set), G92, G92.1."""
    p = g.parser
    nm = b.non_modal
    if nm == gc.SET_COORD_DATA:
        mc.buffer_synchronize(g)                                            # EEPROM write
        g.coords[b.coord_index] = b.ijk.copy()
        if p.modal.coord_select == b.coord_index:
            p.coord_system = b.ijk.copy()
            wco_change(g)
    elif nm in (gc.GO_HOME_0, gc.GO_HOME_1):
        if b.axis_command:
            mc.mc_line(g, b.xyz, rapid=True)
        mc.mc_line(g, b.ijk, rapid=True)
        p.position = b.ijk.copy()
    elif nm in (gc.SET_HOME_0, gc.SET_HOME_1):
        mc.buffer_synchronize(g)
        g.coords[6 if nm == gc.SET_HOME_0 else 7] = p.position.copy()
    elif nm == gc.SET_COORD_OFFSET:
        p.coord_offset = b.xyz.copy()
        wco_change(g)
    elif nm == gc.RESET_COORD_OFFSET:
        p.coord_offset = np.zeros(3)
        wco_change(g)


def _execute_program_flow(g: GrblState, b: gc.ParsedBlock, check: bool) -> None:
    """Step 4's [21]: M0 (a feed hold) or M2/M30 (the program's end: the modes reset)."""
    p = g.parser
    mc.buffer_synchronize(g)
    if b.modal.program_flow == gc.PROGRAM_PAUSED:
        if not check:
            with g.cv:
                g.rt_flags.add("hold")
            rt.checkpoint(g)
    else:
        m = p.modal
        m.motion, m.plane, m.distance, m.feed_mode, m.coord_select = gc.LINEAR, 0, 0, 0, 0
        m.spindle, m.coolant = 0, 0
        if not check:
            p.coord_system = np.array(g.coords[0], float)
            wco_change(g)
            _spindle_set(g, 0, 0.0)
        g.out(f"[MSG:{fmt.MESSAGES['pgm_end']}]")


def run_line(g: GrblState, raw: bytes):
    """One line from the receive ring: the firmware's filter, then a ``$`` line or a G-code block.
    The status to answer (0: ``ok``, N: ``error:N``), or None for no answer."""
    line, overflow = gc.preprocess(raw)
    if overflow:
        return 11
    if line == "":
        return 0 if g.quirks.empty_line_ok else None
    if line[0] == "$":
        return system_line(g, line)
    if g.machine_state in ("Alarm", "Jog"):
        return 9
    return execute_gcode(g, line)


def fault(g: GrblState, exc: Exception) -> int:
    """A bug in the simulator met while running a line: kept, said on the port, answered ``error:20``."""
    g.faults.append(exc)
    g.out(f"[MSG:simulator fault: {type(exc).__name__}: {str(exc)[:60]}]")
    return 20


def run_startup_lines(g: GrblState) -> None:
    """``system_execute_startup``: each stored ``$N`` line, reported as ``>line:ok``."""
    for text in g.startup_lines:
        if text:
            try:
                status = execute_gcode(g, text)
            except Abort:
                raise
            except Exception as exc:  # noqa: BLE001 - a bug in the simulator must not kill the port silently
                status = fault(g, exc)
            g.out(f">{text}:" + ("ok" if status == 0 else f"error:{status}"))
