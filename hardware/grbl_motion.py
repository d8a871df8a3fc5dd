"""Motion as GRBL 1.1h plans and times it, for the simulated controller.

What the firmware does (``planner.c``, ``stepper.c``, ``limits.c``, ``nuts_bolts.c``):

* targets are rounded to whole steps, half away from zero (``lround(target * $10x)``); a block in
  which no axis changes by a step is dropped (``PLAN_EMPTY_BLOCK``);
* a block's acceleration and rapid rate are the per-axis limits ``$12x`` and ``$11x`` scaled to the
  block's direction (``limit_value_by_axis_maximum``); a feed move is capped at the rapid rate, and
  never slower than 1 mm/min;
* a block that starts from an empty planner starts from rest, and the last one ends at rest: the
  profile is a trapezoid (or a triangle when the block is too short to reach its speed);
* homing (``limits_go_home``) runs four phases per cycle: seek, pull-off, locate, pull-off, each
  an ordinary accelerated block, each followed by the ``$26`` debounce delay.

All lengths in mm, speeds in mm/s, accelerations in mm/s^2 unless a name says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

N_AXIS = 3
MINIMUM_FEED_RATE_MM_PER_MIN = 1.0        # planner.h
HOMING_AXIS_SEARCH_SCALAR = 1.5           # limits.c: the seek may travel 1.5 x the max travel
HOMING_AXIS_LOCATE_SCALAR = 5.0           # limits.c: the locate may travel 5 x the pull-off
AXES = "XYZ"


def lround(x: float) -> int:
    """C's ``lround``: to the nearest integer, halves away from zero."""
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def steps_of(mm, steps_per_mm) -> tuple[int, ...]:
    """Machine position [mm] -> whole steps, as the planner rounds it (the product in float32)."""
    return tuple(lround(float(np.float32(m) * np.float32(k))) for m, k in zip(mm, steps_per_mm))


def mm_of(steps, steps_per_mm) -> np.ndarray:
    """Whole steps -> machine position [mm], in float32 as ``system_convert_axis_steps_to_mpos``."""
    return np.array([np.float32(s) / np.float32(k) for s, k in zip(steps, steps_per_mm)], dtype=np.float32)


def axis_settings(settings: dict, base: int) -> np.ndarray:
    return np.array([float(settings[base + i]) for i in range(N_AXIS)])


def limit_by_axis(max_values, unit) -> float:
    """``limit_value_by_axis_maximum``: the largest value along ``unit`` that keeps every axis within its max."""
    out = math.inf
    for m, u in zip(max_values, unit):
        if u != 0:
            out = min(out, abs(m / u))
    return out


@dataclass(frozen=True)
class Profile:
    """Rest-to-rest motion over ``length`` at cruise ``speed`` [mm/s] with ``accel`` [mm/s^2]
    (``math.inf``: constant speed from the first instant)."""

    length: float
    peak: float          # the highest speed reached
    accel: float
    t_ramp: float        # time to reach the peak (and to stop from it)
    t_cruise: float

    @classmethod
    def rest_to_rest(cls, length: float, speed: float, accel: float) -> "Profile":
        if length <= 0:
            return cls(0.0, 0.0, accel, 0.0, 0.0)
        if math.isinf(accel):
            return cls(length, speed, accel, 0.0, length / speed)
        if speed * speed / accel >= length:           # a triangle: never reaches the cruise speed
            peak = math.sqrt(accel * length)
            return cls(length, peak, accel, peak / accel, 0.0)
        return cls(length, speed, accel, speed / accel, (length - speed * speed / accel) / speed)

    @property
    def duration_s(self) -> float:
        return 2.0 * self.t_ramp + self.t_cruise

    def s(self, t: float) -> float:
        """Distance covered after ``t`` seconds."""
        if t <= 0:
            return 0.0
        if t >= self.duration_s:
            return self.length
        a, v = self.accel, self.peak
        if t < self.t_ramp:
            return 0.5 * a * t * t
        d_ramp = 0.5 * v * self.t_ramp
        if t < self.t_ramp + self.t_cruise:
            return d_ramp + v * (t - self.t_ramp)
        left = self.duration_s - t
        return self.length - 0.5 * a * left * left

    def v(self, t: float) -> float:
        """Speed after ``t`` seconds [mm/s]."""
        if t <= 0 or t >= self.duration_s:
            return 0.0 if math.isfinite(self.accel) or t >= self.duration_s else self.peak
        if t < self.t_ramp:
            return self.accel * t
        if t < self.t_ramp + self.t_cruise:
            return self.peak
        return self.accel * (self.duration_s - t)

    def time_to(self, s: float) -> float:
        """When the distance ``s`` is reached (the inverse of :meth:`s`)."""
        if s <= 0:
            return 0.0
        if s >= self.length:
            return self.duration_s
        a, v = self.accel, self.peak
        d_ramp = 0.0 if math.isinf(a) else 0.5 * v * self.t_ramp
        if s < d_ramp:
            return math.sqrt(2.0 * s / a)
        if s <= self.length - d_ramp:
            return self.t_ramp + (s - d_ramp) / v
        return self.duration_s - math.sqrt(2.0 * (self.length - s) / a)


