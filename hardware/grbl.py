"""A small client for GRBL 1.1 gantry controllers over a serial port.

What it does: wake the controller with a soft reset and check the banner's
version; read ``$$`` settings; home (``$H``) where the machine is configured for
it, and unlock (``$X``) only when asked; make absolute moves in machine
coordinates (``G21 G90`` once, then ``G53 G1 X.. Y.. F..``) with the
send-and-wait protocol; poll ``?`` until the move has ended and return the
position reached.

The quirks of real firmware it handles:

* the boot banner may be gone before the port was opened: :meth:`connect` sends
  a soft reset (0x18) and waits for the banner it causes;
* lines end in ``\\n`` only;
* a status report right after a move's ``ok`` can still read Idle before the
  motion starts: a ``G4 P0`` (dwell 0) follows each move, and its ``ok``, which
  GRBL sends only once the planner is empty, marks the end of the motion;
* a ``?`` can go unanswered: it is re-sent after ``status_timeout_s``, at most
  ``status_retries`` times, then the client gives up with an error naming the port;
* ``ALARM:1`` / ``ALARM:2`` (hard / soft limit) block everything, even ``?``,
  until a soft reset, and the firmware throws away a reset that arrives before it
  has printed ``[MSG:Reset to continue]`` (it pauses 500 ms after every ``ALARM:N``
  and then clears any reset already received): the client waits for that message,
  then resets, re-sends the reset if no banner comes (a bounded number of times),
  and re-reads the position before anything else may move; the controller stays
  locked (Alarm) until it is homed or unlocked;
* every other alarm (ALARM:3 for a reset during motion, ALARM:6-10 for a failed
  homing) resets the firmware by itself after the pause: the client waits for that
  banner; ALARM:1, 3 and 6-10 mean the position is likely lost
  (:attr:`GrblClient.position_lost`) until the next successful homing;
* a reset sent while the controller is moving (the client connecting to a
  controller someone else left running) raises ALARM:3: :meth:`wake` keeps it in
  :attr:`GrblClient.wake_alarm` instead of dropping it;
* a report may give ``WPos`` rather than ``MPos``: the last ``WCO`` is kept and
  machine positions are MPos = WPos + WCO;
* a feed hold the client did not send (``Hold`` in a report while a move runs) is the operator's
  (a ``!`` from a pendant, a terminal or a hold button): with ``operator_hold="wait"`` the client
  waits for the resume (``~``: Run again) and carries on, or for a reset (a clear error, the
  position re-read), at most ``operator_hold_timeout_s``; with ``"stop"`` the move is abandoned.
  Either way it is said in :attr:`GrblClient.events`.

Moves are in machine coordinates [mm]. Every target is checked against the
client's soft limits before a single byte is written; the frame mapping from the
tank lives in :mod:`electrolocation.hardware.rig`.
"""

from __future__ import annotations

import math
import time

from electrolocation.hardware import grbl_protocol as gp
from electrolocation.hardware.grbl_errors import (OPERATOR_HOLD_MODES, POSITION_LOST_ALARMS, RESET_PROMPT,
                                                  GrblAlarm, GrblCommandError, GrblReset,
                                                  GrblVersionError, MoveEnded, SoftLimits)
from electrolocation.hardware.grbl_recovery import recover_from_alarm, wait_out_operator_hold
from electrolocation.hardware.link import (DeviceGone, LineLink, ProtocolError, ReplyTimeout, RigError, SoftLimitError,
                                           describe)


