"""Resample-move (``jitter="move"``): the cloud and its evidence against the posterior of the same
readings by an independent quadrature on a grid (in x and y, and with the height), against the
closed form of a linear-Gaussian case, the restart of a cloud that has lost the target, and the
second opinion, on the filter and through the loop."""

import numpy as np
import pytest

from electrolocation.estimator.depth import DepthFilter, layers_of
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.loop import sense_update
from electrolocation.estimator.particles import ParticleFilter
from electrolocation.models.scene import Box

from tests.estimator.test_crb import PRIOR, SD_V, SLOPE_V_PER_M, linear_image
from tests.estimator.test_depth import bump_at, layered
from electrolocation.estimator.particles import log_likelihood
from tests.helpers import synthetic_image

BUMP_V, BUMP_W_M, NOISE_V = 4.0, 8e-3, 0.1
BOX = Box(-0.03, 0.03, -0.03, 0.03)


def bump_image():
    """ave = a dipole-like pair of Gaussian lobes (a steep, two-signed image like a sphere's), var = sd^2."""
    def ave(gx, gy):
        return BUMP_V * (np.exp(-((gx - 0.01) ** 2 + gy ** 2) / BUMP_W_M ** 2)
                         - np.exp(-((gx + 0.01) ** 2 + gy ** 2) / BUMP_W_M ** 2))
    return synthetic_image(ave, np.linspace(-0.08, 0.08, 321), sd_v=NOISE_V, rail_v=100.0)   # 0.5 mm cells


SIX_CARRIAGES = [np.array(c) for c in ([-0.01, 0.0], [0.0, 0.008], [0.012, -0.004], [0.002, -0.01],
                                        [-0.004, 0.0], [0.006, 0.002])]


def grid_loglik(image, readings):
    """The 0.1 mm grid over BOX (its nodes, (N, 2)) and the log-likelihood of ``readings``
    [(carriage, z)] at each node, with the image's own bilinear lookup."""
    ax = np.arange(BOX.x_min_m, BOX.x_max_m + 1e-9, 1e-4)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    ll = np.zeros(len(pts))
    for c, z in readings:
        ave, var = image.lookup(pts - c)
        ll += log_likelihood(np.array([z]), ave, var, rail_v=image.rail_v)
    return pts, ll


def grid_posterior(image, readings):
    """Mean (2,) and covariance (2, 2) of the posterior of ``readings`` under a uniform prior on
    BOX, summed on the grid of :func:`grid_loglik`."""
    pts, lp = grid_loglik(image, readings)
    w = np.exp(lp - lp.max())
    w /= w.sum()
    mu = w @ pts
    d = pts - mu
    return mu, (d * w[:, None]).T @ d


def _readings(image, truth, carriages, rng):
    out = []
    for c in carriages:
        ave, _ = image.lookup((truth - c)[None, :])
        out.append((c, float(ave[0] + NOISE_V * rng.standard_normal())))
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_the_moved_cloud_is_the_posterior_of_the_readings(seed):
    """Six readings of a steep two-lobed image: the moved cloud's mean and spread are the grid
    posterior's. The sequential filter's own cloud (kernel smoothing, the adaptive kernel) is
    several times wider on the same readings: the information the moves give back."""
    image = bump_image()
    rng = np.random.default_rng([seed, 99])
    truth = np.array([0.004, -0.003])
    readings = _readings(image, truth, SIX_CARRIAGES, rng)
    mu, cov = grid_posterior(image, readings)
    spread = {}
    for jitter in ("move", "adaptive"):
        pf = ParticleFilter(image, BOX, np.random.default_rng([seed, 5]), n_particles=4000, jitter=jitter)
        for c, z in readings:
            sense_update(_Fixed(z), pf, c, EstimatorConfig(n_particles=4000, jitter=jitter))
        w, m, p = pf.moments()
        spread[jitter] = np.sqrt(np.trace(p))
        if jitter == "move":
            sd = np.sqrt(np.diag(cov))
            assert np.all(np.abs(m - mu) < 0.2 * sd + 4 * sd / np.sqrt(4000 / 10)), (m - mu, sd)
            np.testing.assert_allclose(np.sqrt(np.diag(p)), sd, rtol=0.2)
            assert pf.move_acceptance > 0.05
    assert spread["adaptive"] > 1.5 * spread["move"], spread


