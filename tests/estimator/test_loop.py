"""Sense-move loop: convergence, determinism, stop and failure rules."""

import numpy as np
import pytest

from electrolocation.estimator.controllers import MinVariance, RandomWalk
from electrolocation.twin.images import model_image
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.loop import localise
from electrolocation.estimator.recorder import HistoryRecorder
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.models.scene import load_scene
from tests.helpers import synthetic_image


@pytest.fixture(scope="module")
def large_steel():
    scene = load_scene("large-steel-fresh")
    # fine noise-free model image covering every particle-carriage offset: no off-grid
    return scene, model_image(scene, step_m=0.002, half_width_m=0.12)


@pytest.mark.parametrize("start_mm", [(-40, -40), (-40, 40), (40, -40), (40, 40), (0, 0), (0, 45), (45, 0)])
def test_converges_on_a_noise_free_model_image(large_steel, start_mm):
    scene, im = large_steel
    rng = np.random.default_rng(7)
    b = ModelBackend(scene, rng, start_xy_m=np.array(start_mm) * 1e-3, noise_free=True)
    res = localise(b, im, scene.prior_box, MinVariance("fast"), rng, truth_xy_m=scene.truth_xy_m,
                   config=EstimatorConfig(n_particles=1500))
    assert res.stopped and res.success, (res.steps, res.error_m)
    # the readings were taken where the path says
    assert len(res.readings_v) == res.steps == len(res.path_m)


def _trial(scene, im, seed, controller):
    rng = np.random.default_rng(seed)
    b = ModelBackend(scene, rng, start_xy_m=[0.03, -0.02])
    return localise(b, im, scene.prior_box, controller, rng, truth_xy_m=scene.truth_xy_m,
                    config=EstimatorConfig(n_particles=800))


def test_same_seed_same_trial(large_steel):
    scene, im = large_steel
    for ctrl in (RandomWalk(), MinVariance()):
        a, b = _trial(scene, im, 11, ctrl), _trial(scene, im, 11, ctrl)
        assert a.to_json() == b.to_json()
    a = _trial(scene, im, 11, RandomWalk())
    c = _trial(scene, im, 12, RandomWalk())  # same controller, another seed: another walk
    assert c.to_json()["path_mm"] != a.to_json()["path_mm"] or c.steps != a.steps


def test_stops_on_the_first_reading_when_it_is_decisive(large_steel):
    """With the spread threshold above the prior's (sqrt(trace) of a 120 mm square is 49 mm)
    the loop must stop after exactly one update and never move."""
    scene, im = large_steel
    rng = np.random.default_rng(0)
    b = ModelBackend(scene, rng, start_xy_m=[0.0, 0.0])
    res = localise(b, im, scene.prior_box, RandomWalk(), rng, truth_xy_m=scene.truth_xy_m,
                   config=EstimatorConfig(n_particles=500, stop_spread_mm=200))
    assert res.steps == 1 and res.stopped and len(res.path_m) == 1 and res.move_time_s == 0


def test_fails_after_max_steps_without_information():
    """An all-zero image carries no information: the spread stays near the prior's."""
    scene = load_scene("large-delrin-fresh")
    flat = synthetic_image(np.zeros((25, 25)), np.linspace(-0.12, 0.12, 25), var_v=0.16)
    rng = np.random.default_rng(1)
    b = ModelBackend(scene, rng, start_xy_m=[0.05, 0.05])
    h = HistoryRecorder()
    res = localise(b, flat, scene.prior_box, RandomWalk(), rng, truth_xy_m=scene.truth_xy_m,
                   config=EstimatorConfig(n_particles=500), recorder=h)
    assert res.steps == 35 and not res.stopped and not res.success
    assert len(res.path_m) == 35 and len(h.decisions) == 34    # no move after the last reading


def test_fails_when_the_final_error_exceeds_15_mm(large_steel):
    """Converged, but told the truth is 20 mm away from the real target: a failure by error."""
    scene, im = large_steel
    rng = np.random.default_rng(2)
    b = ModelBackend(scene, rng, start_xy_m=[0.02, 0.02], noise_free=True)
    res = localise(b, im, scene.prior_box, MinVariance(), rng, truth_xy_m=scene.truth_xy_m + [0.02, 0.0],
                   config=EstimatorConfig(n_particles=1000))
    assert res.stopped and res.error_m > 0.015 and not res.success


def test_a_backend_fault_mid_run_keeps_the_result_up_to_the_last_step():
    from electrolocation.estimator.backend import BackendError
    from electrolocation.estimator.controllers import make_controller
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.estimator.loop import LocaliseAborted, localise
    from electrolocation.estimator.recorder import HistoryRecorder
    from electrolocation.twin.model_backend import ModelBackend
    from electrolocation.models.scene import load_scene

    class Flaky(ModelBackend):
        calls = 0

        def measure(self, n):
            Flaky.calls += 1
            if Flaky.calls == 3:
                raise BackendError("sensor board on /dev/pts/9 disappeared")
            return super().measure(n)

    scene = load_scene("large-delrin-fresh")
    rng = np.random.default_rng(0)
    b = Flaky(scene, np.random.default_rng(1), start_xy_m=[0.05, -0.05])
    hist = HistoryRecorder()
    with pytest.raises(LocaliseAborted, match="disappeared") as info:
        localise(b, model_image(scene), scene.prior_box, make_controller("random-walk"), rng,
                 config=EstimatorConfig(n_particles=300, stop_spread_mm=0.001), truth_xy_m=scene.truth_xy_m,
                 recorder=hist)
    part = info.value.partial
    assert part.steps == 2 and len(part.readings_v) == 2 and not part.success and not part.stopped
    assert "disappeared" in part.to_json()["aborted"]
    assert len(hist.beliefs) == 3  # the prior and the two updates that finished
