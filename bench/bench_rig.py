"""Virtual-rig overhead: one sense-move step (a 10 mm move and 10 readings) through the GRBL and
sensor-board protocols over pseudo-terminals, against the same step on the model backend directly.

Prints the median of several runs per step, the serial overhead per step, and the ratio to the
direct backend measured in the same run. The virtual devices add no motion time of their own, so the
difference is the clients' protocol cost (send-and-wait, G4 P0, ? polling, checksummed readings).

    python bench/bench_rig.py [--repeats 5] [--steps 20]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from electrolocation.hardware.rig import RigBackend
from electrolocation.hardware.virtual import VirtualRig
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.models.scene import load_scene


def steps(backend, n: int, rng: np.random.Generator) -> float:
    t = time.perf_counter()
    for _ in range(n):
        c = backend.position()
        target = np.clip(c + rng.uniform(-0.010, 0.010, 2), -0.045, 0.045)
        backend.move_to(target)
        backend.measure(10)
    return (time.perf_counter() - t) / n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    scene = load_scene("small-delrin-fresh")
    direct = ModelBackend(scene, np.random.default_rng(0))
    behind = ModelBackend(scene, np.random.default_rng(0))
    with VirtualRig(behind, gain=scene.amplifier.gain) as vr:
        rig = RigBackend(vr.config(), scene=scene)
        try:
            d = [steps(direct, args.steps, np.random.default_rng(i)) for i in range(args.repeats)]
            r = [steps(rig, args.steps, np.random.default_rng(i)) for i in range(args.repeats)]
        finally:
            rig.close()
    md, mr = statistics.median(d), statistics.median(r)
    print(f"direct model backend: {md * 1e3:8.3f} ms per step (median of {args.repeats} x {args.steps})")
    print(f"through virtual rig:  {mr * 1e3:8.3f} ms per step")
    print(f"serial overhead:      {(mr - md) * 1e3:8.3f} ms per step; ratio {mr / md:.1f}x")


if __name__ == "__main__":
    main()
