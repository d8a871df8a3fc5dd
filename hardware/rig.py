"""``RigBackend``: the physical rig (GRBL gantry + sensor board) as an estimator backend.

It satisfies :class:`electrolocation.estimator.backend.Backend`, so the estimator runs on it
unchanged. Positions are the carriage centre in the tank frame [m]; the rig
config maps them to machine coordinates. Every commanded position is checked
twice before a byte is written: against the run's workspace (``limits``,
WorkspaceError) and, in machine coordinates, against the soft limits
(SoftLimitError, in :class:`electrolocation.hardware.grbl.GrblClient`).

On any error or Ctrl-C inside a move or a measurement, the gantry gets a feed
hold and a soft reset (if it still answers) before the exception propagates;
``with RigBackend(...) as rig:`` does the same for errors anywhere in the run.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from electrolocation.estimator.backend import BackendBookkeeping, Measurement, check_limits
from electrolocation.hardware.board import BoardClient
from electrolocation.hardware.config import RigConfig, load_rig_config
from electrolocation.hardware.grbl import GrblClient
from electrolocation.hardware.link import RigError
from electrolocation.models.scene import Box, Scene


def _intersect(a: Box, b: Box) -> Box | None:
    x0, x1 = max(a.x_min_m, b.x_min_m), min(a.x_max_m, b.x_max_m)
    y0, y1 = max(a.y_min_m, b.y_min_m), min(a.y_max_m, b.y_max_m)
    return Box(x0, x1, y0, y1) if x0 < x1 and y0 < y1 else None


class RigBackend(BackendBookkeeping):
    """The rig described by ``config``.

    Args:
        config: ports, frame, workspace, soft limits, feed rate.
        scene: if given, the run's limits are the scene's workspace cut to the rig's.
        limits: the run's limits in the tank frame [m], instead of the scene's workspace
            (the image survey asks for its survey box); also cut to the rig's.
        connect: open and prepare both devices now (wake, check versions, home or check lock).
    """

    simulated = False            # a real world (or the virtual rig, which stands in for one): no truth known

    def __init__(self, config: RigConfig, *, scene: Scene | None = None, limits: Box | None = None,
                 connect: bool = True):
        self.config = config
        lim = config.limits
        want = limits if limits is not None else (scene.workspace if scene is not None else None)
        if want is not None:
            cut = _intersect(lim, want)
            if cut is None:
                raise RigError(f"{config.source}: the run's workspace and the rig's [workspace] do not overlap "
                               f"(check [frame] tank_origin_machine_mm)")
            if not np.allclose([cut.x_min_m, cut.x_max_m, cut.y_min_m, cut.y_max_m],
                               [want.x_min_m, want.x_max_m, want.y_min_m, want.y_max_m], atol=1e-6):
                print(f"electrolocate: warning: {config.source}: the rig's workspace cuts the run's; "
                      f"the run is confined to x [{cut.x_min_m*1e3:g}, {cut.x_max_m*1e3:g}] mm, "
                      f"y [{cut.y_min_m*1e3:g}, {cut.y_max_m*1e3:g}] mm", file=sys.stderr)
            lim = cut
        self._limits = lim
        c = config
        self.gantry = GrblClient(c.gantry.port, soft_limits=c.soft_limits, baud=c.gantry.baud,
                                 reply_timeout_s=c.reply_timeout_s, status_timeout_s=c.status_timeout_s,
                                 status_retries=c.status_retries, boot_timeout_s=c.boot_timeout_s,
                                 operator_hold=c.operator_hold, operator_hold_timeout_s=c.operator_hold_timeout_s)
        self.board = BoardClient(c.board.port, baud=c.board.baud, timeout_s=c.board_timeout_s,
                                 retries=c.board_retries)
        self._t0 = time.monotonic()
        self._move_s = 0.0
        self._measure_s = 0.0
        self._pos = np.full(2, np.nan)
        self.settings: dict[int, float] = {}
        self.warnings: list[str] = []       # what connect() found doubtful but not wrong
        self.notes: list[str] = []          # what connect() did (homed, unlocked, skipped homing)
        if connect:
            self.connect()

    # --- setup -----------------------------------------------------------------

    def connect(self) -> None:
        """Wake the controller, read its settings, home it or check the lock (see :func:`homing_needed`),
        then connect the board. What was found doubtful goes to ``warnings``, what was done to ``notes``."""
        try:
            g = self.gantry
            g.connect()
            s = self.settings = g.settings()
            if int(s.get(13, 0)):
                raise RigError("the controller reports inches ($13=1); set $13=0", port=g.url)
            self.warnings = feed_warnings(self.config, s)
            cut_short = g.wake_alarm is not None
            busy = (f"{g.url}: the controller was busy when connected: the soft reset raised "
                    f"ALARM:{g.wake_alarm} ({g.position_lost or 'see GRBL alarm codes'})")
            state = g.last_status.state if g.last_status is not None else "unknown"
            reason = homing_needed(self.config.home, s, state)
            if cut_short and not reason:
                self.warnings.append(f"{busy}; its position is unknown until it is homed")
            if reason:
                t = time.monotonic()
                g.home()
                self.notes.append(f"homed ($H, {time.monotonic() - t:.1f} s): {reason}")
                if cut_short:                    # what is true at the end: homed, so the position is known
                    self.warnings.append(f"{busy}; homed since, so its position is known again")
            elif g.last_status is not None and g.last_status.state == "Alarm":
                if not self.config.unlock:
                    why = " after the reset cut a motion short (ALARM:3)" if cut_short else ""
                    raise RigError(f"the controller is locked in the Alarm state{why}; home it (home = true or "
                                   "\"once\", needs $22=1) or, if you know its position is right, set unlock = true in "
                                   f"{self.config.source}", port=g.url)
                g.unlock()
                self.notes.append("unlocked ($X, unlock = true) without homing")
                if g.position_lost:
                    self.warnings.append(f"{g.url}: unlocked as unlock = true says, but the position is not known "
                                         f"({g.position_lost}); home the controller before trusting it")
            elif self.config.home == "once" and int(s.get(22, 0)) & 1:
                self.notes.append("not homed: home = \"once\" and the controller is Idle, so it has been homed "
                                  "(or unlocked with $X) since it was powered up")
            self.board.connect()
            if self.config.gain is not None:
                self.board.set_gain(self.config.gain)
            self._pos = self.config.frame.to_tank_m(g.position_mm())
        except BaseException:
            self.gantry.abort()
            self.close()
            raise

    # --- Backend protocol -----------------------------------------------------------

    def position(self) -> np.ndarray:
        self._pos = self.config.frame.to_tank_m(self.gantry.position_mm())
        return self._pos.copy()

    def move_to(self, xy_m) -> np.ndarray:
        xy = check_limits(self._limits, xy_m)                  # WorkspaceError: nothing sent
        mm = self.config.frame.to_machine_mm(xy)
        self.gantry.check_target(float(mm[0]), float(mm[1]))  # SoftLimitError: nothing sent
        t = time.monotonic()
        try:
            reached = self.gantry.move_to(float(mm[0]), float(mm[1]), feed_mm_per_min=self.config.feed_mm_per_min)
        finally:
            self._move_s += time.monotonic() - t
        self._pos = self.config.frame.to_tank_m(reached)
        return self._pos.copy()

    def measure(self, n: int) -> Measurement:
        n = int(n)
        if n < 1:
            raise ValueError(f"measure: n must be >= 1, got {n}")
        t = time.monotonic()
        try:
            m = self.board.measure(n)
        except BaseException:
            self.gantry.abort()      # feed hold + reset, if the gantry still answers
            raise
        finally:
            self._measure_s += time.monotonic() - t
        rail = self.board.rail_v or 10.0
        sat = m.saturated > 0 or bool(np.any(np.abs(m.readings_v) >= rail - 1e-9))
        return Measurement(readings_v=m.readings_v, mean_v=m.mean_v, var_v=m.var_v, saturated=sat,
                           duration_s=max(time.monotonic() - t, 1e-9), position_m=self._pos.copy())

    def set_gain(self, gain: float) -> float:
        """Set the amplifier gain through the board's ``GAIN`` command (gain switching); returns
        the wall time it took (each later reading waits out the low-pass on the board)."""
        t = time.monotonic()
        try:
            got = self.board.set_gain(gain)
        finally:
            dt = time.monotonic() - t
            self._measure_s += dt
        if abs(got - float(gain)) > 1e-9 * abs(float(gain)):
            raise RigError(f"the sensor board set gain {got:g} when asked for {float(gain):g}; gain switching "
                           f"needs the gains its electric images were made for", port=self.board.url,
                           command=f"GAIN {float(gain)!r}")
        return dt

    def take_events(self) -> list[str]:
        """What happened on the rig since the last call that a run's record should say (an operator's
        feed hold and its end); the loop logs them on its recorder (``Recorder.event``)."""
        out, self.gantry.events = self.gantry.events, []
        return out

    @property
    def clock_s(self) -> float:
        return time.monotonic() - self._t0

    def abort(self) -> None:
        """Feed hold and reset the gantry now (best effort)."""
        self.gantry.abort()

    def close(self) -> None:
        self.gantry.close()
        self.board.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
        self.close()


def homing_needed(home, settings: dict[int, float], state: str) -> str:
    """Why ``$H`` is due at connect ("" if not), for the config's ``home`` setting.

    GRBL cannot say whether it has been homed since power-up, but with homing enabled ($22=1) the
    firmware powers up in Alarm (HOMING_INIT_LOCK, on in the default build) and stays there through
    soft resets until ``$H`` or ``$X``; any alarm since (a limit, a reset during a move) puts it back.
    So ``home = "once"`` homes when the controller reports Alarm, and trusts an Idle one: it was homed,
    or someone unlocked it with ``$X``, since power-up. ``home = true`` homes every time."""
    if not int(settings.get(22, 0)) & 1 or home is False:
        return ""
    if home is True:
        return "home = true homes at every connect"
    if state == "Alarm":
        return "home = \"once\" and the controller is in Alarm (not homed since power-up, or an alarm since)"
    return ""


def feed_warnings(config, settings: dict[int, float]) -> list[str]:
    """The config's feed rate against the controller's per-axis max rates ($110, $111): GRBL
    silently slows a move until no axis exceeds its rate, so a higher ``feed_mm_per_min`` misleads."""
    out = []
    for axis, key in (("x", 110), ("y", 111)):
        rate = settings.get(key)
        if rate is not None and config.feed_mm_per_min > rate:
            out.append(f"{config.source}: [gantry] feed_mm_per_min = {config.feed_mm_per_min:g} exceeds the "
                       f"controller's {axis} max rate ${key}={rate:g} mm/min; GRBL slows any move whose {axis} "
                       f"part would go faster than that")
    return out


def backend_from_args(scene: Scene, args, rng: np.random.Generator) -> RigBackend:
    """``--backend rig --rig RIG.toml``. ``rng`` is unused: the rig's noise is physical."""
    path = getattr(args, "rig", None)
    if not path:
        raise SystemExit("electrolocate: --backend rig needs --rig RIG.toml (see hardware/rig.example.toml)")
    backend = RigBackend(load_rig_config(path), scene=scene, limits=getattr(args, "limits", None))
    for warning in backend.warnings:
        print(f"electrolocate: warning: {warning}", file=sys.stderr)
    return backend


__all__ = ["RigBackend", "backend_from_args", "homing_needed"]
