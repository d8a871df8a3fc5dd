"""The Cramer-Rao bound: closed form on a linear-Gaussian image, the censoring factor against a
quadrature, the bound against the Monte-Carlo error of a near-efficient filter, and the loop's
crb_mm against the closed form."""

import numpy as np
import pytest
from scipy import integrate
from scipy.stats import norm

from electrolocation.estimator import crb
from electrolocation.estimator.backend import BackendBookkeeping, Measurement, check_limits
from electrolocation.estimator.controllers import RandomWalk
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.loop import localise
from electrolocation.estimator.particles import ParticleFilter
from electrolocation.models.scene import Box
from tests.helpers import synthetic_image

SLOPE_V_PER_M = 100.0      # 0.1 V/mm along x, nothing along y
SD_V = 0.4
PRIOR = Box(-0.06, 0.06, -0.06, 0.06)


def linear_image(slope=SLOPE_V_PER_M, sd=SD_V, rail=1e3):
    """ave = slope * x_s everywhere the particles can be (+/-200 mm), var = sd^2, rails far away."""
    return synthetic_image(lambda gx, gy: slope * gx, np.linspace(-0.2, 0.2, 101), sd_v=sd, rail_v=rail)


def closed_form_j(n_readings):
    """Information of the linear-Gaussian case: the prior box's Gaussian equivalent plus n b^2/sd^2 in x."""
    w = PRIOR.x_max_m - PRIOR.x_min_m
    return np.diag([12 / w ** 2 + n_readings * SLOPE_V_PER_M ** 2 / SD_V ** 2, 12 / w ** 2])


def test_bound_matches_the_linear_gaussian_closed_form():
    im = linear_image()
    rng = np.random.default_rng(0)
    steps = [crb.Step(im, rng.uniform(-0.05, 0.05, 2), n) for n in (1, 3, 2, 5)]
    truth = np.array([0.004, -0.011])
    j = crb.prior_information(PRIOR) + crb.information(steps, truth)
    np.testing.assert_allclose(j, closed_form_j(11), rtol=1e-9, atol=1e-6)
    expected = np.sqrt(np.trace(np.linalg.inv(closed_form_j(11))))
    assert crb.bound_at(steps, PRIOR, truth) == pytest.approx(expected, rel=1e-9)
    # a constant slope: the same information wherever the belief is
    cloud = rng.uniform(-0.03, 0.03, (500, 2))
    assert crb.bound_over_belief(steps, PRIOR, cloud) == pytest.approx(expected, rel=1e-9)


def _censored_fisher_by_quadrature(mu, sd, rail):
    """E[(d/dmu log p(y; mu))^2] of a Gaussian censored at +/-rail, by quadrature and a numerical
    derivative of each outcome's log-probability."""
    h = 1e-5 * sd

    def logp_inside(z, m):
        return norm.logpdf(z, m, sd)

    def score_sq_inside(z):
        d = (logp_inside(z, mu + h) - logp_inside(z, mu - h)) / (2 * h)
        return d ** 2 * np.exp(logp_inside(z, mu))

    inside, _ = integrate.quad(score_sq_inside, -rail, rail, limit=200, points=[mu] if -rail < mu < rail else None)
    out = inside
    for logp in (lambda m: norm.logsf(rail, m, sd), lambda m: norm.logcdf(-rail, m, sd)):
        d = (logp(mu + h) - logp(mu - h)) / (2 * h)
        out += d ** 2 * np.exp(logp(mu))
    return out


@pytest.mark.parametrize("mu,sd", [(0.0, 0.4), (9.5, 0.4), (10.0, 0.4), (10.6, 0.5), (-9.8, 1.0), (3.0, 2.4),
                                   (-10.0, 2.4)])
def test_censoring_factor_matches_a_quadrature(mu, sd):
    kappa = float(crb.censoring_factor(mu, sd, 10.0))
    assert kappa == pytest.approx(_censored_fisher_by_quadrature(mu, sd, 10.0) * sd ** 2, rel=1e-4, abs=1e-7)
    assert 0.0 <= kappa <= 1.0


