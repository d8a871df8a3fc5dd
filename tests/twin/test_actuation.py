"""The slides: dcmotor + lead screw + on-board PID, against the issue's step-response bounds."""

import numpy as np
import pytest

from electrolocation.models.scene import load_scene
from electrolocation.twin.sim import SettleError, Twin


@pytest.fixture(scope="module")
def twin():
    t = Twin(load_scene("large-delrin-fresh"))
    yield t
    t.close()


def _step_response(twin, axis, step_m, duration_s=1.0):
    twin.reset([0.0, 0.0])
    target = np.zeros(2)
    target[axis] = step_m
    twin.command(target)
    n = int(round(duration_s / twin.timestep_s))
    pos, vel = np.empty(n), np.empty(n)
    for i in range(n):
        twin.step(1)
        pos[i], vel[i] = twin.position()[axis], twin.velocity()[axis]
    t = (np.arange(n) + 1) * twin.timestep_s
    return t, pos, vel


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("step_m", [0.010, -0.010])
def test_ten_mm_step_settles_fast_without_overshoot(twin, axis, step_m):
    t, pos, vel = _step_response(twin, axis, step_m)
    outside = (np.abs(pos - step_m) >= 1e-4) | (np.abs(vel) >= 1e-3)
    settle_s = t[np.nonzero(outside)[0][-1] + 1]          # from here on: within 0.1 mm, < 1 mm/s
    overshoot_m = np.max(np.sign(step_m) * (pos - step_m))
    assert settle_s < 0.5, settle_s                       # "well under 1 s"
    assert overshoot_m < 0.5e-3, overshoot_m
    # the other axis is not disturbed
    assert abs(twin.position()[1 - axis]) < 1e-6


def test_the_slides_move_at_a_realistic_speed(twin):
    """24 V on a motor with K = 23.5 mN m/A and an 8 mm lead: under 24/K * 8mm/2pi = 1.3 m/s;
    the slew limit caps the setpoint at 196 rad/s = 0.25 m/s."""
    t, pos, vel = _step_response(twin, 0, 0.1, duration_s=0.8)
    assert 0.2 < np.max(np.abs(vel)) < 0.26
    assert abs(pos[-1] - 0.1) < 1e-4


def test_move_to_returns_the_settling_time_and_stops_inside_the_tolerance(twin):
    twin.reset([0.0, 0.0])
    t0 = twin.time_s
    dt = twin.move_to([0.010, 0.0])
    assert dt == pytest.approx(twin.time_s - t0)
    assert 0.05 < dt < 0.5
    assert np.linalg.norm(twin.position() - [0.010, 0.0]) <= 1e-4
    assert np.linalg.norm(twin.velocity()) <= 1e-3


def test_a_reset_carriage_stays_put(twin):
    twin.reset([0.031, -0.022])
    twin.hold(0.5)
    np.testing.assert_allclose(twin.position(), [0.031, -0.022], atol=1e-6)


def test_a_move_that_cannot_settle_raises(twin):
    twin.reset([0.0, 0.0])
    with pytest.raises(SettleError, match="did not settle"):
        twin.move_to([0.1, 0.0], timeout_s=0.05)


def test_beyond_the_slide_travel_is_refused(twin):
    twin.reset([0.0, 0.0])
    with pytest.raises(ValueError, match="travel"):
        twin.command([0.3, 0.0])
