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
