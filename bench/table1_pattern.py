"""The paper's Table I pattern from `electrolocate table1` runs: failures split into out of steps
and wrong stop, per controller, pooled over seeds, with binomial (Clopper-Pearson) intervals.

    python bench/table1_pattern.py RUN_DIR [RUN_DIR ...] [--label NAME] [--markdown]

Each RUN_DIR holds a `trials.jsonl` written by `electrolocate table1 --out RUN_DIR` (one seed
each; several dirs are pooled). A trial fails as the paper's (V-D, VI-B): no stop
(sqrt(trace P) <= 10 mm) within 35 steps ("out of steps", the paper's "robot getting lost") or
a stop more than 15 mm from the truth ("wrong stop"). Starts are also split at 45 mm from the
target, the paper's reliable reach (VI-B).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.stats import beta

CONTROLLERS = ("random-walk", "min-variance", "expected-variance", "info-gain")
PAPER = {"random-walk": "15/50 (almost all out of steps)", "min-variance": "1/50"}


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The exact two-sided binomial interval of a rate k/n."""
    a = (1 - level) / 2
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


def load(dirs) -> list[dict]:
    rows = []
    for d in dirs:
        p = Path(d) / "trials.jsonl"
        if not p.is_file():
            sys.exit(f"table1_pattern: {p}: no trials.jsonl (run electrolocate table1 --out {d} first)")
        for line in p.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                r["_dir"] = str(d)
                rows.append(r)
    return rows


def summary(rows: list[dict]) -> list[dict]:
    out = []
    for c in CONTROLLERS:
        rs = [r for r in rows if r["controller"] == c]
        if not rs:
            continue
        n = len(rs)
        lost = sum(1 for r in rs if not r["stopped"])
        wrong = sum(1 for r in rs if r["stopped"] and not r["success"])
        k = lost + wrong
        per_seed = []
        for d in dict.fromkeys(r["_dir"] for r in rs):
            s = [r for r in rs if r["_dir"] == d]
            per_seed.append(f"{sum(1 for r in s if not r['success'])}/{len(s)}")
        far = [r for r in rs if np.hypot(*r["start_mm"]) > 45.0]
        near = [r for r in rs if np.hypot(*r["start_mm"]) <= 45.0]
        lo, hi = clopper_pearson(k, n)
        out.append(dict(controller=c, n=n, failures=k, lost=lost, wrong=wrong, rate=k / n, lo=lo, hi=hi,
                        per_seed=", ".join(per_seed),
                        near=f"{sum(1 for r in near if not r['success'])}/{len(near)}",
                        far=f"{sum(1 for r in far if not r['success'])}/{len(far)}",
                        median_error=float(np.median([r["error_mm"] for r in rs])),
                        median_steps=float(np.median([r["steps"] for r in rs]))))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--label", default="")
    ap.add_argument("--markdown", action="store_true", help="table rows only, for the docs")
    a = ap.parse_args(argv)
    rows = summary(load(a.dirs))
    if not a.markdown:
        print("| twin | controller | failures (out of steps / wrong stop) | rate, 95 % interval | per seed | "
              "starts <= 45 mm / > 45 mm failing | median error | median steps | paper |")
        print("|---|---|---|---|---|---|---|---|---|")
    for s in rows:
        print(f"| {a.label} | {s['controller']} | {s['failures']}/{s['n']} ({s['lost']} / {s['wrong']}) | "
              f"{100 * s['rate']:.0f} % ({100 * s['lo']:.0f}-{100 * s['hi']:.0f} %) | {s['per_seed']} | "
              f"{s['near']} / {s['far']} | {s['median_error']:.1f} mm | {s['median_steps']:.0f} | "
              f"{PAPER.get(s['controller'], '-')} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
