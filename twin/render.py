"""Look at the twin: MuJoCo's interactive viewer, or a headless PNG.

``view(scene)`` opens ``mujoco.viewer`` where a display exists. ``render_png``
renders offscreen. MuJoCo picks its OpenGL backend once per process, when it is
imported (``MUJOCO_GL``), so the PNG is rendered in a child process
(``python -m electrolocation.twin.render``) that tries ``MUJOCO_GL=egl`` and then ``osmesa``
(or only the backend the caller set in ``MUJOCO_GL``). If none works, a
RuntimeError says so in one line.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np

from electrolocation.models.scene import Scene

GL_BACKENDS = ("egl", "osmesa")


class NoGLError(RuntimeError):
    """No OpenGL backend could be had for headless rendering."""


def has_display() -> bool:
    return os.name == "nt" or sys.platform == "darwin" or bool(
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def view(scene: Scene, *, start_xy_m=None) -> None:
    """Open MuJoCo's interactive viewer on the scene (blocks until it is closed)."""
    if not has_display():
        raise RuntimeError("no display (DISPLAY/WAYLAND_DISPLAY unset); "
                           "use --png FILE to render headless")
    import mujoco.viewer

    from electrolocation.twin.sim import Twin

    twin = Twin(scene, start_xy_m=start_xy_m)
    twin.sensors_every_step = True           # the viewer's sensor panel shows the live field signal
    try:
        mujoco.viewer.launch(twin.model, twin.data)
    finally:
        twin.close()


def _render_here(scene: Scene, path: Path, width: int, height: int, camera: str, start_xy_m) -> None:
    """Render in this process with whatever GL backend MuJoCo already picked."""
    import mujoco

    from electrolocation.twin.sim import Twin

    twin = Twin(scene, start_xy_m=start_xy_m)
    try:
        renderer = mujoco.Renderer(twin.model, height=height, width=width)
        try:
            renderer.update_scene(twin.data, camera=camera)
            rgb = renderer.render()
        finally:
            renderer.close()
    finally:
        twin.close()
    _write_png(path, rgb)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import matplotlib.image

    path.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(str(path), np.ascontiguousarray(rgb))


def render_png(scene: Scene, path, *, width: int = 960, height: int = 720, camera: str = "overview",
               start_xy_m=None, timeout_s: float = 120.0) -> Path:
    """Render the scene headless to a PNG at ``path``; returns the path.

    Raises NoGLError (a RuntimeError) if neither EGL nor OSMesa can be had.
    """
    path = Path(path)
    if not (16 <= width <= 1920 and 16 <= height <= 1080):
        raise ValueError(f"render_png: width x height must be within 16..1920 x 16..1080, got {width} x {height}")
    wanted = os.environ.get("MUJOCO_GL", "").strip().lower()
    backends = (wanted,) if wanted in GL_BACKENDS else GL_BACKENDS
    payload = pickle.dumps((scene, str(path), int(width), int(height), camera,
                            None if start_xy_m is None else np.asarray(start_xy_m, float)))
    errors = []
    for gl in backends:
        env = dict(os.environ, MUJOCO_GL=gl)
        env.pop("PYOPENGL_PLATFORM", None)
        try:
            proc = subprocess.run([sys.executable, "-m", "electrolocation.twin.render"], input=payload, env=env,
                                  capture_output=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            errors.append(f"{gl}: timed out after {timeout_s:g} s")
            continue
        if proc.returncode == 0 and path.is_file():
            return path
        last = (proc.stderr.decode(errors="replace").strip().splitlines() or ["no output"])[-1]
        errors.append(f"{gl}: {last}")
    raise NoGLError("no OpenGL for headless rendering (" + "; ".join(errors) + "); "
                    "install EGL (libegl1) or OSMesa (libosmesa6)")


def _child_main() -> int:
    scene, path, width, height, camera, start = pickle.loads(sys.stdin.buffer.read())
    _render_here(scene, Path(path), width, height, camera, start)
    return 0


if __name__ == "__main__":
    sys.exit(_child_main())
