"""Scenes of many objects on the MuJoCo twin: a group's objects on one static body, the 10,000-
pebble bed compiling and running without a MuJoCo warning, the sensor reading the field model's sum."""

import numpy as np
import pytest

from electrolocation.models.scene import load_scene
from electrolocation.twin import mjcf
from electrolocation.twin.field import FieldModel
from electrolocation.twin.sim import Twin


@pytest.fixture(scope="module")
def gravel():
    return load_scene("gravel-10000-large-steel-fresh")


def test_the_gravel_bed_builds_runs_and_senses_without_warnings(gravel):
    twin = Twin(gravel, start_xy_m=[0.02, -0.01])
    try:
        m = twin.model
        assert m.nbody < 20                      # one static body for the 10,000 pebbles, not 10,000
        body = mujoco_id(m, "body", mjcf.GROUP_PREFIX + "gravel")
        geoms = [mujoco_id(m, "geom", mjcf.object_body_name(o.name)) for o in gravel.objects[1:]]
        assert all(int(m.geom_bodyid[g]) == body for g in geoms)
        assert all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 for g in geoms)
        twin.move_to([0.03, 0.0])
        signal, _ = twin.sense()
        assert twin.warnings() == {}
        # the sensor's centres are the scene's, and its value the field model's sum over all objects
        assert np.allclose(twin.object_centres_m(), np.array([o.position_m for o in gravel.objects]), atol=1e-12)
        here = twin.position()
        direct = FieldModel(gravel).carriage_signal_v(here[None])[0]
        assert signal == pytest.approx(direct, rel=1e-6, abs=1e-15)
    finally:
        twin.close()


def mujoco_id(m, kind, name):
    import mujoco
    i = mujoco.mj_name2id(m, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), name)
    assert i >= 0, name
    return i


def test_a_small_group_still_gets_no_stands_and_shared_materials():
    scene = load_scene("clutter-20-large-delrin-fresh")
    m = mjcf.build_model(scene)
    import mujoco
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)]
    assert "object/target/stand" in names and not any(n.startswith("object/stone") and n.endswith("/stand")
                                                      for n in names)
    mats = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_MATERIAL, i) for i in range(m.nmat)]
    assert sum(n.startswith("clutter/stone/") for n in mats) == 2
