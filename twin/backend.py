"""``TwinBackend``: the estimator's :class:`electrolocation.estimator.backend.Backend` on the MuJoCo twin.

The carriage really moves: ``move_to`` sets the slides' PID setpoints and steps
MuJoCo until the carriage has settled (within ``settle_tol_m`` of the target and
slower than ``settle_speed_m_per_s``), and returns where it actually is, residual
error included. ``measure(n)`` holds the carriage for one measurement window per
reading (``scene.amplifier.window_s``, seven low-pass time constants), stepping the
simulation through it, then reads the ``field_signal`` sensor where the carriage
is and passes it through the foundation's electronics chain
(:class:`electrolocation.twin.electronics.Electronics`) with the run's generator.

Time is simulated time: ``move_time_s`` is the time spent moving and settling,
``measure_time_s`` the time spent in measurement windows, ``clock_s`` their sum
(the MuJoCo clock since the backend started).
"""

from __future__ import annotations

import numpy as np

from electrolocation.estimator.backend import BackendBookkeeping, BackendError, Measurement, check_limits
from electrolocation.models.scene import Box, Scene
from electrolocation.twin import batch
from electrolocation.twin.realism import RigState
from electrolocation.twin.sim import SettleError, Twin


class TwinBackend(BackendBookkeeping):
    def __init__(self, scene: Scene, rng: np.random.Generator, *, start_xy_m=None,
                 limits: Box | None = None, noise_free: bool = False,
                 settle_tol_m: float = 1e-4, settle_speed_m_per_s: float = 1e-3,
                 check_every: int = 5, place_target: bool = True):
        self.scene = scene
        self.rng = rng
        self.noise_free = bool(noise_free)
        self._limits = limits or scene.workspace
        self.settle_tol_m = float(settle_tol_m)
        self.settle_speed_m_per_s = float(settle_speed_m_per_s)
        self.check_every = int(check_every)
        start = check_limits(self._limits, self._limits.center_m if start_xy_m is None else start_xy_m)
        self.rig = RigState(scene, rng, place_target=place_target)
        self.twin = Twin(self.rig.scene, start_xy_m=start, rig=self.rig)
        lo, hi = self.twin.joint_range_m[:, 0], self.twin.joint_range_m[:, 1]
        lim = self._limits
        if lim.x_min_m < lo[0] or lim.x_max_m > hi[0] or lim.y_min_m < lo[1] or lim.y_max_m > hi[1]:
            self.twin.close()
            raise ValueError(
                f"scene {scene.name!r}: workspace x [{lim.x_min_m*1e3:g}, {lim.x_max_m*1e3:g}] mm, "
                f"y [{lim.y_min_m*1e3:g}, {lim.y_max_m*1e3:g}] mm exceeds the gantry's travel "
                f"x [{lo[0]*1e3:g}, {hi[0]*1e3:g}] mm, y [{lo[1]*1e3:g}, {hi[1]*1e3:g}] mm")
        self.electronics = self.twin.electronics
        self._t0 = self.twin.time_s
        self._move_s = 0.0
        self._measure_s = 0.0
        self.n_moves = 0
        self.n_readings = 0

    def position(self) -> np.ndarray:
        return self.twin.position()

    @property
    def truth_xy_m(self) -> np.ndarray:
        """Where the target really is in this run (placed by hand; the map origin for a map)."""
        return self.rig.truth_xy_m

    def move_to(self, xy_m) -> np.ndarray:
        xy = check_limits(self._limits, xy_m)
        self.rig.moved(self.twin.position(), xy)
        try:
            dt = self.twin.move_to(xy, tol_m=self.settle_tol_m, speed_tol_m_per_s=self.settle_speed_m_per_s,
                                   check_every=self.check_every)
        except SettleError as exc:
            raise BackendError(f"twin: {exc}") from None
        self._move_s += dt
        self.rig.advance(dt)
        self.n_moves += 1
        return self.twin.position()

    def set_gain(self, gain: float) -> float:
        """Switch the amplifier gain (gain switching): the carriage is held while the electronics
        settle (simulated time, counted as measuring)."""
        dt = self.electronics.set_gain(gain)
        if dt > 0:
            dt = self.twin.hold(dt)
        self._measure_s += dt
        return dt

    def measure(self, n: int) -> Measurement:
        n = int(n)
        if n < 1:
            raise ValueError(f"measure: n must be >= 1, got {n}")
        signals = np.empty(n)
        duration = 0.0
        for i in range(n):
            dt = self.twin.hold(self.electronics.window_s)
            duration += dt
            self.rig.advance(dt)
            signals[i] = self.twin.sense()[0]
            if self.rig.active and not self.noise_free:     # the motors' interference over the window
                sd = self.rig.interference_sd_v(self.twin.motor_current_a())
                if sd > 0:
                    signals[i] += self.rng.normal(0.0, sd)
        if self.noise_free:
            r = np.asarray(self.electronics.output_v(signals), float)
        else:
            r = self.electronics.readings(signals, 1, self.rng)[:, 0]
        self._measure_s += duration
        self.n_readings += n
        return Measurement(readings_v=r, mean_v=float(r.mean()), var_v=float(r.var(ddof=1)) if n > 1 else 0.0,
                           saturated=bool(np.any(self.electronics.is_saturated(r))), duration_s=duration,
                           position_m=self.twin.position())

    def measure_poses(self, poses, n: int, *, nthread: int | None = None, on_pose=None):
        """``[self.measure(n) for p in poses if self.move_to(p) is not None]``: the Measurements of a
        move to each pose and ``n`` readings there, computed in native batches
        (:mod:`electrolocation.twin.batch`: the carriage by ``mujoco.rollout``, the readings through
        the field plugin in ``nthread`` threads), the same bit for bit; None where that cannot run
        (the twin on the Python callback), for the caller to go pose by pose."""
        if not batch.available(self)[0]:
            return None
        return batch.run_poses([self], [list(poses)], n, nthread=nthread, on_pose=on_pose)[0]

    @property
    def clock_s(self) -> float:
        return self.twin.time_s - self._t0

    def close(self) -> None:
        self.twin.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def backend_from_args(scene: Scene, args, rng: np.random.Generator) -> TwinBackend:
    """The ``--backend twin`` factory: honours ``args.limits`` (a Box), ``args.noise_free``, ``args.start``."""
    return TwinBackend(scene, rng, start_xy_m=getattr(args, "start", None),
                       limits=getattr(args, "limits", None),
                       noise_free=bool(getattr(args, "noise_free", False)),
                       place_target=bool(getattr(args, "place_target", True)))
