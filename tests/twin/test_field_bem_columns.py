"""The vertical columns in FieldModel's boundary-element solve ([field] columns = "bem", model =
"exact"): against the 2-D cylinder's closed form (the solver FieldModel builds, in a horizontal uniform
field), against the line dipoles where a thin column is far from the tips (the far field both share),
the poses the mesh cannot serve read by the line dipoles, the carriage table cached by geometry, and
the key refused in one line where it cannot apply."""

from pathlib import Path

import numpy as np
import pytest

from electrolocation.models.scene import SceneError, load_scene, parse_scene
from electrolocation.twin import bem
from electrolocation.twin.field import FieldModel, contrast_cylinder, field_metadata, object_models


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    """The carriage tables go to a fresh folder, never the user's cache."""
    monkeypatch.setenv("ELECTROLOCATION_CACHE", str(tmp_path / "cache"))


def _text(columns: str = 'columns = "bem"', keep=("graphite_10mm",), box_mm: int = 100) -> str:
    """The six-column map with only the columns ``keep``, ``columns`` under [field], and the
    workspace +-``box_mm`` (start and image boxes inside it)."""
    text = Path(load_scene("global-six-cylinders").source).read_text(encoding="utf-8")
    head, rest = text.split("[[objects]]", 1)
    objs = ["[[objects]]" + o for o in ("[[objects]]" + rest.split("[workspace]", 1)[0]).split("[[objects]]")[1:]]
    objs = [o for o in objs if any(f'"{k}"' in o for k in keep)]
    tail = (f"[workspace]\nx_mm = [-{box_mm}, {box_mm}]\ny_mm = [-{box_mm}, {box_mm}]\n\n[start]\n"
            f"x_mm = [-{box_mm // 2}, {box_mm // 2}]\ny_mm = [-{box_mm // 2}, {box_mm // 2}]\n\n"
            f"[image]\nhalf_width_mm = {int(box_mm * 1.6)}\nstep_mm = 4\n")
    head = head.replace('model = "exact"', f'model = "exact"\n{columns}', 1)
    return head + "".join(objs) + tail


def test_the_solver_of_bem_columns_is_the_2d_cylinder_in_a_uniform_field():
    # a column from floor to surface between the insulating planes: chi2 a^2 E0 . r_h / |r_h|^2 at
    # every depth (tests/twin/test_bem_columns.py for the mesh alone), here the one FieldModel solves
    sc = parse_scene(_text(keep=("brass_16mm",)), source="cols.toml")
    assert object_models(sc) == ("bem",) and field_metadata(sc)["columns"] == "bem"
    fm = FieldModel(sc, bem_table=False)
    assert fm.bem_panels == len(bem.body_from_object(sc.objects[0], depth_m=sc.water_depth_m, focus_z_m=-0.05,
                                                     column_mesh=bem.REFINED_COLUMN).faces)
    s = fm._bem_solver(fm._bem_centres)
    assert s.planes == (0.0, -sc.water_depth_m)
    o = sc.objects[0]
    a, c = o.radius_m, np.array(o.position_m)
    nu = s.density(-(s.centroids[:, :1] - c[0]))
    pts = c + np.array([[[1.4 * a, 0, -0.05], [1.6 * a * np.cos(1), 1.6 * a * np.sin(1), -0.03], [0, -3 * a, -0.14]]])
    pts[..., 2] = [-0.05, -0.03, -0.14]
    r = pts[0] - c
    exact = float(contrast_cylinder(o.conductivity_s_per_m, fm.sigma_w)) * a * a * r[:, 0] / np.sum(r[:, :2] ** 2, axis=1)
    np.testing.assert_allclose(s.potential(pts, nu)[0], exact, atol=0.02 * np.abs(exact).max())


def test_away_from_an_insulating_column_the_bem_is_its_line_dipoles():
    """The 19 mm PVC column, the carriage 50-60 mm from its axis (its tips 25-85 mm from it): each
    depth of the column polarises as the 2-D cylinder in the local field, the line dipoles' model,
    up to the axial polarisation they leave out (an insulator's is of the same order as the
    transverse, but the emitters' axial field on the axis vanishes at their depth) and the mesh's
    ~1 %: within 10 % of the peak (measured 6 %). Farther out (past ~70 mm, toward a depth of the
    slab) the two part: FieldModel's columns take only the first mirrors of the surface and floor,
    the BEM the converged series (docs/bem.md)."""
    bemsc = parse_scene(_text(keep=("pvc_19mm",)), source="cols.toml")
    line = FieldModel(parse_scene(_text(columns="", keep=("pvc_19mm",)), source="cols.toml"))
    fm = FieldModel(bemsc, bem_table=False)
    c = np.array(bemsc.objects[0].position_m[:2])
    rng = np.random.default_rng(4)
    ang = rng.uniform(0, 2 * np.pi, 40)
    rho = rng.uniform(0.05, 0.06, 40)
    xy = c + np.c_[rho * np.cos(ang), rho * np.sin(ang)]
    tips = fm._tip_offsets[None] + np.c_[xy, np.zeros(len(xy))][:, None]
    assert fm._bem_solver(fm._bem_centres).clear_mask(tips.reshape(-1, 3)).all()
    want, got = line.carriage_signal_v(xy), fm.carriage_signal_v(xy)
    peak = np.abs(want).max()
    assert peak > 0
    assert np.abs(got - want).max() < 0.10 * peak
    # the carriage 28 mm from the axis on a diagonal (every tip 11 mm and more from the surface): the
    # same (measured 4 %: an insulator's near field is still its transverse polarisation)
    near = c + np.array([[0.02, 0.02], [-0.02, 0.02], [0.02, -0.02], [-0.02, -0.021]])
    ok = fm._bem_solver(fm._bem_centres).clear_mask(
        (fm._tip_offsets[None] + np.c_[near, np.zeros(len(near))][:, None]).reshape(-1, 3)).reshape(len(near), 4).all(1)
    assert ok.all()
    g, w = fm.carriage_signal_v(near), line.carriage_signal_v(near)
    assert np.abs(g - w).max() < 0.10 * np.abs(g).max()