@dataclass(frozen=True)
class Block:
    """One planned straight block, in whole steps."""

    start: tuple[int, int, int]
    end: tuple[int, int, int]
    length_mm: float
    unit: tuple[float, float, float]
    accel_mm_s2: float
    speed_mm_s: float              # the nominal speed (programmed, capped at the rapid rate)
    jog: bool = False

    def steps_at(self, s_mm: float) -> tuple[int, int, int]:
        """Where the step counters are after ``s_mm`` of the block (nearest step on each axis)."""
        f = 0.0 if self.length_mm == 0 else min(1.0, max(0.0, s_mm / self.length_mm))
        return tuple(a + lround((b - a) * f) for a, b in zip(self.start, self.end))

    def rest(self, from_steps, steps_per_mm) -> "Block":
        """The part left after the carriage stopped at ``from_steps`` (a feed hold), to be re-planned from rest."""
        delta = np.array([(b - a) / k for a, b, k in zip(from_steps, self.end, steps_per_mm)])
        return Block(tuple(from_steps), self.end, float(np.linalg.norm(delta)), self.unit, self.accel_mm_s2,
                     self.speed_mm_s, self.jog)


def plan_block(start_steps, target_mm, settings: dict, *, feed_mm_per_min: float | None = None,
               inverse_time: bool = False, rapid: bool = False, jog: bool = False) -> Block | None:
    """``plan_buffer_line``: a block from ``start_steps`` to ``target_mm`` [machine mm], or None if no
    axis moves by a step. ``feed_mm_per_min``: the programmed rate (with ``inverse_time``, G93's
    1/min, multiplied by the block's length as the planner does); ignored with ``rapid``."""
    spm = axis_settings(settings, 100)
    end = steps_of(target_mm, spm)
    if end == tuple(start_steps):
        return None
    delta = np.array([(b - a) / k for a, b, k in zip(start_steps, end, spm)])
    length = float(np.linalg.norm(delta))
    unit = tuple(float(d / length) for d in delta)
    accel = limit_by_axis(axis_settings(settings, 120), unit)
    rapid_rate = limit_by_axis(axis_settings(settings, 110), unit)
    if rapid:
        rate = rapid_rate
    else:
        rate = float(feed_mm_per_min) * (length if inverse_time else 1.0)
        rate = min(rate, rapid_rate)
    rate = max(rate, MINIMUM_FEED_RATE_MM_PER_MIN)
    return Block(tuple(start_steps), end, length, unit, accel, rate / 60.0, jog)


def move_time_s(length_mm: float, feed_mm_per_min: float, accel_mm_s2: float) -> float:
    """A rest-to-rest straight move's duration: ``L/v + v/a`` if it reaches ``v``, else ``2 sqrt(L/a)``."""
    return Profile.rest_to_rest(length_mm, feed_mm_per_min / 60.0, accel_mm_s2).duration_s


# --- homing ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HomingPhase:
    """One of the four moves of a homing cycle: all the cycle's axes at once, the same distance each."""

    name: str                       # "seek", "pull-off", "locate"
    axes: tuple[int, ...]
    direction: tuple[int, ...]      # +1 / -1 per cycle axis (machine frame)
    profile: Profile                # along the block's diagonal
    stop_mm: float                  # where along the diagonal the phase ends (switches hit, or the end)
    per_axis_scale: float           # per-axis travel = distance along the diagonal x this
    debounce_s: float

    @property
    def motion_s(self) -> float:
        return self.profile.time_to(self.stop_mm)


