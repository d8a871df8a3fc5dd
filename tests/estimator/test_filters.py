"""The filters as classes over one likelihood module: how they are built (make_filter, and the
constructor calls of before), and the shared pieces of estimator.likelihood against independent
forms (scipy's densities, numpy's weighted covariance, the effective sample size written out)."""

import numpy as np
import pytest
from scipy.stats import norm

from electrolocation.estimator import likelihood
from electrolocation.estimator.clutter import ClutterModel, log_likelihood_t
from electrolocation.estimator.depth import DepthFilter
from electrolocation.estimator.image import ImageError
from electrolocation.estimator.importance import AdaptiveFilter, PaperFilter
from electrolocation.estimator.move import MoveFilter
from electrolocation.estimator.particles import FILTERS, ParticleFilter, make_filter
from electrolocation.models.scene import Box
from tests.estimator.test_depth import bump_image, layered

BOX = Box(-0.03, 0.03, -0.03, 0.03)


@pytest.mark.parametrize("kind, cls", [("fixed", PaperFilter), ("adaptive", AdaptiveFilter), ("move", MoveFilter)])
def test_make_filter_builds_each_kind_over_two_or_three_columns(kind, cls):
    plain = make_filter(layered(), BOX, np.random.default_rng(0), kind=kind, n_particles=300)
    tall = make_filter(layered(), BOX, np.random.default_rng(0), kind=kind, depth_sd_m=1e-3, n_particles=300)
    assert type(plain) is cls and type(tall) is cls and FILTERS[kind] is cls and plain.jitter == kind
    assert plain.state().shape == (300, 2) and tall.state().shape == (300, 3)
    assert tall.height is not None and plain.height is None
    np.testing.assert_array_equal(tall.state()[:, :2], tall.particles)
    # the heights come from the prior N(0, 1 mm) cut to the layers' +/- 3 mm
    assert np.all(np.abs(tall.depth) <= 3e-3 + 1e-15) and 0.5e-3 < np.std(tall.depth) < 1.5e-3


def test_make_filter_refuses_settings_the_filter_does_not_have():
    rng = np.random.default_rng(1)
    with pytest.raises(TypeError):
        make_filter(layered(), BOX, rng, kind="move", smooth=False)          # resample-move has no smoothing
    with pytest.raises(TypeError):
        make_filter(layered(), BOX, rng, kind="fixed", n_moves=5)
    with pytest.raises(ValueError, match="kind"):
        make_filter(layered(), BOX, rng, kind="jitter")
    with pytest.raises(ValueError, match="depth_sd_m"):
        make_filter(layered(), BOX, rng, depth_sd_m=-1e-3)
    with pytest.raises(ImageError, match="depth layers"):
        make_filter(bump_image(), BOX, rng, depth_sd_m=1e-3)
    with pytest.raises(ValueError, match="depth_sd_m"):
        DepthFilter(layered(), BOX, rng, depth_sd_m=0.0)


@pytest.mark.parametrize("jitter", ["fixed", "adaptive", "move"])
def test_the_constructor_calls_of_before_are_make_filter(jitter):
    """ParticleFilter(...) / DepthFilter(...) with today's keywords and make_filter give the same
    cloud from the same seed, update for update, draw for draw (resample-move takes the importance
    filters' settings in the old call and leaves them out)."""
    z, c = [1.2, 1.4], np.array([0.004, -0.003])
    for depth in (0.0, 1e-3):
        old_kw = dict(n_particles=400, jitter=jitter, smooth=True, temper_sigma=3.0, ess_min_frac=0.02)
        new_kw = dict(n_particles=400) if jitter == "move" else dict(n_particles=400, smooth=True, temper_sigma=3.0,
                                                                     ess_min_frac=0.02)
        if depth:
            a = DepthFilter(layered(), BOX, np.random.default_rng(4), depth_sd_m=depth, **old_kw)
        else:
            a = ParticleFilter(layered(), BOX, np.random.default_rng(4), **old_kw)
        b = make_filter(layered(), BOX, np.random.default_rng(4), kind=jitter, depth_sd_m=depth, **new_kw)
        assert type(a) is type(b)
        for f in (a, b):
            f.update(z, c)
            f.resample()
        np.testing.assert_array_equal(a.state(), b.state())
        np.testing.assert_array_equal(a.log_w, b.log_w)
        assert a.rng.random() == b.rng.random()


