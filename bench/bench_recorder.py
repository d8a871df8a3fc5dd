"""Recording cost: a 2,500-particle min-variance localisation with the null recorder against
the same run logged to rerun.

Both runs use the same seed, start and backend, so they take the same steps. Runs alternate
(null, file, live, null, ...) so that a machine shared with other work slows all alike;
"paired" is the median over repeats of recorded / null time, which cancels the machine's slow
drifts. The times run from making the recorder until ``close()`` has returned, when the file is
complete (footer index written, file closed). Recorders are made as the commands make them:
``--rrd`` alone (rows sent as columns when the run closes) and live (each row sent as it is
logged, as a viewer gets them; streamed to a file here so that no viewer's rendering competes
for the CPU).

``--table STARTS`` also times Table I's own trials (its 8 conditions, STARTS starts each, both
controllers) with and without a recording per trial, the workload of ``table1 --rrd-dir`` in
one process.

The default backend is the field model (no MuJoCo); ``--backend twin`` also logs the MuJoCo
geometry and the three moving gantry bodies.

    python bench/bench_recorder.py [--repeats 15] [--particles 2500] [--backend model|twin]
                                   [--start=X_MM,Y_MM] [--table STARTS]
"""

from __future__ import annotations

import os

# One BLAS thread unless told otherwise (before numpy loads): on a shared 2-core machine BLAS
# threads oversubscribe the cores and make the baseline slower and noisy.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from electrolocation.estimator.controllers import make_controller  # noqa: E402
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.loop import localise  # noqa: E402
from electrolocation.lab.args import parse_xy_mm  # noqa: E402
from electrolocation.lab.backends import make_backend  # noqa: E402
from electrolocation.lab.experiments import TABLE1_CONDITIONS, starts_for, stable_id  # noqa: E402
from electrolocation.lab.recording import RerunRecorder, open_recording  # noqa: E402
from electrolocation.lab.rerun_scene import default_blueprint  # noqa: E402
from electrolocation.models.scene import load_scene  # noqa: E402
from electrolocation.twin.images import model_image  # noqa: E402


def one_run(scene, image, backend_name, n_particles, start_xy_m, seed, controller="min-variance", rrd=None,
            live=False):
    """(wall s until the recording is complete, steps) of one localisation."""
    rng = np.random.default_rng(seed)
    backend = make_backend(backend_name, scene, argparse.Namespace(rig=None, limits=None, noise_free=False,
                                                                    start=None), rng)
    backend.move_to(start_xy_m)
    t0 = time.perf_counter()
    rec = None
    if rrd is not None:
        rec = RerunRecorder(open_recording(rrd=rrd, blueprint=default_blueprint(scene)), scene=scene,
                            owns_stream=True, live=live)
    res = localise(backend, image, scene.prior_box, make_controller(controller), rng,
                   config=EstimatorConfig(n_particles=n_particles), truth_xy_m=scene.truth_xy_m, recorder=rec,
                   scene=scene)
    if rec is not None:
        rec.close()
    wall = time.perf_counter() - t0
    backend.close()
    return wall, res.steps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--particles", type=int, default=2500)
    ap.add_argument("--backend", choices=("model", "twin"), default="model")
    ap.add_argument("--start", type=parse_xy_mm, default=parse_xy_mm("30,-25"))
    ap.add_argument("--table", type=int, default=0, metavar="STARTS")
    a = ap.parse_args(argv)
    scene = load_scene("large-delrin-fresh")
    image = model_image(scene)
    with tempfile.TemporaryDirectory() as d:
        times = {"none": [], "file": [], "live": []}
        steps = None
        one_run(scene, image, a.backend, a.particles, a.start, 0, rrd=Path(d) / "warm.rrd")     # warm up
        for k in range(a.repeats):
            for kind in times:
                rrd = None if kind == "none" else Path(d) / f"{kind}-{k}.rrd"
                wall, steps = one_run(scene, image, a.backend, a.particles, a.start, 0, rrd=rrd, live=kind == "live")
                times[kind].append(wall)
        base = statistics.median(times["none"])
        print(f"backend {a.backend}, {a.particles} particles, {steps} steps, {a.repeats} repeats "
              f"(medians; paired = median of recorded / unrecorded in the same repeat)")
        print(f"  no recording        {base * 1e3:7.1f} ms")
        for kind in ("file", "live"):
            med = statistics.median(times[kind])
            paired = statistics.median(r / n for r, n in zip(times[kind], times["none"]))
            print(f"  {kind:5s} (complete)    {med * 1e3:7.1f} ms   +{(med - base) * 1e3:5.1f} ms   "
                  f"paired {100 * (paired - 1):+5.1f} %")
        if a.table:
            total = {"none": [], "file": []}
            for rep in range(3):
                for kind in total:
                    t0 = time.perf_counter()
                    for cond in TABLE1_CONDITIONS:
                        sc = load_scene(cond)
                        img = model_image(sc)
                        for si, st in enumerate(starts_for(stable_id(cond), sc, a.table, 0)):
                            for ctrl in ("random-walk", "min-variance"):
                                rrd = None if kind == "none" else Path(d) / f"t{rep}-{cond}-{si}-{ctrl}.rrd"
                                one_run(sc, img, a.backend, a.particles, st, si, controller=ctrl, rrd=rrd)
                    total[kind].append(time.perf_counter() - t0)
            n = 16 * a.table
            base_t, rec_t = statistics.median(total["none"]), statistics.median(total["file"])
            print(f"  Table I workload, {n} trials, 3 repeats: {base_t:.2f} s without, {rec_t:.2f} s with a file "
                  f"per trial ({100 * (rec_t / base_t - 1):+.1f} %, {(rec_t - base_t) / n * 1e3:.1f} ms a trial)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
