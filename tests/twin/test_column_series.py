"""The exact series of a vertical column spanning the slab ([field] columns = "series",
twin.column_series) against independent references: scipy's Bessel functions for the table's
recurrences, the brute-force image sum of the surface and floor for the slab's Green's function and
at the column's surface (the transmission conditions; the perfect insulator's and conductor's
limits), the 2-D closed form of a long column (chi2 a^2), reciprocity, and the scene plumbing."""

from pathlib import Path

import numpy as np
import pytest
from scipy.special import iv, ive, ivp, kv, kve

from electrolocation.models.scene import SceneError, load_scene, parse_scene
from electrolocation.twin import column_kernels as ck
from electrolocation.twin import column_series as cs
from electrolocation.twin.field import FieldModel, field_metadata, object_models

D = 0.16          # the map's water depth [m]
SW = 0.016        # fresh water [S/m]


def _scattered(a, sigma_t, ep, en, pts, depth=D, clearance=0.0, tol=1e-16):
    """The series' scattered potential at ``pts`` (P, 3) for +1 A/(4 pi sigma_w) at ``ep`` and -1 at
    ``en`` (k = 1), one column of radius ``a`` on the z axis."""
    s, q, k0 = cs.column_table(a, sigma_t, SW, depth)
    out = np.zeros((1, len(pts)))
    bad = ck.series(np.asarray(pts, float)[None], np.asarray(ep, float)[None], np.asarray(en, float)[None],
                    np.zeros((1, 1, 3)), np.array([a]), cs.contrast_2d([sigma_t], SW), s[None], q[None], k0[None],
                    1.0, depth, clearance, tol, out)
    assert bad == 0
    return out[0]


def _image_sum(src, pts, depth=D, j_max=4000):
    """sum over the surface's and floor's Neumann images (every one +1) of 1 / R, at ``pts`` (P, 3):
    the slab's potential of a point source, k = 1, up to a constant (the bare image sum diverges as
    the log; a pair's converges). The position-dependent part of the tail past |j| = J falls as
    1 / J^2, so the sums to J and 2 J are extrapolated (Richardson)."""
    def partial(j):
        js = np.arange(-j, j + 1)
        zi = np.concatenate([src[2] + 2 * js * depth, -src[2] + 2 * js * depth])
        h2 = (pts[:, 0] - src[0]) ** 2 + (pts[:, 1] - src[1]) ** 2
        return (1.0 / np.sqrt(h2[:, None] + (pts[:, 2, None] - zi[None]) ** 2)).sum(axis=1)
    return (4 * partial(2 * j_max) - partial(j_max)) / 3       # up to a constant, as the bare sums


def _pair_images(ep, en, pts, depth=D):
    return _image_sum(np.asarray(ep, float), pts, depth) - _image_sum(np.asarray(en, float), pts, depth)


EP, EN = np.array([0.03, 0.01, -0.05]), np.array([-0.02, -0.045, -0.09])


def _surface_points(rho, n_theta=9, zs=(-0.01, -0.05, -0.12)):
    th, z = np.meshgrid(np.linspace(0, 2 * np.pi, n_theta)[:-1] + 0.1, np.asarray(zs))
    return np.c_[rho * np.cos(th.ravel()), rho * np.sin(th.ravel()), z.ravel()]


def test_the_table_is_scipys_bessel_functions():
    # S = R_m K_m(ka)^2 and q = K_m / K_{m-1} from the recurrences and the Wronskian, against scipy's
    # scaled I_m, K_m directly where they are representable
    a, sig_t = 0.0095, 0.3
    s, q, k0 = cs.column_table(a, sig_t, SW, D, n_max=60, m_max=30)
    n = np.arange(1, 61)[:, None]
    m = np.arange(31)[None, :]
    x = n * np.pi / D * a
    i_, k_ = ive(m, x), kve(m, x)
    di = ivp(m, x) * np.exp(-x)
    dk = -(kve(m - 1, x) + kve(m + 1, x)) / 2
    r_scaled = (sig_t - SW) * di * i_ / (SW * dk * i_ - sig_t * k_ * di)     # R_m e^{-2x}
    want = r_scaled * k_ * k_                                               # R_m K_m^2
    np.testing.assert_allclose(s[1:, :31], want, rtol=1e-9, atol=1e-14 * np.abs(want).max())
    np.testing.assert_allclose(q[1:, 1:31], kve(m[:, 1:], x) / kve(m[:, 1:] - 1, x), rtol=1e-11)
    np.testing.assert_allclose(k0[1:], kve(0, x[:, 0]), rtol=1e-14)


