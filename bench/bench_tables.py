"""End to end: ``table1`` (800 trials) plus ``table2`` (100 trials), images included.

Runs the two commands as a user would, with ``--workers`` (default 2), and
prints wall time per table, the total, and the peak resident memory of the
largest process (parent or a worker). ``--controllers``, ``--profile`` and ``--gains`` (as ``--set gain_factors=``) are
passed on: ``--controllers random-walk,min-variance,expected-variance,info-gain --gains 1,0.1``
runs every controller with gain switching (an image per gain recorded), the accuracy issue's
workload (target <= 6 min).

    PYTHONPATH=. python bench/bench_tables.py [--backend twin] [--workers 2] [--trials 50] [--out DIR]
        [--controllers A,B] [--profile paper|precise] [--gains 1,0.1] [--tables table1] [--set KEY=VALUE]

``--tables table1`` runs Table I alone: 8 conditions x 50 starts x the paper's 2 controllers (random
walk, min-variance) with recorded images, issue 33's target of <= 90 s with 2 workers. The load
average is printed at the start and the end (the machine is shared: compare runs minutes apart).
``--set off_grid_table_mm=1`` runs the tables with the images' off-grid model tabulated at 1 mm (opt-in:
the trials' numbers move by the table's interpolation, docs/estimator.md).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--backend", default="twin")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--out", default=None)
    ap.add_argument("--controllers", default=None, help="passed on to table1/table2")
    ap.add_argument("--profile", default=None, help="passed on to table1/table2")
    ap.add_argument("--gains", default=None, help="passed on to table1/table2")
    ap.add_argument("--tables", default="table1,table2", help="which tables (default both)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an estimator setting passed on (repeatable), e.g. off_grid_table_mm=1")
    a = ap.parse_args()
    tables = [t for t in a.tables.split(",") if t]
    if not tables or any(t not in ("table1", "table2") for t in tables):
        raise SystemExit(f"bench_tables.py: --tables must name table1 and/or table2, got {a.tables!r}")
    print(f"load average at the start: {' '.join(f'{v:.2f}' for v in os.getloadavg())} ({os.cpu_count()} cores)")
    passed = [arg for name in ("controllers", "profile") if getattr(a, name) for arg in (f"--{name}", getattr(a, name))]
    passed += ["--set", f"gain_factors={a.gains}"] if a.gains else []
    passed += [arg for kv in a.set for arg in ("--set", kv)]
    heavy = bool(a.gains and "," in a.gains) or a.profile == "precise"
    target = ("<= 6 min, all controllers with gain switching" if heavy else
              "<= 90 s" if tables == ["table1"] else "<= 15 min")
    out = Path(a.out or tempfile.mkdtemp(prefix="bench-tables-"))
    total = 0.0
    for table in tables:
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "electrolocation.lab.cli", table, "--backend", a.backend,
                            "--workers", str(a.workers), "--trials", str(a.trials), "--out", str(out / table),
                            "--no-progress", *passed], capture_output=True, text=True)
        dt = time.perf_counter() - t
        total += dt
        if r.returncode != 0:
            print(r.stderr, file=sys.stderr)
            raise SystemExit(f"{table} failed (exit {r.returncode})")
        n = len((out / table / "trials.jsonl").read_text().splitlines())
        print(f"{table}: {n} trials in {dt:7.1f} s ({a.backend}, {a.workers} workers)")
    peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    print(f"total {total:7.1f} s = {total / 60:.1f} min (target {target}); "
          f"peak RSS of the largest process {peak_kib / 1024:.0f} MiB (target <= 2048 MiB)")
    print(f"load average at the end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(f"outputs in {out}")


if __name__ == "__main__":
    main()