class GrblClient:
    """One GRBL 1.1 controller on one serial port.

    Args:
        url: port for ``serial.serial_for_url``.
        soft_limits: where moves may go [machine mm]; checked before anything is sent.
        baud: baud rate (GRBL 1.1 default 115200).
        reply_timeout_s: wait for ``ok``/``error`` of a plain command.
        status_timeout_s: wait for the answer to one ``?`` before re-sending it.
        status_retries: re-sends of an unanswered ``?`` before giving up.
        boot_timeout_s: wait for the banner after a soft reset.
        poll_s: interval between ``?`` while a move runs (GRBL asks for at most 5-10 Hz on real hardware).
        move_margin_s: added to the move's nominal duration to get its timeout.
        settle_s: after the banner, how long the line must stay quiet before the client goes on.
        alarm_timeout_s: after ``ALARM:N``, how long to wait for ``[MSG:Reset to continue]`` (critical
            alarms) or for the banner of the firmware's own reset (the others); the firmware pauses 500 ms.
        reset_tries: soft resets sent (each waiting ``boot_timeout_s`` for the banner) before giving up.
        operator_hold: a feed hold the client did not send, in mid-move: ``"wait"`` for the operator's
            resume or reset, ``"stop"`` the move with an error.
        operator_hold_timeout_s: how long ``"wait"`` waits for that resume before it gives up.
    """

    def __init__(self, url: str, *, soft_limits: SoftLimits, baud: int = 115200, reply_timeout_s: float = 2.0,
                 status_timeout_s: float = 0.25, status_retries: int = 4, boot_timeout_s: float = 2.5,
                 poll_s: float = 0.1, move_margin_s: float = 10.0, home_timeout_s: float = 120.0,
                 settle_s: float = 0.2, alarm_timeout_s: float = 2.0, reset_tries: int = 3,
                 operator_hold: str = "wait", operator_hold_timeout_s: float = 600.0):
        if operator_hold not in OPERATOR_HOLD_MODES:
            raise ValueError(f"operator_hold must be one of {OPERATOR_HOLD_MODES}, got {operator_hold!r}")
        self.url = url
        self.baud = baud
        self.soft_limits = soft_limits
        self.reply_timeout_s = reply_timeout_s
        self.status_timeout_s = status_timeout_s
        self.status_retries = int(status_retries)
        self.boot_timeout_s = boot_timeout_s
        self.poll_s = poll_s
        self.move_margin_s = move_margin_s
        self.home_timeout_s = home_timeout_s
        self.settle_s = settle_s
        self.alarm_timeout_s = alarm_timeout_s
        self.reset_tries = int(reset_tries)
        self.operator_hold = operator_hold
        self.operator_hold_timeout_s = float(operator_hold_timeout_s)
        self.events: list[str] = []            # what happened that a run's record should say (an operator's hold)
        self.in_motion = False                 # a move was sent and the controller has not been reset since
        self.link: LineLink | None = None
        self.welcome: gp.Welcome | None = None
        self.last_status: gp.Status | None = None
        self.wco_mm: tuple[float, ...] | None = None
        self.messages: list[str] = []          # push messages ([MSG:...] etc.), newest last
        self.needs_position = True             # after a reset, the position must be re-read first
        self.max_rates_mm_per_min: tuple = (None, None)   # $110, $111 once settings() has read them
        self.wake_alarm: int | None = None     # an ALARM:N the wake's reset raised (3: it cut a motion short)
        self.position_lost: str | None = None  # why the reported position is not to be trusted, until homed
        self._alarms_seen: list[int] = []
        self.modal_set = False

    # --- connection ----------------------------------------------------------

    def connect(self) -> gp.Welcome:
        """Open the port, wake GRBL with a soft reset, check it is 1.1, and read the state."""
        if self.link is None:
            self.link = LineLink(self.url, baud=self.baud, name="gantry controller")
        self.wake()
        self.status()
        return self.welcome

    def wake(self) -> gp.Welcome:
        """Soft-reset (0x18) and wait for the banner; one more reset if none comes.

        A controller that was moving answers the reset with ``ALARM:3`` (motion cut short) before
        its banner: that is kept in :attr:`wake_alarm` and the position is marked as lost."""
        self.require_link()
        self._alarms_seen = []
        welcome = self.reset_until_banner("soft reset (0x18)", tries=2)
        if welcome is None:
            raise ReplyTimeout(f"no GRBL banner within {self.boot_timeout_s:g} s of two soft resets "
                               "(is this a GRBL controller, at the right baud rate?)",
                               port=self.url, command="soft reset (0x18)")
        # A controller that was still booting when the port opened prints a second banner (its boot one
        # and the reset's, in either order): take every banner until the line has been quiet a moment.
        while True:
            later = self.await_banner(self.settle_s, "soft reset (0x18)")
            if later is None:
                break
            welcome = later
        if (welcome.major, welcome.minor) != (1, 1):
            raise GrblVersionError(f"this client speaks GRBL 1.1, the controller is Grbl {welcome.version}",
                                   port=self.url, command="soft reset (0x18)")
        self.welcome = welcome
        self.wake_alarm = self._alarms_seen[-1] if self._alarms_seen else None
        if self.wake_alarm is not None:
            self.note_alarm(self.wake_alarm)
        self.needs_position = True
        self.modal_set = False
        return welcome

    def note_alarm(self, code: int) -> None:
        if code in POSITION_LOST_ALARMS:
            self.position_lost = f"ALARM:{code}: {gp.alarm_meaning(code)}"

    def await_banner(self, timeout_s: float, command: str) -> gp.Welcome | None:
        """Read until the banner (None if it does not come within ``timeout_s``). Alarms on the way are
        noted; a ``[MSG:Reset to continue]`` means the controller now waits for a reset, so one is sent
        (and the wait extended by ``boot_timeout_s``), at most ``reset_tries`` times."""
        end = time.monotonic() + timeout_s
        prompts = 0
        while True:
            line = self.link.read_line(end - time.monotonic(), command=command)
            if line is None:
                return None
            try:
                msg = gp.parse_line(line)
            except gp.GrblParseError:
                continue  # boot noise (bootloader bytes at the wrong baud) before the banner
            if isinstance(msg, gp.Welcome):
                return msg
            if isinstance(msg, gp.Alarm):
                self._alarms_seen.append(msg.code)
            elif isinstance(msg, gp.Feedback):
                self.messages.append(f"[{msg.kind}:{msg.text}]")
                if msg.text == RESET_PROMPT and prompts < self.reset_tries:
                    prompts += 1
                    self.link.write(gp.SOFT_RESET, command=command)
                    end = max(end, time.monotonic() + self.boot_timeout_s)

    def reset_until_banner(self, command: str, *, tries: int) -> gp.Welcome | None:
        """Soft resets until a banner comes, at most ``tries``, each waiting ``boot_timeout_s``."""
        for _ in range(max(1, tries)):
            self.link.write(gp.SOFT_RESET, command=command)
            welcome = self.await_banner(self.boot_timeout_s, command)
            if welcome is not None:
                return welcome
        return None

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
            self.link = None

    def require_link(self) -> LineLink:
        if self.link is None:
            raise RigError("the gantry controller is not connected (call connect())", port=self.url)
        return self.link

    # --- reading lines ---------------------------------------------------------

    def parse_reply(self, line: bytes, command: str):
        try:
            msg = gp.parse_line(line)
        except gp.GrblParseError as exc:
            raise ProtocolError(f"unexpected reply from the gantry controller ({exc})", port=self.url,
                                command=command, reply=describe(line)) from None
        if isinstance(msg, gp.Status):
            if msg.wco_mm is not None:
                self.wco_mm = msg.wco_mm
            self.last_status = msg
        elif isinstance(msg, gp.Feedback):
            self.messages.append(f"[{msg.kind}:{msg.text}]")
        elif isinstance(msg, gp.Alarm):
            self._on_alarm(msg.code, command)  # raises
        elif isinstance(msg, gp.Welcome):
            self.needs_position = True
            self.modal_set = False
            raise GrblReset("the gantry controller reset itself unexpectedly (banner in mid-command)",
                           port=self.url, command=command, reply=describe(line))
        return msg

    def _on_alarm(self, code: int, command: str):
        """``ALARM:N``: :func:`~electrolocation.hardware.grbl_recovery.recover_from_alarm` (raises GrblAlarm)."""
        recover_from_alarm(self, code, command)

    # --- commands ----------------------------------------------------------------

    def command(self, line: str, *, timeout_s: float | None = None) -> list:
        """Send one line and wait for ``ok``; return the messages that came before it.

        Raises GrblCommandError on ``error:N``, GrblAlarm on ``ALARM:N``, ReplyTimeout if
        neither comes within ``timeout_s`` (default ``reply_timeout_s``).
        """
        link = self.require_link()
        timeout_s = self.reply_timeout_s if timeout_s is None else timeout_s
        link.write_line(line)
        got = []
        end = time.monotonic() + timeout_s
        while True:
            raw = link.read_line(end - time.monotonic(), command=line)
            if raw is None:
                raise ReplyTimeout(f"no reply from the gantry controller within {timeout_s:g} s",
                                   port=self.url, command=line)
            msg = self.parse_reply(raw, line)
            if isinstance(msg, gp.Ok):
                self._note_setting(line)
                return got
            if isinstance(msg, gp.Error):
                raise GrblCommandError(msg.code, port=self.url, command=line)
            if not isinstance(msg, gp.Blank):
                got.append(msg)

    def _note_setting(self, line: str) -> None:
        """A max rate set with ``$110=...`` / ``$111=...`` (and accepted) replaces the one kept;
        after ``$RST=...`` (settings restored to defaults) they are read again."""
        key, sep, value = (part.strip() for part in line.partition("="))
        if sep and key.upper() == "$RST":
            # GRBL resets itself after $RST=: bytes sent before its banner are thrown away
            self.max_rates_mm_per_min = (None, None)
            self.needs_position = True
            self.modal_set = False
            try:
                if self.await_banner(self.boot_timeout_s, line) is not None:
                    self.settings()
            except RigError:
                pass                       # not known: a move's time-out is then the feed's
        elif sep and key in ("$110", "$111"):
            try:
                rate = float(value)
            except ValueError:
                return
            rates = list(self.max_rates_mm_per_min)
            rates[key == "$111"] = rate
            self.max_rates_mm_per_min = tuple(rates)

    def settings(self) -> dict[int, float]:
        """The ``$$`` settings, number -> value. The max rates ($110, $111) are kept: a move's
        time-out allows for GRBL moving slower than the feed asked for."""
        s = {m.number: m.value for m in self.command("$$") if isinstance(m, gp.Setting)}
        self.max_rates_mm_per_min = (s.get(110), s.get(111))
        return s

    def status(self) -> gp.Status:
        """Ask ``?`` and return the report; re-send after ``status_timeout_s``, a bounded number of times."""
        link = self.require_link()
        for _ in range(self.status_retries + 1):
            link.write(gp.STATUS_QUERY, command="?")
            end = time.monotonic() + self.status_timeout_s
            while True:
                raw = link.read_line(end - time.monotonic(), command="?")
                if raw is None:
                    break
                msg = self.parse_reply(raw, "?")
                if isinstance(msg, gp.Status):
                    return msg
        raise ReplyTimeout(f"no status report after {self.status_retries + 1} tries of "
                           f"{self.status_timeout_s:g} s", port=self.url, command="?")

    def position_mm(self) -> tuple[float, float]:
        """(x, y) machine position [mm], read now. Clears the re-read-needed flag."""
        for _ in range(32):  # WPos reports: GRBL refreshes WCO at least every 30 reports
            st = self.status()
            pos = st.machine_mm(self.wco_mm)
            if pos is not None:
                self.needs_position = False
                return float(pos[0]), float(pos[1])
        raise ProtocolError("status reports give WPos but no WCO offset came in 32 reports; "
                            "set $10=1 to report MPos", port=self.url, command="?")

    def home(self) -> tuple[float, float]:
        """Run the homing cycle ``$H``; only if the controller has homing enabled ($22=1)."""
        s = self.settings()
        if int(s.get(22, 0)) & 1 == 0:
            raise RigError("homing is not enabled on this controller ($22=0); set $22=1 with limit switches "
                           "fitted, or set home = false in the rig config", port=self.url, command="$H")
        try:
            self.command("$H", timeout_s=self.home_timeout_s)
        except BaseException:
            self.abort()
            raise
        self.modal_set = False
        self.position_lost = None
        return self.position_mm()

    def unlock(self) -> None:
        """``$X``: leave the Alarm state without homing. Only on the user's request."""
        self.command("$X")
        self.needs_position = True

    # --- moving ---------------------------------------------------------------------

    def check_target(self, x_mm: float, y_mm: float) -> None:
        """Raise SoftLimitError if (x, y) is not finite or outside the soft limits."""
        if not (math.isfinite(x_mm) and math.isfinite(y_mm)) or not self.soft_limits.contains(x_mm, y_mm):
            raise SoftLimitError(f"{self.url}: move target ({x_mm!r}, {y_mm!r}) mm is outside the soft limits "
                                 f"{self.soft_limits}; nothing was sent")

    def move_to(self, x_mm: float, y_mm: float, *, feed_mm_per_min: float) -> tuple[float, float]:
        """Move to machine (x, y) [mm] at the feed rate, wait until the motion has ended,
        and return the position reached [mm] as the controller reports it.

        The target is checked against the soft limits before anything is written. On any
        error, or Ctrl-C, the controller gets a feed hold and a reset before the exception
        propagates.
        """
        x_mm, y_mm = float(x_mm), float(y_mm)
        self.check_target(x_mm, y_mm)
        if not (math.isfinite(feed_mm_per_min) and feed_mm_per_min > 0):
            raise ValueError(f"feed rate must be > 0 mm/min, got {feed_mm_per_min!r}")
        self.require_link()
        line = f"G53 G1 X{x_mm:.3f} Y{y_mm:.3f} F{feed_mm_per_min:.0f}"
        self.in_motion = False
        try:
            if self.needs_position:
                self.position_mm()
            if self.last_status is not None and self.last_status.state == "Alarm":
                raise GrblAlarm(None, port=self.url, command=line,
                                detail="; home ($H) or unlock ($X) before moving")
            start = self.last_status.machine_mm(self.wco_mm) if self.last_status else None
            if start:
                expected_s = gp.travel_time_s(start, (x_mm, y_mm), feed_mm_per_min, *self.max_rates_mm_per_min)
            else:                                                     # position unknown: 1 m at worst
                expected_s = 60.0 * 1000.0 / min([feed_mm_per_min] + [r for r in self.max_rates_mm_per_min if r])
            if not self.modal_set:
                self.command("G21 G90")
                self.modal_set = True
            self.in_motion = True
            self.command(line)
            self._wait_motion_end(line, timeout_s=expected_s * 1.5 + self.move_margin_s, target_mm=(x_mm, y_mm))
            reached = self.position_mm()
            for _ in range(3):    # a report made before the dwell's ok may come in after it: ask again
                if self.last_status.state != "Run":
                    break
                time.sleep(self.poll_s)
                reached = self.position_mm()
            if self.last_status.state != "Idle":
                raise RigError(f"the move ended in state {self.last_status.state}, not Idle", port=self.url,
                               command=line)
            self.in_motion = False
            return reached
        except BaseException:
            if self.in_motion:         # not after a refusal (nothing sent) or a reset that ended the move already
                self.abort()
            else:
                self.needs_position = True
            self.in_motion = False
            raise

    def _wait_motion_end(self, move_line: str, *, timeout_s: float, target_mm=None) -> None:
        """Send ``G4 P0`` and poll ``?`` until its ``ok``: GRBL answers a dwell only once motion has ended."""
        link = self.require_link()
        link.write_line("G4 P0")
        command = f"G4 P0 after {move_line}"
        end = time.monotonic() + timeout_s
        unanswered = 0
        while True:
            if time.monotonic() > end:
                raise ReplyTimeout(f"the move did not end within {timeout_s:.1f} s", port=self.url, command=command)
            link.write(gp.STATUS_QUERY, command="?")
            sent = time.monotonic()
            answered = False
            while True:
                # Before the answer: wait up to status_timeout_s. After it: keep listening until the
                # next poll is due, so the dwell's ok ends the wait as soon as it comes.
                until = sent + (max(self.poll_s, 1e-3) if answered else self.status_timeout_s)
                raw = link.read_line(until - time.monotonic(), command=command)
                if raw is None:
                    break
                msg = self.parse_reply(raw, command)
                if isinstance(msg, gp.Ok):
                    return
                if isinstance(msg, gp.Error):
                    raise GrblCommandError(msg.code, port=self.url, command=command)
                if isinstance(msg, gp.Status):
                    answered = True
                    if msg.state == "Alarm":
                        raise GrblAlarm(None, port=self.url, command=command, detail=" during the move")
                    if msg.state in ("Hold", "Door"):
                        # the client sends no '!' while it waits: this hold is the operator's
                        try:
                            held_s = self._operator_hold(msg, command, target_mm)
                        except MoveEnded:
                            return
                        end += held_s                           # the hold's time is not the move's
                        answered = True
                        break
            unanswered = 0 if answered else unanswered + 1
            if unanswered > self.status_retries:
                raise ReplyTimeout(f"the gantry controller stopped answering: {unanswered} status queries "
                                   "unanswered during a move", port=self.url, command=command)

    def _operator_hold(self, report: gp.Status, command: str, target_mm) -> float:
        """A hold the client did not send, in mid-move (:mod:`~electrolocation.hardware.grbl_recovery`)."""
        return wait_out_operator_hold(self, report, command, target_mm)

    def abort(self) -> None:
        """Feed hold (``!``), wait briefly for the hold to complete, then soft reset. Best effort:
        never raises, since it runs while another exception is on its way out."""
        link = self.link
        if link is None:
            return
        try:
            link.write(gp.FEED_HOLD, command="feed hold (!)")
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                link.write(gp.STATUS_QUERY, command="?")
                raw = link.read_line(min(0.1, self.status_timeout_s), command="?")
                if raw is None:
                    continue
                try:
                    msg = gp.parse_line(raw)
                except gp.GrblParseError:
                    continue
                if isinstance(msg, gp.Status) and ((msg.state == "Hold" and msg.substate == 0)
                                                   or msg.state in ("Idle", "Alarm")):
                    break
            self._alarms_seen = []
            link.write(gp.SOFT_RESET, command="soft reset (0x18)")
            self.await_banner(min(self.boot_timeout_s, 1.0) + self.alarm_timeout_s, "soft reset (0x18)")
            for code in self._alarms_seen:          # ALARM:3: the reset stopped a motion dead
                self.note_alarm(code)
            link.drain(quiet_s=0.05, max_s=0.3)
        except (RigError, OSError):
            pass
        finally:
            self.needs_position = True
            self.modal_set = False


__all__ = ["GrblClient", "GrblCommandError", "GrblAlarm", "GrblVersionError", "SoftLimits", "DeviceGone",
           "ReplyTimeout", "ProtocolError", "RigError", "SoftLimitError"]
