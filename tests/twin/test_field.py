import numpy as np
import pytest

from tests.helpers import cylinder, make_scene, sphere
from electrolocation.twin.field import FieldModel, contrast_cylinder, contrast_sphere, emitter_current_a

STEEL, DELRIN = "440C", "delrin"


def signal(scene, carriage_xy_mm):
    return FieldModel(scene).carriage_signal_v(np.asarray(carriage_xy_mm, float) * 1e-3)


def test_contrast_limits():
    sw = 0.016
    assert contrast_sphere(1e12, sw) == pytest.approx(1.0, abs=1e-9)
    assert contrast_sphere(0.0, sw) == pytest.approx(-0.5)
    assert contrast_sphere(sw, sw) == 0.0
    assert contrast_cylinder(1e12, sw) == pytest.approx(1.0, abs=1e-9)
    assert contrast_cylinder(0.0, sw) == pytest.approx(-1.0)


@pytest.mark.parametrize("images", ["false", "true"])
def test_zero_on_symmetry_axes(images):
    # a sphere anywhere on either axis of the electrode cross gives no differential reading
    rng = np.random.default_rng(1)
    for axis in (0, 1):
        for _ in range(5):
            pos = [0.0, 0.0]
            pos[axis] = float(rng.uniform(-50, 50))
            sc = make_scene(sphere(x=pos[0], y=pos[1], material=STEEL), images=images)
            ref = abs(signal(make_scene(sphere(x=20, y=20, material=STEEL), images=images), [[0, 0]])[0])
            assert abs(signal(sc, [[0, 0]])[0]) < 1e-9 * ref


def test_conductor_insulator_sign_flip_and_ratio():
    carriage = [[-12.0, -17.0], [5.0, 9.0], [30.0, -22.0]]
    steel = signal(make_scene(sphere(material=STEEL)), carriage)
    delrin = signal(make_scene(sphere(material=DELRIN)), carriage)
    assert np.all(np.sign(steel) == -np.sign(delrin))
    # chi = +1 vs -1/2 (up to the finite steel conductivity)
    np.testing.assert_allclose(delrin / steel, -0.5, rtol=1e-5)


def test_sphere_scales_with_a_cubed_and_chi():
    carriage = [[-12.0, -17.0], [25.0, 31.0]]
    s10 = signal(make_scene(sphere(d=10, cond=1e6)), carriage)
    s20 = signal(make_scene(sphere(d=20, cond=1e6)), carriage)
    np.testing.assert_allclose(s20 / s10, 8.0, rtol=1e-9)
    chi_half = signal(make_scene(sphere(d=10, cond=160 * 4)), carriage)  # chi = (4-1)/(4+2) = 1/2
    np.testing.assert_allclose(chi_half / s10, 0.5 / contrast_sphere(1e2, 0.016), rtol=1e-9)


def test_cylinder_scales_with_a_squared():
    carriage = [[-32.0, -17.0], [45.0, 31.0]]
    s10 = signal(make_scene(cylinder(d=10, material="aluminium")), carriage)
    s20 = signal(make_scene(cylinder(d=20, material="aluminium")), carriage)
    np.testing.assert_allclose(s20 / s10, 4.0, rtol=1e-9)
    ins = signal(make_scene(cylinder(d=10, material="pvc")), carriage)
    np.testing.assert_allclose(ins / s10, -1.0, rtol=1e-6)


def test_superposition():
    a = sphere("a", x=-30, y=20, material=STEEL)
    b = cylinder("b", x=35, y=-25, d=15, material=DELRIN)
    carriage = np.random.default_rng(2).uniform(-50, 50, size=(20, 2))
    both = signal(make_scene(a, b), carriage)
    np.testing.assert_allclose(both, signal(make_scene(a), carriage) + signal(make_scene(b), carriage), rtol=1e-12)


@pytest.mark.parametrize("images", ["false", "true"])
def test_field_is_minus_grad_phi(images):
    fm = FieldModel(make_scene(sphere(material=STEEL), images=images))
    ep, en = np.array([0.0255, 0.0, -0.05]), np.array([-0.0255, 0.0, -0.05])
    pts = np.array([[0.01, 0.02, -0.07], [-0.03, 0.005, -0.09], [0.05, -0.04, -0.02]])
    h = 1e-6
    grad = np.zeros_like(pts)
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        grad[:, k] = (fm.potential(pts + d, ep, en) - fm.potential(pts - d, ep, en)) / (2 * h)
    np.testing.assert_allclose(fm.field(pts, ep, en), -grad, rtol=1e-6)


def test_potential_of_point_sources_closed_form():
    sc = make_scene(sphere(material=STEEL))
    fm = FieldModel(sc)
    ep, en = np.array([0.0255, 0, -0.05]), np.array([-0.0255, 0, -0.05])
    p = np.array([0.04, 0.01, -0.05])
    i = emitter_current_a(sc)
    expect = i / (4 * np.pi * 0.016) * (1 / np.linalg.norm(p - ep) - 1 / np.linalg.norm(p - en))
    assert fm.potential(p, ep, en) == pytest.approx(expect, rel=1e-12)


