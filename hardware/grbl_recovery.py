"""The GRBL client when the controller stops a move the client did not ask it to stop: an alarm, or the
operator's feed hold.

**Alarms** (:func:`recover_from_alarm`). After ``ALARM:1``/``ALARM:2`` GRBL pauses ~500 ms, prints
``[MSG:Reset to continue]`` and only then listens for a reset (one sent earlier is thrown away): the
client waits for the message, then resets, re-sending the reset while no banner comes. Any other
alarm: GRBL resets itself after the pause, and the client waits for that banner. Then the position is
re-read, and a :class:`~electrolocation.hardware.grbl_errors.GrblAlarm` says where the carriage is.

**The operator's hold** (:func:`wait_out_operator_hold`).
A ``!`` from a pendant, a terminal or a hold button (or a safety door) stops the carriage while the
client waits for a move's end. With ``operator_hold = "wait"`` the client waits for the resume (``~``:
Run again) and carries on, or for a reset (a clear error, the position re-read), at most
``operator_hold_timeout_s``; with ``"stop"`` the move is abandoned. Either way it is said in the
client's ``events``.

Functions of the :class:`~electrolocation.hardware.grbl.GrblClient`, through its public reading
primitives (``require_link``, ``parse_reply``, ``await_banner``, ``reset_until_banner``, ``status``).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from electrolocation.hardware import grbl_protocol as gp
from electrolocation.hardware.grbl_errors import (CRITICAL_ALARMS, ON_TARGET_MM, POSITION_LOST_ALARMS, RESET_PROMPT,
                                                  GrblAlarm, GrblCommandError, GrblReset, MoveEnded)
from electrolocation.hardware.link import RigError

if TYPE_CHECKING:                      # for the annotation only: the client imports this module
    from electrolocation.hardware.grbl import GrblClient


def recover_from_alarm(client: "GrblClient", code: int, command: str):
    """Handle ``ALARM:N``: see the controller through its reset, re-read the position, raise.

    ALARM:1/2: GRBL pauses ~500 ms, prints ``[MSG:Reset to continue]`` and only then listens for a
    reset (one sent earlier is thrown away): wait for the message, then reset, re-sending the
    reset while no banner comes. Any other alarm: GRBL resets itself after the pause; wait for
    the banner. The pending line's ``ok``, which comes after the reset, is passed over."""
    detail = ""
    what = "soft reset (0x18) after ALARM"
    client.note_alarm(code)
    try:
        if code in CRITICAL_ALARMS:
            prompted = await_reset_prompt(client, client.alarm_timeout_s, what)
            welcome = client.reset_until_banner(what, tries=client.reset_tries)
            if welcome is None:
                seen = "" if prompted else f" ([MSG:{RESET_PROMPT}] did not come within {client.alarm_timeout_s:g} s)"
                detail = f"; no banner after {client.reset_tries} soft resets{seen}"
        else:
            welcome = client.await_banner(client.alarm_timeout_s + client.boot_timeout_s, what)
            if welcome is None:
                detail = "; the controller did not reset itself after the alarm (no banner)"
        if welcome is not None:
            client.in_motion = False                 # the controller was reset: nothing moves now
            client.needs_position = True
            client.modal_set = False
            xy = client.position_mm()
            state = client.last_status.state if client.last_status else "unknown"
            lost = " (likely wrong: the motion was stopped dead)" if code in POSITION_LOST_ALARMS else ""
            detail = (f"; the controller was reset and its position re-read: ({xy[0]:.3f}, {xy[1]:.3f}) mm{lost}; "
                      f"it is locked ({state}) until you home it ($H, home = true in the rig config) "
                      "or unlock it ($X, unlock = true)")
    except RigError as exc:
        detail = f"; recovery after the alarm failed: {exc}"
    raise GrblAlarm(code, port=client.url, command=command, detail=detail)


def await_reset_prompt(client: "GrblClient", timeout_s: float, command: str) -> bool:
    """After ALARM:1/2: read until ``[MSG:Reset to continue]`` (True) or ``timeout_s`` (False)."""
    end = time.monotonic() + timeout_s
    while True:
        line = client.link.read_line(end - time.monotonic(), command=command)
        if line is None:
            return False
        try:
            msg = gp.parse_line(line)
        except gp.GrblParseError:
            continue
        if isinstance(msg, gp.Feedback):
            client.messages.append(f"[{msg.kind}:{msg.text}]")
            if msg.text == RESET_PROMPT:
                return True


