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
