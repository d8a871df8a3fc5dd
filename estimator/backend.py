"""The one interface between the estimator and the world.

The twin (``electrolocation.twin.backend.TwinBackend``), the field-model backend
(``electrolocation.twin.model_backend.ModelBackend``) and the physical rig
(``electrolocation.hardware.rig.RigBackend``) all satisfy :class:`Backend`; the estimator never
asks which one it has. Positions are the carriage centre in the tank frame [m].
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from electrolocation.models.scene import Box


class WorkspaceError(ValueError):
    """A commanded position lies outside the workspace; nothing was moved."""


class UsageError(ValueError):
    """A command-line value is out of range; the CLI reports it in one line (exit 2)."""


class BackendError(RuntimeError):
    """The backend failed (device gone, timeout, alarm). The message says where and what."""


def readings_mean(readings_v) -> float:
    """``float(np.mean(readings_v))`` of a 1-D array of readings; one reading is read without numpy's
    reduction, as its number (the sum starts from +0.0, so -0.0 reads +0.0)."""
    return float(readings_v[0]) + 0.0 if len(readings_v) == 1 else float(np.mean(readings_v))


@dataclass(frozen=True)
class Measurement:
    """n readings taken at one place.

    readings_v: (n,) sensor outputs [V]; mean_v, var_v: their mean and sample
    variance (the paper's ave() and var()); saturated: any reading at the rail;
    duration_s: time the measurement took (simulated on the twin).
    """

    readings_v: np.ndarray
    mean_v: float
    var_v: float
    saturated: bool
    duration_s: float
    position_m: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))


@runtime_checkable
class Backend(Protocol):
    @property
    def limits(self) -> Box:
        """Workspace of the carriage centre [m]."""

    def position(self) -> np.ndarray:
        """(2,) where the carriage is now [m]."""

    def move_to(self, xy_m) -> np.ndarray:
        """Move, wait until settled, and return the (2,) position actually reached [m].

        Raises WorkspaceError, before anything moves, if ``xy_m`` is outside ``limits``.
        """

    def measure(self, n: int) -> Measurement:
        """Take n readings where the carriage is."""

    @property
    def clock_s(self) -> float:
        """Time since the backend started: simulated on the twin, wall time on the rig."""

    @property
    def move_time_s(self) -> float:
        """Total time spent moving (and settling)."""

    @property
    def measure_time_s(self) -> float:
        """Total time spent measuring."""

    def close(self) -> None: ...


class BackendBookkeeping:
    """What every backend keeps the same way: its limits, the time it spent moving and
    measuring, and whether its world is simulated. A backend sets ``_limits`` and adds to
    ``_move_s`` and ``_measure_s``."""

    _limits: Box
    _move_s: float = 0.0
    _measure_s: float = 0.0
    # The world is simulated, so a scene's truth is a fact of it (recorded as truth/target); a
    # real rig sets this False: there the truth is only the placement its scene file states.
    simulated: bool = True

    @property
    def limits(self) -> Box:
        return self._limits

    @property
    def move_time_s(self) -> float:
        return self._move_s

    @property
    def measure_time_s(self) -> float:
        return self._measure_s


def check_limits(limits: Box, xy_m) -> np.ndarray:
    """Return xy as a (2,) float array, or raise WorkspaceError naming the value and the limits."""
    xy = np.asarray(xy_m, dtype=float).reshape(-1)
    if xy.shape != (2,) or not np.all(np.isfinite(xy)):
        raise WorkspaceError(f"carriage position must be two finite numbers, got {xy_m!r}")
    if not bool(limits.contains(xy)):
        raise WorkspaceError(
            f"carriage position ({xy[0]*1e3:.2f}, {xy[1]*1e3:.2f}) mm is outside the workspace "
            f"x [{limits.x_min_m*1e3:g}, {limits.x_max_m*1e3:g}] mm, "
            f"y [{limits.y_min_m*1e3:g}, {limits.y_max_m*1e3:g}] mm; nothing was moved")
    return xy


def check_backend(backend: Backend, *, tol_m: float = 0.5e-3) -> None:
    """The contract every backend must pass (raises AssertionError on a breach).

    Moves to two places inside the limits, checks the reported positions, takes
    readings, checks that an out-of-workspace command is refused without motion,
    and that the clocks advance.
    """
    assert isinstance(backend, Backend), f"{type(backend).__name__} does not implement Backend"
    lim = backend.limits
    assert isinstance(lim, Box)
    c = lim.center_m
    t0, tm0, tr0 = backend.clock_s, backend.move_time_s, backend.measure_time_s
    for target in (c + [0.004, -0.003], c + [-0.006, 0.005]):
        reached = np.asarray(backend.move_to(target), float)
        assert reached.shape == (2,), reached.shape
        assert np.linalg.norm(reached - target) <= tol_m, (reached, target)
        assert np.allclose(backend.position(), reached, atol=tol_m), (backend.position(), reached)
    assert backend.move_time_s > tm0, "moving took no time"
    m = backend.measure(5)
    assert isinstance(m, Measurement)
    assert m.readings_v.shape == (5,)
    assert np.all(np.isfinite(m.readings_v))
    assert abs(m.mean_v - float(np.mean(m.readings_v))) < 1e-6
    assert m.duration_s > 0 and backend.measure_time_s > tr0
    before = backend.position()
    outside = np.array([lim.x_max_m + 0.010, c[1]])
    try:
        backend.move_to(outside)
    except WorkspaceError:
        pass
    else:  # pragma: no cover - a breach
        raise AssertionError("an out-of-workspace command was not refused")
    assert np.allclose(backend.position(), before, atol=tol_m), "the carriage moved on a refused command"
    assert backend.clock_s > t0
