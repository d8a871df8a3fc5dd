import numpy as np
import pytest

from electrolocation.twin.electronics import Electronics
from electrolocation.models.scene import Amplifier


def chain(gain=1e4, nin=0.3e-6, nout=0.4):
    return Electronics(Amplifier(gain=gain, input_noise_v=nin, output_noise_v=nout))


def test_saturation_at_rails():
    el = chain()
    np.testing.assert_array_equal(el.output_v([-1e-2, -1e-4, 0.0, 5e-4, 3e-3]), [-10, -1, 0, 5, 10])
    r = el.readings(np.array([1.0, -1.0]), 50, np.random.default_rng(0))
    assert np.all(r[0] == 10.0) and np.all(r[1] == -10.0)
    assert el.is_saturated(10.0) and not el.is_saturated(9.9)


def test_noise_grows_with_gain():
    lo, hi = chain(gain=1e4), chain(gain=1e7)
    assert hi.noise_v > lo.noise_v
    assert hi.noise_v == pytest.approx(np.hypot(1e7 * 0.3e-6, 0.4))
    r = hi.readings(np.zeros(1), 20000, np.random.default_rng(1))
    assert r.std() == pytest.approx(hi.noise_v, rel=0.03)


@pytest.mark.parametrize("signal_v", [2.3e-4, -5.1e-4, 9.0e-4, -2e-3])
def test_sample_level_matches_closed_form_noise_free(signal_v):
    el = chain(gain=1e4, nin=0.0, nout=0.0)
    closed = float(el.output_v(signal_v))
    samples = el.reading_samples(signal_v, None)
    assert samples == pytest.approx(closed, rel=0.01)


def test_sample_level_noise_matches_closed_form_statistics():
    el = chain(gain=1e4)
    rng = np.random.default_rng(3)
    r = np.array([el.reading_samples(2e-4, rng, sample_rate_hz=100e3) for _ in range(300)])
    assert r.mean() == pytest.approx(float(el.output_v(2e-4)), abs=4 * el.noise_v / np.sqrt(300))
    assert r.std() == pytest.approx(el.noise_v, rel=0.15)


@pytest.mark.parametrize("name", ["small-steel-fresh", "large-delrin-fresh", "large-steel-salt", "large-delrin-salt",
                                  "global-six-cylinders", "small-steel-salt"])
def test_the_two_modes_agree_in_every_built_in_scene_but_the_small_marine_ones(name):
    """A 2 V reading, 1,200 times in each mode: the means agree within 1 % (plus the sampling
    error of the means) wherever the amplified per-sample input noise stays inside the rails;
    in the small-sphere marine scenes (gain 6e5: ~11 V rms a sample) the rails clip it sample
    by sample and the sample-level reading is the mean of a clipped Gaussian instead, about
    1.24 V (README, twin.electronics): E clip(mu + s Z) = mu (Phi(b) - Phi(a)) + s (phi(a) - phi(b))
    + rail (1 - Phi(b)) - rail Phi(a), a, b = (-/+rail - mu) / s, the switch's sign undoing the drive's."""
    from electrolocation.models.scene import load_scene
    s = load_scene(name)
    el = Electronics(s.amplifier)
    rng = np.random.default_rng(1)
    sig = 2.0 / s.amplifier.gain
    n = 1200
    closed = el.readings(np.asarray(sig), n, rng)
    samples = np.array([el.reading_samples(sig, rng) for _ in range(n)])
    sem = np.hypot(closed.std(), samples.std()) / np.sqrt(n)
    if name.startswith("small") and name.endswith("salt"):
        import math

        from scipy.stats import norm
        a_ = s.amplifier
        alpha = 1.0 - math.exp(-(1.0 / 200e3) / a_.lowpass_tau_s)
        sd = a_.gain * a_.input_noise_v * math.sqrt((2.0 - alpha) / alpha)    # one sample's amplified noise
        lo, hi = (-a_.rail_v - 2.0) / sd, (a_.rail_v - 2.0) / sd
        clipped = (2.0 * (norm.cdf(hi) - norm.cdf(lo)) + sd * (norm.pdf(lo) - norm.pdf(hi))
                   + a_.rail_v * (1 - norm.cdf(hi)) - a_.rail_v * norm.cdf(lo))
        assert clipped < 0.75 * 2.0                       # the rails do clip: not the closed form's 2 V
        assert abs(samples.mean() - clipped) <= 0.02 * 2.0 + 3 * sem, (samples.mean(), clipped, sem)
    else:
        assert abs(samples.mean() - closed.mean()) <= 0.01 * 2.0 + 3 * sem, (samples.mean(), closed.mean(), sem)


def test_one_scalar_reading_is_the_array_readings_draw_for_draw():
    """Electronics.reading_v (the field-model backend's reading) against readings(s, 1, rng) from the
    same generator state: the same number, bit for bit, inside and beyond the rails."""
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.electronics import Electronics
    e = Electronics(load_scene("large-steel-fresh").amplifier)
    for s in (0.0, 1.7e-5, -2.3e-4, 5e-4, -1.0, 1.0):
        for seed in range(5):
            a, b = np.random.default_rng(seed), np.random.default_rng(seed)
            want = float(e.readings(np.asarray(s), 1, a)[0])
            assert e.reading_v(s, b) == want
            assert a.random() == b.random()                         # the same draws consumed
    assert e.reading_v(1.0, np.random.default_rng(0)) == e.amp.rail_v
