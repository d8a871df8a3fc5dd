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
  Agreement with ``exact`` is measured by tests/estimator/test_controllers.py
  and bench/bench_controller.py on belief states from real runs.

``info-gain`` (beyond the paper; section IV says controller #2 "attempts to maximize the
expected information gain", which the vote approximates) picks the option whose next reading
has the greatest mutual information with the target position, the expected reduction of the
belief's entropy: I_k = H(z_k) - H(z_k | theta). Under the particle belief z_k is the mixture
sum_i w_i N(ave_ik, var_ik), censored at the rails like the real update (the readings at each
rail are atoms of probability P_hi = sum_i w_i Phi((ave_ik - rail)/sd_ik), and the mirror at
-rail). ``H(z | theta) = sum_i w_i h(ave_ik, sd_ik)`` is closed form (the entropy of one censored
Gaussian: its part inside the rails plus its two atoms). ``H(z)`` is the mixture's: its density
inside the rails is evaluated on the fast vote's z-grid (spacing sd_min / 4 over [-rail, +rail])
and integrated by the trapezoid rule (-p log p), plus -P log P for the atoms. A Gaussian of
width >= 4 grid steps is integrated to far below the differences between options.

* ``exact``: the mixture density summed over every particle at every grid node (K x G x M
  Gaussians).
* ``fast`` (default): the same density by the fast vote's binning (linear in z and in log sd,
  one matrix product per sd class): about 0.5 % wider kernels, nothing else.

Gain switching: every controller accepts ``option_images``, one image per option (an option is
then a move and the amplifier gain to read at, each with the image of its gain); the costs and
the information of each option are predicted with its own image. Without it every option uses
the filter's image, exactly as before.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from electrolocation.estimator.particles import RAIL_TOL_V
from electrolocation.models.scene import Box

N_OPTIONS = 16
OPTION_HALF_SIDE_M = 0.010
CONTROLLERS = ("random-walk", "min-variance", "expected-variance", "info-gain")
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

    def choose(self, pf, options_xy_m, rng: np.random.Generator, option_images=None) -> Decision:
        return Decision(int(rng.integers(len(options_xy_m))))


def _lookup(pf, options_xy_m, option_images):
    """ave, var (K, M) of every particle (M) seen from every option (K): the filter's image, or
    each option's own, plus the known clutter's reading at each option if the filter has one."""
    rel = pf.particles[None, :, :] - np.asarray(options_xy_m, float)[:, None, :]
    look = getattr(pf, "lookup_relative", None)
    if look is None:                        # a belief without it: the image's own lookup
        def look(image, r):
            return image.lookup(r)
    if option_images is None:
        ave, var = look(pf.image, rel)
    else:
        if len(option_images) != len(rel):
            raise ValueError(f"option_images: {len(option_images)} image(s) for {len(rel)} option(s)")
        ave, var = np.empty(rel.shape[:2]), np.empty(rel.shape[:2])
        groups: dict[int, list[int]] = {}
        for k, im in enumerate(option_images):
            groups.setdefault(id(im), []).append(k)
        for ks in groups.values():
            ave[ks], var[ks] = look(option_images[ks[0]], rel[ks])
    if getattr(pf, "clutter", None) is not None:      # the known clutter's reading at each option
        ave = pf.clutter.predict_ave(ave, options_xy_m, pf.image.rail_v)
    return ave, var


def _sd_base(pf, option_images) -> float:
    images = [pf.image] if option_images is None else option_images
    return float(np.sqrt(min(im.var_floor_v2 for im in images)))


def _predictions(pf, options_xy_m, option_images=None):
    """ave, var (K, M) of every particle for every option, and (M, 4) centred moments."""
    p = pf.particles
    ave, var = _lookup(pf, options_xy_m, option_images)
    q = p - p.mean(axis=0)
    mom = np.column_stack([np.ones(len(p)), q, (q ** 2).sum(axis=1)])
    return ave, var, mom


def _trace(s):
    """(..., 4) sums -> (...) trace of the weighted covariance."""
    s0 = s[..., 0]
    return s[..., 3] / s0 - (s[..., 1] / s0) ** 2 - (s[..., 2] / s0) ** 2


def _censored_sums(ave, sd, mom, rail):
    """(K, 4) sums for an observation at +rail and at -rail."""
    from electrolocation.estimator import kernels    # numba, imported when first needed
    hi, lo = np.zeros((len(ave), mom.shape[1])), np.zeros((len(ave), mom.shape[1]))
    kernels.censored_sums(np.ascontiguousarray(ave, dtype=float), np.ascontiguousarray(sd, dtype=float),
                          np.ascontiguousarray(mom, dtype=float), float(rail), hi, lo)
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