def test_the_mode_series_of_the_slab_is_its_image_sum():
    # the derivation's Green's function: I / (2 pi sigma D) [-ln rho + 2 sum cos cos K_0] is the
    # surface's and floor's image series (here for the emitter pair, k = I / (4 pi sigma) = 1)
    pts = np.array([[0.07, 0.02, -0.05], [0.0, 0.1, -0.01], [-0.05, -0.01, -0.15], [0.2, -0.1, -0.08]])
    want = _pair_images(EP, EN, pts)
    got = np.zeros(len(pts))
    for src, sign in ((EP, 1.0), (EN, -1.0)):
        rho = np.hypot(pts[:, 0] - src[0], pts[:, 1] - src[1])
        kn = np.arange(1, 4000)[:, None] * np.pi / D
        modes = 2 * np.cos(kn * pts[:, 2]) * np.cos(kn * src[2]) * kv(0, kn * rho)
        got += sign * 2.0 / D * (-np.log(rho) + modes.sum(axis=0))
    d = got - want
    assert np.ptp(d) < 1e-9 * np.abs(want).max()      # equal up to a constant


@pytest.mark.parametrize("sig_t", [0.0, 0.1, 0.0016, 1e12])
def test_the_transmission_conditions_hold_at_the_surface(sig_t):
    """The image sum's incident field plus the series' scattered one outside, the interior solution
    written with scipy's I_m, K_m (T_m I_m(k rho), its own expansion) inside: phi continuous (up to
    the image sum's constant) and sigma d phi / d rho continuous at rho = a, at 24 points over the
    surface. sigma_t = 0 and 1e12 are the perfect insulator (d phi / d rho = 0 outside) and conductor
    (an equipotential)."""
    a = 0.01
    h = 1e-5 * a
    outside = [_scattered(a, sig_t, EP, EN, _surface_points(a + j * h)) + _pair_images(EP, EN, _surface_points(a + j * h))
               for j in range(3)]
    phi_out = outside[0]
    dphi_out = (-3 * outside[0] + 4 * outside[1] - outside[2]) / (2 * h)
    scale = np.abs(_pair_images(EP, EN, _surface_points(a))).max()
    grad_scale = np.abs(np.gradient(_pair_images(EP, EN, _surface_points(a)))).max() / a + scale / a
    if sig_t == 0.0:
        assert np.abs(dphi_out).max() < 1e-6 * grad_scale
        return
    if sig_t >= 1e9:
        assert np.ptp(phi_out) < 1e-9 * scale
        return
    # inside: n = 0: (1 - chi2) (-ln|1 - (rho / rho_s) e^{i dth}|) per source; n >= 1: T_m I_m(k rho) K_m(k rho_s)
    chi2 = (sig_t - SW) / (sig_t + SW)
    pts = _surface_points(a)
    th = np.arctan2(pts[:, 1], pts[:, 0])
    phi_in, dphi_in = np.zeros(len(pts)), np.zeros(len(pts))
    kn = (np.arange(1, 700) * np.pi / D)[:, None, None]
    m = np.arange(60)[None, :, None]
    eps = np.where(m == 0, 1.0, 2.0)
    x = kn * a
    r_m = (sig_t - SW) * ivp(m, x) * iv(m, x) / (SW * (-(kv(m - 1, x) + kv(m + 1, x)) / 2) * iv(m, x)
                                                   - sig_t * kv(m, x) * ivp(m, x))
    for src, sign in ((EP, 1.0), (EN, -1.0)):
        rs, ts = np.hypot(src[0], src[1]), np.arctan2(src[1], src[0])
        w = (a / rs) * np.exp(1j * (th - ts))
        phi_in += sign * 2 / D * (1 - chi2) * -np.log(np.abs(1 - w))
        dphi_in += sign * 2 / D * (1 - chi2) * np.real(w / (1 - w)) / a
        # T_m I_m(k a) K_m(k rs) = (I_m + R_m K_m)(k a) K_m(k rs), scaled to avoid overflow
        with np.errstate(over="ignore", invalid="ignore"):
            amp = (iv(m, x) + r_m * kv(m, x)) * kv(m, kn * rs)
            damp = kn * ivp(m, x) / iv(m, x) * amp
        amp, damp = np.nan_to_num(amp), np.nan_to_num(damp)
        ang = eps * np.cos(m * (th - ts)[None, None, :])
        cz = 2 * np.cos(kn * pts[:, 2][None, None, :]) * np.cos(kn * src[2])
        phi_in += sign * 2 / D * (cz * amp * ang).sum(axis=(0, 1))
        dphi_in += sign * 2 / D * (cz * damp * ang).sum(axis=(0, 1))
    assert np.ptp(phi_out - phi_in) < 1e-7 * scale
    np.testing.assert_allclose(SW * dphi_out, sig_t * dphi_in, atol=1e-6 * SW * grad_scale)


