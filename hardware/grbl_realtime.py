"""The simulated controller's real-time commands and check points (``protocol.c``'s
``protocol_execute_realtime``, ``protocol_exec_rt_system``, ``protocol_exec_rt_suspend``,
``motion_control.c``'s ``mc_reset``, ``report.c``'s status report).

Functions of a :class:`~electrolocation.hardware.grbl_state.GrblState`. The main program calls
:func:`checkpoint` wherever the firmware calls ``protocol_execute_realtime``: there the flags the
receive interrupt set are serviced (an alarm printed and waited out, a reset turned into
:class:`Abort`, a status report printed, a hold or a cycle start carried out), and a suspended
program (a hold, a jog being cancelled, sleep) waits.
"""

from __future__ import annotations

import time

from electrolocation.hardware import grbl_format as fmt
from electrolocation.hardware.grbl_state import HOLD_COMPLETE, JOG_CANCEL, MOTION_CANCEL, RX_BUFFER_SIZE, GrblState
from electrolocation.hardware.grbl_stepper import PLANNER_BLOCKS


class Abort(Exception):
    """``sys.abort``: a reset was serviced; unwind to the re-initialisation."""


# --- resets and alarms (called from the receive interrupt, the stepper and the main program) ------------------

def mc_reset(g: GrblState, now: float) -> None:
    """``mc_reset``: only the first reset counts; motion is killed at once (ALARM:3, or 6 in homing). Under ``g.cv``."""
    if g.exec_reset:
        return
    g.exec_reset = True
    st = g.stepper
    if g.machine_state in ("Run", "Home", "Jog") or g.step_control_hold or st.leg is not None:
        if g.machine_state == "Home":
            if not g.exec_alarm:
                g.exec_alarm = 6
        else:
            g.exec_alarm = 3
            # st_go_idle, called from mc_reset inside the serial interrupt: with an alarm set it
            # waits the $1 step-idle delay (even $1 = 255: the alarm forces it), not in homing.
            # Nothing else runs meanwhile, so ALARM:3 comes $1 ms after the reset (25.8 ms measured
            # on the firmware with $1 = 25). Realtime only, as every other motion delay.
            if g.quirks.realtime:
                g.mcu_blocked_until = now + int(g.settings[1]) / 1000.0
        st.kill(now)
    g.cv.notify_all()


def raise_alarm(g: GrblState, code: int, now: float) -> None:
    """A limit (or an injected fault) from the stepper: reset, then the alarm's own code (the last writer wins)."""
    mc_reset(g, now)
    g.stepper.kill(now)
    g.exec_alarm = code
    g.cv.notify_all()


# --- the check points --------------------------------------------------------------------------------------

def checkpoint(g: GrblState) -> None:
    """``protocol_execute_realtime``."""
    rt_system(g)
    if g.suspend:
        rt_suspend(g)


def auto_cycle_start(g: GrblState) -> None:
    """``protocol_auto_cycle_start``: queued motion starts (after the quirk's idle delay)."""
    with g.cv:
        q = g.stepper.queue
        if q and time.monotonic() - q[0][1] >= g.quirks.idle_before_motion_s:
            g.rt_flags.add("cycle_start")


def wait(g: GrblState, timeout_s: float) -> None:
    """Sleep until something happens (a flag, a reset, an alarm) or ``timeout_s`` has passed."""
    with g.cv:
        if not g.rt_flags and not g.exec_reset and not g.exec_alarm:
            g.cv.wait(timeout_s)


def step_idle_delay(g: GrblState) -> None:
    """``st_go_idle``'s ``$1`` ms (realtime only; ``$1=255`` keeps the motors on without a delay)."""
    if g.quirks.realtime and int(g.settings[1]) != 255:
        g.stop_evt.wait(int(g.settings[1]) / 1000.0)


def rt_system(g: GrblState) -> None:
    """``protocol_exec_rt_system``: alarms, reset, status report, hold, cycle start and stop."""
    while True:
        with g.cv:           # the alarm and the reset read together: an alarm raised with its reset
            # must not slip between the two; and nothing runs while an interrupt waits ($1 delays)
            while (g.mcu_blocked or time.monotonic() < g.mcu_blocked_until) and not g.stopped:
                g.cv.wait(0.005)
            alarm = g.exec_alarm
            if alarm:
                g.machine_state = "Alarm"
            else:
                if g.exec_reset or g.stopped:
                    raise Abort
                flags = set(g.rt_flags)
                g.rt_flags.clear()
                break
        g.out(f"ALARM:{alarm}")
        g.stop_evt.wait(g.quirks.alarm_pause_s)       # nothing else runs; a reset now is lost
        if alarm in (1, 2):
            # The firmware queues the message for its serial port and clears the reset flag at once:
            # the flag is clear long before the host can read the message, so a reset sent in answer
            # to it is always heard. Clearing it first here keeps that: printing first would lose a
            # reset that arrives (on a loaded machine) between the print and the clear.
            with g.cv:
                g.exec_reset = False                      # "Disable any existing reset"
                g.blocked = True
            g.out(f"[MSG:{fmt.MESSAGES['reset']}]")
            with g.cv:
                while not g.exec_reset and not g.stopped:
                    g.cv.wait(0.05)
                g.blocked = False
        with g.cv:
            g.exec_alarm = 0
    if "status" in flags:
        g.out(status_report(g))
    with g.cv:
        rt_state_machine(g, flags)