def _sd_classes(sd, base: float, class_step: float) -> tuple[np.ndarray, int, int]:
    """The sd classes of the binned sums: each prediction's class coordinate log(sd / base) in
    steps of log(1 + class_step), the lowest class and the number of classes (one spare above)."""
    fc = np.log(sd / base) / np.log1p(class_step)
    c_lo = int(np.floor(fc.min()))
    return fc, c_lo, int(np.floor(fc.max())) - c_lo + 2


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
    ave = np.ascontiguousarray(ave, dtype=float)
    fc, c_lo, n_cls = _sd_classes(sd, base, class_step)
    from electrolocation.estimator import kernels    # numba, imported when first needed
    binned = np.zeros((n_cls, 4 * k_opts, n_grid))
    kernels.bin_linear(ave, fc, np.ascontiguousarray(mom), z0, h, 0.0, n_grid, c_lo, n_cls, binned)
    # table[j, k, g'] = sum_c sum_g binned[c, j, k, g] N(z_g'; z_g, sd_c): positive matrix products
    table = np.zeros((4 * k_opts, n_grid))
    for c in range(n_cls):
        b = binned[c]
        if b[:k_opts].any():
            table += b @ _class_kernel(n_grid, h, base * (1 + class_step) ** (c + c_lo))
    table = table.reshape(4, k_opts, n_grid)
    # read back at each voter's expected observation (a positive combination again), the trace
    out = np.empty((k_opts, m))
    kernels.read_trace(ave, table, z0, h, n_grid, rail_v - RAIL_TOL_V, -rail_v + RAIL_TOL_V,
                       np.ascontiguousarray(hi), np.ascontiguousarray(lo), out)
    return out


class MinVariance:
    name = "min-variance"

    def __init__(self, method: str = "fast"):
        if method not in METHODS:
            raise ValueError(f"MinVariance: method must be one of {METHODS}, got {method!r}")
        self.method = method

    def costs(self, pf, options_xy_m, option_images=None) -> np.ndarray:
        """(K, M) cost of each option for each voter."""
        ave, var, mom = _predictions(pf, options_xy_m, option_images)
        if self.method == "fast":
            return costs_fast(ave, var, mom, rail_v=pf.image.rail_v, sd_base=_sd_base(pf, option_images))
        return costs_exact(ave, var, mom, rail_v=pf.image.rail_v)

    def choose(self, pf, options_xy_m, rng: np.random.Generator, option_images=None) -> Decision:
        c = self.costs(pf, options_xy_m, option_images)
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

    def choose(self, pf, options_xy_m, rng: np.random.Generator, option_images=None) -> Decision:
        c = self.costs(pf, options_xy_m, option_images)
        w = pf.weights
        expected = np.where(np.isfinite(c), c, np.nan) @ w / np.sum(w)
        expected = np.where(np.isfinite(expected), expected, np.inf)
        return Decision(int(np.argmin(expected)), None)


_SQRT_2PI = float(np.sqrt(2 * np.pi))


def _z_grid(rail_v: float, sd_base: float, oversample: float = 4.0, max_grid: int = 1024):
    """(n, h): the z-grid over [-rail, +rail] with spacing sd_base / oversample (at most max_grid nodes)."""
    n = int(min(max_grid, np.ceil(2 * rail_v * oversample / sd_base) + 1))
    return n, 2 * rail_v / (n - 1)


def _trapezoid(n: int, h: float) -> np.ndarray:
    t = np.full(n, h)
    t[[0, -1]] = 0.5 * h
    return t


def conditional_entropy(ave, sd, rail_v: float) -> np.ndarray:
    """Entropy [nats] of one Gaussian N(ave, sd^2) censored at +/- rail: its density inside the
    rails plus its two atoms (broadcasts)."""
    from scipy.special import ndtr, xlogy        # imported when used: scipy.special costs a CLI 0.4-0.8 s
    ave, sd = np.broadcast_arrays(np.asarray(ave, float), np.asarray(sd, float))
    out = np.log(sd) + 0.5 * np.log(2 * np.pi * np.e)      # a Gaussian far inside both rails
    near = (rail_v - np.abs(ave)) < 9.0 * sd                # the rest (Phi(-9) ~ 1e-19)
    if near.any():
        a_, s_ = ave[near], sd[near]
        a = (-rail_v - a_) / s_
        b = (rail_v - a_) / s_
        pa, pb = ndtr(a), ndtr(b)
        phia, phib = np.exp(-0.5 * a ** 2) / _SQRT_2PI, np.exp(-0.5 * b ** 2) / _SQRT_2PI
        inside = pb - pa
        h_in = inside * (np.log(s_) + 0.5 * np.log(2 * np.pi)) + 0.5 * (inside - (b * phib - a * phia))
        p_hi = ndtr(-b)
        out = out.copy()
        out[near] = h_in - xlogy(p_hi, p_hi) - xlogy(pa, pa)
    return out


