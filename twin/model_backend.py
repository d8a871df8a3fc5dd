"""A backend with no dynamics: the carriage is placed exactly where commanded and
readings come straight from the field solver and the electronics chain.

It is the reference the MuJoCo twin is checked against (``--backend model``) and
the fast backend for tests. Time is accounted with a simple trapezoidal move
(``speed_m_per_s``, ``accel_m_per_s2``) plus a settle time, and each reading
takes the electronics' measurement window.
"""

from __future__ import annotations

import math

import numpy as np

from electrolocation.estimator.backend import BackendBookkeeping, Measurement, check_limits
from electrolocation.twin.electronics import Electronics
from electrolocation.twin.field import FieldModel
from electrolocation.models.scene import Box, Scene


class ModelBackend(BackendBookkeeping):
    def __init__(self, scene: Scene, rng: np.random.Generator, *, start_xy_m=None,
                 speed_m_per_s: float = 0.05, accel_m_per_s2: float = 0.5, settle_s: float = 0.1,
                 noise_free: bool = False, limits: Box | None = None):
        self.scene = scene
        self.rng = rng
        self.field = FieldModel(scene)
        self.electronics = Electronics(scene.amplifier, scene.electrodes.drive_hz)
        self._limits = limits or scene.workspace
        self._pos = check_limits(self._limits, self._limits.center_m if start_xy_m is None else start_xy_m)
        self.speed, self.accel, self.settle_s = speed_m_per_s, accel_m_per_s2, settle_s
        self.noise_free = noise_free
        self._move_s = 0.0
        self._measure_s = 0.0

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
        self._move_s += self._move_duration(float(np.linalg.norm(xy - self._pos)))
        self._pos = xy
        return self._pos.copy()

    def set_gain(self, gain: float) -> float:
        """Switch the amplifier gain (gain switching); the electronics' settling is time spent measuring."""
        dt = self.electronics.set_gain(gain)
        self._measure_s += dt
        return dt

    def signal_v(self) -> float:
        return float(self.field.carriage_signal_v(self._pos[None])[0])

    def measure(self, n: int) -> Measurement:
        n = int(n)
        if n < 1:
            raise ValueError(f"measure: n must be >= 1, got {n}")
        s = self.signal_v()
        if self.noise_free:
            r = np.full(n, float(self.electronics.output_v(s)))
        else:
            r = self.electronics.readings(np.asarray(s), n, self.rng)
        dur = n * self.electronics.window_s
        self._measure_s += dur
        return Measurement(readings_v=r, mean_v=float(r.mean()), var_v=float(r.var(ddof=1)) if n > 1 else 0.0,
                           saturated=bool(np.any(self.electronics.is_saturated(r))), duration_s=dur,
                           position_m=self._pos.copy())

    @property
    def clock_s(self) -> float:
        return self._move_s + self._measure_s

    def close(self) -> None:
        pass


def backend_from_args(scene: Scene, args, rng: np.random.Generator) -> ModelBackend:
    limits = getattr(args, "limits", None)
    return ModelBackend(scene, rng, noise_free=bool(getattr(args, "noise_free", False)), limits=limits)
