"""Readings per second through the field sensor plugin against the Python sensor callback.

    PYTHONPATH=. python bench/bench_plugin.py [--runs 5] [--readings 2000]

A reading is ``Twin.sense()`` (one ``mj_forward`` with sensors on) at a pose moved between
readings (``Twin.reset`` to a random position in the workspace, not timed: the same for both), on
one core (the process is pinned to one CPU where the OS allows it). Both twins are built in this
one process from the same scene, one with ``sensor="plugin"``, one with ``sensor="callback"``;
the figures are medians over ``--runs`` runs, and the ratio is plugin / callback. Scenes: the
large steel sphere by its exact series with the tank's reflections (the scene's ``[field] model =
"exact"``) and by Eq. 1 with the first-order mirrors (``"dipole"``), the exact one with the rig's
imperfections on (a
``RigState`` as ``TwinBackend`` makes: carriage error, misalignment, drifting water, baseline; the
default backend's path), the exact one with ``[tank] side_walls`` (the walls' images), the small delrin sphere in salt water (exact series), the six-cylinder map (columns by the depth quadrature, mirrors) and a
200-object lattice (``electrolocation.twin.mjcf.crowded_scene``), and two boundary-element scenes:
the large steel sphere meshed by the solve (``[field] spheres = "bem"``, 2,000 panels) and the
six-cylinder map with ``[field] columns = "bem"`` (4,896 panels), each read from its carriage table
(built once, or loaded from the cache, before the timing; the plugin reads it in C and the poses it
does not serve, by a column on the map, by the Python path: the share the plugin served is printed).
``--bem-only`` runs those two. The load average is printed before and after. Target: >= 5x.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import replace

import numpy as np

from pathlib import Path

from electrolocation.models.scene import load_scene, parse_scene
from electrolocation.twin.mjcf import crowded_scene
from electrolocation.twin.realism import RigState
from electrolocation.twin.sim import Twin


def readings_per_s(twin: Twin, poses: np.ndarray) -> float:
    busy = 0.0
    for xy in poses:
        twin.reset(xy)
        t0 = time.perf_counter()
        twin.sense()
        busy += time.perf_counter() - t0
    return len(poses) / busy


def with_bem(name: str, key: str):
    """Scene ``name`` with ``key`` (e.g. ``spheres = "bem"``) under its [field] (model = "exact")."""
    sc = load_scene(name)
    text = Path(sc.source).read_text(encoding="utf-8").replace('model = "exact"', f'model = "exact"\n{key}', 1)
    return parse_scene(text, source=sc.source)


def served_by_plugin(twin: Twin, poses: np.ndarray) -> float:
    """The share of ``poses`` whose reading the plugin gave itself (not NaN before the twin's fill)."""
    import mujoco
    m, d = twin.model, twin.data
    n = 0
    for xy in poses:
        twin.reset(xy)           # reset's mj_forward has the sensors off: run them once here
        m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        mujoco.mj_forward(m, d)
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        n += d.sensordata[twin._sig_adr] == d.sensordata[twin._sig_adr]
    return n / len(poses)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--readings", type=int, default=2000)
    ap.add_argument("--bem-only", action="store_true", help="only the two boundary-element scenes")
    args = ap.parse_args()
    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    steel = load_scene("large-steel-fresh")
    cases = [(steel.name + " (exact series)", steel, False), (steel.name + " (Eq. 1)", steel.with_field("dipole"), False),
             (steel.name + " (exact) + rig", steel, True),
             (steel.name + " (exact) + side walls", replace(steel, side_walls=True), False),
             ("small-delrin-salt (exact series)", load_scene("small-delrin-salt"), False),
             ("global-six-cylinders", load_scene("global-six-cylinders"), False),
             ("200-object lattice", crowded_scene(steel, 200), False)]
    bem_cases = [(steel.name + " (bem sphere, table)", with_bem(steel.name, 'spheres = "bem"'), False),
                 ("global-six-cylinders (bem columns)", with_bem("global-six-cylinders", 'columns = "bem"'), False)]
    cases = bem_cases if args.bem_only else cases + bem_cases
    rng = np.random.default_rng(0)
    print(f"{'scene':34s} {'plugin /s':>11s} {'callback /s':>12s} {'ratio':>7s}")
    for label, scene, with_rig in cases:
        rigs = [RigState(scene, np.random.default_rng(1)) if with_rig else None for _ in range(2)]
        plug = Twin(rigs[0].scene if with_rig else scene, rig=rigs[0], sensor="plugin")
        call = Twin(rigs[1].scene if with_rig else scene, rig=rigs[1], sensor="callback")
        ws = scene.workspace
        poses = np.column_stack([rng.uniform(ws.x_min_m, ws.x_max_m, args.readings),
                                 rng.uniform(ws.y_min_m, ws.y_max_m, args.readings)])
        readings_per_s(plug, poses[:50])
        readings_per_s(call, poses[:50])               # warm: numba's loops loaded
        p, c = [], []
        for _ in range(args.runs):
            p.append(readings_per_s(plug, poses))
            c.append(readings_per_s(call, poses))
        mp, mc = statistics.median(p), statistics.median(c)
        share = f"  (plugin served {served_by_plugin(plug, poses[:200]):.0%})" if plug.field.has_bem else ""
        print(f"{label:34s} {mp:11.0f} {mc:12.0f} {mp / mc:6.1f}x{share}", flush=True)
        plug.close()
        call.close()
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
