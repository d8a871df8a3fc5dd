"""The estimator's compiled loops (electrolocation.estimator.kernels) against a second method each:
scipy's interpolator, numpy's bincount, scipy's ndtr; and the filter's logsumexp against scipy's."""

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator
from scipy.special import logsumexp as scipy_logsumexp
from scipy.special import ndtr

from electrolocation.estimator import kernels
from electrolocation.estimator.controllers import costs_exact, costs_fast
from electrolocation.estimator.image import ElectricImage


def _grid_tables(rng, nx=13, ny=9):
    x = -0.03 + 0.005 * np.arange(nx)
    y = -0.02 + 0.005 * np.arange(ny)
    return x, y, rng.normal(size=(4, nx, ny))


def test_bilinear_matches_scipy_on_the_grid_and_clamps_off_it():
    rng = np.random.default_rng(0)
    x, y, tables = _grid_tables(rng)
    p = np.column_stack([rng.uniform(x[0], x[-1], 500), rng.uniform(y[0], y[-1], 500)])
    p = np.vstack([p, [[x[0], y[0]], [x[-1], y[-1]], [x[3], y[-1]], [x[-1], y[2]]]])    # corners and edges
    out, inside = np.empty((4, len(p))), np.empty(len(p), bool)
    edges = np.array([x[0], x[-1], y[0], y[-1]])
    kernels.bilinear(p, x[0], x[1] - x[0], y[0], y[1] - y[0], edges, tables, out, inside)
    assert inside.all()
    for t in range(4):
        ref = RegularGridInterpolator((x, y), tables[t], method="linear")(p)
        np.testing.assert_allclose(out[t], ref, rtol=0, atol=1e-12)
    # off the grid: the value at the nearest edge point (the caller applies the off-grid policy)
    far = np.array([[x[-1] + 0.5, y[2]], [x[0] - 1.0, y[0] - 1.0], [np.nan, np.nan]])
    out = np.empty((4, 3))
    kernels.bilinear(far, x[0], x[1] - x[0], y[0], y[1] - y[0], edges, tables, out, inside[:3])
    assert not inside[:3].any()
    np.testing.assert_allclose(out[:, 0], tables[:, -1, 2], atol=1e-12)
    np.testing.assert_allclose(out[:, 1], tables[:, 0, 0], atol=1e-12)
    np.testing.assert_allclose(out[:, 2], tables[:, 0, 0], atol=1e-12)    # a NaN point reads a corner, safely


def test_image_lookup_on_an_even_grid_matches_scipy():
    """An image's lookup through the compiled loop: its mean, floored variance and slopes are
    scipy's interpolation of the grid, np.gradient's slopes, inside the grid."""
    rng = np.random.default_rng(1)
    x, y, tables = _grid_tables(rng)
    var = np.abs(tables[1]) + 0.1
    im = ElectricImage(x_m=x, y_m=y, ave_v=tables[0], var_v=var, rail_v=10.0)
    assert im._regular is not None
    p = np.column_stack([rng.uniform(x[0], x[-1], 400), rng.uniform(y[0], y[-1], 400)])
    ave, v, g = im.lookup_gradient(p)
    rgi = lambda a: RegularGridInterpolator((x, y), a, method="linear")(p)    # noqa: E731
    np.testing.assert_allclose(ave, rgi(tables[0]), atol=1e-12)
    np.testing.assert_allclose(v, np.maximum(rgi(var), im.var_floor_v2), atol=1e-12)
    gx, gy = np.gradient(tables[0], x, y)
    np.testing.assert_allclose(g, np.column_stack([rgi(gx), rgi(gy)]), atol=1e-9)
    # the loop's own inside test is ElectricImage.inside's, at its 1e-12 m tolerance on every edge
    edge = [[x[0] - 5e-13, 0.0], [x[0] - 5e-12, 0.0], [x[-1] + 5e-13, 0.0], [x[-1] + 5e-12, 0.0],
            [0.0, y[0] - 5e-13], [0.0, y[0] - 5e-12], [0.0, y[-1] + 5e-13], [0.0, y[-1] + 5e-12], [np.nan, 0.0]]
    q = np.vstack([p, edge, rng.uniform(-0.1, 0.1, (200, 2))])
    inside, _ = im._bilinear(q)
    np.testing.assert_array_equal(inside, im.inside(q))
    assert inside[len(p):len(p) + 9].tolist() == [True, False] * 4 + [False]


