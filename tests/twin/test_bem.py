"""The boundary-element solve (twin.bem) against independent closed forms.

Expected values: the sphere's Eq. 1 in a uniform field (exact there), the Legendre series of a
sphere and a point source (written out here, not taken from the code under test), the ellipsoid's
polarisation tensor (depolarisation factors, Carlson's R_D), the 2-D cylinder's dipole, the
dipole-dipole interaction of two spheres, and the mirror symmetry of an insulating plane.
"""

from types import SimpleNamespace

import numpy as np
import pytest
from numpy.polynomial import legendre
from scipy.spatial.transform import Rotation

from electrolocation.models.scene import load_scene
from electrolocation.twin import bem
from electrolocation.twin.field import contrast_cylinder, contrast_sphere, polarisation_tensor

SW = 0.016                      # fresh water, 160 uS/cm (paper V-B)
STEEL, DELRIN = 1.0 / 60e-8, 1e-13
A = 0.0127                      # the large spheres' radius (1 inch diameter)
# the carriage's tips (emitter +, emitter -, sensor a, sensor b), 51 mm apart, 50 mm deep
OFFSETS = np.array([[0.0255, 0, -0.05], [-0.0255, 0, -0.05], [0, 0.0255, -0.05], [0, -0.0255, -0.05]])


def sphere_series(points, source, centre, a, st, sw, nmax=60):
    """Perturbation of a unit point source (phi = 1/|r - r_s|) by a sphere: sum over n >= 1 of
    n (sw - st) / (n st + (n + 1) sw) (a / (d r)) (a^2 / (d r))^n P_n(cos gamma)."""
    r, d = points - centre, source - centre
    rn, dn = np.linalg.norm(r, axis=-1), np.linalg.norm(d, axis=-1)
    cg = np.sum(r * d, axis=-1) / (rn * dn)
    out = 0.0
    for n in range(1, nmax + 1):
        coef = np.zeros(n + 1)
        coef[n] = 1.0
        out = out + n * (sw - st) / (n * st + (n + 1) * sw) * (a / (dn * rn)) * (a * a / (dn * rn)) ** n * legendre.legval(cg, coef)
    return out


def carriage_tips(xy):
    return OFFSETS[None] + np.c_[xy, np.zeros(len(xy))][:, None]


def scan():
    xs = np.linspace(-0.04, 0.04, 9)
    gx, gy = np.meshgrid(xs, xs)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def series_reading(tips, centre, a, st):
    return sum(sign * (sphere_series(tips[:, 2], tips[:, k], centre, a, st, SW)
                       - sphere_series(tips[:, 3], tips[:, k], centre, a, st, SW)) for k, sign in ((0, 1.0), (1, -1.0)))


def bem_reading(solver, tips, check=True):
    d = solver.perturbation(tips[:, 2:4], tips[:, 0:2], np.array([1.0, -1.0]), check=check)
    return d[:, 0] - d[:, 1]


@pytest.mark.parametrize("st", [1e30, STEEL, 0.1, 0.0])
def test_sphere_in_a_uniform_field_is_eq1(st):
    # Eq. 1 is exact for a sphere in a uniform field: dipole chi a^3 E0, outside potential chi a^3 E0.r/r^3
    c = np.array([0.0, 0.0, -0.08])
    s = bem.BemSolver([bem.sphere_body("s", c, A, st, panels=320)], SW)
    e0 = np.array([1.0, 0.3, -0.2])
    nu = s.density(-(s.centroids @ e0)[:, None])
    chi = float(contrast_sphere(st, SW))
    np.testing.assert_allclose(s.dipole_moment(nu)[:, 0], chi * A**3 * e0, rtol=0.02)   # 1.6 % measured at 320
    r = np.array([[[0.02, 0.0, 0.0], [0.0, -0.018, 0.01], [-0.01, 0.01, -0.02]]])
    exact = chi * A**3 * (r[0] @ e0) / np.linalg.norm(r[0], axis=1) ** 3
    got = s.potential(r + c, nu)[0]
    np.testing.assert_allclose(got, exact, rtol=0.03, atol=0.01 * np.abs(exact).max())


