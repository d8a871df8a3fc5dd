"""Gain switching: the electronics' settling, set_gain on every backend, and the filter weighing
each reading with the image of the gain it was taken at."""

import numpy as np
import pytest
from scipy.signal import lfilter

from electrolocation.estimator.controllers import Decision, make_options
from electrolocation.estimator.image import GainImages, ImageError
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.loop import localise
from electrolocation.estimator.particles import ParticleFilter
from electrolocation.estimator.recorder import HistoryRecorder
from electrolocation.models.scene import Amplifier, load_scene
from electrolocation.twin.electronics import GAIN_SWITCH_S, Electronics
from electrolocation.twin.images import model_gain_images, model_image, scene_at_gain
from electrolocation.twin.model_backend import ModelBackend


def test_a_gain_step_settles_within_the_time_set_gain_returns():
    amp = Amplifier(gain=5e4, input_noise_v=0.0, output_noise_v=0.0)
    el = Electronics(amp)
    signal = 1.5e-4                                   # 7.5 V at 5e4, 0.75 V at 5e3
    before = float(el.output_v(signal))
    settle = el.set_gain(5e3)
    assert settle == pytest.approx(GAIN_SWITCH_S + 7 * amp.lowpass_tau_s)
    after = float(el.output_v(signal))
    assert after == pytest.approx(before / 10)
    assert el.set_gain(5e3) == 0.0                    # no change, no cost
    # independently: the discrete RC low-pass (as the sample-level chain runs it) started at the
    # old settled level and fed the new one is within 0.1 % of the step after the RC part of it
    fs = 200e3
    n = int(round((settle - GAIN_SWITCH_S) * fs))
    alpha = 1 - np.exp(-1 / (fs * amp.lowpass_tau_s))
    y, _ = lfilter([alpha], [1, -(1 - alpha)], np.full(n, after), zi=[(1 - alpha) * before])
    assert abs(y[-1] - after) <= 1e-3 * abs(before - after)
    with pytest.raises(ValueError, match="gain"):
        el.set_gain(-1.0)


def test_model_backend_switches_gain_and_pays_the_settling():
    scene = load_scene("small-steel-fresh").as_ideal()
    b = ModelBackend(scene, np.random.default_rng(0), start_xy_m=[0.024, 0.008], noise_free=True)
    hi = b.measure(1).readings_v[0]
    t0 = b.measure_time_s
    dt = b.set_gain(scene.amplifier.gain / 10)
    assert dt > 0 and b.measure_time_s == pytest.approx(t0 + dt)
    lo = b.measure(1).readings_v[0]
    assert lo == pytest.approx(model_image(scene_at_gain(scene, scene.amplifier.gain / 10)).lookup(
        scene.truth_xy_m - [0.024, 0.008])[0], rel=1e-6)
    assert abs(hi) == pytest.approx(10.0) and abs(lo) < 10.0       # saturated at the scene's gain only


def test_twin_backend_holds_the_carriage_while_the_gain_settles():
    from electrolocation.twin.backend import TwinBackend
    scene = load_scene("small-steel-fresh").as_ideal()
    with TwinBackend(scene, np.random.default_rng(0), start_xy_m=[0.01, 0.0], noise_free=True) as b:
        c0 = b.clock_s
        dt = b.set_gain(scene.amplifier.gain / 10)
        assert dt >= GAIN_SWITCH_S + 7 * scene.amplifier.lowpass_tau_s - 1e-9
        assert b.clock_s == pytest.approx(c0 + dt)
        s = b.twin.sense()[0]
        assert b.measure(1).readings_v[0] == pytest.approx(np.clip(s * scene.amplifier.gain / 10, -10, 10), rel=1e-6)


