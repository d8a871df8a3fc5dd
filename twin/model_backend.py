"""A backend with no dynamics: the carriage is placed exactly where commanded and
readings come straight from the field solver and the electronics chain.

It is the reference the MuJoCo twin is checked against (``--backend model``) and
the fast backend for tests. Time is accounted with a simple trapezoidal move
(``speed_m_per_s``, ``accel_m_per_s2``) plus a settle time, and each reading
takes the electronics' measurement window.

The scene's imperfections (``twin.realism``) are simulated on the run's clock: the
readings come from the target as placed for this run, at the carriage's true
position, with the misaligned sensors, the drifting water and baseline, and the
motors' settling current; the position reported is the commanded one.
"""

from __future__ import annotations

import math

import numpy as np

from electrolocation.estimator.backend import BackendBookkeeping, Measurement, check_limits, readings_mean
from electrolocation.twin.electronics import SATURATION_TOL_V, Electronics
from electrolocation.twin.field import FieldModel
from electrolocation.twin.realism import RigState, settling_current_a
from electrolocation.models.scene import Box, Scene


class ModelBackend(BackendBookkeeping):
    def __init__(self, scene: Scene, rng: np.random.Generator, *, start_xy_m=None,
                 speed_m_per_s: float = 0.05, accel_m_per_s2: float = 0.5, settle_s: float = 0.1,
                 noise_free: bool = False, limits: Box | None = None, place_target: bool = True):
        self.scene = scene
        self.rng = rng
        self.rig = RigState(scene, rng, place_target=place_target)
        self.field = FieldModel(scene)
        self.electronics = Electronics(scene.amplifier, scene.electrodes.drive_hz)
        self._limits = limits or scene.workspace
        self._pos = check_limits(self._limits, self._limits.center_m if start_xy_m is None else start_xy_m)
        self.speed, self.accel, self.settle_s = speed_m_per_s, accel_m_per_s2, settle_s
        self.noise_free = noise_free
        self._move_s = 0.0
        self._measure_s = 0.0
        self._since_move_s = math.inf          # no move yet: the motors hold, no settling current

    def position(self) -> np.ndarray:
        return self._pos.copy()

    def _move_duration(self, dist_m: float) -> float:
        # trapezoid per axis is close enough for a reference backend: use the path length
        t_acc = self.speed / self.accel
        d_acc = self.accel * t_acc**2
        if dist_m <= d_acc:
            t = 2.0 * math.sqrt(dist_m / self.accel)
        else:
            t = 2.0 * t_acc + (dist_m - d_acc) / self.speed
        return t + self.settle_s

    def move_to(self, xy_m) -> np.ndarray:
        xy = check_limits(self._limits, xy_m)
        dt = self._move_duration(float(np.linalg.norm(xy - self._pos)))
        self._move_s += dt
        self.rig.advance(dt)
        self.rig.moved(self._pos, xy)
        self._since_move_s = 0.0
        self._pos = xy
        return self._pos.copy()

    @property
    def truth_xy_m(self) -> np.ndarray:
        """Where the target really is in this run (placed by hand; the map origin for a map)."""
        return self.rig.truth_xy_m

    def set_gain(self, gain: float) -> float:
        """Switch the amplifier gain (gain switching); the electronics' settling is time spent measuring."""
        dt = self.electronics.set_gain(gain)
        self._measure_s += dt
        return dt

    def signal_v(self) -> float:
        if self.rig.active:
            return self.rig.carriage_signal_v(self._pos)
        return float(self.field.carriage_signal_v(self._pos[None])[0])

    def measure(self, n: int) -> Measurement:
        n = int(n)
        if n < 1:
            raise ValueError(f"measure: n must be >= 1, got {n}")
        window = self.electronics.window_s
        if not self.rig.active:
            s = self.signal_v()
            if self.noise_free:
                r = np.full(n, float(self.electronics.output_v(s)))
            else:
                r = self.electronics.readings(np.asarray(s), n, self.rng)
        else:
            r = np.empty(n)
            for i in range(n):        # the water, the baseline and the settling current change per reading
                self.rig.advance(window)
                self._since_move_s += window
                s = self.signal_v()
                if self.noise_free:
                    r[i] = float(self.electronics.output_v(s))
                else:
                    sd = self.rig.interference_sd_v(settling_current_a(self._since_move_s))
                    s = s + (self.rng.normal(0.0, sd) if sd > 0 else 0.0)
                    r[i] = self.electronics.reading_v(s, self.rng)
        dur = n * window
        self._measure_s += dur
        if n == 1:            # one reading: its mean without numpy's reduction, and its rail test in scalars
            z = float(r[0])
            return Measurement(readings_v=r, mean_v=readings_mean(r), var_v=0.0, duration_s=dur, position_m=self._pos.copy(),
                               saturated=abs(z) >= self.electronics.amp.rail_v - SATURATION_TOL_V)
        return Measurement(readings_v=r, mean_v=float(r.mean()), var_v=float(r.var(ddof=1)),
                           saturated=bool(np.any(self.electronics.is_saturated(r))), duration_s=dur,
                           position_m=self._pos.copy())

    @property
    def clock_s(self) -> float:
        return self._move_s + self._measure_s

    def close(self) -> None:
        pass


def backend_from_args(scene: Scene, args, rng: np.random.Generator) -> ModelBackend:
    limits = getattr(args, "limits", None)
    return ModelBackend(scene, rng, noise_free=bool(getattr(args, "noise_free", False)), limits=limits,
                        place_target=bool(getattr(args, "place_target", True)))