class _Fixed:
    """A backend that returns one given reading (sense_update's measure)."""

    def __init__(self, z):
        self.z = z

    def measure(self, n):
        from electrolocation.estimator.backend import Measurement
        return Measurement(readings_v=np.full(n, self.z), mean_v=self.z, var_v=0.0, saturated=False,
                           duration_s=0.0)


def test_linear_gaussian_posterior_in_closed_form():
    """ave = b x_s: after readings z_i at carriages c_i the posterior in x is Gaussian with mean
    mean(z_i / b + c_x,i) and variance sd^2 / (n b^2); y keeps the prior box."""
    image = linear_image()
    rng = np.random.default_rng(4)
    truth = np.array([0.0031, 0.0])
    pf = ParticleFilter(image, PRIOR, np.random.default_rng(5), n_particles=5000, jitter="move")
    xs = []
    for k in range(6):
        c = rng.uniform(-0.04, 0.04, 2)
        z = SLOPE_V_PER_M * (truth[0] - c[0]) + SD_V * rng.standard_normal(3)
        xs += list(z / SLOPE_V_PER_M + c[0])
        pf.update(z, c)
        pf.resample()
    post_sd = SD_V / SLOPE_V_PER_M / np.sqrt(len(xs))
    m, p = pf.mean(), pf.cov()
    assert abs(m[0] - np.mean(xs)) < 0.15 * post_sd
    assert np.sqrt(p[0, 0]) == pytest.approx(post_sd, rel=0.1)
    assert np.sqrt(p[1, 1]) == pytest.approx(0.12 / np.sqrt(12), rel=0.1)     # the box's own spread


def test_a_cloud_that_lost_the_target_starts_again_from_the_prior():
    """A cloud 40 mm off (a reading 10 sd from every particle): the filter starts from the prior
    with every reading so far and finds the target; without the restart the moves cannot reach it."""
    image = linear_image()
    truth = np.array([0.0, 0.0])
    rng = np.random.default_rng(8)
    pf = ParticleFilter(image, PRIOR, np.random.default_rng(9), n_particles=3000, jitter="move")
    c0 = np.array([-0.02, 0.0])
    z0 = SLOPE_V_PER_M * (truth[0] - c0[0]) + SD_V * rng.standard_normal(16)     # posterior sd 1 mm
    pf.update(z0, c0)
    pf.resample()
    assert abs(pf.mean()[0] - np.mean(z0 / SLOPE_V_PER_M + c0[0])) < 2e-4 and pf.n_restarts == 0
    pf.particles[:, 0] = 0.04 + 1e-4 * rng.standard_normal(pf.n)          # lost: all of it 40 mm off
    c1 = np.array([0.01, 0.0])
    z1 = SLOPE_V_PER_M * (truth[0] - c1[0]) + SD_V * rng.standard_normal(16)
    pf.update(z1, c1)
    pf.resample()
    assert pf.n_restarts == 1
    xs = np.concatenate([z0 / SLOPE_V_PER_M + c0[0], z1 / SLOPE_V_PER_M + c1[0]])
    assert abs(pf.mean()[0] - xs.mean()) < 2e-4


def test_the_evidence_is_the_integral_of_the_likelihood_over_the_prior():
    """log_evidence, the product of the stages' mean weights, estimates log p(readings): the
    likelihood of the six readings integrated over the uniform prior box on the 0.1 mm grid."""
    image = bump_image()
    rng = np.random.default_rng(21)
    readings = _readings(image, np.array([0.004, -0.003]), SIX_CARRIAGES, rng)
    _, ll = grid_loglik(image, readings)
    # the prior is uniform in the box, as the grid's nodes are: p(readings) is the likelihood's mean over them
    log_z = float(np.log(np.mean(np.exp(ll - ll.max()))) + ll.max())
    for seed in (1, 2):
        pf = ParticleFilter(image, BOX, np.random.default_rng(seed), n_particles=4000, jitter="move")
        for c, z in readings:
            pf.update(np.array([z]), c)
            pf.resample()
        assert pf.log_evidence == pytest.approx(log_z, abs=0.35), (pf.log_evidence, log_z)


