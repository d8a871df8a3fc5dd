"""Headless rendering (skipped cleanly when no OpenGL can be had) and the viewer's refusal."""

import pytest

from electrolocation.twin.render import NoGLError, has_display, render_png, view
from electrolocation.models.scene import load_scene


def test_render_png_draws_the_scene(tmp_path):
    scene = load_scene("large-steel-fresh")
    try:
        path = render_png(scene, tmp_path / "scene.png", width=160, height=120, camera="closeup")
    except NoGLError as exc:
        pytest.skip(f"no OpenGL here: {exc}")
    import matplotlib.image
    img = matplotlib.image.imread(str(path))
    assert img.shape[:2] == (120, 160)
    assert img[..., :3].std() > 0.02          # not a blank frame


def test_view_without_a_display_says_so(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if has_display():
        pytest.skip("this platform always has a display")
    with pytest.raises(RuntimeError, match="no display"):
        view(load_scene("large-steel-fresh"))


def test_render_png_checks_its_size(tmp_path):
    with pytest.raises(ValueError, match="width"):
        render_png(load_scene("large-steel-fresh"), tmp_path / "x.png", width=4, height=4)
