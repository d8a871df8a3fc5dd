"""Mapping every object: the metric on hand-computed cases, the dictionary fit on exact data, and
``electrolocate map`` end to end on a two-object scene (fast settings)."""

import json

import numpy as np
import pytest

from electrolocation.estimator import mapping as em
from electrolocation.lab.cli import main


# ----------------------------------------------------------------- the metric, by hand

def test_ospa_hand_cases():
    # identical sets: 0; both empty: 0; one empty: the cutoff
    assert em.ospa([[0, 0], [10, 0]], [[10, 0], [0, 0]], cutoff=20) == 0.0
    assert em.ospa(np.zeros((0, 2)), np.zeros((0, 2)), cutoff=20) == 0.0
    assert em.ospa(np.zeros((0, 2)), [[1, 1]], cutoff=20) == 20.0
    # one match 3-4-5 away and one object missed: (5 + 20) / 2 with p = 1
    assert em.ospa([[3, 4]], [[0, 0], [100, 100]], cutoff=20) == pytest.approx(12.5)
    # p = 2: sqrt((5^2 + 20^2) / 2)
    assert em.ospa([[3, 4]], [[0, 0], [100, 100]], cutoff=20, p=2) == pytest.approx(np.sqrt((25 + 400) / 2))
    # the distance is cut at the cutoff, and the assignment is the optimal one, not the greedy one:
    # found at 0 and 9; truth at 5 and 14. Greedy pairs (9, 5) = 4 then (0, 14) = 14: 18;
    # optimal (0, 5) + (9, 14) = 10, so OSPA = 10 / 2 = 5
    assert em.ospa([[0, 0], [9, 0]], [[5, 0], [14, 0]], cutoff=20) == pytest.approx(5.0)
    assert em.ospa([[0, 0]], [[50, 0]], cutoff=20) == pytest.approx(20.0)


def test_precision_recall_hand_cases():
    found, truth = [[0, 0], [30, 0], [100, 0]], [[2, 0], [31, 0]]
    r = em.precision_recall(found, truth, threshold=15)
    assert (r["matched"], r["precision"], r["recall"]) == (2, pytest.approx(2 / 3), 1.0)
    assert r["mean_error"] == pytest.approx(1.5)
    # one found object cannot match two truths; the matching maximises the pairs within the threshold:
    # found 0 and 12, truth 10 and -2: (0, -2) and (12, 10), both within 15
    r = em.precision_recall([[0, 0], [12, 0]], [[10, 0], [-2, 0]], threshold=15)
    assert r["matched"] == 2 and r["mean_error"] == pytest.approx(2.0)
    r = em.precision_recall([[0, 0]], [[20, 0]], threshold=15)
    assert r["matched"] == 0 and r["precision"] == 0.0 and r["recall"] == 0.0


def test_raster_covers_the_box_in_a_boustrophedon():
    from electrolocation.models.scene import Box
    p = em.raster_path(Box(-0.1, 0.1, -0.1, 0.1), 0.02)
    assert len(p) == 121 and np.allclose(p[:11, 1], -0.1) and np.allclose(p[11:22, 0], p[:11, 0][::-1])
    assert np.all(np.linalg.norm(np.diff(p, axis=0), axis=1) <= 0.02 + 1e-12)


# ----------------------------------------------------------------- the fit

def test_the_fit_finds_objects_in_exact_readings():
    """Readings made by the dictionary itself (two objects, no noise): found where they are."""
    from electrolocation.models.scene import Box, load_scene
    from electrolocation.twin.images import map_atoms
    scene = load_scene("large-delrin-fresh")
    atoms = map_atoms(scene)
    truth = [em.FoundObject(np.array([0.021, -0.013]), 0, 1.5), em.FoundObject(np.array([-0.032, 0.027]), 1, -2.0)]
    c = em.raster_path(Box(-0.06, 0.06, -0.06, 0.06), 0.012)
    z = em.predict(truth, atoms, c, scene.amplifier.rail_v)
    grid = em.candidate_grid(Box(-0.06, 0.06, -0.06, 0.06), 0.003, 0.0)
    found = em.fit_map(c, z, atoms, grid, sigma_v=0.4, rail_v=scene.amplifier.rail_v)
    assert len(found) == 2
    got = sorted(found, key=lambda o: o.amplitude)
    assert np.allclose(got[0].xy_m, truth[1].xy_m, atol=2e-4) and got[0].level == 1
    assert np.allclose(got[1].xy_m, truth[0].xy_m, atol=2e-4) and got[1].level == 0
    assert got[0].amplitude == pytest.approx(-2.0, rel=1e-2) and got[1].amplitude == pytest.approx(1.5, rel=1e-2)


