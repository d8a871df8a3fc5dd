"""The map's dictionary (electrolocation.twin.map_atoms) against the field it is computed from, and
the fit's class, size and yaw against a scene's truth on readings of the twin's own field."""

from dataclasses import replace

import numpy as np
import pytest

from electrolocation.estimator import mapping as em
from electrolocation.models.scene import load_scene
from electrolocation.twin import map_atoms as ma


def _points(n=40, seed=0, half=0.05):
    return np.random.default_rng(seed).uniform(-half, half, (n, 2))


def test_capsule_reading_at_any_yaw_is_its_three_images():
    """A flat ellipsoid's dipole is linear in its polarisation tensor, so the reading at yaw y is
    M + cos 2y C + sin 2y S of the readings at 0, 45 and 90 degrees: checked against the field
    model's reading of the ellipsoid turned to 30 and -65 degrees, each contrast."""
    scene = load_scene("large-delrin-fresh")
    rel = _points()
    for conductor in (True, False):
        r0, r90, r45 = (ma._signal(scene, ma.capsule_object(scene, 0.012, 2.64, 0.004, y, conductor), rel)
                        for y in (0.0, np.pi / 2, np.pi / 4))
        m, c, s = (r0 + r90) / 2, (r0 - r90) / 2, r45 - (r0 + r90) / 2
        for yaw in np.radians([30.0, -65.0]):
            direct = ma._signal(scene, ma.capsule_object(scene, 0.012, 2.64, 0.004, yaw, conductor), rel)
            assert np.allclose(m + np.cos(2 * yaw) * c + np.sin(2 * yaw) * s, direct, rtol=0, atol=1e-9 * np.abs(direct).max())
            assert np.abs(direct - r0).max() > 0.05 * np.abs(direct).max()        # the yaw does change the reading


def test_sphere_quarter_mirrors_to_the_full_grid():
    """The exact sphere's image, computed on a quarter and mirrored (antisymmetric in x and y), is
    the image computed on every cell."""
    scene = load_scene("large-steel-fresh")
    obj = ma.sphere_object(scene, 0.0381, 0.003, True)
    quarter = ma.grid_signal(scene, obj, antisymmetric=True, half_width_m=0.02, step_m=0.004)
    full = ma.grid_signal(scene, obj, antisymmetric=False, half_width_m=0.02, step_m=0.004)
    assert np.allclose(quarter, full, rtol=0, atol=1e-9 * np.abs(full).max())


def test_near_field_atom_is_not_a_scaled_small_one():
    """Why the dictionary has sizes: on the exact field the 38.1 mm sphere 3 mm under the tips is
    not the 12.7 mm atom at its centre's depth scaled (the higher multipoles, docs/physics.md);
    the 38.1 mm atom is the sphere itself."""
    scene = load_scene("large-steel-fresh").with_amplifier(gain=1.0)
    atoms = ma.dictionary(scene, cache=False, spec={**ma.default_spec(columns=False, capsules=False),
                                                     "sphere_diameters_m": [0.0127, 0.0381], "sphere_gaps_m": [0.003, 0.0157]})
    rel = _points(200, half=0.06)
    z = ma._signal(scene, ma.sphere_object(scene, 0.0381, 0.003, True), rel)
    by = {(e.diameter_m, round(e.depth_m, 4), e.material): lv for lv, e in enumerate(atoms.entries)}
    depth = round(scene.electrodes.depth_m + 0.003 + 0.0381 / 2, 4)
    for d, want in ((0.0381, 1e-3), (0.0127, 0.1)):      # 1e-3: the bicubic spline between the 2 mm cells
        col = atoms.reading(by[(d, depth, "conductor")], -rel)
        amp = col @ z / (col @ col)
        rel_err = np.linalg.norm(z - amp * col) / np.linalg.norm(z)
        assert (rel_err < want) if d == 0.0381 else (rel_err > want), (d, rel_err)


