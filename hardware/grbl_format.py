"""What GRBL 1.1h prints, formatted as it prints it (``report.c``, ``print.c``), for the simulated controller.

Numbers go through :func:`print_float`, the firmware's ``printFloat``: float32 arithmetic, rounded
half-up on the magnitude with the sign printed first (so 0.0625 prints ``0.063`` and a tiny
negative value ``-0.000``). Positions are mm with 3 decimals, or inches with 4 when ``$13=1``.
"""

from __future__ import annotations

import numpy as np

INCH_PER_MM = np.float32(0.0393701)
SETTING_ORDER = (0, 1, 2, 3, 4, 5, 6, 10, 11, 12, 13, 20, 21, 22, 23, 24, 25, 26, 27, 30, 31, 32,
                 100, 101, 102, 110, 111, 112, 120, 121, 122, 130, 131, 132)
FLOAT_SETTINGS = {11, 12, 24, 25, 27} | set(range(100, 103)) | set(range(110, 113)) | set(range(120, 123)) \
    | set(range(130, 133))
RPM_SETTINGS = {30, 31}           # floats printed with 0 decimals
HELP = "[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]"
BUILD_DATE = "20190830"
BUILD_OPTIONS = "V,15,128"        # VARIABLE_SPINDLE; BLOCK_BUFFER_SIZE - 1; RX_BUFFER_SIZE
MESSAGES = {
    "reset": "Reset to continue", "lock": "'$H'|'$X' to unlock", "unlock": "Caution: Unlocked",
    "enabled": "Enabled", "disabled": "Disabled", "pgm_end": "Pgm End", "restore": "Restoring defaults",
    "sleep": "Sleeping",
}


def print_float(value: float, decimals: int) -> str:
    """``printFloat``: the firmware's own rounding (half up on the magnitude, in float32)."""
    n = np.float32(value)
    sign = ""
    if n < 0:
        sign, n = "-", -n
    d = decimals
    while d >= 2:
        n = np.float32(n * np.float32(100))
        d -= 2
    if d:
        n = np.float32(n * np.float32(10))
    n = np.float32(n + np.float32(0.5))
    digits = str(int(n)) if n >= 1 else ""
    digits = digits.rjust(decimals + 1, "0")
    if decimals == 0:
        return sign + digits
    return f"{sign}{digits[:-decimals]}.{digits[-decimals:]}"


def coord(value_mm: float, inches: bool) -> str:
    """``printFloat_CoordValue``."""
    if inches:
        return print_float(np.float32(value_mm) * INCH_PER_MM, 4)
    return print_float(value_mm, 3)


def rate(value_mm_per_min: float, inches: bool) -> str:
    """``printFloat_RateValue``."""
    if inches:
        return print_float(np.float32(value_mm_per_min) * INCH_PER_MM, 1)
    return print_float(value_mm_per_min, 0)


def axis_values(values_mm, inches: bool) -> str:
    return ",".join(coord(v, inches) for v in values_mm)


def setting_lines(settings: dict) -> list[str]:
    """``$$``: one ``$n=value`` per setting, in the firmware's order."""
    out = []
    for k in SETTING_ORDER:
        v = settings[k]
        if k in RPM_SETTINGS:
            out.append(f"${k}={print_float(v, 0)}")
        elif k in FLOAT_SETTINGS:
            out.append(f"${k}={print_float(v, 3)}")
        else:
            out.append(f"${k}={int(v) & 0xFF}")
    return out


def gcode_modes_line(p, inches_report: bool) -> str:
    """``$G``: the parser state ``p`` (a ParserState) as ``[GC:...]``."""
    m = p.modal
    motion = f"38.{m.motion - 138}" if m.motion >= 140 else str(m.motion)
    words = [f"G{motion}", f"G{m.coord_select + 54}", f"G{m.plane + 17}", f"G{21 - m.units}",
             f"G{m.distance + 90}", f"G{94 - m.feed_mode}",
             {0: "M5", 1: "M3", 2: "M4"}[m.spindle], "M8" if m.coolant else "M9", f"T{p.tool}",
             f"F{rate(p.feed_rate, inches_report)}", f"S{print_float(p.spindle_speed, 0)}"]
    return "[GC:" + " ".join(words) + "]"


def ngc_lines(coords: dict, p, inches: bool) -> list[str]:
    """``$#``: the stored offsets (G54-G59, G28, G30), G92, TLO and the probe position."""
    names = ["G54", "G55", "G56", "G57", "G58", "G59", "G28", "G30"]
    out = [f"[{name}:{axis_values(coords[i], inches)}]" for i, name in enumerate(names)]
    out.append(f"[G92:{axis_values(p.coord_offset, inches)}]")
    out.append(f"[TLO:{coord(p.tool_length_offset, inches)}]")
    out.append(f"[PRB:{axis_values((0.0, 0.0, 0.0), inches)}:0]")
    return out


def build_info_lines(version: str, info: str) -> list[str]:
    return [f"[VER:{version}.{BUILD_DATE}:{info}]", f"[OPT:{BUILD_OPTIONS}]"]


class ReportCounters:
    """The ``WCO:`` and ``Ov:`` refresh counters of ``report_realtime_status`` (zeroed at every reset)."""

    WCO_BUSY, WCO_IDLE, OVR_BUSY, OVR_IDLE = 30, 10, 20, 10      # config.h REPORT_*_REFRESH_*_COUNT

    def __init__(self):
        self.wco = 0
        self.ovr = 0

    def fields(self, busy: bool) -> tuple[bool, bool]:
        """(print WCO, print Ov) for the report being made now, and advance the counters."""
        show_wco = show_ovr = False
        if self.wco > 0:
            self.wco -= 1
        else:
            self.wco = (self.WCO_BUSY if busy else self.WCO_IDLE) - 1
            if self.ovr == 0:
                self.ovr = 1
            show_wco = True
        if self.ovr > 0:
            self.ovr -= 1
        else:
            self.ovr = (self.OVR_BUSY if busy else self.OVR_IDLE) - 1
            show_ovr = True
        return show_wco, show_ovr


def status_report(*, state: str, mpos_mm, wco_mm, settings: dict, counters: ReportCounters, feed_mm_per_min: float,
                  spindle_rpm: float, planner_free: int, rx_free: int, accessories: str) -> str:
    """``report_realtime_status`` (default build: no Ln, no Pn since no pin is active)."""
    mask = int(settings[10])
    inches = bool(int(settings[13]))
    busy = state.split(":")[0] in ("Home", "Run", "Hold", "Jog", "Door")
    pos = [np.float32(v) for v in mpos_mm]
    if mask & 1:
        text = f"<{state}|MPos:{axis_values(pos, inches)}"
    else:
        text = f"<{state}|WPos:{axis_values([np.float32(v - np.float32(o)) for v, o in zip(pos, wco_mm)], inches)}"
    if mask & 2:
        text += f"|Bf:{planner_free},{rx_free}"
    text += f"|FS:{rate(feed_mm_per_min, inches)},{print_float(spindle_rpm, 0)}"
    show_wco, show_ovr = counters.fields(busy)
    if show_wco:
        text += f"|WCO:{axis_values(wco_mm, inches)}"
    if show_ovr:
        text += "|Ov:100,100,100"
        if accessories:
            text += f"|A:{accessories}"
    return text + ">"