def test_the_gaussian_likelihood_is_scipys_and_the_clutter_choice_is_made_once():
    rng = np.random.default_rng(2)
    ave, var = rng.normal(0, 2, 50), rng.uniform(0.05, 0.5, 50)
    z = np.array([0.4, -1.3, 2.2])
    expect = norm.logpdf(z[:, None], ave[None, :], np.sqrt(var)[None, :]).sum(axis=0)
    got = likelihood.reading_log_likelihood(z, ave, var, rail_v=10.0)
    np.testing.assert_allclose(got, expect, rtol=1e-12)
    # a reading at the rail is P(reading beyond it)
    at_rail = likelihood.reading_log_likelihood(np.array([10.0]), ave, var, rail_v=10.0)
    np.testing.assert_allclose(at_rail, norm.logsf(10.0, ave, np.sqrt(var)), rtol=1e-10)
    # the clutter's likelihood with clutter (unknown: a Student-t), the Gaussian with ignored clutter
    t = likelihood.reading_log_likelihood(z, ave, var, rail_v=10.0, clutter=ClutterModel(mode="unknown"))
    np.testing.assert_array_equal(t, log_likelihood_t(z, ave, var, rail_v=10.0))
    ignored = likelihood.reading_log_likelihood(z, ave, var, rail_v=10.0, clutter=ClutterModel(mode="ignore"))
    np.testing.assert_array_equal(ignored, got)
    # NaN predictions weigh as -inf
    ave[3] = np.nan
    assert likelihood.reading_log_likelihood(z, ave, var, rail_v=10.0)[3] == -np.inf


def test_least_misfit_is_the_smallest_standardised_distance_on_both_paths():
    ave = np.array([0.0, 1.0, np.nan, 2.6])
    var = np.array([4.0, 4.0, 4.0, 4.0])
    free = np.array([1.5, 2.5])                  # mean 2, n = 2: r = |2 - ave| / sqrt(2)
    assert likelihood.least_misfit(free, ave, var) == pytest.approx(0.6 / np.sqrt(2.0), rel=1e-15)
    # the compiled pass (1-D) and numpy's form (any other shape) give the same number
    one_d = likelihood.least_misfit(free, ave, var)
    two_d = likelihood.least_misfit(free, ave[None, :], var[None, :])
    assert np.float64(one_d).view(np.int64) == np.float64(two_d).view(np.int64)
    assert likelihood.least_misfit(free, np.full(3, np.nan), np.ones(3)) == np.inf
    assert likelihood.least_misfit(free, np.full((1, 3), np.nan), np.ones((1, 3))) == np.inf


def test_weighted_cov_is_numpys_on_both_paths():
    rng = np.random.default_rng(3)
    p = rng.normal(0, 0.01, (500, 3))
    w = rng.uniform(0, 1, 500)
    w /= w.sum()
    expect = np.cov(p.T, aweights=w, bias=True)
    np.testing.assert_allclose(likelihood.weighted_cov(p, w), expect, rtol=1e-12, atol=1e-20)
    xy = np.ascontiguousarray(p[:, :2])
    fast = likelihood.weighted_cov(xy, w)                      # the compiled factors
    # a strided view takes numpy's form (about the same mean: numpy's w @ p sums a strided view in
    # another order, to the last bit)
    slow = likelihood.weighted_cov(p[:, :2], w, w @ xy)
    np.testing.assert_array_equal(fast.view(np.int64), slow.view(np.int64))
    np.testing.assert_allclose(fast, expect[:2, :2], rtol=1e-12, atol=1e-20)


def test_largest_beta_keeps_the_target_and_no_more():
    rng = np.random.default_rng(4)
    m = 1000
    log_w = np.full(m, -np.log(m))
    ll = rng.normal(0, 40, m)                    # a sharp likelihood: few particles keep weight

    def ess(b):                                  # (sum w)^2 / sum w^2, written out
        w = np.exp(log_w + b * ll - np.max(log_w + b * ll))
        return w.sum() ** 2 / (w ** 2).sum()

    target = 0.3 * m
    assert ess(1.0) < target
    beta = likelihood.largest_beta(log_w, ll, target)
    assert ess(beta) >= target and ess(beta + 2.0 ** -29) < target
    assert likelihood.largest_beta(log_w, ll * 1e-6, target) == 1.0           # the whole likelihood keeps enough
    assert likelihood.largest_beta(log_w, ll, 1.0) == 1.0                      # no target
    assert likelihood.largest_beta(log_w, np.full(m, -np.inf), target) == 1.0  # nothing finite to scale
