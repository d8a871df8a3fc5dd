"""The recorder on the MuJoCo twin: geometry from the model, the real carriage pose."""

import numpy as np
import pytest

from tests.helpers import cylinder, make_scene, sphere
from tests.rrd_read import read_rrd
from electrolocation.lab import rerun_scene as rs
from electrolocation.lab.recording import RerunRecorder, open_recording

mujoco = pytest.importorskip("mujoco")
from electrolocation.twin.backend import TwinBackend  # noqa: E402


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    scene = make_scene(sphere("ball", x=20, y=-10, material="440C"), cylinder("rod", x=-35, y=25, material="pvc"))
    backend = TwinBackend(scene, np.random.default_rng(0))
    path = tmp_path_factory.mktemp("twin") / "twin.rrd"
    rec = RerunRecorder(open_recording(rrd=path), owns_stream=True, live=False)
    rec.set_time(0, 0.0)
    rec.scene(scene, backend)
    reached, tips = [], []
    for k, target in enumerate(([0.010, 0.020], [-0.015, 0.005]), start=1):
        here = backend.move_to(target)
        rec.set_time(k, backend.clock_s)
        rec.carriage(here, backend)
        reached.append(here)
        tips.append(backend.twin.electrode_positions_m())
    rec.close()
    backend.close()
    return scene, read_rrd(path), np.array(reached), tips


def test_geometry_comes_from_the_model_and_names_every_object(recorded):
    scene, r, _, _ = recorded
    for obj in scene.objects:
        assert f"world/objects/{obj.name}" in r.static
    ball = r.static["world/objects/ball"]
    np.testing.assert_allclose(ball["Ellipsoids3D:centers"][0], scene.objects[0].position_m, atol=1e-6)
    np.testing.assert_allclose(ball["Ellipsoids3D:half_sizes"][0], [scene.objects[0].radius_m] * 3, rtol=1e-6)
    rod = r.static["world/objects/rod"]
    np.testing.assert_allclose(rod["Cylinders3D:centers"][0][:2], scene.objects[1].position_m[:2], atol=1e-6)
    assert rod["Cylinders3D:lengths"][0] == pytest.approx(scene.water_depth_m, rel=1e-5)
    # the tank's water box spans the tank and the water column
    tank = r.static["world/tank/boxes"]
    water = tank["Boxes3D:labels"].index("tank/water")   # labels are the MuJoCo geom names
    np.testing.assert_allclose(tank["Boxes3D:half_sizes"][water],
                               [scene.tank_size_m[0] / 2, scene.tank_size_m[1] / 2, scene.water_depth_m / 2],
                               rtol=1e-5)


def test_carriage_pose_and_tips_are_the_twins(recorded):
    scene, r, reached, tips = recorded
    tr = np.array([row.values["Transform3D:translation"][0] for row in r.rows[rs.CARRIAGE]])
    # the carriage body is the breadboard, above the centre of the electrode cross
    np.testing.assert_allclose(tr[:, :2], reached, atol=1e-6)
    logged = [np.array(row.values["Points3D:positions"]) for row in r.rows[rs.ELECTRODES]]
    off = scene.electrodes.offsets_m()
    for got, want, here in zip(logged, tips, reached):
        # the sites of the twin, where the carriage really is: its centre plus the cross's offsets
        expect = np.array([np.r_[here, 0.0] + off[n] for n in rs.ELECTRODE_ORDER])
        np.testing.assert_allclose(got, expect, atol=1e-6)
        # and the twin's own site positions (from the start of its last step: within a step's travel)
        np.testing.assert_allclose(got, np.array([want[n] for n in rs.ELECTRODE_ORDER]), atol=2e-5)


def test_moving_parts_are_drawn_in_their_body_frames(recorded):
    _, r, _, _ = recorded
    assert "world/carriage/boxes" in r.static        # the breadboard, fixed to the carriage
    moving = [e for e in r.rows if e.startswith("world/gantry/")]
    assert moving, "the gantry slides should move too"
    for e in moving:
        assert all("Transform3D:translation" in row.values for row in r.rows[e])


def test_twin_mesh_target_is_drawn_where_its_ellipsoid_is(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    from electrolocation.models.scene import load_scene
    scene = load_scene("capsule-steel-fresh").as_ideal()   # the target where the scene puts it
    backend = TwinBackend(scene, np.random.default_rng(0))
    rec = RerunRecorder(open_recording(rrd=tmp_path / "mesh.rrd"), owns_stream=True, live=False)
    rec.scene(scene, backend)
    rec.close()
    backend.close()
    r = read_rrd(tmp_path / "mesh.rrd")
    obj = scene.objects[0]
    mesh_entity = [e for e in r.static if e.startswith("world/objects/target") and "Mesh3D:vertex_positions" in r.static[e]]
    assert len(mesh_entity) == 1, sorted(r.static)
    m = r.static[mesh_entity[0]]
    mesh = trimesh.Trimesh(np.array(m["Mesh3D:vertex_positions"]), np.array(m["Mesh3D:triangle_indices"]), process=False)
    # same closed form as the scene-description drawing: I = V/5 R diag(b^2+c^2, ...) R^T
    a, b, c = obj.semi_axes_m
    rot = obj.rotation_matrix
    expected = rot @ np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) @ rot.T * mesh.volume / 5
    np.testing.assert_allclose(mesh.center_mass, obj.position_m, atol=5e-5)
    np.testing.assert_allclose(mesh.moment_inertia, expected, atol=2e-3 * np.abs(expected).max())
