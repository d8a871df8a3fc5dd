"""Electric image interpolation, off-grid policy, variance floor, model image."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from electrolocation.estimator.image import ElectricImage, ImageError

from electrolocation.twin.images import load_image, model_image
from electrolocation.twin.electronics import Electronics
from electrolocation.twin.field import FieldModel
from electrolocation.models.scene import load_scene
from tests.helpers import numpy_lookup_gradient_sq


def _image(ave, var, x=None, y=None, **kw):
    nx, ny = ave.shape
    x = np.linspace(-0.06, 0.06, nx) if x is None else x
    y = np.linspace(-0.05, 0.05, ny) if y is None else y
    return ElectricImage(x_m=x, y_m=y, ave_v=ave, var_v=var, **kw)


def test_bilinear_matches_scipy_on_regular_and_irregular_grids():
    rng = np.random.default_rng(1)
    ave = rng.normal(size=(13, 11))
    var = rng.uniform(0.1, 0.3, size=(13, 11))
    pts = rng.uniform([-0.06, -0.05], [0.06, 0.05], size=(500, 2))
    for x in (np.linspace(-0.06, 0.06, 13), np.sort(np.r_[-0.06, 0.06, rng.uniform(-0.059, 0.059, 11)])):
        im = _image(ave, var, x=x, var_floor_frac=0.0)
        a, v = im.lookup(pts)
        ref = RegularGridInterpolator((x, im.y_m), np.stack([ave, var], -1))(pts)
        np.testing.assert_allclose(a, ref[:, 0], atol=1e-12)
        np.testing.assert_allclose(v, ref[:, 1], atol=1e-12)


def test_the_one_pass_lookups_are_scipys_interpolation_of_the_slopes_with_the_off_grid_policy():
    # lookup, gradient_sq, gradient and their one-pass forms (the filter's and the bound's) against
    # an independent evaluation: scipy's interpolator of each table (ave, var, np.gradient's slopes),
    # the off-grid policy applied by hand, and the model's central difference from separate calls
    rng = np.random.default_rng(3)
    ave, var = rng.normal(size=(13, 11)), rng.uniform(0.1, 0.3, size=(13, 11))
    pts = rng.uniform([-0.08, -0.07], [0.08, 0.07], size=(400, 2))          # about half off the grid
    scene = load_scene("large-steel-fresh")
    images = [_image(ave, var, x=x, rail_v=10.0) for x in
              (np.linspace(-0.06, 0.06, 13), np.sort(np.r_[-0.06, 0.06, rng.uniform(-0.059, 0.059, 11)]))]
    images.append(model_image(scene))                                      # regular, off-grid policy "model"
    # the same model without its exact slope: the off-grid slope is then the half-step central difference
    plain = images[-1].off_grid_model
    images.append(replace(images[-1], off_grid_model=lambda q: plain(q)))
    for im in images:
        inside = im.inside(pts)
        assert 0.2 < inside.mean() < 0.8
        gx, gy = np.gradient(im.ave_v, im.x_m, im.y_m)
        ref = {k: RegularGridInterpolator((im.x_m, im.y_m), t)(np.where(inside[:, None], pts, 0.0))
               for k, t in (("ave", im.ave_v), ("var", im.var_v), ("gx", gx), ("gy", gy))}
        want_g = np.column_stack([ref["gx"], ref["gy"]])
        want_g[~inside] = 0.0
        if im.off_grid == "model":
            q = pts[~inside]
            m_ave, m_var = im.off_grid_model(q)
            want_a, want_v = ref["ave"].copy(), ref["var"].copy()
            want_a[~inside], want_v[~inside] = m_ave, m_var
            # the model's own slope, or else a central difference half a grid step wide
            exact = hasattr(im.off_grid_model, "value_and_slope")
            h = 1e-7 if exact else 0.5 * (im.x_m[1] - im.x_m[0])
            for axis in (0, 1):
                d = np.zeros(2)
                d[axis] = h
                want_g[~inside, axis] = (im.off_grid_model(q + d)[0] - im.off_grid_model(q - d)[0]) / (2 * h)
        else:
            want_a = np.where(inside, ref["ave"], 0.0)
            want_v = np.where(inside, ref["var"], im.baseline_var_v2)
        want_v = np.maximum(want_v, im.var_floor_v2)
        want_sq = np.where(inside, ref["gx"] ** 2 + ref["gy"] ** 2, 0.0)
        a, v = im.lookup(pts)
        a1, v1, sq = im.lookup_gradient_sq(pts)
        a2, v2, g = im.lookup_gradient(pts)
        for got, want in ((a, want_a), (v, want_v), (a1, want_a), (v1, want_v), (a2, want_a), (v2, want_v),
                          (sq, want_sq), (im.gradient_sq(pts), want_sq)):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
        tol = 1e-6 if im.off_grid == "model" and exact else 1e-12        # a fine central difference's error
        for got in (g, im.gradient(pts)):
            np.testing.assert_allclose(got, want_g, rtol=tol, atol=tol * np.abs(want_g).max())
        # the one-pass forms are the separate calls, bit for bit
        np.testing.assert_array_equal(a1, a)
        np.testing.assert_array_equal(v1, v)      # the filter's fused floor against np.maximum's
        np.testing.assert_array_equal(v2, v)
        np.testing.assert_array_equal(sq, im.gradient_sq(pts))
        np.testing.assert_array_equal(g, im.gradient(pts))
        a3, v3, g3 = im.lookup_gradient(pts.reshape(20, 20, 2))
        assert a3.shape == (20, 20) and g3.shape == (20, 20, 2)
        np.testing.assert_array_equal(g3.reshape(-1, 2), g)

def test_linear_field_is_reproduced_exactly_and_shape_kept():
    x, y = np.linspace(-0.06, 0.06, 31), np.linspace(-0.05, 0.05, 26)
    X, Y = np.meshgrid(x, y, indexing="ij")
    im = _image(3.0 * X / 0.06 - 2.0 * Y / 0.05 + 0.5, np.full(X.shape, 0.2), x=x, y=y)
    p = np.random.default_rng(2).uniform([-0.06, -0.05], [0.06, 0.05], size=(4, 7, 2))
    a, v = im.lookup(p)
    assert a.shape == (4, 7) and v.shape == (4, 7)
    np.testing.assert_allclose(a, 3.0 * p[..., 0] / 0.06 - 2.0 * p[..., 1] / 0.05 + 0.5, atol=1e-12)


def test_off_grid_baseline_policy_and_variance_floor():
    ave = np.zeros((5, 5))
    ave[2, 2] = 9.0                     # one strong cell: excluded from the baseline (|ave| > rail/2)
    var = np.full((5, 5), 0.16)
    var[0, 0] = 0.01                    # an over-confident cell
    var[2, 2] = 4.0
    im = _image(ave, var, rail_v=10.0)
    assert im.baseline_var_v2 == pytest.approx(0.16)
    a, v = im.lookup(np.array([[1.0, 1.0], [-0.06, -0.05]]))
    assert a[0] == 0.0 and v[0] == pytest.approx(0.16)        # off the grid: 0 V, baseline variance
    assert v[1] == pytest.approx(0.5 * 0.16)                   # the floored corner cell


def test_model_policy_and_model_image_follow_the_field_solver():
    scene = load_scene("large-steel-fresh")
    im = model_image(scene)
    elec = Electronics(scene.amplifier)
    fm = FieldModel(scene)
    nodes = np.array([[im.x_m[3], im.y_m[20]], [im.x_m[15], im.y_m[15]], [im.x_m[27], im.y_m[9]]])
    a, v = im.lookup(nodes)
    np.testing.assert_allclose(a, elec.output_v(fm.sensor_frame_signal_v(nodes)), atol=1e-12)
    np.testing.assert_allclose(v, elec.noise_v ** 2)
    far = np.array([[0.09, -0.08]])
    a, _ = im.lookup(far)
    np.testing.assert_allclose(a, elec.output_v(fm.sensor_frame_signal_v(far)), atol=1e-12)
    a, v = im.with_policy(off_grid="baseline").lookup(far)
    assert a[0] == 0.0 and v[0] == pytest.approx(elec.noise_v ** 2)


def test_round_trip_and_bad_images():
    scene = load_scene("small-delrin-fresh")
    im = model_image(scene, n_readings=10, rng=np.random.default_rng(0))
    assert np.all(np.abs(im.ave_v) <= scene.amplifier.rail_v)
    with pytest.raises(ImageError, match="off_grid"):
        _image(np.zeros((3, 3)), np.ones((3, 3)), off_grid="nearest")
    with pytest.raises(ImageError, match="NaN"):
        _image(np.full((3, 3), np.nan), np.ones((3, 3)))


def test_npz_round_trip(tmp_path):
    scene = load_scene("small-delrin-fresh")
    im = model_image(scene)
    path = im.save(tmp_path / "i.npz")
    back = load_image(path)
    p = np.random.default_rng(3).uniform(-0.05, 0.05, size=(50, 2))
    # the off-grid policy travels with the file; an explicit one overrides it
    assert back.off_grid == im.off_grid == "model"
    np.testing.assert_array_equal(back.lookup(p)[0], im.lookup(p)[0])
    forced = ElectricImage.load(path, off_grid="baseline")
    np.testing.assert_array_equal(forced.lookup(p)[0], im.with_policy(off_grid="baseline").lookup(p)[0])
    assert back.rail_v == scene.amplifier.rail_v


def test_the_scalar_lookup_of_one_point_is_the_array_lookup_bit_for_bit():
    """lookup_gradient_point (the bound at the truth) against lookup_gradient on a (1, 2) array: on
    and off the grid, at its edges and corners, for both off-grid policies (the model with its own
    slope and without), on a regular grid and an uneven one (which takes the array path)."""
    rng = np.random.default_rng(5)
    ave = rng.normal(size=(13, 11))
    var = rng.uniform(0.001, 0.3, size=(13, 11))
    scene = load_scene("small-steel-fresh")
    model = model_image(scene)                                     # the field model, exact slope
    plain = replace(model, off_grid_model=lambda q: model.off_grid_model(q))     # central difference
    uneven = _image(ave, var, x=np.sort(np.r_[-0.06, 0.06, rng.uniform(-0.059, 0.059, 11)]))
    images = [_image(ave, var), _image(ave, var, var_floor_frac=0.0), model, plain, uneven]
    for im in images:
        x_lo, x_hi, y_lo, y_hi = im.x_m[0], im.x_m[-1], im.y_m[0], im.y_m[-1]
        pts = [*rng.uniform([x_lo, y_lo], [x_hi, y_hi], (40, 2)), *rng.uniform(-2 * x_hi, 2 * x_hi, (20, 2)),
               (x_lo, y_lo), (x_hi, y_hi), (x_lo, 0.0), (0.0, y_hi), (x_hi + 1e-13, 0.0), (x_hi + 1e-9, 0.0),
               (im.x_m[3], im.y_m[2]), (-0.0, 0.0)]
        for x, y in pts:
            ave_a, var_a, g = im.lookup_gradient(np.array([[x, y]]))
            got = im.lookup_gradient_point(float(x), float(y))
            want = (ave_a[0], var_a[0], g[0, 0], g[0, 1])
            assert all(type(v) is float and np.isfinite(v) for v in got), (x, y, got)
            assert got == want, (im.off_grid, x, y, got, want)


def test_the_filters_one_pass_lookup_is_the_separate_lookups_at_nan_edges_and_far_points():
    """lookup_gradient_sq (the compiled gather of the off-grid points, scatter of the model's values,
    variance floor and squared slope) against lookup and gradient_sq (numpy's boolean indexing,
    np.maximum, np.where), to the bit, with NaN, the grid's edges and points far off it."""
    im = model_image(load_scene("large-steel-fresh"))
    e = float(im.x_m[-1])
    pts = np.random.default_rng(4).uniform(-0.1, 0.1, size=(300, 2))
    pts[:6] = [[np.nan, 0.0], [e, -e], [e + 1e-12, 0.0], [np.nextafter(e + 1e-12, 1.0), 0.0], [-0.0, 0.0], [0.5, 0.5]]
    bits = lambda a: np.ascontiguousarray(a, dtype=float).view(np.int64)
    for image in (im, im.with_policy(off_grid="baseline")):
        ave, var, gsq = image.lookup_gradient_sq(pts)
        ref_a, ref_v = image.lookup(pts)
        np.testing.assert_array_equal(bits(ave), bits(ref_a))
        np.testing.assert_array_equal(bits(var), bits(ref_v))
        np.testing.assert_array_equal(bits(gsq), bits(image.gradient_sq(pts)))
        # and the numpy form
        want_a, want_v, want_sq = numpy_lookup_gradient_sq(image, pts)
        np.testing.assert_array_equal(bits(ave), bits(want_a))
        np.testing.assert_array_equal(bits(var), bits(want_v))
        np.testing.assert_array_equal(bits(gsq), bits(want_sq))
        assert np.isnan(ave[0]) == (image.off_grid == "model") and gsq[0] == 0.0 and gsq[3] == 0.0
    # a model that breaks its (N,) contract: a scalar variance is broadcast as numpy's assignment did,
    # a wrong length raises before the compiled scatter reads past it
    scalar = replace(im, off_grid_model=lambda q: (np.zeros(len(q)), 0.01))
    assert np.all(scalar.lookup(pts)[1][~im.inside(pts)] == max(0.01, im.var_floor_v2))
    with pytest.raises(ValueError):
        replace(im, off_grid_model=lambda q: (np.zeros(len(q) + 3), np.ones(len(q) + 3))).lookup(pts)


