"""The simulated controller's motion control: what the main program does while it waits for motion
(``motion_control.c``, ``protocol_buffer_synchronize``, ``limits.c``'s soft-limit check and homing cycle).

Functions of a :class:`~electrolocation.hardware.grbl_state.GrblState` (``g``). Every wait goes through
the check point (:func:`electrolocation.hardware.grbl_realtime.checkpoint`, ``protocol_execute_realtime``),
where a reset or a status request is serviced as the firmware services it, except in homing, which
runs without one.
"""

from __future__ import annotations

import time

import numpy as np

from electrolocation.hardware import grbl_realtime as rt
from electrolocation.hardware.grbl_motion import homing_cycle, parse_homing_cycles, plan_block, steps_of
from electrolocation.hardware.grbl_realtime import Abort
from electrolocation.hardware.grbl_state import GrblState
from electrolocation.hardware.grbl_stepper import PLANNER_BLOCKS

__all__ = ["Abort", "buffer_synchronize", "dwell", "home", "mc_line", "outside_travel", "soft_limit_check"]


def buffer_synchronize(g: GrblState) -> None:
    """``protocol_buffer_synchronize``: until every queued block is done (``?`` answered meanwhile)."""
    rt.auto_cycle_start(g)
    while True:
        rt.checkpoint(g)
        with g.cv:
            if not g.stepper.queue and g.machine_state != "Run":
                return
        rt.auto_cycle_start(g)
        rt.wait(g, 0.01)


def mc_line(g: GrblState, target_mm, *, feed_mm_per_min: float = 0.0, rapid: bool = False, inverse_time: bool = False,
            jog: bool = False) -> None:
    """``mc_line``: the soft-limit check, then wait for planner space, then plan the block."""
    if int(g.settings[20]) and g.machine_state != "Jog":
        soft_limit_check(g, target_mm)
    if g.machine_state == "Check":
        return
    while True:
        rt.checkpoint(g)
        with g.cv:
            if len(g.stepper.queue) < PLANNER_BLOCKS:
                break
        rt.auto_cycle_start(g)
        rt.wait(g, 0.01)
    with g.cv:
        block = plan_block(g.plan_steps, target_mm, g.settings, feed_mm_per_min=feed_mm_per_min,
                           rapid=rapid, inverse_time=inverse_time, jog=jog)
        if block is not None:                           # else PLAN_EMPTY_BLOCK: shorter than a step
            g.stepper.queue.append((block, time.monotonic()))
            g.plan_steps = block.end


def outside_travel(g: GrblState, target_mm) -> bool:
    """``system_check_travel_limits``: every axis within [-$13x, 0]."""
    return any(t > 0 or t < -float(g.settings[130 + i]) for i, t in enumerate(np.float32(target_mm)))


def soft_limit_check(g: GrblState, target_mm) -> None:
    """``limits_soft_check``: outside the travel -> (a controlled stop if moving) ALARM:2."""
    if not outside_travel(g, target_mm):
        return
    g.soft_limit = True
    if g.machine_state == "Run":
        with g.cv:
            g.rt_flags.add("hold")
        while True:
            rt.checkpoint(g)
            with g.cv:
                if g.machine_state == "Idle":
                    break
            rt.wait(g, 0.01)
    with g.cv:
        rt.mc_reset(g, time.monotonic())
        g.exec_alarm = 2
    rt.checkpoint(g)                                   # the critical loop; ends in Abort


def dwell(g: GrblState, seconds: float) -> None:
    """``mc_dwell``: synchronise, then ceil(20 P) slots of 50 ms, a check point in each."""
    if g.machine_state == "Check":
        return
    buffer_synchronize(g)
    slots = int(np.ceil(np.float32(1000.0 / 50.0) * np.float32(seconds)))
    for _ in range(slots):
        rt.checkpoint(g)
        if g.stop_evt.wait(0.05):
            raise Abort


def home(g: GrblState) -> None:
    """``mc_homing_cycle``: each cycle of ``homing_cycles``; silent throughout (no check point)."""
    spm = g.spm()
    with g.cv:
        g.stepper.world_paused = True           # the world follows at the end, not phase by phase
    for axes in parse_homing_cycles(g.quirks.homing_cycles):
        with g.cv:
            phys = g.phys_mm(g.stepper.steps)
        cycle = homing_cycle(axes, phys, g.settings, missing_switch=g.quirks.missing_switch)
        for phase in cycle.phases:
            motion = phase.motion_s if g.quirks.realtime else 0.0
            t0 = time.monotonic()
            while time.monotonic() - t0 < motion and not g.exec_reset and not g.stopped:
                g.stop_evt.wait(min(0.01, motion - (time.monotonic() - t0)))
            travelled = phase.profile.s(min(time.monotonic() - t0, motion)) if g.quirks.realtime \
                else phase.stop_mm
            travelled = min(travelled, phase.stop_mm)
            _homing_moved(g, phase, phys, travelled, spm)
            phys = g.phys_mm(g.stepper.steps)
            if g.exec_reset:
                with g.cv:
                    g.exec_alarm = 6
                rt.checkpoint(g)
            if g.quirks.realtime:
                g.stop_evt.wait(phase.debounce_s)
        if cycle.failure:
            with g.cv:
                g.exec_alarm = cycle.failure
                rt.mc_reset(g, time.monotonic())
            rt.checkpoint(g)
        with g.cv:
            steps = list(g.stepper.steps)
            for i, v in cycle.final_mm.items():
                steps[i] = steps_of([v], [spm[i]])[0]
                g.offset_mm[i] = 0.0
            g.stepper.set_position(steps, clip=True)
    rt.checkpoint(g)                                   # the one report for every '?' sent meanwhile
    with g.cv:
        g.sync_positions()
        g.stepper.world_paused = False
        g.cv.notify_all()
    deadline = time.monotonic() + 30.0                  # the world's carriage follows before the ok
    with g.cv:
        while not g.stepper.world_synced() and time.monotonic() < deadline and not g.stopped:
            g.cv.wait(0.01)


def _homing_moved(g: GrblState, phase, start_phys, travelled_mm: float, spm) -> None:
    """The counters and the carriage after ``travelled_mm`` of ``phase`` along its diagonal: the counters
    of the cycle's axes restart at 0 each phase (``sys_position[idx] = 0``); the carriage stops at a
    switch, or at the end of the travel."""
    with g.cv:
        steps = list(g.stepper.steps)
        per_axis = travelled_mm * phase.per_axis_scale
        for i, d in zip(phase.axes, phase.direction):
            counted = d * per_axis
            steps[i] = steps_of([counted], [spm[i]])[0]
            phys = start_phys[i] + counted
            phys = min(0.0, max(-float(g.settings[130 + i]), phys))
            g.offset_mm[i] = phys - float(np.float32(steps[i]) / np.float32(spm[i]))
        g.stepper.set_position(steps, clip=True)
