"""Field-solver benchmark: noise-free readings for 100,000 carriage positions in the
six-object scene (the Table II map; the first slice's target was under 0.2 s on a 2-core
machine for the 2-D column form; the depth-resolved columns with the tank's mirrors cost more,
see the printed figure).

Reference, measured in the same run: the obvious implementation, one position, one column and
one sensor at a time, the column's polarisation integrated down the water depth by scipy's
adaptive quadrature (and its surface and floor mirrors when the scene has them), on a few
hundred positions and scaled to 100,000. It is also the accuracy check: the maximum relative
difference is printed (it is largest, up to a few per cent, where an emitter tip stands inside a column,
a pose the first-order model does not describe and the solver's quadrature, scaled on the
sensors' distance, does not resolve). Prints the median of several runs and the speed-up against the reference.

    python bench/bench_field.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from scipy.integrate import quad

from electrolocation.models.scene import load_scene
from electrolocation.twin.field import FieldModel, contrast_cylinder


def reference_signal(fm: FieldModel, xy_m: np.ndarray) -> np.ndarray:
    """Vertical columns only (the six-cylinder scene): a line of horizontal dipoles
    q(z) = chi a^2 E_h(z) / 2 on each column's axis from the floor (-D) to the surface (0),
    E from the two emitter tips (and their mirrors), the potential q . R / |R|^3 at each sensor
    (and that of the mirrored columns)."""
    scene, offs, d = fm.scene, fm.offsets_m, scene_depth(fm)
    mirrors = bool(scene.boundary_images)
    out = np.empty(len(xy_m))
    for n, (x, y) in enumerate(xy_m):
        c = np.array([x, y, 0.0])
        tips = [(c + offs["emitter_pos"], 1.0), (c + offs["emitter_neg"], -1.0)]
        if mirrors:
            tips = [(t * np.array([1, 1, m]) + np.array([0, 0, b]), s) for t, s in tips
                    for m, b in ((1, 0.0), (-1, 0.0), (-1, -2 * d))]
        total = 0.0
        for sensor, sign in ((c + offs["sensor_a"], 1.0), (c + offs["sensor_b"], -1.0)):
            for o in scene.objects:
                q0 = 0.5 * contrast_cylinder(o.conductivity_s_per_m, fm.sigma_w) * o.radius_m ** 2
                cx, cy = o.position_m[0], o.position_m[1]
                heights = ((1, 0.0), (-1, 0.0), (-1, -2 * d)) if mirrors else ((1, 0.0),)

                def integrand(z, cx=cx, cy=cy, q0=q0, sensor=sensor):
                    e = np.zeros(2)
                    for t, s in tips:
                        r = np.array([cx - t[0], cy - t[1], z - t[2]])
                        e += s * r[:2] / np.linalg.norm(r) ** 3
                    q = fm.k * q0 * e
                    v = 0.0
                    for m, b in heights:
                        r = np.array([sensor[0] - cx, sensor[1] - cy, sensor[2] - (m * z + b)])
                        v += (q @ r[:2]) / np.linalg.norm(r) ** 3
                    return v

                zs = sensor[2]
                total += sign * quad(integrand, -d, 0.0, points=[zs], epsabs=0.0, epsrel=1e-9, limit=200)[0]
        out[n] = total
    return out


def scene_depth(fm: FieldModel) -> float:
    return float(fm.scene.water_depth_m)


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
    n_ref = 200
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