@dataclass(frozen=True)
class HomingCycle:
    axes: tuple[int, ...]
    phases: tuple[HomingPhase, ...]
    final_mm: dict                  # axis -> machine position after the cycle [mm]
    failure: int | None             # 8 or 9 if the cycle fails (then the phases end at the failure)

    @property
    def duration_s(self) -> float:
        return sum(p.motion_s + p.debounce_s for p in self.phases)


def homing_cycle(axes, position_mm, settings: dict, *, missing_switch: str = "") -> HomingCycle:
    """``limits_go_home`` for the cycle ``axes`` (indices), the carriage at ``position_mm`` (machine
    mm, where it physically is). The switch of an axis homing towards + ($23 bit clear) sits at
    MPos 0, towards - at -$13x; an axis named in ``missing_switch`` has none (ALARM:9)."""
    axes = tuple(axes)
    n = len(axes)
    dir_mask = int(settings[23])
    toward = {i: (-1 if dir_mask & (1 << i) else +1) for i in axes}      # direction of the switch
    travel = {i: float(settings[130 + i]) for i in axes}
    to_switch = {i: max(0.0, -position_mm[i]) if toward[i] > 0 else max(0.0, position_mm[i] + travel[i])
                 for i in axes}
    seek_max = max(HOMING_AXIS_SEARCH_SCALAR * travel[i] for i in axes)
    pulloff = float(settings[27])
    debounce_s = int(settings[26]) / 1000.0
    phases = []

    def phase(name, sign, rate_mm_min, per_axis_target, per_axis_stop):
        direction = tuple(sign * toward[i] for i in axes)
        unit = np.zeros(N_AXIS)
        for i, d in zip(axes, direction):
            unit[i] = d / math.sqrt(n)
        # homing_rate *= sqrt(n): each axis moves at the homing rate; capped like any block
        rate = min(rate_mm_min * math.sqrt(n), limit_by_axis(axis_settings(settings, 110), unit))
        accel = limit_by_axis(axis_settings(settings, 120), unit)
        prof = Profile.rest_to_rest(per_axis_target * math.sqrt(n), rate / 60.0, accel)
        stop = min(per_axis_stop, per_axis_target) * math.sqrt(n)
        phases.append(HomingPhase(name, axes, direction, prof, stop, 1.0 / math.sqrt(n), debounce_s))

    failure = None
    reach = max(to_switch.values())
    if any(AXES[i] in missing_switch.upper() for i in axes) or reach > seek_max:
        phase("seek", +1, float(settings[25]), seek_max, seek_max)
        failure = 9                                 # the approach ended without every switch
    else:
        phase("seek", +1, float(settings[25]), seek_max, reach)
        phase("pull-off", -1, float(settings[25]), pulloff, pulloff)
        phase("locate", +1, float(settings[24]), HOMING_AXIS_LOCATE_SCALAR * pulloff, pulloff)
        phase("pull-off", -1, float(settings[25]), pulloff, pulloff)
    final = {}
    if failure is None:
        for i in axes:      # HOMING_FORCE_SET_ORIGIN off
            final[i] = -pulloff if toward[i] > 0 else -travel[i] + pulloff
    return HomingCycle(axes, tuple(phases), final, failure)


def parse_homing_cycles(text: str) -> tuple[tuple[int, ...], ...]:
    """``"Z,XY"`` -> ((2,), (0, 1)): the ``HOMING_CYCLE_n`` masks of ``config.h``, in order."""
    cycles = []
    for part in text.upper().replace(" ", "").split(","):
        if not part or any(c not in AXES for c in part) or len(set(part)) != len(part):
            raise ValueError(f"homing cycles {text!r}: expected groups of X, Y, Z separated by commas")
        cycles.append(tuple(sorted(AXES.index(c) for c in part)))
    flat = [i for c in cycles for i in c]
    if len(flat) != len(set(flat)):
        raise ValueError(f"homing cycles {text!r}: an axis is in two cycles")
    return tuple(cycles)
