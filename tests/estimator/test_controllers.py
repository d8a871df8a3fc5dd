"""Control options, particle voting (exact against a brute force), fast against exact."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import norm

from electrolocation.estimator.controllers import (MinVariance, RandomWalk, _predictions, costs_exact, make_options)
from electrolocation.twin.images import model_image
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.loop import localise
from electrolocation.estimator.particles import ParticleFilter
from electrolocation.estimator.recorder import HistoryRecorder
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.models.scene import Box, load_scene

WS = Box(-0.06, 0.06, -0.06, 0.06)


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-0.06, 0.06), y=st.floats(-0.06, 0.06), seed=st.integers(0, 2**32 - 1))
def test_options_never_leave_the_workspace(x, y, seed):
    opts = make_options([x, y], WS, np.random.default_rng(seed))
    assert opts.shape == (16, 2)
    assert WS.contains(opts).all()
    np.testing.assert_allclose(opts[0], [x, y])                  # option 0 is "stay"
    assert np.all(np.abs(opts - [x, y]) <= 0.010 + 1e-12)       # inside the 20 mm square


def _brute_costs(pf, options, rail):
    """Per voter and option: np.cov of the cloud reweighted by the simulated observation."""
    out = np.empty((len(options), pf.n))
    for k, c in enumerate(options):
        ave, var = pf.image.lookup(pf.particles - c)
        sd = np.sqrt(var)
        for j in range(pf.n):
            z = ave[j]
            if z >= rail - 1e-6:
                w = norm.sf(rail, ave, sd)
            elif z <= -rail + 1e-6:
                w = norm.cdf(-rail, ave, sd)
            else:
                w = norm.pdf(z, ave, sd)
            out[k, j] = np.trace(np.cov(pf.particles.T, aweights=w, bias=True))
    return out


def _belief(scene_name="small-steel-fresh", n=120, seed=0):
    scene = load_scene(scene_name)
    rng = np.random.default_rng(seed)
    im = model_image(scene, n_readings=10, rng=rng, off_grid="baseline")
    pf = ParticleFilter(im, scene.prior_box, rng, n_particles=n)
    return scene, pf, rng


def test_exact_costs_match_a_brute_force():
    scene, pf, rng = _belief(n=120)
    opts = make_options([0.02, -0.01], scene.workspace, rng)
    ave, var, mom = _predictions(pf, opts)
    np.testing.assert_allclose(costs_exact(ave, var, mom, rail_v=10.0), _brute_costs(pf, opts, 10.0),
                               rtol=1e-8, atol=1e-14)


def test_voting_picks_the_informative_move():
    """Particles on two spots the sensor cannot tell apart from here; one option can."""
    scene, pf, rng = _belief("large-steel-fresh", n=400)
    pf.particles[:200] = [0.03, 0.0]
    pf.particles[200:] = [-0.03, 0.0]
    # on the sensors' bisector (y_s = 0) every reading is 0 by the y mirror symmetry, so staying
    # or moving along x tells nothing; off it the x mirror gives the two spots opposite readings
    opts = np.array([[0.0, 0.0], [0.01, 0.0], [0.0, 0.01]])
    d = MinVariance("exact").choose(pf, opts, rng)
    assert d.index == 2


def _recorded_states(scenes, n_particles, seeds):
    """Belief states and options from real min-variance runs on the model backend."""
    states = []
    for name in scenes:
        scene = load_scene(name)
        for s in seeds:
            rng = np.random.default_rng(s)
            im = model_image(scene, n_readings=10, rng=rng, off_grid="baseline")
            start = scene.start_box.sample(rng, 1)[0]
            b = ModelBackend(scene, rng, start_xy_m=start)
            h = HistoryRecorder()
            localise(b, im, scene.prior_box, MinVariance("fast"), rng, recorder=h,
                     config=EstimatorConfig(n_particles=n_particles, max_steps=12))
            by_step = {bl["step"]: bl for bl in h.beliefs}
            for d in h.decisions:
                states.append((im, by_step[d["step"]]["particles"], d["options"]))
    return states


def _agreement(states):
    same = 0
    for im, particles, options in states:
        pf = ParticleFilter(im, WS, np.random.default_rng(0), n_particles=len(particles))
        pf.particles = particles
        a = MinVariance("exact").choose(pf, options, None).index
        b = MinVariance("fast").choose(pf, options, None).index
        same += a == b
    return same / len(states)


@pytest.mark.slow
def test_fast_agrees_with_exact_on_recorded_states_small():
    states = _recorded_states(["large-delrin-fresh", "small-steel-salt"], 500, [1, 2, 3])
    assert len(states) >= 20
    assert _agreement(states) >= 0.97


@pytest.mark.slow
def test_fast_agrees_with_exact_on_recorded_states_full():
    scenes = ["large-delrin-fresh", "small-steel-fresh", "large-steel-salt", "small-delrin-salt"]
    states = _recorded_states(scenes, 2500, [11, 12, 13, 14, 15, 16])    # runs of 3-4 decisions: ~80 states
    assert len(states) >= 60
    assert _agreement(states) >= 0.97


def test_random_walk_uses_the_generator():
    opts = np.zeros((16, 2))
    a = [RandomWalk().choose(None, opts, np.random.default_rng(5)).index for _ in range(3)]
    assert len(set(a)) == 1
    picks = {RandomWalk().choose(None, opts, np.random.default_rng(s)).index for s in range(200)}
    assert picks == set(range(16))


def test_expected_variance_minimises_the_belief_weighted_brute_force_cost():
    from electrolocation.estimator.controllers import ExpectedVariance
    scene, pf, rng = _belief(n=150, seed=4)   # equal weights, as after the loop's resampling
    opts = make_options([0.01, 0.015], scene.workspace, rng)
    brute = _brute_costs(pf, opts, 10.0).mean(axis=1)
    d = ExpectedVariance("exact").choose(pf, opts, rng)
    assert d.index == int(np.argmin(brute))
    assert brute[d.index] <= brute.min() * (1 + 1e-9)


def test_expected_variance_picks_the_informative_move():
    from electrolocation.estimator.controllers import ExpectedVariance
    scene, pf, rng = _belief("large-steel-fresh", n=400)
    pf.particles[:200] = [0.03, 0.0]
    pf.particles[200:] = [-0.03, 0.0]
    opts = np.array([[0.0, 0.0], [0.01, 0.0], [0.0, 0.01]])
    assert ExpectedVariance("exact").choose(pf, opts, rng).index == 2


# ------------------------------------------------------------------ information gain

from electrolocation.estimator.controllers import InfoGain, mutual_information  # noqa: E402


@pytest.mark.parametrize("method", ["fast", "exact"])
@pytest.mark.parametrize("slope,sd", [(1.0, 0.5), (0.3, 0.5), (2.0, 0.4)])
def test_mutual_information_of_a_linear_gaussian_reading(method, slope, sd):
    """theta ~ N(0, 1), z = slope theta + N(0, sd^2): I = 0.5 log(1 + slope^2 / sd^2) (closed form)."""
    theta = np.random.default_rng(0).standard_normal(20000)
    ave = (slope * theta)[None]
    mi = mutual_information(ave, np.full_like(ave, sd ** 2), np.ones(theta.size), rail_v=10.0, method=method)
    assert mi[0] == pytest.approx(0.5 * np.log1p(slope ** 2 / sd ** 2), rel=0.02)


@pytest.mark.parametrize("method", ["fast", "exact"])
def test_mutual_information_of_two_separated_spots_is_one_bit_and_censoring_counts(method):
    w = np.array([0.5, 0.5])
    two = mutual_information(np.array([[-3.0, 3.0]]), np.full((1, 2), 0.16), w, rail_v=10.0, method=method)
    assert two[0] == pytest.approx(np.log(2), rel=1e-6)
    # one spot tells nothing, wherever it reads (inside, at or beyond a rail)
    for a in (0.0, 9.9, 10.0, -10.4):
        one = mutual_information(np.array([[a, a]]), np.full((1, 2), 0.16), w, rail_v=10.0, method=method)
        assert abs(one[0]) < 2e-3
    # two spots both far beyond the same rail read the same (the rail): nothing to learn
    sat = mutual_information(np.array([[14.0, 20.0]]), np.full((1, 2), 0.16), w, rail_v=10.0, method=method)
    assert abs(sat[0]) < 1e-6


def test_info_gain_picks_the_informative_move():
    scene, pf, rng = _belief("large-steel-fresh", n=400)
    pf.particles[:200] = [0.03, 0.0]
    pf.particles[200:] = [-0.03, 0.0]
    opts = np.array([[0.0, 0.0], [0.01, 0.0], [0.0, 0.01]])
    for method in ("fast", "exact"):
        g = InfoGain(method).gains(pf, opts)
        assert int(np.argmax(g)) == 2
        assert g[2] == pytest.approx(np.log(2), rel=0.05) and g[0] < 0.05


def _recorded_states_of(controller, scenes, n_particles, seeds, gains=False):
    """Belief states and options from real runs of ``controller`` (model backend); with
    ``gains``, runs that switch between the scene's gain and a tenth of it."""
    from electrolocation.twin.images import model_gain_images
    states = []
    for name in scenes:
        scene = load_scene(name)
        for s in seeds:
            rng = np.random.default_rng(s)
            if gains:
                g = scene.amplifier.gain
                im = model_gain_images(scene, (g, g / 10), n_readings=10, rng=rng, off_grid="baseline")
            else:
                im = model_image(scene, n_readings=10, rng=rng, off_grid="baseline")
            b = ModelBackend(scene, rng, start_xy_m=scene.start_box.sample(rng, 1)[0])
            h = HistoryRecorder()
            localise(b, im, scene.prior_box, controller, rng, recorder=h,
                     config=EstimatorConfig(n_particles=n_particles, max_steps=12, jitter="adaptive",
                                       stop_spread_mm=3))
            by_step = {bl["step"]: bl for bl in h.beliefs}
            for d in h.decisions:
                images = None
                if gains:
                    n_pos = len(d["options"]) // 2
                    images = [im.images[k // n_pos] for k in range(len(d["options"]))]
                states.append((im.images[0] if gains else im, by_step[d["step"]]["particles"], d["options"], images))
    return states


def _agreement_info(states):
    same = 0
    for im, particles, options, images in states:
        pf = ParticleFilter(im, WS, np.random.default_rng(0), n_particles=len(particles))
        pf.particles = particles
        same += InfoGain("exact").choose(pf, options, None, images).index == \
            InfoGain("fast").choose(pf, options, None, images).index
    return same / len(states)


def test_info_gain_fast_agrees_with_exact_on_recorded_states_small():
    states = _recorded_states_of(InfoGain("fast"), ["large-delrin-fresh", "small-steel-salt"], 500, [1, 2, 3])
    states += _recorded_states_of(InfoGain("fast"), ["small-steel-fresh"], 500, [4], gains=True)
    assert len(states) >= 20
    assert _agreement_info(states) >= 0.97


@pytest.mark.slow
def test_info_gain_fast_agrees_with_exact_on_recorded_states_full():
    scenes = ["large-delrin-fresh", "small-steel-fresh", "large-steel-salt", "small-delrin-salt"]
    states = _recorded_states_of(InfoGain("fast"), scenes, 2500, [11, 12, 13, 14])
    states += _recorded_states_of(InfoGain("fast"), scenes, 2500, [15], gains=True)
    assert len(states) >= 60
    assert _agreement_info(states) >= 0.97


@pytest.mark.parametrize("make", [lambda: MinVariance("exact"), lambda: InfoGain("exact")])
def test_each_option_is_predicted_with_its_own_image(make):
    """Options with the filter's image give the same as no option images; options with another
    image give what a filter holding that image gives."""
    from electrolocation.twin.images import scene_at_gain
    scene, pf, rng = _belief("small-steel-fresh", n=150, seed=5)
    low = model_image(scene_at_gain(scene, scene.amplifier.gain / 10), off_grid="baseline")
    opts = make_options([0.01, -0.02], scene.workspace, rng)
    ctrl = make()
    score = ctrl.costs if isinstance(ctrl, MinVariance) else ctrl.gains
    np.testing.assert_allclose(score(pf, opts, [pf.image] * len(opts)), score(pf, opts), rtol=1e-12)
    pf_low = ParticleFilter(low, scene.prior_box, rng, n_particles=pf.n)
    pf_low.particles = pf.particles
    both = np.vstack([opts, opts])
    mixed = score(pf, both, [pf.image] * len(opts) + [low] * len(opts))
    np.testing.assert_allclose(mixed[len(opts):], score(pf_low, opts), rtol=1e-9)
    np.testing.assert_allclose(mixed[:len(opts)], score(pf, opts), rtol=1e-9)