def wait_out_operator_hold(client: "GrblClient", report: gp.Status, command: str, target_mm) -> float:
    """A hold (or a safety door) the client did not ask for, in mid-move: stop (``operator_hold =
    "stop"``), or wait for the operator's resume and return how long the hold lasted. A reset
    during the hold (the banner, or the dwell's ``ok`` with the carriage short of the target) and
    a hold longer than ``operator_hold_timeout_s`` raise, with the position re-read after a reset."""
    link = client.require_link()
    t0 = time.monotonic()
    pos = report.machine_mm(client.wco_mm)
    where = f" at ({pos[0]:.3f}, {pos[1]:.3f}) mm" if pos else ""
    word = "feed hold" if report.state == "Hold" else "safety door"
    if client.operator_hold == "stop":
        client.events.append(f"{client.url}: the operator's {word}{where} stopped the move (operator_hold = \"stop\")")
        raise RigError(f"the move was stopped: controller in {report.state} state (a {word} the client did not "
                       "send; operator_hold = \"stop\")", port=client.url, command=command)
    client.events.append(f"{client.url}: {word} by the operator{where}: waiting for a resume (~) or a reset, "
                       f"at most {client.operator_hold_timeout_s:g} s")

    def reset_by_operator(seen: str):
        client.in_motion = False
        client.needs_position = True
        client.modal_set = False
        if seen != "banner":
            client.await_banner(client.boot_timeout_s, command)
        try:
            xy = client.position_mm()
            at = f"; the position was re-read: ({xy[0]:.3f}, {xy[1]:.3f}) mm"
        except RigError as exc:
            at = f"; the position could not be re-read: {exc}"
        client.events.append(f"{client.url}: the operator reset the controller during the {word}{at}")
        return RigError(f"the controller was reset during the operator's {word} after "
                        f"{time.monotonic() - t0:.1f} s: the move was abandoned{at}", port=client.url,
                        command=command)

    while True:
        if time.monotonic() - t0 > client.operator_hold_timeout_s:
            client.events.append(f"{client.url}: no resume within {client.operator_hold_timeout_s:g} s of the "
                               f"operator's {word}: the move is abandoned")
            raise RigError(f"the operator's {word} lasted more than operator_hold_timeout_s = "
                           f"{client.operator_hold_timeout_s:g} s with no resume (~); the move was abandoned",
                           port=client.url, command=command)
        link.write(gp.STATUS_QUERY, command="?")
        sent = time.monotonic()
        while True:
            raw = link.read_line(sent + max(client.poll_s, 0.05) - time.monotonic(), command=command)
            if raw is None:
                break
            try:
                msg = client.parse_reply(raw, command)
            except GrblAlarm:
                client.in_motion = False              # _on_alarm has reset it and re-read the position
                client.events.append(f"{client.url}: the controller raised an alarm during the operator's {word}")
                raise
            except GrblReset:                       # the banner: the operator reset it
                raise reset_by_operator("banner") from None
            if isinstance(msg, gp.Error):
                raise GrblCommandError(msg.code, port=client.url, command=command)
            if isinstance(msg, gp.Ok):              # the dwell ended: the move ran out, or a reset cut it
                try:
                    st = client.status()
                except GrblReset:
                    raise reset_by_operator("banner") from None
                here = st.machine_mm(client.wco_mm)
                # on target: within the client's 3 decimals and the controller's whole steps; a hold
                # decelerates over far more than that, so a carriage held and reset is short of it
                if (st.state == "Idle" and target_mm is not None and here is not None
                        and max(abs(here[0] - target_mm[0]), abs(here[1] - target_mm[1])) <= ON_TARGET_MM):
                    client.events.append(f"{client.url}: the move ended on target after the operator's {word} "
                                       f"({time.monotonic() - t0:.1f} s)")
                    raise MoveEnded
                raise reset_by_operator("ok")
            if isinstance(msg, gp.Status):
                if msg.state == "Alarm":
                    client.in_motion = False
                    raise GrblAlarm(None, port=client.url, command=command, detail=f" during the operator's {word}")
                if msg.state not in ("Hold", "Door"):
                    held = time.monotonic() - t0
                    client.events.append(f"{client.url}: resumed after the operator's {word} ({held:.1f} s); "
                                       "the move carries on")
                    return held
