"""What the figures say (issue 32): the summary's title, counts and no box of two points, the
map's outlines explained, every recorded gain's image shown, the final cloud zoomed and each
reading's gain marked, and the twin's views that hide nothing."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.figure  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def saved(monkeypatch):
    """The figures saved during the test, still open (savefig recorded, not closed)."""
    figs = []
    real = matplotlib.figure.Figure.savefig

    def keep(self, *a, **k):
        figs.append(self)
        return real(self, *a, **k)
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    return figs


def _texts(fig) -> str:
    parts = [fig._suptitle.get_text() if fig._suptitle else ""]
    for ax in fig.axes:
        parts += [t.get_text() for t in ax.texts] + [ax.get_title()]
        leg = ax.get_legend()
        if leg:
            parts += [t.get_text() for t in leg.get_texts()]
    for leg in fig.legends:
        parts += [t.get_text() for t in leg.get_texts()]
    return " | ".join(parts)


def _trials(n, controllers=("random-walk", "min-variance"), conds=("small-steel-fresh", "large-delrin-fresh")):
    rng = np.random.default_rng(0)
    return [dict(condition=c, controller=k, start_index=i, success=bool(i % 3), error_mm=float(rng.gamma(2, 2)),
                 steps=int(rng.integers(3, 30))) for c in conds for k in controllers for i in range(n)]


@pytest.mark.parametrize("n,boxes", [(2, 0), (6, 4)])
def test_the_summary_has_a_title_counts_and_no_box_of_two_points(tmp_path, saved, monkeypatch, n, boxes):
    from matplotlib.axes import Axes

    from electrolocation.lab.figures_loc import plot_summary
    drawn = []
    real = Axes.boxplot

    def count(self, data, *a, **k):
        drawn.extend(len(d) for d in data)
        return real(self, data, *a, **k)
    monkeypatch.setattr(Axes, "boxplot", count)
    trials = _trials(n)
    plot_summary(trials, tmp_path / "s.png", title="Table I (backend model, profile paper)")
    text = _texts(saved[-1])
    assert "Table I (backend model, profile paper)" in text and f"n = {n}" in text
    for c in ("small-steel-fresh", "large-delrin-fresh"):
        for k in ("random-walk", "min-variance"):
            s = sum(t["success"] for t in trials if t["condition"] == c and t["controller"] == k)
            assert f"{s}/{n}" in text
    assert len(drawn) == 2 * boxes and all(m >= 5 for m in drawn)     # two panels, a box per group of >= 5


def test_the_maps_outlines_are_in_the_legend(tmp_path, saved):
    from electrolocation.lab.figures import plot_images
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    scene = load_scene("global-six-cylinders")
    plot_images({"global-six-cylinders": (model_image(scene), scene)}, tmp_path / "i.png", title="Table II")
    text = _texts(saved[-1])
    assert "objects, as placed in the scene" in text and "Table II" in text


def test_a_precise_table_shows_every_gains_image_with_a_title(tmp_path, monkeypatch):
    import electrolocation.lab.experiments as experiments
    from electrolocation.lab.experiments import run_table
    got = {}
    real = experiments.plot_images

    def keep(images, path, **kw):
        got.update(labels=list(images), title=kw.get("title", ""))
        return real(images, path, **kw)
    monkeypatch.setattr(experiments, "plot_images", keep)      # where run_table looks it up
    from electrolocation.estimator.config import EstimatorConfig
    run_table(("small-steel-fresh",), tmp_path / "t", trials=1, backend="model",
              configs=[EstimatorConfig(controller="min-variance", n_particles=200, gain_factors=(1.0, 0.1))],
              progress=False, profile="precise")
    assert got["labels"] == ["small-steel-fresh", "small-steel-fresh, gain x0.1"]
    assert "profile precise" in got["title"] and "x0.1" in got["title"] and "backend model" in got["title"]


class _History:
    """A HistoryRecorder's fields, made by hand: a cloud that shrinks to 0.2 mm at (1, 2) mm."""

    def __init__(self, n=4):
        rng = np.random.default_rng(1)
        self.carriages = [(k, np.array([0.03 - 0.01 * k, -0.03])) for k in range(n)]
        self.beliefs = [dict(step=k, particles=np.array([1e-3, 2e-3]) + rng.normal(0, s, (500, 2)),
                             estimate=np.array([1e-3, 2e-3]), spread=s * np.sqrt(2), carriage=self.carriages[k][1])
                        for k, s in enumerate([0.03, 0.01, 0.001, 0.00015])]


