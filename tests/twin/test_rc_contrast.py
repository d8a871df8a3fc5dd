"""An object's bulk capacitance (the R-C contrast, ``[[objects]] capacitance_nf``) and the synchronous
detector's quadrature output (``[amplifier] detector = "quadrature"``): twin.sphere.rc_sphere,
rc_contrast and detected_coefficients, checked against their limits, the Debye closed form, the
square wave's time-domain response, efish-physics-model's worm (docs fidelity notes) and the plugin."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from electrolocation.models.scene import SceneError, load_scene, parse_scene
from electrolocation.twin import sphere
from electrolocation.twin.field import FieldModel, contrast_sphere

EPS_W = sphere.WATER_REL_PERMITTIVITY * sphere.EPS0_F_PER_M
A, SW = 0.01, 0.01            # the worm: 1 cm radius in 100 uS/cm water


def _worm_text(detector: str = "in-phase", extra: str = "") -> str:
    text = load_scene("large-delrin-fresh").to_toml()
    text = text.replace("conductivity_us_per_cm = 160.0", "conductivity_us_per_cm = 100.0", 1)
    obj = text.index("[[objects]]")
    end = text.index("[workspace]")
    worm = ('[[objects]]\nname = "worm"\nshape = "sphere"\ndiameter_mm = 20.0\nresistance_kohm = 10.0\n'
            f'capacitance_nf = 10.0\nposition_mm = [0.0, 0.0, -63.0]\n{extra}\n')
    text = text[:obj] + worm + text[end:]
    if detector != "in-phase":
        text = text.replace("[amplifier]\n", f'[amplifier]\ndetector = "{detector}"\n', 1)
    return text


def _worm(detector: str = "in-phase"):
    return parse_scene(_worm_text(detector), source="worm.toml")


def _square_wave_closed_form(chi0, chi_inf, tau, drive_hz):
    """The in-phase and quadrature outputs of a Debye response chi_inf + (chi0 - chi_inf) / (1 + j w tau)
    to a +-1 square wave, detected by the square wave and by it a quarter period earlier, from the
    time domain: the relaxing part is the square wave through a first-order low-pass, which over each
    half period h starts at -Y and rises to Y = tanh(h / (2 tau)); its mean against the in-phase
    reference is 1 - (2 tau / h) Y, against the quadrature one -(1 + Y) (tau / h) (1 - e^(-h / (2 tau)))^2."""
    h = 0.5 / drive_hz
    y = math.tanh(h / (2 * tau))
    i = chi_inf + (chi0 - chi_inf) * (1 - 2 * tau / h * y)
    q = (chi0 - chi_inf) * (-(1 + y) * tau / h * (1 - math.exp(-h / (2 * tau))) ** 2)
    return i, q


def test_the_worms_figures():
    """efish's worm (1 cm, 10 kOhm, 10 nF in 100 uS/cm): low-frequency contrast -0.138, high-frequency
    +0.997, a 24 us time constant (the fidelity notes, from efish-physics-model's R-C model)."""
    st, et = sphere.rc_sphere(1e4, 1e-8, A)
    assert st == pytest.approx(2 / (math.pi * A * 1e4)) and et == pytest.approx(2e-8 / (math.pi * A))
    assert sphere.rc_contrast(st, et, SW, 0.0).real == pytest.approx(-0.138, abs=5e-4)
    assert sphere.rc_contrast(st, et, SW, 1e13).real == pytest.approx(0.997, abs=5e-4)
    # the pole of (s_t - s_w) / (s_t + 2 s_w): tau = (eps_t + 2 eps_w) / (sigma_t + 2 sigma_w), efish's p1 / p0
    r_w, c_w = 2 / (math.pi * A * SW), math.pi * A * EPS_W / 2
    tau = (1e-8 + 2 * c_w) / (1 / 1e4 + 2 / r_w)
    assert tau == pytest.approx(24e-6, rel=0.01)
    chi_tau = sphere.rc_contrast(st, et, SW, 1 / (2 * math.pi * tau))
    c0, ci = sphere.rc_contrast(st, et, SW, 0.0).real, sphere.rc_contrast(st, et, SW, 1e15).real
    assert chi_tau == pytest.approx(ci + (c0 - ci) / (1 + 1j), rel=1e-9)


@pytest.mark.parametrize("freq", [0.0, 1e2, 1e3, 4.1e4, 1e6])
def test_the_complex_contrast_is_the_debye_form(freq):
    st, et = sphere.rc_sphere(3e4, 5e-9, 0.008)
    c0, ci = (st - SW) / (st + 2 * SW), (et - EPS_W) / (et + 2 * EPS_W)
    tau = (et + 2 * EPS_W) / (st + 2 * SW)
    want = ci + (c0 - ci) / (1 + 2j * math.pi * freq * tau)
    assert complex(sphere.rc_contrast(st, et, SW, freq)) == pytest.approx(want, rel=1e-12, abs=1e-15)
    # c_1 of the series is -chi (n = 1 is Eq. 1)
    c = sphere.coefficients(complex(st, 2 * math.pi * freq * et), complex(SW, 2 * math.pi * freq * EPS_W), 0.008, 3)
    assert c[1] == pytest.approx(-want, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("r_ohm, c_f", [(1e4, 1e-8), (1e5, 1e-7), (1e3, 1e-9), (1e4, 1e-10)])
def test_the_detected_contrast_is_the_square_waves_time_domain_response(r_ohm, c_f):
    """The harmonic sum (in-phase, quadrature) against the time-domain closed form: within 2e-9 for
    tau >= 20 us, 1e-5 for tau = 0.3 us (the relaxation still moving at the last harmonics)."""
    st, et = sphere.rc_sphere(r_ohm, c_f, A)
    c0, ci = (st - SW) / (st + 2 * SW), (et - EPS_W) / (et + 2 * EPS_W)
    tau = (et + 2 * EPS_W) / (st + 2 * SW)
    want_i, want_q = _square_wave_closed_form(c0, ci, tau, 1000.0)
    got_i = -sphere.detected_coefficients(st, SW, A, None, None, 1000.0, n_max=2, permittivity_f_per_m=et)[1]
    got_q = -sphere.detected_coefficients(st, SW, A, None, None, 1000.0, n_max=2, permittivity_f_per_m=et,
                                          detector="quadrature")[1]
    tol = 2e-9 if tau >= 20e-6 else 1e-5
    assert got_i == pytest.approx(want_i, abs=tol)
    assert got_q == pytest.approx(want_q, abs=tol)
    assert abs(got_q) > 1e-3              # a capacitive object has a quadrature output


def test_the_limits_resistive_and_conductor():
    """C -> 0: the resistive sphere's c_n (in phase), quadrature -> 0, to the water's own permittivity
    (w eps_w / sigma_w = 4.4e-4 at 1 kHz in this water: within 3e-4 there and 3e-6 at a 10 Hz drive, the quadrature shrinking with the frequency); R -> 0: the perfect
    conductor's c_n = -1 with no quadrature."""
    st, _ = sphere.rc_sphere(1e4, 1e-8, A)
    plain = sphere.coefficients(st, SW, A, 6)
    for drive, tol in ((1000.0, 3e-4), (10.0, 3e-6)):
        small = sphere.detected_coefficients(st, SW, A, None, None, drive, n_max=6, permittivity_f_per_m=1e-18)
        assert small == pytest.approx(plain, abs=tol)
        q = sphere.detected_coefficients(st, SW, A, None, None, drive, n_max=6, permittivity_f_per_m=1e-18,
                                         detector="quadrature")
        assert np.max(np.abs(q)) < tol
    assert -plain[1] == pytest.approx(float(contrast_sphere(st, SW)), rel=1e-12)
    st0, et = sphere.rc_sphere(1e-6, 1e-8, A)         # R -> 0: a conductor
    c = sphere.detected_coefficients(st0, SW, A, None, None, 1000.0, n_max=6, permittivity_f_per_m=et)
    assert c[1:] == pytest.approx(-1.0, abs=1e-6)
    q = sphere.detected_coefficients(st0, SW, A, None, None, 1000.0, n_max=6, permittivity_f_per_m=et,
                                     detector="quadrature")
    assert np.max(np.abs(q)) < 1e-6


@pytest.mark.parametrize("name, field", [("large-steel-fresh", "exact"), ("large-delrin-salt", "exact"),
                                         ("capsule-steel-fresh", "exact"), ("global-six-cylinders", "dipole"),
                                         ("small-steel-fresh", "dipole")])
def test_the_quadrature_of_resistive_objects_is_zero(name, field):
    sc = load_scene(name).with_field(field)
    f = FieldModel(sc.replace("amplifier.detector", "quadrature"))
    xy = np.array([[0.0, 0.0], [0.012, -0.02], [0.03, 0.04], [-0.05, 0.01]])
    assert np.all(f.carriage_signal_v(xy) == 0.0)
    assert np.any(FieldModel(sc).carriage_signal_v(xy) != 0.0)          # the in-phase output is not
    assert f.potential_difference_v([0.001, 0.02, -0.05], [0.0, -0.02, -0.05], [0.02, 0, -0.05], [-0.02, 0, -0.05]) == 0


def test_a_double_layer_has_a_quadrature_too():
    """A steel sphere's double layer in salt water shifts the phase (sphere.coefficients' surface
    impedance): its quadrature is that of the harmonics' Im c_n, the in-phase output unchanged."""
    sc = load_scene("small-steel-salt").with_field("exact")
    t = sc.objects[0]
    sc = replace(sc, objects=(replace(t, double_layer_f_per_m2=0.3, charge_transfer_ohm_m2=3.0),))
    fi, fq = FieldModel(sc), FieldModel(sc.replace("amplifier.detector", "quadrature"))
    q1 = fq._sphere_coef[0, 1]
    want = sum(8 / (math.pi ** 2 * k ** 2) * (1 if k % 4 == 1 else -1) * sphere.coefficients(
        t.conductivity_s_per_m, sc.water_conductivity_s_per_m, t.radius_m, 1,
        complex(sphere.double_layer_impedance(0.3, 3.0, k * 1e3)))[1].imag for k in range(1, 200, 2))
    assert q1 == pytest.approx(want, rel=1e-12) and abs(q1) > 1e-3
    xy = np.array([[0.004, 0.01], [0.02, -0.01]])
    assert np.all(np.abs(fq.carriage_signal_v(xy)) > 0)
    # the in-phase output is the double layer's detected c_n as before the quadrature existed
    width = fi._sphere_coef.shape[1] - 1
    old = sphere.detected_coefficients(t.conductivity_s_per_m, sc.water_conductivity_s_per_m, t.radius_m, 0.3, 3.0,
                                       1e3, n_max=width)
    assert np.array_equal(fi._sphere_coef[0], old)


def test_the_worm_scene_reads_its_detected_contrast():
    """The field model's c_1 is the detected contrast, and the reading is the series of it: far from the
    worm (gap >> a) the reading is Eq. 1 with chi = the detected contrast."""
    sc, sq = _worm(), _worm("quadrature")
    fi, fq = FieldModel(sc), FieldModel(sq)
    o = sc.objects[0]
    st, et = sphere.rc_sphere(1e4, 1e-8, A)
    assert o.conductivity_s_per_m == pytest.approx(st, rel=1e-15) and o.permittivity_f_per_m == pytest.approx(et)
    tau = (et + 2 * EPS_W) / (st + 2 * SW)
    want_i, want_q = _square_wave_closed_form((st - SW) / (st + 2 * SW), (et - EPS_W) / (et + 2 * EPS_W), tau, 1e3)
    assert -fi._sphere_coef[0, 1] == pytest.approx(want_i, abs=1e-8)
    assert -fq._sphere_coef[0, 1] == pytest.approx(want_q, abs=1e-8)
    # the two outputs stand in the ratio of their contrasts where Eq. 1 holds (the c_n differ by order)
    far = [replace(s, boundary_images=False, objects=(replace(s.objects[0], position_m=(0.0, 0.0, -0.6)),))
           for s in (sc, sq)]                                  # free space, a / gap = 0.018
    xy = np.array([[0.02, 0.03]])
    ri, rq = (FieldModel(s).carriage_signal_v(xy)[0] for s in far)
    assert rq / ri == pytest.approx(want_q / want_i, rel=2e-3)
    assert FieldModel(sc).object_models() == ("sphere-series",)


def test_the_scene_keys_round_trip_and_bad_ones_are_refused():
    sc = _worm("quadrature")
    assert sc.amplifier.detector == "quadrature"
    assert parse_scene(sc.to_toml(), source=sc.source) == sc
    assert "detector" not in load_scene("large-steel-fresh").to_toml()      # the default is not written
    with pytest.raises(SceneError, match="amplifier.detector"):
        parse_scene(_worm_text("sideways"), source="w.toml")
    with pytest.raises(SceneError, match="resistance_kohm"):
        parse_scene(_worm_text().replace("capacitance_nf = 10.0\n", ""), source="w.toml")
    with pytest.raises(SceneError, match="exactly one"):
        parse_scene(_worm_text().replace("resistance_kohm = 10.0\n", 'resistance_kohm = 10.0\nmaterial = "delrin"\n'),
                    source="w.toml")
    with pytest.raises(SceneError, match='model = "exact" only'):
        parse_scene(_worm_text().replace('model = "exact"', 'model = "dipole"'), source="w.toml")
    with pytest.raises(SceneError, match="capacitance_nf"):
        parse_scene(_worm_text().replace("capacitance_nf = 10.0", "capacitance_nf = -1.0"), source="w.toml")


@pytest.mark.parametrize("detector", ["in-phase", "quadrature"])
def test_the_plugin_reads_the_worm_as_the_callback(detector):
    from electrolocation.twin.sim import Twin
    sc = _worm(detector)
    a, b = Twin(sc, sensor="plugin"), Twin(sc, sensor="callback")
    assert a.sensor_path == "plugin", a.sensor_path_reason
    try:
        for xy in ([0.004, 0.011], [0.012, -0.02], [0.03, 0.01], [-0.02, 0.045]):
            a.reset(np.array(xy))
            b.reset(np.array(xy))
            (sa, oa), (sb, ob) = a.sense(), b.sense()
            assert abs(sa) > 1e-9
            assert sa == pytest.approx(sb, rel=1e-12, abs=0.0) and oa == pytest.approx(ob, rel=1e-12, abs=0.0)
            assert sa == pytest.approx(FieldModel(sc).carriage_signal_v(np.array([xy]))[0], rel=1e-12)
    finally:
        a.close()
        b.close()


def test_the_quadrature_with_the_rigs_imperfections_keeps_the_callback():
    """The misaligned sensors' share of the emitters' own potential is in phase: the plugin adds it, so
    a quadrature twin with an active rig reads through the callback, and says why."""
    from electrolocation.twin.realism import RigState
    from electrolocation.twin.sim import Twin
    sc = load_scene("large-steel-fresh").replace("amplifier.detector", "quadrature")
    rig = RigState(sc, np.random.default_rng(5))
    assert rig.active and rig.imperfections.sensor_misalignment_m != 0
    with pytest.raises(ValueError, match="quadrature"):
        Twin(rig.scene, rig=rig, sensor="plugin")
    twin = Twin(rig.scene, rig=rig)
    try:
        assert twin.sensor_path == "callback" and "quadrature" in twin.sensor_path_reason
        twin.reset(np.array([0.012, -0.02]))
        assert twin.sense()[0] == pytest.approx(rig.baseline_v, abs=1e-15)     # no object, no potential: the offset
    finally:
        twin.close()


def test_reading_quadrature_on_the_command_line(capsys):
    from electrolocation.lab.cli import main
    assert main(["reading", "large-steel-fresh", "--at", "10,20", "--noise-free", "--quadrature", "--ideal", "--json"]) == 0
    out = capsys.readouterr().out
    assert '"volts": 0.0' in out and '"detector": "quadrature"' in out
    assert main(["reading", "large-steel-fresh", "--at", "10,20", "--noise-free", "--json"]) == 0
    assert '"detector"' not in capsys.readouterr().out