def _toy_atoms():
    """One atom with an analytic image (x y exp(-r^2 / 2 s^2), antisymmetric like a sphere's): the
    statistics of the fit without the physics."""
    ax = np.arange(-0.08, 0.08 + 1e-9, 0.002)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    s = 0.015
    img = em.AtomImage(ax, ax, 4.0 * gx * gy / s ** 2 * np.exp(-(gx ** 2 + gy ** 2) / (2 * s ** 2)))
    return em.Atoms.from_atoms([em.Atom(kind="sphere", material="conductor", diameter_m=0.0127, depth_m=0.06,
                                        images=(img,))])


def test_spatial_sd_covers_a_correlated_model_error():
    """Readings of one object whose image carries a smooth relative error (a random field of 20 mm
    correlation, 15 % rms, as an object off the dictionary's grid leaves) plus white noise: over 60
    draws the Fisher sd, which takes the error as independent between readings, covers the position's
    error far less often than its 95 % says; the spatial covariance (estimator.map_model.
    spatial_covariance) covers it at about the stated rate, and is never below the Fisher sd."""
    atoms = _toy_atoms()
    from electrolocation.models.scene import Box
    c = em.raster_path(Box(-0.05, 0.05, -0.05, 0.05), 0.005)
    truth = np.array([0.004, -0.003])
    sigma, rel_err, length = 0.05, 0.15, 0.020
    box = (-0.07, 0.07, -0.07, 0.07)
    rng = np.random.default_rng(11)
    hit = {"fisher": 0, "spatial": 0}
    n = 60
    for _ in range(n):
        # a smooth random field by random Fourier features, rms 1, correlation length ~ ``length``
        k = rng.normal(0.0, 1.0 / length, (64, 2))
        ph = rng.uniform(0, 2 * np.pi, 64)
        field = np.sqrt(2.0 / 64) * np.cos(c @ k.T + ph).sum(axis=1)
        z0 = 2.0 * atoms.reading(0, truth[None, :] - c)
        z = z0 * (1.0 + rel_err * field) + rng.normal(0.0, sigma, len(c))
        sd = np.sqrt(em.noise_variance(z, sigma, 0.15))       # the error's size known, its correlation not
        start = [em.FoundObject(truth + rng.normal(0, 5e-4, 2), 0, 1.8)]
        fit = em._solve(start, atoms, c, z, sd, 1e9, box, spatial_m=em.MODEL_ERROR_LENGTH_M)[0][0]
        err = fit.xy_m - truth
        f_sd = np.sqrt(np.diag(fit.fisher["cov_m2"]))
        s_sd = np.sqrt(np.diag(fit.cov_m2))
        assert np.all(s_sd >= f_sd * (1 - 1e-9)) and np.all(np.isfinite(s_sd)) and np.all(s_sd > 0)
        hit["fisher"] += int(np.all(np.abs(err) <= 1.96 * f_sd))
        hit["spatial"] += int(np.all(np.abs(err) <= 1.96 * s_sd))
    # both axes within 1.96 sd: 0.90 if each is right and they are independent
    assert hit["fisher"] / n < 0.75, hit
    assert 0.80 <= hit["spatial"] / n <= 1.0, hit


# ----------------------------------------------------------------- the command

TWO = """
[scene]
name = "two-spheres"
task = "target"
[water]
conductivity_us_per_cm = 160
depth_mm = 160
[amplifier]
gain = 50000
input_noise_uv = 0.3
output_noise_mv = 400
[workspace]
x_mm = [-50, 50]
y_mm = [-50, 50]
[image]
half_width_mm = 50
step_mm = 4
[[objects]]
name = "steel"
shape = "sphere"
material = "440C"
diameter_mm = 19.05
position_mm = [20, 15, -63]
[[objects]]
name = "delrin"
shape = "sphere"
material = "delrin"
diameter_mm = 25.4
position_mm = [-25, -20, -66]
"""


