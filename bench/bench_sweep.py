"""Sweep throughput: trials per second against the executor and the number of workers.

Runs the same small sweep (model backend, model image, so only the trials are
timed) on: a pool of one local process (the reference, measured in the same
run), 2 local processes, Dask LocalClusters of 1 and 2 workers, and inline in
this process (no pool, all BLAS threads); several repeats each, median reported.
Pool workers run one BLAS thread each (as Dask's nanny sets). Scaling efficiency = throughput(2) / (2 x throughput(1)). The Dask
overhead per trial is the difference of wall time per trial against local
processes at the same worker count (cluster start-up included, as a user pays it).

    python bench/bench_sweep.py [--trials 12] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from electrolocation.lab.executors import ExecutorSpec
from electrolocation.lab.sweep import run_sweep
from electrolocation.lab.sweep_spec import parse_sweep

SWEEP = """
[sweep]
name = "bench"
scene = "large-delrin-fresh"
controllers = ["random-walk", "min-variance"]
particles = [2500]
trials = {trials}
seeds = [0]
backend = "model"
image = "model"
[grid]
"amplifier.gain" = [2.5e4, 1e5]
"""


def time_run(sweep, spec) -> tuple[float, int]:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = run_sweep(sweep, d, executor_spec=spec, progress=False)
        return time.perf_counter() - t0, len(res["trials"])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=12, help="starts per cell (4 cells)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    sweep = parse_sweep(SWEEP.format(trials=args.trials))
    specs = {"processes x1 (reference)": ExecutorSpec(1, inline=False), "processes x2": ExecutorSpec(2),
             "dask LocalCluster x1": ExecutorSpec(1, "local:1"), "dask LocalCluster x2": ExecutorSpec(1, "local:2"),
             "inline (no pool)": ExecutorSpec(1)}
    med = {}
    for name, spec in specs.items():
        times = []
        for _ in range(args.repeats):
            t, n = time_run(sweep, spec)
            times.append(t)
        med[name] = (statistics.median(times), n)
        print(f"{name:24s} {n} trials: median {med[name][0]:6.2f} s  ->  {n / med[name][0]:5.2f} trials/s "
              f"(runs: {', '.join(f'{t:.2f}' for t in times)})")
    t1, n = med["processes x1 (reference)"]
    t2, _ = med["processes x2"]
    td2, _ = med["dask LocalCluster x2"]
    td1, _ = med["dask LocalCluster x1"]
    print(f"scaling efficiency, processes 1 -> 2: {t1 / (2 * t2):.0%} (speed-up x{t1 / t2:.2f} on 2 cores)")
    print(f"scaling efficiency, dask 1 -> 2:      {td1 / (2 * td2):.0%}")
    print(f"dask overhead against local processes at 2 workers: {(td2 - t2) / n * 1e3:+.0f} ms per trial "
          f"({td2 / t2:.2f}x the wall time, cluster start-up included)")


if __name__ == "__main__":
    main()
