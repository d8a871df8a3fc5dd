"""The boundary-element objects in FieldModel ([field] shapes / spheres = "bem" under model = "exact"):
against closed forms (the ellipsoid's polarisation tensor in a uniform field) and a second method (the
exact sphere series through FieldModel), the dipole mode untouched, the metadata naming "bem", and a
bad mesh refused in one line before any reading."""

from pathlib import Path
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from electrolocation.models.scene import Box, ImageGrid, SceneError, load_scene, parse_scene
from electrolocation.twin.field import FieldModel, field_metadata, object_models, polarisation_tensor

OBJECT = """[[objects]]
name = "spindle"
shape = "ellipsoid"
semi_axes_mm = [9, 5, 3]
euler_deg = [20, 35, 50]
material = "440C"
position_mm = [0, 0, -150]

"""


def _ellipsoid_text(obj: str = OBJECT) -> str:
    """The capsule scene in free space (a 400 mm deep tank, no mirrors) with ``obj`` for its target,
    the ellipsoids and meshes by the boundary-element solve."""
    text = Path(load_scene("capsule-steel-fresh").source).read_text(encoding="utf-8")
    head, tail = text.split("[[objects]]", 1)
    text = head + obj + "[workspace]" + tail.split("[workspace]", 1)[1]
    text = text.replace("depth_mm = 160", "depth_mm = 400", 1).replace("boundary_images = true", "boundary_images = false", 1)
    return text.replace('model = "exact"', 'model = "exact"\nshapes = "bem"', 1)


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    """The carriage tables go to a fresh folder, never the user's cache."""
    monkeypatch.setenv("ELECTROLOCATION_CACHE", str(tmp_path / "cache"))


def _bem_scene(name: str, key: str) -> object:
    sc = load_scene(name)
    return parse_scene(Path(sc.source).read_text(encoding="utf-8").replace('model = "exact"', f'model = "exact"\n{key}', 1), source=sc.source)


def test_ellipsoid_far_from_the_tips_is_its_closed_form_tensor():
    """Emitters 1 m away (a uniform field at the ellipsoid), the sensors 150 mm from it: the solve is
    the closed-form dipole (A E) . r / r^3 of Eq. 1 for ellipsoids, exact in a uniform field (the
    exterior's higher terms ~ (a1^2 - a3^2) / r^2 < 0.4 %, the 2,000-panel mesh's ~0.3 %)."""
    sc = parse_scene(_ellipsoid_text(), source="ellipsoid.toml")
    assert object_models(sc) == ("bem",)
    fm = FieldModel(sc, bem_table=False)
    obj, c = sc.objects[0], np.array(sc.objects[0].position_m)
    tensor = polarisation_tensor(obj, fm.sigma_w)
    assert np.abs(tensor - np.diag(np.diag(tensor))).max() > 0.1 * np.abs(tensor).max()   # a rotated tensor
    rng = np.random.default_rng(3)
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = 1.0
        ep, en = c + 1.0 * e, c - 1.0 * e
        dirs = rng.standard_normal((6, 3))
        pts = c + 0.15 * dirs / np.linalg.norm(dirs, axis=1)[:, None]
        got = fm.perturbation(pts[None], ep[None], en[None])[0]
        e_f = fm.field(c, ep, en)
        r = pts - c
        want = r @ (tensor @ e_f) / np.linalg.norm(r, axis=1) ** 3
        assert np.abs(got - want).max() < 0.01 * np.abs(want).max()


def test_bem_sphere_matches_the_series_through_field_model():
    """The 12.7 mm steel sphere 3 mm under the tips in the mirrored tank: the boundary-element
    sphere (spheres = "bem", 2,000 panels) against its exact series (twin.sphere, reflections to
    convergence), both through FieldModel's readings: within the BEM's stated 0.5 % of the peak."""
    series = FieldModel(load_scene("small-steel-fresh"))
    sc = _bem_scene("small-steel-fresh", 'spheres = "bem"')
    assert object_models(sc) == ("bem",) and field_metadata(sc)["target"] == "target: bem"
    fm = FieldModel(sc, bem_table=False)
    xs = np.linspace(-0.03, 0.03, 7)
    gx, gy = np.meshgrid(xs, xs)
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
    want = series.carriage_signal_v(xy)
    got = fm.carriage_signal_v(xy)
    peak = np.abs(want).max()
    assert np.abs(got - want).max() < 5e-3 * peak
    # the twin's one-pose reading is the same solve, and the image's sensor-frame readings too
    tips = np.ascontiguousarray(fm._tip_offsets + np.array([*xy[10], 0.0]))
    assert fm.tips_signal_v(tips) == pytest.approx(got[10], rel=1e-10)
    rel = np.asarray(sc.truth_xy_m) - xy[:5]
    assert np.allclose(fm.sensor_frame_signal_v(rel), got[:5], rtol=1e-10, atol=0)
    # no analytic slope for the bem objects: None, the caller takes central differences
    assert fm.sensor_frame_slope_v(rel) is None and fm.sensor_frame_slope_point(0.0, 0.0) is None