def test_the_models_one_point_form_is_its_array_form_bit_for_bit():
    """SceneModel.value_and_slope_point (the bound at the truth off the grid, every step) against
    value_and_slope at the same point, and the image's point lookup that uses it against the array
    lookup: every bit, on a solid scene (mirrors on and off, in the linear range and at a rail), the
    linear model of a known-clutter target, and None for a scene with columns."""
    for name in ("large-steel-fresh", "small-delrin-salt"):
        scene = load_scene(name)
        for sc in (scene, replace(scene, boundary_images=not scene.boundary_images)):
            for linear in (False, True):
                im = model_image(sc, linear=linear)
                model = im.off_grid_model
                pts = np.random.default_rng(5).uniform(-0.12, 0.12, size=(60, 2))
                pts[0] = [0.0, 0.0]                        # at the target: saturated at this gain
                ave, var, slope = model.value_and_slope(pts)
                for k, (x, y) in enumerate(pts):
                    got = model.value_and_slope_point(float(x), float(y))
                    assert np.array_equal(np.array(got), np.array([ave[k], var[k], slope[k, 0], slope[k, 1]]))
                    if not im.inside(pts[k]):
                        a, v, g = im.lookup_gradient(pts[k:k + 1])
                        assert im.lookup_gradient_point(float(x), float(y)) == (a[0], v[0], g[0, 0], g[0, 1])
                if not linear:
                    assert (np.abs(ave) >= sc.amplifier.rail_v - 1e-9).any()      # a rail was reached
    cols = model_image(load_scene("global-six-cylinders")).off_grid_model
    assert cols.value_and_slope_point(0.1, 0.1) is None