def test_censoring_factor_is_one_far_inside_the_rails_and_keeps_its_shape():
    """Far inside the rails (where it is not computed) kappa is 1: the quadrature says so at 12 sd;
    near them, and for arrays mixing both, each entry is what it is alone."""
    assert _censored_fisher_by_quadrature(10.0 - 12 * 0.4, 0.4, 10.0) * 0.4 ** 2 == pytest.approx(1.0, abs=1e-9)
    mu = np.array([[0.0, 9.5, -9.8], [5.0, 10.0, -3.0]])
    sd = np.array([[0.4, 0.4, 1.0], [0.4, 0.4, 2.4]])
    k = crb.censoring_factor(mu, sd, 10.0)
    assert k.shape == (2, 3) and k[0, 0] == 1.0 and k[1, 0] == 1.0
    for idx in np.ndindex(k.shape):
        assert k[idx] == pytest.approx(_censored_fisher_by_quadrature(mu[idx], sd[idx], 10.0) * sd[idx] ** 2,
                                       rel=1e-4, abs=1e-7)
    assert crb.censoring_factor(0.0, np.array([0.1, 0.2]), 10.0).shape == (2,)


def test_a_saturated_lobe_carries_less_information():
    steep = synthetic_image(lambda gx, gy: np.clip(400.0 * gx, -10, 10), np.linspace(-0.06, 0.06, 61), var_v=0.16,
                            rail_v=10.0)
    tr_lin, _ = crb.information_map(steep, np.array([0.0, 0.0]))
    tr_near, _ = crb.information_map(steep, np.array([0.0245, 0.0]))    # ave = 9.8 V, the slope intact
    tr_sat, _ = crb.information_map(steep, np.array([0.04, 0.0]))       # on the plateau
    assert tr_sat == 0.0
    assert 0.0 < tr_near < tr_lin


class LinearWorld(BackendBookkeeping):
    """A world whose reading is SLOPE * (truth_x - carriage_x) + noise: the linear-Gaussian case."""

    def __init__(self, truth, rng, start=(0.0, 0.0)):
        self._limits = PRIOR
        self.truth, self.rng = np.asarray(truth, float), rng
        self._pos = np.asarray(start, float)
        self._move_s = self._measure_s = 0.0

    def position(self):
        return self._pos.copy()

    def move_to(self, xy_m):
        self._pos = check_limits(self._limits, xy_m)
        self._move_s += 0.1
        return self._pos.copy()

    def measure(self, n):
        r = SLOPE_V_PER_M * (self.truth[0] - self._pos[0]) + SD_V * self.rng.standard_normal(int(n))
        self._measure_s += 0.07 * n
        return Measurement(r, float(r.mean()), float(r.var(ddof=1)) if n > 1 else 0.0, False, 0.07 * n,
                           self._pos.copy())

    @property
    def clock_s(self):
        return self._move_s + self._measure_s

    def close(self):
        pass


def test_bound_m_is_the_inverse_s_trace():
    rng = np.random.default_rng(9)
    for _ in range(20):
        a = rng.normal(size=(2, 2))
        j = a @ a.T + 1e-3 * np.eye(2)
        assert crb.bound_m(j) == pytest.approx(np.sqrt(np.trace(np.linalg.inv(j))), rel=1e-12)
    assert crb.bound_m(np.diag([1.0, 0.0])) == np.inf and crb.bound_m(np.zeros((2, 2))) == np.inf
    assert crb.bound_m(np.array([[1.0, 2.0], [2.0, 1.0]])) == np.inf           # not positive definite


def test_the_loop_reports_the_closed_form_bound():
    im = linear_image()
    rng = np.random.default_rng(3)
    truth = [0.012, -0.02]
    cfg = EstimatorConfig(n_particles=500, max_steps=6, n_readings=3, stop_spread_mm=1e-06)
    res = localise(LinearWorld(truth, rng), im, PRIOR, RandomWalk(), rng, config=cfg, truth_xy_m=truth)
    assert res.steps == 6
    expected = np.sqrt(np.trace(np.linalg.inv(closed_form_j(18)))) * 1e3
    assert res.to_json()["crb_mm"] == pytest.approx(expected, rel=1e-6)
    assert res.to_json()["crb_belief_mm"] == pytest.approx(expected, rel=1e-6)


