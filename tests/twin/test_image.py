"""An electric image recorded by driving the twin's carriage equals the model backend's within noise."""

import numpy as np

from electrolocation.estimator.survey import record_image
from electrolocation.twin.backend import TwinBackend
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.models.scene import load_scene


def test_twin_image_matches_model_image_within_noise():
    scene = load_scene("small-steel-fresh")
    box = scene.survey_box
    n = 4
    twin = TwinBackend(scene, np.random.default_rng(11), limits=box)
    model = ModelBackend(scene, np.random.default_rng(12), limits=box)
    try:
        a = record_image(twin, scene, n_readings=n, rng=np.random.default_rng(0), step_m=0.016)
        b = record_image(model, scene, n_readings=n, rng=np.random.default_rng(0), step_m=0.016)
    finally:
        twin.close()
    assert a.ave_v.shape == b.ave_v.shape == (6, 6)
    sigma = scene.amplifier.noise_v
    # independent noise in each: the difference of two means of n has sd sigma sqrt(2/n);
    # the twin's positioning error (< 0.1 mm) adds well under that here
    diff = np.abs(a.ave_v - b.ave_v)
    assert np.max(diff) < 5 * sigma * np.sqrt(2 / n), np.max(diff)
    assert np.ptp(b.ave_v) > 10 * sigma          # the image has structure to compare
    assert twin.n_moves == 36 and twin.clock_s > 36 * n * scene.amplifier.window_s
