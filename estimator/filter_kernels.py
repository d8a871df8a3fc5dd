"""The particle filter's whole step compiled: update, moments and resampling in one pass per episode.

Speed only. :class:`electrolocation.estimator.importance.PaperFilter` in its numpy form (the default,
``compiled=False``) is the reference, and the place the filter is written down; these loops do the
same arithmetic for the filter's common case (fixed 1 mm jitter, no clutter, no height, any readings
including censored ones), with ``compiled=True``, and for the batched Gymnasium environment
(``electrolocation.lab.gym_vector``), which steps N episodes in one call of :func:`step`.

What is the same and what is not:

* The image lookup gives the image's own numbers (``ElectricImage.lookup_gradient_sq`` of every
  particle of every episode): by :func:`lookup_sq`, one compiled pass over the particles (the
  relative position, the bilinear cell and its four tables, the off-grid policy, the variance floor,
  the slope's square) where the image's grid is regular and its off-grid policy is the baseline or a
  tabulated model (``off_grid_table_mm``), with the image's own kernels' cell arithmetic; else the
  image's own lookup.
* The random draws are numpy's, from each episode's ``Generator`` in the reference's order (the
  resampling's uniforms, then the jitter's normals), so a seeded episode draws the same stream: by
  :func:`draw_resampling`, which draws them in compiled code from the ``Generator`` itself (numba's
  support of numpy's Generator runs numpy's own algorithms on its bit generator: the same numbers
  and the same state after, tests/estimator/test_filter_kernels.py), or made by the caller and
  handed in (``u``, ``noise``: the injected draws the tests compare with); the search is ``np.searchsorted``'s count (:func:`kernels.count_at_most`
  on the same cumulative weights), so the same weights give the same indices.
* exp and log are the C library's (numpy's are its own SIMD forms, which differ in the last bit for
  a few per cent of arguments), the sums are sequential (numpy's are pairwise, its matrix products
  BLAS's), and the censored likelihood's ``log Phi`` is :func:`log_ndtr` below (scipy's in the
  reference). The numbers therefore agree with the reference to rounding (tests hold them to
  1e-12 relative, tests/estimator/test_filter_kernels.py), not to the bit: a seeded trial on the compiled path
  takes the same steps and path unless a decision falls within rounding of a tie.

The step, per episode (the reference's, in ``PaperFilter.predict / weigh / moments / resample``, over
:mod:`electrolocation.estimator.likelihood`):
bandwidth h from the cloud's covariance, var + |grad|^2 h^2 (kernel smoothing), the misfit
tempering (best particle at ``temper_sigma`` sd), the censored Gaussian likelihood of the readings,
the weights by log-sum-exp with NaN as -inf, the depletion guard (bisection on beta), the uniform
fallback, the weighted mean and covariance, the histogram of the weighted cloud around the carriage
(the environment's observation), then the roulette wheel, the gather, the jitter and the clip.
"""

# Over 500 lines: the filter's whole compiled step (lookup, likelihood, weights, moments, draws and
# resampling) is one chain of njit functions that call each other and share their array layouts;
# each has its numpy reference in estimator.importance / estimator.likelihood.

from __future__ import annotations

import math

import numpy as np
from numba import njit

from electrolocation.estimator.backend import readings_mean
from electrolocation.estimator.image import OffGridTable
from electrolocation.estimator.kernels import _at, _cell, _corner, count_at_most, gather_jitter_clip, square_histogram

_LOG_2PI = math.log(2 * math.pi)
_SQRT_HALF = math.sqrt(0.5)
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