def test_moved_bem_object_is_the_solve_at_its_new_place():
    """A horizontal move of the bem objects is the carriage moved the other way; any other move
    gets its own solver: both against a model built with the object there."""
    sc = _bem_scene("small-steel-fresh", 'spheres = "bem"')
    fm = FieldModel(sc, bem_table=False)
    xy = np.array([[0.004, -0.007], [0.015, 0.01]])
    for shift in ((0.003, -0.002, 0.0), (0.0, 0.0, -0.004)):
        obj = sc.objects[0]
        moved = replace(obj, position_m=tuple(p + d for p, d in zip(obj.position_m, shift)))
        want = FieldModel(replace(sc, objects=(moved,)), bem_table=False).carriage_signal_v(xy)
        got = fm.carriage_signal_v(xy, centres_m=np.array([moved.position_m]))
        assert np.allclose(got, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())


def test_bem_keys_need_the_exact_model_and_the_dipole_mode_ignores_nothing():
    sc = load_scene("capsule-steel-fresh")
    text = Path(sc.source).read_text(encoding="utf-8").replace('model = "exact"', 'model = "dipole"\nshapes = "bem"', 1)
    with pytest.raises(SceneError) as err:
        parse_scene(text, source="capsule.toml")
    assert "field.shapes" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(SceneError, match="field.spheres"):
        parse_scene(Path(sc.source).read_text(encoding="utf-8").replace('model = "exact"', 'model = "exact"\nspheres = "boundary"', 1), source="c.toml")
    # the keys' defaults change nothing: the exact model as before (meshes their dipoles)
    assert object_models(sc) == ("mesh-ellipsoid-dipole",)
    assert "shapes" in field_metadata(sc) and field_metadata(sc)["shapes"] == "dipole"
    # with_field keeps the keys under "exact" and drops them for "dipole"
    bem = _bem_scene("small-steel-fresh", 'spheres = "bem"')
    assert parse_scene(bem.with_field("exact").to_toml(), source="x.toml").field_spheres == "bem"
    dip = bem.with_field("dipole")
    assert dip.field_spheres == "series" and object_models(dip) == ("dipole",)


def test_bad_mesh_is_refused_in_one_line_naming_the_file_and_object(tmp_path):
    """Two overlapping boxes in one STL: watertight, a positive volume (the loader takes it), but it
    self-intersects, which the boundary-element surface cannot be: refused when the field is set up,
    before any reading, naming the file and the object."""
    a = trimesh.creation.box(extents=(10, 6, 6))
    b = trimesh.creation.box(extents=(6, 10, 6))
    bad = trimesh.util.concatenate([a, b])
    path = tmp_path / "crossed.stl"
    bad.export(path)
    text = _ellipsoid_text(OBJECT.replace('shape = "ellipsoid"\nsemi_axes_mm = [9, 5, 3]',
                                          f'shape = "mesh"\nmesh = "{path}"\nmesh_unit_mm = 1'))
    sc = parse_scene(text, source="crossed.toml")
    assert object_models(sc) == ("bem",)
    with pytest.raises(SceneError) as err:
        FieldModel(sc, bem_table=False)
    msg = str(err.value)
    assert "\n" not in msg and "crossed.toml" in msg and "'spindle'" in msg and str(path) in msg
    assert "self-intersects" in msg