# --- the off-grid model tabulated (OffGridTable, ElectricImage.with_off_grid_table) -------------------------

class _Quadratic:
    """ave = a x^2 + b y^2 + c x y + d, var = 0.01 + x^2, with an exact slope the table must pass on."""

    def __init__(self, a, b, c, d):
        self.k, self.calls = (a, b, c, d), 0

    def __call__(self, q):
        self.calls += 1
        a, b, c, d = self.k
        x, y = q[:, 0], q[:, 1]
        return a * x * x + b * y * y + c * x * y + d, 0.01 + x * x

    def value_and_slope(self, q):
        ave, var = self(q)
        a, b, c, _ = self.k
        return ave, var, np.column_stack([2 * a * q[:, 0] + c * q[:, 1], 2 * b * q[:, 1] + c * q[:, 0]])


def _far_image(model, step_m=0.004):
    ax = np.arange(-0.02, 0.02 + step_m / 2, step_m)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    ave, var = model(np.column_stack([gx.ravel(), gy.ravel()]))
    return ElectricImage(ax, ax.copy(), ave.reshape(gx.shape), var.reshape(gx.shape), off_grid="model",
                         off_grid_model=model, rail_v=10.0)


def test_the_off_grid_table_is_the_bilinear_interpolant_of_the_model_within_its_closed_form_error():
    # bilinear interpolation reproduces x y and constants exactly; on a cell of sides hx, hy its error for
    # a x^2 + b y^2 is a tx (1 - tx) hx^2 + b ty (1 - ty) hy^2 (the chord above a convex curve), at most (|f_xx| hx^2 + |f_yy| hy^2) / 8 (the midpoint; f_xx = 2 a)
    a, b, c, d, h = 3.0, -2.0, 5.0, 0.25, 0.002
    model = _Quadratic(a, b, c, d)
    im = _far_image(model).with_off_grid_table((-0.08, 0.08, -0.08, 0.08), h)
    table = im.off_grid_model
    rng = np.random.default_rng(3)
    q = rng.uniform(-0.08, 0.08, (4000, 2))
    got_a, got_v = table(q)
    want_a, want_v = model(q)
    tx = np.modf((q[:, 0] - table.x_m[0]) / h)[0]
    ty = np.modf((q[:, 1] - table.y_m[0]) / h)[0]
    closed = (a * tx * (1 - tx) + b * ty * (1 - ty)) * h * h
    np.testing.assert_allclose(got_a - want_a, closed, atol=1e-12)
    assert np.abs(got_a - want_a).max() <= (2 * abs(a) + 2 * abs(b)) * h * h / 8 + 1e-12
    np.testing.assert_allclose(got_v - want_v, tx * (1 - tx) * h * h, atol=1e-12)
    # at the nodes the model's own numbers
    nodes = np.column_stack([table.x_m[[0, 7, 40]], table.y_m[[3, 80, 11]]])
    np.testing.assert_allclose(table(nodes)[0], model(nodes)[0], rtol=0, atol=1e-13)
    # the image reads the table off its grid and its own tables on it
    far = np.array([[0.05, -0.03], [-0.07, 0.071]])
    np.testing.assert_allclose(im.lookup(far)[0], table(far)[0], rtol=0, atol=0)
    on = np.array([[0.003, -0.011]])
    assert im.lookup(on)[0][0] == _far_image(model).lookup(on)[0][0]


