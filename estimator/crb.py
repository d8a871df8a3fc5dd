"""The Cramer-Rao bound on the position error: the yardstick for the estimator's accuracy.

Measurement model, the filter's own (:mod:`electrolocation.estimator.particles`): with the
carriage at ``c`` and the truth at ``theta`` one reading is ``z ~ N(ave(theta - c), var(theta - c))``,
censored at +/- rail (a reading at the rail only says the value is beyond it).

Fisher information of one reading about theta (2 x 2)::

    I(theta) = kappa(ave, sd) * g g^T / var,        g = grad ave (theta - c)

with g the image's slope in the sensor frame (:meth:`ElectricImage.gradient`; the sensor-frame
point moves one for one with theta) and ``kappa`` in [0, 1] the share of a Gaussian's
information about its mean that survives censoring at both rails (a Tobit model)::

    kappa = Phi(b) - Phi(a) - (b phi(b) - a phi(a)) + phi(a)^2 / Phi(a) + phi(b)^2 / Phi(-b),
    a = (-rail - ave) / sd,  b = (rail - ave) / sd.

The first two terms are the readings inside the rails, the last two the readings at each rail.
Far inside the rails kappa = 1; a saturated lobe carries almost nothing, which is why a lower
gain can be worth more there. The slope of the variance is left out: a recorded var is a
10-reading estimate whose slope is noise, and the model's var does not depend on position.

Prior: the particles start uniform in a box. A uniform density has no finite Fisher information
(its edges break Van Trees' regularity condition), so the Gaussian of the same covariance stands
in for it: ``J_prior = diag(12 / W_x^2, 12 / W_y^2)``. It is exact for the linear-Gaussian case and
is negligible once a few informative readings are in.

The Bayesian (Van Trees) bound: ``E[(est - theta)(est - theta)^T] >= J^-1`` with
``J = J_prior + E_theta[sum_i n_i I_i(theta)]`` over the readings taken (n_i readings at step i, at
the carriage position and amplifier gain of that step). This module reports ``sqrt(trace J^-1)``,
the bound on the rms position error [m], in two forms:

* :func:`bound_at` ``(steps, prior, truth)``: the information evaluated at the true position,
  the per-trial yardstick (what an efficient estimator's rms error would be on this path);
* :func:`bound_over_belief` ``(steps, prior, particles, weights)``: its expectation over the
  belief, what the filter itself can know about its own accuracy.

For a 2-D Gaussian error of covariance C the median of |error| is 0.83 sqrt(trace C) when C is
isotropic, so an efficient estimator has a median error / CRB ratio of about 0.83.

The paths are chosen by the controller from earlier readings; the bound still holds with the
information averaged over the readings (Van Trees for adaptive designs), and a single trial's
value is one sample of it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from electrolocation.estimator.image import ElectricImage
from electrolocation.models.scene import Box

_LOG_2PI = float(np.log(2 * np.pi))
_KAPPA_ONE_SD = 12.0       # censoring_factor: kappa is exactly 1 this many sd inside both rails
_BATCH_POINTS = 100_000      # points per lookup in information(): a few MB of temporaries


@dataclass(frozen=True)
class Step:
    """Readings taken at one place: the image of the gain they were taken at, where the
    carriage was [m], and how many readings entered the update."""

    image: ElectricImage
    carriage_xy_m: np.ndarray
    n_readings: int = 1


def censoring_factor(ave_v, sd_v, rail_v: float) -> np.ndarray:
    """kappa (module docstring): the fraction of a Gaussian's information about its mean left
    after censoring at +/- rail_v. Broadcasts over ave_v and sd_v. More than 12 sd inside both
    rails every censoring term is below 1e-30, so kappa is 1 to the last bit and is not computed."""
    ave, sd = np.broadcast_arrays(np.asarray(ave_v, float), np.asarray(sd_v, float))
    out = np.ones(ave.shape)
    near = ~(rail_v - np.abs(ave) >= _KAPPA_ONE_SD * sd)          # NaN goes through the formula
    if not near.any():
        return out
    from scipy.special import log_ndtr, ndtr     # imported when used: scipy.special costs a CLI 0.4-0.8 s
    ave, sd = ave[near], sd[near]
    a = (-rail_v - ave) / sd
    b = (rail_v - ave) / sd
    log_phi_a = -0.5 * a ** 2 - 0.5 * _LOG_2PI
    log_phi_b = -0.5 * b ** 2 - 0.5 * _LOG_2PI
    inner = ndtr(b) - ndtr(a) - (b * np.exp(log_phi_b) - a * np.exp(log_phi_a))
    at_lo = np.exp(2 * log_phi_a - log_ndtr(a))
    at_hi = np.exp(2 * log_phi_b - log_ndtr(-b))
    out[near] = np.clip(inner + at_lo + at_hi, 0.0, 1.0)
    return out


def fisher_reading(image: ElectricImage, rel_xy_m) -> np.ndarray:
    """(..., 2, 2) Fisher information [1/m^2] of one reading about the truth, with the truth at
    ``rel_xy_m`` (..., 2) in the sensor frame (truth minus carriage)."""
    rel = np.asarray(rel_xy_m, float)
    ave, var, g = image.lookup_gradient(rel)
    k = censoring_factor(ave, np.sqrt(var), float(image.rail_v)) / var
    return k[..., None, None] * g[..., :, None] * g[..., None, :]


def prior_information(prior: Box) -> np.ndarray:
    """(2, 2) information [1/m^2] of the Gaussian with the covariance of the uniform prior box."""
    wx, wy = prior.x_max_m - prior.x_min_m, prior.y_max_m - prior.y_min_m
    return np.diag([12.0 / wx ** 2, 12.0 / wy ** 2])


def information(steps: Sequence[Step], points_xy_m, weights=None) -> np.ndarray:
    """(2, 2) sum over steps of n_i times the Fisher information, averaged over ``points_xy_m``
    ((N, 2) or (2,) candidate truths [m]) with ``weights`` (default equal).

    The terms of :func:`fisher_reading`, summed without its (N, 2, 2) array: for each step the
    weighted sums of k gx^2, k gx gy and k gy^2 over the points."""
    pts = np.atleast_2d(np.asarray(points_xy_m, float))
    if len(pts) == 1 and weights is None:
        return _information_at(steps, float(pts[0, 0]), float(pts[0, 1]))
    return _information_over(steps, pts, weights)


def _information_over(steps: Sequence[Step], pts, weights) -> np.ndarray:
    """:func:`information` over (N, 2) points, looked up in batches."""
    n_pts = len(pts)
    w = np.full(n_pts, 1.0 / n_pts) if weights is None else np.asarray(weights, float) / np.sum(weights)
    total = np.zeros((2, 2))
    todo = [st for st in steps if st.n_readings > 0]
    # consecutive steps at the same image are looked up in one call (up to _BATCH_POINTS points: the
    # off-grid model costs mostly per call); the sum is still taken step by step, in order
    per_call = max(1, _BATCH_POINTS // n_pts)
    px, py = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
    i = 0
    while i < len(todo):
        j = i + 1
        while j < len(todo) and j - i < per_call and todo[j].image is todo[i].image:
            j += 1
        run = todo[i:j]
        carriage = np.array([st.carriage_xy_m for st in run], float).reshape(len(run), 2)
        image = run[0].image
        sums = (_run_sums_compiled(image, px, py, carriage, w) if image._regular is not None else
                _run_sums(image, px, py, carriage, w))
        for st, (sxx, sxy, syy) in zip(run, sums):
            total += st.n_readings * np.array([[sxx, sxy], [sxy, syy]])
        i = j
    return total


def _run_sums(image, px, py, carriage, w) -> np.ndarray:
    """(S, 3) the sums of k gx^2, k gx gy and k gy^2 over the points (``px``, ``py``) with weights
    ``w``, for each of the carriage positions (S, 2) at one image: one lookup of every point."""
    n_run, n_pts = len(carriage), len(px)
    rel = np.empty((n_run, n_pts, 2))
    np.subtract(px[None, :], carriage[:, :1], out=rel[..., 0])
    np.subtract(py[None, :], carriage[:, 1:], out=rel[..., 1])
    ave, var, g = image.lookup_gradient(rel.reshape(-1, 2))
    kw = (censoring_factor(ave, np.sqrt(var), float(image.rail_v)) / var).reshape(n_run, n_pts) * w
    gx, gy = g[:, 0].reshape(n_run, n_pts), g[:, 1].reshape(n_run, n_pts)
    kgx = kw * gx
    return np.column_stack([np.sum(kgx * gx, axis=1), np.sum(kgx * gy, axis=1), np.sum(kw * gy * gy, axis=1)])


def _run_sums_compiled(image, px, py, carriage, w) -> np.ndarray:
    """:func:`_run_sums` on a regular grid: the points on the grid and far from the rails (kappa 1) in
    one compiled pass (``kernels.fisher_sums``); the others (the off-grid policy's points, and those
    near a rail) through the image's lookup and :func:`censoring_factor`, added per carriage position.
    The same terms; the sums are taken in another order, so they agree with :func:`_run_sums` to
    rounding (measured: the diagonal to 4e-15 of itself, the cross term to 8e-16 of the diagonal's
    scale, which it can cancel below; tests/estimator/test_crb.py)."""
    from electrolocation.estimator import kernels    # numba, imported when first needed
    x0, dx, y0, dy = image._regular
    n_run = len(carriage)
    sums = np.zeros((n_run, 3))
    slow = np.empty((n_run, len(px)), np.bool_)
    rail = float(image.rail_v)
    kernels.fisher_sums(px, py, np.ascontiguousarray(carriage), x0, dx, y0, dy, image._edges, image._stacked,
                        float(image.var_floor_v2), np.ascontiguousarray(w, dtype=float), rail, _KAPPA_ONE_SD, sums,
                        slow)
    si, ni = np.nonzero(slow)
    if len(si):
        rel = np.column_stack([px[ni] - carriage[si, 0], py[ni] - carriage[si, 1]])
        ave, var, g = image.lookup_gradient(rel)
        kw = censoring_factor(ave, np.sqrt(var), rail) / var * w[ni]
        kgx = kw * g[:, 0]
        for c, terms in enumerate((kgx * g[:, 0], kgx * g[:, 1], kw * g[:, 1] * g[:, 1])):
            sums[:, c] += np.bincount(si, weights=terms, minlength=n_run)
    return sums


def _information_at(steps: Sequence[Step], x_m: float, y_m: float) -> np.ndarray:
    """:func:`information` at one point, in scalars (the bound at the truth, every step): the
    terms of :func:`_information_over` with one point of weight 1, in the same order, so the same
    numbers (tests/estimator/test_crb.py) without its few dozen array calls."""
    txx = txy = tyy = 0.0
    for st in steps:
        if st.n_readings <= 0:
            continue
        c = st.carriage_xy_m
        ave, var, gx, gy = st.image.lookup_gradient_point(x_m - float(c[0]), y_m - float(c[1]))
        sd, rail = math.sqrt(var), float(st.image.rail_v)
        kappa = 1.0 if rail - abs(ave) >= _KAPPA_ONE_SD * sd else float(censoring_factor(ave, sd, rail))
        kw = kappa / var * 1.0
        kgx = kw * gx
        txx += st.n_readings * (kgx * gx)
        txy += st.n_readings * (kgx * gy)
        tyy += st.n_readings * (kw * gy * gy)
    return np.array([[txx, txy], [txy, tyy]])


def bound_m(j) -> float:
    """sqrt(trace J^-1) [m] for a (2, 2) information matrix; inf if J is singular (or not
    positive definite): trace J^-1 = (J_xx + J_yy) / det J."""
    j = np.asarray(j, float)
    det = float(j[0, 0] * j[1, 1] - j[0, 1] * j[1, 0])
    if not det > 0:
        return float("inf")
    t = float(j[0, 0] + j[1, 1]) / det
    return float(np.sqrt(t)) if np.isfinite(t) and t >= 0 else float("inf")


def bound_at(steps: Sequence[Step], prior: Box, truth_xy_m) -> float:
    """The bound [m] with the information taken at the truth."""
    return bound_m(prior_information(prior) + information(steps, truth_xy_m))


def bound_over_belief(steps: Sequence[Step], prior: Box, particles_xy_m, weights=None) -> float:
    """The bound [m] with the information averaged over the belief (particles and weights)."""
    return bound_m(prior_information(prior) + information(steps, particles_xy_m, weights))


def information_map(image: ElectricImage, rel_xy_m, *, cross_m: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """What a reading tells about the target, at each sensor-frame point (..., 2) (truth minus
    carriage): the picture of where the sensor is worth moving to.

    Returns (trace I, lambda_min) [1/m^2]. ``trace I`` is one reading's information there. One
    scalar reading only informs along the image's slope (its I is rank one, smallest eigenvalue
    0 everywhere), so ``lambda_min`` is per reading for a small cross of five readings, here and
    ``cross_m`` away along +/-x and +/-y (one option step): how well the neighbourhood pins the
    target down in its worst direction.
    """
    rel = np.asarray(rel_xy_m, float)
    f = fisher_reading(image, rel)
    tr = f[..., 0, 0] + f[..., 1, 1]
    total = f.copy()
    for d in ((cross_m, 0.0), (-cross_m, 0.0), (0.0, cross_m), (0.0, -cross_m)):
        total = total + fisher_reading(image, rel + np.array(d))
    total = total / 5.0
    t2 = total[..., 0, 0] + total[..., 1, 1]
    det = total[..., 0, 0] * total[..., 1, 1] - total[..., 0, 1] * total[..., 1, 0]
    disc = np.sqrt(np.maximum(0.25 * t2 ** 2 - det, 0.0))
    return tr, np.maximum(0.5 * t2 - disc, 0.0)