@pytest.mark.parametrize("st", [1e30, 0.0])
def test_sphere_near_the_emitters_matches_the_series(st):
    # the large sphere 3 mm below the tips (a / d = 0.81): Eq. 1 is far off there, the series exact
    c = np.array([0.0, 0.0, -0.05 - 0.003 - A])
    tips = carriage_tips(scan())
    exact = series_reading(tips, c, A, st)
    s = bem.BemSolver([bem.sphere_body("s", c, A, st, panels=720)], SW)
    # 720 panels are coarser than the clearance rule allows for 0.5 % (a gap of 1.1 panel sizes):
    # unchecked here, with the looser bound that panel count gives
    err = np.abs(bem_reading(s, tips, check=False) - exact).max() / np.abs(exact).max()
    assert err < 0.012          # 720 panels: 0.9 % (steel) and 0.4 % (Delrin) of the peak measured


@pytest.mark.slow
@pytest.mark.parametrize("st", [STEEL, DELRIN])
def test_sphere_near_the_emitters_within_half_a_percent_at_2000_panels(st):
    c = np.array([0.0, 0.0, -0.05 - 0.003 - A])
    xs = np.linspace(-0.04, 0.04, 17)
    gx, gy = np.meshgrid(xs, xs)
    tips = carriage_tips(np.stack([gx.ravel(), gy.ravel()], axis=1))
    exact = series_reading(tips, c, A, st)
    s = bem.BemSolver([bem.sphere_body("s", c, A, st, panels=2000)], SW)
    assert np.abs(bem_reading(s, tips) - exact).max() / np.abs(exact).max() < 0.005


@pytest.mark.parametrize("st", [STEEL, 0.0])
def test_ellipsoid_in_a_uniform_field_has_its_closed_form_tensor(st):
    rot = Rotation.from_euler("xyz", [20, 35, -50], degrees=True).as_matrix()
    obj = SimpleNamespace(shape="ellipsoid", conductivity_s_per_m=st, semi_axes_m=(0.012, 0.007, 0.005),
                          rotation_matrix=rot)
    tensor = polarisation_tensor(obj, SW)
    s = bem.BemSolver([bem.ellipsoid_body("e", (0, 0, -0.08), obj.semi_axes_m, rot, st, panels=720)], SW)
    p = s.dipole_moment(s.density(-(s.centroids @ np.eye(3))))     # column k: the field along axis k
    assert np.abs(p - tensor).max() < 0.015 * np.abs(tensor).max()   # 1.2 % (steel), 0.4 % (insulator) measured


def test_far_apart_spheres_add_and_near_ones_polarise_each_other():
    e0 = np.array([1.0, 0.0, 0.0])
    chi = float(contrast_sphere(STEEL, SW))
    single = bem.BemSolver([bem.sphere_body("a", (0, 0, -0.08), A, STEEL, panels=320)], SW)
    p1 = single.dipole_moment(single.density(-(single.centroids @ e0)[:, None]))[0, 0]
    for sep, along in ((20 * A, True), (3 * A, True), (3 * A, False)):
        d = np.array([sep, 0, 0]) if along else np.array([0, sep, 0])
        pair = bem.BemSolver([bem.sphere_body("a", (0, 0, -0.08), A, STEEL, panels=320),
                              bem.sphere_body("b", d + (0, 0, -0.08), A, STEEL, panels=320)], SW)
        p2 = pair.dipole_moment(pair.density(-(pair.centroids @ e0)[:, None]))[0, 0]
        change = p2 / (2 * p1) - 1
        # the dipole of one in the field of the other: +2 chi (a/s)^3 along the line, -chi (a/s)^3 across
        first_order = (2 if along else -1) * chi * (A / sep) ** 3
        if sep > 10 * A:
            assert abs(change) < 5e-4
        else:
            assert 0.8 < change / first_order < 1.35


