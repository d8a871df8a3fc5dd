"""Record an electric image with any backend, on the paper's protocol (section V-C).

The truth (target, or map origin) stays where the scene puts it; the carriage
visits every grid point, stopping at each, and takes ``n_readings`` readings
there. Grid point (x_s, y_s) is the truth in the sensor frame, so the carriage
goes to truth - (x_s, y_s). The carriage sweeps the grid in a serpentine (boustrophedon) order, as a
gantry would, so consecutive stops are one grid step apart.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from electrolocation.estimator.backend import Backend
from electrolocation.estimator.image import ElectricImage


def serpentine(nx: int, ny: int) -> list[tuple[int, int]]:
    """Grid indices in boustrophedon order: x rows, y alternating direction."""
    order = []
    for i in range(nx):
        js = range(ny) if i % 2 == 0 else range(ny - 1, -1, -1)
        order.extend((i, j) for j in js)
    return order


def record_image(backend: Backend, scene, *, n_readings: int = 10, rng=None, progress: bool = False,
                 step_m: float | None = None, recorder=None, batched: bool = False) -> ElectricImage:
    """Drive ``backend`` over the scene's image grid and return the mean/variance image.

    Args:
        backend: anything satisfying :class:`electrolocation.estimator.backend.Backend` whose limits
            include ``scene.survey_box``.
        scene: the :class:`electrolocation.models.scene.Scene` (gives the grid and the truth position).
        n_readings: readings per grid point (the paper took 10).
        step_m: grid step override (default the scene's).
        recorder: an :class:`electrolocation.estimator.recorder.Recorder`; each grid stop is one step
            (carriage and readings), and the finished image is logged at the end.
        batched: let a backend that offers it (``measure_poses(poses, n, on_pose=...)``, the MuJoCo
            twin on its field plugin: :mod:`electrolocation.twin.batch`) run the whole path as one
            batch, the same image bit for bit (off by default: one path is a chain of moves, which
            the batch steps no faster, docs/twin.md); a backend without it, or a recorder (which
            logs each stop as it happens), goes pose by pose.
    """
    if n_readings < 2:
        raise ValueError(f"record_image: need n_readings >= 2 for a variance, got {n_readings}")
    grid = scene.image_grid
    if step_m is not None:
        grid = replace(grid, step_m=float(step_m))
    ax = grid.axis_m()
    truth = scene.truth_xy_m
    ave = np.full((len(ax), len(ax)), np.nan)
    var = np.full_like(ave, np.nan)
    order = serpentine(len(ax), len(ax))
    it = order
    if progress:
        from tqdm import tqdm
        it = tqdm(order, desc=f"image {scene.name}", unit="pt", leave=False)
    if recorder is not None:
        recorder.set_time(0, backend.clock_s)
        recorder.scene(scene, backend)
    batch = getattr(backend, "measure_poses", None) if batched and recorder is None else None
    done = None
    if batch is not None:          # the backend's own batch of the whole path, the same readings
        bar = it if progress else None
        done = batch([truth - np.array([ax[i], ax[j]]) for i, j in order], n_readings,
                     on_pose=None if bar is None else (lambda k: bar.update(1)))
        if done is not None:
            if bar is not None:
                bar.close()
            for (i, j), m in zip(order, done):
                ave[i, j] = m.mean_v
                var[i, j] = m.var_v
    for k, (i, j) in enumerate(it if done is None else ()):
        reached = backend.move_to(truth - np.array([ax[i], ax[j]]))
        m = backend.measure(n_readings)
        ave[i, j] = m.mean_v
        var[i, j] = m.var_v
        if recorder is not None:
            recorder.set_time(k + 1, backend.clock_s)
            recorder.carriage(reached, backend)
            recorder.reading(m)
    img = ElectricImage(x_m=ax.copy(), y_m=ax.copy(), ave_v=ave, var_v=var,
                        scene_text=scene.to_toml(), n_readings=int(n_readings))
    if recorder is not None:
        recorder.image(img)
    return img