def _mc_mse_x(jitter, trials=100, m=1000, steps=6, n=3, seed=0):
    im = linear_image()
    truth = np.array([0.0031, 0.0])
    errs = []
    for t in range(trials):
        rng = np.random.default_rng([seed, t])
        cfg = EstimatorConfig(n_particles=m, max_steps=steps, n_readings=n, stop_spread_mm=1e-06, paper_filter=True,
                         jitter=jitter)
        res = localise(LinearWorld(truth, rng), im, PRIOR, RandomWalk(), rng, config=cfg, truth_xy_m=truth)
        errs.append(res.estimate_m[0] - truth[0])
    return float(np.mean(np.square(errs)))


def test_monte_carlo_error_of_a_near_efficient_filter_meets_the_bound():
    """Linear-Gaussian readings, the plain update and the adaptive kernel through the whole loop
    (resampling every step): the filter is close to efficient, so its mean squared x error over
    many runs is the bound's x variance."""
    bound_x = np.linalg.inv(closed_form_j(18))[0, 0]
    mse = _mc_mse_x("adaptive")
    # 100 runs: the MSE is known to about +/-14 % (1 sd); the bound is a lower bound
    assert 0.7 * bound_x <= mse <= 1.45 * bound_x, (mse / bound_x)


def test_a_single_update_is_efficient_too():
    """Sixteen readings in one update of the plain filter (no resampling): MSE = bound."""
    im = linear_image()
    truth = np.array([-0.0047, 0.01])
    errs = []
    for t in range(200):
        rng = np.random.default_rng([7, t])
        pf = ParticleFilter(im, PRIOR, rng, n_particles=4000, smooth=False, temper_sigma=None, ess_min_frac=0.0)
        c = np.array([0.02, 0.0])
        z = SLOPE_V_PER_M * (truth[0] - c[0]) + SD_V * rng.standard_normal(16)
        pf.update(z, c)
        errs.append(pf.mean()[0] - truth[0])
    bound_x = np.linalg.inv(closed_form_j(16))[0, 0]
    assert np.mean(np.square(errs)) == pytest.approx(bound_x, rel=0.25)


def test_the_information_of_many_readings_is_the_sum_over_them_one_by_one(monkeypatch):
    # information() looks consecutive steps at one image up in one call; the sum must still be the
    # sum of each step's information (n_i times one reading's), taken in order: bit for bit against
    # the steps one call each, and to rounding against the (N, 2, 2) Fisher tensors of fisher_reading
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_gain_images
    scene = load_scene("large-delrin-fresh")
    images = model_gain_images(scene, (scene.amplifier.gain, 0.1 * scene.amplifier.gain)).images
    rng = np.random.default_rng(5)
    pts = rng.uniform(-0.1, 0.1, (300, 2))                       # many off the image grid (the model there)
    w = rng.uniform(0.0, 1.0, 300)
    which = [0, 0, 0, 1, 1, 0, 0, 1, 0, 0, 0, 0]
    steps = [crb.Step(images[k], rng.uniform(-0.05, 0.05, 2), 1 + i % 2) for i, k in enumerate(which)]
    steps.insert(4, crb.Step(images[0], np.zeros(2), 0))            # a step whose readings were all NaN
    one_by_one = np.zeros((2, 2))
    tensors = np.zeros((2, 2))
    for st in steps:
        one_by_one = one_by_one + crb.information([st], pts, w)
        if st.n_readings:
            f = crb.fisher_reading(st.image, pts - st.carriage_xy_m)
            tensors = tensors + st.n_readings * np.einsum("n,nij->ij", w / w.sum(), f)
    np.testing.assert_allclose(one_by_one, tensors, rtol=1e-12, atol=0)
    for batch in (100_000, 700):                                    # runs of up to 12 steps, and of 2
        monkeypatch.setattr(crb, "_BATCH_POINTS", batch)
        np.testing.assert_array_equal(crb.information(steps, pts, w), one_by_one)


