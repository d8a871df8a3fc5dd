"""Recording overhead: a 2,500-particle min-variance localisation with the null
recorder against the same run logged to rerun (target: at most 20 % more wall time,
issue 5).

Both runs use the same seed, start and backend, so they take the same steps. Runs
alternate (null, batched, live, null, ...) so that a machine shared with other work
slows all alike; "paired" is the median over repeats of recorded / null time, which
cancels the machine's slow drifts. Recorders are made as the commands make them:
``--rrd`` alone (batched: rows sent as columns at the end) and live (rows sent at most 0.2 s after they are logged, as a viewer gets them; here
streamed to a file so that no viewer's rendering competes for the CPU). Both finish in
the background, as the commands do, so three times are taken:

* **returned**: from making the recorder until ``close()`` returns, i.e. until the
  localisation's caller has its result and every row has been converted and handed to
  rerun (all of the recorder's own work);
* **complete**: until the file is written, its footer index too, and closed
  (``wait_for_recordings()``): what a single run waits for before it can hand the file on
  (freeing the closed stream's threads is left to the background, as in the commands; the
  bench waits for that after each sample, outside the timing, so that it never runs into the
  next one);
* **in a table**: ``--sequence`` trials back to back, each to its own file, until all are
  complete, as ``table1 --rrd-dir`` runs them in one process: each file is completed
  while the next trial runs.

``--table STARTS`` also times Table I's own trials (its 8 conditions, STARTS starts each,
both controllers; 5 interleaved repeats) with and without a recording per trial, the
workload of ``table1 --rrd-dir`` in one process.

The default backend is the field model (no MuJoCo); ``--backend twin`` also logs the
MuJoCo geometry and the three moving gantry bodies.

    python bench/bench_recorder.py [--repeats 21] [--particles 2500] [--backend model|twin]
                                   [--start=X_MM,Y_MM] [--sequence 4] [--table STARTS]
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

from electrolocation.lab.cli import make_backend  # noqa: E402
from electrolocation.estimator.controllers import make_controller  # noqa: E402
from electrolocation.twin.images import model_image
from electrolocation.estimator.loop import LoopConfig, localise  # noqa: E402
from electrolocation.estimator.recorder import NullRecorder  # noqa: E402
from electrolocation.lab.recording import (RerunRecorder, open_recording, release_closed_recordings,  # noqa: E402
                           wait_for_recordings)
from electrolocation.lab.rerun_scene import default_blueprint  # noqa: E402
from electrolocation.models.scene import load_scene  # noqa: E402

START_XY_M = np.array([0.030, -0.025])


def _backend_at(scene, backend_name: str, seed: int, start_xy_m):
    """A fresh backend with its carriage at the start, and the generator the run goes on with."""
    rng = np.random.default_rng(seed)
    args = argparse.Namespace(backend=backend_name, rig=None, limits=None, noise_free=False)
    backend = make_backend(backend_name, scene, args, rng)
    backend.move_to(start_xy_m)
    return backend, rng


def _localise(scene, image, backend, rng, n_particles: int, recorder):
    return localise(backend, image, scene.prior_box, make_controller("min-variance"), rng,
                    config=LoopConfig(n_particles=n_particles), truth_xy_m=scene.truth_xy_m,
                    recorder=recorder, scene=scene)


def _all_recordings_complete() -> None:
    if wait_for_recordings():
        raise SystemExit("bench_recorder: a recording could not be written")


def _settle() -> None:
    """Outside the timed part: free what the closed recordings left (the background sweep),
    so that it does not run into the next sample, recorded or not."""
    release_closed_recordings(wait=True)


def one_run(scene, image, backend_name: str, n_particles: int, recorder_factory, seed: int,
            start_xy_m=START_XY_M):
    """(returned s, complete s, CPU s of the whole process, steps) of one localisation."""
    backend, rng = _backend_at(scene, backend_name, seed, start_xy_m)
    t0, c0 = time.perf_counter(), time.process_time()
    rec = recorder_factory()
    res = _localise(scene, image, backend, rng, n_particles, rec)
    recorded = hasattr(rec, "close")
    if recorded:
        rec.close()
    returned = time.perf_counter() - t0
    if recorded:
        _all_recordings_complete()
    complete = time.perf_counter() - t0
    dc = time.process_time() - c0
    backend.close()
    _settle()
    return returned, complete, dc, res.steps


def sequence_run(scene, image, backend_name: str, n_particles: int, recorder_factory, seed: int, start_xy_m,
                 n: int) -> float:
    """Wall s of ``n`` localisations back to back (each with its own recorder), until every
    recording is complete: recordings finish in the background while the next trial runs."""
    t0 = time.perf_counter()
    for _ in range(n):
        backend, rng = _backend_at(scene, backend_name, seed, start_xy_m)
        rec = recorder_factory()
        _localise(scene, image, backend, rng, n_particles, rec)
        if hasattr(rec, "close"):
            rec.close()
        backend.close()
    _all_recordings_complete()
    elapsed = time.perf_counter() - t0
    _settle()
    return elapsed


def table_specs(backend_name: str, n_particles: int, starts: int, rrd_dir: Path | None, *, seed: int = 0):
    """The trials of Table I (its 8 conditions, ``starts`` starts each, both controllers), as
    ``table1 --workers 1`` makes them, each recorded to ``rrd_dir`` (``--rrd-dir``) or not."""
    from electrolocation.lab.experiments import TABLE1_CONDITIONS, table_trial_specs
    from electrolocation.lab.recording import trial_rrd_path
    for c in TABLE1_CONDITIONS:
        if c not in _IMAGES:
            _IMAGES[c] = model_image(load_scene(c))
    images = {c: ("", _IMAGES[c]) for c in TABLE1_CONDITIONS}
    return table_trial_specs(TABLE1_CONDITIONS, starts, seed, ("random-walk", "min-variance"), backend=backend_name,
                             images=images, n_particles=n_particles, rrd_background=True,
                             rrd_for=None if rrd_dir is None else
                             (lambda cond, ctrl, si: (str(trial_rrd_path(rrd_dir, cond, ctrl, si)), None)))


_IMAGES: dict = {}


def table_run(specs) -> tuple[dict, list]:
    """Wall s per controller (each trial from its start until its recorder is closed; the last
    recording's finishing counted too), and the step counts."""
    from electrolocation.lab.experiments import run_trial
    by: dict = {}
    steps = []
    for spec in specs:
        t0 = time.perf_counter()
        rec = run_trial(spec)
        by[spec.controller] = by.get(spec.controller, 0.0) + time.perf_counter() - t0
        steps.append(rec["steps"])
    t0 = time.perf_counter()
    _all_recordings_complete()
    by["finishing the last"] = time.perf_counter() - t0
    _settle()
    return by, steps


def _paired(xs, ys) -> float:
    """Median over repeats of x / y, minus one."""
    return statistics.median(x / y for x, y in zip(xs, ys)) - 1.0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=21)
    p.add_argument("--particles", type=int, default=2500)
    p.add_argument("--backend", default="model")
    p.add_argument("--scene", default="large-delrin-fresh")
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--start", default=f"{START_XY_M[0] * 1e3:g},{START_XY_M[1] * 1e3:g}", metavar="X_MM,Y_MM",
                   help="carriage start (sets how many steps the trial takes); --start=-30,-30 for a "
                        "negative first value")
    p.add_argument("--sequence", type=int, default=4, metavar="N",
                   help="trials back to back for the table-run figure (0: skip it)")
    p.add_argument("--table", type=int, default=0, metavar="STARTS",
                   help="also time Table I's trials (8 conditions x STARTS starts x 2 controllers) with and "
                        "without --rrd-dir, 5 interleaved repeats (0: skip)")
    a = p.parse_args(argv)
    start = np.array([float(v) for v in a.start.split(",")]) * 1e-3
    scene = load_scene(a.scene)
    image = model_image(scene)
    tmp = Path(tempfile.mkdtemp(prefix="bench_rrd_"))
    counter = iter(range(10**6))
    blueprint = default_blueprint(scene)

    def batched():          # as `--rrd FILE` makes it (electrolocation.lab.recording.recorder_from_args)
        return RerunRecorder(open_recording(rrd=tmp / f"run{next(counter)}.rrd", blueprint=blueprint), scene=scene,
                             owns_stream=True, live=False, finish_in_background=True)

    def live():             # as `--connect URL` makes it, but to a file
        return RerunRecorder(open_recording(rrd=tmp / f"run{next(counter)}.rrd", blueprint=blueprint), scene=scene,
                             owns_stream=True, live=True, finish_in_background=True)

    kinds = {"null recorder": NullRecorder, "rerun, batched (--rrd)": batched, "rerun, live (viewer)": live}
    for make in kinds.values():                          # warm-up: imports, caches, first conversions
        one_run(scene, image, a.backend, a.particles, make, a.seed, start)
    ret = {k: [] for k in kinds}
    done = {k: [] for k in kinds}
    cpu = {k: [] for k in kinds}
    seq = {"null recorder": [], "rerun, batched (--rrd)": []}
    steps = set()
    for _ in range(a.repeats):                           # interleaved, so machine load hits all alike
        for k, make in kinds.items():
            r, d, c, s = one_run(scene, image, a.backend, a.particles, make, a.seed, start)
            ret[k].append(r)
            done[k].append(d)
            cpu[k].append(c)
            steps.add(s)
        if a.sequence > 0:
            for k in seq:
                seq[k].append(sequence_run(scene, image, a.backend, a.particles, kinds[k], a.seed, start,
                                           a.sequence))
    if len(steps) != 1:
        raise SystemExit(f"bench_recorder: runs took different step counts {sorted(steps)}; not comparable")
    size = statistics.median(f.stat().st_size for f in tmp.glob("*.rrd"))
    print(f"scene {scene.name}, backend {a.backend}, {a.particles} particles, min-variance, "
          f"{steps.pop()} steps, median of {a.repeats} interleaved runs; file {size / 1e3:.0f} kB; "
          f"BLAS threads {os.environ['OPENBLAS_NUM_THREADS']}")
    null = "null recorder"
    w0, c0 = statistics.median(ret[null]), statistics.median(cpu[null])
    print(f"  {'':24s} {'returned':>9s} {'added':>8s} {'paired':>8s}   {'complete':>9s} {'paired':>8s}   "
          f"{'CPU ms':>7s} {'overhead':>8s}")
    for k in kinds:
        w, d, c = statistics.median(ret[k]), statistics.median(done[k]), statistics.median(cpu[k])
        print(f"  {k:24s} {w * 1e3:7.1f}ms {(w - w0) * 1e3:+6.1f}ms {100 * _paired(ret[k], ret[null]):+7.1f}%   "
              f"{d * 1e3:7.1f}ms {100 * _paired(done[k], ret[null]):+7.1f}%   "
              f"{c * 1e3:7.1f} {100 * (c - c0) / c0:+7.1f}%")
    if a.sequence > 0:
        s0, s1 = statistics.median(seq[null]), statistics.median(seq["rerun, batched (--rrd)"])
        print(f"  in a table, {a.sequence} trials back to back until every file is complete: "
              f"{s0 * 1e3:.0f} ms -> {s1 * 1e3:.0f} ms, {100 * _paired(seq['rerun, batched (--rrd)'], seq[null]):+.1f}% "
              f"paired ({(s1 - s0) * 1e3 / a.sequence:+.1f} ms a trial)")
    print("  target: wall-time overhead <= +20 %. returned: until close() returns (the run's result and "
          "all of the recorder's conversion); complete: until the file is written and closed; CPU: the whole process, rerun's threads too")
    if a.table > 0:
        _table_figure(a, tmp)
    for f in tmp.glob("*.rrd"):
        f.unlink()
    tmp.rmdir()
    return 0