def _density_exact(ave, sd, w, n_grid, h, rail_v, chunk: int = 64) -> np.ndarray:
    """(K, G) sum_i w_i N(z_g; ave_ki, sd_ki^2) at every grid node, summed directly."""
    k_opts, m = ave.shape
    zg = -rail_v + np.arange(n_grid) * h
    out = np.empty((k_opts, n_grid))
    inv = 1.0 / sd
    coef = w[None, :] * inv / _SQRT_2PI
    for s in range(0, n_grid, chunk):
        z = zg[s:s + chunk]
        g = np.exp(-0.5 * ((z[None, :, None] - ave[:, None, :]) * inv[:, None, :]) ** 2)
        out[:, s:s + chunk] = np.einsum("kgm,km->kg", g, coef)
    return out


def _density_fast(ave, sd, w, n_grid_in, h, rail_v, base, class_step: float = 0.15) -> np.ndarray:
    """The same (K, G) density by linear binning in z and in log sd, one matrix product per class.
    Predictions beyond a rail (none from a clipped image) are binned on nodes added past it."""
    k_opts, m = ave.shape
    ext = int(min(np.ceil(max(float(np.abs(ave).max()) - rail_v, 0.0) / h), n_grid_in))
    n_grid = n_grid_in + 2 * ext
    fc, c_lo, n_cls = _sd_classes(sd, base, class_step)
    from electrolocation.estimator import kernels    # numba, imported when first needed
    binned = np.zeros((n_cls, k_opts, n_grid))
    kernels.bin_linear(np.ascontiguousarray(ave, dtype=float), fc, np.ascontiguousarray(w, dtype=float)[:, None],
                       -rail_v, h, float(ext), n_grid, c_lo, n_cls, binned)
    out = np.zeros((k_opts, n_grid))
    for c in range(n_cls):
        b = binned[c]
        if b.any():
            out += b @ _class_kernel(n_grid, h, base * (1 + class_step) ** (c + c_lo))
    return out[:, ext:ext + n_grid_in] / _SQRT_2PI


def mutual_information(ave, var, weights, *, rail_v: float, method: str = "fast", sd_base: float | None = None,
                       oversample: float = 4.0, max_grid: int = 1024) -> np.ndarray:
    """(K,) mutual information [nats] between option k's next reading and the target position,
    under the particle belief (module docstring). ``ave``, ``var``: (K, M) predictions;
    ``weights``: (M,) belief weights; ``sd_base``: a lower bound of every sd (fixes the grid)."""
    if method not in METHODS:
        raise ValueError(f"mutual_information: method must be one of {METHODS}, got {method!r}")
    from scipy.special import ndtr, xlogy
    ave = np.asarray(ave, float)
    sd = np.sqrt(np.asarray(var, float))
    w = np.asarray(weights, float)
    w = w / w.sum()
    sd_min = float(sd.min())
    base = sd_min if sd_base is None or sd_base > sd_min else float(sd_base)
    n_grid, h = _z_grid(rail_v, base, oversample, max_grid)
    h_cond = conditional_entropy(ave, sd, rail_v) @ w
    near = (rail_v - np.abs(ave)) < 9.0 * sd
    p_hi, p_lo = np.zeros(len(ave)), np.zeros(len(ave))
    if near.any():
        kk, mm = np.nonzero(near)
        a_, s_ = ave[near], sd[near]
        p_hi = np.bincount(kk, weights=ndtr((a_ - rail_v) / s_) * w[mm], minlength=len(ave))
        p_lo = np.bincount(kk, weights=ndtr((-rail_v - a_) / s_) * w[mm], minlength=len(ave))
    if method == "fast":
        dens = _density_fast(ave, sd, w, n_grid, h, rail_v, base)
    else:
        dens = _density_exact(ave, sd, w, n_grid, h, rail_v)
    dens = np.maximum(dens, 0.0)
    h_z = -(xlogy(dens, dens) @ _trapezoid(n_grid, h)) - xlogy(p_hi, p_hi) - xlogy(p_lo, p_lo)
    return h_z - h_cond


class InfoGain:
    """Beyond the paper: the option of greatest expected information gain (module docstring)."""

    name = "info-gain"

    def __init__(self, method: str = "fast"):
        if method not in METHODS:
            raise ValueError(f"InfoGain: method must be one of {METHODS}, got {method!r}")
        self.method = method

    def gains(self, pf, options_xy_m, option_images=None) -> np.ndarray:
        """(K,) expected information gain [nats] of each option."""
        ave, var = _lookup(pf, options_xy_m, option_images)
        return mutual_information(ave, var, pf.weights, rail_v=pf.image.rail_v, method=self.method,
                                  sd_base=_sd_base(pf, option_images))

    def choose(self, pf, options_xy_m, rng: np.random.Generator, option_images=None) -> Decision:
        g = self.gains(pf, options_xy_m, option_images)
        g = np.where(np.isfinite(g), g, -np.inf)
        return Decision(int(np.argmax(g)), None)


def make_controller(name: str, *, method: str = "fast"):
    if name == "random-walk":
        return RandomWalk()
    if name == "min-variance":
        return MinVariance(method)
    if name == "expected-variance":
        return ExpectedVariance(method)
    if name == "info-gain":
        return InfoGain(method)
    raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")