def test_the_information_at_one_point_is_the_batched_sum_bit_for_bit():
    """The bound at the truth's scalar path (one point, no weights) gives the batched path's numbers,
    with steps at two gains, saturated lobes (kappa < 1), readings skipped (0) and repeated (3),
    points on and off the model image's grid."""
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_gain_images
    scene = load_scene("large-steel-fresh")
    high, low = model_gain_images(scene, (scene.amplifier.gain, 0.1 * scene.amplifier.gain)).images
    rng = np.random.default_rng(11)
    steps = [crb.Step(im, rng.uniform(-0.05, 0.05, 2), n)
             for im, n in zip([high, high, low, high, low, low, high], [1, 3, 1, 0, 2, 1, 1])]
    kappas = []
    for _ in range(30):
        truth = rng.uniform(-0.07, 0.07, 2)
        for st in steps:
            ave, var, _ = st.image.lookup_gradient((truth - st.carriage_xy_m)[None])
            kappas.append(float(crb.censoring_factor(ave, np.sqrt(var), st.image.rail_v)[0]))
        at = crb.information(steps, truth)
        over = crb._information_over(steps, truth[None], None)
        np.testing.assert_array_equal(at, over)
        numpy_form = np.zeros((2, 2))                 # and the numpy form of the sums (crb._run_sums)
        for st in steps:
            if st.n_readings:
                sxx, sxy, syy = crb._run_sums(st.image, truth[:1], truth[1:], st.carriage_xy_m[None], np.ones(1))[0]
                numpy_form += st.n_readings * np.array([[sxx, sxy], [sxy, syy]])
        np.testing.assert_array_equal(at, numpy_form)
        assert at[0, 1] == at[1, 0] and at[0, 0] > 0
    assert min(kappas) < 0.9 and max(kappas) == 1.0         # readings near a rail and clean ones were both met


def test_the_compiled_sums_over_the_belief_are_the_numpy_sums_to_rounding():
    """kernels.fisher_sums with the slow points through the lookup (crb._run_sums_compiled) against
    the numpy form (crb._run_sums): every point looked up, the censoring factor for all. Points on
    the grid far from the rails, near a rail (the large steel sphere saturates at the scene's gain)
    and off the grid (the model there), with weights of many magnitudes and a zero; a NaN point makes
    both NaN."""
    from electrolocation.estimator import kernels
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_gain_images
    scene = load_scene("large-steel-fresh")
    rng = np.random.default_rng(21)
    pts = np.vstack([rng.uniform(-0.1, 0.1, (1500, 2)), rng.normal(0.0, 0.01, (500, 2))])
    w = rng.lognormal(0.0, 3.0, len(pts))
    w[7] = 0.0
    w = w / w.sum()
    px, py = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
    carriage = rng.uniform(-0.05, 0.05, (6, 2))
    near = 0
    for image in model_gain_images(scene, (scene.amplifier.gain, 0.1 * scene.amplifier.gain)).images:
        want = crb._run_sums(image, px, py, carriage, w)
        got = crb._run_sums_compiled(image, px, py, carriage, w)
        assert np.all(np.isfinite(want)) and np.all(want[:, [0, 2]] > 0)
        # the diagonal to 1e-13 of itself, the cross term of the diagonal's scale (it can cancel)
        np.testing.assert_allclose(got[:, [0, 2]], want[:, [0, 2]], rtol=1e-13, atol=0)
        assert np.all(np.abs(got[:, 1] - want[:, 1]) <= 1e-13 * np.sqrt(want[:, 0] * want[:, 2]))
        with_nan = np.r_[px, np.nan], np.r_[py, 0.0], np.r_[w, 0.1]
        assert np.isnan(crb._run_sums(image, *with_nan[:2], carriage, with_nan[2])).all()
        assert np.isnan(crb._run_sums_compiled(image, *with_nan[:2], carriage, with_nan[2])).all()
        slow = np.empty((len(carriage), len(px)), np.bool_)
        kernels.fisher_sums(px, py, carriage, *image._regular, image._edges, image._stacked, image.var_floor_v2, w,
                            float(image.rail_v), 12.0, np.zeros((len(carriage), 3)), slow)
        rel = pts[None] - carriage[:, None]
        assert slow[~image.inside(rel)].all() and (~slow).sum() > 1000       # off the grid; the compiled sums
        near += int(slow[image.inside(rel)].sum())
    assert near > 0                                                          # and points near a rail
