"""A target among clutter in the estimator: the known-clutter prediction against a direct field
computation of the whole scene, the Student-t likelihood against scipy, and a run in each mode."""

from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from electrolocation.estimator.clutter import ClutterModel, log_likelihood_t
from electrolocation.estimator.controllers import _predictions
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.loop import localise
from electrolocation.estimator.particles import ParticleFilter
from electrolocation.models.scene import load_scene
from electrolocation.twin.electronics import Electronics
from electrolocation.twin.field import FieldModel
from electrolocation.twin.images import clutter_setup
from electrolocation.twin.model_backend import ModelBackend


@pytest.fixture(scope="module")
def scene():
    return load_scene("clutter-20-large-delrin-fresh")


def direct_reading(scene, target_xy_m, carriage_xy_m) -> float:
    """The noise-free reading with the target moved to target_xy and the stones where they are:
    the whole scene's field at once, no image, no background."""
    t = scene.objects[0]
    moved = replace(t, position_m=(float(target_xy_m[0]), float(target_xy_m[1]), t.position_m[2]))
    s = replace(scene, objects=(moved,) + scene.objects[1:])
    signal = FieldModel(s).carriage_signal_v(np.asarray(carriage_xy_m, float)[None])[0]
    return float(Electronics(scene.amplifier).output_v(signal))


def test_known_clutter_predicts_the_whole_scenes_reading(scene):
    image, cm = clutter_setup(scene, "known")
    carriage = np.array([0.012, -0.020])
    rng = np.random.default_rng(0)
    # particles whose offsets from the carriage are grid nodes (the image is exact there), and
    # two beyond the grid (the off-grid model)
    nodes = rng.integers(0, len(image.x_m), size=(12, 2))
    rel = np.column_stack([image.x_m[nodes[:, 0]], image.y_m[nodes[:, 1]]])
    rel = np.vstack([rel, [[0.09, 0.01], [-0.02, -0.085]]])
    pf = ParticleFilter(image, scene.workspace, rng, n_particles=len(rel), smooth=False, clutter=cm)
    pf.particles = carriage + rel
    ave, _ = pf.predict(carriage)
    want = np.array([direct_reading(scene, p, carriage) for p in pf.particles])
    assert np.abs(want).max() > 1.0 and np.allclose(ave, want, rtol=1e-9, atol=1e-9)
    # the stones matter here: ignoring them predicts something else
    ignore_image, _ = clutter_setup(scene, "ignore")
    assert np.abs(ignore_image.lookup(rel)[0] - want).max() > 0.1
    # the controllers' predictions for candidate moves include the clutter too, per option
    options = np.array([carriage, carriage + [0.004, 0.0]])
    pf.particles = options[1] + rel
    ave_k, _, _ = _predictions(pf, options)
    want_k = np.array([direct_reading(scene, p, options[1]) for p in pf.particles])
    assert np.allclose(ave_k[1], want_k, rtol=1e-9, atol=1e-9)


def test_student_t_against_scipy():
    z = np.array([0.3, -1.2, 10.0, -10.0])
    ave, var = np.array([0.0, 1.0, 9.5]), np.array([0.16, 0.25, 1.0])
    nu = 4.0
    got = log_likelihood_t(z, ave, var, rail_v=10.0, nu=nu)
    sd = np.sqrt(var)
    want = (stats.t.logpdf(0.3, nu, ave, sd) + stats.t.logpdf(-1.2, nu, ave, sd)
            + stats.t.logsf(10.0, nu, ave, sd) + stats.t.logcdf(-10.0, nu, ave, sd))
    assert np.allclose(got, want, rtol=1e-10)
    # heavier tails than the Gaussian: a 6-sigma reading costs far less
    assert log_likelihood_t([6.0], 0.0, 1.0, rail_v=10.0, nu=nu) > stats.norm.logpdf(6.0) + 10


def test_clutter_model_checks_itself():
    with pytest.raises(ValueError, match="mode"):
        ClutterModel("maybe")
    with pytest.raises(ValueError, match="background"):
        ClutterModel("known")


@pytest.mark.parametrize("mode", ["known", "unknown", "ignore"])
def test_a_localisation_runs_in_each_mode(scene, mode):
    image, cm = clutter_setup(scene, mode)
    rng = np.random.default_rng(3)
    backend = ModelBackend(scene, np.random.default_rng(4), start_xy_m=[0.02, 0.01])
    from electrolocation.estimator.controllers import make_controller
    res = localise(backend, image, scene.prior_box, make_controller("min-variance"), rng,
                   config=EstimatorConfig(n_particles=400, max_steps=12), truth_xy_m=scene.truth_xy_m, clutter=cm)
    assert 1 <= res.steps <= 12 and np.all(np.isfinite(res.estimate_m))