def _numpy_binning(ave, fc, mom, z0, h, shift, n_grid, c_lo, n_cls):
    """The linear binning by np.bincount (the form the compiled loop replaced)."""
    k_opts = ave.shape[0]
    fz = np.clip((ave - z0) / h + shift, 0.0, n_grid - 1.0)
    gz = np.minimum(fz.astype(np.intp), n_grid - 2)
    tz = fz - gz
    gc = np.minimum(fc.astype(np.intp) - c_lo, n_cls - 2)
    tc = fc - c_lo - gc
    kk = np.arange(k_opts)[:, None]
    out = np.zeros((n_cls, mom.shape[1] * k_opts, n_grid))
    for j in range(mom.shape[1]):
        for dc, wc in ((0, 1 - tc), (1, tc)):
            for dz, wz in ((0, 1 - tz), (1, tz)):
                idx = ((gc + dc) * mom.shape[1] * k_opts * n_grid + (j * k_opts + kk) * n_grid + gz + dz).ravel()
                out += np.bincount(idx, weights=(wc * wz * mom[None, :, j]).ravel(),
                                   minlength=out.size).reshape(out.shape)
    return out


@pytest.mark.parametrize("n_mom, shift", [(4, 0.0), (1, 3.0)])
def test_bin_linear_matches_bincount(n_mom, shift):
    rng = np.random.default_rng(2)
    k_opts, m, n_grid = 5, 300, 64
    ave = rng.uniform(-12, 12, (k_opts, m))            # some beyond the grid: clipped to its ends
    fc = rng.uniform(0, 4.5, (k_opts, m))
    mom = rng.uniform(0.1, 2, (m, n_mom))
    c_lo, n_cls = 0, 6
    got = np.zeros((n_cls, n_mom * k_opts, n_grid))
    kernels.bin_linear(ave, fc, mom, -10.0, 20.0 / (n_grid - 1), shift, n_grid, c_lo, n_cls, got)
    ref = _numpy_binning(ave, fc, mom, -10.0, 20.0 / (n_grid - 1), shift, n_grid, c_lo, n_cls)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
    # every prediction's weight is spread, none lost: the bins sum to the weights
    np.testing.assert_allclose(got.sum(axis=(0, 2)).reshape(n_mom, k_opts), np.tile(mom.sum(axis=0)[:, None], k_opts),
                               rtol=1e-12)


def test_read_trace_reads_back_and_takes_the_censored_sums_at_the_rails():
    rng = np.random.default_rng(3)
    k_opts, m, n_grid, rail = 3, 50, 40, 10.0
    h = 2 * rail / (n_grid - 1)
    ave = rng.uniform(-9.9, 9.9, (k_opts, m))
    ave[0, :3] = [rail, rail + 1, -rail]
    table = rng.uniform(0.5, 2.0, (4, k_opts, n_grid))
    hi, lo = rng.uniform(0.5, 2, (k_opts, 4)), rng.uniform(0.5, 2, (k_opts, 4))
    out = np.empty((k_opts, m))
    kernels.read_trace(ave, table, -rail, h, n_grid, rail - 1e-6, -rail + 1e-6, hi, lo, out)
    fz = (ave + rail) / h
    gz = np.minimum(fz.astype(int), n_grid - 2)
    tz = fz - gz
    kk = np.arange(k_opts)[:, None]
    s = np.stack([(1 - tz) * table[j][kk, gz] + tz * table[j][kk, gz + 1] for j in range(4)], axis=-1)
    s[ave >= rail - 1e-6] = np.broadcast_to(hi[:, None], s.shape)[ave >= rail - 1e-6]
    s[ave <= -rail + 1e-6] = np.broadcast_to(lo[:, None], s.shape)[ave <= -rail + 1e-6]
    ref = s[..., 3] / s[..., 0] - (s[..., 1] / s[..., 0]) ** 2 - (s[..., 2] / s[..., 0]) ** 2
    np.testing.assert_allclose(out, ref, rtol=1e-13)
    assert out[0, 0] == pytest.approx(hi[0, 3] / hi[0, 0] - (hi[0, 1] / hi[0, 0]) ** 2 - (hi[0, 2] / hi[0, 0]) ** 2)
    assert out[0, 2] == pytest.approx(lo[0, 3] / lo[0, 0] - (lo[0, 1] / lo[0, 0]) ** 2 - (lo[0, 2] / lo[0, 0]) ** 2)