@njit(nogil=True, cache=True, error_model="numpy")
def log_ndtr(x):
    """log Phi(x), the standard normal's log cdf (scipy's ``log_ndtr``): log1p(-Phi(-x)) above 0,
    log(erfc(-x / sqrt 2) / 2) down to -20 (erfc is accurate to its last bits there), and below
    -20 the asymptotic series of Mills' ratio (eight terms, relative error below 1e-17 at -20)."""
    if x != x:
        return x
    if x > 0.0:
        return math.log1p(-0.5 * math.erfc(x * _SQRT_HALF))
    if x > -20.0:
        return math.log(0.5 * math.erfc(-x * _SQRT_HALF))
    # log Phi(x) = -x^2/2 - log(-x) - log(2 pi)/2 + log(1 - 1/x^2 + 3/x^4 - 15/x^6 + ...)
    r = 1.0 / (x * x)
    s, term = 1.0, 1.0
    for k in range(1, 9):
        term *= -(2 * k - 1) * r
        s += term
    return -0.5 * x * x - math.log(-x) - _HALF_LOG_2PI + math.log(s)


@njit(nogil=True, cache=True, error_model="numpy")
def _moment_sums(p, w):
    """(mean x, mean y, P_xx, P_xy, P_yy) of the cloud ``p`` (M, 2) with normalised weights ``w``."""
    m = p.shape[0]
    mx = 0.0
    my = 0.0
    for i in range(m):
        mx += w[i] * p[i, 0]
        my += w[i] * p[i, 1]
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    for i in range(m):
        dx = p[i, 0] - mx
        dy = p[i, 1] - my
        sxx += w[i] * dx * dx
        sxy += w[i] * dx * dy
        syy += w[i] * dy * dy
    return mx, my, sxx, sxy, syy


@njit(nogil=True, cache=True, error_model="numpy")
def moments(p, log_w, w):
    """w = exp(log_w) (:func:`_weights_of`) and the weighted cloud's moments (:func:`_moment_sums`)."""
    _weights_of(log_w, w)
    return _moment_sums(p, w)


@njit(nogil=True, cache=True, error_model="numpy")
def _weights_of(log_w, w):
    """w = exp(log_w): one exp when every log-weight is the same (the cloud just resampled), else one each."""
    m = log_w.shape[0]
    same = True
    for i in range(1, m):
        if log_w[i] != log_w[0]:
            same = False
            break
    if same:
        v = math.exp(log_w[0])
        for i in range(m):
            w[i] = v
    else:
        for i in range(m):
            w[i] = math.exp(log_w[i])


@njit(nogil=True, cache=True, error_model="numpy")
def censored_loglik(a, var, s1, s2, n_free, n_hi, n_lo, rail, const):
    """One particle's censored Gaussian log-likelihood of an update's readings
    (``likelihood.reading_log_likelihood``) from their sums: ``n_free`` free readings with sum ``s1``
    and sum of squares ``s2`` (``const`` is ``n_free log(2 pi) / 2``), ``n_hi`` and ``n_lo`` at the
    high and low rail, the prediction ``a`` with variance ``var``; NaN as -inf."""
    sd = math.sqrt(var)
    fn = float(n_free)
    v = 0.0
    if n_free > 0:
        sq = (s2 - (2.0 * a) * s1) + fn * (a * a)
        v += ((-0.5 * sq) / (sd * sd) - fn * math.log(sd)) - const
    if n_hi > 0:
        v += n_hi * log_ndtr((a - rail) / sd)
    if n_lo > 0:
        v += n_lo * log_ndtr((-rail - a) / sd)
    if v != v:
        v = -np.inf
    return v


