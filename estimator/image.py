"""Electric images: the paper's ave(x_s, y_s) and var(x_s, y_s) grids (section III-B).

The grid axes are target positions in the sensor frame (target minus carriage).
On disk an image is an ``.npz`` with ``x_mm``, ``y_mm`` (1-D axes), ``ave_v`` and
``var_v`` (2-D, indexed [x, y]) and ``scene`` (the scene file's text).

Interpolation (paper III-B: "off-grid values are interpolated") is bilinear and
vectorised; on a regular grid it is done by index arithmetic in one compiled loop
(:func:`electrolocation.estimator.kernels.bilinear`), otherwise with
``scipy.interpolate.RegularGridInterpolator`` (the same numbers, slower; the loop is tested against it). The mean, the
variance and the slopes of the mean (for the filter's kernel smoothing and the Cramer-Rao bound)
are interpolated with the same weights, so a lookup of several of them computes the weights once
(:meth:`ElectricImage.lookup_gradient_sq`, :meth:`ElectricImage.lookup_gradient`).

Off-grid policy (a sensor-frame point outside the recorded grid):

* ``"baseline"`` (default): mean 0 V and the baseline noise variance estimated
  from the image itself (the median variance over the cells whose mean is
  within the linear range, |ave| < rail / 2). Far from the target the
  perturbation is below the noise, which is what the image edge shows.
* ``"model"``: a model of the readings off the grid, handed in as ``off_grid_model``
  (a function of sensor-frame points returning ave and var; optionally with a
  ``value_and_slope`` method that also returns the exact slope of ave, else the slope is a
  central difference, and a ``value_and_slope_point`` method, the same at one point in scalars). The physics layer builds it from the image's scene
  (``electrolocation.twin.images``: ``model_image`` and ``load_image``); the estimator itself
  never imports the physics.
* ``"model"`` with the model tabulated (:meth:`ElectricImage.with_off_grid_table`, opt-in: the
  ``off_grid_table_mm`` setting): the model's ave and var computed once at the nodes of a regular
  grid over a given reach (:class:`OffGridTable`) and interpolated bilinearly between them, the
  model itself beyond the reach; the slopes stay the model's own where it gives them
  (``value_and_slope``; else central differences, now of the table). Speed only: an exact sphere's
  series costs microseconds a point, and most of a broad cloud is off the grid. Approximate: the
  bilinear error of a smooth far field (at 1 mm nodes about 5e-4 V at worst for the large Delrin
  sphere, a thousandth of its 0.4 V noise sd; tests/estimator/test_image.py holds a table to its
  closed-form bound).

Variance floor: every variance returned is at least ``var_floor_frac`` (0.5)
times the baseline variance, and at least ``1e-8`` V^2. Ten readings per cell
give a variance estimate that can be several times too small by chance, and a
saturated cell has almost none; an over-confident cell would veto the truth.
"""

# Over 500 lines: the image, its lookups, its two off-grid policies and the off-grid table, which
# ElectricImage builds (with_off_grid_table) and the compiled filter reads attribute by attribute
# (estimator.filter_kernels.lookup_sq); whether an image fits a scene is estimator.image_scene.

from __future__ import annotations

import functools
import hashlib
import math
import pickle
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from electrolocation.models.scene import SceneError, parse_scene

OFF_GRID_POLICIES = ("baseline", "model")
ABS_VAR_FLOOR_V2 = 1e-8


class ImageError(ValueError):
    """An image file is missing keys or has inconsistent shapes."""


def _per_point(values, shape) -> np.ndarray:
    """``values`` as a C-contiguous float array of ``shape``: itself if it is one, else numpy's broadcast
    of it (ValueError if it cannot be broadcast)."""
    v = np.asarray(values, float)
    return np.ascontiguousarray(v if v.shape == shape else np.broadcast_to(v, shape))