def test_map_end_to_end_on_two_objects(tmp_path, capsys):
    scene = tmp_path / "two.toml"
    scene.write_text(TWO)
    png, rrd = tmp_path / "map.png", tmp_path / "map.rrd"
    code = main(["map", str(scene), "--explorer", "raster", "--spacing-mm", "12.5", "--json",
                 "--png", str(png), "--rrd", str(rrd)])
    out, err = capsys.readouterr()
    assert code == 0, err
    res = json.loads(out)
    assert res["steps"] == 81 and res["score"]["recall"] == 1.0 and res["score"]["precision"] == 1.0
    found = sorted(res["objects"], key=lambda o: o["x_mm"])
    assert found[0]["x_mm"] == pytest.approx(-25, abs=2) and found[0]["y_mm"] == pytest.approx(-20, abs=2)
    # the class, material and size from the scene's truth: a 25.4 mm Delrin and a 19.05 mm steel sphere
    assert [o["class"] for o in found] == ["sphere", "sphere"]
    assert found[0]["material"] == "insulator" and found[1]["material"] == "conductor"
    assert found[0]["diameter_mm"] == pytest.approx(25.4, rel=0.15) and found[1]["diameter_mm"] == pytest.approx(19.05, rel=0.15)
    assert all(0 < o["sd_mm"] < 5 and 0 < o["diameter_sd_mm"] < 10 for o in found)
    assert png.stat().st_size > 10_000
    from tests.rrd_read import read_rrd
    r = read_rrd(rrd)
    assert "truth/objects" in r.static and {"found/0", "found/1"} <= set(r.static)