@njit(nogil=True, cache=True, error_model="numpy")
def likelihood_stage(ave, var, gsq, log_w, particles, active, sums, counts, rail, jitter_sq, smooth, temper_sigma,
                     ll, lw, top, stats, flags):
    """The update's first pass for each active episode with readings: the bandwidth from the cloud's
    covariance, var + |grad|^2 h^2, the misfit tempering, the censored Gaussian log-likelihood
    ``ll`` (NaN as -inf), ``lw = log_w + ll`` (NaN as -inf) and its largest entry ``top[e]``.
    ``stats[e]`` gets (temper, the best finite ll, 0); ``flags[e]`` (fallback False, tempered, any ll
    finite). The caller takes ``exp(lw - top)`` (numpy's, vectorised) for :func:`weights_stage`."""
    n_ep, m = log_w.shape
    w = np.empty(m)
    for e in range(n_ep):
        if not active[e] or counts[e, 0] + counts[e, 1] + counts[e, 2] == 0:
            continue
        a_e, v_e, p = ave[e], var[e], particles[e]
        if smooth:
            _weights_of(log_w[e], w)
            _, _, pxx, _, pyy = _moment_sums(p, w)
            tr = pxx + pyy
            h = math.sqrt(0.25 * (6.0 * (tr if tr > 0.0 else 0.0) / m) + jitter_sq)
            h2 = h * h
            for i in range(m):
                v_e[i] = v_e[i] + gsq[e, i] * h2
        n_free = counts[e, 0]
        fn = float(n_free)
        temper = 1.0
        tempered = False
        if temper_sigma > 0.0 and n_free > 0:
            z_mean = sums[e, 2]
            best = np.inf
            for i in range(m):
                r = abs(z_mean - a_e[i]) / math.sqrt(v_e[i] / fn)
                if r < best:
                    best = r
            if math.isfinite(best) and best > temper_sigma:
                temper = (best / temper_sigma) ** 2
                tempered = True
                for i in range(m):
                    v_e[i] = v_e[i] * temper
        s1, s2 = sums[e, 0], sums[e, 1]
        n_hi, n_lo = counts[e, 1], counts[e, 2]
        const = 0.5 * fn * _LOG_2PI
        best_ll = -np.inf
        best_lw = -np.inf
        for i in range(m):
            v = censored_loglik(a_e[i], v_e[i], s1, s2, n_free, n_hi, n_lo, rail, const)
            if math.isfinite(v) and v > best_ll:
                best_ll = v
            ll[e, i] = v
            t = log_w[e, i] + v
            t = -np.inf if t != t else t
            lw[e, i] = t
            if t > best_lw:
                best_lw = t
        top[e] = best_lw
        stats[e, 0] = temper
        stats[e, 1] = best_ll
        flags[e, 0] = False
        flags[e, 1] = tempered
        flags[e, 2] = math.isfinite(best_ll)


@njit(nogil=True, cache=True, error_model="numpy")
def history_loglik(ave, var, sums, counts, rail, prev, last):
    """Resample-move's likelihood of every reading taken, at n states: ``ave``, ``var`` (H, n) the
    image's prediction of each of the H updates' readings (``sums`` (H, 3): their free readings' sum
    and sum of squares; ``counts`` (H, 3) int: free, high-rail, low-rail), each update's censored
    Gaussian log-likelihood with NaN as -inf (``likelihood.reading_log_likelihood``), summed over the
    first H - 1 updates in their order into ``prev`` and the last one's into ``last`` (both (n,), ``prev``
    zeroed by the caller)."""
    n_h, n = ave.shape
    for h in range(n_h):
        s1, s2 = sums[h, 0], sums[h, 1]
        n_free, n_hi, n_lo = counts[h, 0], counts[h, 1], counts[h, 2]
        const = 0.5 * float(n_free) * _LOG_2PI
        for i in range(n):
            v = censored_loglik(ave[h, i], var[h, i], s1, s2, n_free, n_hi, n_lo, rail, const)
            if h == n_h - 1:
                last[i] = v
            else:
                prev[i] = prev[i] + v


@njit(nogil=True, cache=True, error_model="numpy")
def _ess_at(log_w, ll, beta, lw):
    """ESS of log_w + beta ll (``ll`` with every non-finite entry as -inf, ``lw`` the scratch for
    it); 0 if its log-sum-exp is not finite. By scalar exps: the depletion guard's bisection only."""
    top = -np.inf
    for i in range(ll.shape[0]):
        t = log_w[i] + beta * ll[i]
        lw[i] = t
        if t > top:
            top = t
    if not math.isfinite(top):
        return 0.0
    s = 0.0
    s2 = 0.0
    for i in range(lw.shape[0]):
        v = math.exp(lw[i] - top)
        s += v
        s2 += v * v
    return s * s / s2