class OffGridTable:
    """An off-grid model (a callable of (N, 2) sensor-frame points giving ave and var) tabulated at
    the nodes ``x_m`` x ``y_m`` of a regular grid and interpolated bilinearly there
    (:func:`electrolocation.estimator.kernels.bilinear`), the model itself at points beyond the
    nodes; every other attribute (``value_and_slope``, ``value_and_slope_point``: the exact slopes)
    is the model's. The module docstring says when it is used and how close it is."""

    def __init__(self, model: Callable, x_m, y_m):
        x, y = np.asarray(x_m, float), np.asarray(y_m, float)
        if len(x) < 2 or len(y) < 2 or not (np.allclose(np.diff(x), x[1] - x[0]) and np.allclose(np.diff(y), y[1] - y[0])):
            raise ImageError("OffGridTable: the nodes must be two evenly spaced axes of at least 2 points each")
        self.model, self.x_m, self.y_m = model, x, y
        nodes = np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1).reshape(-1, 2)
        ave, var = (np.asarray(v, float) for v in model(nodes))
        self.tables = np.ascontiguousarray(np.stack([_per_point(ave, (len(nodes),)), _per_point(var, (len(nodes),))])
                                           .reshape(2, len(x), len(y)))
        self._grid = (float(x[0]), float((x[-1] - x[0]) / (len(x) - 1)), float(y[0]),
                      float((y[-1] - y[0]) / (len(y) - 1)))
        self._edges = np.array([x[0], x[-1], y[0], y[-1]], float)

    def covers(self, x_lo, x_hi, y_lo, y_hi) -> bool:
        """Whether the nodes span the box [x_lo, x_hi] x [y_lo, y_hi] [m]."""
        return bool(self.x_m[0] <= x_lo and self.x_m[-1] >= x_hi and self.y_m[0] <= y_lo and self.y_m[-1] >= y_hi)

    def __call__(self, rel_xy_m) -> tuple[np.ndarray, np.ndarray]:
        from electrolocation.estimator import kernels  # numba, imported when first needed
        q = np.ascontiguousarray(np.asarray(rel_xy_m, float).reshape(-1, 2))
        out, inside = np.empty((2, len(q))), np.empty(len(q), bool)
        kernels.bilinear(q, *self._grid, self._edges, self.tables, out, inside)
        if not inside.all():                       # beyond the nodes (or NaN): the model's own numbers
            far = ~inside
            ave, var = (np.asarray(v, float) for v in self.model(q[far]))
            out[0, far], out[1, far] = ave, var
        return out[0], out[1]

    def __getattr__(self, name):
        if name == "model":                        # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.model, name)


# the tables built in this process, by what they tabulate (a table run's worker builds each condition's
# once, not once per trial: every trial's image arrives as its own unpickled copy)
_TABLES: dict = {}
_MAX_TABLES = 16


def _table_key(model, reach, step_m):
    """What a table of ``model`` over ``reach`` at ``step_m`` depends on: the model as pickled (a
    scene's model pickles as its scene), or None for a model that does not pickle (not cached)."""
    try:
        blob = pickle.dumps(model, protocol=4)
    except (pickle.PicklingError, TypeError, AttributeError):
        return None
    return hashlib.sha256(blob).hexdigest(), tuple(round(v, 12) for v in reach), round(float(step_m), 12)


def tabulate_off_grid(image, prior, workspace, step_m: float):
    """``image`` (an ElectricImage or a GainImages) with its off-grid model tabulated at ``step_m`` nodes
    (:meth:`ElectricImage.with_off_grid_table`; the ``off_grid_table_mm`` setting) over every particle
    of ``prior`` seen from every carriage position in ``workspace`` (Boxes); itself if ``step_m`` is 0."""
    if step_m <= 0:
        return image
    reach = (prior.x_min_m - workspace.x_max_m, prior.x_max_m - workspace.x_min_m,
             prior.y_min_m - workspace.y_max_m, prior.y_max_m - workspace.y_min_m)
    if isinstance(image, GainImages):
        return GainImages(image.gains, tuple(im.with_off_grid_table(reach, step_m) for im in image.images))
    return image.with_off_grid_table(reach, step_m)


