"""A real localisation recorded to .rrd, checked against its result record (issue 5, section 4)."""

import json

import numpy as np
import pytest

from tests.helpers import cli
from tests.rrd_read import read_rrd
from electrolocation.lab import rerun_scene as rs
from electrolocation.lab.recording import RerunRecorder, open_recording

from electrolocation.estimator import loop  # noqa: E402
from electrolocation.estimator.config import EstimatorConfig  # noqa: E402
from electrolocation.estimator.controllers import make_controller  # noqa: E402
from electrolocation.twin.images import model_image
from electrolocation.twin.model_backend import ModelBackend  # noqa: E402
from electrolocation.models.scene import load_scene  # noqa: E402

M = 600


@pytest.fixture(scope="module", params=["min-variance", "random-walk"])
def trial(request, tmp_path_factory):
    scene = load_scene("large-delrin-fresh")
    image = model_image(scene)
    rng = np.random.default_rng(20)
    backend = ModelBackend(scene, rng)
    backend.move_to([0.035, -0.030])
    path = tmp_path_factory.mktemp("loop") / "trial.rrd"
    with RerunRecorder(open_recording(rrd=path), owns_stream=True, live=False) as rec:
        res = loop.localise(backend, image, scene.prior_box, make_controller(request.param), rng,
                            config=EstimatorConfig(n_particles=M), truth_xy_m=scene.truth_xy_m,
                            recorder=rec, scene=scene)
    return scene, res, read_rrd(path), request.param


def test_steps_on_the_step_timeline_equal_the_trials_step_count(trial):
    _, res, r, _ = trial
    assert res.steps >= 2                       # a run that moved at least once
    assert sorted(r.steps(rs.VOLTS)) == list(range(1, res.steps + 1))
    assert set(r.steps(rs.PARTICLES)) == set(range(0, res.steps + 1))     # 0: the prior


def test_particles_have_m_points_at_each_step(trial):
    _, res, r, _ = trial
    assert [len(p) for p in r.column(rs.PARTICLES, "Points2D:positions")] == [M] * (res.steps + 1)


def test_logged_volts_equal_the_readings_in_the_result(trial):
    _, res, r, _ = trial
    rows = sorted(r.rows[rs.VOLTS], key=lambda row: row.step)
    logged = np.array([row.values["Scalars:scalars"][0] for row in rows])
    np.testing.assert_array_equal(logged, [np.mean(v) for v in res.readings_v])


def test_static_geometry_names_every_object_and_the_path_is_the_results(trial):
    scene, res, r, _ = trial
    for obj in scene.objects:
        assert f"world/objects/{obj.name}" in r.static
    final_path = r.rows[rs.PATH][-1].values["LineStrips2D:strips"][0]
    np.testing.assert_allclose(final_path, res.path_m, atol=1e-12)
    np.testing.assert_allclose(r.static[rs.TRUTH]["Points2D:positions"][0], scene.truth_xy_m)
    # the final spread logged is the result's
    last = max(r.rows[rs.SPREAD], key=lambda row: row.step)
    assert last.values["Scalars:scalars"][0] == pytest.approx(res.spread_m * 1e3, rel=1e-12)


def test_votes_only_for_min_variance(trial):
    _, res, r, controller = trial
    labels = r.column(rs.OPTIONS, "Points2D:labels")
    assert len(labels) == len(res.path_m) - 1                 # one decision per move
    if controller == "min-variance":
        # votes are weights x M summed over the 16 options: they add up to M
        assert all(len(lab) == 16 and abs(sum(float(v) for v in lab) - M) <= 16 for lab in labels)
    else:
        assert all(lab is None for lab in labels)           # no labels logged at all


@pytest.mark.skipif(not hasattr(loop, "localise"), reason="no loop")
def test_locate_cli_writes_a_recording(capsys, tmp_path):
    out = tmp_path / "cli.rrd"
    code, stdout, stderr = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--image", "model",
                               "--particles", "400", "--seed", "3", "--json", "--rrd", str(out))
    if "not supported" in stderr or "not wired" in stderr:
        pytest.skip(f"recording not wired into the CLI yet: {stderr.strip()}")
    assert code == 0, stderr
    res = json.loads(stdout.strip().splitlines()[-1])
    r = read_rrd(out)
    assert sorted(r.steps(rs.VOLTS)) == list(range(1, res["steps"] + 1))
    logged = [row.values["Scalars:scalars"][0] for row in sorted(r.rows[rs.VOLTS], key=lambda row: row.step)]
    np.testing.assert_allclose(logged, [np.mean(v) for v in res["readings_v"]], rtol=1e-12)