def test_a_long_column_in_a_thin_sheet_is_the_2d_dipole():
    # a 5 mm sheet of water, the column and tips 100-200 mm apart: only the n = 0 mode reaches (the
    # others fall as exp(-pi rho / D)), and a thin column (a / d = 0.02) is the 2-D dipole
    # chi2 a^2 E_h . r_h / rho^2 in the sheet's field E_h = (2 k / D) (r - r_s) / |r - r_s|^2
    depth, a = 0.005, 0.003
    ep, en = np.array([0.15, 0.05, -0.002]), np.array([0.1, -0.12, -0.002])
    pts = np.array([[-0.12, 0.1, -0.002], [0.0, -0.2, -0.004], [-0.1, -0.1, -0.001]])
    for sig_t in (0.0, 1e12, 0.05):
        chi2 = (sig_t - SW) / (sig_t + SW)
        e = sum(sign * 2 / depth * (-src[:2]) / np.sum(src[:2] ** 2) for src, sign in ((ep, 1.0), (en, -1.0)))
        want = chi2 * a * a * (pts[:, :2] @ e) / np.sum(pts[:, :2] ** 2, axis=1)
        got = _scattered(a, sig_t, ep, en, pts, depth=depth)
        np.testing.assert_allclose(got, want, rtol=3 * (a / 0.1) ** 2 * 4, atol=1e-12)


def test_reciprocity_swapping_emitters_and_sensors():
    # the four-terminal reading of the scattered field is symmetric in (emitters, sensors), at
    # unequal depths and near a column (tips 3-40 mm from its surface)
    a = 0.008
    ep, en = np.array([0.02, 0.005, -0.03]), np.array([-0.03, 0.03, -0.06])
    sa, sb = np.array([0.0, -0.015, -0.05]), np.array([0.045, -0.02, -0.11])
    for sig_t in (0.0, 0.3, 1e12):
        fwd = _scattered(a, sig_t, ep, en, np.stack([sa, sb]))
        rev = _scattered(a, sig_t, sa, sb, np.stack([ep, en]))
        assert abs((fwd[0] - fwd[1]) - (rev[0] - rev[1])) < 1e-10 * np.abs(fwd).max()


def _six(columns: str) -> str:
    text = Path(load_scene("global-six-cylinders").source).read_text(encoding="utf-8")
    return text.replace('model = "exact"', f'model = "exact"\n{columns}', 1)


def test_the_key_is_read_written_back_named_and_refused_where_it_cannot_apply():
    sc = parse_scene(_six('columns = "series"'), source="six.toml")
    assert sc.field_columns == "series"
    assert parse_scene(sc.to_toml(), source="six.toml") == sc
    assert set(object_models(sc)) == {"column-series"}
    meta = field_metadata(sc)
    assert meta["columns"] == "series" and "cosine series" in meta["reflections"]
    assert sc.replace("field.columns", "dipole").field_columns == "dipole"
    with pytest.raises(SceneError, match=r"boundary_images"):
        parse_scene(_six('columns = "series"').replace("boundary_images = true", "boundary_images = false"),
                    source="six.toml")
    with pytest.raises(SceneError, match=r"side_walls"):
        parse_scene(_six('columns = "series"').replace("boundary_images = true",
                                                      "boundary_images = true\nside_walls = true"), source="six.toml")
    with pytest.raises(SceneError, match=r"needs model"):
        parse_scene(_six('columns = "series"').replace('model = "exact"', 'model = "dipole"', 1), source="six.toml")
    with pytest.raises(SceneError, match=r"boundary_images"):       # a scene changed in memory: FieldModel says it
        FieldModel(sc.replace("tank.boundary_images", False))


