"""The refined column mesh (twin.bem_mesh.column_body(fine_sections=...)) and the clearance rule
without a solve (twin.bem_mesh.Clearance).

Expected values: the 2-D cylinder's closed-form dipole in a horizontal uniform field (a column from
floor to surface between the two insulating planes sees the 2-D problem at every depth), the mesh's
own geometry (watertight, outward, the sides it was asked for), and the solver's own rule.
"""

import numpy as np
import pytest

from electrolocation.twin import bem
from electrolocation.twin.field import contrast_cylinder

SW = 0.016                      # fresh water, 160 uS/cm (paper V-B)
STEEL, DELRIN = 1.0 / 60e-8, 1e-13
DEPTH, FOCUS = 0.16, -0.05      # the tank's water depth, the electrodes' depth (paper V-A)


def ring_sides(body):
    """{height: sides} of a column's rings (its side's vertices, the two cap centres left out)."""
    v = body.vertices[:-2]
    zs, counts = np.unique(np.round(v[:, 2], 12), return_counts=True)
    return dict(zip(zs, counts))


def test_refined_column_is_closed_outward_and_fine_only_near_the_focus():
    b = bem.column_body("c", (0.01, -0.02), 0.008, DEPTH, STEEL, focus_z_m=FOCUS, fine_sections=64)
    bem._check_body(b, (0.0, -DEPTH))              # watertight with its caps, outward, no crossing
    sides = ring_sides(b)
    near = [n for z, n in sides.items() if abs(z - FOCUS) <= bem.COLUMN_FINE_HALF_HEIGHT_M]
    assert set(near) == {64}
    assert sides[min(sides)] == sides[max(sides)] == bem.COLUMN_SECTIONS
    assert set(sides.values()) == {16, 32, 64}
    # square panels at the focus: a ring's height is the polygon's side there
    zs = np.array(sorted(sides))
    i = int(np.argmin(np.abs(zs - FOCUS)))
    assert zs[i + 1] - zs[i] == pytest.approx(2 * np.pi * 0.008 / 64, rel=1e-9)
    # the panels by the electrodes are a quarter the default mesh's size, so the clearance is too
    plain = bem.column_body("c", (0.01, -0.02), 0.008, DEPTH, STEEL, focus_z_m=FOCUS)
    tip = np.array([[0.01 + 0.008 + 0.004, -0.02, FOCUS]])          # 4 mm from the surface
    assert not bem.Clearance([plain], bem.MIN_CLEARANCE_RATIO).clear_mask(tip)[0]
    assert bem.Clearance([b], bem.MIN_CLEARANCE_RATIO).clear_mask(tip)[0]


@pytest.mark.parametrize("st", [STEEL, DELRIN])
def test_refined_column_between_surface_and_floor_is_the_2d_cylinder(st):
    # dphi = chi2 a^2 E0 . r_h / |r_h|^2 at every depth (as tests/twin/test_bem.py for the plain mesh)
    a = 0.012
    s = bem.BemSolver([bem.column_body("c", (0, 0), a, DEPTH, st, focus_z_m=FOCUS, fine_sections=32)], SW,
                      planes=(0.0, -DEPTH))
    nu = s.density(-s.centroids[:, :1])
    pts = np.array([[[1.3 * a, 0, FOCUS], [1.5 * a * np.cos(1), 1.5 * a * np.sin(1), -0.03], [0, -3 * a, -0.14]]])
    exact = float(contrast_cylinder(st, SW)) * a * a * pts[0, :, 0] / np.sum(pts[0, :, :2] ** 2, axis=1)
    np.testing.assert_allclose(s.potential(pts, nu)[0], exact, atol=0.02 * np.abs(exact).max())


def test_clearance_without_a_solve_is_the_solvers_rule():
    body = bem.sphere_body("s", (0, 0, -0.07), 0.0127, STEEL, panels=320)
    s = bem.BemSolver([body], SW, planes=(0.0, -DEPTH))
    pts = np.random.default_rng(2).uniform([-0.03, -0.03, -0.09], [0.03, 0.03, -0.05], (500, 3))
    mask = bem.Clearance([body], bem.MIN_CLEARANCE_RATIO).clear_mask(pts)
    assert 0 < mask.sum() < len(pts)
    np.testing.assert_array_equal(mask, s.clear_mask(pts))
    r = np.linalg.norm(pts - [0, 0, -0.07], axis=1)
    sure = np.abs(r - 0.0127) > 0.03 * 0.0127          # clear of the polyhedron's facets
    np.testing.assert_array_equal((s.inside(pts) >= 0)[sure], (r < 0.0127)[sure])
    with pytest.raises(bem.BemError):
        s.check_clear(pts[~mask][:1])
    s.check_clear(pts[mask])


def test_bad_refinement_is_refused():
    for kw in (dict(fine_sections=48), dict(fine_sections=24), dict(fine_sections=32, focus_z_m=None)):
        with pytest.raises(bem.BemError, match="fine_sections"):
            bem.column_body("c", (0, 0), 0.008, DEPTH, STEEL, **{"focus_z_m": FOCUS, **kw})
