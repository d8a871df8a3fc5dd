"""The exact sphere's dipole polarised again by its own images in the tank's surface and floor
(twin.sphere.image_coupling, dipole_factors; field_kernels.spheres and the C plugin apply the same
factors), against independent values: the one-plane image dipole and its geometric series, the
two-plane image sums in closed form (Hurwitz zeta functions), and a boundary-element solve of a
sphere beside one insulating plane (twin.bem, which holds every multipole's interaction)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import zeta

from electrolocation.twin import bem, sphere

SW, STEEL, DELRIN = 0.016, 1.0 / 60e-8, 1e-13       # fresh water (paper V-B), 440C steel, Delrin [S/m]


def test_one_plane_is_the_image_dipole_and_its_geometric_series():
    """One insulating plane a depth h above the centre: the image of p is (p_x, p_y, -p_z) at 2 h, whose
    field at the centre is -(p_x, p_y, 2 p_z) / (2 h)^3. Reflected back and forth, the dipole is the
    geometric series p = chi a^3 E0 sum_j (-s chi (a / 2h)^3)^j, s = 1 across the plane's normal, 2
    along it, summed here term by term."""
    h, a = 0.03, 0.0125
    group = (np.array([1.0, -1.0]), np.array([0.0, 0.0]))       # the identity and the surface z -> -z
    g = sphere.image_coupling(group, -h)
    assert g == pytest.approx([-1.0 / (2 * h) ** 3, -2.0 / (2 * h) ** 3], rel=1e-14)
    for st in (STEEL, DELRIN):
        c1 = sphere.coefficients(st, SW, a, n_max=1)[1]
        chi = -c1
        want = [sum((-s * chi * (a / (2 * h)) ** 3) ** j for j in range(60)) for s in (1, 2)]
        assert sphere.dipole_factors(c1, a, g) == pytest.approx(want, rel=1e-13)


def test_two_planes_are_the_hurwitz_zeta_sums():
    """Surface and floor: the odd images lie 2 D (q + m) and 2 D (m + 1 - q) away (q = h / D, m >= 0),
    the translations 2 D m: g_h = -(zeta(3, q) + zeta(3, 1 - q) + 2 zeta(3)) / (2 D)^3 and
    g_z = (-2 (zeta(3, q) + zeta(3, 1 - q)) + 4 zeta(3)) / (2 D)^3. The field model's 128 reflections
    leave a tail below 1e-4 of it."""
    depth = 0.16
    group = sphere.reflection_group(128, depth)
    for h in (0.02, 0.07205, 0.1):
        q = h / depth
        odd, even = zeta(3, q) + zeta(3, 1 - q), 2 * zeta(3)
        want = np.array([-(odd + even), -2 * odd + 2 * even]) / (2 * depth) ** 3
        assert sphere.image_coupling(group[:2], -h) == pytest.approx(want, rel=1e-4)


def test_free_space_is_unchanged_bit_for_bit():
    """No images: the factors are exactly 1 and the series' readings identical."""
    a, c = 0.019, np.array([0.0, 0.0, -0.07])
    coef = sphere.coefficients(STEEL, SW, a, n_max=200)
    assert np.all(sphere.dipole_factors(coef[1], a, sphere.image_coupling(sphere.reflection_group(0, 0.16), c[2])) == 1.0)
    em = np.array([[0.02, 0.0, -0.05], [-0.02, 0.0, -0.05]])
    pts = np.array([[0.0, 0.02, -0.05], [0.0, -0.02, -0.05]])
    args = dict(dipole_order=0, multipole_order=0, depth_m=0.16)
    assert np.array_equal(sphere.tank_perturbation(1.0, c, a, coef, em, pts, **args),
                          sphere.tank_perturbation(1.0, c, a, coef, em, pts, self_consistent=False, **args))


def test_self_polarisation_against_a_boundary_element_solve_beside_one_plane():
    """A 10 mm steel sphere 3 mm under one insulating plane ((a / 2h)^3 = 0.057), emitters and
    sensors level with its centre: the readings of the series (the floor 1 km away) against the
    boundary-element solve with the plane's exact Green's function, which holds the sphere's whole
    interaction with its image. Left out, the self-polarisation is 5-7 % of each reading; in, the
    series is within 1 % (the rest: the multipoles' part of the interaction, of relative order
    a^2 / (2 h d) ~ 0.13 of the dipole's, and the mesh's error, which falls with the panels)."""
    a, cz = 0.01, -0.013
    c = np.array([0.0, 0.0, cz])
    coef = sphere.coefficients(STEEL, SW, a, n_max=400)
    rng = np.random.default_rng(1)
    src, pts = [], []
    for off in rng.uniform(-0.008, 0.008, (6, 2)):
        src.append([[off[0] + 0.03, off[1], cz], [off[0] - 0.03, off[1], cz]])
        pts.append([[off[0], off[1] + 0.03, cz], [off[0], off[1] - 0.03, cz]])
    src, pts = np.array(src), np.array(pts)

    def series(self_consistent):
        return np.array([np.subtract(*sphere.tank_perturbation(1.0, c, a, coef, s, p, dipole_order=1, multipole_order=1,
                                                               depth_m=1000.0, rel_tol=1e-14,
                                                               self_consistent=self_consistent))
                         for s, p in zip(src, pts)])

    solver = bem.BemSolver([bem.sphere_body("s", c, a, STEEL, panels=2560)], SW, planes=(0.0,))
    b = solver.perturbation(pts, src, np.array([1.0, -1.0]))
    truth = b[:, 0] - b[:, 1]
    plain = np.abs(series(False) / truth - 1).max()
    full = np.abs(series(True) / truth - 1).max()
    assert 0.05 < plain < 0.08
    assert full < 0.01
    assert full < plain / 6