def test_the_final_cloud_gets_a_zoom_and_each_readings_gain_is_marked(tmp_path, saved):
    from electrolocation.lab.figures_loc import plot_sequence
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    scene = load_scene("large-delrin-fresh")
    g = scene.amplifier.gain
    plot_sequence(_History(), model_image(scene), scene, tmp_path / "s.png", truth_xy_m=np.array([1.2e-3, 2.1e-3]),
                  gains=[g, g * 0.1, g * 0.1], gain_factors=[1.0, 0.1])
    fig = saved[-1]
    last = [ax for ax in fig.axes if ax.get_title().startswith("(D)")][0]
    (inset,) = last.child_axes
    x0, x1 = inset.get_xlim()
    assert x1 - x0 < 5.0 and x0 < 1.0 < x1                 # mm: the cloud at 1 mm, not the +/-80 mm window
    text = _texts(fig)
    assert "reading at gain x1" in text and "reading at gain x0.1" in text and "not used" not in text
    purple = [ln for ax in fig.axes for ln in ax.lines if ln.get_marker() == "v"]
    assert len(purple) >= 2                                 # the two readings at x0.1 marked on the path


def test_a_gain_never_chosen_is_said_in_the_legend(tmp_path, saved):
    from electrolocation.lab.figures_loc import plot_sequence
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    scene = load_scene("large-delrin-fresh")
    g = scene.amplifier.gain
    plot_sequence(_History(), model_image(scene), scene, tmp_path / "s.png", gains=[g, g, g], gain_factors=[1.0, 0.1])
    assert "reading at gain x0.1 (not used)" in _texts(saved[-1])


@pytest.mark.parametrize("name", ["global-six-cylinders", "large-delrin-fresh", "clutter-20-large-delrin-fresh"])
def test_the_top_camera_frames_the_objects_and_the_workspace_not_the_whole_tank(name):
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.mjcf import TOP_FOVY_DEG, top_camera_pose
    scene = load_scene(name)
    cx, cy, z = top_camera_pose(scene)
    seen = z * np.tan(np.radians(TOP_FOVY_DEG / 2))          # half the field of view at the surface
    ws = scene.workspace
    for x, y in [(ws.x_min_m, ws.y_min_m), (ws.x_max_m, ws.y_max_m)] + [o.position_m[:2] for o in scene.objects]:
        assert abs(x - cx) <= seen and abs(y - cy) <= seen
    assert seen < 0.5 * max(scene.tank_size_m)               # tighter than the tank: a cylinder is not a dot


def test_view_puts_the_carriage_where_it_hides_no_object(monkeypatch, tmp_path, capsys):
    from electrolocation.models.scene import load_scene
    from electrolocation.twin import render
    from tests.helpers import cli
    got = {}
    monkeypatch.setattr(render, "render_png", lambda scene, path, **kw: got.update(kw) or path)
    for name in ("large-delrin-fresh", "global-six-cylinders"):
        code, _, err = cli(capsys, "view", name, "--png", str(tmp_path / "v.png"))
        assert code == 0, err
        at = np.asarray(got["start_xy_m"])
        breadboard = 0.045 * np.sqrt(2)                      # the carriage's 90 mm breadboard, corner to centre
        for o in load_scene(name).objects:
            assert np.linalg.norm(at - np.asarray(o.position_m[:2])) > breadboard + o.radius_m, (name, o.name)