def test_rig_backend_sets_the_gain_through_the_board():
    from electrolocation.hardware.rig import RigBackend
    from electrolocation.hardware.virtual import VirtualRig
    scene = load_scene("small-delrin-fresh")
    be = ModelBackend(scene, np.random.default_rng(0), noise_free=True)
    with VirtualRig(be, gain=scene.amplifier.gain) as vr:
        rig = RigBackend(vr.config(status_timeout_s=0.1, boot_timeout_s=0.5, reply_timeout_s=0.5,
                                   board_timeout_s=0.5), scene=scene)
        try:
            assert rig.set_gain(scene.amplifier.gain / 10) >= 0
            assert be.electronics.amp.gain == pytest.approx(scene.amplifier.gain / 10)
            assert any(line.startswith("GAIN ") for line in vr.board.log.lines)
        finally:
            rig.close()


class _LowGainOnce:
    """Step 1: stay, at the second gain. Afterwards: stay, at whatever gain (option 0 or n_pos)."""

    def __init__(self):
        self.calls = []

    def choose(self, pf, options_xy_m, rng, option_images=None):
        self.calls.append(option_images)
        n_pos = len(options_xy_m) // 2
        return Decision(n_pos)


def test_the_filter_weighs_each_reading_with_the_image_of_its_gain():
    scene = load_scene("small-steel-fresh").as_ideal()
    g = scene.amplifier.gain
    images = model_gain_images(scene, (g, g / 10), off_grid="model")
    start = np.array([0.024, 0.008])
    ctrl = _LowGainOnce()
    hist = HistoryRecorder()
    seed = 3
    b = ModelBackend(scene, np.random.default_rng(99), start_xy_m=start, noise_free=True)
    res = localise(b, images, scene.prior_box, ctrl, np.random.default_rng(seed), recorder=hist,
                   config=EstimatorConfig(n_particles=400, max_steps=2, stop_spread_mm=1e-06), truth_xy_m=scene.truth_xy_m)
    assert res.to_json()["gains"] == [g, g / 10]
    assert ctrl.calls[0][:16] == [images.images[0]] * 16 and ctrl.calls[0][16:] == [images.images[1]] * 16
    # the second reading is the low-gain one (not saturated), the first saturated
    assert abs(res.readings_v[0][0]) == pytest.approx(10.0) and abs(res.readings_v[1][0]) < 10.0
    # replay the filter by hand with the same generator: step 2 weighed with the low-gain image
    # gives the loop's estimate; weighed with the scene-gain image it does not
    estimates = [bl["estimate"] for bl in hist.beliefs if bl["step"] == 2]

    def replay(second):
        rng = np.random.default_rng(seed)
        pf = ParticleFilter(images.images[0], scene.prior_box, rng, n_particles=400)
        pf.update(res.readings_v[0], start)
        pf.resample()
        make_options(start, scene.workspace, rng)
        pf.update(res.readings_v[1], start, image=second)
        return pf.mean()

    np.testing.assert_allclose(replay(images.images[1]), estimates[0], rtol=0, atol=1e-12)
    assert np.linalg.norm(replay(images.images[0]) - estimates[0]) > 1e-6


def test_gain_images_check_themselves():
    scene = load_scene("small-steel-fresh").as_ideal()
    im = model_image(scene, off_grid="baseline")
    with pytest.raises(ImageError, match="one image per gain"):
        GainImages((1.0, 2.0), (im,))
    with pytest.raises(ImageError, match="repeats"):
        GainImages((1.0, 1.0), (im, im))
    gi = GainImages((5e4, 5e3), (im, im))
    assert gi.image_for(5e3) is im
    with pytest.raises(ImageError, match="no electric image for gain"):
        gi.image_for(7.0)


def test_scene_at_gain_changes_the_gain_and_nothing_else():
    from electrolocation.models.scene import parse_scene
    scene = load_scene("large-steel-salt")
    low = scene_at_gain(scene, scene.amplifier.gain / 10)
    again = parse_scene(low.to_toml(), source=scene.source)       # the text an image of it stores
    assert again.amplifier.gain == scene.amplifier.gain / 10
    assert again == low == scene.with_amplifier(gain=scene.amplifier.gain / 10)
