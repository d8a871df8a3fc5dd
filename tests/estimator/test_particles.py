"""Particle filter: likelihood, censoring, robustness, resampling."""

import numpy as np
import pytest
from scipy.stats import norm

from electrolocation.estimator.particles import ParticleFilter, log_likelihood
from electrolocation.models.scene import Box
from tests.helpers import numpy_lookup_gradient_sq, synthetic_image

BOX = Box(-0.06, 0.06, -0.06, 0.06)


def _ramp_image(rail=10.0, sd=0.4):
    """ave = 200 V/m * x_s, clipped at the rail: readings identify x only."""
    return synthetic_image(lambda gx, gy: np.clip(200.0 * gx, -rail, rail), np.linspace(-0.12, 0.12, 61), sd_v=sd,
                           rail_v=rail, var_floor_frac=0.0)


def test_log_likelihood_gaussian_and_censored_match_scipy():
    ave = np.array([-3.0, 0.0, 9.5, 12.0])
    var = np.array([0.16, 0.25, 0.16, 1.0])
    sd = np.sqrt(var)
    z = np.array([0.3, -1.1])
    np.testing.assert_allclose(log_likelihood(z, ave, var, rail_v=10.0),
                               norm.logpdf(z[:, None], ave, sd).sum(0), rtol=1e-12)
    np.testing.assert_allclose(log_likelihood([10.0], ave, var, rail_v=10.0), norm.logsf(10.0, ave, sd), rtol=1e-9)
    np.testing.assert_allclose(log_likelihood([-10.0], ave, var, rail_v=10.0), norm.logcdf(-10.0, ave, sd),
                               rtol=1e-9)
    # a reading far below anything predicted is still finite in log space
    assert np.all(np.isfinite(log_likelihood([-10.0], np.array([10.0]), np.array([1e-4]), rail_v=10.0)))


def test_update_posterior_mean_matches_closed_form():
    """A reading z on the ramp pins x_s to z / 200; the posterior mean x is carriage + z/200."""
    pf = ParticleFilter(_ramp_image(), BOX, np.random.default_rng(0), n_particles=20000, smooth=False)
    c = np.array([0.01, 0.0])
    pf.update([2.0], c)
    assert pf.mean()[0] == pytest.approx(0.01 + 2.0 / 200.0, abs=3e-4)
    # sd of x is 0.4 V / 200 V/m = 2 mm; y stays uniform on [-60, 60] mm (var 0.12^2 / 12)
    cov = pf.cov()
    assert np.sqrt(cov[0, 0]) == pytest.approx(0.002, rel=0.1)
    assert cov[1, 1] == pytest.approx(0.12 ** 2 / 12, rel=0.1)


def test_saturated_reading_is_censored_not_gaussian():
    """At +rail, the particles predicting beyond the rail keep their weight; none is favoured
    for predicting exactly the rail (a Gaussian at z = rail would make a narrow band)."""
    pf = ParticleFilter(_ramp_image(rail=4.0), BOX, np.random.default_rng(1), n_particles=20000)
    info = pf.update([4.0], np.zeros(2))
    assert info.n_censored == 1
    x = pf.particles[:, 0]
    w = pf.weights
    # x_s > 20 mm predicts >= rail (weight ~0.5..1); x_s < 10 mm is > 5 sigma below
    assert w[x < 0.010].sum() < 1e-4
    assert w[x > 0.030].sum() == pytest.approx(1.0 * (x > 0.030).mean() / ((x > 0.018).mean()), rel=0.15)


def test_nan_outlier_and_underflow_never_break_the_cloud():
    pf = ParticleFilter(_ramp_image(), BOX, np.random.default_rng(2), n_particles=500)
    before = pf.log_w.copy()
    info = pf.update([np.nan], np.zeros(2))
    assert info.n_nan == 1 and info.n_used == 0
    np.testing.assert_array_equal(pf.log_w, before)
    info = pf.update([1e6], np.zeros(2))               # far from anything predicted
    assert np.all(np.isfinite(pf.weights)) and pf.weights.sum() == pytest.approx(1.0)
    pf.predict = lambda c, image=None: (np.full(pf.n, np.nan), np.full(pf.n, np.nan))
    info = pf.update([0.0], np.zeros(2))
    assert info.uniform_fallback and pf.n_fallback == 1
    np.testing.assert_allclose(pf.weights, 1.0 / pf.n)
    pf.resample()
    assert pf.particles.shape == (500, 2) and np.all(np.isfinite(pf.particles))


