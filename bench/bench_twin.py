"""Twin speed: simulated time against wall time for a sense-move cycle, and mj_step cost.

    PYTHONPATH=. python bench/bench_twin.py [--runs 5] [--cycles 20]

A cycle is what the estimator's loop does at each step: a 10 mm move (settled to
0.1 mm and 1 mm/s) and 10 readings (each a 70 ms measurement window). Figures are
medians over ``--runs`` runs, all measured in this one process: the six-cylinder
scene, a generated 200-object scene (``electrolocation.twin.mjcf.crowded_scene``) and the
10,000-pebble gravel bed (``gravel-10000-large-steel-fresh``), plus the same cycle on the
ModelBackend (no dynamics) as the reference. Targets: >= 200x real time (six cylinders), >= 50x
(200 objects), >= 10x (10,001 objects).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from electrolocation.twin.backend import TwinBackend
from electrolocation.twin.mjcf import crowded_scene
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.models.scene import load_scene


def cycle_ratio(backend, cycles: int) -> tuple[float, float]:
    """(simulated seconds per wall second, wall ms per cycle) over ``cycles`` cycles."""
    lim = backend.limits
    x = np.array([lim.x_min_m + 0.01, lim.center_m[1]])
    backend.move_to(x)
    backend.measure(10)
    c0, t0 = backend.clock_s, time.perf_counter()
    for k in range(cycles):
        x = x + [0.010 if k % 20 < 10 else -0.010, 0.0]
        backend.move_to(x)
        backend.measure(10)
    wall = time.perf_counter() - t0
    return (backend.clock_s - c0) / wall, wall / cycles * 1e3


def step_us(twin, *, sensor: bool, n: int = 2000) -> float:
    twin.sensors_every_step = sensor
    twin.command(twin.position() + [0.001, 0.001])
    twin.step(10)
    t0 = time.perf_counter()
    twin.step(n)
    dt = (time.perf_counter() - t0) / n * 1e6
    twin.sensors_every_step = False
    return dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--cycles", type=int, default=20)
    args = ap.parse_args(argv)
    six = load_scene("global-six-cylinders")
    scenes = {"six cylinders": six, "200 objects": crowded_scene(six, 200),
              "10,001 objects": load_scene("gravel-10000-large-steel-fresh")}
    targets = {"six cylinders": 200.0, "200 objects": 50.0, "10,001 objects": 10.0}
    rows = {}
    for label, scene in scenes.items():
        b = TwinBackend(scene, np.random.default_rng(0), limits=scene.survey_box)
        ratios, walls, with_s, without_s = [], [], [], []
        for _ in range(args.runs):
            r, w = cycle_ratio(b, args.cycles)
            ratios.append(r)
            walls.append(w)
            without_s.append(step_us(b.twin, sensor=False))
            with_s.append(step_us(b.twin, sensor=True, n=300))
        b.close()
        rows[label] = (statistics.median(ratios), statistics.median(walls),
                       statistics.median(without_s), statistics.median(with_s))
    ref = ModelBackend(six, np.random.default_rng(0), limits=six.survey_box)
    ref_ratio, ref_wall = map(statistics.median, zip(*(cycle_ratio(ref, args.cycles) for _ in range(args.runs))))

    print(f"twin sense-move cycle (10 mm move + 10 readings), median of {args.runs} runs x {args.cycles} cycles")
    print(f"{'scene':15s} {'x real time':>12s} {'target':>7s} {'wall/cycle':>11s} "
          f"{'us/mj_step':>11s} {'+field sensor':>14s}")
    for label, (r, w, s0, s1) in rows.items():
        ok = "ok" if r >= targets[label] else "MISSED"
        print(f"{label:15s} {r:11.0f}x {targets[label]:6.0f}x {w:9.2f} ms {s0:9.2f} us {s1:11.1f} us  {ok}")
    print(f"reference: ModelBackend (no dynamics), six cylinders: {ref_ratio:.0f}x real time, "
          f"{ref_wall:.3f} ms per cycle; twin/model wall ratio {rows['six cylinders'][1] / ref_wall:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