def test_the_off_grid_table_passes_on_the_models_slopes_and_its_numbers_beyond_the_nodes():
    model = _Quadratic(1.0, 1.0, 0.0, 0.0)
    base = _far_image(model)
    im = base.with_off_grid_table((-0.05, 0.05, -0.05, 0.05), 0.005)
    beyond = np.array([[0.2, 0.0], [0.01, -0.3], [np.nan, 0.0]])
    got, want = im.off_grid_model(beyond), model(beyond)
    np.testing.assert_array_equal(got[0], want[0])        # the model's own numbers (NaN as the model gives it)
    np.testing.assert_array_equal(got[1], want[1])
    assert im.off_grid_model.value_and_slope.__self__ is model      # the exact slopes, the model's
    q = np.array([[0.031, 0.042]])
    np.testing.assert_array_equal(im.lookup_gradient(q)[2], base.lookup_gradient(q)[2])
    assert im.lookup_gradient_point(0.031, 0.042) == base.lookup_gradient_point(0.031, 0.042)
    # a table covering the reach is kept; a wider reach tabulates the model (not the table) again
    assert im.with_off_grid_table((-0.04, 0.04, -0.04, 0.04), 0.005) is im
    wider = im.with_off_grid_table((-0.1, 0.1, -0.1, 0.1), 0.005)
    assert wider.off_grid_model.model is model and wider.off_grid_model.covers(-0.1, 0.1, -0.1, 0.1)
    # the baseline policy has no model to tabulate; a bad step is refused
    plain = base.with_policy(off_grid="baseline")
    assert plain.with_off_grid_table((-0.1, 0.1, -0.1, 0.1), 0.005) is plain
    with pytest.raises(ImageError, match="step must be > 0"):
        base.with_off_grid_table((-0.1, 0.1, -0.1, 0.1), 0.0)