@pytest.mark.parametrize("resampler", ["multinomial", "systematic"])
def test_resampling_and_jitter(resampler):
    rng = np.random.default_rng(3)
    pf = ParticleFilter(_ramp_image(), BOX, rng, n_particles=4000, resampler=resampler)
    pf.particles[:] = [0.0, 0.0]
    pf.particles[:1000] = [0.02, 0.02]
    lw = np.full(pf.n, -np.inf)
    lw[:1000] = np.log(0.75 / 1000)
    lw[1000:] = np.log(0.25 / 3000)
    pf.log_w = lw
    pf.resample()
    near = np.linalg.norm(pf.particles - [0.02, 0.02], axis=1) < 0.006
    frac = near.mean()
    if resampler == "systematic":
        assert abs(frac - 0.75) <= 2.0 / pf.n          # systematic: counts within one of M w
    else:
        assert abs(frac - 0.75) < 4 * np.sqrt(0.75 * 0.25 / pf.n)
    d = pf.particles[near] - [0.02, 0.02]
    assert d.std() == pytest.approx(1e-3, rel=0.06)     # the 1 mm jitter
    np.testing.assert_allclose(pf.weights, 1.0 / pf.n)


@pytest.mark.parametrize("resampler", ["multinomial", "systematic"])
def test_resampling_is_the_numpy_roulette_wheel_to_the_bit(resampler):
    """The compiled search, gather, jitter and clip give what the numpy form gives from the same
    random stream: cumulative weights, np.searchsorted, fancy indexing, normal jitter, Box.clip."""
    pf = ParticleFilter(_ramp_image(), BOX, np.random.default_rng(5), n_particles=3000, resampler=resampler)
    pf.log_w = -0.5 * (np.linalg.norm(pf.particles - [0.05, -0.05], axis=1) / 0.01) ** 2
    pf.log_w -= np.log(np.sum(np.exp(pf.log_w)))
    ref_rng = np.random.default_rng(6)
    pf.rng = np.random.default_rng(6)
    c = np.cumsum(np.exp(pf.log_w))
    c[-1] = 1.0
    u = ref_rng.random(pf.n) if resampler == "multinomial" else (ref_rng.random() + np.arange(pf.n)) / pf.n
    p = pf.particles[np.minimum(np.searchsorted(c, u, side="right"), pf.n - 1)]
    ref = BOX.clip(p + ref_rng.normal(0.0, pf.jitter_m, p.shape))
    pf.resample()
    assert (ref == [BOX.x_max_m, BOX.y_min_m]).any(axis=0).all()     # the clip is exercised
    np.testing.assert_array_equal(pf.particles, ref)


def test_kernel_smoothing_adds_gradient_times_bandwidth():
    """On the ramp |grad ave| = 200 V/m; a uniform 120 mm square has trace P = 2 * 0.12^2 / 12."""
    pf = ParticleFilter(_ramp_image(), BOX, np.random.default_rng(4), n_particles=10000)
    h2 = 0.25 * 6 * (2 * 0.12 ** 2 / 12) / pf.n + 1e-3 ** 2
    assert pf.bandwidth_m() ** 2 == pytest.approx(h2, rel=0.03)
    c = np.zeros(2)
    inner = np.all(np.abs(pf.particles) < 0.04, axis=1)      # away from the clipped part and grid edge
    _, var = pf.predict(c)
    np.testing.assert_allclose(var[inner], 0.16 + 200.0 ** 2 * pf.bandwidth_m() ** 2, rtol=1e-6)


