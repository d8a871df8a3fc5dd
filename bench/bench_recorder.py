"""Recording overhead: a 2,500-particle min-variance localisation with the null
recorder against the same run logged to an ``.rrd`` file (target: at most 20 % more
wall time, issue 5).

Both runs use the same seed, start and backend, so they take the same steps; the
recorded run's time includes opening the stream, logging the scene and the image,
and flushing and closing the file. Runs alternate (null, rerun, null, ...) so that
a machine shared with other work slows both alike. The default backend is the field
model (no MuJoCo); ``--backend twin`` also logs the MuJoCo geometry and the three moving
gantry bodies, and its 5-step trial is the shorter of the two, so it is the harder case.
Two recorder modes are timed: batched (rows sent as columns at the end; what ``--rrd``
alone uses) and live (rows sent at most 0.2 s after they are logged; what a viewer
gets, here streamed to a file so that no viewer's rendering competes for the CPU).

    python bench/bench_recorder.py [--repeats 21] [--particles 2500] [--backend model|twin]
    OPENBLAS_NUM_THREADS=2 python bench/bench_recorder.py     # with threaded BLAS
"""

from __future__ import annotations

import os

# One BLAS thread unless told otherwise (before numpy loads): on a shared 2-core machine
# BLAS threads oversubscribe the cores and make the baseline up to 3x slower and noisy.
# A faster baseline also makes the recorder's relative cost look larger, not smaller.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from estimator.cli import make_backend  # noqa: E402
from estimator.controllers import make_controller  # noqa: E402
from estimator.image import ElectricImage  # noqa: E402
from estimator.loop import LoopConfig, localise  # noqa: E402
from estimator.recorder import NullRecorder  # noqa: E402
from twin.recorder import RerunRecorder, open_recording, release_closed_recordings  # noqa: E402
from twin.rerun_scene import default_blueprint  # noqa: E402
from twin.scene import load_scene  # noqa: E402

START_XY_M = np.array([0.030, -0.025])


def one_run(scene, image, backend_name: str, n_particles: int, recorder_factory, seed: int,
            start_xy_m=START_XY_M):
    """(wall s, CPU s of the whole process, all threads, steps) of one localisation."""
    rng = np.random.default_rng(seed)
    args = argparse.Namespace(backend=backend_name, rig=None, limits=None, noise_free=False)
    backend = make_backend(backend_name, scene, args, rng)
    backend.move_to(start_xy_m)
    t0, c0 = time.perf_counter(), time.process_time()
    rec = recorder_factory()
    res = localise(backend, image, scene.prior_box, make_controller("min-variance"), rng,
                   config=LoopConfig(n_particles=n_particles), truth_xy_m=scene.truth_xy_m,
                   recorder=rec, scene=scene)
    if hasattr(rec, "close"):
        rec.close()
        # close() leaves freeing rerun's threads of earlier recordings to a background thread;
        # wait for it here, so that a recorded run pays for it in full and no other run does
        release_closed_recordings(wait=True)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    backend.close()
    return dt, dc, res.steps


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=21)
    p.add_argument("--particles", type=int, default=2500)
    p.add_argument("--backend", default="model")
    p.add_argument("--scene", default="large-delrin-fresh")
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--start", default=f"{START_XY_M[0] * 1e3:g},{START_XY_M[1] * 1e3:g}", metavar="X_MM,Y_MM",
                   help="carriage start (sets how many steps the trial takes)")
    a = p.parse_args(argv)
    start = np.array([float(v) for v in a.start.split(",")]) * 1e-3
    scene = load_scene(a.scene)
    image = ElectricImage.from_model(scene)
    tmp = Path(tempfile.mkdtemp(prefix="bench_rrd_"))
    counter = iter(range(10**6))

    def rerun_factory(live: bool):
        def make():
            path = tmp / f"run{next(counter)}.rrd"
            # as the CLI opens it (recorder_from_args): with the default blueprint
            return RerunRecorder(open_recording(rrd=path, blueprint=default_blueprint(scene)), scene=scene,
                                 owns_stream=True, live=live)
        return make

    kinds = {"null recorder": NullRecorder,
             "rerun, batched (--rrd)": rerun_factory(False),
             "rerun, live (viewer)": rerun_factory(True)}
    for make in kinds.values():                          # warm-up: imports, caches, first conversions
        one_run(scene, image, a.backend, a.particles, make, a.seed, start)
    wall = {k: [] for k in kinds}
    cpu = {k: [] for k in kinds}
    steps = set()
    for _ in range(a.repeats):                           # interleaved, so machine load hits all alike
        for k, make in kinds.items():
            w, c, s = one_run(scene, image, a.backend, a.particles, make, a.seed, start)
            wall[k].append(w)
            cpu[k].append(c)
            steps.add(s)
    if len(steps) != 1:
        raise SystemExit(f"bench_recorder: runs took different step counts {sorted(steps)}; not comparable")
    size = statistics.median(f.stat().st_size for f in tmp.glob("*.rrd"))
    print(f"scene {scene.name}, backend {a.backend}, {a.particles} particles, min-variance, "
          f"{steps.pop()} steps, median of {a.repeats} interleaved runs; file {size / 1e3:.0f} kB; "
          f"BLAS threads {os.environ['OPENBLAS_NUM_THREADS']}")
    w0, c0 = statistics.median(wall["null recorder"]), statistics.median(cpu["null recorder"])
    print(f"  {'':24s} {'wall ms':>9s} {'added':>9s} {'overhead':>9s} {'paired':>9s}   {'CPU ms':>9s} {'overhead':>9s}")
    for k in kinds:
        w, c = statistics.median(wall[k]), statistics.median(cpu[k])
        # each repeat ran null, batched, live back to back: the median of those pairs' ratios
        # cancels the machine's slow drifts, which the ratio of medians does not
        paired = statistics.median(x / y for x, y in zip(wall[k], wall["null recorder"])) - 1.0
        print(f"  {k:24s} {w * 1e3:9.1f} {(w - w0) * 1e3:+9.1f} {100 * (w - w0) / w0:+8.1f}% {100 * paired:+8.1f}%   "
              f"{c * 1e3:9.1f} {100 * (c - c0) / c0:+8.1f}%")
    print("  target: wall-time overhead <= +20 % ('paired': median over repeats of recorded / null run; "
          "CPU time counts rerun's own threads too)")
    for f in tmp.glob("*.rrd"):
        f.unlink()
    tmp.rmdir()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