def test_sphere_matches_eq1_in_uniform_field_limit():
    # far emitters give a nearly uniform field: Eq. 1 dphi = chi a^3 E.r/|r|^3 for that field
    sc = make_scene(sphere(d=10, cond=1e9))
    fm = FieldModel(sc)
    L = 5.0
    ep, en = np.array([[L, 0, -0.075]]), np.array([[-L, 0, -0.075]])
    e0 = fm.field(np.array([0, 0, -0.075]), ep[0], en[0])
    pt = np.array([[[0.012, 0.007, -0.070]]])
    r = pt[0, 0] - np.array([0, 0, -0.075])
    expect = contrast_sphere(1e9, 0.016) * 0.005**3 * e0 @ r / np.linalg.norm(r) ** 3
    assert fm.perturbation(pt, ep, en)[0, 0] == pytest.approx(expect, rel=1e-6)


def test_salt_water_field_is_weaker_for_a_physical_reason():
    fresh, salt = make_scene(sphere(material=STEEL)), make_scene(sphere(material=STEEL), water=56000)
    # the interface impedance limits the current in salt water: I/sigma, which sets the field, drops
    k_f = emitter_current_a(fresh) / fresh.water_conductivity_s_per_m
    k_s = emitter_current_a(salt) / salt.water_conductivity_s_per_m
    assert k_s < k_f / 10
    assert emitter_current_a(salt) < salt.electrodes.drive_v_rms / (2 * salt.electrodes.interface_impedance_ohm)


def test_images_change_the_reading_by_a_few_percent():
    on = signal(make_scene(sphere(material=STEEL, x=10, y=12), images="true"), [[0, 0]])[0]
    off = signal(make_scene(sphere(material=STEEL, x=10, y=12), images="false"), [[0, 0]])[0]
    assert 0.0 < abs(on / off - 1) < 0.15


def test_emitter_current_by_hand():
    # 160 uS/cm, 0.19 mm wire radius, 2 mm bare tip, 51 mm apart, 1 kOhm interface per tip, 2 V:
    # R_tip = ln(2L/r) / (2 pi sigma L) = ln(21.05) / (2 pi 0.016 0.002) = 15.15 kOhm,
    # R_water = 2 R_tip - 2 / (4 pi sigma d) = 30.30 k - 0.195 k = 30.11 kOhm,
    # I = 2 / (30.11 k + 2 k) = 62.3 uA
    sc = make_scene(sphere(material=STEEL))
    assert emitter_current_a(sc) == pytest.approx(62.3e-6, rel=2e-3)


def test_images_make_the_surface_and_floor_insulating():
    # with the mirror images the normal derivative of the potential at the water surface and
    # the floor nearly vanishes (first order: what is left is the images' own missing images)
    on = FieldModel(make_scene(sphere(material=STEEL, x=10, y=12), images="true"))
    off = FieldModel(make_scene(sphere(material=STEEL, x=10, y=12), images="false"))
    ep, en = np.array([[0.0255, 0.0, -0.05]]), np.array([[-0.0255, 0.0, -0.05]])
    xy = np.array([[0.03, 0.01], [-0.02, 0.015], [0.005, -0.03]])
    h = 1e-5

    def normal_derivative(fm, z0, *, emitters=True):
        up = np.column_stack([xy, np.full(3, z0 + h)])[None]
        dn = np.column_stack([xy, np.full(3, z0 - h)])[None]
        d = (fm.perturbation(up, ep, en) - fm.perturbation(dn, ep, en))[0] / (2 * h)
        if emitters:
            d = d + (fm.potential(up[0], ep[0], en[0]) - fm.potential(dn[0], ep[0], en[0])) / (2 * h)
        return np.abs(d).max()

    for z0 in (0.0, -0.160):
        assert normal_derivative(on, z0) < 0.25 * normal_derivative(off, z0), z0
        # the induced dipole's own mirror (z component flipped) does its share
        assert normal_derivative(on, z0, emitters=False) < 0.1 * normal_derivative(off, z0, emitters=False), z0


def test_potential_with_the_surface_and_floor_mirrors_closed_form():
    """Each emitter tip and its two same-sign images, above the surface (z -> -z) and below the
    floor (z -> -2D - z), at points under the carriage and broadcast against several poses."""
    from dataclasses import replace
    sc = replace(make_scene(sphere(material=STEEL)), boundary_images=True)
    fm = FieldModel(sc)
    d = sc.water_depth_m
    ep = np.array([[0.0255, 0, -0.05], [0.03, 0.01, -0.04]])
    en = np.array([[-0.0255, 0, -0.05], [-0.02, 0.01, -0.04]])
    p = np.array([[0.04, 0.01, -0.05], [0.0, -0.02, -0.06]])
    expect = np.zeros(2)
    for src, sign in ((ep, 1.0), (en, -1.0)):
        for z in (src[:, 2], -src[:, 2], -2 * d - src[:, 2]):
            img = np.column_stack([src[:, :2], z])
            expect += sign / np.linalg.norm(p - img, axis=1)
    expect *= emitter_current_a(sc) / (4 * np.pi * sc.water_conductivity_s_per_m)
    np.testing.assert_allclose(fm.potential(p, ep, en), expect, rtol=1e-12)