def test_field_model_reads_the_series_and_the_reference_path_agrees():
    sc = parse_scene(_six('columns = "series"'), source="six.toml")
    fm = FieldModel(sc)
    assert fm.is_series_column.all() and not fm.is_cylinder.any()
    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.1, 0.1, (30, 2))
    batch = fm.carriage_signal_v(xy)
    # one pose at a time (the twin's reading) and the reference perturbation give the same numbers
    one = []
    for p in xy:
        tips = fm._tip_offsets + np.r_[p, 0.0]
        one.append(fm.tips_signal_v(np.ascontiguousarray(tips)))
    np.testing.assert_allclose(one, batch, rtol=1e-12, atol=1e-18)
    tips = fm._tip_offsets[None] + np.c_[xy, np.zeros(len(xy))][:, None]
    ref = fm.perturbation(tips[:, 2:4], tips[:, 0], tips[:, 1])
    np.testing.assert_allclose(ref[:, 0] - ref[:, 1], batch, rtol=1e-12, atol=1e-18)
    # the reading is each column's alone plus their interaction (twin.column_series.Interaction),
    # which matters in the map: the conductors' induced line charges reach exp(-pi d / D) far
    from dataclasses import replace
    parts = 0.0
    for o in sc.objects:
        parts = parts + FieldModel(replace(sc, objects=(o,))).carriage_signal_v(xy)
    inter = cs.Interaction(fm.centres_m[:, :2], fm.radius_m, [o.conductivity_s_per_m for o in sc.objects], fm.sigma_w,
                           fm.depth_m)
    corr = inter.correction(tips[:, 2:4], tips[:, 0], tips[:, 1]) * 2 * fm.k / fm.depth_m
    np.testing.assert_allclose(parts + corr[:, 0] - corr[:, 1], batch, rtol=1e-10, atol=1e-16)
    assert np.abs(corr[:, 0] - corr[:, 1]).max() > 0.05 * np.abs(batch).max()      # measured 9 %


def test_the_interaction_is_reciprocal_and_fades_with_distance():
    # swapping emitters and sensors leaves the interaction's four-terminal reading as it is (a check
    # of the translations' signs and orders); two columns 0.4 m apart hardly interact (exp(-pi d / D))
    ep, en = np.array([[0.02, 0.005, -0.03]]), np.array([[-0.03, 0.03, -0.06]])
    sa, sb = np.array([0.0, -0.015, -0.05]), np.array([0.045, -0.02, -0.11])
    for sig in ((3.5e7, 1e-13), (1.6e6, 0.3), (1e12, 1e12)):
        inter = cs.Interaction([[0.03, 0.04], [-0.04, -0.035]], [0.012, 0.008], sig, SW, D)
        fwd = inter.correction(np.stack([sa, sb])[None], ep, en)[0]
        rev = inter.correction(np.stack([ep[0], en[0]])[None], sa[None], sb[None])[0]
        assert abs(fwd[0] - fwd[1]) > 1e-4
        assert abs((fwd[0] - fwd[1]) - (rev[0] - rev[1])) < 1e-9 * abs(fwd[0] - fwd[1])
    near = cs.Interaction([[0.03, 0.0], [-0.04, 0.0]], [0.012, 0.008], (1e12, 1e12), SW, D)
    far = cs.Interaction([[0.03, 0.0], [0.43, 0.0]], [0.012, 0.008], (1e12, 1e12), SW, D)
    pts = np.array([[[0.0, 0.02, -0.05], [0.0, -0.02, -0.05]]])
    e1, e2 = np.array([[-0.0, 0.05, -0.05]]), np.array([[0.06, -0.03, -0.05]])
    a, b = near.correction(pts, e1, e2)[0], far.correction(pts, e1, e2)[0]
    assert abs(b[0] - b[1]) < 1e-3 * abs(a[0] - a[1])


def _one_column(columns: str, keep: str, box_mm: int = 200) -> str:
    """The six-column map with only the column ``keep`` and ``columns`` under [field]."""
    text = Path(load_scene("global-six-cylinders").source).read_text(encoding="utf-8")
    head, rest = text.split("[[objects]]", 1)
    objs = ["[[objects]]" + o for o in ("[[objects]]" + rest.split("[workspace]", 1)[0]).split("[[objects]]")[1:]]
    objs = [o for o in objs if f'"{keep}"' in o]
    tail = (f"[workspace]\nx_mm = [-{box_mm}, {box_mm}]\ny_mm = [-{box_mm}, {box_mm}]\n\n[start]\n"
            f"x_mm = [-{box_mm // 2}, {box_mm // 2}]\ny_mm = [-{box_mm // 2}, {box_mm // 2}]\n\n"
            f"[image]\nhalf_width_mm = {int(box_mm * 1.6)}\nstep_mm = 4\n")
    return head.replace('model = "exact"', f'model = "exact"\n{columns}', 1) + "".join(objs) + tail