def _rt_hold(g: GrblState, flags: set) -> None:
    """A feed hold, a motion cancel (jog cancel) or sleep: stop the motion, set the suspend bits."""
    st = g.stepper
    if g.machine_state not in ("Alarm", "Check"):
        if g.machine_state in ("Run", "Jog") and not g.suspend & (MOTION_CANCEL | JOG_CANCEL):
            st.hold(time.monotonic())
            g.step_control_hold = True
            if g.machine_state == "Jog" and "sleep" not in flags:
                g.suspend |= JOG_CANCEL
        if g.machine_state == "Idle":
            g.suspend = HOLD_COMPLETE
        if "motion_cancel" in flags and g.machine_state != "Jog":
            g.suspend |= MOTION_CANCEL
        if "hold" in flags and g.machine_state not in ("Jog", "Sleep"):
            g.machine_state = "Hold"
    if "sleep" in flags:
        if g.machine_state == "Alarm":
            g.suspend |= HOLD_COMPLETE
        g.machine_state = "Sleep"


def rt_state_machine(g: GrblState, flags: set) -> None:
    """The state changes of ``protocol_exec_rt_system`` for the flags taken (under ``g.cv``)."""
    st = g.stepper
    if flags & {"motion_cancel", "hold", "sleep"}:
        _rt_hold(g, flags)
    if "cycle_start" in flags and not flags & {"motion_cancel", "hold"}:
        if g.machine_state == "Idle" or (g.machine_state == "Hold" and g.suspend & HOLD_COMPLETE):
            g.step_control_hold = False
            if st.queue and not g.suspend & MOTION_CANCEL:
                g.suspend, g.machine_state = 0, "Run"
                st.start()
            else:
                g.suspend, g.machine_state = 0, "Idle"
    if "cycle_stop" in flags:
        if g.machine_state in ("Hold", "Sleep") and not g.soft_limit and not g.suspend & JOG_CANCEL:
            if g.step_control_hold:
                g.suspend |= HOLD_COMPLETE
            g.step_control_hold = False
        else:
            if g.suspend & JOG_CANCEL:
                g.step_control_hold = False
                st.flush()
                g.sync_positions()
            g.suspend, g.machine_state = 0, "Idle"


def rt_suspend(g: GrblState) -> None:
    """``protocol_exec_rt_suspend``: held (Hold:0, a jog being cancelled, sleep) until resumed or reset."""
    slept = False
    while g.suspend and not g.stopped:
        if g.machine_state == "Sleep" and not slept:
            g.out(f"[MSG:{fmt.MESSAGES['sleep']}]")
            slept = True
        rt_system(g)
        with g.cv:
            if g.suspend and not g.rt_flags and not g.exec_reset:
                g.cv.wait(0.02)


# --- the status report ---------------------------------------------------------------------------------------

def state_word(g: GrblState) -> str:
    """The report's state (``Hold:0``/``Hold:1``, a cancelled jog still ``Jog``, the quirk's stale ``Run``)."""
    if g.machine_state == "Hold":
        if g.suspend & JOG_CANCEL:
            return "Jog"
        return "Hold:0" if g.suspend & HOLD_COMPLETE else "Hold:1"
    if g.machine_state == "Idle" and g.stale_run > 0:
        g.stale_run -= 1
        return "Run"
    return g.machine_state


def status_report(g: GrblState) -> str:
    """One status report, as ``report_realtime_status`` makes it now (advances the WCO/Ov counters)."""
    with g.lock:
        now = time.monotonic()
        st = g.stepper
        p = g.parser
        accessories = {1: "S", 2: "C"}.get(p.modal.spindle, "") + ("F" if p.modal.coolant else "")
        return fmt.status_report(
            state=state_word(g), mpos_mm=st.position_mm(now), wco_mm=p.wco(), settings=g.settings,
            counters=g.counters, feed_mm_per_min=st.speed_now(now) * 60.0, spindle_rpm=g.spindle_rpm,
            planner_free=PLANNER_BLOCKS - len(st.queue), rx_free=RX_BUFFER_SIZE - g.rx_used(),
            accessories=accessories)
