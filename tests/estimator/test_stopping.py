"""Stop rules (a bimodal cloud under the spread threshold does not stop under ``unimodal``) and the
adaptive resampling kernel (mean and covariance kept, no 1.4 mm floor)."""

import numpy as np
import pytest

from electrolocation.estimator.particles import ParticleFilter
from electrolocation.estimator.stopping import is_unimodal, should_stop, split_along_principal_axis
from electrolocation.models.scene import Box
from electrolocation.twin.images import model_image
from electrolocation.models.scene import load_scene

M = 2500


def _spread(p, w):
    w = w / w.sum()
    d = p - w @ p
    return float(np.sqrt(np.sum(w[:, None] * d ** 2)))


def test_a_bimodal_cloud_under_the_threshold_does_not_stop():
    """Two tight modes 12 mm apart (the target and its mirror about the carriage, say), 60/40:
    sqrt(trace P) is about 6 mm, under the paper's 10 mm, so the paper's rule stops between
    them; the unimodal rule does not."""
    rng = np.random.default_rng(0)
    carriage = np.array([0.010, -0.005])
    target = carriage + [0.006, 0.0]
    mirror = 2 * carriage - target
    n1 = int(0.6 * M)
    p = np.vstack([target + 0.0008 * rng.standard_normal((n1, 2)),
                   mirror + 0.0008 * rng.standard_normal((M - n1, 2))])
    w = np.ones(M)
    spread = _spread(p, w)
    assert 0.004 < spread < 0.010
    assert should_stop("trace", spread, 0.010, p, w)
    assert not should_stop("unimodal", spread, 0.010, p, w)
    # the same modes held by the weights instead of the counts
    q = np.vstack([target + 0.0008 * rng.standard_normal((M // 2, 2)),
                   mirror + 0.0008 * rng.standard_normal((M // 2, 2))])
    wq = np.r_[np.full(M // 2, 0.6), np.full(M // 2, 0.4)]
    assert not is_unimodal(q, wq)


@pytest.mark.parametrize("shape", ["gauss", "uniform", "elongated"])
def test_one_mode_of_the_same_spread_stops(shape):
    rng = np.random.default_rng(1)
    if shape == "gauss":
        p = 0.004 * rng.standard_normal((M, 2))
    elif shape == "uniform":
        p = rng.uniform(-0.007, 0.007, (M, 2))
    else:
        p = rng.standard_normal((M, 2)) * [0.006, 0.001]
    w = rng.uniform(0.5, 1.5, M)
    spread = _spread(p, w)
    assert spread < 0.010
    assert should_stop("unimodal", spread, 0.010, p, w) and should_stop("trace", spread, 0.010, p, w)


def test_the_split_statistic_separates_one_mode_from_two():
    """Gaussian: 2 * 0.798 / 0.603 = 2.65 (2-means of a normal); two modes 6 sd apart: about 6."""
    rng = np.random.default_rng(2)
    x = rng.standard_normal(20000)
    d1, _ = split_along_principal_axis(np.c_[x, 0.1 * rng.standard_normal(20000)], np.ones(20000))
    assert d1 == pytest.approx(2 * np.sqrt(2 / np.pi) / np.sqrt(1 - 2 / np.pi), rel=0.03)
    y = np.r_[rng.standard_normal(10000) - 3, rng.standard_normal(10000) + 3]
    d2, minor = split_along_principal_axis(np.c_[y, 0.1 * rng.standard_normal(20000)], np.ones(20000))
    assert d2 > 5.5 and minor == pytest.approx(0.5, abs=0.02)
    # a small mode below min_weight is not a second mode of its own
    z = np.r_[rng.standard_normal(19800), rng.standard_normal(200) + 10]
    _, minor = split_along_principal_axis(np.c_[z, 0.1 * rng.standard_normal(20000)], np.ones(20000))
    assert minor >= 0.05


def test_unknown_stop_rule_is_refused():
    with pytest.raises(ValueError, match="stop rule"):
        should_stop("median", 0.001, 0.01, np.zeros((3, 2)), np.ones(3))


def _tight_filter(jitter, sd=0.0002, seed=0):
    scene = load_scene("large-delrin-fresh")
    im = model_image(scene, off_grid="baseline")
    rng = np.random.default_rng(seed)
    pf = ParticleFilter(im, Box(-0.06, 0.06, -0.06, 0.06), rng, n_particles=M, jitter=jitter)
    pf.particles = np.array([0.01, 0.02]) + rng.standard_normal((M, 2)) * [sd, 2 * sd]
    return pf


def test_the_adaptive_kernel_keeps_mean_and_covariance_and_has_no_floor():
    pf = _tight_filter("adaptive")
    mu0, cov0 = pf.mean(), pf.cov()
    for _ in range(5):
        pf.resample()
    np.testing.assert_allclose(pf.mean(), mu0, atol=3 * np.sqrt(cov0.diagonal().max() / M) * 3)
    np.testing.assert_allclose(np.diag(pf.cov()), np.diag(cov0), rtol=0.3)
    assert pf.spread_m() < 0.001
    fixed = _tight_filter("fixed")
    fixed.resample()
    # the paper's 1 mm per axis: sqrt(2) mm under sqrt(trace P), whatever the cloud was
    assert fixed.spread_m() == pytest.approx(np.sqrt(2e-6 + np.trace(cov0)), rel=0.05)


def test_the_adaptive_kernel_is_capped_at_the_paper_jitter_for_a_broad_cloud():
    pf = _tight_filter("adaptive", sd=0.02)
    q, lam, _ = pf.kernel(pf.cov())
    assert np.all(q <= 1e-6 + 1e-15) and np.all(q > 0)
    assert pf.bandwidth_m() <= np.sqrt(0.25 * 6 * np.trace(pf.cov()) / M + 1e-6) + 1e-12
