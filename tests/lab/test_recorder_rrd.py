"""What a RerunRecorder writes, read back from the .rrd file.

A hand-written sense-move sequence on the field-model backend (no MuJoCo) drives
the recorder through the Recorder protocol exactly as the loop does; the
expected values are the ones the sequence itself handed over.
"""

import numpy as np
import pytest

from tests.helpers import cylinder, make_scene, sphere, synthetic_image
from tests.rrd_read import read_blueprint, read_rrd
from electrolocation.lab import rerun_scene as rs
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.lab.recording import RerunRecorder, open_recording

M = 300


def _image(scene):
    return synthetic_image(lambda x, y: np.tanh(40 * x) * np.exp(-(y / 0.03) ** 2), scene.image_grid.axis_m(),
                           var_v=0.16)


def drive(recorder, scene, rng, *, n_steps=6, votes=True):
    """A loop-shaped run: returns what it handed to the recorder."""
    backend = ModelBackend(scene, rng)
    sent = dict(readings=[], particles=[], carriages=[], options=[], steps=n_steps)
    recorder.set_time(0, 0.0)
    recorder.scene(scene, backend)
    recorder.image(_image(scene))
    recorder.truth(scene.truth_xy_m)
    here = backend.position()
    recorder.carriage(here, backend)
    sent["carriages"].append(here)
    p = scene.prior_box.sample(rng, M)
    recorder.belief(p, p.mean(0), np.cov(p.T), float(np.sqrt(np.trace(np.cov(p.T)))))
    sent["particles"].append(p)
    path = [here]
    for k in range(1, n_steps + 1):
        m = backend.measure(1)
        recorder.set_time(k, backend.clock_s)
        recorder.reading(m)
        sent["readings"].append(m.mean_v)
        p = 0.7 * p + 0.3 * here
        recorder.belief(p, p.mean(0), np.cov(p.T), float(np.sqrt(np.trace(np.cov(p.T)))))
        sent["particles"].append(p)
        if k == n_steps:
            break
        opts = backend.limits.clip(here + rng.uniform(-0.01, 0.01, (16, 2)))
        v = rng.multinomial(M, np.full(16, 1 / 16)) if votes else None
        choice = int(np.argmax(v)) if votes else 5
        recorder.options(opts, choice, v)
        sent["options"].append((opts, choice, v))
        here = backend.move_to(opts[choice])
        recorder.set_time(k, backend.clock_s)
        recorder.carriage(here, backend)
        sent["carriages"].append(here)
        path.append(here)
        recorder.path(np.array(path))
    sent["path"] = np.array(path)
    return sent


@pytest.fixture(scope="module", params=[True, False], ids=["live", "batched"])
def run(tmp_path_factory, request):
    """The same run sent as it goes, one row at a time (live) and batched into columns at the
    end (a file)."""
    scene = make_scene(sphere("target", x=10, y=-5, material="440C"), cylinder("post", x=-40, y=30, material="pvc"))
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    rec = RerunRecorder(open_recording(rrd=path, blueprint=rs.default_blueprint(scene)), owns_stream=True,
                        live=request.param)
    sent = drive(rec, scene, np.random.default_rng(3))
    rec.close()
    return scene, sent, read_rrd(path)


def test_step_timeline_counts_the_steps(run):
    _, sent, r = run
    # readings are the sense steps: one per step, on steps 1..n (step 0 is the prior)
    assert sorted(r.steps(rs.VOLTS)) == list(range(1, sent["steps"] + 1))
    assert sorted(r.steps(rs.PARTICLES)) == list(range(0, sent["steps"] + 1))


def test_particles_have_m_points_at_each_step(run):
    _, sent, r = run
    pts = r.column(rs.PARTICLES, "Points2D:positions")
    assert [len(p) for p in pts] == [M] * (sent["steps"] + 1)
    # float32 on the wire: equal to what was sent to ~1e-7 relative
    np.testing.assert_allclose(np.array(pts[-1]), sent["particles"][-1], rtol=1e-6, atol=1e-9)


def test_logged_volts_equal_the_readings(run):
    _, sent, r = run
    rows = sorted(r.rows[rs.VOLTS], key=lambda row: row.step)
    np.testing.assert_array_equal([row.values["Scalars:scalars"][0] for row in rows], sent["readings"])
    sat = [row.values["Scalars:scalars"][0] for row in r.rows[rs.SATURATED]]
    assert set(sat) <= {0.0, 1.0} and len(sat) == sent["steps"]


def test_sim_time_is_a_duration_that_never_runs_backwards(run):
    _, _, r = run
    t = [row.sim_time_s for row in r.rows[rs.VOLTS]]
    assert t[0] > 0 and all(b > a for a, b in zip(t, t[1:]))


