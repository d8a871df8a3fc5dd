"""Control options, particle voting (exact against a brute force), fast against exact."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import norm

from electrolocation.estimator.controllers import (MinVariance, RandomWalk, _predictions, costs_exact, make_options)
from electrolocation.twin.images import model_image
from electrolocation.estimator.loop import LoopConfig, localise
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
                     config=LoopConfig(n_particles=n_particles, max_steps=12))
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


def test_fast_agrees_with_exact_on_recorded_states_small():
    states = _recorded_states(["large-delrin-fresh", "small-steel-salt"], 500, [1, 2, 3])
    assert len(states) >= 20
    assert _agreement(states) >= 0.97


@pytest.mark.slow
def test_fast_agrees_with_exact_on_recorded_states_full():
    scenes = ["large-delrin-fresh", "small-steel-fresh", "large-steel-salt", "small-delrin-salt"]
    states = _recorded_states(scenes, 2500, [11, 12, 13, 14])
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