def test_one_plane_is_the_body_and_its_mirror_in_free_space():
    c = np.array([0.01, -0.005, -0.02])
    body = bem.sphere_body("s", c, 0.01, STEEL, panels=320)
    mirror = bem.BemBody("s'", body.vertices * [1, 1, -1], body.faces[:, ::-1].copy(), STEEL)
    half = bem.BemSolver([body], SW, planes=(0.0,))
    free = bem.BemSolver([body, mirror], SW)
    src = np.array([[[0.03, 0.0, -0.01], [-0.02, 0.01, -0.025]]])
    pts = np.array([[[0.0, 0.02, -0.015], [0.02, -0.02, -0.005]]])
    q = np.array([1.0, -0.7])
    got = half.perturbation(pts, src, q)
    src_img = np.concatenate([src, src * [1, 1, -1]], axis=1)
    want = free.perturbation(pts, src_img, np.concatenate([q, q]), check=False)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
    # and the plane matters: the free-space body alone differs by the mirror's share
    alone = bem.BemSolver([body], SW).perturbation(pts, src, q)
    assert np.abs(alone - got).max() > 0.05 * np.abs(got).max()


@pytest.mark.parametrize("st", [STEEL, 0.0])
def test_column_between_surface_and_floor_is_the_2d_cylinder(st):
    # a horizontal uniform field meets both insulating planes at right angles, so a column from the
    # floor to the surface sees the 2-D problem: dphi = chi2 a^2 E0 . r_h / |r_h|^2 at every depth
    depth, a = 0.16, 0.012
    s = bem.BemSolver([bem.column_body("c", (0, 0), a, depth, st, sections=16)], SW, planes=(0.0, -depth))
    nu = s.density(-s.centroids[:, :1])
    pts = np.array([[[2 * a, 0, -0.05], [1.5 * a * np.cos(1), 1.5 * a * np.sin(1), -0.03], [0, -3 * a, -0.14]]])
    exact = float(contrast_cylinder(st, SW)) * a * a * pts[0, :, 0] / np.sum(pts[0, :, :2] ** 2, axis=1)
    np.testing.assert_allclose(s.potential(pts, nu)[0], exact, atol=0.02 * np.abs(exact).max())   # 1.3-1.4 % measured


def test_image_maps_of_surface_and_floor():
    d = 0.16
    maps = bem.image_maps((0.0, -d), order=3)
    z = -0.05
    images = sorted(np.round(maps[:, 0] * z + maps[:, 1], 12))
    # identity; one reflection: -z, -2D - z (FieldModel's first-order mirrors); two: z +- 2D; three
    want = sorted(np.round([z, -z, -2 * d - z, z + 2 * d, z - 2 * d, -z + 2 * d, -z - 4 * d], 12))
    np.testing.assert_allclose(images, want, atol=1e-12)
    assert len(bem.image_maps((0.0,), order=8)) == 2


def test_carriage_table_matches_direct_solves():
    c = np.array([0.0, 0.0, -0.05 - 0.006 - 0.008])
    s = bem.BemSolver([bem.sphere_body("s", c, 0.008, STEEL, panels=320)], SW, planes=(0.0, -0.16))
    xs = np.arange(-0.03, 0.0301, 0.002)
    table = s.carriage_table(OFFSETS, 1.0, xs, xs)
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.028, 0.028, size=(40, 2))
    direct = bem_reading(s, carriage_tips(xy))
    peak = np.nanmax(np.abs(table.values_v))
    assert np.abs(table.signal_v(xy) - direct).max() < 2e-3 * peak
    # the table's nodes are the direct solves themselves
    node = np.array([[xs[3], xs[7]]])
    np.testing.assert_allclose(table.signal_v(node), bem_reading(s, carriage_tips(node)), rtol=1e-9)
    assert np.isnan(table.signal_v([[0.5, 0.0]])).all()


def test_scene_objects_become_closed_bodies():
    capsule = load_scene("capsule-steel-fresh").target
    b = bem.body_from_object(capsule, panels=1500)
    import trimesh
    m = trimesh.Trimesh(b.vertices, b.faces)
    assert m.is_watertight and len(b.faces) >= 1500
    np.testing.assert_allclose(m.center_mass, capsule.position_m, atol=1e-6)
    # the scene's rotation (inertia axes included) puts the body's longest axis where the loader's is
    axis = capsule.rotation_matrix[:, int(np.argmax(capsule.semi_axes_m))]
    extent = np.ptp((b.vertices - capsule.position_m) @ axis)
    assert extent == pytest.approx(0.030, rel=0.02)
    col = load_scene("global-six-cylinders").objects[0]
    cb = bem.body_from_object(col, depth_m=0.16, focus_z_m=-0.05)
    assert cb.open and cb.vertices[:, 2].min() == pytest.approx(-0.16) and cb.vertices[:, 2].max() == pytest.approx(0.0)
    bem.BemSolver([cb], SW, planes=(0.0, -0.16))