def _table_figure(a, tmp: Path) -> None:
    plain = table_specs(a.backend, a.particles, a.table, None)
    recorded = table_specs(a.backend, a.particles, a.table, tmp)
    table_run(recorded[:2])                               # warm-up
    runs = {"null": [], "rrd": []}
    steps = None
    for _ in range(5):
        for k, specs in (("null", plain), ("rrd", recorded)):
            by, st = table_run(specs)
            if steps is not None and st != steps:
                raise SystemExit("bench_recorder: table trials took different steps with and without recording")
            steps = st
            runs[k].append(by)
    print(f"Table I's trials, backend {a.backend}: {len(plain)} trials (8 conditions x {a.table} starts x "
          f"2 controllers), {sum(steps)} steps, median of 5 interleaved runs, each trial to its own file:")
    for ctrl in ("random-walk", "min-variance", "all"):
        def total(by):
            return sum(v for k, v in by.items() if ctrl == "all" or k == ctrl)
        t0 = statistics.median(total(by) for by in runs["null"])
        t1 = statistics.median(total(by) for by in runs["rrd"])
        pair = _paired([total(by) for by in runs["rrd"]], [total(by) for by in runs["null"]])
        n = sum(1 for s in plain if ctrl == "all" or s.controller == ctrl)
        print(f"  {ctrl:13s} {n:3d} trials  {t0:7.2f} s -> {t1:7.2f} s  {100 * pair:+6.1f}% paired  "
              f"({(t1 - t0) * 1e3 / n:+.1f} ms a trial)")


if __name__ == "__main__":
    raise SystemExit(main())