def test_tempering_keeps_the_cloud_when_no_particle_fits():
    """A reading 10 sd from every particle's prediction: tempered so the best sits at 3 sd."""
    pf = ParticleFilter(_ramp_image(), BOX, np.random.default_rng(5), n_particles=2000, smooth=False)
    pf.particles[:, 0] = np.linspace(-0.01, 0.0, pf.n)         # predictions in [-2, 0] V
    info = pf.update([4.0 + 0.0], np.zeros(2))                 # 4 V: 10 sd above the best (0 V)
    assert info.temper == pytest.approx((10.0 / 3.0) ** 2, rel=1e-3)
    assert pf.ess() > 20


def test_depletion_guard_keeps_two_percent_effective():
    """A 1 mV likelihood on a 200 V/m ramp is a 5 um band: one particle would take everything."""
    im = _ramp_image(sd=0.001)
    plain = ParticleFilter(im, BOX, np.random.default_rng(6), n_particles=2500, smooth=False,
                           temper_sigma=None, ess_min_frac=0.0)
    plain.update([1.234], np.zeros(2))
    assert plain.ess() < 5
    pf = ParticleFilter(im, BOX, np.random.default_rng(6), n_particles=2500, smooth=False, temper_sigma=None)
    info = pf.update([1.234], np.zeros(2))
    assert info.temper > 1 and pf.ess() == pytest.approx(50, rel=0.02)
    # the guard keeps the right place on top: the weighted mean x is still near 1.234 / 200
    assert pf.mean()[0] == pytest.approx(1.234 / 200, abs=0.002)


def _numpy_update(pf, readings, carriage):
    """The fixed-jitter filter's update in plain numpy, written out here as the reference for the
    compiled loops that do its arithmetic (``estimator.kernels``): returns (log_w, temper, best ll)."""
    from scipy.special import log_ndtr
    z = np.atleast_1d(np.asarray(readings, float)).ravel()
    z = z[np.isfinite(z)]
    im = pf.image
    rail = im.rail_v
    ave, var, gsq = numpy_lookup_gradient_sq(im, pf.particles - np.asarray(carriage, float)[None, :])
    w = np.exp(pf.log_w)
    d = pf.particles - w @ pf.particles
    cov = (d * w[:, None]).T @ d
    h = float(np.sqrt(0.25 * (6.0 * max(np.trace(cov), 0.0) / pf.n) + pf.jitter_m ** 2))
    var = var + gsq * h ** 2
    temper = 1.0
    free = z[np.abs(z) < rail - 1e-6]
    if free.size:
        r = np.abs(free.mean() - ave) / np.sqrt(var / free.size)
        r_min = float(np.nanmin(r)) if np.isfinite(r).any() else np.inf
        if np.isfinite(r_min) and r_min > pf.temper_sigma:
            temper = (r_min / pf.temper_sigma) ** 2
            var = var * temper
    sd = np.sqrt(var)
    ll = np.zeros(len(ave))
    if free.size:
        s1, s2, n = free.sum(), (free ** 2).sum(), free.size
        ll += -0.5 * (s2 - 2 * ave * s1 + n * ave ** 2) / sd ** 2 - n * np.log(sd) - 0.5 * n * np.log(2 * np.pi)
    n_hi, n_lo = int((z >= rail - 1e-6).sum()), int((z <= -rail + 1e-6).sum())
    if n_hi:
        ll += n_hi * log_ndtr((ave - rail) / sd)
    if n_lo:
        ll += n_lo * log_ndtr((-rail - ave) / sd)
    ll = np.where(np.isnan(ll), -np.inf, ll)

    def lse(a):
        top = np.max(a)
        return float(top) if not np.isfinite(top) else float(top + np.log(np.sum(np.exp(a - top))))

    def ess(b):
        lw = pf.log_w + b * np.where(np.isfinite(ll), ll, -np.inf)
        t = lse(lw)
        return float(1.0 / np.sum(np.exp(2.0 * (lw - t)))) if np.isfinite(t) else 0.0

    beta, target = 1.0, pf.ess_min_frac * pf.n
    if target > 1.0 and np.isfinite(ll).any() and ess(1.0) < target:
        lo, hi = 0.0, 1.0
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ess(mid) >= target else (lo, mid)
        beta = max(lo, 1e-12)
        temper /= beta
        ll = beta * ll
    lw = pf.log_w + ll
    lw = np.where(np.isnan(lw), -np.inf, lw)
    return lw - lse(lw), temper, float(np.max(np.where(np.isfinite(ll), ll, -np.inf)))