def test_the_moved_cloud_with_the_height_is_the_posterior_in_three_dimensions():
    """A bump that grows 30 % per mm of height, seven readings (0.3 V noise) around a target 0.6 mm high: the
    moved cloud's x, y and height (means and spreads) are those of the posterior summed on a
    grid (a coarse pass to find it, then cells of 0.3 posterior sd; the height's Gaussian prior)."""
    from dataclasses import replace
    from electrolocation.estimator.depth import DepthLayers
    noise = 0.3                                       # V: a posterior of a few tenths of a mm in height
    base = layered(1e-3)
    lay = layers_of(base)
    noisy = tuple(replace(im, var_v=np.full(im.var_v.shape, noise ** 2)) for im in lay.images)
    image = replace(noisy[list(lay.dz_m).index(0.0)], depth_layers=DepthLayers(lay.dz_m, noisy))
    truth, dz_true = np.array([0.005, -0.002]), 0.6e-3
    rng = np.random.default_rng(31)
    carriages = [truth + 0.015 * np.array([np.cos(a), np.sin(a)]) for a in np.linspace(0, 2 * np.pi, 7, endpoint=False)]
    readings = [(c, float(bump_at(truth - c, dz_true) + noise * rng.standard_normal())) for c in carriages]

    def moments(centre, half):
        """Posterior mean and sd on a 41^3 grid of centre +/- half (x, y, dz), under the image the
        filter weighs with (its layers' blend) and the height's Gaussian prior."""
        axes = [np.linspace(m - h, m + h, 41) for m, h in zip(centre, half)]
        x, y, dz = np.meshgrid(*axes, indexing="ij")
        lp = -0.5 * (dz / 1e-3) ** 2
        lay = layers_of(image)
        for c, z in readings:
            rel = np.stack([x.ravel() - c[0], y.ravel() - c[1]], axis=-1)
            ave, var = lay.evaluate(rel, dz.ravel())
            lp = lp - (0.5 * (z - ave) ** 2 / var).reshape(x.shape)
        w = np.exp(lp - lp.max())
        w /= w.sum()
        mean = np.array([np.sum(w * v) for v in (x, y, dz)])
        return mean, np.sqrt(np.array([np.sum(w * (v - m) ** 2) for v, m in zip((x, y, dz), mean)]))

    want_mean, want_sd = moments((truth[0], truth[1], 0.0), (5e-3, 5e-3, 3e-3))     # coarse: where it is
    want_mean, want_sd = moments(want_mean, 6 * want_sd)                             # fine: 0.3 sd cells
    pf = DepthFilter(image, BOX, np.random.default_rng(32), depth_sd_m=1e-3, n_particles=4000, jitter="move")
    for c, z in readings:
        pf.update(np.array([z]), c)
        pf.resample()
    s = pf.state()
    got_mean, got_sd = s.mean(axis=0), s.std(axis=0)
    assert np.all(np.abs(got_mean - want_mean) < 0.25 * want_sd), (got_mean - want_mean) / want_sd
    np.testing.assert_allclose(got_sd, want_sd, rtol=0.2)
    assert want_sd[2] < 0.3e-3                                            # the readings do say the height


def test_the_loop_asks_for_a_second_opinion_near_a_stop():
    """sense_update on a cloud in the mirror mode, with the spread under the stop threshold: the
    second cloud replaces it and the step's estimate is the target's mode."""
    pf, x_hat = _mode_filter(True)
    c = np.array([0.0003, 0.03])
    sensed = sense_update(_Fixed(1000.0 * abs(0.005 - c[0])), pf, c,
                          EstimatorConfig(n_particles=pf.n, jitter="move", stop_spread_mm=50))
    assert pf.n_second_opinions == 1
    assert abs(sensed.estimate_m[0] - 0.005) < 5e-4 and np.sqrt(sensed.cov_m2[0, 0]) < 1e-3     # y: the box
    kept, _ = _mode_filter(True)
    sense_update(_Fixed(1000.0 * abs(0.005 - c[0])), kept, c,
                 EstimatorConfig(n_particles=kept.n, jitter="move", stop_spread_mm=0.01))     # far from a stop
    assert kept.n_second_opinions == 0 and kept.mean()[0] < 0


