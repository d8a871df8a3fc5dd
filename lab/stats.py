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

from electrolocation.estimator.config import EstimatorConfig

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


_PAPER = EstimatorConfig()        # the paper's protocol: its stop, step limit and error bound


def stop_words(stop_rule: str, stop_mm: float) -> str:
    """A stop rule in words, for the success rule's sentence."""
    words = f"sqrt(trace P) <= {stop_mm:g} mm"
    return words + (" and the cloud is one mode" if stop_rule == "unimodal" else "")


SUCCESS_RULE = (f"A trial succeeds if it stops ({stop_words(_PAPER.stop_rule, _PAPER.stop_spread_mm)}) within "
                f"{_PAPER.max_steps} steps with its estimate within {_PAPER.fail_error_mm:g} mm of the truth; "
                f"otherwise it is a failure (paper V-D, VI-B).")
# for a command's help, where the settings are not known yet: the rule is that of the settings in force
RULE_OF_SETTINGS = (f"A trial succeeds if it stops by the stop rule of its settings within their max_steps steps "
                    f"with its estimate within their fail_error_mm of the truth; otherwise it is a failure (paper "
                    f"V-D, VI-B: {stop_words(_PAPER.stop_rule, _PAPER.stop_spread_mm)}, {_PAPER.max_steps} steps, "
                    f"{_PAPER.fail_error_mm:g} mm).")


def success_rule(stop: str | None = None, *, max_steps: int = _PAPER.max_steps,
                 fail_error_mm: float = _PAPER.fail_error_mm) -> str:
    """The success rule's sentence; ``stop``: the run's stop rule in words (default: the paper's),
    ``max_steps`` and ``fail_error_mm`` the run's (default: the paper's). The paper's rule is
    :data:`SUCCESS_RULE`; :func:`rule_in_force` is a config's."""
    paper = (max_steps, fail_error_mm) == (_PAPER.max_steps, _PAPER.fail_error_mm)
    if stop is None and paper:
        return SUCCESS_RULE
    stop = stop_words(_PAPER.stop_rule, _PAPER.stop_spread_mm) if stop is None else stop
    return (f"A trial succeeds if it stops ({stop}) within {max_steps} steps with its estimate within "
            f"{fail_error_mm:g} mm of the truth; otherwise it is a failure (paper V-D, VI-B, with this run's "
            f"{'stop rule' if paper else 'rules'}).")


def rule_in_force(config: EstimatorConfig) -> str:
    """The success rule of a run with ``config`` (the paper's sentence for the paper's rules)."""
    paper_stop = (config.stop_rule, config.stop_spread_mm) == (_PAPER.stop_rule, _PAPER.stop_spread_mm)
    return success_rule(None if paper_stop else stop_words(config.stop_rule, config.stop_spread_mm),
                        max_steps=config.max_steps, fail_error_mm=config.fail_error_mm)


_CRB_RULE = ("Error/CRB: a trial's error over the Cramer-Rao bound of its readings at the truth (crb_mm; "
             "about 0.83 for an efficient estimator).")
_STAT_RULE = ("Mean error and mean steps: over the starts where every controller succeeded (paper VI-B); "
              "medians: over all trials, failures included.")


def to_markdown(rows, *, title: str = "", table: str = "table1", stop: str | None = None,
                rule: str | None = None) -> str:
    """A Table I-style table (target and water columns) or, for ``table="table2"``, a Table II-style
    one (the map localisation: no target or water), each with its own legend. ``rule``: the run's
    success rule (:func:`rule_in_force`); or ``stop``, its stop rule in words where it is not the
    paper's (:func:`stop_words`), with the paper's step limit and error bound."""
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
    out += ["", (rule or success_rule(stop)) + " " + _STAT_RULE + " " + _CRB_RULE]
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