def test_carriage_table_is_the_direct_solve_and_is_cached_by_geometry(tmp_path):
    """The table built at set-up (a small box here) reads within 1e-3 of the peak of direct solves
    (docs/bem.md: 3.7e-4 at 2 mm); a second model of the same geometry loads it from the cache,
    the same numbers; another geometry builds its own; off-table poses are direct solves."""
    sc = _bem_scene("small-steel-fresh", 'spheres = "bem"')
    sc = replace(sc, workspace=Box(-0.01, 0.01, -0.01, 0.01), image_grid=ImageGrid(0.008, 0.004))
    fm = FieldModel(sc)
    assert fm.bem_table_source.startswith("built")
    direct = FieldModel(sc, bem_table=False)
    xy = np.random.default_rng(5).uniform(-0.009, 0.009, (40, 2))
    got, want = fm.carriage_signal_v(xy), direct.carriage_signal_v(xy)
    assert np.abs(got - want).max() < 1e-3 * np.abs(want).max()
    tips = np.ascontiguousarray(fm._tip_offsets + np.array([*xy[3], 0.0]))
    assert fm.tips_signal_v(tips) == pytest.approx(got[3], rel=1e-12)
    again = FieldModel(sc)
    assert again.bem_table_source.startswith("cache") and not again._bem_solvers     # no assembly
    assert np.array_equal(again.carriage_signal_v(xy), got)
    far = np.array([[0.03, -0.02]])                     # off the table: a direct solve
    assert fm.carriage_signal_v(far)[0] == pytest.approx(direct.carriage_signal_v(far)[0], rel=1e-12)
    lower = replace(sc, objects=(replace(sc.objects[0], position_m=(0.0, 0.0, -0.07)),))
    assert FieldModel(lower).bem_table_source.startswith("built")


def test_too_many_bem_objects_are_refused_before_any_solve():
    """spheres = "bem" on the 20-pebble clutter scene: 21 objects of 2,000 panels each exceed
    BEM_MAX_PANELS; one line, before any surface is built."""
    sc = _bem_scene("clutter-20-large-delrin-fresh", 'spheres = "bem"')
    with pytest.raises(SceneError) as err:
        FieldModel(sc, bem_table=False)
    assert "\n" not in str(err.value) and "more than 8000" in str(err.value) and "more" in str(err.value)


def test_off_table_readings_through_the_reduced_response_equal_the_full_solve(monkeypatch):
    """A misaligned rig's readings (every tip moved by up to 1 mm, off the carriage's pattern) are
    direct solves; once a solver has served BEM_REDUCE_AFTER of them they go through its reduced
    response (BemSolver.reduce over the emitters' box): within the stated 1e-4 of the peak of the
    full LU solve of the same equations, and emitters outside the box take the full solve exactly."""
    from electrolocation.twin import field_bem_objects
    from electrolocation.twin.bem_response import ReducedResponse
    sc = _bem_scene("small-steel-fresh", 'spheres = "bem"')
    fm = FieldModel(sc, bem_table=False)
    solver = fm._bem_solver(fm._bem_centres)
    rng = np.random.default_rng(11)
    n = 120
    xy = rng.uniform(-0.04, 0.04, (n, 2))
    tips = fm._tip_offsets[None] + np.c_[xy, np.zeros(n)][:, None] + rng.uniform(-1e-3, 1e-3, (n, 4, 3))
    tips = tips[solver.clear_mask(tips.reshape(-1, 3)).reshape(n, 4).all(axis=1)]
    assert len(tips) > 80
    d = solver.perturbation(tips[:, 2:4], tips[:, 0:2], np.array([fm.k, -fm.k]), check=False)
    full = d[:, 0] - d[:, 1]
    peak = np.abs(full).max()
    # below the threshold: the LU itself
    first = fm.site_signal_v(tips[:3, 0], tips[:3, 1], tips[:3, 2], tips[:3, 3])
    assert not isinstance(fm._bem_reduced[solver], ReducedResponse)
    assert np.allclose(first, full[:3], rtol=1e-10, atol=0)
    monkeypatch.setattr(field_bem_objects, "BEM_REDUCE_AFTER", 0)
    got = fm.site_signal_v(tips[:, 0], tips[:, 1], tips[:, 2], tips[:, 3])
    red = fm._bem_reduced[solver]
    assert isinstance(red, ReducedResponse) and 0 < red.rank < solver.panels
    assert red.contains(tips[:, :2]).all()
    assert np.abs(got - full).max() < 1e-4 * peak
    assert np.abs(got - full).max() > 0                       # the reduced form, not the LU
    # the twin's one-pose reading takes the same path (its products compiled in float32, not the BLAS's)
    one = np.ascontiguousarray(tips[0])
    assert abs(fm.tips_signal_v(one) - full[0]) < 1e-4 * peak
    # emitters out of the box (a carriage 10 mm lower): the full solve
    low = tips[:4] + np.array([0.0, 0.0, -0.01])
    assert not red.contains(low[:, :2]).any()
    d = solver.perturbation(low[:, 2:4], low[:, 0:2], np.array([fm.k, -fm.k]), check=False)
    got = fm.site_signal_v(low[:, 0], low[:, 1], low[:, 2], low[:, 3])
    assert np.allclose(got, d[:, 0] - d[:, 1], rtol=1e-10, atol=0)
