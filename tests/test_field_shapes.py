"""Ellipsoid and mesh targets against closed forms."""

import numpy as np
import pytest
import trimesh

from tests.helpers import BASE, sphere
from electrolocation.twin.field import FieldModel, depolarisation_factors, polarisation_tensor
from electrolocation.models.scene import load_scene, mesh_ellipsoid, parse_scene


def scene_with(obj_toml):
    return parse_scene(BASE.format(name="t", water=160, gain=5e4, images="false", task="target") + obj_toml)


def ellipsoid(a, b, c, euler=(0, 0, 0), cond=1e8, z=-80.0):
    return f"""
[[objects]]
name = "e"
shape = "ellipsoid"
conductivity_us_per_cm = {cond}
semi_axes_mm = [{a}, {b}, {c}]
euler_deg = [{euler[0]}, {euler[1]}, {euler[2]}]
position_mm = [0, 0, {z}]
"""


def test_depolarisation_factors_closed_forms():
    np.testing.assert_allclose(depolarisation_factors([1, 1, 1]), [1 / 3] * 3, rtol=1e-12)
    lf = depolarisation_factors([3.0, 1.2, 0.7])
    assert lf.sum() == pytest.approx(1.0, rel=1e-12)
    assert lf[0] < lf[1] < lf[2]  # the longest axis depolarises least
    # prolate spheroid, a > b = c: L_a = (1 - e^2)/e^3 (artanh e - e), e = sqrt(1 - b^2/a^2)
    a, b = 2.0, 1.0
    e = np.sqrt(1 - b**2 / a**2)
    la = (1 - e**2) / e**3 * (np.arctanh(e) - e)
    assert depolarisation_factors([a, b, b])[0] == pytest.approx(la, rel=1e-10)


def test_equal_axes_ellipsoid_is_eq1_sphere():
    carriage = np.array([[0.012, -0.019], [-0.03, 0.022], [0.041, 0.035]])
    e = FieldModel(scene_with(ellipsoid(10, 10, 10))).carriage_signal_v(carriage)
    s = FieldModel(scene_with(sphere(d=20, z=-80, cond=1e8))).carriage_signal_v(carriage)
    np.testing.assert_allclose(e, s, rtol=1e-10)


def test_rotating_an_ellipsoid_rotates_its_tensor():
    sw = 0.016
    sc = scene_with(ellipsoid(12, 5, 4, euler=(0, 0, 90)))
    a = polarisation_tensor(sc.target, sw)
    sc0 = scene_with(ellipsoid(5, 12, 4))
    np.testing.assert_allclose(a, polarisation_tensor(sc0.target, sw), rtol=1e-9, atol=1e-18)


def test_mesh_of_a_box_gives_the_inertia_equivalent_ellipsoid(tmp_path):
    # a solid box with sides 2x, 2y, 2z: I_x = V (y^2 + z^2) / 3 -> a_x^2 = 5 x^2 / 3
    path = tmp_path / "box.stl"
    trimesh.creation.box(extents=[20.0, 10.0, 6.0]).export(path)
    semi, _ = mesh_ellipsoid(str(path), scale_m=1e-3)
    expect = np.sqrt(5.0 / 3.0) * np.array([10.0, 5.0, 3.0]) * 1e-3
    np.testing.assert_allclose(sorted(semi), sorted(expect), rtol=1e-9)


def test_mesh_sphere_matches_eq1(tmp_path):
    path = tmp_path / "ball.stl"
    trimesh.creation.icosphere(subdivisions=4, radius=10.0).export(path)
    mesh_obj = f"""
[[objects]]
name = "m"
shape = "mesh"
mesh = "{path}"
conductivity_us_per_cm = 1e8
position_mm = [0, 0, -80]
"""
    carriage = np.array([[0.012, -0.019], [-0.03, 0.022]])
    m = FieldModel(scene_with(mesh_obj)).carriage_signal_v(carriage)
    s = FieldModel(scene_with(sphere(d=20, z=-80, cond=1e8))).carriage_signal_v(carriage)
    np.testing.assert_allclose(m, s, rtol=0.01)  # the icosphere is slightly smaller than its sphere


def test_builtin_mesh_scene_breaks_the_fourfold_symmetry():
    sc = load_scene("capsule-steel-fresh")
    fm = FieldModel(sc)
    # a sphere on the emitter axis reads zero; a yawed capsule there does not
    v = fm.sensor_frame_signal_v(np.array([[0.02, 0.0]]))[0]
    assert abs(sc.amplifier.gain * v) > 0.5


def test_bad_mesh_file_is_named(tmp_path):
    from electrolocation.models.scene import SceneError
    bad = tmp_path / "bad.stl"
    bad.write_text("not a mesh")
    obj = f'\n[[objects]]\nname = "m"\nshape = "mesh"\nmesh = "{bad}"\nmaterial = "440C"\nposition_mm = [0, 0, -80]\n'
    with pytest.raises(SceneError, match="bad.stl"):
        scene_with(obj)