def test_map_information_explorer_runs(tmp_path, capsys):
    scene = tmp_path / "two.toml"
    scene.write_text(TWO)
    code = main(["map", str(scene), "--steps", "25", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    res = json.loads(out)
    assert 20 <= res["steps"] <= 25 and res["controller"] == "information"
    assert set(res["score"]) >= {"ospa_mm", "precision", "recall"}


@pytest.mark.parametrize("argv,words", [
    (["map", "large-delrin-fresh", "--spacing-mm", "0.5"], "--spacing-mm"),
    (["map", "large-delrin-fresh", "--start", "500,0"], "--start"),
    (["scene", "large-delrin-fresh", "--out", "x.toml"], "--expand"),
])
def test_bad_options_are_one_line_exit_2(capsys, argv, words):
    code = main(argv)
    _, err = capsys.readouterr()
    assert code == 2 and words in err and len(err.strip().splitlines()) == 1


# ----------------------------------------------------------------- misreports (issue 30, section 2)

THREE_SMALL_STEEL = TWO.split("[[objects]]")[0] + "".join(f"""
[[objects]]
name = "steel_{k}"
shape = "sphere"
material = "440C"
diameter_mm = 12.7
position_mm = [{x}, {y}, -60]
""" for k, (x, y) in enumerate([(25, 20), (-25, 15), (0, -25)]))


def _map_json(capsys, argv):
    code = main(argv + ["--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "NaN" not in out and "Infinity" not in out
    return json.loads(out)


def _explored_and_sane(res):
    """Every reported object inside the explored area (the readings' box + the 20 mm reach) with a
    finite, positive sd."""
    path = np.array(res["path_mm"])
    lo, hi = path.min(axis=0) - 20.0, path.max(axis=0) + 20.0
    for o in res["objects"]:
        assert lo[0] <= o["x_mm"] <= hi[0] and lo[1] <= o["y_mm"] <= hi[1], o
        assert np.isfinite(o["sd_mm"]) and o["sd_mm"] > 0, o


def test_one_sphere_maps_to_one_object(tmp_path, capsys):
    """large-steel-fresh with Eq. 1's field, default settings: one sphere, one object (three were
    reported, one at (91.4, -42.5) mm, where no reading was taken). Under Eq. 1 the dictionary's
    12.7 mm atom is the 38.1 mm sphere's image scaled (Eq. 1 scales with a^3), so one atom fits it."""
    from electrolocation.models.scene import load_scene
    scene = tmp_path / "large-steel-fresh-dipole.toml"
    scene.write_text(load_scene("large-steel-fresh").with_field("dipole").to_toml())
    res = _map_json(capsys, ["map", str(scene)])
    _explored_and_sane(res)
    assert len(res["objects"]) == 1
    assert res["score"]["precision"] == 1.0 and res["score"]["recall"] == 1.0


@pytest.mark.parametrize("argv", [
    # seed 0 placed the sphere 3.5 mm deeper than set, between two atoms' depths: with the depth on the
    # dictionary's grid it also reported an 8 mm insulator at (-63, 45) mm, on the explored area's edge,
    # taking up the nearer atom's residual on the sphere's shoulders (2 log LR 26.7 against 21.3; with
    # the depth interpolated, 15.5); seed 7 placed it 3 mm higher, its top at the tips, above every atom:
    # it came out as an insulator
    pytest.param([], id="default-settings"),
    pytest.param(["--seed", "7"], id="seed-7-sphere-at-the-tips"),
    pytest.param(["--explorer", "raster", "--spacing-mm", "15"], id="raster-15mm"),
])
def test_one_sphere_maps_to_one_object_on_the_exact_field(capsys, argv):
    """large-steel-fresh on its exact field (a 38.1 mm steel sphere 3 mm under the tips, whose near
    field is not a scaled 12.7 mm sphere's: with one atom size it came out as two objects): one
    object, a conductor sphere, its diameter that of the scene's sphere."""
    from electrolocation.models.scene import load_scene
    truth = load_scene("large-steel-fresh").objects[0]
    res = _map_json(capsys, ["map", "large-steel-fresh", *argv])
    _explored_and_sane(res)
    assert len(res["objects"]) == 1
    o = res["objects"][0]
    assert (o["class"], o["material"]) == ("sphere", "conductor")
    assert o["diameter_mm"] == pytest.approx(2e3 * truth.radius_m, rel=0.15)
    assert res["score"]["mean_error_mm"] < 3.0       # from the sphere as this run placed it


def test_three_small_spheres_no_phantoms(tmp_path, capsys):
    """Three 12.7 mm steel spheres: all three found, nothing that is not there."""
    scene = tmp_path / "three.toml"
    scene.write_text(THREE_SMALL_STEEL)
    res = _map_json(capsys, ["map", str(scene)])
    _explored_and_sane(res)
    assert res["score"]["recall"] == 1.0 and res["score"]["precision"] == 1.0, res["score"]


@pytest.mark.slow
def test_six_columns_nothing_kilometres_away(capsys):
    """global-six-cylinders, default settings: no object outside the explored area, no sd 0, the
    six columns and nothing else within 15 mm (5 of 10 objects were reported kilometres away, sd 0.0 mm)."""
    res = _map_json(capsys, ["map", "global-six-cylinders"])
    _explored_and_sane(res)
    assert res["score"]["recall"] >= 0.95 and res["score"]["precision"] >= 0.95, res["score"]





def test_unmodelled_shape_is_named_in_a_warning(tmp_path, capsys):
    """A flat triaxial ellipsoid (semi-axes 20, 12, 5 mm) is neither a sphere, a capsule nor a column:
    the warning names it, and what is reported stays in the explored area with a finite sd."""
    text = TWO.replace('''shape = "sphere"
material = "delrin"
diameter_mm = 25.4''', '''shape = "ellipsoid"
material = "delrin"
semi_axes_mm = [20, 12, 5]''')
    scene = tmp_path / "ell.toml"
    scene.write_text(text)
    code = main(["map", str(scene), "--explorer", "raster", "--spacing-mm", "12.5", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "not modelled" in err and "'delrin' (ellipsoid" in err
    res = json.loads(out)
    assert any("'delrin' (ellipsoid" in w for w in res["warnings"])
    _explored_and_sane(res)


def test_a_flat_ellipsoid_is_a_capsule_and_is_not_warned_about(tmp_path):
    from electrolocation.lab.mapping import object_class, object_yaw_deg, unmodelled
    from electrolocation.models.scene import load_scene, parse_scene
    cap = load_scene("capsule-steel-fresh")
    assert object_class(cap.objects[0]) == "capsule" and unmodelled(cap) == []
    assert object_yaw_deg(cap.objects[0]) == pytest.approx(30.0, abs=1e-6)      # the scene's euler_deg [0, 90, 30]
    tilted = parse_scene(TWO.replace('''shape = "sphere"
material = "delrin"
diameter_mm = 25.4''', '''shape = "ellipsoid"
material = "delrin"
semi_axes_mm = [20, 8, 8]
euler_deg = [0, 45, 0]'''), source="tilted")
    assert object_class(tilted.objects[1]) is None and "'delrin'" in unmodelled(tilted)[0]


@pytest.mark.slow
def test_capsule_at_its_yaw(capsys):
    """capsule-steel-fresh: the 30 x 12 mm steel capsule yawed 30 degrees (its STL's equivalent
    ellipsoid, as the field models it) is found as one conductor capsule at its position and yaw."""
    from electrolocation.lab.mapping import object_yaw_deg
    from electrolocation.models.scene import load_scene
    t = load_scene("capsule-steel-fresh").objects[0]
    res = _map_json(capsys, ["map", "capsule-steel-fresh", "--explorer", "raster", "--spacing-mm", "12.5"])
    _explored_and_sane(res)
    assert len(res["objects"]) == 1, res["objects"]
    o = res["objects"][0]
    assert (o["class"], o["material"]) == ("capsule", "conductor")
    assert res["score"]["mean_error_mm"] < 3.0       # from the capsule as this run placed it
    assert abs((o["yaw_deg"] - object_yaw_deg(t) + 90) % 180 - 90) < 5.0
    assert 0 < o["yaw_sd_deg"] < 5.0 and np.isfinite(o["yaw_sd_deg"])