@njit(nogil=True, cache=True, error_model="numpy")
def weights_stage(ex, lw, top, ll, log_w, particles, active, counts, ess_min_frac, resample, u, noise, box,
                  carriages, hist_k, hist, moments, flags, stats, w_out):
    """The update's second pass and the rest of the step, for each active episode: with ``ex`` =
    exp(lw - top) from the caller, the log-sum-exp ``top + log(sum ex)``, the effective sample size
    ``(sum ex)^2 / sum ex^2``, the depletion guard (the largest beta < 1 keeping ``ess_min_frac`` M
    effective, by bisection, when the whole likelihood would keep fewer), the uniform fallback, the
    normalised log-weights into ``log_w``; then the weighted cloud's moments into ``moments[e]`` (mean
    x, mean y, P_xx, P_xy, P_yy), its ESS into ``stats[e, 2]``, its histogram around ``carriages[e]``
    into ``hist[e]`` (if ``hist`` has cells), the weights into ``w_out[e]`` (if it has M columns), and
    with ``resample`` the roulette wheel on the draws ``u[e]``, the gather, the jitter ``noise[e]``,
    the clip to ``box`` and equal weights. An episode without readings keeps its weights (the
    reference's update returns early)."""
    n_ep, m = log_w.shape
    w = np.empty(m)
    scratch = np.empty(m)
    clean = np.empty(m)
    c = np.empty(m)
    idx = np.empty(m, np.int64)
    out = np.empty((m, 2))
    cells = hist.shape[1]
    eq = -math.log(m)
    for e in range(n_ep):
        if not active[e]:
            continue
        p = particles[e]
        lwe = log_w[e]
        have = counts[e, 0] + counts[e, 1] + counts[e, 2] > 0
        if have:
            fallback = False
            t = top[e]
            s = 0.0
            s2 = 0.0
            if math.isfinite(t):
                for i in range(m):
                    v = ex[e, i]
                    s += v
                    s2 += v * v
                total = t + math.log(s)
                ess = s * s / s2
            else:
                total = t
                ess = 0.0
            target = ess_min_frac * m
            beta = 1.0
            if target > 1.0 and flags[e, 2] and ess < target:
                for i in range(m):
                    clean[i] = ll[e, i] if math.isfinite(ll[e, i]) else -np.inf
                if _ess_at(lwe, clean, 1.0, scratch) < target:
                    lo, hi = 0.0, 1.0
                    for _ in range(30):
                        mid = 0.5 * (lo + hi)
                        if _ess_at(lwe, clean, mid, scratch) >= target:
                            lo = mid
                        else:
                            hi = mid
                    beta = lo if lo > 1e-12 else 1e-12
            if beta < 1.0:
                stats[e, 0] /= beta
                best = -np.inf
                t = -np.inf
                for i in range(m):
                    v = ll[e, i] * beta
                    if math.isfinite(v) and v > best:
                        best = v
                    x = lwe[i] + v
                    x = -np.inf if x != x else x
                    lw[e, i] = x
                    if x > t:
                        t = x
                stats[e, 1] = best
                s = 0.0
                if math.isfinite(t):
                    for i in range(m):
                        v = math.exp(lw[e, i] - t)
                        ex[e, i] = v
                        s += v
                total = t + math.log(s) if math.isfinite(t) else t
            if not math.isfinite(total):
                fallback = True
                for i in range(m):
                    lwe[i] = eq
                _weights_of(lwe, w)
            else:
                inv = 1.0 / s
                for i in range(m):
                    lwe[i] = lw[e, i] - total
                    w[i] = ex[e, i] * inv
            flags[e, 0] = fallback
        else:
            _weights_of(lwe, w)
        mx, my, pxx, pxy, pyy = _moment_sums(p, w)
        moments[e, 0] = mx
        moments[e, 1] = my
        moments[e, 2] = pxx
        moments[e, 3] = pxy
        moments[e, 4] = pyy
        sq = 0.0
        for i in range(m):
            sq += w[i] * w[i]
        stats[e, 2] = 1.0 / sq
        if w_out.shape[1] == m:
            for i in range(m):
                w_out[e, i] = w[i]
        if cells > 0:
            he = hist[e]
            he[:, :] = 0.0
            square_histogram(p, w, carriages[e, 0], carriages[e, 1], hist_k, cells, he)
        if resample:
            resample_one(p, w, u[e], noise[e], box[0], box[1], box[2], box[3], c, idx, out)
            for i in range(m):
                p[i, 0] = out[i, 0]
                p[i, 1] = out[i, 1]
                lwe[i] = eq