def test_the_heights_prior_and_their_tie_to_their_particles():
    """A depth filter with the moves: the state is (x, y, dz); the heights are drawn from the
    truncated Gaussian the moves take as the prior (none at the layers' ends); proposals outside
    the layers or the box are refused; with no reading yet resampling moves nothing, and the
    heights stay tied to their particles."""
    pf = DepthFilter(layered(2e-3), BOX, np.random.default_rng(10), depth_sd_m=2e-3, n_particles=3000,
                     jitter="move")
    s = pf.state()
    assert s.shape == (3000, 3) and np.array_equal(s[:, 2], pf.depth)
    lo, hi = layers_of(pf.image).range_m
    assert np.all((pf.depth > lo) & (pf.depth < hi))                     # truncated, not clipped
    out = np.array([[0.0, 0.0, hi + 1e-4], [0.0, 0.0, 0.0], [0.05, 0.0, 0.0]])
    lp = pf.log_prior(out)
    assert lp[0] == -np.inf and lp[2] == -np.inf and lp[1] == 0.0
    pf.depth = 0.05 * pf.particles[:, 0]
    w = np.exp(-((pf.particles[:, 0] - 0.01) / 0.01) ** 2)
    pf.resample(w / w.sum())                 # no readings yet: resampling alone, no moves
    assert np.array_equal(pf.depth, 0.05 * pf.particles[:, 0])
    # readings that say nothing (the carriage far off the image): the moves keep the prior, a
    # Gaussian of sd 1 mm cut at +/-3 sd (sd 0.986 mm), not the layers' uniform range (1.73 mm)
    flat = DepthFilter(layered(1e-3), BOX, np.random.default_rng(11), depth_sd_m=1e-3, n_particles=3000,
                       jitter="move")
    for _ in range(8):
        flat.update(np.zeros(1), np.array([0.2, 0.2]))
        flat.resample()
    assert flat.move_acceptance > 0.2
    assert np.std(flat.depth) == pytest.approx(0.986e-3, rel=0.08)


def v_image(slope=1000.0):
    """ave = slope * |x_s| (1 V/mm), var = sd^2: two mirror modes for a carriage in line with the target."""
    return synthetic_image(lambda gx, gy: slope * np.abs(gx), np.linspace(-0.2, 0.2, 101), sd_v=SD_V, rail_v=1e3)


def _mode_filter(keep_mirror: bool):
    """A move filter from the prior: four readings in line with a target at x = 5 mm give it two
    mirror modes (+/-5 mm); with ``keep_mirror`` the target's mode is then emptied (resampling
    with no weight on it: what resampling's chance can do to a mode), else the mirror is. Then
    six updates of two readings each, the carriage 0.3 mm off the mirror's axis."""
    rng = np.random.default_rng(12)
    pf = ParticleFilter(v_image(), PRIOR, np.random.default_rng(13), n_particles=2000, jitter="move")
    truth = 0.005
    pf.update(1000.0 * truth + SD_V * rng.standard_normal(4), np.zeros(2))
    side = pf.particles[:, 0] < 0 if keep_mirror else pf.particles[:, 0] > 0
    assert 0.3 < side.mean() < 0.7                                         # both modes, before
    pf.resample(side * pf.weights / np.sum(side * pf.weights))
    xs = []
    for k in range(6):
        c = np.array([0.0003, 0.01 * (k - 3)])
        z = 1000.0 * abs(truth - c[0]) + SD_V * rng.standard_normal(2)
        xs += list(c[0] + z / 1000.0)                 # the target's branch, x > c
        pf.update(z, c)
        pf.resample()
    return pf, float(np.mean(xs))


def test_a_second_cloud_from_the_prior_replaces_one_in_a_wrong_mode():
    """A cloud in the mirror mode explains every reading within 5 sd (each pair's mean about 2 sd
    off: no restart), but all twelve together about e^13 times worse than a cloud at the target:
    the second opinion from the prior finds the target's mode and replaces it. A cloud in the
    right mode keeps its own particles."""
    pf, x_hat = _mode_filter(True)
    assert pf.n_restarts == 0 and abs(pf.mean()[0] + 0.005) < 1e-3          # still in the mirror
    assert pf.second_opinion()
    pf.resample()
    assert pf.n_second_opinions == 1 and abs(pf.mean()[0] - x_hat) < 2e-4
    right, x_hat = _mode_filter(False)
    assert abs(right.mean()[0] - x_hat) < 2e-4
    before = right.particles.copy()
    assert not right.second_opinion()
    assert np.array_equal(right.particles, before) and right.n_second_opinions == 0
