"""The assembled MuJoCo scenes: compile clean, every element named, geometry from the scene."""

import mujoco
import numpy as np
import pytest

from electrolocation.twin import mjcf
from electrolocation.models.scene import builtin_scenes, load_scene
from electrolocation.twin.sim import Twin

SCENES = sorted(builtin_scenes())


def _bem(name):
    sc = load_scene(name)
    return sc.field_model == "exact" and "bem" in (sc.field_shapes, sc.field_spheres, sc.field_columns)


# a scene read by the boundary-element solve (the unknown capsules) sets up its solver and builds its
# carriage table when its twin is made: minutes from a fresh clone (no cache), so its run is slow-marked
RUN_SCENES = [pytest.param(n, marks=pytest.mark.slow) if _bem(n) else n for n in SCENES]

# every element type a scene may hold, with its count attribute on MjModel
_NAMED = [(mujoco.mjtObj.mjOBJ_BODY, "nbody"), (mujoco.mjtObj.mjOBJ_JOINT, "njnt"),
          (mujoco.mjtObj.mjOBJ_GEOM, "ngeom"), (mujoco.mjtObj.mjOBJ_SITE, "nsite"),
          (mujoco.mjtObj.mjOBJ_CAMERA, "ncam"), (mujoco.mjtObj.mjOBJ_LIGHT, "nlight"),
          (mujoco.mjtObj.mjOBJ_MATERIAL, "nmat"), (mujoco.mjtObj.mjOBJ_MESH, "nmesh"),
          (mujoco.mjtObj.mjOBJ_TEXTURE, "ntex"), (mujoco.mjtObj.mjOBJ_TENDON, "ntendon"),
          (mujoco.mjtObj.mjOBJ_ACTUATOR, "nu"), (mujoco.mjtObj.mjOBJ_SENSOR, "nsensor"),
          (mujoco.mjtObj.mjOBJ_KEY, "nkey")]


@pytest.mark.parametrize("name", RUN_SCENES)
def test_scene_compiles_and_runs_without_warnings(name):
    twin = Twin(load_scene(name))
    try:
        twin.move_to(twin.position() + [0.004, -0.003])
        twin.hold(0.1)
        twin.sense()
        assert twin.warnings() == {}, twin.warnings()
    finally:
        twin.close()


@pytest.mark.parametrize("name", SCENES)
def test_every_element_is_named(name):
    m = mjcf.build_model(load_scene(name))
    unnamed = []
    for objtype, count in _NAMED:
        names = [mujoco.mj_id2name(m, objtype, i) for i in range(getattr(m, count))]
        unnamed += [f"{objtype.name}[{i}]" for i, n in enumerate(names) if not n]
        assert len(set(names)) == len(names), f"{objtype.name}: duplicate names"
    assert not unnamed, unnamed


def test_objects_and_electrodes_sit_where_the_scene_says():
    scene = load_scene("global-six-cylinders")
    twin = Twin(scene, start_xy_m=[0.012, -0.031])
    try:
        for o in scene.objects:
            bid = mujoco.mj_name2id(twin.model, mujoco.mjtObj.mjOBJ_BODY, "object/" + o.name)
            assert bid > 0, o.name
            np.testing.assert_allclose(twin.data.xpos[bid][:2], o.position_m[:2], atol=1e-12)
            gid = mujoco.mj_name2id(twin.model, mujoco.mjtObj.mjOBJ_GEOM, "object/" + o.name)
            assert twin.model.geom_size[gid][0] == pytest.approx(o.radius_m)
            # a vertical cylinder spans the water column
            assert twin.model.geom_size[gid][1] == pytest.approx(scene.water_depth_m / 2)
        tips = twin.electrode_positions_m()
        for k, off in scene.electrodes.offsets_m().items():
            np.testing.assert_allclose(tips[k], np.array([0.012, -0.031, 0.0]) + off, atol=1e-12)
    finally:
        twin.close()


def test_electrodes_follow_the_scene_and_tank_refits():
    base = load_scene("small-steel-fresh")
    from dataclasses import replace
    el = replace(base.electrodes, depth_m=0.040, sensor_spacing_m=0.060)
    scene = replace(base, electrodes=el, water_depth_m=0.120)
    spec = mjcf.build_spec(scene)
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "sensor_a")
    np.testing.assert_allclose(d.site_xpos[sid], [0.0, 0.030, -0.040], atol=1e-12)
    water = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "tank/water")
    # water from -0.120 to 0
    assert d.geom_xpos[water][2] - m.geom_size[water][2] == pytest.approx(-0.120)
    assert d.geom_xpos[water][2] + m.geom_size[water][2] == pytest.approx(0.0, abs=1e-12)


def test_a_scene_beyond_the_slides_is_refused():
    scene = load_scene("global-six-cylinders")
    from dataclasses import replace
    from electrolocation.models.scene import ImageGrid
    wide = replace(scene, image_grid=ImageGrid(half_width_m=0.30, step_m=0.01))
    with pytest.raises(ValueError, match="travels"):
        mjcf.build_spec(wide)


def test_crowded_scene_has_the_objects_asked_for():
    scene = mjcf.crowded_scene(load_scene("global-six-cylinders"), 200)
    assert len(scene.objects) == 200
    assert len({o.name for o in scene.objects}) == 200
    m = mjcf.build_model(scene)
    assert sum(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i).startswith("object/")
               for i in range(m.nbody)) == 200


def test_mesh_target_is_the_stl_where_the_scene_puts_it():
    """capsule_30x12mm.stl, laid along x and yawed 30 degrees: 15 mm half-length along
    (cos 30, sin 30, 0), 6 mm radius across, centre at the scene position."""
    scene = load_scene("capsule-steel-fresh")
    m = mjcf.build_model(scene)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object/target")
    assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
    mid = m.geom_dataid[g]
    v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
    world = v @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
    c = np.array(scene.target.position_m)
    along = np.array([np.cos(np.pi / 6), np.sin(np.pi / 6), 0.0])
    across = np.array([-np.sin(np.pi / 6), np.cos(np.pi / 6), 0.0])
    rel = world - c
    assert np.max(rel @ along) == pytest.approx(0.015, abs=3e-4)
    assert np.min(rel @ along) == pytest.approx(-0.015, abs=3e-4)
    assert np.max(np.abs(rel @ across)) == pytest.approx(0.006, abs=3e-4)
    assert np.max(np.abs(rel[:, 2])) == pytest.approx(0.006, abs=3e-4)
