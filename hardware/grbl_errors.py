"""The GRBL client's errors, its soft limits and the alarm codes it treats apart.

The errors are :class:`~electrolocation.hardware.link.RigError` s naming the port and the command, with
GRBL 1.1's own meaning of a code (:mod:`~electrolocation.hardware.grbl_protocol`). Re-exported by
:mod:`electrolocation.hardware.grbl`, whose client raises them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from electrolocation.hardware import grbl_protocol as gp
from electrolocation.hardware.link import ProtocolError, RigError

OPERATOR_HOLD_MODES = ("wait", "stop")
# A move that ran out ends within the client's 3 decimals (0.0005 mm) and half a step (1/160 mm at
# 80 steps/mm) of its target; one held and then reset short of it is off by at least the rest of its
# deceleration, which a hold taken with more than this left to go cannot cover.
ON_TARGET_MM = 0.05
CRITICAL_ALARMS = (1, 2)  # hard and soft limit: GRBL ignores everything but a reset after these
POSITION_LOST_ALARMS = (1, 3, 6, 7, 8, 9, 10)   # sudden stop, or counters left mid-homing
RESET_PROMPT = "Reset to continue"


class GrblCommandError(RigError):
    """GRBL answered ``error:N``. ``code`` and ``meaning`` are GRBL 1.1's."""

    def __init__(self, code: int, *, port: str, command: str):
        self.code, self.meaning = code, gp.error_meaning(code)
        super().__init__(f"GRBL error:{code}: {self.meaning}", port=port, command=command)


class GrblAlarm(RigError):
    """GRBL raised ``ALARM:N`` (or reports the Alarm state). ``code`` and ``meaning`` are GRBL 1.1's."""

    def __init__(self, code: int | None, *, port: str, command: str = "", detail: str = ""):
        self.code = code
        self.meaning = gp.alarm_meaning(code) if code is not None else "the controller is in the Alarm state"
        tag = f"ALARM:{code}: " if code is not None else ""
        super().__init__(f"GRBL {tag}{self.meaning}{detail}", port=port, command=command)


class GrblReset(RigError):
    """The controller printed its banner in mid-command: it was reset (by someone else, or by itself)."""


class MoveEnded(Exception):
    """Raised inside the wait for a move's end when the move is known to have ended on target."""


class GrblVersionError(ProtocolError):
    """The controller is not GRBL 1.1."""


@dataclass(frozen=True)
class SoftLimits:
    """The rectangle the carriage may be commanded to, in machine coordinates [mm]."""

    x_min_mm: float
    x_max_mm: float
    y_min_mm: float
    y_max_mm: float

    def __post_init__(self):
        vals = (self.x_min_mm, self.x_max_mm, self.y_min_mm, self.y_max_mm)
        if not all(math.isfinite(v) for v in vals) or not (self.x_min_mm < self.x_max_mm
                                                           and self.y_min_mm < self.y_max_mm):
            raise ValueError(f"SoftLimits: need finite x_min < x_max and y_min < y_max, got {self}")

    def contains(self, x_mm: float, y_mm: float) -> bool:
        return bool(self.x_min_mm <= x_mm <= self.x_max_mm and self.y_min_mm <= y_mm <= self.y_max_mm)

    def __str__(self) -> str:
        return (f"x [{self.x_min_mm:g}, {self.x_max_mm:g}] mm, y [{self.y_min_mm:g}, {self.y_max_mm:g}] mm "
                "(machine coordinates)")