def test_static_geometry_names_every_object(run):
    scene, _, r = run
    for obj in scene.objects:
        assert f"world/objects/{obj.name}" in r.static, sorted(r.static)
    sph = r.static["world/objects/target"]
    np.testing.assert_allclose(sph["Ellipsoids3D:centers"][0], scene.objects[0].position_m, atol=1e-7)
    np.testing.assert_allclose(sph["Ellipsoids3D:half_sizes"][0], [scene.objects[0].radius_m] * 3, rtol=1e-6)
    cyl = r.static["world/objects/post"]
    # a cylinder spans the water column: length = depth, centred at mid-depth
    assert cyl["Cylinders3D:lengths"][0] == pytest.approx(scene.water_depth_m, rel=1e-6)
    assert cyl["Cylinders3D:centers"][0][2] == pytest.approx(-scene.water_depth_m / 2, rel=1e-6)
    assert r.static["world/tank/boxes"]["Boxes3D:labels"] == ["water"]


def test_carriage_and_electrodes_follow_the_moves(run):
    scene, sent, r = run
    tr = r.column(rs.CARRIAGE, "Transform3D:translation")
    np.testing.assert_allclose(np.array(tr)[:, 0, :2], np.array(sent["carriages"]), atol=1e-7)
    tips = np.array(r.column(rs.ELECTRODES, "Points3D:positions")[-1])
    # the cross: emitters on the carriage x axis, sensors on its y axis, 51 mm apart, 50 mm deep
    c = sent["carriages"][-1]
    np.testing.assert_allclose(tips[:, 2], -scene.electrodes.depth_m, atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(tips[0] - tips[1]), 0.051, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(tips[2] - tips[3]), 0.051, atol=1e-6)
    np.testing.assert_allclose(tips[:, :2].mean(0), c, atol=1e-7)


def test_options_choice_votes_and_path(run):
    _, sent, r = run
    opts = r.column(rs.OPTIONS, "Points2D:positions")
    assert [len(o) for o in opts] == [16] * len(sent["options"])
    labels = r.column(rs.OPTIONS, "Points2D:labels")
    for lab, (_, _, v) in zip(labels, sent["options"]):
        assert [int(s) for s in lab] == list(v)
    choice = np.array([c[0] for c in r.column(rs.CHOICE, "Points2D:positions")])
    np.testing.assert_allclose(choice, [o[c] for o, c, _ in sent["options"]], atol=1e-7)
    strips = r.column(rs.PATH, "LineStrips2D:strips")
    np.testing.assert_allclose(np.array(strips[-1][0]), sent["path"], atol=1e-7)


def test_truth_and_image_are_static_and_kept_apart(run):
    scene, _, r = run
    assert rs.TRUTH not in r.rows and rs.TRUTH in r.static
    np.testing.assert_allclose(r.static[rs.TRUTH]["Points2D:positions"][0], scene.truth_xy_m, atol=1e-7)
    assert not any(e.startswith("truth") for e in r.rows)
    assert rs.IMAGE_AVE in r.static and rs.IMAGE_VAR in r.static
    assert r.n_blueprints == 1


def test_the_file_carries_the_default_layout(tmp_path):
    """One blueprint, the default layout's: its views by name."""
    scene = make_scene(sphere("target", material="delrin"))
    path = tmp_path / "layout.rrd"
    open_recording(rrd=path, blueprint=rs.default_blueprint(scene)).disconnect()
    bp = read_blueprint(path)
    names = {n for comps in bp.values() for n in comps.get("ViewBlueprint:display_name") or []}
    assert {"Tank", "Belief and path (top view)", "Electric image ave"} <= names, names


def test_random_walk_has_no_votes(tmp_path):
    scene = make_scene(sphere("target", material="delrin"))
    path = tmp_path / "rw.rrd"
    rec = RerunRecorder(open_recording(rrd=path), owns_stream=True, live=False)
    drive(rec, scene, np.random.default_rng(0), n_steps=3, votes=False)
    rec.close()
    r = read_rrd(path)
    assert len(r.rows[rs.OPTIONS]) == 2
    assert all(row.values.get("Points2D:labels") is None for row in r.rows[rs.OPTIONS])


def test_styles_are_static_and_steps_carry_only_data(run):
    _, _, r = run
    assert r.static[rs.PARTICLES]["Points2D:colors"] and r.static[rs.PARTICLES]["Points2D:radii"]
    assert all(set(row.values) == {"Points2D:positions"} for row in r.rows[rs.PARTICLES])
    assert r.static[rs.ELECTRODES]["Points3D:labels"] == ["emitter_pos", "emitter_neg", "sensor_a", "sensor_b"]


def test_batched_rows_reach_the_file_every_64_steps(tmp_path):
    """A long run in batched mode is not held in memory to the end."""
    scene = make_scene(sphere("target", material="delrin"))
    rec = RerunRecorder(open_recording(rrd=tmp_path / "long.rrd"), owns_stream=True, live=False)
    rec.flush_every = 16
    drive(rec, scene, np.random.default_rng(1), n_steps=20)
    kept = {s for (steps, _, _) in rec._rows._rows.values() for s in steps}
    assert kept and min(kept) >= 16        # steps 0..15 went out already
    rec.close()
    assert sorted(read_rrd(tmp_path / "long.rrd").steps(rs.VOLTS)) == list(range(1, 21))
