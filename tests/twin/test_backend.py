"""TwinBackend: the Backend contract, determinism, time accounting, agreement with ModelBackend."""

from types import SimpleNamespace

import numpy as np
import pytest

from electrolocation.estimator.backend import WorkspaceError, check_backend
from electrolocation.twin.backend import TwinBackend, backend_from_args
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.models.scene import Box, load_scene


@pytest.fixture(scope="module")
def scene():
    return load_scene("small-steel-fresh").as_ideal()     # exact checks: the ideal twin


def test_contract(scene):
    with TwinBackend(scene, np.random.default_rng(1)) as b:
        check_backend(b)


def test_an_out_of_workspace_command_is_refused_before_anything_moves(scene):
    with TwinBackend(scene, np.random.default_rng(1)) as b:
        b.move_to([0.01, 0.02])
        before, clock = b.position(), b.clock_s
        for bad in ([0.051, 0.0], [0.0, -0.0501], [np.nan, 0.0], [0.0]):
            with pytest.raises(WorkspaceError):
                b.move_to(bad)
        assert np.array_equal(b.position(), before)
        assert b.clock_s == clock


def test_same_seed_same_trajectory_and_readings(scene):
    def run(seed):
        with TwinBackend(scene, np.random.default_rng(seed)) as b:
            out = []
            for xy in ([0.01, 0.012], [-0.02, 0.005], [0.0, -0.017]):
                reached = b.move_to(xy)
                out.append(np.concatenate([reached, b.measure(4).readings_v, [b.clock_s]]))
            return np.array(out)
    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a[:, 2:6], c[:, 2:6])      # the noise does come from the generator


def test_time_accounting(scene):
    with TwinBackend(scene, np.random.default_rng(0)) as b:
        b.move_to([0.01, 0.0])
        m = b.measure(10)
        # each reading holds the carriage for 7 low-pass time constants (10 ms): 70 ms
        assert m.duration_s == pytest.approx(10 * 7 * scene.amplifier.lowpass_tau_s)
        assert b.measure_time_s == pytest.approx(m.duration_s)
        assert 0.05 < b.move_time_s < 0.5
        assert b.clock_s == pytest.approx(b.move_time_s + b.measure_time_s)


def test_readings_follow_the_electronics_and_the_true_position(scene):
    with TwinBackend(scene, np.random.default_rng(3)) as b:
        reached = b.move_to([0.025, 0.020])       # about 5 V: off the rails
        m = b.measure(400)
        assert np.linalg.norm(m.position_m - reached) < 1e-4
        s = b.twin.field.carriage_signal_v(m.position_m[None])[0]
        amp = scene.amplifier
        assert m.mean_v == pytest.approx(amp.gain * s, abs=5 * amp.noise_v / np.sqrt(400))
        assert np.sqrt(m.var_v) == pytest.approx(amp.noise_v, rel=0.15)


def test_twin_and_model_backends_agree_within_the_positioning_error(scene):
    """Noise free, at the same commands: equal at the twin's reached positions, and within
    |grad s| * |reached - commanded| of the model backend at the commanded ones."""
    points = [[0.025, 0.02], [-0.02, 0.03], [0.035, -0.015], [-0.03, -0.025], [0.018, 0.035]]  # unsaturated
    tw = TwinBackend(scene, np.random.default_rng(0), noise_free=True)
    mb = ModelBackend(scene, np.random.default_rng(0), noise_free=True)
    field = tw.twin.field
    gain = scene.amplifier.gain
    try:
        for p in points:
            tw.move_to(p)
            m = tw.measure(1)               # the carriage keeps converging while it is held
            reached = m.position_m
            v_twin = m.mean_v
            v_model = mb.measure(1).mean_v if np.allclose(mb.move_to(p), p) else None
            assert v_twin == pytest.approx(gain * field.carriage_signal_v(reached[None])[0], rel=1e-9)
            err = np.linalg.norm(reached - np.asarray(p))
            assert err <= 1e-4
            h = 1e-4
            grad = np.array([(field.carriage_signal_v(np.array([p]) + d)[0] -
                              field.carriage_signal_v(np.array([p]) - d)[0]) / (2 * h)
                             for d in (np.array([[h, 0.0]]), np.array([[0.0, h]]))])
            bound = gain * np.linalg.norm(grad) * err * 1.5 + 1e-9
            assert abs(v_twin - v_model) <= bound, (p, v_twin, v_model, bound)
    finally:
        tw.close()


def test_backend_from_args_honours_limits_start_and_noise_free(scene):
    box = Box(-0.03, 0.03, -0.02, 0.02)
    args = SimpleNamespace(limits=box, noise_free=True, start=np.array([0.01, -0.01]))
    with backend_from_args(scene, args, np.random.default_rng(0)) as b:
        assert b.limits == box
        np.testing.assert_allclose(b.position(), [0.01, -0.01], atol=1e-9)
        m = b.measure(3)
        assert np.ptp(m.readings_v) < 1e-12                  # no noise
        with pytest.raises(WorkspaceError):
            b.move_to([0.04, 0.0])                           # inside the scene's workspace, outside the override
    with backend_from_args(scene, SimpleNamespace(), np.random.default_rng(0)) as b:
        assert b.limits == scene.workspace
        np.testing.assert_allclose(b.position(), scene.workspace.center_m, atol=1e-9)


def test_limits_beyond_the_gantry_are_refused(scene):
    with pytest.raises(ValueError, match="travel"):
        TwinBackend(scene, np.random.default_rng(0), limits=Box(-0.3, 0.3, -0.1, 0.1))
