"""The loop's steps (new_filter, sense_update, stop_reached, choose_move, switch_gain,
trial_outcome): each on its own, and driven one at a time as the Gymnasium environment drives
them, against localise."""

from types import SimpleNamespace

import numpy as np
import pytest

from electrolocation.estimator.controllers import Decision, make_controller
from electrolocation.estimator.image import GainImages
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.loop import (choose_move, localise, new_filter, sense_update,
                                            stop_reached, switch_gain, trial_outcome)
from electrolocation.models.scene import load_scene
from electrolocation.twin.images import model_gain_images
from electrolocation.twin.model_backend import ModelBackend

M = 200


@pytest.fixture(scope="module")
def setup():
    scene = load_scene("large-delrin-fresh")
    images = model_gain_images(scene, (scene.amplifier.gain, 0.1 * scene.amplifier.gain))
    return scene, images


class Pick:
    """A controller that takes the option it is told to (the plumbing, not the choice, is tested)."""

    def __init__(self, index):
        self.index, self.seen = index, None

    def choose(self, pf, options, rng, option_images=None):
        self.seen = option_images
        return Decision(self.index)


def test_the_trace_rule_is_the_spread_against_the_threshold():
    cfg = EstimatorConfig(stop_spread_mm=10)
    assert stop_reached(0.010, cfg) and not stop_reached(0.0100001, cfg)


def test_the_unimodal_rule_needs_the_cloud_and_refuses_two_modes():
    cfg = EstimatorConfig(stop_rule="unimodal", stop_spread_mm=10)
    with pytest.raises(ValueError, match="weighted cloud"):
        stop_reached(0.001, cfg)
    rng = np.random.default_rng(0)
    # two tight modes 8 mm apart: sqrt(trace P) is about 4 mm, under the threshold, but two modes
    two = np.concatenate([rng.normal([-0.004, 0.0], 2e-4, (100, 2)), rng.normal([0.004, 0.0], 2e-4, (100, 2))])
    one = rng.normal([0.0, 0.0], 1e-3, (200, 2))
    w = np.full(200, 1 / 200)
    for cloud, stops in ((two, False), (one, True)):
        spread = float(np.sqrt(np.trace(np.cov(cloud.T, bias=True))))
        assert spread < 0.010
        assert stop_reached(spread, cfg, cloud, w) is stops
        assert stop_reached(spread, EstimatorConfig(), cloud, w)          # the paper's rule stops on both


def test_choose_move_offers_every_position_at_every_gain(setup):
    scene, images = setup
    pf = new_filter(images, scene.prior_box, np.random.default_rng(1), EstimatorConfig(n_particles=M))
    here = np.array([0.01, -0.02])
    pick = Pick(20)
    options, decision, gain = choose_move(pf, here, scene.workspace, pick, np.random.default_rng(2), images)
    assert options.shape == (32, 2) and np.array_equal(options[16:], options[:16])
    assert (decision.index, gain) == (20, 1)                      # option 20 is position 4 at gain 1
    assert pick.seen[:16] == [images.images[0]] * 16 and pick.seen[16:] == [images.images[1]] * 16
    options1, _, gain1 = choose_move(pf, here, scene.workspace, Pick(3), np.random.default_rng(2))
    assert options1.shape == (16, 2) and gain1 == 0
    np.testing.assert_array_equal(options1, options[:16])          # the same draw from the same stream


def test_switch_gain_sets_the_backend_only_on_a_change(setup):
    _, images = setup
    calls = []
    backend = SimpleNamespace(set_gain=calls.append)
    assert switch_gain(backend, images, 0, 0) == 0 and calls == []
    assert switch_gain(backend, images, 0, 1) == 1 and calls == [images.gains[1]]


def test_new_filter_starts_at_the_first_gain_and_refuses_known_clutter_with_switching(setup):
    scene, images = setup
    pf = new_filter(images, scene.prior_box, np.random.default_rng(0), EstimatorConfig(n_particles=M))
    assert pf.image is images.images[0] and pf.n == M
    with pytest.raises(ValueError, match="known clutter"):
        new_filter(images, scene.prior_box, np.random.default_rng(0), clutter=SimpleNamespace(mode="known"))