def _ring(sc, lo, hi, n=20, seed=4):
    c = np.array(sc.objects[0].position_m[:2])
    rng = np.random.default_rng(seed)
    ang, rho = rng.uniform(0, 2 * np.pi, n), rng.uniform(lo, hi, n)
    return c + np.c_[rho * np.cos(ang), rho * np.sin(ang)]


@pytest.fixture()
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ELECTROLOCATION_CACHE", str(tmp_path / "cache"))


@pytest.mark.parametrize("name", ["brass_16mm", "graphite_10mm"])
def test_a_conducting_column_is_the_bem_near_and_far_and_not_its_line_dipoles(name, _cache):
    """The joint BEM of the refined column mesh (an independent method: panels, the image series of
    the planes) against the series for the map's conductors, the carriage 50-60 mm and 120-160 mm
    from the axis (every tip clear of the mesh): within 1.5 % of the BEM's peak of the ring
    (measured 0.1-0.6 %). The line dipoles miss the current along the column (its m = 0 modes, the
    column an equipotential across the emitters' depth-varying potential): their peak 0.01-0.13 of it."""
    ser = FieldModel(parse_scene(_one_column('columns = "series"', name), source="s.toml"))
    bem_fm = FieldModel(parse_scene(_one_column('columns = "bem"', name), source="b.toml"), bem_table=False)
    line = FieldModel(parse_scene(_one_column("", name), source="l.toml"))
    for lo, hi in ((0.05, 0.06), (0.12, 0.16)):
        xy = _ring(ser.scene, lo, hi)
        s, b, ln = ser.carriage_signal_v(xy), bem_fm.carriage_signal_v(xy), line.carriage_signal_v(xy)
        tips = bem_fm._tip_offsets[None] + np.c_[xy, np.zeros(len(xy))][:, None]
        assert bem_fm._bem_solver(bem_fm._bem_centres).clear_mask(tips.reshape(-1, 3)).all()
        peak = np.abs(b).max()
        assert np.abs(s - b).max() < 0.015 * peak
        assert np.abs(ln).max() < 0.2 * peak


def test_an_insulating_column_is_the_bem_near_and_the_converged_bem_far():
    """The 19 mm PVC column. Near (the carriage 50-60 mm from the axis) the series, the BEM and the
    line dipoles agree within a few % of the peak (measured 1.8 %, 6 %). Far (120-160 mm) the BEM's
    own image series of the planes (bem.IMAGE_ORDER = 8 reflections) is short: its peak is 1.18 of
    the series', moving to it as the order grows (16: 1.02, 32: 0.98, 64: 0.97; the rest the mesh),
    while the line dipoles (first mirrors only) read 4 times the series there."""
    from electrolocation.twin import bem
    sc = parse_scene(_one_column('columns = "series"', "pvc_19mm"), source="s.toml")
    ser = FieldModel(sc)
    line = FieldModel(parse_scene(_one_column("", "pvc_19mm"), source="l.toml"))
    near, far = _ring(sc, 0.05, 0.06), _ring(sc, 0.12, 0.16)

    def bem_reading(order, xy):
        sol = bem.scene_solver(sc, column_mesh=bem.REFINED_COLUMN, image_order=order)
        tips = ser._tip_offsets[None] + np.c_[xy, np.zeros(len(xy))][:, None]
        d = sol.perturbation(tips[:, 2:4], tips[:, 0:2], np.array([ser.k, -ser.k]), check=True)
        return d[:, 0] - d[:, 1]

    s, b = ser.carriage_signal_v(near), bem_reading(bem.IMAGE_ORDER, near)
    assert np.abs(s - b).max() < 0.03 * np.abs(b).max()
    assert np.abs(line.carriage_signal_v(near) - b).max() < 0.10 * np.abs(b).max()
    s = ser.carriage_signal_v(far)
    errs = [np.abs(bem_reading(order, far) - s).max() / np.abs(s).max() for order in (8, 32)]
    assert errs[1] < 0.05 and errs[0] > 2 * errs[1]
    assert np.abs(line.carriage_signal_v(far)).max() > 3 * np.abs(s).max()


