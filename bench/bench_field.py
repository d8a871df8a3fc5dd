"""Field-solver benchmark: noise-free readings for 100,000 carriage positions in the
six-object scene (target: under 0.2 s on a 2-core machine).

Reference, measured in the same run: a plain per-position, per-object Python loop
over Eq. 1 (the obvious implementation), on 2,000 positions and scaled to 100,000.
Prints the median of several runs and the speed-up against the reference.

    python bench/bench_field.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from electrolocation.twin.field import FieldModel, contrast_cylinder
from electrolocation.models.scene import load_scene


def reference_signal(fm: FieldModel, xy_m: np.ndarray) -> np.ndarray:
    """One position and one object at a time; cylinders only (the six-cylinder scene)."""
    offs = fm.offsets_m
    out = np.empty(len(xy_m))
    for n, (x, y) in enumerate(xy_m):
        c = np.array([x, y, 0.0])
        ep, en = c + offs["emitter_pos"], c + offs["emitter_neg"]
        total = 0.0
        for sensor, sign in ((c + offs["sensor_a"], 1.0), (c + offs["sensor_b"], -1.0)):
            for o in fm.scene.objects:
                q = np.array([o.position_m[0], o.position_m[1], ep[2]])
                e = np.zeros(3)
                for src, s in ((ep, 1.0), (en, -1.0)):
                    d = q - src
                    e += s * d / np.linalg.norm(d) ** 3
                e *= fm.k
                chi = contrast_cylinder(o.conductivity_s_per_m, fm.sigma_w)
                rh = sensor[:2] - q[:2]
                total += sign * chi * o.radius_m**2 * (e[:2] @ rh) / (rh @ rh)
        out[n] = total
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--n", type=int, default=100_000)
    args = ap.parse_args()
    scene = load_scene("global-six-cylinders")
    fm = FieldModel(scene)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.1, 0.1, size=(args.n, 2))
    fm.carriage_signal_v(xy[:1000])  # warm up
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        v = fm.carriage_signal_v(xy)
        times.append(time.perf_counter() - t0)
    n_ref = 2000
    ref_times = []
    for _ in range(3):
        t0 = time.perf_counter()
        r = reference_signal(fm, xy[:n_ref])
        ref_times.append((time.perf_counter() - t0) * args.n / n_ref)
    err = float(np.max(np.abs(r - v[:n_ref])) / np.max(np.abs(v[:n_ref])))
    med, ref = statistics.median(times), statistics.median(ref_times)
    print(f"field solver: {args.n} positions x {len(scene.objects)} objects: median {med*1e3:.1f} ms "
          f"(min {min(times)*1e3:.1f}, max {max(times)*1e3:.1f}, {args.repeats} runs); target < 200 ms")
    print(f"reference loop (scaled from {n_ref}): median {ref:.2f} s; speed-up x{ref/med:.0f}; "
          f"max relative difference {err:.1e}")


if __name__ == "__main__":
    main()
