"""Compiled loops for the estimator's hot paths: image lookups, the controllers' binned sums and the
resampling.

Speed only. Each loop computes what a few lines of numpy in :mod:`electrolocation.estimator.image`,
:mod:`electrolocation.estimator.controllers` and :mod:`electrolocation.estimator.particles` compute,
with the same operations in the same order where that is possible, but in one pass and without the
temporaries: the numpy forms build several (options x particles) arrays per line, so their time goes
to memory. Where the numpy form stays (the uneven-grid lookup, the ``exact`` methods), it is the
reference these are tested against (tests/estimator/test_kernels.py).

* :func:`bilinear`: the four tables of an image (mean, variance and the two slopes) interpolated
  bilinearly at N points of a regular grid, by the index arithmetic of ``ElectricImage._bilinear``;
* :func:`bin_linear`: the fast vote's and the information gain's linear binning of predictions in
  z (grid ``h``) and in log sd (classes), with per-particle weights, scattered into
  (class, weight x option, grid node) bins (``np.bincount`` in the numpy form);
* :func:`read_trace`: the fast vote's read-back of the smoothed sums at each voter's expected
  observation and the trace of the reweighted covariance, the censored sums at the rails;
* :func:`censored_sums`: the votes' weight sums for an observation at a rail;
* :func:`count_at_most` and :func:`gather_jitter_clip`: the resampling's search (the numbers of
  ``np.searchsorted``), gather, jitter and clip;
* :func:`fisher_sums`: the Cramer-Rao information's sums over the belief where the image's tables
  are all it needs (on the grid, far from the rails), the rest marked for the numpy form;
* :func:`square_histogram`: the weighted histogram of the particles around the carriage that the
  Gymnasium environment observes (the numbers of ``np.bincount``).

What a process pays for them, measured on this machine: importing numba takes 0.4-0.7 s, the first
compiled call about 0.8 s more (numba's typing registries, and its BLAS check, which imports
scipy.linalg), and each further loop about 10 ms to load from numba's cache. The filter's
normalisation stays numpy (a compiled logsumexp gained nothing measurable).

numba compiles them once per install (``cache=True``: a few seconds, then loaded from disk). The
module is imported when first needed, so a process that never decides or looks up an image does
not pay numba's import.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, uintp

_SQRT_HALF = math.sqrt(0.5)
# below this many sd the normal cdf is under 1e-340: zero in double precision
_NDTR_ZERO = -40.0


@njit(nogil=True, cache=True, error_model="numpy")
def _cell(qx, qy, x0, dx, y0, dy, nx, ny):
    """The bilinear cell of the point (qx, qy) on the regular grid with origin (x0, y0), steps (dx, dy)
    and (nx, ny) nodes: (ix, iy, w00, w10, w01, w11). A point off the grid is clamped to its edge; a
    NaN point reads the corner (0, 0)."""
    fx = (qx - x0) / dx
    fy = (qy - y0) / dy
    fx = 0.0 if not (fx > 0.0) else (nx - 1.0 if fx > nx - 1.0 else fx)
    fy = 0.0 if not (fy > 0.0) else (ny - 1.0 if fy > ny - 1.0 else fy)
    ix = min(int(fx), nx - 2)
    iy = min(int(fy), ny - 2)
    tx, ty = fx - ix, fy - iy
    return ix, iy, (1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty


@njit(nogil=True, cache=True, error_model="numpy")
def _corner(t, ix, iy, nx, ny):
    """The flat index of node (ix, iy) of table ``t`` in C-contiguous (T, nx, ny) tables, unsigned
    (an unsigned index skips the loads' negative-index wraparound: a third of the lookup's time)."""
    return uintp(t) * uintp(nx * ny) + uintp(ix) * uintp(ny) + uintp(iy)


@njit(nogil=True, cache=True, error_model="numpy")
def _at(flat, b, ny, w00, w10, w01, w11):
    """The table whose cell corner :func:`_corner` gave (``b``) interpolated in the cell :func:`_cell`
    gave, ``flat`` the tables flattened (C order) and ``ny`` their last dimension (unsigned):
    ``w00 t[ix, iy] + w10 t[ix + 1, iy] + w01 t[ix, iy + 1] + w11 t[ix + 1, iy + 1]``."""
    one = uintp(1)
    return w00 * flat[b] + w10 * flat[b + ny] + w01 * flat[b + one] + w11 * flat[b + ny + one]


@njit(nogil=True, cache=True, error_model="numpy")
def bilinear(p, x0, dx, y0, dy, edges, tables, out, inside):
    """out[t, n] = table t interpolated at point p[n] ((N, 2) [m]) of the regular grid with
    origin (x0, y0) and steps (dx, dy); ``tables`` is (T, nx, ny). Points off the grid are clamped
    to its edge (the caller applies the off-grid policy); a NaN point reads the corner (0, 0). The
    tables are C-contiguous with at least 2 nodes on each axis (``ElectricImage`` checks both).
    inside[n]: whether p[n] is within ``edges`` (x_lo, x_hi, y_lo, y_hi), edges included
    (``ElectricImage.inside``'s test; False for a NaN point)."""
    n_tab, nx, ny = tables.shape
    flat, sy, size = tables.reshape(tables.size), uintp(ny), uintp(nx * ny)    # a view: C-contiguous tables
    x_lo, x_hi, y_lo, y_hi = edges[0], edges[1], edges[2], edges[3]
    for n in range(p.shape[0]):
        px, py = p[n, 0], p[n, 1]
        inside[n] = px >= x_lo and px <= x_hi and py >= y_lo and py <= y_hi
        ix, iy, w00, w10, w01, w11 = _cell(px, py, x0, dx, y0, dy, nx, ny)
        b = _corner(0, ix, iy, nx, ny)
        for t in range(n_tab):
            out[t, n] = _at(flat, b, sy, w00, w10, w01, w11)
            b += size


@njit(nogil=True, cache=True, error_model="numpy")
def bilinear_point(qx, qy, x0, dx, y0, dy, tables):
    """:func:`bilinear` of the four tables (ave, var, gx, gy) at one point, as a tuple of floats."""
    n_tab, nx, ny = tables.shape
    flat, sy = tables.reshape(tables.size), uintp(ny)
    ix, iy, w00, w10, w01, w11 = _cell(qx, qy, x0, dx, y0, dy, nx, ny)
    return (_at(flat, _corner(0, ix, iy, nx, ny), sy, w00, w10, w01, w11),
            _at(flat, _corner(1, ix, iy, nx, ny), sy, w00, w10, w01, w11),
            _at(flat, _corner(2, ix, iy, nx, ny), sy, w00, w10, w01, w11),
            _at(flat, _corner(3, ix, iy, nx, ny), sy, w00, w10, w01, w11))


@njit(nogil=True, cache=True, error_model="numpy")
def bin_linear(ave, fc, mom, z0, h, shift, n_grid, c_lo, n_cls, binned):
    """Add every prediction into ``binned`` ((n_cls, J * K, n_grid), zeroed by the caller).

    Prediction (k, i) has mean ``ave[k, i]`` and class coordinate ``fc[k, i]`` (log sd in class
    steps); its grid coordinate is ``(ave - z0) / h + shift``, clipped to the grid. It goes to the
    two classes and two nodes either side with linear weights, times ``mom[i, j]`` in row
    ``j * K + k``: all weights >= 0."""
    k_opts, m = ave.shape
    n_mom = mom.shape[1]
    for k in range(k_opts):
        for i in range(m):
            fz = (ave[k, i] - z0) / h + shift
            fz = 0.0 if not (fz > 0.0) else (n_grid - 1.0 if fz > n_grid - 1.0 else fz)
            gz = min(int(fz), n_grid - 2)
            tz = fz - gz
            gc = min(int(fc[k, i]) - c_lo, n_cls - 2)
            tc = fc[k, i] - c_lo - gc
            for dc in range(2):
                wc = tc if dc else 1 - tc
                for dz in range(2):
                    wt = wc * (tz if dz else 1 - tz)
                    for j in range(n_mom):
                        binned[gc + dc, j * k_opts + k, gz + dz] += wt * mom[i, j]


@njit(nogil=True, cache=True, error_model="numpy")
def read_trace(ave, table, z0, h, n_grid, rail_hi, rail_lo, hi, lo, out):
    """out[k, i] = the trace of the covariance reweighted by voter i's expected observation
    ``ave[k, i]`` at option k: the four smoothed sums ``table`` ((4, K, n_grid): weight, x, y,
    |p|^2) read back by linear interpolation, or the censored sums ``hi`` / ``lo`` ((K, 4)) when
    that observation is at or beyond ``rail_hi`` / ``rail_lo``."""
    k_opts, m = ave.shape
    for k in range(k_opts):
        for i in range(m):
            a = ave[k, i]
            if a <= rail_lo:
                s0, s1, s2, s3 = lo[k, 0], lo[k, 1], lo[k, 2], lo[k, 3]
            elif a >= rail_hi:
                s0, s1, s2, s3 = hi[k, 0], hi[k, 1], hi[k, 2], hi[k, 3]
            else:
                fz = (a - z0) / h
                fz = 0.0 if not (fz > 0.0) else (n_grid - 1.0 if fz > n_grid - 1.0 else fz)
                gz = min(int(fz), n_grid - 2)
                tz = fz - gz
                s0 = (1 - tz) * table[0, k, gz] + tz * table[0, k, gz + 1]
                s1 = (1 - tz) * table[1, k, gz] + tz * table[1, k, gz + 1]
                s2 = (1 - tz) * table[2, k, gz] + tz * table[2, k, gz + 1]
                s3 = (1 - tz) * table[3, k, gz] + tz * table[3, k, gz + 1]
            out[k, i] = s3 / s0 - (s1 / s0) ** 2 - (s2 / s0) ** 2


@njit(nogil=True, cache=True, error_model="numpy")
def censored_sums(ave, sd, mom, rail, hi, lo):
    """hi[k, j] += sum_i Phi((ave[k, i] - rail) / sd[k, i]) mom[i, j], and lo the same for the
    mirror at -rail: the weight sums of an observation censored at each rail (``hi``, ``lo``
    (K, J) zeroed by the caller). Phi by ``erfc``; terms more than 40 sd inside a rail are zero."""
    k_opts, m = ave.shape
    n_mom = mom.shape[1]
    for k in range(k_opts):
        for i in range(m):
            x = (ave[k, i] - rail) / sd[k, i]
            if x > _NDTR_ZERO:
                p = 0.5 * math.erfc(-x * _SQRT_HALF)
                for j in range(n_mom):
                    hi[k, j] += p * mom[i, j]
            x = (-rail - ave[k, i]) / sd[k, i]
            if x > _NDTR_ZERO:
                p = 0.5 * math.erfc(-x * _SQRT_HALF)
                for j in range(n_mom):
                    lo[k, j] += p * mom[i, j]


@njit(nogil=True, cache=True)
def count_at_most(c, u, out):
    """out[i] = the number of entries of ``c`` that are <= u[i]: ``np.searchsorted(c, u,
    side="right")`` for a nondecreasing ``c`` (m,) with entries in [0, 1] (a cumulative weight) and
    queries ``u`` in [0, 1], by buckets instead of a binary search. A bucket table over [0, 1]
    (m buckets, one pass) gives each query a start, and a short walk gives the exact count (a start
    that float rounding puts on the wrong side is walked back), so the result is searchsorted's
    whatever the weights (zeros, ties, all on one); NaN is not supported (the filter's weights are
    never NaN: its update turns a NaN log-weight into -inf). A binary search over a cumulative weight
    spends most of its time in branches the processor mispredicts; this is one pass over c and
    one over u in expectation."""
    m = c.shape[0]
    n_b = m
    start = np.empty(n_b + 1, np.int64)
    j = 0
    for b in range(n_b + 1):
        edge = b / n_b
        while j < m and c[j] <= edge:
            j += 1
        start[b] = j
    for i in range(u.shape[0]):
        x = u[i]
        b = int(x * n_b) if x > 0.0 else 0
        j = start[min(b, n_b)]
        while j > 0 and c[j - 1] > x:
            j -= 1
        while j < m and c[j] <= x:
            j += 1
        out[i] = j


@njit(nogil=True, cache=True)
def gather_jitter_clip(particles, idx, noise, lo_x, hi_x, lo_y, hi_y, out):
    """out[i] = clip(particles[idx[i]] + noise[i]) to the box [lo_x, hi_x] x [lo_y, hi_y]: the
    fixed-jitter resampling's gather, jitter and ``Box.clip`` (``np.clip``: the larger of the value
    and the lower edge, then the smaller of that and the upper edge) in one pass."""
    for i in range(idx.shape[0]):
        k = idx[i]
        x = particles[k, 0] + noise[i, 0]
        y = particles[k, 1] + noise[i, 1]
        x = lo_x if x < lo_x else x
        y = lo_y if y < lo_y else y
        out[i, 0] = hi_x if x > hi_x else x
        out[i, 1] = hi_y if y > hi_y else y


@njit(nogil=True, cache=True, error_model="numpy")
def fisher_sums(px, py, carriages, x0, dx, y0, dy, edges, tables, var_floor, w, rail, kappa_one_sd, sums, slow):
    """The Cramer-Rao information's weighted sums over N points (``px``, ``py``) for each of S
    carriage positions (``carriages`` (S, 2)), where it needs no more than the image's tables:
    ``sums[s] += (k gx^2, k gx gy, k gy^2)`` with ``k = w / var`` for each point whose sensor-frame
    position (point minus carriage) is on the regular grid and whose mean is ``kappa_one_sd``
    standard deviations inside both rails (censoring factor 1). The lookup is :func:`bilinear`'s,
    (:func:`_cell`, :func:`_at`), the variance floored at ``var_floor``. Every other point (off the grid, or near a
    rail) is marked in ``slow`` (S, N) for the caller (the off-grid policy, the censoring factor)."""
    n_tab, nx, ny = tables.shape
    flat, sy = tables.reshape(tables.size), uintp(ny)
    x_lo, x_hi, y_lo, y_hi = edges[0], edges[1], edges[2], edges[3]
    for s in range(carriages.shape[0]):
        cx, cy = carriages[s, 0], carriages[s, 1]
        sxx = sums[s, 0]
        sxy = sums[s, 1]
        syy = sums[s, 2]
        for n in range(px.shape[0]):
            qx = px[n] - cx
            qy = py[n] - cy
            if not (qx >= x_lo and qx <= x_hi and qy >= y_lo and qy <= y_hi):
                slow[s, n] = True
                continue
            ix, iy, w00, w10, w01, w11 = _cell(qx, qy, x0, dx, y0, dy, nx, ny)
            ave = _at(flat, _corner(0, ix, iy, nx, ny), sy, w00, w10, w01, w11)
            var = _at(flat, _corner(1, ix, iy, nx, ny), sy, w00, w10, w01, w11)
            var = var if var >= var_floor else var_floor
            sd = math.sqrt(var)
            if not (rail - abs(ave) >= kappa_one_sd * sd):
                slow[s, n] = True
                continue
            slow[s, n] = False
            gx = _at(flat, _corner(2, ix, iy, nx, ny), sy, w00, w10, w01, w11)
            gy = _at(flat, _corner(3, ix, iy, nx, ny), sy, w00, w10, w01, w11)
            kw = 1.0 / var * w[n]
            kgx = kw * gx
            sxx += kgx * gx
            sxy += kgx * gy
            syy += kw * gy * gy
        sums[s, 0] = sxx
        sums[s, 1] = sxy
        sums[s, 2] = syy


@njit(nogil=True, cache=True)
def square_histogram(particles, weights, cx, cy, k, cells, out):
    """out[ix, iy] += weights[i] for each particle (N, 2) whose cell coordinates
    ``(p - c) * k + cells / 2`` lie in [0, cells) on both axes: the belief histogram around the
    carriage (``gym_env.belief_histogram``), the particles added in their order, as
    ``np.bincount`` adds them. ``out`` (cells, cells) is zeroed by the caller."""
    half = cells / 2
    for i in range(particles.shape[0]):
        fx = (particles[i, 0] - cx) * k + half
        fy = (particles[i, 1] - cy) * k + half
        if fx >= 0 and fx < cells and fy >= 0 and fy < cells:
            out[int(fx), int(fy)] += weights[i]


# ------------------------------------------------------------------ the filter's update, row by row
# numpy loops over an (N, 2) array's rows two numbers at a time when a (2,) or (N, 1) operand is
# broadcast against it (about 20 times the cost of the same work on a flat array); these loops do
# the same arithmetic, one operation per element as numpy does it, so the numbers are numpy's.

@njit(nogil=True, cache=True, error_model="numpy")
def minus_point(p, cx, cy, out):
    """out = p - (cx, cy) for (N, 2) points: ``p - c[None, :]``."""
    for i in range(p.shape[0]):
        out[i, 0] = p[i, 0] - cx
        out[i, 1] = p[i, 1] - cy


@njit(nogil=True, cache=True, error_model="numpy")
def deviations(p, mx, my, w, d, dw):
    """d = p - (mx, my) and dw = d * w[:, None] for (N, 2) points and (N,) weights: the weighted
    covariance's two factors, ``(d * w[:, None]).T @ d``."""
    for i in range(p.shape[0]):
        dx = p[i, 0] - mx
        dy = p[i, 1] - my
        d[i, 0] = dx
        d[i, 1] = dy
        dw[i, 0] = dx * w[i]
        dw[i, 1] = dy * w[i]


@njit(nogil=True, cache=True, error_model="numpy")
def rows_where(p, mask, q, idx):
    """Copy the rows of ``p`` (N, 2) where ``mask`` is True into the first rows of ``q``, their
    indices into ``idx``, in order (``p[mask]``, ``np.flatnonzero(mask)``); returns how many."""
    k = 0
    for i in range(p.shape[0]):
        if mask[i]:
            q[k, 0] = p[i, 0]
            q[k, 1] = p[i, 1]
            idx[k] = i
            k += 1
    return k


@njit(nogil=True, cache=True, error_model="numpy")
def scatter(values, idx, out):
    """out[idx[j]] = values[j] (``out[mask] = values``)."""
    for j in range(idx.shape[0]):
        out[idx[j]] = values[j]


@njit(nogil=True, cache=True, error_model="numpy")
def floor_and_slope_sq(var, floor, gx, gy, inside, gsq):
    """var = np.maximum(var, floor) in place (NaN kept), and gsq = where(inside, gx^2 + gy^2, 0)."""
    for i in range(var.shape[0]):
        v = var[i]
        if not (v != v or v >= floor):
            var[i] = floor
        gsq[i] = gx[i] * gx[i] + gy[i] * gy[i] if inside[i] else 0.0


@njit(nogil=True, cache=True, error_model="numpy")
def gaussian_loglik(ave, sd, log_sd, s1, s2, n, const, out):
    """out += the log-likelihood of n readings with sum ``s1`` and sum of squares ``s2`` for each
    particle's (ave, sd), ``log_sd`` = numpy's log(sd) and ``const`` = 0.5 n log(2 pi):
    ``-0.5 * (s2 - 2 ave s1 + n ave^2) / sd^2 - n log(sd) - const``, in numpy's order."""
    fn = float(n)
    for i in range(ave.shape[0]):
        a = ave[i]
        sq = (s2 - (2.0 * a) * s1) + fn * (a * a)
        out[i] += ((-0.5 * sq) / (sd[i] * sd[i]) - fn * log_sd[i]) - const


@njit(nogil=True, cache=True, error_model="numpy")
def least_misfit(mean, ave, var, n):
    """The smallest |mean - ave| / sqrt(var / n) over the particles, NaN skipped; inf if none is
    finite (the update's test for a reading no particle explains)."""
    fn = float(n)
    best = np.inf
    for i in range(ave.shape[0]):
        r = abs(mean - ave[i]) / math.sqrt(var[i] / fn)
        if r < best:
            best = r
    return best


@njit(nogil=True, cache=True, error_model="numpy")
def add_log_likelihood(log_w, ll, lw):
    """The update's weights: NaN log-likelihoods become -inf in ``ll`` (in place), lw = log_w + ll
    with NaN as -inf. Returns (the largest finite log-likelihood, -inf if none; whether any is
    finite; whether lw is not also log_w plus ll with +inf read as -inf: an ll of +inf, or a sum
    that was NaN)."""
    top = -np.inf
    finite = False
    other = False
    for i in range(ll.shape[0]):
        v = ll[i]
        if v != v:
            v = -np.inf
            ll[i] = v
        if math.isfinite(v):
            finite = True
            if v > top:
                top = v
        elif v > 0:
            other = True
        s = log_w[i] + v
        if s != s:
            s = -np.inf
            other = True
        lw[i] = s
    return top, finite, other


def warm_up() -> None:
    """Load (or, the first time after an install, compile) every loop now."""
    tables = np.zeros((4, 2, 2))
    out = np.zeros((4, 1))
    bilinear(np.zeros((1, 2)), 0.0, 1.0, 0.0, 1.0, np.array([0.0, 1.0, 0.0, 1.0]), tables, out, np.zeros(1, np.bool_))
    ave, fc = np.zeros((1, 1)), np.zeros((1, 1))
    binned = np.zeros((2, 4, 2))
    bin_linear(ave, fc, np.ones((1, 4)), -1.0, 1.0, 0.0, 2, 0, 2, binned)
    read_trace(ave, np.ones((4, 1, 2)), -1.0, 1.0, 2, 1.0, -1.0, np.ones((1, 4)), np.ones((1, 4)),
               np.zeros((1, 1)))
    censored_sums(ave, np.ones((1, 1)), np.ones((1, 4)), 1.0, np.zeros((1, 4)), np.zeros((1, 4)))
    idx = np.zeros(1, np.int64)
    count_at_most(np.ones(1), np.zeros(1), idx)
    gather_jitter_clip(np.zeros((1, 2)), idx, np.zeros((1, 2)), -1.0, 1.0, -1.0, 1.0, np.zeros((1, 2)))
    square_histogram(np.zeros((1, 2)), np.ones(1), 0.0, 0.0, 1.0, 2, np.zeros((2, 2)))
    bilinear_point(0.0, 0.0, 0.0, 1.0, 0.0, 1.0, tables)
    fisher_sums(np.zeros(1), np.zeros(1), np.zeros((1, 2)), 0.0, 1.0, 0.0, 1.0, np.array([0.0, 1.0, 0.0, 1.0]), tables,
                1e-8, np.ones(1), 1.0, 12.0, np.zeros((1, 3)), np.zeros((1, 1), np.bool_))
    one, row = np.ones(1), np.zeros((1, 2))
    minus_point(row, 0.0, 0.0, np.zeros((1, 2)))
    deviations(row, 0.0, 0.0, one, np.zeros((1, 2)), np.zeros((1, 2)))
    rows_where(row, np.ones(1, np.bool_), np.zeros((1, 2)), idx)
    scatter(one, idx, np.zeros(1))
    floor_and_slope_sq(np.ones(1), 1e-8, one, one, np.ones(1, np.bool_), np.zeros(1))
    gaussian_loglik(one, one, np.zeros(1), 0.0, 0.0, 1, 0.0, np.zeros(1))
    least_misfit(0.0, one, one, 1)
    add_log_likelihood(np.zeros(1), np.zeros(1), np.zeros(1))