@njit(nogil=True, cache=True, error_model="numpy")
def resample_one(p, w, u, noise, lo_x, hi_x, lo_y, hi_y, c, idx, out):
    """The roulette wheel for weights ``w`` and uniforms ``u`` (the reference's ``Belief.indices``: cumulative
    weight with its last entry set to 1, the count of entries <= each draw, capped at M - 1), then
    the gather, the jitter ``noise`` and the clip to the box into ``out`` (``c``, ``idx``: scratch)."""
    m = w.shape[0]
    acc = 0.0
    for i in range(m):
        acc += w[i]
        c[i] = acc
    c[m - 1] = 1.0
    count_at_most(c, u, idx)
    for i in range(u.shape[0]):
        if idx[i] > m - 1:
            idx[i] = m - 1
    gather_jitter_clip(p, idx, noise, lo_x, hi_x, lo_y, hi_y, out)


@njit(nogil=True, cache=True, error_model="numpy")
def _lookup_pass(p, c, x0, dx, y0, dy, edges, tables, far_grid, far_edges, far_tables, table, baseline_var, floor,
                 ave, var, gsq, rest):
    """ave, var, gsq (E, M) at every particle ``p[e, i] - c[e]``: ``ElectricImage._evaluate(slope="sq")``'s
    numbers (``kernels.bilinear``'s cell arithmetic on the image's ``tables`` (4, nx, ny); off the grid
    (``edges``) the baseline's (0, ``baseline_var``) or, with ``table``, the tabulated model's bilinear
    numbers on ``far_tables`` (2, nx, ny); the variance floored, NaN kept; the slope's square on the grid,
    0 off it). A point off the table (or NaN) is left for the model: its flat index goes into ``rest``;
    returns how many."""
    n_ep, m = p.shape[0], p.shape[1]
    _, nx, ny = tables.shape
    flat, sy, size = tables.reshape(tables.size), np.uintp(ny), np.uintp(nx * ny)
    _, fnx, fny = far_tables.shape
    fflat, fsy, fsize = far_tables.reshape(far_tables.size), np.uintp(fny), np.uintp(fnx * fny)
    fx0, fdx, fy0, fdy = far_grid[0], far_grid[1], far_grid[2], far_grid[3]
    k = 0
    for e in range(n_ep):
        cx, cy = c[e, 0], c[e, 1]
        for i in range(m):
            px = p[e, i, 0] - cx
            py = p[e, i, 1] - cy
            ix, iy, w00, w10, w01, w11 = _cell(px, py, x0, dx, y0, dy, nx, ny)
            if px >= edges[0] and px <= edges[1] and py >= edges[2] and py <= edges[3]:
                b = _corner(0, ix, iy, nx, ny)
                a = _at(flat, b, sy, w00, w10, w01, w11)
                v = _at(flat, b + size, sy, w00, w10, w01, w11)
                gx = _at(flat, b + size + size, sy, w00, w10, w01, w11)
                gy = _at(flat, b + size + size + size, sy, w00, w10, w01, w11)
                g = gx * gx + gy * gy
            elif not table:
                a, v, g = 0.0, baseline_var, 0.0
            elif px >= far_edges[0] and px <= far_edges[1] and py >= far_edges[2] and py <= far_edges[3]:
                jx, jy, u00, u10, u01, u11 = _cell(px, py, fx0, fdx, fy0, fdy, fnx, fny)
                b = _corner(0, jx, jy, fnx, fny)
                a = _at(fflat, b, fsy, u00, u10, u01, u11)
                v = _at(fflat, b + fsize, fsy, u00, u10, u01, u11)
                g = 0.0
            else:
                rest[k] = e * m + i
                k += 1
                a, v, g = np.nan, np.nan, 0.0
            if not (v != v or v >= floor):
                v = floor
            ave[e, i] = a
            var[e, i] = v
            gsq[e, i] = g
    return k


