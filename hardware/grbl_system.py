"""The simulated controller's commands: ``$`` lines (``system.c``, ``settings.c``) and the execution of a
checked G-code block (step 4 of ``gcode.c``), in the firmware's order, with its error codes.

Functions of the :class:`~electrolocation.hardware.grbl_sim.GrblSim` they are given (``sim``); the
waits they make (planner space, synchronisation, dwells) go through the simulator's check points, so
a reset or a status request is serviced there as the firmware services it.
"""

from __future__ import annotations

import math

import numpy as np

from electrolocation.hardware import grbl_control as mc
from electrolocation.hardware import grbl_format as fmt
from electrolocation.hardware import grbl_gcode as gc

N_STARTUP_LINE = 2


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

def system_line(sim, line: str) -> int:
    """``system_execute_line`` for a pre-processed line starting with ``$``."""
    from electrolocation.hardware.grbl_sim import DEFAULT_SETTINGS  # the build's compiled-in defaults
    state = sim.state
    c1 = line[1] if len(line) > 1 else ""
    if c1 == "":
        sim._out(fmt.HELP)
        return 0
    if c1 == "J":
        if state not in ("Idle", "Jog"):
            return 8
        if line[2:3] != "=":
            return 3
        return execute_gcode(sim, line, jog=True)
    if c1 in "$GCX":
        if len(line) != 2:
            return 3
        if c1 == "$":
            if state in ("Run", "Hold"):
                return 8
            for text in fmt.setting_lines(sim.settings):
                sim._out(text)
        elif c1 == "G":
            sim._out(fmt.gcode_modes_line(sim.parser, bool(int(sim.settings[13]))))
        elif c1 == "C":
            if state == "Check":
                with sim._cv:
                    sim._mc_reset_now()
                sim._out(f"[MSG:{fmt.MESSAGES['disabled']}]")
            else:
                if state != "Idle":
                    return 8
                sim.state = "Check"
                sim._out(f"[MSG:{fmt.MESSAGES['enabled']}]")
        elif c1 == "X":
            if state == "Alarm":
                sim._out(f"[MSG:{fmt.MESSAGES['unlock']}]")
                sim.state = "Idle"
        return 0
    if state not in ("Idle", "Alarm"):
        return 8
    if c1 == "#":
        if len(line) != 2:
            return 3
        for text in fmt.ngc_lines(sim.coords, sim.parser, bool(int(sim.settings[13]))):
            sim._out(text)
        return 0
    if c1 == "H":
        if not int(sim.settings[22]):
            return 5
        if len(line) != 2:                             # HOMING_SINGLE_AXIS_COMMANDS is off
            return 3
        sim.state = "Home"
        mc.home(sim)
        sim.state = "Idle"
        sim._step_idle_delay()
        sim._run_startup_lines()
        return 0
    if c1 == "S":
        if line != "$SLP":
            return 3
        with sim._cv:
            sim._rt_flags.add("sleep")
        return 0
    if c1 == "I":
        if len(line) == 2:
            for text in fmt.build_info_lines(sim.quirks.version, sim.build_info):
                sim._out(text)
            return 0
        if line[2] != "=":
            return 3
        sim.build_info = line[3:]
        return 0
    if c1 == "R":
        if not (line.startswith("$RST=") and len(line) == 6) or line[5] not in "$#*":
            return 3
        if line[5] in "$*":
            sim.settings.clear()
            sim.settings.update(DEFAULT_SETTINGS)
        if line[5] in "#*":
            for i in sim.coords:
                sim.coords[i] = np.zeros(3)
        if line[5] == "*":
            sim.startup_lines = [""] * N_STARTUP_LINE
            sim.build_info = ""
        sim._out(f"[MSG:{fmt.MESSAGES['restore']}]")
        with sim._cv:
            sim._mc_reset_now()
        return 0
    store_line = False
    i = 1
    if c1 == "N":
        if len(line) == 2:
            for n, text in enumerate(sim.startup_lines):
                sim._out(f"$N{n}={text}")
            return 0
        if state != "Idle":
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
        status = execute_gcode(sim, text)
        if status:
            return status
        n = math.trunc(parameter)
        if not 0 <= n < N_STARTUP_LINE:
            return 3                       # (the firmware would write past its two slots)
        sim.startup_lines[n] = text
        return 0
    got = gc.read_float(line, i)
    if got is None:
        return 2
    value, i = got
    if i != len(line) or parameter > 255:
        return 3
    before = dict(sim.settings)
    status = store_setting(sim.settings, int(parameter), value)
    if status == 0 and int(parameter) == 13 and before[13] != sim.settings[13]:
        wco_change(sim)
    return status


# --- G-code execution (gc_execute_line step 4) -------------------------------------------------------------

def wco_change(sim) -> None:
    """``system_flag_wco_change``: synchronise (FORCE_BUFFER_SYNC_DURING_WCO_CHANGE), then WCO on the next report."""
    mc.buffer_synchronize(sim)
    sim.counters.wco = 0


def _spindle_sync(sim, spindle: int, rpm: float) -> None:
    if sim.state == "Check":
        return
    mc.buffer_synchronize(sim)
    _spindle_set(sim, spindle, rpm)