@pytest.mark.slow
def test_fit_tells_a_capsule_from_a_sphere_on_the_twins_field():
    """Readings of the twin's own field (exact series for the sphere, the ellipsoid model for the
    capsule, the rails applied, the amplifier's noise) over a raster: a 25.4 mm Delrin sphere and a
    steel capsule (the capsule scene's, yawed 40 degrees). The fit finds two objects where they
    are, the sphere an insulator of its diameter, the capsule a conductor at its yaw."""
    from electrolocation.models.scene import Box, SceneObject
    from electrolocation.twin.field import FieldModel
    from electrolocation.lab.mapping import map_dictionary
    base = load_scene("large-delrin-fresh")
    tips = base.electrodes.depth_m
    sphere = SceneObject(name="delrin", shape="sphere", position_m=(-0.03, -0.02, -(tips + 0.005 + 0.0127)),
                         radius_m=0.0127, conductivity_s_per_m=1e-13)
    cap = replace(ma.capsule_object(base, 0.0129, 2.64, 0.004, np.radians(40.0), True), name="steel capsule",
                  conductivity_s_per_m=1.0 / 60e-8)
    cap = replace(cap, position_m=(0.028, 0.025, cap.position_m[2]))
    scene = replace(base, objects=(sphere, cap), imperfections=replace(base.imperfections, enabled=False))
    c = em.raster_path(Box(-0.07, 0.07, -0.07, 0.07), 0.01)
    sigma, rail = scene.amplifier.noise_v, scene.amplifier.rail_v
    z = np.clip(FieldModel(scene).carriage_signal_v(c) * scene.amplifier.gain, -rail, rail)
    z = z + np.random.default_rng(1).normal(0.0, sigma, len(z))
    atoms = map_dictionary(scene, columns=False)
    grid = em.candidate_grid(Box(-0.07, 0.07, -0.07, 0.07), 0.003, 0.0)
    found = em.fit_map(c, z, atoms, grid, sigma_v=sigma, rail_v=rail)
    assert len(found) == 2, [(o.xy_m, atoms.kind(o.level)) for o in found]
    s = min(found, key=lambda o: np.linalg.norm(o.xy_m - sphere.position_m[:2]))
    k = min(found, key=lambda o: np.linalg.norm(o.xy_m - cap.position_m[:2]))
    assert np.linalg.norm(s.xy_m - sphere.position_m[:2]) < 0.002 and np.linalg.norm(k.xy_m - cap.position_m[:2]) < 0.002
    assert (s.identity["class"], s.identity["material"]) == ("sphere", "insulator")
    assert s.identity["diameter_m"] == pytest.approx(0.0254, rel=0.10)
    assert (k.identity["class"], k.identity["material"]) == ("capsule", "conductor")
    assert abs(np.degrees(k.identity["yaw_rad"]) - 40.0) < 3.0
    for o in found:
        i = o.identity
        assert np.isfinite(i["diameter_sd_m"]) and i["diameter_sd_m"] > 0 and i["p_class"] > 0.5
    assert 0 < k.identity["yaw_sd_rad"] < np.radians(5.0)


def test_depth_between_two_atoms_is_interpolated():
    """A 38.1 mm steel sphere with its top 6.25 mm under the tips, between the atoms' 5.5 and 7 mm: its
    reading (the field model's exact series at that depth, an independent computation) is fitted by
    either atom alone with a residual of first order in the depth step, and by the two interpolated
    (estimator.map_model.interpolate_depth) with one of second order: below a third of the better
    atom's, and the depth found between the two, within 0.3 mm of the sphere's."""
    scene = load_scene("large-steel-fresh").with_amplifier(gain=1.0)
    gaps = [0.0055, 0.007]
    atoms = ma.dictionary(scene, cache=False, spec={**ma.default_spec(columns=False, capsules=False),
                                                     "sphere_diameters_m": [0.0381], "sphere_gaps_m": gaps})
    c = -_points(300, seed=3, half=0.07)                 # carriage positions, the sphere at the origin
    z = ma._signal(scene, ma.sphere_object(scene, 0.0381, 0.00625, True), -c)
    sd = np.full(len(z), 1e-3 * np.abs(z).max())
    box = (-0.1, 0.1, -0.1, 0.1)
    by = {round(e.depth_m - scene.electrodes.depth_m - 0.0381 / 2, 5): lv for lv, e in enumerate(atoms.entries)
          if e.material == "conductor"}
    alone = {}
    for g in gaps:
        fit, chi2, _ = em._solve([em.FoundObject(np.array([0.001, -0.001]), by[round(g, 5)], 1.0)], atoms, c, z, sd, 1e9, box)
        alone[g] = (fit, chi2)
    g_best = min(alone, key=lambda g: alone[g][1])
    fit, chi2 = em.interpolate_depth(alone[g_best][0], 0, atoms, c, z, sd, 1e9, box, alone[g_best][1])
    assert fit[0].level2 is not None and 0 < fit[0].depth_t <= 0.5
    assert chi2 < alone[g_best][1] / 9              # the residual's rms below a third
    true_depth = scene.electrodes.depth_m + 0.00625 + 0.0381 / 2
    assert em.object_depth_m(atoms, fit[0]) == pytest.approx(true_depth, abs=3e-4)
    assert np.linalg.norm(fit[0].xy_m) < 1e-4 and fit[0].amplitude == pytest.approx(1.0, abs=0.05)
