"""What every filter weighs a reading with: the likelihood, the misfit test, the weights' arithmetic.

Each filter (:mod:`electrolocation.estimator.importance`, :mod:`electrolocation.estimator.move`) asks
this module, and nothing here knows which filter asks:

* :func:`log_likelihood`: the Gaussian likelihood of readings per particle, censored at the rails
  (a reading at ``|z| >= rail - RAIL_TOL_V`` only says the true value is beyond the rail:
  ``P(reading >= rail) = Phi((ave - rail) / sd)``, mirrored for the negative rail).
* :func:`reading_log_likelihood`: the choice between the clutter's likelihood
  (:class:`electrolocation.estimator.clutter.ClutterModel`, a Student-t with ``unknown`` clutter)
  and the Gaussian, with NaN as -inf: the one place that choice is made.
* :func:`least_misfit`: the smallest ``|mean(z) - ave| / sqrt(var / n)`` over the particles, the
  test for a reading no particle explains (the importance filters' misfit tempering, resample-move's
  "lost" test).
* :func:`weighted_cov`: the weighted covariance of a cloud (the paper's P, and resample-move's
  proposal scale over x, y and the height).
* :func:`logsumexp`, :func:`ess_of`, :func:`largest_beta`: normalising log-weights, the effective
  sample size, and the largest power of a likelihood that keeps a given effective sample (the
  depletion guard, and resample-move's tempering stages).

Speed only: the one-dimensional cases run compiled loops (:mod:`electrolocation.estimator.kernels`)
that do numpy's operations in numpy's order, so the numbers are the plain numpy form's, which each
function also holds for the other shapes (tests/estimator/test_particles.py checks them bit for bit).
numba and scipy.special are imported where first used (:func:`_kernels`, :func:`_log_ndtr`): a command
that never weighs a reading does not pay their start-up (numba ~0.5 s, scipy.special 0.4-0.8 s).
"""

from __future__ import annotations

import numpy as np

from electrolocation.estimator.backend import readings_mean

RAIL_TOL_V = 1e-6
_LOG_2PI = float(np.log(2 * np.pi))


def _kernels():
    """The compiled loops (numba), imported when first needed."""
    from electrolocation.estimator import kernels
    return kernels


def _log_ndtr(x):
    """scipy's ``log_ndtr``, imported when first used (scipy.special costs a CLI 0.4-0.8 s)."""
    from scipy.special import log_ndtr
    return log_ndtr(x)


def logsumexp(a) -> float:
    """log(sum(exp(a))) of a 1-D array, shifted by its largest entry: -inf if every entry is -inf,
    +inf if one is +inf, NaN if one is NaN. The filters' only use, written out:
    ``scipy.special.logsumexp`` spends about 0.4 ms a call at M = 2,500 handling its arguments."""
    top = np.max(a)
    if not np.isfinite(top):
        return float(top)
    return float(top + np.log(np.sum(np.exp(a - top))))


def split_readings(z, rail_v: float):
    """The readings ``z`` (1-D, finite) that are not at a rail, and the masks of those at the high
    and the low rail."""
    hi = z >= rail_v - RAIL_TOL_V
    lo = z <= -rail_v + RAIL_TOL_V
    return z[~(hi | lo)], hi, lo


def log_likelihood(z_v, ave_v, var_v, *, rail_v: float) -> np.ndarray:
    """Log-likelihood of readings for each particle (the Gaussian, censored at the rails).

    Args:
        z_v: (R,) readings [V]; NaN readings must be removed first.
        ave_v, var_v: (...) predicted mean [V] and variance [V^2] per particle.
        rail_v: saturation level; readings at +/- rail are censored.
    Returns:
        (...) sum over readings of log p(z_r | particle).
    """
    z = np.atleast_1d(np.asarray(z_v, float))
    ave = np.asarray(ave_v, float)
    sd = np.sqrt(np.asarray(var_v, float))
    out = np.zeros(np.broadcast(ave, sd).shape)
    free, hi, lo = split_readings(z, rail_v)
    if free.size:
        # sum_r log N(z_r; ave, var) without an (R, M) array for R > 1
        s1, s2 = free.sum(), (free ** 2).sum()
        n = free.size
        if ave.ndim == 1 and ave.shape == sd.shape:
            # the numpy form's arithmetic in one pass, its log taken by numpy
            _kernels().gaussian_loglik(np.ascontiguousarray(ave), np.ascontiguousarray(sd), np.log(sd), float(s1),
                                       float(s2), n, 0.5 * n * _LOG_2PI, out)
        else:
            sq = s2 - 2 * ave * s1 + n * ave ** 2
            out += -0.5 * sq / sd ** 2 - n * np.log(sd) - 0.5 * n * _LOG_2PI
    if hi.any():
        out += hi.sum() * _log_ndtr((ave - rail_v) / sd)
    if lo.any():
        out += lo.sum() * _log_ndtr((-rail_v - ave) / sd)
    return out


