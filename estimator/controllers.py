"""Control options and the two controllers of paper section IV.

Options: 16 each step, "stay" (index 0) plus 15 drawn uniformly from the
20 mm square centred on the carriage, clipped to the workspace.

``random-walk`` (controller #1) picks one option uniformly at random.

``min-variance`` (controller #2) is particle voting. Voter j (every particle,
by default) assumes the truth is at its own position p_j. For option k it
takes the expected observation z_jk = ave(p_j - c_k) and reweights the cloud
with it: w_i = N(z_jk; ave(p_i - c_k), var(p_i - c_k)), or, when z_jk is at a
rail, the censored weight Phi((ave_i - rail)/sd_i) (the same saturation
policy as the real update, electrolocation.estimator.particles). Its cost for option k is the
spatial variance the reweighted cloud would have, trace(P_jk); it votes for
the option of least cost, and the option with most votes wins (ties: lowest
index, so "stay" wins ties). The paper resamples the simulated cloud before
measuring its variance; the weighted variance used here is the expectation of
that resampled variance (up to the factor (M-1)/M), without its sampling noise.

Two methods give the same decision rule:

* ``exact``: every voter against every particle, 16 x M x M Gaussians,
  chunked over voters.
* ``fast`` (default): for each option, the four sums the trace needs,
  S0, S1x, S1y, S2 = sum_i g_i(z) (1, x_i, y_i, |p_i|^2), are a 1-D kernel
  sum in observation space. The particles' predictions are linearly binned on
  a z-grid of spacing sd_min / 4 over [-rail, +rail] and, in log sd, on sd
  classes 15 % apart; the bins are convolved with each class's Gaussian (one
  matrix product) and read back at each voter's z_jk by linear
  interpolation. Every step is a combination with positive weights, so the
  cost is exactly the weighted variance under slightly smoothed Gaussian
  weights (the grid hats widen them by about 0.5 %), with no cancellation. Censored
  observations do not depend on the voter and are summed directly.
  Agreement with ``exact`` is measured by tests/test_estimator_controllers.py
  and bench/bench_controller.py on belief states from real runs.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from electrolocation.estimator.particles import RAIL_TOL_V
from electrolocation.models.scene import Box

N_OPTIONS = 16
OPTION_HALF_SIDE_M = 0.010
CONTROLLERS = ("random-walk", "min-variance", "expected-variance")
METHODS = ("fast", "exact")


def make_options(carriage_xy_m, limits: Box, rng: np.random.Generator, *, n: int = N_OPTIONS,
                 half_side_m: float = OPTION_HALF_SIDE_M) -> np.ndarray:
    """(n, 2) candidate carriage positions [m]: stay, then n-1 uniform in the square, clipped."""
    c = limits.clip(np.asarray(carriage_xy_m, float).reshape(2))
    moves = rng.uniform(-half_side_m, half_side_m, size=(n - 1, 2))
    return np.vstack([c[None], limits.clip(c[None] + moves)])


@dataclass(frozen=True)
class Decision:
    index: int
    votes: np.ndarray | None = None      # (K,) votes per option (min-variance)


class RandomWalk:
    name = "random-walk"

    def choose(self, pf, options_xy_m, rng: np.random.Generator) -> Decision:
        return Decision(int(rng.integers(len(options_xy_m))))


def _predictions(pf, options_xy_m):
    """ave, var (K, M) of every particle for every option, and (M, 4) centred moments."""
    p = pf.particles
    rel = p[None, :, :] - np.asarray(options_xy_m, float)[:, None, :]
    ave, var = pf.image.lookup(rel)
    if getattr(pf, "clutter", None) is not None:      # the known clutter's reading at each option
        ave = pf.clutter.predict_ave(ave, options_xy_m, pf.image.rail_v)
    q = p - p.mean(axis=0)
    mom = np.column_stack([np.ones(len(p)), q, (q ** 2).sum(axis=1)])
    return ave, var, mom


def _trace(s):
    """(..., 4) sums -> (...) trace of the weighted covariance."""
    s0 = s[..., 0]
    return s[..., 3] / s0 - (s[..., 1] / s0) ** 2 - (s[..., 2] / s0) ** 2


def _censored_sums(ave, sd, mom, rail):
    """(K, 4) sums for an observation at +rail and at -rail."""
    hi = ndtr((ave - rail) / sd) @ mom
    lo = ndtr((-rail - ave) / sd) @ mom
    return hi, lo


def costs_exact(ave, var, mom, *, rail_v: float, chunk: int = 256) -> np.ndarray:
    """(K, M) trace of the reweighted covariance for each option and voter (all pairs)."""
    k_opts, m = ave.shape
    sd = np.sqrt(var)
    hi, lo = _censored_sums(ave, sd, mom, rail_v)
    out = np.empty((k_opts, m))
    inv_sd = 1.0 / sd
    for k in range(k_opts):
        a, isd = ave[k], inv_sd[k]
        for s in range(0, m, chunk):
            z = a[s:s + chunk]
            g = np.exp(-0.5 * ((z[:, None] - a[None, :]) * isd[None, :]) ** 2) * isd[None, :]
            sums = g @ mom
            sums[z >= rail_v - RAIL_TOL_V] = hi[k]
            sums[z <= -rail_v + RAIL_TOL_V] = lo[k]
            out[k, s:s + chunk] = _trace(sums)
    return out


@functools.lru_cache(maxsize=64)
def _class_kernel(n_grid: int, h: float, sd: float) -> np.ndarray:
    """(G, G) N(z_g'; z_g, sd^2) * sqrt(2 pi) on the z-grid: one sd class's convolution matrix."""
    zg = np.arange(n_grid) * h
    d = zg[:, None] - zg[None, :]
    return np.exp(-0.5 * (d / sd) ** 2) / sd


def costs_fast(ave, var, mom, *, rail_v: float, sd_base: float | None = None, oversample: float = 4.0,
               class_step: float = 0.15, max_grid: int = 1024) -> np.ndarray:
    """(K, M) the same costs as :func:`costs_exact`, by binned kernel sums (module docstring).

    ``sd_base``: a lower bound of every sd (the image's variance floor); it fixes
    the grid and the classes so that their kernels are cached between calls.
    """
    k_opts, m = ave.shape
    sd = np.sqrt(var)
    hi, lo = _censored_sums(ave, sd, mom, rail_v)
    sd_min = float(sd.min())
    base = sd_min if sd_base is None or sd_base > sd_min else float(sd_base)
    n_grid = int(min(max_grid, np.ceil(2 * rail_v * oversample / base) + 1))
    h = 2 * rail_v / (n_grid - 1)
    z0 = -rail_v
    # linear binning in z (grid h) and in log sd (classes class_step apart): all weights >= 0
    fz = np.clip((ave - z0) / h, 0.0, n_grid - 1.0)
    gz = np.minimum(fz.astype(np.intp), n_grid - 2)
    tz = fz - gz
    fc = np.log(sd / base) / np.log1p(class_step)
    c_lo = int(np.floor(fc.min()))
    n_cls = int(np.floor(fc.max())) - c_lo + 2
    gc = np.minimum(fc.astype(np.intp) - c_lo, n_cls - 2)
    tc = fc - c_lo - gc
    kk = np.arange(k_opts)[:, None]
    size = k_opts * n_cls * n_grid
    idx, wt = [], []
    for dc, wc in ((0, 1 - tc), (1, tc)):
        for dz, wz in ((0, 1 - tz), (1, tz)):
            idx.append(((gc + dc) * k_opts * n_grid + kk * n_grid + gz + dz).ravel())
            wt.append((wc * wz).ravel())
    idx, wt = np.concatenate(idx), np.concatenate(wt)
    binned = np.empty((n_cls, 4, k_opts * n_grid))
    for j in range(4):
        mj = np.tile(np.broadcast_to(mom[:, j][None, :], ave.shape).ravel(), 4)
        binned[:, j, :] = np.bincount(idx, weights=wt * mj, minlength=size).reshape(n_cls, k_opts * n_grid)
    binned = binned.reshape(n_cls, 4 * k_opts, n_grid)
    # table[j, k, g'] = sum_c sum_g binned[c, j, k, g] N(z_g'; z_g, sd_c): positive matrix products
    table = np.zeros((4 * k_opts, n_grid))
    for c in range(n_cls):
        b = binned[c]
        if b[:k_opts].any():
            table += b @ _class_kernel(n_grid, h, base * (1 + class_step) ** (c + c_lo))
    table = table.reshape(4, k_opts, n_grid)
    # read back at each voter's expected observation (a positive combination again)
    sums = np.empty((k_opts, m, 4))
    for j in range(4):
        tj = table[j]
        sums[..., j] = (1 - tz) * tj[kk, gz] + tz * tj[kk, gz + 1]
    up = ave >= rail_v - RAIL_TOL_V
    dn = ave <= -rail_v + RAIL_TOL_V
    sums[up] = np.broadcast_to(hi[:, None, :], sums.shape)[up]
    sums[dn] = np.broadcast_to(lo[:, None, :], sums.shape)[dn]
    return _trace(sums)


class MinVariance:
    name = "min-variance"

    def __init__(self, method: str = "fast"):
        if method not in METHODS:
            raise ValueError(f"MinVariance: method must be one of {METHODS}, got {method!r}")
        self.method = method

    def costs(self, pf, options_xy_m) -> np.ndarray:
        """(K, M) cost of each option for each voter."""
        ave, var, mom = _predictions(pf, options_xy_m)
        if self.method == "fast":
            return costs_fast(ave, var, mom, rail_v=pf.image.rail_v, sd_base=float(np.sqrt(pf.image.var_floor_v2)))
        return costs_exact(ave, var, mom, rail_v=pf.image.rail_v)

    def choose(self, pf, options_xy_m, rng: np.random.Generator) -> Decision:
        c = self.costs(pf, options_xy_m)
        c = np.where(np.isfinite(c), c, np.inf)
        best = np.argmin(c, axis=0)
        w = pf.weights
        votes = np.bincount(best, weights=w * len(w), minlength=len(options_xy_m))
        return Decision(int(np.argmax(votes)), votes)


class ExpectedVariance(MinVariance):
    """Beyond the paper: the one-step Bayes choice the vote approximates.

    Instead of letting each voter pick its own best option and counting votes,
    average each option's cost over the voters, weighted by their belief weight:
    sum_j w_j trace(P_jk) is the expected posterior variance of option k under the
    current belief, and the option that minimises it wins. Same costs as
    ``min-variance`` (either method), so the same speed; a vote throws away by how
    much an option wins for each voter, this keeps it.
    """

    name = "expected-variance"

    def choose(self, pf, options_xy_m, rng: np.random.Generator) -> Decision:
        c = self.costs(pf, options_xy_m)
        w = pf.weights
        expected = np.where(np.isfinite(c), c, np.nan) @ w / np.sum(w)
        expected = np.where(np.isfinite(expected), expected, np.inf)
        return Decision(int(np.argmin(expected)), None)


def make_controller(name: str, *, method: str = "fast"):
    if name == "random-walk":
        return RandomWalk()
    if name == "min-variance":
        return MinVariance(method)
    if name == "expected-variance":
        return ExpectedVariance(method)
    raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")