def test_censored_sums_match_ndtr():
    rng = np.random.default_rng(4)
    ave = rng.uniform(-12, 12, (4, 400))
    sd = rng.uniform(0.05, 3, (4, 400))
    mom = rng.uniform(-1, 2, (400, 4))
    hi, lo = np.zeros((4, 4)), np.zeros((4, 4))
    kernels.censored_sums(ave, sd, mom, 10.0, hi, lo)
    np.testing.assert_allclose(hi, ndtr((ave - 10.0) / sd) @ mom, rtol=1e-11, atol=1e-300)
    np.testing.assert_allclose(lo, ndtr((-10.0 - ave) / sd) @ mom, rtol=1e-11, atol=1e-300)


def test_fast_costs_still_track_the_exact_ones():
    """The whole fast vote through the compiled loops, against the all-pairs sum."""
    rng = np.random.default_rng(5)
    m = 400
    p = rng.uniform(-0.05, 0.05, (m, 2))
    ave = np.stack([np.tanh(30 * (p[:, 0] - c)) * 10.5 for c in (-0.02, 0.0, 0.03)])   # some at the rails
    ave = np.clip(ave, -10, 10)
    var = np.full_like(ave, 0.3 ** 2)
    q = p - p.mean(axis=0)
    mom = np.column_stack([np.ones(m), q, (q ** 2).sum(axis=1)])
    fast = costs_fast(ave, var, mom, rail_v=10.0)
    exact = costs_exact(ave, var, mom, rail_v=10.0)
    np.testing.assert_allclose(fast, exact, rtol=0.02, atol=1e-7)


def test_the_filters_logsumexp_matches_scipy():
    from electrolocation.estimator.likelihood import logsumexp as _logsumexp
    rng = np.random.default_rng(6)
    a = rng.normal(0, 30, 2500)
    assert _logsumexp(a) == pytest.approx(float(scipy_logsumexp(a)), rel=1e-14)
    a[::3] = -np.inf
    assert _logsumexp(a) == pytest.approx(float(scipy_logsumexp(a)), rel=1e-14)
    assert _logsumexp(np.full(4, -np.inf)) == -np.inf
    assert _logsumexp(np.array([0.0, np.inf])) == np.inf
    assert np.isnan(_logsumexp(np.array([0.0, np.nan])))


def _cumulative(w):
    c = np.cumsum(w / w.sum())
    c[-1] = 1.0
    return c


@pytest.mark.parametrize("kind", ["uniform", "peaked", "one", "zeros", "ties"])
def test_count_at_most_is_searchsorted_right(kind):
    """The resampling's bucket search gives numpy's binary search's indices, whatever the weights:
    even ones, a peaked belief (most weights ~1e-300), all on one particle, runs of zero weight,
    and queries exactly at cumulative values (ties) and at 0."""
    rng = np.random.default_rng(3)
    m = 2500
    w = {"uniform": np.ones(m), "peaked": np.exp(-0.5 * rng.normal(0, 40, m) ** 2),
         "one": np.where(np.arange(m) == 1234, 1.0, 0.0), "zeros": np.where(rng.random(m) < 0.7, 0.0, rng.random(m)),
         "ties": np.ones(m)}[kind]
    c = _cumulative(w)
    u = rng.random(3 * m)
    if kind == "ties":
        u = np.concatenate([c[::7], [0.0], c[-2:], (np.arange(m) + 0.5) / m])
    u = np.concatenate([u, [0.0, np.nextafter(1.0, 0.0)]])
    got = np.empty(len(u), np.int64)
    kernels.count_at_most(c, u, got)
    np.testing.assert_array_equal(got, np.searchsorted(c, u, side="right"))