def reading_log_likelihood(z, ave, var, *, rail_v: float, clutter=None) -> np.ndarray:
    """(M,) the log-likelihood of one update's readings ``z`` (finite) for particles predicting
    ``ave``, ``var`` (M,): the clutter's (``clutter.log_likelihood``) if there is clutter, else
    :func:`log_likelihood`; NaN as -inf. A fresh float array of ``ave``'s shape."""
    fn = clutter.log_likelihood if clutter is not None else log_likelihood
    ll = np.broadcast_to(np.asarray(fn(z, ave, var, rail_v=rail_v), float), np.shape(ave))
    return np.where(np.isnan(ll), -np.inf, ll)


def least_misfit(free, ave, var) -> float:
    """The smallest ``|mean(free) - ave| / sqrt(var / n)`` over the particles (``free``: the n readings
    not at a rail, n > 0), NaN skipped; inf if none is finite. A reading far from what every particle
    predicts has a large least misfit."""
    if ave.ndim == 1 and ave.shape == var.shape:
        return float(_kernels().least_misfit(readings_mean(free), np.ascontiguousarray(ave, dtype=float),
                                             np.ascontiguousarray(var, dtype=float), free.size))
    r = np.abs(free.mean() - ave) / np.sqrt(var / free.size)
    return float(np.nanmin(r)) if np.isfinite(r).any() else np.inf


def weighted_cov(points, w, mean=None) -> np.ndarray:
    """(d, d) covariance of ``points`` (M, d) for normalised weights ``w`` (M,), about their weighted
    mean ``mean`` (``w @ points`` if not given): ``D = points - mean``, ``(D * w[:, None]).T @ D``."""
    p = np.asarray(points)
    mu = w @ p if mean is None else mean
    if p.ndim == 2 and p.shape[1] == 2 and p.flags.c_contiguous and p.dtype == np.float64:
        # the two factors by a compiled loop, laid out as numpy lays them out (C order), so the
        # product is the same call on the same numbers
        d, dw = np.empty(p.shape), np.empty(p.shape)
        _kernels().deviations(p, float(mu[0]), float(mu[1]), np.ascontiguousarray(w, dtype=float), d, dw)
        return dw.T @ d
    d = p - mu
    return (d * w[:, None]).T @ d


def ess_of(lw, total) -> float:
    """The effective sample size of log-weights ``lw`` whose log-sum-exp is ``total`` (0 if not finite)."""
    return float(1.0 / np.sum(np.exp(2.0 * (lw - total)))) if np.isfinite(total) else 0.0


def largest_beta(log_w, ll, target: float, any_finite: bool | None = None, at_one=None) -> float:
    """Largest beta in (0, 1] with ESS(log_w + beta ll) >= ``target`` (bisection, 30 halvings, at
    least 1e-12); 1 if ``target <= 1`` or no entry of ``ll`` is finite. ``any_finite``: whether ``ll``
    has a finite entry, if known; ``at_one``: (log_w + ll, its log-sum-exp), if known (the caller's
    own, the same numbers ESS(1) would compute)."""
    if target <= 1.0 or not (np.isfinite(ll).any() if any_finite is None else any_finite):
        return 1.0

    def ess(b):
        lw = log_w + b * ll
        return ess_of(lw, logsumexp(lw))

    if at_one is not None and ess_of(*at_one) >= target:
        return 1.0
    ll = np.where(np.isfinite(ll), ll, -np.inf)
    if at_one is None and ess(1.0) >= target:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if ess(mid) >= target:
            lo = mid
        else:
            hi = mid
    return max(lo, 1e-12)