@pytest.mark.parametrize("case", ["plain", "three readings", "tempered", "depleting", "rail", "nan", "off the grid",
                                  "model image"])
def test_update_is_its_numpy_form_bit_for_bit(case):
    """The compiled update (relative positions, lookup, kernel width, misfit test, likelihood, weights
    and the depletion guard's first ESS) against the same update in plain numpy, to the last bit; on
    the ramp image (off the grid: its baseline policy) and on a model image, whose off-grid particles
    take the field model."""
    if case == "model image":
        from electrolocation.models.scene import load_scene
        from electrolocation.twin.images import model_image
        im = model_image(load_scene("large-steel-fresh"))
    else:
        im = _ramp_image()
    pf = ParticleFilter(im, BOX, np.random.default_rng(21), n_particles=1500)
    pf.log_w = np.log(np.random.default_rng(22).dirichlet(np.ones(pf.n)))     # uneven weights
    readings = {"plain": [1.7], "three readings": [1.7, 2.1, 0.9], "tempered": [9.9], "depleting": [1.234] * 400,
                "rail": [10.0, 3.0], "nan": [np.nan, 2.0], "off the grid": [0.5], "model image": [1.1]}[case]
    carriage = np.array([0.1, -0.02]) if case in ("off the grid", "model image") else np.array([0.004, -0.0])
    if case == "tempered":
        pf.particles[:, 0] = np.linspace(-0.01, 0.0, pf.n)
    if case == "model image":
        assert 0.2 < (~im.inside(pf.particles - carriage)).mean() < 0.9       # the model's points are many
    ref_lw, ref_temper, ref_mx = _numpy_update(pf, readings, carriage)
    info = pf.update(readings, carriage)
    np.testing.assert_array_equal(pf.log_w.view(np.int64), ref_lw.view(np.int64))
    assert (info.temper, np.float64(info.max_loglik).view(np.int64)) == (ref_temper, np.float64(ref_mx).view(np.int64))
    assert (case == "tempered") == (ref_temper > 1) or case == "depleting"
    if case == "depleting":
        assert info.temper > 1                  # the guard acted


def test_update_takes_the_carriage_and_particles_in_the_shapes_people_pass():
    """A carriage as a tuple, a list or a (1, 2) row, and particles as a plain list: the same update
    as the (2,) array with an (M, 2) array."""
    im = _ramp_image()
    results = []
    for carriage, as_list in ((np.array([0.004, -0.002]), False), ((0.004, -0.002), False), ([[0.004, -0.002]], False),
                              (np.array([0.004, -0.002]), True)):
        pf = ParticleFilter(im, BOX, np.random.default_rng(23), n_particles=500)
        if as_list:
            pf.particles = pf.particles.tolist()
        pf.update([1.3], carriage)
        assert pf.log_w.shape == (500,)
        results.append(pf.log_w)
    for lw in results[1:]:
        np.testing.assert_array_equal(lw.view(np.int64), results[0].view(np.int64))


def test_readings_mean_is_numpys_mean_bit_for_bit():
    """The one-reading shortcut (the filter's misfit test, the environment's observation, the
    model backend's Measurement.mean_v) gives np.mean's number, -0.0 included."""
    from electrolocation.estimator.backend import readings_mean
    for r in ([-0.0], [0.0], [5e-324], [-7.3], [np.nan], [np.inf], [1.0, -0.0, 2.5], [-0.0, -0.0]):
        a = np.array(r)
        assert np.float64(readings_mean(a)).view(np.int64) == np.float64(np.mean(a)).view(np.int64), r