def lookup_sq(image, particles, carriages):
    """(ave, var, gsq), each (E, M): ``image.lookup_gradient_sq(particles[e] - carriages[e])`` for every
    episode e of ``particles`` (E, M, 2) and ``carriages`` (E, 2), the same numbers: one compiled pass
    (:func:`_lookup_pass`) where the image's grid is regular and its off-grid policy the baseline or a
    tabulated model, the model itself for the points beyond its table; else the image's own lookup."""
    p = np.ascontiguousarray(particles, dtype=float)
    c = np.ascontiguousarray(carriages, dtype=float).reshape(-1, 2)
    n_ep, m = p.shape[0], p.shape[1]
    reg = image._regular
    model = image.off_grid_model
    table = image.off_grid == "model" and isinstance(model, OffGridTable)
    if reg is None or not (image.off_grid == "baseline" or table):
        rel = (p - c[:, None, :]).reshape(-1, 2)
        ave, var, gsq = image.lookup_gradient_sq(rel)
        return (np.ascontiguousarray(ave, dtype=float).reshape(n_ep, m), np.array(var, dtype=float).reshape(n_ep, m),
                np.ascontiguousarray(gsq, dtype=float).reshape(n_ep, m))
    ave, var, gsq = np.empty((n_ep, m)), np.empty((n_ep, m)), np.empty((n_ep, m))
    rest = np.empty(n_ep * m, np.int64)
    if table:
        far_grid, far_edges, far_tables = np.array(model._grid), model._edges, model.tables
    else:
        far_grid, far_edges, far_tables = np.zeros(4), np.zeros(4), np.zeros((2, 2, 2))
    floor = float(image.var_floor_v2)
    baseline = float(image.baseline_var_v2) if not table else 0.0
    x0, dx, y0, dy = reg
    k = _lookup_pass(p, c, x0, dx, y0, dy, image._edges, image._stacked, far_grid, far_edges, far_tables, table,
                     baseline, floor, ave, var, gsq, rest)
    if k:                                     # beyond the table (or NaN): the model's own numbers, floored
        where = rest[:k]
        e, i = where // m, where % m
        m_ave, m_var = (np.asarray(v, float) for v in model.model((p[e, i] - c[e]).reshape(-1, 2)))
        ave.reshape(-1)[where] = m_ave
        var.reshape(-1)[where] = np.maximum(m_var, floor)
    return ave, var, gsq


@njit(nogil=True, cache=True)
def draw_resampling(rng, systematic, jitter_m, u, noise):
    """A resampling's draws from the ``Generator`` ``rng``, numpy's numbers in the reference's order
    (``Belief.uniforms``, then ``PaperFilter.jitter_draws``): into ``u`` (M,) the M uniforms
    (multinomial) or one uniform's shifted grid ``(u0 + i) / M`` (``systematic``), then into ``noise``
    (M, 2) the jitter's normals of sd ``jitter_m``, row by row (C order), or zeros without jitter."""
    m = u.shape[0]
    if systematic:
        u0 = rng.random()
        for i in range(m):
            u[i] = (u0 + i) / m
    else:
        for i in range(m):
            u[i] = rng.random()
    if jitter_m > 0.0:
        for i in range(m):
            noise[i, 0] = rng.normal(0.0, jitter_m)
            noise[i, 1] = rng.normal(0.0, jitter_m)
    else:
        for i in range(m):
            noise[i, 0] = 0.0
            noise[i, 1] = 0.0


