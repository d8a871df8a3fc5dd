"""GRBL 1.1 messages: the code tables and a parser for every line the controller sends.

:func:`parse_line` turns any byte string into one message object or raises
:class:`GrblParseError`; it never raises anything else (a property test feeds it
arbitrary bytes). The meaning tables are GRBL 1.1's own, from its
``doc/csv/error_codes_en_US.csv`` and ``doc/csv/alarm_codes_en_US.csv``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

# GRBL 1.1 doc/csv/error_codes_en_US.csv (code -> description)
ERROR_CODES: dict[int, str] = {
    1: "G-code words consist of a letter and a value. Letter was not found.",
    2: "Missing the expected G-code word value or numeric value format is not valid.",
    3: "Grbl '$' system command was not recognized or supported.",
    4: "Negative value received for an expected positive value.",
    5: "Homing cycle failure. Homing is not enabled via settings.",
    6: "Minimum step pulse time must be greater than 3usec.",
    7: "An EEPROM read failed. Auto-restoring affected EEPROM to default values.",
    8: "Grbl '$' command cannot be used unless Grbl is IDLE. Ensures smooth operation during a job.",
    9: "G-code commands are locked out during alarm or jog state.",
    10: "Soft limits cannot be enabled without homing also enabled.",
    11: "Max characters per line exceeded. Received command line was not executed.",
    12: "Grbl '$' setting value cause the step rate to exceed the maximum supported.",
    13: "Safety door detected as opened and door state initiated.",
    14: "Build info or startup line exceeded EEPROM line length limit. Line not stored.",
    15: "Jog target exceeds machine travel. Jog command has been ignored.",
    16: "Jog command has no '=' or contains prohibited g-code.",
    17: "Laser mode requires PWM output.",
    20: "Unsupported or invalid g-code command found in block.",
    21: "More than one g-code command from same modal group found in block.",
    22: "Feed rate has not yet been set or is undefined.",
    23: "G-code command in block requires an integer value.",
    24: "More than one g-code command that requires axis words found in block.",
    25: "Repeated g-code word found in block.",
    26: "No axis words found in block for g-code command or current modal state which requires them.",
    27: "Line number value is invalid.",
    28: "G-code command is missing a required value word.",
    29: "G59.x work coordinate systems are not supported.",
    30: "G53 only allowed with G0 and G1 motion modes.",
    31: "Axis words found in block when no command or current modal state uses them.",
    32: "G2 and G3 arcs require at least one in-plane axis word.",
    33: "Motion command target is invalid.",
    34: "Arc radius value is invalid.",
    35: "G2 and G3 arcs require at least one in-plane offset word.",
    36: "Unused value words found in block.",
    37: "G43.1 dynamic tool length offset is not assigned to configured tool length axis.",
    38: "Tool number greater than max supported value.",
}

# GRBL 1.1 doc/csv/alarm_codes_en_US.csv (code -> description)
ALARM_CODES: dict[int, str] = {
    1: "Hard limit has been triggered. Machine position is likely lost due to sudden halt. "
       "Re-homing is highly recommended.",
    2: "Soft limit alarm. G-code motion target exceeds machine travel. Machine position retained. "
       "Alarm may be safely unlocked.",
    3: "Reset while in motion. Machine position is likely lost due to sudden halt. Re-homing is highly recommended.",
    4: "Probe fail. Probe is not in the expected initial state before starting probe cycle when G38.2 and "
       "G38.3 is not triggered and G38.4 and G38.5 is triggered.",
    5: "Probe fail. Probe did not contact the workpiece within the programmed travel for G38.2 and G38.4.",
    6: "Homing fail. The active homing cycle was reset.",
    7: "Homing fail. Safety door was opened during homing cycle.",
    8: "Homing fail. Pull off travel failed to clear limit switch. Try increasing pull-off setting or check wiring.",
    9: "Homing fail. Could not find limit switch within search distances. Try increasing max travel, "
       "decreasing pull-off distance, or check wiring.",
    10: "Homing fail. Second dual axis limit switch failed to trigger within configured search distance "
        "after first. Try increasing trigger fail distance or check wiring.",
}

STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")

# Real-time commands (single bytes, no newline).
STATUS_QUERY = b"?"
FEED_HOLD = b"!"
CYCLE_START = b"~"
SOFT_RESET = b"\x18"


def travel_time_s(start_mm, target_mm, feed_mm_per_min: float, max_rate_x: float | None = None,
                  max_rate_y: float | None = None) -> float:
    """How long GRBL takes for a straight XY move at ``feed_mm_per_min``: it slows the whole
    move until no axis exceeds its max rate ($110, $111, mm/min; None: no cap). Acceleration
    is left out, so a real move takes a little longer."""
    dx, dy = abs(float(target_mm[0]) - float(start_mm[0])), abs(float(target_mm[1]) - float(start_mm[1]))
    length = math.hypot(dx, dy)
    if length == 0.0:
        return 0.0
    speed = feed_mm_per_min                                   # mm/min along the path
    for d, rate in ((dx, max_rate_x), (dy, max_rate_y)):
        if d > 0 and rate is not None and rate > 0:
            speed = min(speed, rate * length / d)
    return 60.0 * length / speed


def error_meaning(code: int) -> str:
    return ERROR_CODES.get(code, f"unknown GRBL error code {code}")


def alarm_meaning(code: int) -> str:
    return ALARM_CODES.get(code, f"unknown GRBL alarm code {code}")


class GrblParseError(ValueError):
    """A line that is not a GRBL 1.1 message. ``line`` holds the offending text."""

    def __init__(self, problem: str, line: str):
        self.line = line
        super().__init__(f"{problem}: {line!r}")


@dataclass(frozen=True)
class Ok:
    pass


@dataclass(frozen=True)
class Error:
    code: int

    @property
    def meaning(self) -> str:
        return error_meaning(self.code)


@dataclass(frozen=True)
class Alarm:
    code: int

    @property
    def meaning(self) -> str:
        return alarm_meaning(self.code)


@dataclass(frozen=True)
class Welcome:
    """The boot/reset banner, e.g. ``Grbl 1.1h ['$' for help]``."""

    version: str       # "1.1h"
    major: int
    minor: int


@dataclass(frozen=True)
class Setting:
    number: int
    value: float


@dataclass(frozen=True)
class Feedback:
    """A bracketed push message: ``[MSG:...]``, ``[GC:...]``, ``[VER:...]``, ``[G54:...]`` ..."""

    kind: str
    text: str


@dataclass(frozen=True)
class StartupLine:
    """``>G21:ok``: a startup block being executed after reset."""

    text: str


@dataclass(frozen=True)
class StoredLine:
    """``$N0=G21``: a startup line as ``$N`` lists it."""

    number: int
    text: str


@dataclass(frozen=True)
class Blank:
    pass


@dataclass(frozen=True)
class Status:
    """A real-time status report ``<State|MPos:x,y,z|...>`` (or ``WPos:``).

    Positions are in mm, machine (``mpos_mm``) or work (``wpos_mm``) coordinates;
    exactly one of the two is in a report. ``wco_mm`` is the work coordinate
    offset when the report carries one (WPos = MPos - WCO).
    """

    state: str
    substate: int | None
    mpos_mm: tuple[float, ...] | None
    wpos_mm: tuple[float, ...] | None
    wco_mm: tuple[float, ...] | None = None
    fields: tuple[tuple[str, str], ...] = ()

    def machine_mm(self, wco_mm: tuple[float, ...] | None = None) -> tuple[float, ...] | None:
        """Machine position: MPos, or WPos + WCO (this report's or the one given), or None if unknown."""
        if self.mpos_mm is not None:
            return self.mpos_mm
        wco = self.wco_mm or wco_mm
        if wco is None or len(wco) != len(self.wpos_mm):
            return None
        return tuple(w + o for w, o in zip(self.wpos_mm, wco))


_NUM = r"-?\d+(?:\.\d+)?"
_NUM_RE = re.compile(_NUM + r"\Z")
_VEC_RE = re.compile(rf"{_NUM}(?:,{_NUM}){{0,5}}\Z")
_WELCOME_RE = re.compile(r"Grbl (\d+)\.(\d+)([a-z]?) \['\$' for help\]\Z")
_CODE_RE = re.compile(r"(error|ALARM):(\d{1,3})\Z")
_SETTING_RE = re.compile(rf"\$(\d{{1,3}})=({_NUM})\Z")
_FEEDBACK_RE = re.compile(r"\[([A-Za-z0-9.]+):(.*)\]\Z")
_STORED_RE = re.compile(r"\$N(\d)=(.*)\Z")


def _vector(text: str, line: str) -> tuple[float, ...]:
    if not _VEC_RE.match(text):
        raise GrblParseError("bad coordinate list in status report", line)
    return tuple(float(v) for v in text.split(","))


def _status(body: str, line: str) -> Status:
    parts = body.split("|")
    head = parts[0]
    name, sep, sub = head.partition(":")
    if name not in STATES:
        raise GrblParseError(f"unknown machine state {name!r} in status report", line)
    substate = None
    if sep:
        if not (sub.isascii() and sub.isdigit() and len(sub) <= 2) or name not in ("Hold", "Door"):
            raise GrblParseError("bad sub-state in status report", line)
        substate = int(sub)
    mpos = wpos = wco = None
    fields = []
    for part in parts[1:]:
        key, sep, value = part.partition(":")
        if not sep or not key or not key.isalpha():
            raise GrblParseError(f"bad field {part!r} in status report", line)
        if key == "MPos":
            mpos = _vector(value, line)
        elif key == "WPos":
            wpos = _vector(value, line)
        elif key == "WCO":
            wco = _vector(value, line)
        fields.append((key, value))
    if (mpos is None) == (wpos is None):
        raise GrblParseError("a status report needs exactly one of MPos and WPos", line)
    return Status(state=name, substate=substate, mpos_mm=mpos, wpos_mm=wpos, wco_mm=wco, fields=tuple(fields))


def parse_line(raw: bytes):
    """One line from GRBL (without the newline) -> a message object.

    Raises GrblParseError for anything that is not a GRBL 1.1 message.
    """
    try:
        line = raw.decode("ascii")
    except UnicodeDecodeError:
        raise GrblParseError("non-ASCII bytes", raw.decode("ascii", "backslashreplace")) from None
    line = line.strip("\r")
    if not line.isprintable():
        raise GrblParseError("control characters in line", line)
    if line.strip() == "":
        return Blank()
    if line == "ok":
        return Ok()
    m = _CODE_RE.match(line)
    if m:
        return Error(int(m.group(2))) if m.group(1) == "error" else Alarm(int(m.group(2)))
    if line.startswith("<"):
        if not line.endswith(">") or len(line) < 3:
            raise GrblParseError("unterminated status report", line)
        return _status(line[1:-1], line)
    m = _WELCOME_RE.match(line)
    if m:
        return Welcome(version=f"{m.group(1)}.{m.group(2)}{m.group(3)}", major=int(m.group(1)),
                       minor=int(m.group(2)))
    m = _SETTING_RE.match(line)
    if m:
        return Setting(int(m.group(1)), float(m.group(2)))
    m = _STORED_RE.match(line)
    if m:
        return StoredLine(int(m.group(1)), m.group(2))
    m = _FEEDBACK_RE.match(line)
    if m:
        return Feedback(m.group(1), m.group(2))
    if line.startswith(">"):
        return StartupLine(line[1:])
    raise GrblParseError("not a GRBL 1.1 message", line)
