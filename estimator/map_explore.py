"""Exploring for the map (electrolocation.estimator.mapping): the information a reading is expected
to bring at each candidate move, and the raster baseline."""

from __future__ import annotations

import numpy as np

from electrolocation.estimator.map_dictionary import Atoms
from electrolocation.estimator.map_model import PRIOR_AMPLITUDE, design, object_gradient


def amplitude_variances(a_levels, sigma_v: float, prior_sd: float = PRIOR_AMPLITUDE) -> np.ndarray:
    """(L, G) posterior variance of each candidate's amplitude, taken alone, given design rows (L, N, G)."""
    return 1.0 / (1.0 / prior_sd ** 2 + np.einsum("lng,lng->lg", a_levels, a_levels) / sigma_v ** 2)


def information_gain(options_xy_m, atoms: Atoms, grid_xy_m, variances, found, *, sigma_v: float) -> np.ndarray:
    """(K,) expected information [nats] of one reading at each option (module docstring)."""
    opts = np.atleast_2d(np.asarray(options_xy_m, float))
    a = design(atoms, grid_xy_m, opts)                                  # (L, K, G)
    explore = 0.5 * np.log1p(variances[:, None, :] * a * a / sigma_v ** 2).sum(axis=(0, 2))
    pin = np.zeros(len(opts))
    for o in found:
        if not np.all(np.isfinite(o.cov_m2)):
            continue
        j = o.amplitude * object_gradient(atoms, o, o.xy_m[None, :] - opts, o.yaw_rad)     # (K, 2)
        # log det(I + P j j^T / s^2) = log(1 + j^T P j / s^2)
        pin += 0.5 * np.log1p(np.einsum("ki,ij,kj->k", j, o.cov_m2, j) / sigma_v ** 2)
    return explore + pin


def raster_path(box, spacing_m: float) -> np.ndarray:
    """(N, 2) a boustrophedon over ``box`` with rows and columns ``spacing_m`` apart."""
    nx = int(np.floor((box.x_max_m - box.x_min_m) / spacing_m + 1e-9)) + 1
    ny = int(np.floor((box.y_max_m - box.y_min_m) / spacing_m + 1e-9)) + 1
    xs = box.x_min_m + (box.x_max_m - box.x_min_m - (nx - 1) * spacing_m) / 2 + np.arange(nx) * spacing_m
    ys = box.y_min_m + (box.y_max_m - box.y_min_m - (ny - 1) * spacing_m) / 2 + np.arange(ny) * spacing_m
    rows = [np.column_stack([xs if i % 2 == 0 else xs[::-1], np.full(nx, y)]) for i, y in enumerate(ys)]
    return np.vstack(rows)