@dataclass(frozen=True)
class ElectricImage:
    x_m: np.ndarray          # (nx,) sensor-frame axis [m]
    y_m: np.ndarray          # (ny,)
    ave_v: np.ndarray        # (nx, ny) mean reading [V]
    var_v: np.ndarray        # (nx, ny) reading variance [V^2]
    scene_text: str = ""
    n_readings: int = 0
    off_grid: str = "baseline"      # see the module docstring
    var_floor_frac: float = 0.5     # variance floor as a fraction of the baseline variance
    rail_v: float | None = None     # sensor rail [V]; default: the image scene's, else 10 V
    # off_grid="model": (N, 2) sensor-frame points [m] -> (ave (N,) [V], var (N,) [V^2])
    off_grid_model: Callable | None = field(default=None, compare=False, repr=False)
    # the image at other heights of the target (electrolocation.estimator.depth.DepthLayers), for a
    # belief that carries the target's height; None: the recorded height only
    depth_layers: object = field(default=None, compare=False, repr=False)
    # the target at other diameters and material classes (electrolocation.estimator.identity.PropertyLayers),
    # for a belief that carries the target's properties; None: the image's own object only
    property_layers: object = field(default=None, compare=False, repr=False)
    # how the image was made, as JSON (saved as the npz's "meta"): the field model of a model
    # image, the twin's for a recording on it (electrolocation.twin.field.field_metadata)
    meta_json: str = field(default="", compare=False, repr=False)

    def __post_init__(self):
        if self.rail_v is None:
            object.__setattr__(self, "rail_v", _rail_from_scene(self.scene_text))
        if self.off_grid not in OFF_GRID_POLICIES:
            raise ImageError(f"ElectricImage.off_grid must be one of {OFF_GRID_POLICIES}, got {self.off_grid!r}")
        if self.off_grid == "model" and self.off_grid_model is None:
            raise ImageError("ElectricImage: off_grid='model' needs an off_grid_model (an image with that policy "
                             "is loaded with electrolocation.twin.images.load_image, which builds it from the "
                             "image's scene)")
        if not (0 <= self.var_floor_frac <= 1):
            raise ImageError(f"ElectricImage.var_floor_frac must be in [0, 1], got {self.var_floor_frac!r}")
        if not (np.isfinite(self.rail_v) and self.rail_v > 0):
            raise ImageError(f"ElectricImage.rail_v must be > 0, got {self.rail_v!r}")
        nx, ny = len(self.x_m), len(self.y_m)
        for name in ("ave_v", "var_v"):
            a = getattr(self, name)
            if a.shape != (nx, ny):
                raise ImageError(f"ElectricImage.{name} has shape {a.shape}, expected ({nx}, {ny})")
        if nx < 2 or ny < 2 or np.any(np.diff(self.x_m) <= 0) or np.any(np.diff(self.y_m) <= 0):
            raise ImageError("ElectricImage axes must be strictly increasing with at least 2 points")
        for name in ("ave_v", "var_v"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ImageError(f"ElectricImage.{name} holds NaN or infinite values")
        if np.any(self.var_v < 0):
            raise ImageError("ElectricImage.var_v holds negative variances")

    # ------------------------------------------------------------------ derived values
    @functools.cached_property
    def baseline_var_v2(self) -> float:
        """Baseline noise variance [V^2]: median var over the cells in the linear range."""
        lin = np.abs(self.ave_v) < self.rail_v / 2
        v = self.var_v[lin] if lin.any() else self.var_v.ravel()
        return max(float(np.median(v)), ABS_VAR_FLOOR_V2)

    @property
    def var_floor_v2(self) -> float:
        return max(self.var_floor_frac * self.baseline_var_v2, ABS_VAR_FLOOR_V2)

    @functools.cached_property
    def _regular(self):
        """(x0, dx, y0, dy) if both axes are evenly spaced, else None."""
        dx, dy = np.diff(self.x_m), np.diff(self.y_m)
        if np.allclose(dx, dx[0], rtol=1e-6, atol=0) and np.allclose(dy, dy[0], rtol=1e-6, atol=0):
            return float(self.x_m[0]), float(dx.mean()), float(self.y_m[0]), float(dy.mean())
        return None

    @functools.cached_property
    def _slopes(self) -> tuple[np.ndarray, np.ndarray]:
        """d ave/dx and d ave/dy [V/m] on the grid (central differences, one-sided at the edges)."""
        return tuple(np.gradient(self.ave_v, self.x_m, self.y_m))

    @functools.cached_property
    def _rgi(self):
        """The interpolator of an uneven grid: ave, var and the two slopes (:meth:`_bilinear`)."""
        from scipy.interpolate import RegularGridInterpolator
        stack = np.stack([self.ave_v, self.var_v, *self._slopes], axis=-1)
        return RegularGridInterpolator((self.x_m, self.y_m), stack, method="linear",
                                       bounds_error=False, fill_value=np.nan)

    _EDGE_TOL_M = 1e-12

    def inside(self, rel_xy_m) -> np.ndarray:
        """(..., 2) sensor-frame points -> (...) bool, on the recorded grid (edges included)."""
        p = np.asarray(rel_xy_m, float)
        x_lo, x_hi, y_lo, y_hi = self._edges
        return (p[..., 0] >= x_lo) & (p[..., 0] <= x_hi) & (p[..., 1] >= y_lo) & (p[..., 1] <= y_hi)

    @functools.cached_property
    def _edges(self) -> np.ndarray:
        """(x_lo, x_hi, y_lo, y_hi) [m]: the grid's edges widened by the tolerance of :meth:`inside`."""
        eps = self._EDGE_TOL_M
        return np.array([self.x_m[0] - eps, self.x_m[-1] + eps, self.y_m[0] - eps, self.y_m[-1] + eps])

    @functools.cached_property
    def _half_steps(self) -> tuple[float, float]:
        """Half the least grid step along x and y [m]: the off-grid model's central differences."""
        return 0.5 * float(np.min(np.diff(self.x_m))), 0.5 * float(np.min(np.diff(self.y_m)))

    _TABLES = ("ave", "var", "gx", "gy")

    def _bilinear(self, p) -> tuple[np.ndarray, np.ndarray]:
        """(inside (N,) bool: :meth:`inside`, (4, N) the tables ave, var, gx, gy (the slopes)
        interpolated bilinearly at the (N, 2) points, the weights computed once for all four). A
        point off the grid gets a value the caller replaces (the off-grid policy)."""
        reg = self._regular
        if reg is None:
            inside = self.inside(p)
            # a point inside by the edge tolerance is read at the edge (the interpolator's own bounds
            # would give it NaN), as the regular grid's clamp reads it
            lo, hi = (self.x_m[0], self.y_m[0]), (self.x_m[-1], self.y_m[-1])
            return inside, np.ascontiguousarray(self._rgi(np.where(inside[:, None], np.clip(p, lo, hi), 0.0)).T)
        from electrolocation.estimator import kernels  # numba, imported when first needed
        x0, dx, y0, dy = reg
        out = np.empty((len(self._TABLES), len(p)))
        inside = np.empty(len(p), bool)
        kernels.bilinear(np.ascontiguousarray(p), x0, dx, y0, dy, self._edges, self._stacked, out, inside)
        return inside, out

    @functools.cached_property
    def _stacked(self) -> np.ndarray:
        """(4, nx, ny) the tables ave, var and the two slopes, contiguous, for the compiled lookup."""
        return np.ascontiguousarray(np.stack([self.ave_v, self.var_v, *self._slopes]), dtype=float)

    def _evaluate(self, rel_xy_m, *, values: bool = True, slope: str | None = None) -> list[np.ndarray]:
        """What :meth:`lookup` (``values``), :meth:`gradient_sq` (``slope="sq"``) and
        :meth:`gradient` (``slope="vector"``) return, in one pass over the points: the bilinear
        weights once, and the off-grid model called once for every point it is needed at."""
        from electrolocation.estimator import kernels  # numba, imported when first needed
        p = np.asarray(rel_xy_m, float)
        shape = p.shape[:-1]
        p = np.ascontiguousarray(p.reshape(-1, 2))
        inside, tab = self._bilinear(p)
        outside = ~inside
        any_out = bool(outside.any())
        model = any_out and self.off_grid == "model"
        if model and (values or slope == "vector"):
            # the points off the grid and where they are (p[outside], np.flatnonzero(outside)), in one pass
            q, where = np.empty(p.shape), np.empty(len(p), np.int64)
            k = kernels.rows_where(p, outside, q, where)
            m_ave, m_var, m_slope = self._off_grid_model_at(q[:k], values, slope == "vector")
            where = where[:k]
            # the compiled scatter reads one value per point: the model's output broadcast to the points,
            # as numpy's assignment broadcast it (a wrong length raises, as it did)
            m_ave = None if m_ave is None else _per_point(m_ave, (k,))
            m_var = None if m_var is None else _per_point(m_var, (k,))
            m_slope = None if m_slope is None else _per_point(m_slope, (k, 2))
        out = []
        if values:
            ave, var = tab[0], tab[1]
            if any_out:
                if self.off_grid == "baseline":
                    ave = np.where(outside, 0.0, ave)
                    var = np.where(outside, self.baseline_var_v2, var)
                else:
                    kernels.scatter(m_ave, where, ave)    # ave[outside] = m_ave
                    kernels.scatter(m_var, where, var)
            if slope == "sq":
                # var floored (np.maximum) and the slope's square, where(inside, gx^2 + gy^2, 0), in one pass
                var, gsq = np.ascontiguousarray(var), np.empty(len(p))     # var: this call's own array
                kernels.floor_and_slope_sq(var, float(self.var_floor_v2), tab[2], tab[3], inside, gsq)
                return [ave.reshape(shape), var.reshape(shape), gsq.reshape(shape)]
            var = np.maximum(var, self.var_floor_v2)
            out += [ave.reshape(shape), var.reshape(shape)]
        if slope == "sq":
            gx, gy = tab[2], tab[3]
            out.append(np.where(inside, gx ** 2 + gy ** 2, 0.0).reshape(shape))
        elif slope == "vector":
            g = tab[2:4].T                       # (N, 2), a view of the lookup's own tables
            if any_out:
                if model:                        # g[outside] = m_slope, by the tables' rows (g is their view)
                    kernels.scatter(np.ascontiguousarray(m_slope[:, 0], dtype=float), where, tab[2])
                    kernels.scatter(np.ascontiguousarray(m_slope[:, 1], dtype=float), where, tab[3])
                else:
                    g[outside] = 0.0
            out.append(g.reshape(shape + (2,)))
        return out

    def _off_grid_model_at(self, q, values: bool, slope: bool):
        """The off-grid model at the (n, 2) points ``q``: (ave, var, d ave / d rel (n, 2)), the values
        None unless ``values`` and the slope None unless ``slope``. The slope is the model's own
        where it gives one (its ``value_and_slope``), else a central difference half a grid step
        wide; the model is called once for every point it is needed at."""
        if slope:
            value_and_slope = getattr(self.off_grid_model, "value_and_slope", None)
            got = value_and_slope(q) if value_and_slope is not None else None
            if got is not None:                  # the model's own slope (point-dipole scenes)
                return tuple(np.asarray(v, float) for v in got)
        nq = len(q)
        if not slope:
            ave, var = (np.asarray(v, float) for v in self.off_grid_model(q))
            return ave, var, None
        hx, hy = self._half_steps
        # the points q (if values), q + (hx, 0), q - (hx, 0), q + (0, hy), q - (0, hy), one coordinate
        # shifted in place (numpy's (n, 2) + (2,) broadcast is many times slower)
        k0 = 1 if values else 0
        pts = np.empty((k0 + 4, nq, 2))
        pts[:] = q
        for i, (axis, h) in enumerate(((0, hx), (0, -hx), (1, hy), (1, -hy))):
            pts[k0 + i, :, axis] += h
        m_ave, m_var = (np.asarray(v, float) for v in self.off_grid_model(pts.reshape(-1, 2)))
        d = np.empty((nq, 2))
        for axis, h in ((0, hx), (1, hy)):
            hi = m_ave[(k0 + 2 * axis) * nq:(k0 + 2 * axis + 1) * nq]
            lo = m_ave[(k0 + 2 * axis + 1) * nq:(k0 + 2 * axis + 2) * nq]
            d[:, axis] = (hi - lo) / (2 * h)
        return (m_ave[:nq], m_var[:nq], d) if values else (None, None, d)

    def lookup_gradient_point(self, x_m: float, y_m: float) -> tuple[float, float, float, float]:
        """:meth:`lookup_gradient` at one sensor-frame point, in scalars: (ave, var, d ave/dx,
        d ave/dy). The compiled lookup's cell arithmetic (``kernels.bilinear_point``) and the off-grid
        policy's numbers, without a dozen array calls for one point: the Cramer-Rao bound at the
        truth, every step."""
        reg = self._regular
        if reg is None or not (math.isfinite(x_m) and math.isfinite(y_m)):
            ave, var, g = self.lookup_gradient(np.array([[x_m, y_m]]))
            return float(ave[0]), float(var[0]), float(g[0, 0]), float(g[0, 1])
        x_lo, x_hi, y_lo, y_hi = self._edges.tolist()
        if x_m >= x_lo and x_m <= x_hi and y_m >= y_lo and y_m <= y_hi:
            from electrolocation.estimator import kernels  # numba, imported when first needed
            ave, var, gx, gy = kernels.bilinear_point(x_m, y_m, *reg, self._stacked)
            return ave, max(var, self.var_floor_v2), gx, gy
        if self.off_grid == "baseline":
            return 0.0, max(self.baseline_var_v2, self.var_floor_v2), 0.0, 0.0
        # the model's own one-point form where it has one (the physics layer's solid scenes)
        point = getattr(self.off_grid_model, "value_and_slope_point", None)
        got = point(x_m, y_m) if point is not None else None
        if got is not None:
            ave, var, gx, gy = got
            return float(ave), max(float(var), self.var_floor_v2), float(gx), float(gy)
        m_ave, m_var, m_slope = self._off_grid_model_at(np.array([[x_m, y_m]]), True, True)
        return float(m_ave[0]), max(float(m_var[0]), self.var_floor_v2), float(m_slope[0, 0]), float(m_slope[0, 1])

    def lookup(self, rel_xy_m) -> tuple[np.ndarray, np.ndarray]:
        """ave and var at sensor-frame points.

        Args:
            rel_xy_m: (..., 2) target (or map origin) minus carriage [m].
        Returns:
            ave_v (...) [V] and var_v (...) [V^2], bilinear on the grid, the
            off-grid policy outside it, variance floored (module docstring).
        """
        ave, var = self._evaluate(rel_xy_m)
        return ave, var

    def gradient_sq(self, rel_xy_m) -> np.ndarray:
        """|grad ave|^2 [V^2/m^2] at (..., 2) sensor-frame points (0 off the grid)."""
        return self._evaluate(rel_xy_m, values=False, slope="sq")[0]

    def gradient(self, rel_xy_m) -> np.ndarray:
        """(..., 2) d ave / d(x, y) [V/m] at (..., 2) sensor-frame points.

        On the grid: the central-difference gradient images (one-sided at the edges, as
        ``np.gradient``), interpolated bilinearly, the same slopes :meth:`gradient_sq` gives the
        filter's kernel smoothing. Off the grid: the slope of what :meth:`lookup` returns
        there: 0 for the ``"baseline"`` policy (a constant); for ``"model"`` the model's own slope
        where it gives one (its ``value_and_slope``: the physics layer's point-dipole scenes, spheres,
        ellipsoids and meshes), else a central difference of the off-grid model (half a grid step).
        Used by the Cramer-Rao bound (``electrolocation.estimator.crb``).
        """
        return self._evaluate(rel_xy_m, values=False, slope="vector")[0]

    def lookup_gradient_sq(self, rel_xy_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(:meth:`lookup`'s ave and var, :meth:`gradient_sq`) in one pass: the particle filter's
        prediction with kernel smoothing."""
        ave, var, gsq = self._evaluate(rel_xy_m, slope="sq")
        return ave, var, gsq

    def lookup_gradient(self, rel_xy_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(:meth:`lookup`'s ave and var, :meth:`gradient`) in one pass, with one call of the
        off-grid model for both: the Cramer-Rao bound's Fisher information."""
        ave, var, g = self._evaluate(rel_xy_m, slope="vector")
        return ave, var, g

    def with_policy(self, *, off_grid: str | None = None, var_floor_frac: float | None = None) -> "ElectricImage":
        """A copy with another off-grid policy or variance floor."""
        kw = {}
        if off_grid is not None:
            kw["off_grid"] = off_grid
        if var_floor_frac is not None:
            kw["var_floor_frac"] = var_floor_frac
        return replace(self, **kw)

    def with_off_grid_table(self, reach, step_m: float) -> "ElectricImage":
        """A copy whose off-grid model is tabulated (:class:`OffGridTable`) at ``step_m`` nodes over the
        sensor-frame box ``reach`` (x_lo, x_hi, y_lo, y_hi) [m], widened to whole steps; itself if the
        policy is not ``"model"`` or its model is a table already covering ``reach``."""
        x_lo, x_hi, y_lo, y_hi = (float(v) for v in reach)
        if not (math.isfinite(step_m) and step_m > 0):
            raise ImageError(f"ElectricImage.with_off_grid_table: the step must be > 0, got {step_m!r}")
        if self.off_grid != "model":
            return self
        model = self.off_grid_model
        if isinstance(model, OffGridTable):
            if model.covers(x_lo, x_hi, y_lo, y_hi):
                return self
            model = model.model

        def axis(lo, hi):
            n = max(1, math.ceil((hi - lo) / step_m - 1e-9))
            return lo + step_m * np.arange(n + 1)
        key = _table_key(model, (x_lo, x_hi, y_lo, y_hi), step_m)
        table = _TABLES.get(key) if key is not None else None
        if table is None:
            table = OffGridTable(model, axis(x_lo, x_hi), axis(y_lo, y_hi))
            if key is not None:
                while len(_TABLES) >= _MAX_TABLES:
                    _TABLES.pop(next(iter(_TABLES)))
                _TABLES[key] = table
        return replace(self, off_grid_model=table)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, x_mm=self.x_m * 1e3, y_mm=self.y_m * 1e3, ave_v=self.ave_v,
                            var_v=self.var_v, scene=np.array(self.scene_text),
                            n_readings=np.array(self.n_readings), off_grid=np.array(self.off_grid),
                            var_floor_frac=np.array(self.var_floor_frac), meta=np.array(self.meta_json))
        return path

    @classmethod
    def load(cls, path: str | Path, *, off_grid: str | None = None, var_floor_frac: float | None = None,
             model_for: Callable[[str], Callable] | None = None) -> "ElectricImage":
        """Read an npz; the off-grid policy and variance floor saved with it, unless overridden
        (files without them: ``baseline`` and 0.5). An image whose policy is ``"model"`` gets
        its ``off_grid_model`` from ``model_for(scene_text)``
        (``electrolocation.twin.images.load_image`` passes the field model's)."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in ("x_mm", "y_mm", "ave_v", "var_v") if k not in z.files]
                if missing:
                    raise ImageError(f"{path}: not an electric image, missing keys {missing}")
                for k in ("x_mm", "y_mm", "ave_v", "var_v"):
                    if z[k].dtype.kind not in "fiu":     # text or objects: numpy's arithmetic would raise TypeError
                        raise ImageError(f"{path}: not an electric image, {k} holds {z[k].dtype} values, not numbers")
                kw = dict(x_m=z["x_mm"] / 1e3, y_m=z["y_mm"] / 1e3, ave_v=z["ave_v"], var_v=z["var_v"],
                          scene_text=str(z["scene"]) if "scene" in z.files else "",
                          n_readings=int(z["n_readings"]) if "n_readings" in z.files else 0,
                          off_grid=off_grid if off_grid is not None else
                          (str(z["off_grid"]) if "off_grid" in z.files else "baseline"),
                          var_floor_frac=var_floor_frac if var_floor_frac is not None else
                          (float(z["var_floor_frac"]) if "var_floor_frac" in z.files else 0.5),
                          meta_json=str(z["meta"]) if "meta" in z.files else "")
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:   # a truncated, damaged or empty file
            if isinstance(exc, ImageError):
                raise
            if isinstance(exc, FileNotFoundError):
                raise ImageError(f"{path}: no such electric image file") from None
            raise ImageError(f"{path}: not an electric image (.npz from `electrolocate image`), or a damaged one: "
                             f"{type(exc).__name__}: {exc}") from None
        if kw["off_grid"] == "model":
            if model_for is None or not kw["scene_text"]:
                raise ImageError(f"{path}: off-grid policy 'model' needs a model of the image's scene "
                                 f"(load it with electrolocation.twin.images.load_image)")
            kw["off_grid_model"] = model_for(kw["scene_text"])
        return cls(**kw)


@dataclass(frozen=True)
class GainImages:
    """One scene's electric images at several amplifier gains (paper VII: a high gain for detection,
    a low one for precision). ``gains[i]`` is the total amplifier gain ``images[i]`` was recorded
    (or modelled) at; the first is the gain a run starts at, the scene's own. The filter weighs
    each reading with the image of the gain it was taken at (:func:`electrolocation.estimator.loop.localise`).
    """

    gains: tuple[float, ...]
    images: tuple[ElectricImage, ...]

    def __post_init__(self):
        gains = tuple(float(g) for g in self.gains)
        object.__setattr__(self, "gains", gains)
        object.__setattr__(self, "images", tuple(self.images))
        if not gains or len(gains) != len(self.images):
            raise ImageError(f"GainImages: need one image per gain, got {len(gains)} gain(s) and "
                             f"{len(self.images)} image(s)")
        if not all(np.isfinite(g) and g > 0 for g in gains):
            raise ImageError(f"GainImages.gains must be > 0, got {gains}")
        if len(set(gains)) != len(gains):
            raise ImageError(f"GainImages.gains repeats a gain: {gains}")
        for im in self.images:
            if not isinstance(im, ElectricImage):
                raise ImageError(f"GainImages.images: expected ElectricImage, got {type(im).__name__}")
        rails = {float(im.rail_v) for im in self.images}
        if len(rails) != 1:
            raise ImageError(f"GainImages: the images have different rails {sorted(rails)}")

    @classmethod
    def single(cls, image: ElectricImage, gain: float = 1.0) -> "GainImages":
        return cls((float(gain),), (image,))

    def __len__(self) -> int:
        return len(self.gains)

    def image_for(self, gain: float) -> ElectricImage:
        for g, im in zip(self.gains, self.images):
            if abs(g - float(gain)) <= 1e-9 * max(abs(g), 1.0):
                return im
        raise ImageError(f"no electric image for gain {gain!r} (have {', '.join(f'{g:g}' for g in self.gains)})")


def _rail_from_scene(text: str) -> float:
    if not text:
        return 10.0
    return parse_scene(text, source="<image scene>").amplifier.rail_v