def test_the_large_delrin_spheres_table_at_1_mm_is_far_below_its_noise():
    # the environments' setting: the exact sphere's far field between 1 mm nodes, against its own model, a
    # thousandth of the amplifier's noise sd (the approximation must not be what the likelihood sees)
    im = model_image(load_scene("large-delrin-fresh"))
    reach = (0.06, 0.09, -0.03, 0.03)
    table = im.with_off_grid_table(reach, 1e-3).off_grid_model
    q = np.random.default_rng(5).uniform((0.06, -0.03), (0.09, 0.03), (300, 2))
    got, want = table(q)[0], im.off_grid_model(q)[0]
    sd = float(np.sqrt(im.off_grid_model(q[:1])[1][0]))
    assert np.abs(got - want).max() < 2e-3 * sd


def test_a_table_is_built_once_per_process_for_every_copy_of_an_image():
    """A table run's worker gets each trial's image as its own unpickled copy: the table of the same model
    over the same reach is built once and shared (a model that does not pickle is tabulated each time)."""
    import pickle
    from electrolocation.estimator.image import tabulate_off_grid
    from electrolocation.models.scene import Box
    im = model_image(load_scene("small-delrin-fresh"))
    box = Box(-0.03, 0.03, -0.03, 0.03)
    a = tabulate_off_grid(pickle.loads(pickle.dumps(im)), box, box, 2e-3)
    b = tabulate_off_grid(pickle.loads(pickle.dumps(im)), box, box, 2e-3)
    assert a is not b and a.off_grid_model is b.off_grid_model
    assert a.off_grid_model.covers(-0.06, 0.06, -0.06, 0.06)
    assert tabulate_off_grid(im, box, box, 1e-3).off_grid_model is not a.off_grid_model     # another step
    assert tabulate_off_grid(im, box, box, 0.0) is im
    local = replace(im, off_grid_model=lambda q: im.off_grid_model(q))
    assert (tabulate_off_grid(local, box, box, 2e-3).off_grid_model is not
            tabulate_off_grid(local, box, box, 2e-3).off_grid_model)