# ---------------------------------------------------------------- bad input
def test_bad_surfaces_are_refused_before_any_work():
    good = bem.sphere_body("ball", (0, 0, -0.08), 0.01, STEEL, panels=180)
    holed = bem.BemBody("holed", good.vertices, good.faces[1:], STEEL)
    with pytest.raises(bem.BemError, match="'holed'.*not watertight"):
        bem.BemSolver([holed], SW)
    # two overlapping spheres glued into one surface: watertight but self-intersecting
    other = bem.sphere_body("x", (0.012, 0, -0.08), 0.01, STEEL, panels=180)
    glued = bem.BemBody("glued", np.vstack([good.vertices, other.vertices]),
                        np.vstack([good.faces, other.faces + len(good.vertices)]), STEEL)
    with pytest.raises(bem.BemError, match="'glued'.*self-intersects"):
        bem.BemSolver([glued], SW)
    with pytest.raises(bem.BemError, match="'ball' overlaps object 'x'"):
        bem.BemSolver([good, other], SW)
    inner = bem.sphere_body("inner", (0, 0, -0.08), 0.004, STEEL, panels=180)
    with pytest.raises(bem.BemError, match="overlaps"):
        bem.BemSolver([good, inner], SW)
    with pytest.raises(bem.BemError, match="'ball'.*pierces an insulating plane"):
        bem.BemSolver([good], SW, planes=(-0.075,))
    col = bem.column_body("col", (0, 0), 0.01, 0.16, STEEL)
    with pytest.raises(bem.BemError, match="'col'.*must end on the insulating planes"):
        bem.BemSolver([col], SW, planes=(0.0,))


def test_electrodes_inside_or_too_near_an_object_are_refused():
    s = bem.BemSolver([bem.sphere_body("ball", (0, 0, -0.08), 0.01, STEEL, panels=180)], SW)
    src = np.array([[[0.03, 0, -0.08], [-0.03, 0, -0.08]]])
    with pytest.raises(bem.BemError, match="'ball'.*inside it"):
        s.perturbation(np.array([[[0.0, 0.0, -0.08]]]), src, [1.0, -1.0])
    with pytest.raises(bem.BemError, match="'ball'.*too coarse"):
        s.perturbation(np.array([[[0.0, 0.0, -0.0695]]]), src, [1.0, -1.0])


def test_carriage_table_interpolation_is_exact_for_quadratics_and_falls_back_beside_nan():
    # Keys' cubic convolution (a = -1/2) reproduces polynomials of degree 2; bilinear, degree 1
    xs, ys = np.linspace(-0.02, 0.02, 11), np.linspace(-0.01, 0.03, 9)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    quad = lambda x, y: 3 * x * x + 2 * x * y - y * y + 0.5 * x + 1.0   # noqa: E731
    table = bem.CarriageTable(xs, ys, quad(gx, gy))
    rng = np.random.default_rng(2)
    xy = np.c_[rng.uniform(xs[1], xs[-2], 50), rng.uniform(ys[1], ys[-2], 50)]
    np.testing.assert_allclose(table.signal_v(xy), quad(xy[:, 0], xy[:, 1]), rtol=1e-12, atol=1e-15)
    lin = lambda x, y: 2 * x - 3 * y + 0.1     # noqa: E731
    v = lin(gx, gy)
    v[5, 4] = np.nan
    table = bem.CarriageTable(xs, ys, v)
    beside = np.array([[xs[6] + 0.3 * (xs[7] - xs[6]), ys[4] + 0.5 * (ys[5] - ys[4])]])  # a corner-free cell
    np.testing.assert_allclose(table.signal_v(beside), lin(*beside[0]), rtol=1e-12)
    touching = np.array([[xs[5] + 0.2 * (xs[6] - xs[5]), ys[4] + 0.1 * (ys[5] - ys[4])]])
    assert np.isnan(table.signal_v(touching)).all()