def test_the_twin_reads_series_columns_through_the_callback():
    # the C plugin has no Bessel functions: covers() keeps the Python callback (the compiled series)
    # for this choice, in one line naming the object model, and the twin's reading is FieldModel's
    from electrolocation.twin import plugin
    from electrolocation.twin.sim import Twin
    sc = parse_scene(_six('columns = "series"'), source="six.toml").as_ideal()
    ok, why = plugin.covers(sc)
    assert not ok and "column-series" in why
    twin = Twin(sc, start_xy_m=[0.01, -0.02])
    try:
        assert twin.sensor_path == "callback" and "column-series" in twin.sensor_path_reason
        assert twin.sense()[0] == pytest.approx(FieldModel(sc).carriage_signal_v(np.array([[0.01, -0.02]]))[0],
                                                rel=1e-12)
    finally:
        twin.close()


def test_the_series_stops_within_its_tolerance_and_as_the_estimate_says():
    # both tips at the electrodes' depth (cos^2: the slowest case), 5 and 40 mm from the surface of
    # the map's aluminium column: the sum to tol against the sum to 1e-6 tol differs by less than
    # tol, and the modes summed are D ln(1 / tol) / (pi (rho_s + rho - 2 a)) within 15 %
    a, sig = 0.01225, 3.5e7
    s, q, k0 = cs.column_table(a, sig, SW, D)
    chi2 = float(cs.contrast_2d(sig, SW))
    for gap in (0.005, 0.04):
        r = a + gap
        for tol in (1e-6, 1e-10):
            v, ok, n, _ = ck._pair(r, 0.0, -0.05, r, 0.7, -0.05, a, chi2, s, q, k0, D, tol)
            fine, ok2, _, _ = ck._pair(r, 0.0, -0.05, r, 0.7, -0.05, a, chi2, s, q, k0, D, tol * 1e-6)
            assert ok and ok2 and abs(v - fine) < tol
            est = D * np.log(1 / tol) / (np.pi * 2 * gap)
            assert abs(n - est) < 0.15 * est + 2



def test_several_columns_are_the_joint_bem(_cache):
    """The map's brass and aluminium columns 69 mm apart, the carriage where the tips pass 3.5-8.5 mm
    from the brass column's surface: the joint BEM (both columns in one solve) against the series
    with their interaction, within 1.5 % of the BEM's largest reading (measured 0.5 %); each column
    alone (single scattering) is off by up to 60 % of it there."""
    keep = ("brass_16mm", "aluminium_24mm")
    text = _one_column('columns = "series"', keep[0])
    other = _one_column('columns = "series"', keep[1])
    obj = "[[objects]]" + other.split("[[objects]]", 1)[1].split("[workspace]")[0]
    both = text.replace("[workspace]", obj + "[workspace]", 1)
    ser = FieldModel(parse_scene(both, source="s.toml"))
    bem_fm = FieldModel(parse_scene(both.replace('columns = "series"', 'columns = "bem"'), source="b.toml"),
                        bem_table=False)
    xy = np.array([[-28.92, 3.82], [-25.67, 16.29], [-11.73, 27.96], [35.53, 16.72], [32.66, 20.07]]) * 1e-3
    s, b = ser.carriage_signal_v(xy), bem_fm.carriage_signal_v(xy)
    peak = np.abs(b).max()
    assert np.abs(s - b).max() < 0.015 * peak
    from dataclasses import replace
    single = sum(FieldModel(replace(ser.scene, objects=(o,))).carriage_signal_v(xy) for o in ser.scene.objects)
    assert np.abs(single - b).max() > 0.3 * peak


def test_columns_too_near_each_other_are_refused_in_one_line():
    text = _six('columns = "series"').replace("position_mm = [8, 4]", "position_mm = [-30, 38]")   # brass by aluminium
    with pytest.raises(SceneError, match=r"'aluminium_24mm' and 'brass_16mm' are .* mm apart"):
        FieldModel(parse_scene(text, source="six.toml"))


def test_the_compiled_interaction_is_the_numpy_one():
    # a twin's reading takes the compiled loop, a batch numpy's: the same terms
    sc = parse_scene(_six('columns = "series"'), source="six.toml")
    fm = FieldModel(sc)
    inter = fm._series_interaction(fm._series_centres[0])
    xy = np.random.default_rng(5).uniform(-0.1, 0.1, (12, 2))
    tips = fm._tip_offsets[None] + np.c_[xy, np.zeros(len(xy))][:, None]
    a = inter.correction(tips[:, 2:4], tips[:, 0], tips[:, 1])
    b = inter.correction_compiled(tips[:, 2:4], tips[:, 0], tips[:, 1])
    np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12 * np.abs(a).max())
