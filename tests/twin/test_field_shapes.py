"""Ellipsoid and mesh targets against closed forms."""

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from tests.helpers import BASE, make_scene, sphere
from electrolocation.twin.field import FieldModel, depolarisation_factors, polarisation_tensor
from electrolocation.models.scene import load_scene, mesh_ellipsoid, parse_scene


def scene_with(obj_toml):
    return parse_scene(BASE.format(name="t", water=160, gain=5e4, images="false", task="target", imperfect="false") + obj_toml)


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


# ----------------------------------------------------------------- vertical columns, in depth

def _column_by_quad(scene, carriage_xy, obj, *, images: bool) -> float:
    """The column's differential reading by scipy's adaptive quadrature, written out here from
    the physics: point emitters (+ their surface/floor mirrors), a line of horizontal dipoles of
    density chi2 a^2 E_h(z) / 2 on the axis over the water depth (+ its mirrors)."""
    from scipy.integrate import quad

    from electrolocation.twin.field import contrast_cylinder, emitter_current_a
    d, el = scene.water_depth_m, scene.electrodes
    k = emitter_current_a(scene) / (4 * np.pi * scene.water_conductivity_s_per_m)
    cx, cy = carriage_xy
    z_e = -el.depth_m
    emitters = [((cx + el.emitter_spacing_m / 2, cy, z_e), 1.0), ((cx - el.emitter_spacing_m / 2, cy, z_e), -1.0)]
    if images:
        emitters = [((x, y, z), s) for (x, y, z0), s in emitters for z in (z0, -z0, -2 * d - z0)]
    ax, ay = obj.position_m[:2]
    strength = contrast_cylinder(obj.conductivity_s_per_m, scene.water_conductivity_s_per_m) * obj.radius_m ** 2

    def e_h(z):
        ex = ey = 0.0
        for (x, y, zz), s in emitters:
            r = np.sqrt((ax - x) ** 2 + (ay - y) ** 2 + (z - zz) ** 2)
            ex += s * k * (ax - x) / r ** 3
            ey += s * k * (ay - y) / r ** 3
        return ex, ey

    def phi(sx, sy, sz):
        def f(z, z_line):
            qx, qy = e_h(z)
            dx, dy = sx - ax, sy - ay
            return 0.5 * strength * (qx * dx + qy * dy) / (dx * dx + dy * dy + (sz - z_line) ** 2) ** 1.5
        total = 0.0
        mirrors = [lambda z: z] + ([lambda z: -z, lambda z: -2 * d - z] if images else [])
        for m in mirrors:
            for lo, hi in ((-d, z_e), (z_e, 0.0)):
                total += quad(lambda z: f(z, m(z)), lo, hi, epsabs=0, epsrel=1e-11, limit=400)[0]
        return total

    return phi(cx, cy + el.sensor_spacing_m / 2, z_e) - phi(cx, cy - el.sensor_spacing_m / 2, z_e)


@pytest.mark.parametrize("images", [False, True])
@pytest.mark.parametrize("x,y,carriage", [(-52, 38, (-30, 20)), (31, 63, (20, 40)), (8, 4, (0, 0)),
                                          (64, -18, (10, -50)), (-70, -27, (60, 60))])
def test_a_column_reading_equals_an_independent_depth_quadrature(images, x, y, carriage):
    from tests.helpers import cylinder
    scene = make_scene(cylinder("c", x=x, y=y, d=12.7, material="440C"), images="true" if images else "false")
    got = float(FieldModel(scene).carriage_signal_v(np.array([carriage]) * 1e-3)[0])
    want = _column_by_quad(scene, np.array(carriage) * 1e-3, scene.objects[0], images=images)
    assert got == pytest.approx(want, rel=1e-5, abs=1e-15)


def test_the_depth_resolved_column_reads_less_than_the_2d_form_over_the_map():
    """The 2-D dipole with E_h at the electrode depth, uniform down the column, overstates it:
    the point emitters' field falls off above and below their depth and the column ends at the
    surface and the floor. Over the six-cylinder map, where the 2-D reading is over a tenth of
    its peak, the depth-resolved one is 0.15-0.9 of it, a median of about 0.5; never more."""
    from electrolocation.twin.field import contrast_cylinder
    scene = load_scene("global-six-cylinders")
    fm = FieldModel(scene)
    xy = np.random.default_rng(0).uniform(-0.1, 0.1, (400, 2))
    el = scene.electrodes
    for obj in scene.objects[:3]:
        single = FieldModel(replace(scene, objects=(obj,)))
        got = single.carriage_signal_v(xy)
        # the old 2-D form, written out: E_h at the electrode depth, chi2 a^2 E_h . r_h / r_h^2
        c = np.column_stack([xy, np.zeros(len(xy))])                 # carriage centres, at the surface
        q = np.column_stack([np.full(len(xy), obj.position_m[0]), np.full(len(xy), obj.position_m[1]),
                             np.full(len(xy), -el.depth_m)])
        e = fm.field(q[:, None, :], (c + fm.offsets_m["emitter_pos"])[:, None, :],
                     (c + fm.offsets_m["emitter_neg"])[:, None, :])[:, 0]
        chi = contrast_cylinder(obj.conductivity_s_per_m, scene.water_conductivity_s_per_m) * obj.radius_m ** 2
        two_d = np.zeros(len(xy))
        for key, sign in (("sensor_a", 1.0), ("sensor_b", -1.0)):
            rh = (c + fm.offsets_m[key])[:, :2] - q[:, :2]
            two_d += sign * chi * (e[:, :2] * rh).sum(1) / (rh ** 2).sum(1)
        # poses with an electrode inside the column (or touching it) are not poses at all
        clear = np.ones(len(xy), bool)
        for key in ("emitter_pos", "emitter_neg", "sensor_a", "sensor_b"):
            clear &= np.hypot(*((c + fm.offsets_m[key])[:, :2] - q[:, :2]).T) > obj.radius_m + 2e-3
        two_d = np.where(clear, two_d, 0.0)
        big = np.abs(two_d) > 0.1 * np.abs(two_d).max()
        ratio = got[big] / two_d[big]
        assert np.all(ratio > 0.05) and np.all(ratio < 1.0) and np.median(ratio) < 0.9, (obj.name, ratio.min(),
                                                                                         ratio.max())
