"""The electric-image figure puts each grid value where it was recorded."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from electrolocation.lab.figures import plot_image, save_image_png  # noqa: E402
from electrolocation.estimator.image import ElectricImage  # noqa: E402
from tests.helpers import make_scene, sphere  # noqa: E402


def _image(step_mm=8.0):
    x = np.arange(-48.0, 48.0 + 1e-9, step_mm) * 1e-3
    y = np.arange(-40.0, 40.0 + 1e-9, step_mm) * 1e-3
    ave = np.add.outer(x, 2 * y) * 50.0            # any field that differs along both axes
    return ElectricImage(x_m=x, y_m=y, ave_v=ave, var_v=np.full_like(ave, 1e-4))


def test_pixel_centres_are_the_grid_points():
    # matplotlib draws pixel k of an imshow between extent edges left + k*w and left + (k+1)*w;
    # the image's values belong to its grid points, so those must be the pixel centres.
    scene = make_scene(sphere("target", material="delrin"))
    image = _image()
    fig, ax = plt.subplots()
    art = plot_image(ax, image, scene)
    left, right, bottom, top = art.get_extent()
    nx, ny = len(image.x_m), len(image.y_m)
    w, h = (right - left) / nx, (top - bottom) / ny
    np.testing.assert_allclose(left + (np.arange(nx) + 0.5) * w, image.x_m * 1e3, atol=1e-9)
    np.testing.assert_allclose(bottom + (np.arange(ny) + 0.5) * h, image.y_m * 1e3, atol=1e-9)
    np.testing.assert_array_equal(art.get_array(), image.ave_v.T)     # rows are y, columns x
    plt.close(fig)


def test_the_saved_figure_names_the_electrode_markers(tmp_path):
    scene = make_scene(sphere("target", material="delrin"))
    fig, ax = plt.subplots()
    plot_image(ax, _image(), scene)
    labels = ax.get_legend_handles_labels()[1]
    assert labels == ["emitters", "sensors"]
    plt.close(fig)
    out = save_image_png(_image(), scene, tmp_path / "img.png")
    assert out.stat().st_size > 10_000


def _drawn_lines(ax):
    """(level, spacing of its set, (N, 2) vertices in mm) of every contour line drawn on ax."""
    from matplotlib.contour import ContourSet
    out = []
    for cs in (c for c in ax.get_children() if isinstance(c, ContourSet)):
        levels = list(cs.levels)
        step = min(np.diff(sorted(levels))) if len(levels) > 1 else 2.0
        for level, path in zip(levels, cs.get_paths()):
            if len(path.vertices):
                out.append((level, step, path.vertices))
    return out


def test_contour_lines_never_merge_into_a_band_on_steep_slopes():
    """Neighbouring dashed lines of a set stay at least 1 % of the image's width apart: a line of
    spacing D drawn where the image changes by s V/mm has its neighbours D / s away. The paper's
    0.5 V lines on the large steel sphere's image (up to 2.5 V/mm at the lobes' flanks) would be
    0.2 mm apart there."""
    from scipy.interpolate import RegularGridInterpolator

    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    # Eq. 1's image, whose 1.5 V lines are readable; the exact one is steeper at its lobes, and the
    # figure leaves its 1.5 V lines out (the spacing rule below is checked on both)
    for scene in (load_scene("large-steel-fresh").with_field("dipole"), load_scene("large-steel-fresh")):
        _check_contour_spacing(scene, paper_levels=scene.field_model == "dipole")


def _check_contour_spacing(scene, *, paper_levels):
    from scipy.interpolate import RegularGridInterpolator

    from electrolocation.twin.images import model_image
    image = model_image(scene)
    fig, ax = plt.subplots()
    plot_image(ax, image, scene)
    x, y = image.x_m * 1e3, image.y_m * 1e3
    gx, gy = np.gradient(image.ave_v, x, y)
    slope = RegularGridInterpolator((x, y), np.hypot(gx, gy))
    gap = 0.01 * (x[-1] - x[0])
    lines = _drawn_lines(ax)
    levels = {lv for lv, _, _ in lines}
    if paper_levels:
        assert {0.5, 1.5, -0.5} <= levels and {2.0, -2.0} <= levels      # the paper's 0.5 V where readable
    else:
        assert {0.5, -0.5} <= levels
    for level, step, verts in lines:
        inside = (verts[:, 0] > x[0]) & (verts[:, 0] < x[-1]) & (verts[:, 1] > y[0]) & (verts[:, 1] < y[-1])
        s = slope(verts[inside])
        assert np.all(step / np.maximum(s, 1e-12) >= 0.999 * gap), (level, step, float(s.max()))
    # a 0.66 V region is a mid grey on the fixed +/-10 V scale, not white
    art = ax.get_images()[0]
    assert 0.4 < art.cmap(art.norm(0.66))[0] < 0.65
    plt.close(fig)
