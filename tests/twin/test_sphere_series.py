"""The exact sphere series (twin.sphere, field_kernels.spheres) against independent closed forms: the
Kelvin image of a perfect conductor, the point-and-line image of an insulator, Eq. 1 in the far field;
the compiled loops against the numpy reference; the slope against central differences; the tank's
reflections against a brute-force image sum and the image's symmetries."""

from pathlib import Path
from dataclasses import replace

import numpy as np
import pytest

from electrolocation.models.scene import SceneError, load_scene, parse_scene
from electrolocation.twin import field, sphere
from electrolocation.twin.field import FieldModel
from tests.helpers import central_slope
from tests.models.test_clutter import HEAD, table

K = 0.33                                   # V m: any source strength (the potential is linear in it)
A = 0.019
C = np.array([0.01, -0.02, -0.07])


def _points_outside(rng, n, lo=1.03, hi=4.0):
    """n points at lo..hi radii from C, in random directions."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return C + u * A * rng.uniform(lo, hi, (n, 1))


@pytest.fixture
def rng():
    return np.random.default_rng(29)


def test_perfect_conductor_is_the_kelvin_image_with_no_net_current(rng):
    """A perfect conductor and a point current source: the grounded sphere's Kelvin image -q a/d at
    a^2/d from the centre, plus +q a/d at the centre. The second charge is what a current source
    needs: no current is created inside the sphere, so the net current leaving its surface, the
    monopole of the perturbation, is zero (a floating, uncharged conductor in electrostatics)."""
    src = C + np.array([0.004, 0.011, 0.021])                      # d = 24 mm: x up to 0.6 at the points
    pts = _points_outside(rng, 200, 1.03, 3.0)
    d = np.linalg.norm(src - C)
    b = C + (A * A / d) * (src - C) / d
    kelvin = K * (A / d) * (1.0 / np.linalg.norm(pts - C, axis=1) - 1.0 / np.linalg.norm(pts - b, axis=1))
    got = sphere.perturbation(K, C, A, sphere.coefficients(np.inf, 1.0, A), src[None], np.ones(1), pts,
                              rel_tol=1e-14)
    assert np.max(np.abs(got - kelvin)) <= 1e-12 * np.max(np.abs(kelvin))
    # steel in fresh water is that conductor to 3 sigma_w / sigma_t = 3e-8 (c_1 = -1 + 3 sw / (st + 2 sw))
    steel = sphere.coefficients(1 / 60e-8, 0.016, A)
    assert 0 < np.max(np.abs(steel[1:] + 1)) <= 3 * 0.016 * 60e-8


def test_insulator_is_the_point_and_line_image(rng):
    """An insulator: c_n = n / (n + 1) = 1 - 1 / (n + 1), the Neumann sphere's image: a point
    source +q a/d at b = a^2/d and a uniform line of density -q / a from the centre to b (each
    1 / (n + 1) b^(n+1) / rho^(n+1) of the line is the integral of t^n over [0, b]); the line's
    potential in closed form, ln((b - rho cos g + |r - b|) / (rho (1 - cos g))) / a."""
    src = C + np.array([-0.009, 0.002, 0.022])
    pts = _points_outside(rng, 200, 1.03, 3.0)
    d = np.linalg.norm(src - C)
    e = (src - C) / d
    bd = A * A / d
    rho = np.linalg.norm(pts - C, axis=1)
    cg = (pts - C) @ e / rho
    far = np.linalg.norm(pts - (C + bd * e), axis=1)
    image = K * ((A / d) / far - np.log((bd - rho * cg + far) / (rho * (1 - cg))) / A)
    got = sphere.perturbation(K, C, A, sphere.coefficients(0.0, 1.0, A), src[None], np.ones(1), pts,
                              rel_tol=1e-14)
    assert np.max(np.abs(got - image)) <= 1e-12 * np.max(np.abs(image))


def test_first_term_is_eq1_and_the_far_field_error_falls_like_a_over_d_squared():
    """c_1 a^3 cos g / (d^2 rho^2) is chi a^3 E_f . r / r^3 (Eq. 1 written from the paper); the
    exact / Eq. 1 ratio goes to 1 with the error ~ (a / d)^2 as the source and the point move away."""
    st, sw = 0.0, 0.016
    coef = sphere.coefficients(st, sw, A)
    chi = (st - sw) / (st + 2 * sw)
    direction_s, direction_r = np.array([0.3, 0.2, 0.93]), np.array([-0.5, 0.4, 0.77])
    direction_s /= np.linalg.norm(direction_s)
    direction_r /= np.linalg.norm(direction_r)
    errors = []
    for dist in (2 * A, 4 * A, 8 * A, 16 * A, 32 * A):
        src, pt = C + dist * direction_s, C + dist * direction_r
        e_f = K * (C - src) / np.linalg.norm(C - src) ** 3
        eq1 = chi * A ** 3 * e_f @ (pt - C) / np.linalg.norm(pt - C) ** 3
        only_first = coef.copy()
        only_first[2:] = 0.0
        assert sphere.perturbation(K, C, A, only_first, src[None], np.ones(1), pt[None])[0] == pytest.approx(eq1, rel=1e-13)
        exact = sphere.perturbation(K, C, A, coef, src[None], np.ones(1), pt[None], rel_tol=1e-14)[0]
        errors.append((exact / eq1 - 1) / (A / dist) ** 2)
    # the scaled error settles to a constant: the n = 2 term's c_2 / c_1 P_2 / P_1 (a / d)^2 at this angle
    mu = direction_s @ direction_r
    limit = coef[2] / coef[1] * (1.5 * mu * mu - 0.5) / mu
    assert errors[-1] == pytest.approx(limit, rel=0.01)
    assert abs(errors[-2] - limit) > abs(errors[-1] - limit)


def test_truncation_meets_its_stated_bound(rng):
    """Each pair's tail stays below REL_TOL of the pair's largest Eq. 1 term k c* a^3 / (d rho)^2,
    checked against the same series summed to 1e-15, from the far field to x = 0.95."""
    coef = sphere.coefficients(0.0, 1.0, A)
    for gap in (0.05, 0.2, 0.5, 1.0, 3.0):
        src = C + np.array([0, 0, A * (1 + 0.5 * gap)])
        pts = _points_outside(rng, 100, 1 + gap, 1 + gap)
        d, rho = np.linalg.norm(src - C), np.linalg.norm(pts - C, axis=1)
        got = sphere.perturbation(K, C, A, coef, src[None], np.ones(1), pts)
        full = sphere.perturbation(K, C, A, coef, src[None], np.ones(1), pts, rel_tol=1e-15)
        bound = sphere.REL_TOL * K * sphere.c_star(coef) * A ** 3 / (d * rho) ** 2
        assert np.all(np.abs(got - full) <= bound)
    assert list(sphere.series_order([1e-13, 0.1, 0.746], coef, rel_tol=1e-6)) == [1, 7, 52]


def test_surface_impedance_limits():
    """The double layer's effective conductivity sigma_t / (1 + n sigma_t Z_s / a): Z_s -> 0 is the
    plain sphere, Z_s -> inf the insulator, and in between each order sees a different contrast."""
    st, sw = 1 / 60e-8, 5.6
    plain = sphere.coefficients(st, sw, A)
    assert np.array_equal(sphere.coefficients(st, sw, A, surface_impedance_ohm_m2=0.0), plain)
    assert np.allclose(sphere.coefficients(st, sw, A, surface_impedance_ohm_m2=1e-14), plain, rtol=1e-6, atol=1e-12)
    insulator = sphere.coefficients(0.0, sw, A)
    assert np.allclose(sphere.coefficients(st, sw, A, surface_impedance_ohm_m2=1e12), insulator, atol=1e-9)
    assert np.array_equal(sphere.coefficients(st, sw, A, surface_impedance_ohm_m2=np.inf), insulator)
    mid = sphere.coefficients(st, sw, A, surface_impedance_ohm_m2=A / sw)   # sigma_1 ~ sigma_w: c_1 ~ 0
    assert abs(mid[1]) < 0.01 and mid[5] > 0.3


# ------------------------------------------------------------------------------ the field model

def _poses(fm, n, rng, spread=0.06):
    xy = rng.uniform(-spread, spread, (n, 2))
    c = np.column_stack([xy, np.zeros(n)])
    o = fm.offsets_m
    return np.stack([c + o["sensor_a"], c + o["sensor_b"]], axis=1), c + o["emitter_pos"], c + o["emitter_neg"]


@pytest.fixture(scope="module")
def mixed_exact():
    """300 objects (spheres, ellipsoids, cylinders) and a mesh target, with the exact model."""
    text = HEAD.replace("[tank]", '[field]\nmodel = "exact"\n\n[tank]', 1)
    return parse_scene(text + table(count=300, x_mm="[-150, 150]", y_mm="[-150, 150]"), source="mixed.toml")


@pytest.mark.parametrize("images", [False, True])
@pytest.mark.parametrize("threads", [1, 2])
def test_compiled_series_is_the_numpy_series(mixed_exact, monkeypatch, images, threads):
    fm = FieldModel(replace(mixed_exact, boundary_images=images))
    assert fm.is_exact_sphere.any() and fm.is_dipole_solid.any() and fm.is_cylinder.any()
    pts, ep, en = _poses(fm, 6 if images else 40, np.random.default_rng(1), spread=0.08)   # numpy: a loop per pose
    monkeypatch.setattr(field, "FIELD_THREADS", threads)
    monkeypatch.setattr(field, "THREAD_MIN_WORK", 0)
    ref = fm.perturbation(pts, ep, en)
    fast = fm.perturbation_fast(pts, ep, en)
    assert np.max(np.abs(fast - ref)) <= 1e-12 * np.max(np.abs(ref))
    moved = fm.centres_m + np.random.default_rng(2).normal(0, 0.001, (len(pts),) + fm.centres_m.shape) * [1, 1, 0]
    ref, fast = fm.perturbation(pts, ep, en, moved), fm.perturbation_fast(pts, ep, en, moved)
    assert np.max(np.abs(fast - ref)) <= 1e-12 * np.max(np.abs(ref))


@pytest.mark.parametrize("name", ["large-steel-fresh", "small-delrin-salt", "large-delrin-fresh"])
@pytest.mark.parametrize("images", [False, True])
def test_exact_one_pose_and_the_numpy_series(name, images):
    sc = replace(load_scene(name), field_model="exact", boundary_images=images)
    fm = FieldModel(sc)
    pts, ep, en = _poses(fm, 30, np.random.default_rng(3))
    ref = fm.perturbation(pts, ep, en)
    one = [fm.pose_signal_v(ep[i], en[i], pts[i, 0], pts[i, 1]) for i in range(len(pts))]
    assert np.max(np.abs(np.array(one) - (ref[:, 0] - ref[:, 1]))) <= 1e-12 * np.max(np.abs(ref))


@pytest.mark.parametrize("images", [False, True])
def test_exact_slope_is_the_central_difference(images, monkeypatch):
    """d signal / d rel, term by term in the compiled loop, against a central difference of the
    signal (step 1 um: its error ~ h^2 f''' far below the tolerance). The series is summed to 1e-13
    here: at the stated tolerance a pair's order can change within the step, a jump of up to 1e-6
    of its Eq. 1 term, which a 2 um difference magnifies."""
    monkeypatch.setattr(sphere, "REL_TOL", 1e-13)
    monkeypatch.setattr(sphere, "ABS_TOL_NOISE", 0.0)
    sc = replace(load_scene("large-delrin-fresh"), field_model="exact", boundary_images=images)
    fm = FieldModel(sc)
    rel = np.random.default_rng(4).uniform(-0.05, 0.05, (40, 2))
    signal, slope = fm.sensor_frame_slope_v(rel)
    assert np.allclose(signal, fm.sensor_frame_signal_v(rel), rtol=0, atol=1e-15)
    fd = central_slope(fm, rel)
    for axis in (0, 1):
        cd = fd[:, axis]
        assert np.max(np.abs(slope[:, axis] - cd)) <= 1e-6 * np.max(np.abs(cd))
    s, sx, sy = fm.sensor_frame_slope_point(*rel[7])
    assert (s, sx, sy) == pytest.approx((signal[7], slope[7, 0], slope[7, 1]), rel=1e-12)


def _brute_force_tank(fm, scene, carriage, order):
    """The sphere's reading in the mirrored tank, written plainly: every image z -> +/- z + 2 m D of
    each emitter and of each sensor with |m| <= order (both parities), each pair the full series."""
    a, c, d = scene.target.radius_m, np.array(scene.target.position_m), scene.water_depth_m
    coef = sphere.coefficients(scene.target.conductivity_s_per_m, fm.sigma_w, a)
    o = fm.offsets_m

    def images(p):
        return np.array([[p[0], p[1], e * p[2] + 2 * m * d] for m in range(-order, order + 1) for e in (1, -1)])

    src = np.concatenate([images(carriage + o["emitter_pos"]), images(carriage + o["emitter_neg"])])
    signs = np.repeat([1.0, -1.0], len(src) // 2)
    va = sphere.perturbation(fm.k, c, a, coef, src, signs, images(carriage + o["sensor_a"]), rel_tol=1e-9).sum()
    vb = sphere.perturbation(fm.k, c, a, coef, src, signs, images(carriage + o["sensor_b"]), rel_tol=1e-9).sum()
    # the dipole polarised again by its own images: p = chi a^3 (E0 + G p), G the images' dipole
    # field at the centre as a 3 x 3 matrix (3 n n^T - 1) R / |R|^5 . diag(1, 1, eps), solved
    chi = -coef[1]
    w = c - src
    e0 = fm.k * (signs[:, None] * w / np.linalg.norm(w, axis=1)[:, None] ** 3).sum(0)
    g = np.zeros((3, 3))
    for m in range(-4 * order, 4 * order + 1):
        for e in (1, -1):
            if m == 0 and e == 1:
                continue
            r = c - np.array([c[0], c[1], e * c[2] + 2 * m * d])
            n = r / np.linalg.norm(r)
            g += (3 * np.outer(n, n) - np.eye(3)) @ np.diag([1.0, 1.0, e]) / np.linalg.norm(r) ** 3
    p0 = chi * a ** 3 * e0
    dp = np.linalg.solve(np.eye(3) - chi * a ** 3 * g, p0) - p0

    def dipole(p):
        out = 0.0
        for q, s in ((carriage + o["sensor_a"], 1.0), (carriage + o["sensor_b"], -1.0)):
            for m in range(-order, order + 1):
                for e in (1, -1):
                    r = q - np.array([c[0], c[1], e * c[2] + 2 * m * d])
                    out += s * (p * [1.0, 1.0, e]) @ r / np.linalg.norm(r) ** 3
        return out
    return va - vb + dipole(dp)


@pytest.mark.parametrize("name", ["large-steel-fresh", "small-delrin-fresh"])
def test_reflections_converge_to_the_brute_force_image_sum(name):
    """The field model's truncated reflections (Eq. 1's term over 128, the multipoles over 4) against
    a plain image sum over 64 orders on each side with every pair's full series, extrapolated in the
    order (its tail falls like 1 / order^2: S + (S - S_half) / 3), the sphere's dipole polarised
    again by its images by a 3 x 3 solve. Within 2e-5 of the peak; the first-order mirrors are 20x
    or more further off, and leaving out the self-polarisation 5x or more."""
    sc = replace(load_scene(name), field_model="exact", boundary_images=True)
    fm = FieldModel(sc)
    first = FieldModel(replace(sc, field_model="dipole"))
    grid = np.linspace(-0.04, 0.04, 9)
    peak = np.max(np.abs(fm.carriage_signal_v(np.array([[x, y] for x in grid for y in grid]))))
    worst_exact = worst_first = worst_plain = 0.0
    centre, o = np.array(sc.target.position_m), fm.offsets_m
    for xy in ([0.012, 0.02], [-0.027, 0.031], [0.004, -0.011]):
        carriage = np.array([*xy, 0.0])
        s, s_half = _brute_force_tank(fm, sc, carriage, 64), _brute_force_tank(fm, sc, carriage, 32)
        truth = s + (s - s_half) / 3
        got = fm.carriage_signal_v(np.array([xy]))[0]
        worst_exact = max(worst_exact, abs(got - truth) / peak)
        worst_first = max(worst_first, abs(first.carriage_signal_v(np.array([xy]))[0] - truth) / peak)
        plain = sphere.tank_perturbation(
            fm.k, centre, sc.target.radius_m, fm._sphere_coef[0], np.stack([carriage + o["emitter_pos"], carriage + o["emitter_neg"]]),
            np.stack([carriage + o["sensor_a"], carriage + o["sensor_b"]]), dipole_order=fm.dipole_reflections,
            multipole_order=fm.multipole_reflections, depth_m=fm.depth_m, abs_tol=fm._abs_tol, self_consistent=False)
        worst_plain = max(worst_plain, abs(plain[0] - plain[1] - truth) / peak)
    assert worst_exact < 2e-5
    assert worst_first > 20 * worst_exact
    assert worst_plain > 5 * worst_exact


def test_exact_image_symmetries():
    """A sphere under the carriage's centre line: swapping the sensors (y -> -y) or the emitters
    (x -> -x) flips the reading's sign, so it is odd in x and in y and zero on both axes."""
    fm = FieldModel(replace(load_scene("large-steel-fresh"), field_model="exact"))
    xy = np.random.default_rng(5).uniform(-0.05, 0.05, (20, 2))
    s = fm.sensor_frame_signal_v(xy)
    scale = np.max(np.abs(s))
    assert np.allclose(fm.sensor_frame_signal_v(xy * [1, -1]), -s, rtol=0, atol=1e-12 * scale)
    assert np.allclose(fm.sensor_frame_signal_v(xy * [-1, 1]), -s, rtol=0, atol=1e-12 * scale)
    assert np.max(np.abs(fm.sensor_frame_signal_v(xy * [1, 0]))) < 1e-12 * scale


def test_a_sphere_too_close_to_the_electrodes_is_refused():
    text = Path(load_scene("large-steel-fresh").source).read_text(encoding="utf-8").replace("position_mm = [0, 0, -72.05]", "position_mm = [0, 0, -69.2]")
    assert 'model = "exact"' in text
    with pytest.raises(SceneError, match=r"close.toml: \[objects\[0\] \(target\).position_mm\] the sphere's top is "
                                         r"0.15 mm under the electrode tips, closer than the exact series"):
        parse_scene(text, source="close.toml")
    assert parse_scene(text.replace('model = "exact"', 'model = "dipole"'), source="close.toml").field_model == "dipole"


def test_the_interface_is_a_thin_resistive_shell():
    """Independent of the per-order derivation: a sphere of sigma_t inside a concentric shell of
    thickness t and conductivity sigma_s = t / Z_s (the coated sphere's dipole, Maxwell's
    formula: sigma_eff = sigma_s ((st + 2 ss) + 2 f (st - ss)) / ((st + 2 ss) - f (st - ss)), f the
    volume fraction of the core) tends, as t -> 0, to n = 1's sigma_t / (1 + sigma_t Z_s / a)."""
    st, sw, zs = 1 / 60e-8, 5.6, 3e-4
    t = A * 1e-7
    ss = t / zs
    f = ((A - t) / A) ** 3
    eff = ss * ((st + 2 * ss) + 2 * f * (st - ss)) / ((st + 2 * ss) - f * (st - ss))
    shell_c1 = (sw - eff) / (eff + 2 * sw)
    assert sphere.coefficients(st, sw, A, 4, zs)[1] == pytest.approx(shell_c1, rel=1e-5)


def test_the_detected_contrast_of_a_double_layer():
    """The synchronous detector's weights 8 / (pi^2 k^2) sum to 1: a resistive layer (C_dl = 0) reads
    as the plain coefficients at that resistance; a shorting capacitance as the bare metal. The
    fundamental alone puts a 12.7 mm steel sphere's in-phase contrast in salt water at 0.005-0.64
    for C_dl = 20-50 uF/cm^2 (the project's fidelity estimate); the square wave's harmonics, which
    the layer passes better, lift what the rig reads, and fresh water is unaffected."""
    st, a = 1 / 60e-8, 6.35e-3
    r = sphere.detected_coefficients(st, 5.6, a, 0.0, 2e-4, 1000.0, n_max=8)
    assert np.allclose(r, sphere.coefficients(st, 5.6, a, 8, 2e-4), rtol=1e-12, atol=1e-15)
    short = sphere.detected_coefficients(st, 5.6, a, 1e6, 1.0, 1000.0, n_max=8)
    assert np.allclose(short, sphere.coefficients(st, 5.6, a, 8), atol=1e-6)
    fundamental = [-sphere.coefficients(st, 5.6, a, 2, complex(sphere.double_layer_impedance(c * 1e-2, 3.0, 1e3)))[1].real
                   for c in (20, 50)]
    assert fundamental == pytest.approx([0.0051, 0.640], abs=5e-4)
    detected = [-sphere.detected_coefficients(st, 5.6, a, c * 1e-2, 3.0, 1e3, n_max=2)[1] for c in (20, 50)]
    assert fundamental[0] < detected[0] < detected[1] < 1 and detected[1] > fundamental[1]
    assert -sphere.detected_coefficients(st, 0.016, a, 0.3, 10.0, 1e3, n_max=2)[1] > 0.9999


def test_the_interface_keys():
    text = Path(load_scene("small-steel-salt").source).read_text(encoding="utf-8").replace('material = "440C"', 'material = "440C"\ninterface = "double-layer"\n'
                                                      'double_layer_uf_per_cm2 = 20', 1)
    sc = parse_scene(text, source="dl.toml")
    t = sc.target
    assert t.double_layer_f_per_m2 == pytest.approx(0.2) and t.charge_transfer_ohm_m2 == pytest.approx(3.0)
    fm, plain = FieldModel(sc), FieldModel(load_scene("small-steel-salt"))
    c1 = sphere.detected_coefficients(t.conductivity_s_per_m, fm.sigma_w, t.radius_m, 0.2, 3.0, 1e3, n_max=2)[1]
    assert fm._sphere_coef[0, 1] == pytest.approx(c1, rel=1e-12)
    far = np.array([[0.03, 0.035]])
    # the reading falls with the contrast (not in proportion: the higher orders' contrasts fall further)
    assert 0 < fm.sensor_frame_signal_v(far)[0] / plain.sensor_frame_signal_v(far)[0] < -c1 < 0.5
    with pytest.raises(SceneError, match=r"dl.toml: \[objects\[0\] \(target\).interface\] expected one of"):
        parse_scene(text.replace('"double-layer"', '"oxide"'), source="dl.toml")
    with pytest.raises(SceneError, match=r"for a sphere under \[field\] model = \"exact\" only"):
        parse_scene(text.replace('model = "exact"', 'model = "dipole"'), source="dl.toml")
    with pytest.raises(SceneError, match=r"double_layer_uf_per_cm2\] needs interface"):
        parse_scene(text.replace('interface = "double-layer"\n', ''), source="dl.toml")


def test_the_near_far_rule():
    """A far sphere (field.far_sphere) is read with Eq. 1: its series' higher multipoles stay below
    FAR_NOISE_FRACTION of the input noise with a tip right above it. Checked on the gravel bed: the
    38.1 mm target is near, the pebbles far, and for the largest pebbles the series with a sensor
    and an emitter straight above it differs from Eq. 1 by less than the bound."""
    sc = load_scene("gravel-10000-large-steel-fresh")
    models = field.object_models(sc)
    assert models[0] == "sphere-series"
    pebbles = [o for o, m in zip(sc.objects, models) if o.shape == "sphere" and m == "sphere-far-dipole"]
    assert len(pebbles) == sum(o.shape == "sphere" for o in sc.objects[1:]) > 2000
    fm = FieldModel(sc)
    assert fm.is_exact_sphere.sum() == 1
    bound = field.FAR_NOISE_FRACTION * sc.amplifier.input_noise_v
    for o in sorted(pebbles, key=lambda o: o.radius_m / abs(o.position_m[2] + 0.05))[-5:]:
        c = np.array(o.position_m)
        above = np.array([c[0], c[1], -0.05])
        coef = sphere.coefficients(o.conductivity_s_per_m, fm.sigma_w, o.radius_m)
        src, pt = above[None], (above + [1e-4, 0, 0])[None]
        exact = sphere.perturbation(fm.k, c, o.radius_m, coef, src, np.ones(1), pt, rel_tol=1e-14)[0]
        first = coef.copy()
        first[2:] = 0
        eq1 = sphere.perturbation(fm.k, c, o.radius_m, first, src, np.ones(1), pt)[0]
        assert 0 < abs(exact - eq1) <= bound
