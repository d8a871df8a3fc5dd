"""The simulated controller's motion control: what the main program does while it waits for motion
(``motion_control.c``, ``protocol_buffer_synchronize``, ``limits.c``'s soft-limit check and homing cycle).

Functions of a :class:`~electrolocation.hardware.grbl_sim.GrblSim`. Every wait goes through its
check point (``sim._checkpoint()``, ``protocol_execute_realtime``), where a reset or a status request
is serviced as the firmware services it, except in homing, which runs without one.
"""

from __future__ import annotations

import time

import numpy as np

from electrolocation.hardware.grbl_motion import homing_cycle, parse_homing_cycles, plan_block, steps_of
from electrolocation.hardware.grbl_stepper import PLANNER_BLOCKS


class Abort(Exception):
    """``sys.abort``: a reset was serviced; unwind to the re-initialisation."""


def buffer_synchronize(sim) -> None:
    """``protocol_buffer_synchronize``: until every queued block is done (``?`` answered meanwhile)."""
    sim._auto_cycle_start()
    while True:
        sim._checkpoint()
        with sim._cv:
            if not sim.stepper.queue and sim.state != "Run":
                return
        sim._auto_cycle_start()
        sim._wait(0.01)


def mc_line(sim, target_mm, *, feed_mm_per_min: float = 0.0, rapid: bool = False, inverse_time: bool = False,
            jog: bool = False) -> None:
    """``mc_line``: the soft-limit check, then wait for planner space, then plan the block."""
    if int(sim.settings[20]) and sim.state != "Jog":
        soft_limit_check(sim, target_mm)
    if sim.state == "Check":
        return
    while True:
        sim._checkpoint()
        with sim._cv:
            if len(sim.stepper.queue) < PLANNER_BLOCKS:
                break
        sim._auto_cycle_start()
        sim._wait(0.01)
    with sim._cv:
        block = plan_block(sim._plan_steps, target_mm, sim.settings, feed_mm_per_min=feed_mm_per_min,
                           rapid=rapid, inverse_time=inverse_time, jog=jog)
        if block is not None:                           # else PLAN_EMPTY_BLOCK: shorter than a step
            sim.stepper.queue.append((block, time.monotonic()))
            sim._plan_steps = block.end


def outside_travel(sim, target_mm) -> bool:
    """``system_check_travel_limits``: every axis within [-$13x, 0]."""
    return any(t > 0 or t < -float(sim.settings[130 + i]) for i, t in enumerate(np.float32(target_mm)))


def soft_limit_check(sim, target_mm) -> None:
    """``limits_soft_check``: outside the travel -> (a controlled stop if moving) ALARM:2."""
    if not outside_travel(sim, target_mm):
        return
    sim._soft_limit = True
    if sim.state == "Run":
        with sim._cv:
            sim._rt_flags.add("hold")
        while True:
            sim._checkpoint()
            with sim._cv:
                if sim.state == "Idle":
                    break
            sim._wait(0.01)
    with sim._cv:
        sim._mc_reset(time.monotonic())
        sim._exec_alarm = 2
    sim._checkpoint()                                   # the critical loop; ends in Abort


def dwell(sim, seconds: float) -> None:
    """``mc_dwell``: synchronise, then ceil(20 P) slots of 50 ms, a check point in each."""
    if sim.state == "Check":
        return
    buffer_synchronize(sim)
    slots = int(np.ceil(np.float32(1000.0 / 50.0) * np.float32(seconds)))
    for _ in range(slots):
        sim._checkpoint()
        if sim._stop_evt.wait(0.05):
            raise Abort


def home(sim) -> None:
    """``mc_homing_cycle``: each cycle of ``homing_cycles``; silent throughout (no check point)."""
    spm = sim._spm()
    with sim._cv:
        sim.stepper.world_paused = True           # the world follows at the end, not phase by phase
    for axes in parse_homing_cycles(sim.quirks.homing_cycles):
        with sim._cv:
            phys = sim._phys_mm(sim.stepper.steps)
        cycle = homing_cycle(axes, phys, sim.settings, missing_switch=sim.quirks.missing_switch)
        for phase in cycle.phases:
            motion = phase.motion_s if sim.quirks.realtime else 0.0
            t0 = time.monotonic()
            while time.monotonic() - t0 < motion and not sim._exec_reset and not sim._stopped:
                sim._stop_evt.wait(min(0.01, motion - (time.monotonic() - t0)))
            travelled = phase.profile.s(min(time.monotonic() - t0, motion)) if sim.quirks.realtime \
                else phase.stop_mm
            travelled = min(travelled, phase.stop_mm)
            _homing_moved(sim, phase, phys, travelled, spm)
            phys = sim._phys_mm(sim.stepper.steps)
            if sim._exec_reset:
                with sim._cv:
                    sim._exec_alarm = 6
                sim._checkpoint()
            if sim.quirks.realtime:
                sim._stop_evt.wait(phase.debounce_s)
        if cycle.failure:
            with sim._cv:
                sim._exec_alarm = cycle.failure
                sim._mc_reset(time.monotonic())
            sim._checkpoint()
        with sim._cv:
            steps = list(sim.stepper.steps)
            for i, v in cycle.final_mm.items():
                steps[i] = steps_of([v], [spm[i]])[0]
                sim._offset_mm[i] = 0.0
            sim.stepper.set_position(steps, clip=True)
    sim._checkpoint()                                   # the one report for every '?' sent meanwhile
    with sim._cv:
        sim._sync_positions()
        sim.stepper.world_paused = False
        sim._cv.notify_all()
    deadline = time.monotonic() + 30.0                  # the world's carriage follows before the ok
    with sim._cv:
        while not sim.stepper.world_synced() and time.monotonic() < deadline and not sim._stopped:
            sim._cv.wait(0.01)


def _homing_moved(sim, phase, start_phys, travelled_mm: float, spm) -> None:
    """The counters and the carriage after ``travelled_mm`` of ``phase`` along its diagonal: the counters
    of the cycle's axes restart at 0 each phase (``sys_position[idx] = 0``); the carriage stops at a
    switch, or at the end of the travel."""
    with sim._cv:
        steps = list(sim.stepper.steps)
        per_axis = travelled_mm * phase.per_axis_scale
        for i, d in zip(phase.axes, phase.direction):
            counted = d * per_axis
            steps[i] = steps_of([counted], [spm[i]])[0]
            phys = start_phys[i] + counted
            phys = min(0.0, max(-float(sim.settings[130 + i]), phys))
            sim._offset_mm[i] = phys - float(np.float32(steps[i]) / np.float32(spm[i]))
        sim.stepper.set_position(steps, clip=True)
