"""Cost against the number of objects, 1 to 10,000: field solver, MuJoCo scene build, twin cycle,
rerun scene logging; and the issue's targets at 10,000 objects.

    python bench/bench_scaling.py [--repeats 3] [--readings 100000] [--png docs/scaling.png]

Scenes: the gravel bed's first k pebbles (gravel-10000-large-steel-fresh; the first k objects of a
clutter table do not depend on its count) plus its steel sphere, for k + 1 = 1 ... 10,001. Figures:

* field solver: noise-free readings at random carriage positions over the workspace, per object-
  reading, and at 10,000 objects the full 100,000 readings (time and the peak of traced memory);
  reference, in the same run: the six-cylinder scene's 100,000 readings (bench/bench_field.py's case);
* MjSpec build + compile of the scene (twin.mjcf.build_model);
* a twin sense-move cycle (10 mm move, 10 readings; bench/bench_twin.py's cycle) as x real time;
* rerun: the static scene logged to a file (lab.rerun_scene.log_scene, from the MuJoCo model).

Medians of ``--repeats`` runs. The machine is shared: the figures move with its load.
"""

from __future__ import annotations

import argparse
import re
import resource
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))


def gravel(k: int):
    from dataclasses import replace

    from electrolocation.models.scene import load_scene, parse_scene
    base = load_scene("gravel-10000-large-steel-fresh")
    if k <= 1:
        return replace(base, objects=base.objects[:1], clutter=())
    return parse_scene(re.sub(r"(?m)^count = \d+", f"count = {k - 1}", Path(base.source).read_text(encoding="utf-8")), source=f"gravel({k})")


def med(f, repeats):
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def main(argv=None) -> int:
    import rerun as rr

    from bench_twin import cycle_ratio
    from electrolocation.lab import rerun_scene as rs
    from electrolocation.models.scene import load_scene
    from electrolocation.twin import mjcf
    from electrolocation.twin.backend import TwinBackend
    from electrolocation.twin.field import FieldModel
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--readings", type=int, default=100_000)
    ap.add_argument("--counts", default="1,10,100,1000,10001")
    ap.add_argument("--png", default=None)
    ap.add_argument("--target-readings", type=int, default=None,
                    help="readings for the 10,000-object check (default --readings); fewer are scaled up linearly")
    args = ap.parse_args(argv)
    counts = [int(c) for c in args.counts.split(",")]
    rng = np.random.default_rng(0)

    six = FieldModel(load_scene("global-six-cylinders"))
    xy6 = rng.uniform(-0.1, 0.1, (args.readings, 2))
    six.carriage_signal_v(xy6[:1000])
    t6 = med(lambda: six.carriage_signal_v(xy6), args.repeats)
    ref_ns = t6 / (args.readings * 6) * 1e9
    print(f"reference: six cylinders, {args.readings} readings: median {t6 * 1e3:.0f} ms, "
          f"{ref_ns:.1f} ns per object-reading")

    rows = []
    tmp = Path("/tmp") if Path("/tmp").is_dir() else Path(".")
    for k in counts:
        scene = gravel(k)
        fm = FieldModel(scene)
        n = int(min(args.readings, max(2000, 5e7 // k)))          # enough work to time, not hours of it
        xy = rng.uniform(-0.15, 0.15, (n, 2))
        tf = med(lambda: fm.carriage_signal_v(xy), args.repeats)
        per = tf / (n * k) * 1e9
        tb = med(lambda: mjcf.build_model(scene), args.repeats)
        backend = TwinBackend(scene, np.random.default_rng(0), limits=scene.survey_box)
        rt = statistics.median([cycle_ratio(backend, 5)[0] for _ in range(args.repeats)])
        times = []
        for i in range(args.repeats):
            rec = rr.RecordingStream("bench", recording_id=f"scaling-{k}-{i}")
            rec.save(str(tmp / f"bench-scaling-{k}.rrd"))
            t0 = time.perf_counter()
            rs.log_scene(rec, scene, backend)
            times.append(time.perf_counter() - t0)
            rec.disconnect()
        backend.close()
        tr = statistics.median(times)
        rows.append((k, per, tb, rt, tr))
        print(f"{k:6d} objects: field {per:7.1f} ns per object-reading ({n} readings, {tf:.2f} s; "
              f"x{per / ref_ns:.2f} the six-object figure), build+compile {tb:.2f} s, twin {rt:.0f}x real time, "
              f"rerun scene {tr * 1e3:.0f} ms", flush=True)

    if counts[-1] >= 10_000:
        scene = gravel(counts[-1])
        fm = FieldModel(scene)
        n_check = args.target_readings or args.readings
        xy = rng.uniform(-0.15, 0.15, (n_check, 2))
        tracemalloc.start()
        t0 = time.perf_counter()
        fm.carriage_signal_v(xy)
        full = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        scaled = full * args.readings / n_check
        print(f"target check, {n_check} readings x {len(scene.objects)} objects: {full:.1f} s, so {scaled:.0f} s for "
              f"{args.readings} (target <= 20 s), peak traced memory {peak / 2**20:.0f} MiB, the process's peak resident "
              f"set {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10:.0f} MiB (target <= 2 GiB; the compiled "
              f"sums keep three scratch arrays of the objects' length, untraced, and the output grows by 8 bytes a "
              f"reading); one run, traced")
    if args.png:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        k = np.array([r[0] for r in rows])
        fig, ax = plt.subplots(figsize=(6.4, 4.4))
        ax.loglog(k, [r[1] * 1e-9 * r[0] * 1e5 for r in rows], "o-", label="field: 100,000 readings [s]")
        ax.loglog(k, [r[2] for r in rows], "s-", label="MjSpec build + compile [s]")
        ax.loglog(k, [0.92 / r[3] for r in rows], "^-", label="twin sense-move cycle, wall [s]")
        ax.loglog(k, [r[4] for r in rows], "d-", label="rerun scene logging [s]")
        ax.loglog(k, k * rows[-1][1] * 1e-9 * 1e5, ":", color="grey", label="linear in the objects")
        ax.set_xlabel("objects in the scene")
        ax.set_ylabel("wall time [s]")
        ax.set_title("Cost against object count (medians; shared 2-core machine)", fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(args.png, dpi=110)
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
