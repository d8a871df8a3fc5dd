"""The field sensor in sensordata is the field solver, at the sites and objects of the MjData."""

from dataclasses import replace

import mujoco
import numpy as np
import pytest

from electrolocation.twin.field import FieldModel
from electrolocation.models.scene import load_scene
from electrolocation.twin.sim import Twin


@pytest.fixture
def six():
    twin = Twin(load_scene("global-six-cylinders"), start_xy_m=[0.021, -0.013])
    yield twin
    twin.close()


def test_sensordata_equals_the_field_solver_at_the_sites(six):
    six.move_to([0.034, 0.027])
    signal, output = six.sense()
    d = six.data
    sid = [mujoco.mj_name2id(six.model, mujoco.mjtObj.mjOBJ_SITE, n)
           for n in ("emitter_pos", "emitter_neg", "sensor_a", "sensor_b")]
    centres = np.array([d.xpos[mujoco.mj_name2id(six.model, mujoco.mjtObj.mjOBJ_BODY, "object/" + o.name)]
                        for o in six.scene.objects])
    field = FieldModel(six.scene)   # a fresh solver, fed from MjData by hand
    expect = field.site_signal_v(*(d.site_xpos[i] for i in sid), centres)
    assert signal != 0.0
    assert signal == pytest.approx(expect, rel=1e-12, abs=0)
    # the same number the model-based image uses, from the carriage position alone
    assert signal == pytest.approx(field.carriage_signal_v(six.position()[None])[0], rel=1e-9)
    gain, rail = six.scene.amplifier.gain, six.scene.amplifier.rail_v
    assert output == pytest.approx(float(np.clip(gain * signal, -rail, rail)))
    sens = mujoco.mj_name2id(six.model, mujoco.mjtObj.mjOBJ_SENSOR, "field_signal")
    assert d.sensordata[six.model.sensor_adr[sens]] == signal


def test_the_sensor_sums_every_object(six):
    """Superposition: the six-cylinder reading is the sum of six one-cylinder scenes."""
    six.move_to([-0.015, 0.044])
    total = six.sense()[0]
    parts = 0.0
    for o in six.scene.objects:
        one = Twin(replace(six.scene, objects=(o,)), start_xy_m=six.position())
        try:
            parts += one.sense()[0]
        finally:
            one.close()
    assert total == pytest.approx(parts, rel=1e-9)


def test_sphere_on_the_sensor_midline_reads_zero():
    """Symmetry (Fig. 3): a sphere on the emitters' bisector, or on the sensors' mid-line, reads 0."""
    twin = Twin(load_scene("small-steel-fresh"), start_xy_m=[0.0, 0.018])
    try:
        assert twin.sense()[0] == pytest.approx(0.0, abs=1e-15)
        twin.move_to([0.018, 0.0])
        x = twin.position()
        # the carriage is off the mid-line by its residual error only: reading ~ 0 by symmetry
        s = twin.sense()[0]
        ref = twin.field.carriage_signal_v(np.array([[0.018, 0.018]]))[0]
        assert abs(s) < 1e-3 * abs(ref), (s, ref, x)
    finally:
        twin.close()


def test_one_dispatcher_serves_several_twins():
    a = Twin(load_scene("small-steel-fresh"), start_xy_m=[0.012, 0.015])
    b = Twin(load_scene("large-delrin-fresh"), start_xy_m=[0.012, 0.015])
    try:
        fa = FieldModel(a.scene).carriage_signal_v(np.array([[0.012, 0.015]]))[0]
        fb = FieldModel(b.scene).carriage_signal_v(np.array([[0.012, 0.015]]))[0]
        assert fa > 0 > fb      # a conductor and an insulator image with opposite signs (Eq. 1)
        for _ in range(2):      # interleaved calls: each model gets its own scene
            assert a.sense()[0] == pytest.approx(fa, rel=1e-12)
            assert b.sense()[0] == pytest.approx(fb, rel=1e-12)
        a.sensors_every_step = b.sensors_every_step = True
        a.step(3)
        b.step(3)
        assert a.data.sensordata[0] == pytest.approx(fa, rel=1e-6)
        assert b.data.sensordata[0] == pytest.approx(fb, rel=1e-6)
    finally:
        a.close()
        b.close()
    assert mujoco.get_mjcb_sensor() is None   # the process callback is given back


def test_sensors_are_not_evaluated_while_stepping_by_default(six):
    six.sense()
    before = six.data.sensordata.copy()
    six.move_to([0.05, 0.05])
    assert np.array_equal(six.data.sensordata[:2], before[:2])   # stale until sense()
    assert six.sense()[0] != before[0]