def test_sense_update_books_the_reading_with_its_gains_image(setup):
    scene, images = setup
    backend = ModelBackend(scene, np.random.default_rng(0), start_xy_m=[0.03, 0.03])
    pf = new_filter(images, scene.prior_box, np.random.default_rng(0), EstimatorConfig(n_particles=M))
    here = np.asarray(backend.position(), float)
    s0 = sense_update(backend, pf, here)
    assert s0.bound_step.image is images.images[0] and s0.bound_step.n_readings == 1
    backend.set_gain(images.gains[1])
    s1 = sense_update(backend, pf, here, image=images.images[1])
    assert s1.bound_step.image is images.images[1]
    np.testing.assert_array_equal(s1.bound_step.carriage_xy_m, here)
    # estimate and spread are those of the weighted cloud before resampling
    np.testing.assert_allclose(s1.estimate_m, s1.weights @ s1.particles_m, rtol=0, atol=1e-15)
    assert s1.spread_m == pytest.approx(np.sqrt(np.trace(s1.cov_m2)), rel=1e-12)


def test_trial_outcome_is_a_stop_within_15_mm():
    assert trial_outcome([0.0, 0.0], [0.009, 0.012], True) == (pytest.approx(0.015), True)
    assert trial_outcome([0.0, 0.0], [0.009, 0.0121], True)[1] is False
    assert trial_outcome([0.0, 0.0], [0.0, 0.0], False)[1] is False
    e, ok = trial_outcome([0.0, 0.0], None, True)
    assert np.isnan(e) and ok


@pytest.mark.parametrize("controller", ["info-gain", "random-walk"])
def test_the_steps_driven_by_hand_are_localise(setup, controller):
    """The environment's way (steps one at a time) and localise's, on the precise settings: gain
    switching, the unimodal stop and the adaptive kernel (the random walk switches gains)."""
    scene, images = setup
    cfg = EstimatorConfig(n_particles=M, stop_rule="unimodal", stop_spread_mm=1.5, jitter="adaptive")
    ctrl = make_controller(controller)

    def backend():
        return ModelBackend(scene, np.random.default_rng(7), start_xy_m=[-0.03, 0.025])

    b = backend()
    truth = b.truth_xy_m
    want = localise(b, images, scene.prior_box, ctrl, np.random.default_rng(8), config=cfg, truth_xy_m=truth)

    b, rng = backend(), np.random.default_rng(8)
    pf = new_filter(images, scene.prior_box, rng, cfg)
    b.set_gain(images.gains[0])
    here, gain_i, gains, taken = np.asarray(b.position(), float), 0, [], []
    for n in range(1, cfg.max_steps + 1):
        s = sense_update(b, pf, here, cfg, image=images.images[gain_i])
        taken.append(s.bound_step)
        gains.append(images.gains[gain_i])
        stopped = stop_reached(s.spread_m, cfg, s.particles_m, s.weights)
        if stopped or n == cfg.max_steps:
            break
        options, decision, new_gain = choose_move(pf, here, b.limits, ctrl, rng, images)
        gain_i = switch_gain(b, images, gain_i, new_gain)
        here = np.asarray(b.move_to(options[decision.index]), float)
    error, success = trial_outcome(s.estimate_m, truth, stopped, cfg)
    from electrolocation.estimator.loop import bound_fields
    assert (n, stopped, success) == (want.steps, want.stopped, want.success)
    np.testing.assert_array_equal(s.estimate_m, want.estimate_m)
    assert error == want.error_m and gains == want.meta["gains"]
    if controller == "random-walk":                       # it picks the gain at random: both are used
        assert len(set(gains)) == 2
    assert bound_fields(taken, scene.prior_box, truth, s.particles_m, s.weights) == \
        {k: want.meta[k] for k in ("crb_mm", "crb_belief_mm")}