def _spindle_set(sim, spindle: int, rpm: float) -> None:
    """``spindle_set_state``: the speed reported (``sys.spindle_speed``) is clamped to [$31, $30]."""
    lo, hi = float(sim.settings[31]), float(sim.settings[30])
    if spindle == 0:
        sim.spindle_rpm = 0.0
    elif lo >= hi or rpm >= hi:
        sim.spindle_rpm = hi
    elif rpm <= lo:
        sim.spindle_rpm = 0.0 if rpm == 0.0 else lo
    else:
        sim.spindle_rpm = rpm
    sim.counters.ovr = 0


def execute_gcode(sim, line: str, *, jog: bool = False) -> int:
    """``gc_execute_line``: parse and check the block, then carry it out."""
    p = sim.parser
    b = gc.parse_block(line, p, sim.coords, jog=jog)
    if isinstance(b, int):
        return b
    if isinstance(b, gc.NotModelled):
        sim._out(f"[MSG:virtual controller: {b.what} not modelled]")
        return 20
    q = sim.quirks
    if q.error_on_move is not None and b.axis_command == gc.AXIS_MOTION and not jog:
        code, q.error_on_move = q.error_on_move, None
        return code
    if jog:
        if int(sim.settings[20]) and mc.outside_travel(sim, b.xyz):
            return 15
        mc.mc_line(sim, b.xyz, feed_mm_per_min=b.f, jog=True)
        with sim._cv:
            if sim.state == "Idle" and sim.stepper.queue:
                sim.state = "Jog"
                sim.stepper.start()
        p.position = b.xyz.copy()
        return 0
    check = sim.state == "Check"
    p.modal.feed_mode = b.modal.feed_mode                                  # [2]
    p.feed_rate = b.f                                                       # [3]
    if p.spindle_speed != b.s:                                              # [4]
        if p.modal.spindle != 0:
            _spindle_sync(sim, p.modal.spindle, b.s)
        p.spindle_speed = b.s
    p.tool = b.t                                                            # [5] (0 when no T word)
    if p.modal.spindle != b.modal.spindle:                                  # [7]
        _spindle_sync(sim, b.modal.spindle, p.spindle_speed)
        p.modal.spindle = b.modal.spindle
    if p.modal.coolant != b.modal.coolant:                                  # [8]
        if not check:
            mc.buffer_synchronize(sim)
            sim.counters.ovr = 0
        p.modal.coolant = b.modal.coolant
    if b.non_modal == gc.DWELL:                                             # [10]
        mc.dwell(sim, b.p)
        with sim._cv:
            sim._stale_run = q.run_reports_after_dwell
    p.modal.plane, p.modal.units = b.modal.plane, b.modal.units             # [11], [12]
    if b.axis_command == gc.AXIS_TLO:                                       # [14]
        p.modal.tool_length = b.modal.tool_length
        z = 0.0 if b.modal.tool_length == 0 else float(b.xyz[gc.TLO_AXIS])
        if p.tool_length_offset != z:
            p.tool_length_offset = z
            wco_change(sim)
    if p.modal.coord_select != b.modal.coord_select:                        # [15]
        p.modal.coord_select = b.modal.coord_select
        p.coord_system = b.coord_system.copy()
        wco_change(sim)
    p.modal.distance = b.modal.distance                                     # [17]
    nm = b.non_modal                                                        # [19]
    if nm == gc.SET_COORD_DATA:
        mc.buffer_synchronize(sim)                                            # EEPROM write
        sim.coords[b.coord_index] = b.ijk.copy()
        if p.modal.coord_select == b.coord_index:
            p.coord_system = b.ijk.copy()
            wco_change(sim)
    elif nm in (gc.GO_HOME_0, gc.GO_HOME_1):
        if b.axis_command:
            mc.mc_line(sim, b.xyz, rapid=True)
        mc.mc_line(sim, b.ijk, rapid=True)
        p.position = b.ijk.copy()
    elif nm in (gc.SET_HOME_0, gc.SET_HOME_1):
        mc.buffer_synchronize(sim)
        sim.coords[6 if nm == gc.SET_HOME_0 else 7] = p.position.copy()
    elif nm == gc.SET_COORD_OFFSET:
        p.coord_offset = b.xyz.copy()
        wco_change(sim)
    elif nm == gc.RESET_COORD_OFFSET:
        p.coord_offset = np.zeros(3)
        wco_change(sim)
    p.modal.motion = b.modal.motion                                         # [20]
    if p.modal.motion != gc.MOTION_NONE and b.axis_command == gc.AXIS_MOTION:
        if p.modal.motion == gc.LINEAR:
            mc.mc_line(sim, b.xyz, feed_mm_per_min=b.f, inverse_time=bool(p.modal.feed_mode))
        else:
            mc.mc_line(sim, b.xyz, rapid=True)
        p.position = b.xyz.copy()
    if b.modal.program_flow:                                                # [21]
        mc.buffer_synchronize(sim)
        if b.modal.program_flow == gc.PROGRAM_PAUSED:
            if not check:
                with sim._cv:
                    sim._rt_flags.add("hold")
                sim._checkpoint()
        else:
            m = p.modal
            m.motion, m.plane, m.distance, m.feed_mode, m.coord_select = gc.LINEAR, 0, 0, 0, 0
            m.spindle, m.coolant = 0, 0
            if not check:
                p.coord_system = np.array(sim.coords[0], float)
                wco_change(sim)
                _spindle_set(sim, 0, 0.0)
            sim._out(f"[MSG:{fmt.MESSAGES['pgm_end']}]")
    return 0
