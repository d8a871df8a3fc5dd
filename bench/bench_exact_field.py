"""The exact sphere field's cost: us per sphere-reading, and the twin's real-time factor with it.

    PYTHONPATH=. python bench/bench_exact_field.py [--runs 5] [--cycles 20] [--field-only]

1. us per sphere-reading (one carriage pose, both sensors, one sphere) of the exact series
   (twin.sphere, field_kernels.spheres) against Eq. 1 (field_kernels.solids), measured in this
   run on the same poses: a batch of 20,000 poses over the large steel sphere's image (the carriage
   within +/-60 mm, the tips passing 3 mm over the sphere), free space and in the mirrored tank
   (the exact model's reflections to convergence against the dipole model's first-order mirrors),
   and the twin's one-pose path (FieldModel.tips_signal_v); and with ``[tank] side_walls`` (the
   Eq. 1 reference has no walls). Target: <= 20 us.
2. The twin (MuJoCo, TwinBackend) on the Table I scenes large-steel-fresh and small-delrin-salt
   with the exact model against the same scene with "dipole": simulated seconds per wall second
   over a sense-move cycle (bench/bench_twin.py's: a 10 mm move and 10 readings, here along the
   line from (-55, 0) to (45, 0) mm and back, over the target). Target: >= 200x.

Every figure is a median over ``--runs`` runs, each exact figure beside its Eq. 1 reference and
their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_twin import cycle_ratio  # noqa: E402

from electrolocation.models.scene import Box, load_scene  # noqa: E402
from electrolocation.twin.backend import TwinBackend  # noqa: E402
from electrolocation.twin.field import FieldModel  # noqa: E402


def batch_us(fm: FieldModel, xy: np.ndarray, runs: int) -> float:
    fm.carriage_signal_v(xy[:100])
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fm.carriage_signal_v(xy)
        times.append((time.perf_counter() - t0) / len(xy) * 1e6)
    return statistics.median(times)


def one_pose_us(fm: FieldModel, xy: np.ndarray, runs: int) -> float:
    o = fm.offsets_m
    tips = [np.ascontiguousarray(np.array([[*p, 0.0]] * 4) + np.array([o[k] for k in ("emitter_pos", "emitter_neg",
                                                                                          "sensor_a", "sensor_b")]))
            for p in xy[:2000]]
    fm.tips_signal_v(tips[0])
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        for t in tips:
            fm.tips_signal_v(t)
        times.append((time.perf_counter() - t0) / len(tips) * 1e6)
    return statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--cycles", type=int, default=20)
    ap.add_argument("--field-only", action="store_true", help="part 1 only (the field's cost), not the twin")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.06, 0.06, (20_000, 2))
    base = load_scene("large-steel-fresh")
    print(f"1. us per sphere-reading (large-steel-fresh, {len(xy)} poses within +/-60 mm; median of {args.runs})")
    print(f"{'path':36s} {'exact':>9s} {'Eq. 1':>9s} {'ratio':>7s}  target <= 20 us")
    for label, images, one, walls in (("batch, free space", False, False, False),
                                      ("batch, mirrored tank", True, False, False),
                                      ("one pose (twin), mirrored tank", True, True, False),
                                      ("batch, mirrored tank + side walls", True, False, True),
                                      ("one pose, mirrored tank + side walls", True, True, True)):
        ex = FieldModel(replace(base, field_model="exact", boundary_images=images, side_walls=walls))
        dp = FieldModel(replace(base, field_model="dipole", boundary_images=images))
        t_ex = (one_pose_us if one else batch_us)(ex, xy, args.runs)
        t_dp = (one_pose_us if one else batch_us)(dp, xy, args.runs)
        print(f"{label:36s} {t_ex:7.2f} us {t_dp:7.3f} us {t_ex / t_dp:6.1f}x  {'ok' if t_ex <= 20 else 'MISSED'}")
    if args.field_only:
        return 0

    print(f"\n2. the twin, sense-move cycle (10 mm move + 10 readings), median of {args.runs} runs x {args.cycles} cycles")
    print(f"{'scene':22s} {'exact':>10s} {'Eq. 1':>10s} {'ratio':>7s}  target >= 200x")
    for name in ("large-steel-fresh", "small-delrin-salt"):
        got = {}
        for model in ("exact", "dipole"):
            scene = load_scene(name).with_field(model)
            # the cycle walks 100 mm along x from 10 mm inside the limits' edge: over the target
            b = TwinBackend(scene, np.random.default_rng(0), limits=Box(-0.065, 0.065, -0.065, 0.065))
            got[model] = statistics.median(cycle_ratio(b, args.cycles)[0] for _ in range(args.runs))
            b.close()
        print(f"{name:22s} {got['exact']:9.0f}x {got['dipole']:9.0f}x {got['exact'] / got['dipole']:6.2f}x  "
              f"{'ok' if got['exact'] >= 200 else 'MISSED'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