def step(ave, var, gsq, log_w, particles, active, sums, counts, *, rail, jitter_sq, smooth, temper_sigma,
         ess_min_frac, resample, u, noise, box, carriages, hist_k, hist, weights=False):
    """N episodes' filter steps (module docstring): :func:`likelihood_stage`, numpy's exp of every
    episode's log-weights at once, :func:`weights_stage`. Shapes as :func:`weights_stage` says;
    returns (moments (N, 5), flags (N, 3): fallback, tempered, any finite ll; stats (N, 3): temper,
    the best log-likelihood, the ESS after the update; with ``weights`` the weights after the update
    (N, M), else None)."""
    n_ep, m = log_w.shape
    ll, lw = np.empty((n_ep, m)), np.full((n_ep, m), -np.inf)
    top = np.full(n_ep, -np.inf)
    moments_out, flags, stats = np.zeros((n_ep, 5)), np.zeros((n_ep, 3), np.bool_), np.zeros((n_ep, 3))
    stats[:, 0] = 1.0
    stats[:, 1] = np.nan
    likelihood_stage(ave, var, gsq, log_w, particles, active, sums, counts, rail, jitter_sq, smooth, temper_sigma,
                     ll, lw, top, stats, flags)
    with np.errstate(invalid="ignore"):
        ex = np.exp(lw - np.where(np.isfinite(top), top, 0.0)[:, None])
    w_out = np.empty((n_ep, m if weights else 0))
    weights_stage(ex, lw, top, ll, log_w, particles, active, counts, ess_min_frac, resample, u, noise, box,
                  carriages, hist_k, hist, moments_out, flags, stats, w_out)
    return moments_out, flags, stats, (w_out if weights else None)


def reading_sums(z, rail: float, tol: float):
    """(s1, s2, mean, n_free, n_hi, n_lo) of the finite readings ``z`` (the update's split at the rails:
    numpy's sums and ``readings_mean``; one reading in scalars, the same numbers)."""
    if len(z) == 1:
        v = float(z[0])
        if not math.isfinite(v):
            return 0.0, 0.0, 0.0, 0, 0, 0
        if v >= rail - tol:
            return 0.0, 0.0, 0.0, 0, 1, 0
        if v <= -rail + tol:
            return 0.0, 0.0, 0.0, 0, 0, 1
        return v + 0.0, v * v, v + 0.0, 1, 0, 0      # numpy's sum starts from +0.0
    z = np.asarray(z, float).ravel()
    z = z[np.isfinite(z)]
    hi = z >= rail - tol
    lo = z <= -rail + tol
    free = z[~(hi | lo)]
    if free.size:
        s1, s2, mean = float(free.sum()), float((free ** 2).sum()), float(readings_mean(free))
    else:
        s1 = s2 = mean = 0.0
    return s1, s2, mean, int(free.size), int(hi.sum()), int(lo.sum())


def warm_up() -> None:
    """Load (or, the first time after an install, compile) every loop now."""
    n, m = 1, 4
    z2 = np.zeros((n, m))
    step(z2 + 0.1, z2 + 1.0, z2.copy(), z2 - math.log(m), np.zeros((n, m, 2)), np.ones(n, np.bool_), np.zeros((n, 3)),
         np.ones((n, 3), np.int64), rail=10.0, jitter_sq=1e-6, smooth=True, temper_sigma=3.0, ess_min_frac=0.02,
         resample=True, u=np.full((n, m), 0.5), noise=np.zeros((n, m, 2)), box=np.array([-1.0, 1.0, -1.0, 1.0]),
         carriages=np.zeros((n, 2)), hist_k=1.0, hist=np.zeros((n, 2, 2)))
    moments(np.zeros((m, 2)), z2[0], np.empty(m))
    draw_resampling(np.random.default_rng(0), False, 1e-3, np.empty(m), np.empty((m, 2)))
    resample_one(np.zeros((m, 2)), np.full(m, 0.25), np.full(m, 0.5), np.zeros((m, 2)), -1.0, 1.0, -1.0, 1.0,
                 np.empty(m), np.empty(m, np.int64), np.empty((m, 2)))
    history_loglik(np.zeros((2, m)), np.ones((2, m)), np.zeros((2, 3)), np.ones((2, 3), np.int64), 10.0, np.zeros(m),
                   np.zeros(m))