def test_gather_jitter_clip_is_numpys():
    rng = np.random.default_rng(4)
    parts = rng.uniform(-0.07, 0.07, (1000, 2))
    idx = rng.integers(0, 1000, 1000)
    noise = rng.normal(0, 0.01, (1000, 2))
    out = np.empty((1000, 2))
    kernels.gather_jitter_clip(parts, idx, noise, -0.06, 0.06, -0.05, 0.04, out)
    ref = np.clip(parts[idx] + noise, [-0.06, -0.05], [0.06, 0.04])
    assert (ref == [-0.06, -0.05]).any() and (ref == [0.06, 0.04]).any()      # both edges reached
    np.testing.assert_array_equal(out, ref)


def test_square_histogram_is_numpys_bincount_bit_for_bit():
    """The environment's belief histogram (kernels.square_histogram) against np.bincount of the
    cells the particles fall in: particles inside, outside, on the cell edges and on the square's
    edges (the upper edge excluded), weights of many magnitudes."""
    rng = np.random.default_rng(8)
    cells, half = 8, 0.06
    k = cells / (2 * half)
    c = np.array([0.0123, -0.0311])
    p = c + rng.uniform(-0.09, 0.09, (3000, 2))
    p[:40] = c + (rng.integers(-5, 6, (40, 2)) * (2 * half / cells))        # on cell edges, some on the rim
    w = rng.lognormal(0.0, 4.0, len(p))
    fx, fy = (p[:, 0] - c[0]) * k + cells / 2, (p[:, 1] - c[1]) * k + cells / 2
    ok = (fx >= 0) & (fx < cells) & (fy >= 0) & (fy < cells)
    want = np.bincount(fx[ok].astype(np.intp) * cells + fy[ok].astype(np.intp), weights=w[ok],
                       minlength=cells * cells).reshape(cells, cells)
    got = np.zeros((cells, cells))
    kernels.square_histogram(p, w, float(c[0]), float(c[1]), k, cells, got)
    assert 0 < ok.sum() < len(p)
    np.testing.assert_array_equal(got, want)


# ---------------------------------------------------------------- the filter's update, row by row: numpy's numbers

def _bits(a):
    return np.ascontiguousarray(np.asarray(a, float)).view(np.int64)


def _awkward(rng, n=400):
    """Values with the cases the loops must treat as numpy does: zeros of both signs, NaN, +/-inf,
    subnormals, and ordinary numbers of many scales."""
    v = rng.normal(size=n) * 10.0 ** rng.integers(-6, 4, n)
    v[:8] = [0.0, -0.0, np.nan, np.inf, -np.inf, 5e-324, -1e-310, 1e300]
    return v


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_minus_point_and_deviations_are_numpys_broadcasts_bit_for_bit():
    rng = np.random.default_rng(7)
    p = np.column_stack([_awkward(rng), _awkward(rng)[::-1]])
    c = np.array([0.013, -0.0])
    out = np.empty_like(p)
    kernels.minus_point(p, float(c[0]), float(c[1]), out)
    np.testing.assert_array_equal(_bits(out), _bits(p - c[None, :]))
    w = np.abs(_awkward(rng))
    d, dw = np.empty_like(p), np.empty_like(p)
    kernels.deviations(p, float(c[0]), float(c[1]), w, d, dw)
    ref_d = p - c
    np.testing.assert_array_equal(_bits(d), _bits(ref_d))
    np.testing.assert_array_equal(_bits(dw), _bits(ref_d * w[:, None]))


