"""The carriage table (:mod:`electrolocation.twin.bem`): a scene's differential reading tabulated
on a uniform carriage-pose grid and read by cubic convolution (Keys, a = -1/2), with its compiled
one-point form."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _keys_weights(t, w):
    t2, t3 = t * t, t * t * t
    w[0] = -0.5 * t3 + t2 - 0.5 * t
    w[1] = 1.5 * t3 - 2.5 * t2 + 1
    w[2] = -1.5 * t3 + 2 * t2 + 0.5 * t
    w[3] = 0.5 * t3 - 0.5 * t2


@nb.njit(cache=True)
def _table_point(values, padded, x0, y0, hx, hy, x, y):
    """:meth:`CarriageTable.signal_v` at one carriage position, the same sums in the same order."""
    nx, ny = values.shape
    fx, fy = (x - x0) / hx, (y - y0) / hy
    if not (fx >= 0 and fx <= nx - 1 and fy >= 0 and fy <= ny - 1):
        return math.nan
    ix, iy = min(max(int(math.floor(fx)), 0), nx - 2), min(max(int(math.floor(fy)), 0), ny - 2)
    tx, ty = fx - ix, fy - iy
    wx, wy = np.empty(4), np.empty(4)
    _keys_weights(tx, wx)
    _keys_weights(ty, wy)
    out = 0.0
    for a in range(4):
        for b in range(4):
            out += wx[a] * wy[b] * padded[ix + a, iy + b]
    if math.isnan(out):
        out = ((1 - tx) * (1 - ty) * values[ix, iy] + tx * (1 - ty) * values[ix + 1, iy]
               + (1 - tx) * ty * values[ix, iy + 1] + tx * ty * values[ix + 1, iy + 1])
    return out


@dataclass
class CarriageTable:
    """A reading tabulated on a uniform carriage-pose grid, read by cubic convolution (Keys,
    a = -1/2: third order, 16 nodes a reading; the edge rows extrapolated linearly)."""

    x_m: np.ndarray
    y_m: np.ndarray
    values_v: np.ndarray        # (nx, ny)

    def __post_init__(self):
        v = self.values_v
        # one extra node on each side, linearly extrapolated, so every stencil has its 4 x 4 nodes
        v = np.vstack([2 * v[:1] - v[1:2], v, 2 * v[-1:] - v[-2:-1]])
        self._padded = np.hstack([2 * v[:, :1] - v[:, 1:2], v, 2 * v[:, -1:] - v[:, -2:-1]])
        self._hx, self._hy = self.x_m[1] - self.x_m[0], self.y_m[1] - self.y_m[0]

    @staticmethod
    def _weights(t):
        t2, t3 = t * t, t * t * t
        return np.stack([-0.5 * t3 + t2 - 0.5 * t, 1.5 * t3 - 2.5 * t2 + 1, -1.5 * t3 + 2 * t2 + 0.5 * t,
                         0.5 * t3 - 0.5 * t2], axis=-1)

    def signal_point(self, x_m: float, y_m: float) -> float:
        """:meth:`signal_v` at one carriage position, compiled (no array set-up): NaN outside the grid."""
        return _table_point(self.values_v, self._padded, float(self.x_m[0]), float(self.y_m[0]), float(self._hx),
                            float(self._hy), float(x_m), float(y_m))

    def signal_v(self, xy_m) -> np.ndarray:
        """Readings [V] at carriage positions (N, 2); NaN outside the grid. A reading whose 4 x 4
        stencil touches a NaN node (a pose too near an object) falls back to the bilinear form of its
        cell's corners (second order), NaN only if one of those is NaN."""
        xy = np.atleast_2d(np.asarray(xy_m, float))
        fx = (xy[:, 0] - self.x_m[0]) / self._hx
        fy = (xy[:, 1] - self.y_m[0]) / self._hy
        nx, ny = len(self.x_m), len(self.y_m)
        ok = (fx >= 0) & (fx <= nx - 1) & (fy >= 0) & (fy <= ny - 1)
        ix = np.clip(np.floor(fx).astype(int), 0, nx - 2)
        iy = np.clip(np.floor(fy).astype(int), 0, ny - 2)
        tx, ty = fx - ix, fy - iy
        wx, wy = self._weights(tx), self._weights(ty)
        out = np.zeros(len(xy))
        p = self._padded
        for a in range(4):
            row = p[ix + a]                                  # padded index ix + a is node ix + a - 1
            for b in range(4):
                out += wx[:, a] * wy[:, b] * row[np.arange(len(xy)), iy + b]
        bad = np.isnan(out)
        if bad.any():
            v, i, j, u, w = self.values_v, ix[bad], iy[bad], tx[bad], ty[bad]
            out[bad] = ((1 - u) * (1 - w) * v[i, j] + u * (1 - w) * v[i + 1, j] + (1 - u) * w * v[i, j + 1]
                        + u * w * v[i + 1, j + 1])
        out[~ok] = np.nan
        return out

