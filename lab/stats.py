"""Table I / Table II statistics, exactly as paper section VI-B defines them.

* success: trials labelled SUCCESS, with the FAILURE count beside it;
* mean error and mean steps: over the start positions where *both*
  controllers succeeded (failures often end far off, VI-B);
* median error and median steps: over all trials, failures included;
* two overall rows, one per controller, pooling every condition (the paired
  filter applied per condition and start).

A trial record is a mapping with ``condition``, ``start_index``,
``controller``, ``success``, ``error_mm`` and ``steps`` (``trials.jsonl``).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

CONTROLLER_ORDER = ("random-walk", "min-variance")
SHORT = {"random-walk": "rnd wlk", "min-variance": "min var", "expected-variance": "exp var",
         "info-gain": "info gain"}


@dataclass(frozen=True)
class Row:
    condition: str
    controller: str
    n: int
    success: int
    failures: int
    mean_error_mm: float      # paired successes
    median_error_mm: float    # all trials
    mean_steps: float         # paired successes
    median_steps: float       # all trials
    n_paired: int
    median_error_crb: float = math.nan   # all trials with a Cramer-Rao bound: median of error / crb_mm


def _mean(v):
    return float(np.mean(v)) if len(v) else math.nan


def _median(v):
    return float(np.median(v)) if len(v) else math.nan


def _err(t):
    e = t.get("error_mm")
    return math.nan if e is None else float(e)


def _ratio(t):
    e, c = t.get("error_mm"), t.get("crb_mm")
    return math.nan if e is None or c is None or not c > 0 else float(e) / float(c)


def table_rows(trials, *, controllers=CONTROLLER_ORDER, by: str = "controller") -> list[Row]:
    """Rows per (condition, controller) in first-seen condition order, then the overall rows.
    ``by="arm"`` groups by the trials' ``arm`` label instead (``controllers`` then lists labels)."""
    field_ = by
    groups = defaultdict(dict)     # (condition, start) -> controller -> trial
    conds = []
    for t in trials:
        c = t["condition"]
        if c not in conds:
            conds.append(c)
        key = (c, int(t["start_index"]))
        name = t.get(field_, "")
        if name in groups[key]:
            raise ValueError(f"duplicate trial {c}/{t['start_index']}/{name}")
        groups[key][name] = t
    paired = {k for k, v in groups.items() if all(ct in v and v[ct]["success"] for ct in controllers)}

    def row(cond_name, ctrl, keys):
        ts = [groups[k][ctrl] for k in keys if ctrl in groups[k]]
        pk = [groups[k][ctrl] for k in keys if k in paired]
        succ = sum(bool(t["success"]) for t in ts)
        ratios = [r for r in (_ratio(t) for t in ts) if math.isfinite(r)]
        return Row(cond_name, ctrl, len(ts), succ, len(ts) - succ,
                   _mean([_err(t) for t in pk]), _median([_err(t) for t in ts]),
                   _mean([t["steps"] for t in pk]), _median([t["steps"] for t in ts]), len(pk),
                   _median(ratios))

    rows = []
    for c in conds:
        keys = sorted(k for k in groups if k[0] == c)
        rows.extend(row(c, ctrl, keys) for ctrl in controllers)
    if len(conds) > 1:
        keys = sorted(groups)
        rows.extend(row("overall", ctrl, keys) for ctrl in controllers)
    return rows


def counted(n: int, word: str) -> str:
    """'1 start', '2 starts': a count and its noun."""
    return f"{n} {word}{'' if n == 1 else 's'}"


def _f(v, nd=1):
    return "-" if not math.isfinite(v) else f"{v:.{nd}f}"


def describe(condition: str) -> tuple[str, str]:
    """'large-delrin-fresh' -> ('Large P', 'fresh') in the paper's words."""
    parts = condition.split("-")
    if len(parts) == 3 and parts[1] in ("delrin", "steel"):
        size = parts[0].capitalize()
        return f"{size} {'P' if parts[1] == 'delrin' else 'S'}", parts[2]
    return condition, ""


SUCCESS_RULE = ("A trial succeeds if it stops (sqrt(trace P) <= 10 mm) within 35 steps with its estimate "
                "within 15 mm of the truth; otherwise it is a failure (paper V-D, VI-B).")


def stop_words(stop_rule: str, stop_mm: float) -> str:
    """A stop rule in words, for the success rule's sentence."""
    words = f"sqrt(trace P) <= {stop_mm:g} mm"
    return words + (" and the cloud is one mode" if stop_rule == "unimodal" else "")


def success_rule(stop: str | None = None) -> str:
    """The success rule's sentence; ``stop``: the run's stop rule in words (default: the paper's)."""
    if stop is None:
        return SUCCESS_RULE
    return (f"A trial succeeds if it stops ({stop}) within 35 steps with its estimate within 15 mm of the "
            f"truth; otherwise it is a failure (paper V-D, VI-B, with this run's stop rule).")


_CRB_RULE = ("Error/CRB: a trial's error over the Cramer-Rao bound of its readings at the truth (crb_mm; "
             "about 0.83 for an efficient estimator).")
_STAT_RULE = ("Mean error and mean steps: over the starts where every controller succeeded (paper VI-B); "
              "medians: over all trials, failures included.")


def to_markdown(rows, *, title: str = "", table: str = "table1", stop: str | None = None) -> str:
    """A Table I-style table (target and water columns) or, for ``table="table2"``, a Table II-style
    one (the map localisation: no target or water), each with its own legend. ``stop``: the run's
    stop rule in words, where it is not the paper's (:func:`stop_words`)."""
    out = [title, ""] if title else []
    stats = ("| Success trials (failures) | Mean error [mm] | Median error [mm] | Mean steps | Median steps "
             "| Median error/CRB |")
    if table == "table2":
        out += ["| Map | Controller " + stats, "|---|---|---|---|---|---|---|---|"]
    else:
        out += ["| Target | Water | Controller " + stats, "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cells = f"{SHORT.get(r.controller, r.controller)} | {r.success} ({r.failures}) | {_f(r.mean_error_mm)} " \
                f"| {_f(r.median_error_mm)} | {_f(r.mean_steps)} | {_f(r.median_steps)} | {_f(r.median_error_crb, 2)} |"
        if table == "table2":
            out.append(f"| {'Overall' if r.condition == 'overall' else r.condition} | {cells}")
        else:
            tgt, water = ("Overall", "") if r.condition == "overall" else describe(r.condition)
            out.append(f"| {tgt} | {water} | {cells}")
    out += ["", success_rule(stop) + " " + _STAT_RULE + " " + _CRB_RULE]
    if table == "table2":
        out.append("Global localisation (paper VI-C): the carriage localises itself against the six-cylinder "
                   "map; the error is that of the estimated map origin.")
    else:
        out.append("P = plastic (Delrin), S = steel (440C); large = 38.1 mm, small = 12.7 mm; "
                   "fresh = 160 uS/cm, salt = 56,000 uS/cm.")
    return "\n".join(out) + "\n"


def to_csv(rows) -> str:
    head = ("condition,controller,n,success,failures,mean_error_mm,median_error_mm,mean_steps,median_steps,n_paired,"
            "median_error_crb")
    lines = [head]
    for r in rows:
        lines.append(",".join(str(v) for v in (r.condition, r.controller, r.n, r.success, r.failures,
                                                 r.mean_error_mm, r.median_error_mm, r.mean_steps,
                                                 r.median_steps, r.n_paired, r.median_error_crb)))
    return "\n".join(lines) + "\n"