def test_a_solve_whose_residual_is_not_small_is_refused(monkeypatch):
    # the LU solve's residual on a test right-hand side is ~1e-15; a tolerance below it must refuse
    monkeypatch.setattr(bem, "RESIDUAL_TOL", 0.0)
    with pytest.raises(bem.BemError, match="'ball'.*does not converge"):
        bem.BemSolver([bem.sphere_body("ball", (0, 0, -0.08), 0.01, STEEL, panels=180)], SW)


def test_scene_spheres_and_ellipsoids_become_their_surfaces():
    from electrolocation.models.scene import SceneObject
    rot = Rotation.from_euler("zyx", [30, 10, -20], degrees=True).as_matrix()
    e = SceneObject(name="egg", shape="ellipsoid", position_m=(0.01, -0.02, -0.08), radius_m=0.015,
                    conductivity_s_per_m=STEEL, semi_axes_m=(0.015, 0.008, 0.006), rotation=tuple(rot.ravel()))
    b = bem.body_from_object(e, panels=500)
    local = (b.vertices - e.position_m) @ rot / np.array(e.semi_axes_m)     # body frame, unit sphere
    # on the ellipsoid, up to the volume-matching scale (the inscribed polyhedron's deficit, < 1 %)
    np.testing.assert_allclose(np.linalg.norm(local, axis=1), 1.0, atol=0.01)
    s = load_scene("large-steel-fresh").target
    sb = bem.body_from_object(s, panels=500)
    assert len(sb.faces) == 500 and sb.conductivity_s_per_m == s.conductivity_s_per_m
    np.testing.assert_allclose(np.linalg.norm(sb.vertices - s.position_m, axis=1), s.radius_m, rtol=0.01)


def test_capsule_and_finite_cylinder_reach_their_limits():
    # a capsule with no straight part is a sphere (trimesh's inscribed mesh: ~2 % short of chi a^3)
    a = 0.005
    cap = bem.BemSolver([bem.capsule_body("cap", (0, 0, -0.08), 2 * a + 1e-9, a, np.eye(3), 1e30, count=24)], SW)
    p = cap.dipole_moment(cap.density(-(cap.centroids @ np.eye(3))))
    np.testing.assert_allclose(np.diag(p), a**3, rtol=0.04)
    # a long closed cylinder across the field polarises per unit length as the 2-D one, chi2 a^2 E / 2,
    # with an end correction that shrinks as a / L
    excess = []
    for length in (10 * a, 20 * a):
        cyl = bem.BemSolver([bem.cylinder_body("cyl", (0, 0, -0.08), length, a, np.eye(3), 1e30, sections=12)], SW)
        px = cyl.dipole_moment(cyl.density(-cyl.centroids[:, :1]))[0, 0]
        excess.append(px / (a * a * length / 2) - 1)
    assert abs(excess[1]) < 0.05 and abs(excess[1]) < abs(excess[0])


def test_a_scene_becomes_its_solver():
    from dataclasses import replace

    from electrolocation.twin.field import FieldModel
    scene = load_scene("small-delrin-fresh")
    s = bem.scene_solver(scene, panels=500)
    assert s.panels == 500 and len(s.images) == 1 + 2 * bem.IMAGE_ORDER     # the surface and the floor
    free = replace(scene, boundary_images=False)
    s = bem.scene_solver(free, panels=500)
    assert len(s.images) == 1
    fm = FieldModel(free)
    xy = np.array([[0.06, 0.02], [-0.055, -0.03]])
    t = bem.tip_offsets(free)[None] + np.c_[xy, np.zeros(2)][:, None]
    d = s.perturbation(t[:, 2:4], t[:, 0:2], [fm.k, -fm.k])
    # far from the small sphere (a / d ~ 0.1) Eq. 1 is the series' first term (0.4 % measured)
    np.testing.assert_allclose(d[:, 0] - d[:, 1], fm.carriage_signal_v(xy), rtol=0.02)