def test_poses_the_mesh_cannot_serve_are_the_line_dipoles_and_the_table_is_cached():
    """A tip inside the column or nearer than the clearance rule: the columns' line dipoles (the
    model without the key), as the table's NaN there says; the carriage table equals direct solves at
    its nodes and is loaded from the cache by the geometry's hash the second time."""
    text = _text(keep=("brass_16mm",), box_mm=16)        # the column at (8, 4) mm, the table around it
    sc = parse_scene(text, source="cols.toml")
    line = FieldModel(parse_scene(_text(columns="", keep=("brass_16mm",), box_mm=16), source="cols.toml"))
    direct = FieldModel(sc, bem_table=False)
    s = direct._bem_solver(direct._bem_centres)
    c = np.array(sc.objects[0].position_m[:2])
    off = direct._tip_offsets
    # sensor a (offset (0, +25.5) mm) inside the column, then 1 mm from its surface
    a = sc.objects[0].radius_m
    xy = np.array([c - off[2, :2], c - off[2, :2] + [0.0, a + 0.001], c - off[2, :2] + [0.04, 0.0]])
    tips = off[None] + np.c_[xy, np.zeros(3)][:, None]
    ok = s.clear_mask(tips.reshape(-1, 3)).reshape(3, 4).all(axis=1)
    assert (s.inside(tips[0]) >= 0).any() and list(ok) == [False, False, True]
    got, want = direct.carriage_signal_v(xy), line.carriage_signal_v(xy)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got[:2], want[:2], rtol=1e-12, atol=0)
    assert abs(got[2] - want[2]) > 1e-6 * abs(want[2])            # the BEM where the mesh serves
    # the twin's one-pose reading takes the same fallback
    assert direct.tips_signal_v(np.ascontiguousarray(tips[0])) == pytest.approx(want[0], rel=1e-12)
    # a reading at refused poses alone assembles no solver (the rule without a solve)
    fresh = FieldModel(sc, bem_table=False)
    fresh._bem_solvers.clear()
    np.testing.assert_allclose(fresh.carriage_signal_v(xy[:2]), want[:2], rtol=1e-12, atol=0)
    assert not fresh._bem_solvers
    fm = FieldModel(sc)
    assert fm.bem_table_source.startswith("built")
    t = fm._bem_table
    nodes = np.array([[t.x_m[i], t.y_m[j]] for i in range(0, len(t.x_m), 5) for j in range(0, len(t.y_m), 5)])
    vals = t.values_v[::5, ::5].ravel()
    assert np.isnan(vals).any() and np.isfinite(vals).any()
    np.testing.assert_allclose(fm.carriage_signal_v(nodes), direct.carriage_signal_v(nodes), rtol=1e-9,
                               atol=1e-9 * np.nanmax(np.abs(vals)))
    again = FieldModel(sc)
    assert again.bem_table_source.startswith("cache") and not again._bem_solvers
    np.testing.assert_array_equal(again._bem_table.values_v, t.values_v)


def test_columns_key_is_refused_where_it_cannot_apply():
    base = _text()
    with pytest.raises(SceneError, match=r'field\.columns.*needs model = "exact"'):
        parse_scene(base.replace('model = "exact"', 'model = "dipole"', 1), source="cols.toml")
    with pytest.raises(SceneError, match="field.columns"):
        parse_scene(base.replace('columns = "bem"', 'columns = "mesh"', 1), source="cols.toml")
    with pytest.raises(SceneError, match="cols.toml.*boundary_images"):
        FieldModel(parse_scene(base.replace("boundary_images = true", "boundary_images = false", 1), source="cols.toml"),
                   bem_table=False)
    mixed = base.replace('columns = "bem"', 'columns = "bem"\nspheres = "bem"', 1).replace(
        "[workspace]", '[[objects]]\nname = "ball"\nshape = "sphere"\nmaterial = "delrin"\ndiameter_mm = 25.4\n'
        'position_mm = [40, 40, -110]\n\n[workspace]', 1)
    with pytest.raises(SceneError, match=r'cols.toml.*columns = "bem" with other boundary-element objects'):
        FieldModel(parse_scene(mixed, source="cols.toml"), bem_table=False)
    # the default is the line dipoles, the metadata unchanged
    plain = load_scene("global-six-cylinders")
    assert set(object_models(plain)) == {"column-line-dipoles"} and "columns" not in field_metadata(plain)
