"""The simulated controller's planner queue and stepper: blocks carried out in time, and the world moved.

The firmware's stepper runs in interrupts; here one thread plays it. It takes the planned blocks
(:class:`electrolocation.hardware.grbl_motion.Block`) one after another, each from rest to rest,
keeps the step counters (``sys_position``) moving along the block's profile, decelerates on a feed
hold, freezes them on a reset, and tells the main program when a cycle ends (``EXEC_CYCLE_STOP``),
after the ``$1`` step-idle delay during which the main program does not run.

The world (a :class:`electrolocation.estimator.backend.Backend`) is only ever moved from this
thread: to each block's end when the block starts, and, whenever the stepper is idle, to where the
counters are (after a reset or a jog cancel stopped a block part-way, or after homing).

It works on the simulator's :class:`~electrolocation.hardware.grbl_state.GrblState` (``g``), under its
lock (``g.cv``), except the calls into the world; a limit it meets goes to the ``on_alarm`` it is given.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from electrolocation.hardware.grbl_motion import Block, Profile, axis_settings, mm_of

PLANNER_BLOCKS = 15            # BLOCK_BUFFER_SIZE - 1

# The segment buffer (stepper.c). The main program cuts the executing block into step segments of
# DT_SEGMENT = 1 / (ACCELERATION_TICKS_PER_SECOND * 60) min = 10 ms each (config.h: 100 ticks/s),
# counted from the block's start, and keeps the ring of SEGMENT_BUFFER_SIZE = 6 entries (stepper.h)
# full: the ring holds SIZE - 1 = 5 segments when full (next head == tail), the one the step interrupt
# is executing (at the tail) and 4 queued behind it. A feed hold (protocol.c: st_update_plan_block_
# parameters, STEP_CONTROL_EXECUTE_HOLD) re-plans only what is prepared next: the deceleration at the
# block's acceleration ($120/$121 along its direction) starts from the speed at the end of the last
# prepared segment. So after '!' the carriage finishes the executing segment and the 4 queued ones at
# the planned speed (40-50 ms, by where in its segment the '!' lands), then stops over v^2 / 2a:
# at F3000 (50 mm/s, 500 mm/s^2) 2.00-2.50 + 2.50 = 4.50-5.00 mm, at F1200 (20 mm/s) 0.80-1.00 +
# 0.40 = 1.20-1.40 mm. (GRBL 1.1h measured: 4.54 and 1.31 mm.)
DT_SEGMENT_S = 1.0 / 100.0
SEGMENT_BUFFER_SIZE = 6
SEGMENTS_QUEUED = SEGMENT_BUFFER_SIZE - 2       # behind the executing one


def hold_decel_start_s(elapsed_s: float, duration_s: float) -> float:
    """When (from the block's start) a feed hold taken ``elapsed_s`` into a block starts to decelerate:
    the end of the executing segment and of the ``SEGMENTS_QUEUED`` prepared behind it, or the block's
    end if that comes first (its own deceleration to rest is then the hold's)."""
    executing = math.floor(max(0.0, elapsed_s) / DT_SEGMENT_S + 1e-9)
    return min(duration_s, (executing + 1 + SEGMENTS_QUEUED) * DT_SEGMENT_S)


@dataclass
class Leg:
    """A block being carried out: its profile from rest, and the deceleration of a feed hold."""

    block: Block
    profile: Profile
    t0: float
    realtime_speed: bool                     # report the profile's speed (else the nominal one)
    hold_t: float | None = None
    hold_s: float = 0.0
    hold_v: float = 0.0
    hold_a: float = math.inf
    alarm_at: float | None = None            # quirk alarm_mid_move: when
    alarm_code: int = 0

    def s_at(self, now: float) -> float:
        if self.hold_t is None or now < self.hold_t:          # (the prepared segments still run)
            return self.profile.s(now - self.t0)
        tau = min(now - self.hold_t, self.hold_stop_s)
        return min(self.block.length_mm, self.hold_s + self.hold_v * tau - 0.5 * self.hold_a_finite * tau * tau)

    @property
    def hold_a_finite(self) -> float:
        return 0.0 if math.isinf(self.hold_a) else self.hold_a

    @property
    def hold_stop_s(self) -> float:
        return 0.0 if math.isinf(self.hold_a) or self.hold_v == 0 else self.hold_v / self.hold_a

    def speed_at(self, now: float) -> float:
        if self.hold_t is not None and now >= self.hold_t:
            tau = now - self.hold_t
            return max(0.0, self.hold_v - self.hold_a_finite * tau) if tau < self.hold_stop_s else 0.0
        if not self.realtime_speed:
            return self.block.speed_mm_s
        return self.profile.v(now - self.t0)

    def done(self, now: float) -> bool:
        if self.hold_t is not None:
            return now >= self.hold_t + self.hold_stop_s or self.s_at(now) >= self.block.length_mm
        return now >= self.t0 + self.profile.duration_s


class Stepper:
    """Planner queue plus stepper for one simulated controller's state ``g``, moving ``backend``'s carriage
    (through ``frame``) and calling ``on_alarm(code, now)`` for a limit met on the way."""

    def __init__(self, g, backend, frame, steps, world_at, on_alarm):
        self.g = g
        self.backend, self.frame, self.on_alarm = backend, frame, on_alarm
        self.steps = tuple(int(s) for s in steps)   # sys_position
        self.queue: deque = deque()                 # (Block, time queued)
        self.leg: Leg | None = None
        self.stepping = False                       # a cycle is running (after a cycle start)
        self.holding = False                        # a feed hold is stopping it
        self.world_at = tuple(world_at)             # machine (x, y) the world was last sent to
        self.world_clip = False                     # the next sync may be clipped to the world's reach
        self.busy_world = False                     # a call into the world is under way
        self.world_paused = False                   # homing: the world follows only at the end
        self.thread = threading.Thread(target=self._run, name="grbl-sim-stepper", daemon=True)
        self.thread.start()

    # --- called by the simulator, under its lock --------------------------------------------------

    def steps_now(self, now: float) -> tuple[int, int, int]:
        if self.leg is not None:
            return self.leg.block.steps_at(self.leg.s_at(now))
        return self.steps

    def speed_now(self, now: float) -> float:
        return 0.0 if self.leg is None else self.leg.speed_at(now)

    def start(self) -> None:
        self.stepping, self.holding = True, False
        self.g.cv.notify_all()

    def hold(self, now: float) -> None:
        """Decelerate to a stop (feed hold, jog cancel). In realtime as the firmware does: the prepared
        segments first (:func:`hold_decel_start_s`), then at the block's acceleration; otherwise at once."""
        self.holding = True
        leg = self.leg
        if leg is not None and leg.hold_t is None:
            self.g.log.holds.append((now, tuple(float(v) for v in self.position_mm(now))))
            if self.g.quirks.realtime:
                t = hold_decel_start_s(now - leg.t0, leg.profile.duration_s)
                leg.hold_s, leg.hold_v = leg.profile.s(t), leg.profile.v(t)
                leg.hold_a, leg.hold_t = leg.block.accel_mm_s2, leg.t0 + t
            else:
                leg.hold_s, leg.hold_v = leg.s_at(now), leg.speed_at(now)
                leg.hold_a, leg.hold_t = math.inf, now
        self.g.cv.notify_all()

    def kill(self, now: float) -> None:
        """``st_go_idle`` from a reset: the counters stop where they are, no deceleration."""
        if self.leg is not None:
            self.steps = self.leg.block.steps_at(self.leg.s_at(now))
            self.leg = None
        self.stepping = self.holding = False
        self.g.cv.notify_all()

    def flush(self) -> None:
        """``plan_reset``: every queued block dropped (the counters stay)."""
        self.queue.clear()
        self.g.cv.notify_all()

    def set_position(self, steps, *, clip: bool) -> None:
        self.steps = tuple(int(s) for s in steps)
        self.world_clip = clip
        self.g.cv.notify_all()

    def world_synced(self) -> bool:
        return not self.busy_world and self.world_at is not None and np.allclose(
            self.world_at, self.g.phys_mm(self.steps)[:2], atol=1e-9)

    # --- the thread ---------------------------------------------------------------------------------

    def _run(self) -> None:
        g = self.g
        while not g.stopped:
            with g.cv:
                while not g.stopped:
                    if self.stepping and self.leg is None and (self.holding or not self.queue):
                        break                                       # the cycle ends
                    if self.stepping and self.queue and not self.holding:
                        break                                       # the next block
                    if not self.stepping and self.leg is None and not self.world_paused and not self.world_synced():
                        break                                       # the world goes where the counters are
                    g.cv.wait(0.05)
                if g.stopped:
                    return
                if self.stepping and self.queue and not self.holding:
                    leg = self._begin_leg()
                    target = g.phys_mm(leg.block.end)[:2]
                elif self.stepping:
                    leg, target = None, None
                else:
                    leg, target = None, g.phys_mm(self.steps)[:2]
                self.busy_world = target is not None
            if leg is not None:
                self._carry_out(leg, target)
            elif target is not None:
                self._world_goto(target, clip=self.world_clip)
            else:
                self._end_cycle()

    def _begin_leg(self) -> Leg:
        q = self.g.quirks
        block, _ = self.queue[0]
        if q.realtime:
            prof = Profile.rest_to_rest(block.length_mm, block.speed_mm_s, block.accel_mm_s2)
            if q.min_move_s > prof.duration_s:
                prof = Profile.rest_to_rest(block.length_mm, block.length_mm / q.min_move_s, math.inf)
        else:
            prof = Profile.rest_to_rest(block.length_mm, block.length_mm / max(q.min_move_s, 1e-3), math.inf)
        leg = Leg(block, prof, time.monotonic(), realtime_speed=q.realtime)
        if q.alarm_mid_move is not None:
            leg.alarm_at, leg.alarm_code, q.alarm_mid_move = leg.t0 + prof.duration_s / 2, q.alarm_mid_move, None
        self.leg = leg
        return leg

    def _carry_out(self, leg: Leg, target) -> None:
        g = self.g
        refused = None
        if leg.alarm_at is None:
            refused = self._world_goto(target, clip=False)
        with g.cv:
            if refused is not None and self.leg is leg:       # the world cannot go there: a limit switch
                self.on_alarm(1, leg.t0)
                return
            while self.leg is leg and not g.stopped:
                now = time.monotonic()
                if leg.alarm_at is not None and now >= leg.alarm_at and leg.hold_t is None:
                    # at its own time, however late this thread woke (a loaded machine): the counters
                    # stop where the carriage was then
                    self.on_alarm(leg.alarm_code, leg.alarm_at)
                    return
                if leg.done(now):
                    if leg.hold_t is not None and leg.s_at(now) < leg.block.length_mm:
                        self.steps = leg.block.steps_at(leg.s_at(now))     # stopped part-way: the rest waits
                        self.queue[0] = (leg.block.rest(self.steps, axis_settings(g.settings, 100)), time.monotonic())
                    else:
                        self.steps = leg.block.end
                        self.queue.popleft()
                    self.leg = None
                    g.cv.notify_all()
                    return
                wake = leg.hold_t + leg.hold_stop_s if leg.hold_t is not None else leg.t0 + leg.profile.duration_s
                if leg.alarm_at is not None:
                    wake = min(wake, leg.alarm_at)
                g.cv.wait(min(0.01, max(0.0, wake - now)) or 1e-4)

    def _end_cycle(self) -> None:
        """The segment buffer ran dry: ``st_go_idle`` waits ``$1`` ms with the main program stopped
        (realtime only), then ``EXEC_CYCLE_STOP``."""
        g = self.g
        idle_ms = int(g.settings[1])
        if g.quirks.realtime and idle_ms != 255:
            with g.cv:
                g.mcu_blocked = True
            time.sleep(idle_ms / 1000.0)
            with g.cv:
                g.mcu_blocked = False
        with g.cv:
            if self.stepping and self.leg is None:
                self.stepping = False
                g.rt_flags.add("cycle_stop")
            g.cv.notify_all()

    def _world_goto(self, xy_mm, *, clip: bool):
        """Move the world's carriage to machine ``xy_mm`` (clipped to its reach if ``clip``).
        Returns None, or the exception if the world refused the target."""
        g = self.g
        tank = self.frame.to_tank_m(np.asarray(xy_mm, float))
        if clip:
            lim = self.backend.limits
            tank = np.array([min(max(tank[0], lim.x_min_m), lim.x_max_m), min(max(tank[1], lim.y_min_m), lim.y_max_m)])
        failure = None
        try:
            self.backend.move_to(tank)
        except ValueError as exc:                      # outside the world's travel: as a limit switch would
            failure = exc
        except Exception as exc:  # noqa: BLE001 - the world failed (a twin that did not settle): said
            g.out(f"[MSG:backend fault: {str(exc)[:80]}]")
            failure = exc
        with g.cv:
            self.world_at = tuple(float(v) for v in xy_mm)
            self.world_clip = False
            self.busy_world = False
            g.cv.notify_all()
        return failure

    def position_mm(self, now: float) -> np.ndarray:
        return mm_of(self.steps_now(now), axis_settings(self.g.settings, 100))