def test_rows_where_and_scatter_are_boolean_indexing():
    rng = np.random.default_rng(8)
    p = np.column_stack([_awkward(rng, 300), _awkward(rng, 300)[::-1]])
    mask = rng.random(300) < 0.4
    mask[:8] = True
    q, idx = np.empty_like(p), np.empty(300, np.int64)
    k = kernels.rows_where(p, mask, q, idx)
    assert k == mask.sum()
    np.testing.assert_array_equal(_bits(q[:k]), _bits(p[mask]))
    np.testing.assert_array_equal(idx[:k], np.flatnonzero(mask))
    out = rng.normal(size=300)
    ref = out.copy()
    vals = _awkward(rng, k)
    ref[mask] = vals
    kernels.scatter(vals, idx[:k], out)
    np.testing.assert_array_equal(_bits(out), _bits(ref))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_floor_and_slope_sq_is_maximum_and_where():
    rng = np.random.default_rng(9)
    var, gx, gy = _awkward(rng), _awkward(rng), _awkward(rng)
    inside = rng.random(len(var)) < 0.7
    floor = 1e-4
    got, gsq = var.copy(), np.empty(len(var))
    kernels.floor_and_slope_sq(got, floor, gx, gy, inside, gsq)
    np.testing.assert_array_equal(_bits(got), _bits(np.maximum(var, floor)))
    np.testing.assert_array_equal(_bits(gsq), _bits(np.where(inside, gx ** 2 + gy ** 2, 0.0)))


@pytest.mark.parametrize("n", [1, 3])
def test_gaussian_loglik_is_the_numpy_form_bit_for_bit(n):
    rng = np.random.default_rng(10 + n)
    ave = _awkward(rng)
    sd = np.abs(_awkward(rng))
    free = rng.normal(size=n) * 2.0
    s1, s2 = free.sum(), (free ** 2).sum()
    const = 0.5 * n * np.log(2 * np.pi)
    out = np.zeros(len(ave))
    with np.errstate(all="ignore"):
        kernels.gaussian_loglik(ave, sd, np.log(sd), float(s1), float(s2), n, const, out)
        ref = np.zeros(len(ave))
        sq = s2 - 2 * ave * s1 + n * ave ** 2
        ref += -0.5 * sq / sd ** 2 - n * np.log(sd) - 0.5 * n * float(np.log(2 * np.pi))
    np.testing.assert_array_equal(_bits(out), _bits(ref))


def test_least_misfit_is_nanmin_of_the_misfits():
    rng = np.random.default_rng(12)
    ave, var = _awkward(rng), np.abs(_awkward(rng))
    with np.errstate(all="ignore"):
        for n, mean in ((1, 0.3), (4, -2.5), (2, np.inf)):
            r = np.abs(mean - ave) / np.sqrt(var / n)
            ref = float(np.nanmin(r)) if np.isfinite(r).any() else np.inf
            assert kernels.least_misfit(mean, ave, var, n) == ref
        assert kernels.least_misfit(0.0, np.full(3, np.nan), np.ones(3), 1) == np.inf     # nothing finite: inf


def test_add_log_likelihood_is_the_numpy_form_and_says_when_the_guard_cannot_reuse_it():
    rng = np.random.default_rng(13)
    for case in range(4):
        log_w = np.log(rng.dirichlet(np.ones(200)))
        ll = rng.normal(size=200) * 30
        ll[:5] = [np.nan, -np.inf, -0.0, 5e-324, -1e-310]
        if case == 1:
            ll[5] = np.inf                   # an ll of +inf: the guard reads it as -inf
        if case == 2:
            log_w[7], ll[7] = np.inf, -np.inf    # a NaN sum
        if case == 3:
            ll[:] = np.nan
        ref_ll = np.where(np.isnan(ll), -np.inf, ll)
        with np.errstate(invalid="ignore"):
            ref_lw = log_w + ref_ll
        ref_lw = np.where(np.isnan(ref_lw), -np.inf, ref_lw)
        got_ll, lw = ll.copy(), np.empty(200)
        top, finite, other = kernels.add_log_likelihood(log_w, got_ll, lw)
        np.testing.assert_array_equal(_bits(got_ll), _bits(ref_ll))
        np.testing.assert_array_equal(_bits(lw), _bits(ref_lw))
        want_top = float(np.max(np.where(np.isfinite(ref_ll), ref_ll, -np.inf)))
        assert np.float64(top).view(np.int64) == np.float64(want_top).view(np.int64)
        assert finite == bool(np.isfinite(ref_ll).any())
        # the guard's own ESS(1) arrays: log_w + where(isfinite(ll), ll, -inf)
        with np.errstate(invalid="ignore"):
            guard_lw = log_w + 1.0 * np.where(np.isfinite(ref_ll), ref_ll, -np.inf)
        assert other == (not np.array_equal(guard_lw, lw, equal_nan=False)) == (case in (1, 2))
