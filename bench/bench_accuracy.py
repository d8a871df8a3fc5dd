"""The accuracy study: every controller x stop rule x gain switching over Table I, against the
targets (median error <= 3 % of the diameter per sphere size, median steps <= 8, failures <= 2 %,
median error / CRB <= 1.5), with the paper's two controllers at the paper's settings in the same
run. The grid's arms resample as the precise profile does (resample-move; a label ends in
``.move``). Writes the docs/estimator.md table and the error-against-steps plot.

Each seed is one table run (``lab.experiments.run_table`` with labelled arms): its folder holds
``trials.jsonl``, ``run.json``, the recorded images (one per gain) and its own ``table1.md``;
``--resume`` carries an interrupted study on where it stopped. The arms of one seed share their
starts and, per controller, their per-trial seeds (the paper's min-variance arm is the trial a
plain ``table1 --seed S`` runs).

    PYTHONPATH=. python bench/bench_accuracy.py --out acc-study [--trials 50] [--seeds 0,1,2]
        [--conditions A,B] [--controllers A,B] [--stop-rules trace,unimodal] [--gain-switching off,on]
        [--depth off,on] [--depth-sd 1] [--refine off,on] [--image-step 1]
        [--backend model|twin] [--workers 1] [--resume] [--ideal] [--docs docs/estimator.md]
        [--plot docs/accuracy.png] [--fisher docs/fisher.png]

The full study (8 conditions x 50 starts x seeds 0-2, 20 arms) is 24,000 trials.
``--report-only`` re-reads the folders and writes the summaries without running anything.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from electrolocation.estimator.controllers import CONTROLLERS  # noqa: E402
from electrolocation.estimator.stopping import STOP_RULES  # noqa: E402
from electrolocation.lab.experiments import TABLE1_CONDITIONS, Arm, read_trials, run_table  # noqa: E402
from electrolocation.estimator.config import EstimatorConfig  # noqa: E402
from electrolocation.lab.profiles import load_profile  # noqa: E402

PRECISE = load_profile("precise")[0]

TARGET_FRACTION = 0.03          # median error <= 3 % of the diameter (the journal version's figure)
TARGET_STEPS = 8
TARGET_FAILURES = 0.02
TARGET_RATIO = 1.5
BEGIN, END = "<!-- accuracy-study:begin -->", "<!-- accuracy-study:end -->"


def arms_for(controllers, stop_rules, switching, precise=PRECISE, paper=True,
             stop_mm: float | None = None, depth=(False,), depth_sd_mm: float = 1.0,
             refine=(False,), image_step_mm: float = 1.0, n_particles: int = 2500) -> list[Arm]:
    """The paper's two controllers at the paper's settings (and with the unimodal stop rule at the
    paper's threshold: the rule's own test, against confident wrong stops), then the grid at the
    precise profile's threshold (or ``stop_mm``) and jitter; ``depth``: without and/or with the
    target's height in the belief (prior sd ``depth_sd_mm``; label suffix ``.depth``, or
    ``.depth0.5`` at another sd); ``refine``: with the image as recorded and/or refined with the
    field model to ``image_step_mm`` (suffix ``.fine``, or ``.fine0.5``)."""
    stop_mm = precise.stop_spread_mm if stop_mm is None else float(stop_mm)
    m = n_particles
    out = []
    if paper:
        out += [Arm("paper-random-walk", EstimatorConfig(controller="random-walk", n_particles=m)),
                Arm("paper-min-variance", EstimatorConfig(controller="min-variance", n_particles=m)),
                Arm("paper-random-walk.unimodal", EstimatorConfig(controller="random-walk", stop_rule="unimodal",
                                                                  n_particles=m)),
                Arm("paper-min-variance.unimodal", EstimatorConfig(controller="min-variance", stop_rule="unimodal",
                                                                   n_particles=m))]
    for ctrl in controllers:
        for rule in stop_rules:
            for on in switching:
                for with_depth, fine in ((d, f) for d in depth for f in refine):
                    tag = "" if stop_mm == precise.stop_spread_mm else f".T{stop_mm:g}"
                    tag += _depth_tag(depth_sd_mm) if with_depth else ""
                    tag += _fine_tag(image_step_mm) if fine else ""
                    tag += _jitter_tag(precise.jitter)
                    out.append(Arm(f"{ctrl}.{rule}.{'gains' if on else 'one-gain'}{tag}", EstimatorConfig(
                        controller=ctrl, stop_rule=rule, stop_spread_mm=stop_mm, jitter=precise.jitter,
                        gain_factors=precise.gain_factors if on else (1.0,),
                        depth_sd_mm=depth_sd_mm if with_depth else 0.0,
                        image_step_mm=image_step_mm if fine else 0.0, n_particles=m)))
    return out


def _depth_tag(sd_mm: float) -> str:
    """An arm label's suffix for the height in the belief: ``.depth`` at 1 mm, ``.depth0.5`` at 0.5."""
    return ".depth" if sd_mm == 1.0 else f".depth{sd_mm:g}"


def _fine_tag(step_mm: float) -> str:
    """An arm label's suffix for the refined image: ``.fine`` at 1 mm, ``.fine0.5`` at 0.5."""
    return ".fine" if step_mm == 1.0 else f".fine{step_mm:g}"


def _jitter_tag(jitter: str) -> str:
    """An arm label's suffix for the resampling: none for the adaptive kernel, ``.move`` for resample-move."""
    return "" if jitter == "adaptive" else f".{jitter}"


def profile_label(precise=PRECISE) -> str:
    return (f"{precise.controller}.{precise.stop_rule}.{'gains' if len(precise.gain_factors) > 1 else 'one-gain'}"
            + (_depth_tag(precise.depth_sd_mm) if precise.depth_sd_mm > 0 else "")
            + (_fine_tag(precise.image_step_mm) if precise.image_step_mm > 0 else "")
            + _jitter_tag(precise.jitter))


def diameter_mm(condition: str) -> float:
    from electrolocation.models.scene import load_scene
    return 2e3 * load_scene(condition).target.radius_m


def summarise(trials, arms) -> list[dict]:
    """Per arm and per group ('large', 'small', 'all', and each condition): the targets' statistics."""
    sizes = {c: diameter_mm(c) for c in {t["condition"] for t in trials}}
    groups = {"large": lambda t: sizes[t["condition"]] > 25, "small": lambda t: sizes[t["condition"]] <= 25,
              "all": lambda t: True}
    for c in sorted(sizes):
        groups[c] = (lambda cc: (lambda t: t["condition"] == cc))(c)
    rows = []
    for arm in arms:
        mine = [t for t in trials if t.get("arm") == arm.label]
        for g, keep in groups.items():
            ts = [t for t in mine if keep(t)]
            if not ts:
                continue
            errs = [t["error_mm"] for t in ts if t.get("error_mm") is not None]
            crbs = [t["crb_mm"] for t in ts if t.get("crb_mm") is not None]
            ratios = [t["error_mm"] / t["crb_mm"] for t in ts
                      if t.get("error_mm") is not None and t.get("crb_mm")]
            ratios_h = [t["error_mm"] / t["crb_height_mm"] for t in ts
                        if t.get("error_mm") is not None and t.get("crb_height_mm")]
            ds = sorted({sizes[t["condition"]] for t in ts})
            fails = sum(not t["success"] for t in ts)
            lost = sum(not t["stopped"] for t in ts)
            rows.append(dict(arm=arm.label, controller=arm.config.controller, stop_rule=arm.config.stop_rule,
                             stop_mm=arm.config.stop_spread_mm, gains=len(arm.config.gain_factors) > 1, group=g, n=len(ts),
                             failures=fails, out_of_steps=lost, failure_rate=fails / len(ts),
                             median_error_mm=float(np.median(errs)) if errs else math.nan,
                             median_steps=float(np.median([t["steps"] for t in ts])),
                             median_ratio=float(np.median(ratios)) if ratios else math.nan,
                             median_ratio_height=float(np.median(ratios_h)) if ratios_h else math.nan,
                             median_crb_mm=float(np.median(crbs)) if crbs else math.nan,
                             target_error_mm=TARGET_FRACTION * ds[0] if len(ds) == 1 else math.nan))
    return rows


def _ok(v, limit) -> str:
    return "-" if not math.isfinite(v) or not math.isfinite(limit) else ("yes" if v <= limit + 1e-12 else "no")


def _f(v, nd=2) -> str:
    return "-" if not math.isfinite(v) else f"{v:.{nd}f}"


def markdown(rows, arms, *, size_note: str, precise_label: str) -> str:
    """The study's table: one row per arm; the sphere sizes side by side; each target met or not."""
    by = {(r["arm"], r["group"]): r for r in rows}
    lines = [f"Measured: {size_note}.", "",
             "| configuration | controller | stop | gains | large: median error [mm] (<= 1.14) | small: median "
             "error [mm] (<= 0.38) | median steps (<= 8) | failures (<= 2 %) | out of steps | median error/CRB "
             "(<= 1.5) | median CRB large / small [mm] | all targets |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for arm in arms:
        a, lg, sm = by.get((arm.label, "all")), by.get((arm.label, "large")), by.get((arm.label, "small"))
        if a is None:
            continue
        checks = [_ok(a["median_steps"], TARGET_STEPS), _ok(a["failure_rate"], TARGET_FAILURES),
                  _ok(a["median_ratio"], TARGET_RATIO)]
        cells = []
        for g in (lg, sm):
            if g is None:
                cells.append("-")
            else:
                checks.append(_ok(g["median_error_mm"], g["target_error_mm"]))
                cells.append(f"{_f(g['median_error_mm'])} ({_ok(g['median_error_mm'], g['target_error_mm'])})")
        name = arm.label + (" **(= --profile precise)**" if arm.label == precise_label else "")
        stop = f"{arm.config.stop_rule} {arm.config.stop_spread_mm:g} mm" + {"adaptive": "", "move": ", resample-move"}.get(arm.config.jitter,
                                                                                          ", 1 mm jitter")
        stop += f", height sd {arm.config.depth_sd_mm:g} mm" if arm.config.depth_sd_mm > 0 else ""
        stop += f", image refined to {arm.config.image_step_mm:g} mm" if arm.config.image_step_mm > 0 else ""
        # the bound with the height unknown too (estimator.depth), beside the known height's
        height = (f"; {_f(a['median_ratio_height'])} with the height unknown"
                  if math.isfinite(a.get("median_ratio_height", math.nan)) else "")
        lines.append(f"| {name} | {arm.config.controller} | {stop} | {'1, ' + ', '.join(f'{f:g}' for f in arm.config.gain_factors[1:]) if len(arm.config.gain_factors) > 1 else '1'} "
                     f"| {cells[0]} | {cells[1]} | {a['median_steps']:.1f} ({_ok(a['median_steps'], TARGET_STEPS)}) "
                     f"| {a['failures']}/{a['n']} = {100 * a['failure_rate']:.1f} % ({_ok(a['failure_rate'], TARGET_FAILURES)}) "
                     f"| {a['out_of_steps']} | {_f(a['median_ratio'])} ({_ok(a['median_ratio'], TARGET_RATIO)}){height} "
                     f"| {_f(lg['median_crb_mm'] if lg else math.nan)} / {_f(sm['median_crb_mm'] if sm else math.nan)} "
                     f"| {'yes' if all(c == 'yes' for c in checks) else 'no'} |")
    return "\n".join(lines) + "\n"


def by_condition_markdown(rows, arms) -> str:
    conds = sorted({r["group"] for r in rows} - {"large", "small", "all"})
    by = {(r["arm"], r["group"]): r for r in rows}
    head = "| configuration | " + " | ".join(conds) + " |"
    lines = ["Median error [mm] / median steps / failures, per condition:", "", head,
             "|---|" + "---|" * len(conds)]
    for arm in arms:
        cells = []
        for c in conds:
            r = by.get((arm.label, c))
            cells.append("-" if r is None else f"{_f(r['median_error_mm'])} / {r['median_steps']:g} / {r['failures']}")
        lines.append(f"| {arm.label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_docs(path: Path, text: str) -> None:
    doc = path.read_text(encoding="utf-8")
    if BEGIN not in doc or END not in doc:
        raise SystemExit(f"bench_accuracy: {path} has no {BEGIN} ... {END} section to replace")
    head, rest = doc.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    path.write_text(head + BEGIN + "\n" + text + END + tail, encoding="utf-8")


def _csv_list(text, allowed=None, what="value"):
    vals = [v.strip() for v in text.split(",") if v.strip()]
    if not vals:
        raise SystemExit(f"bench_accuracy: empty {what} list")
    if allowed is not None:
        bad = [v for v in vals if v not in allowed]
        if bad:
            raise SystemExit(f"bench_accuracy: unknown {what} {bad}; choose from {', '.join(allowed)}")
    return vals


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="study folder (one sub-folder per seed)")
    ap.add_argument("--trials", type=int, default=50, help="starts per condition (default 50)")
    ap.add_argument("--seeds", default="0,1,2", help="seeds, comma-separated (default 0,1,2)")
    ap.add_argument("--conditions", default=",".join(TABLE1_CONDITIONS), help="default: Table I's eight")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS), help="grid controllers (default: all)")
    ap.add_argument("--stop-rules", default=",".join(STOP_RULES), help="default: trace,unimodal")
    ap.add_argument("--gain-switching", default="off,on", help="off, on or both (default off,on)")
    ap.add_argument("--depth", default="off", help="the target's height in the belief: off, on, or off,on "
                    "for both (default off; estimator.depth)")
    ap.add_argument("--depth-sd", type=float, default=1.0, help="its prior sd [mm] (default 1, the twin's "
                    "placement_depth_sd)")
    ap.add_argument("--refine", default="off", help="the image refined with the field model: off, on, or "
                    "off,on for both (default off; twin.images.refined)")
    ap.add_argument("--image-step", type=float, default=1.0, help="the refined image's step [mm] (default 1)")
    ap.add_argument("--no-paper", action="store_true", help="leave out the paper's arms")
    ap.add_argument("--only-paper", action="store_true", help="the paper's arms alone, no grid")
    ap.add_argument("--stop-mm", type=float, default=None,
                    help=f"the grid's stop threshold (default: the precise profile's, {PRECISE.stop_spread_mm:g} mm)")
    ap.add_argument("--backend", default="model", choices=("model", "twin"),
                    help="model (default: the field model, the twin's reference, ~10x faster) or twin (MuJoCo)")
    ap.add_argument("--particles", type=int, default=2500)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--resume", action="store_true", help="carry on the study in --out")
    ap.add_argument("--ideal", action="store_true", help="every imperfection of the scenes off (the realism twin)")
    ap.add_argument("--report-only", action="store_true", help="summarise what --out holds; run nothing")
    ap.add_argument("--docs", help="replace the study section of this markdown file (docs/estimator.md)")
    ap.add_argument("--plot", help="also write the error-against-steps plot here (e.g. docs/accuracy.png)")
    ap.add_argument("--fisher", help="also write the Fisher-information maps here (e.g. docs/fisher.png)")
    a = ap.parse_args(argv)
    if a.trials < 1 or a.workers < 1 or a.particles < 10:
        raise SystemExit("bench_accuracy: --trials and --workers must be >= 1, --particles >= 10")
    if a.stop_mm is not None and not (math.isfinite(a.stop_mm) and a.stop_mm > 0):
        raise SystemExit(f"bench_accuracy: --stop-mm must be > 0, got {a.stop_mm}")
    try:
        seeds = [int(s) for s in _csv_list(a.seeds, what="seed")]
    except ValueError:
        raise SystemExit(f"bench_accuracy: --seeds must be integers, got {a.seeds!r}") from None
    conditions = _csv_list(a.conditions, what="condition")
    controllers = _csv_list(a.controllers, CONTROLLERS, "controller")
    rules = _csv_list(a.stop_rules, STOP_RULES, "stop rule")
    switching = [v == "on" for v in _csv_list(a.gain_switching, ("off", "on"), "gain-switching value")]
    depth = [v == "on" for v in _csv_list(a.depth, ("off", "on"), "depth value")]
    if not (math.isfinite(a.depth_sd) and a.depth_sd > 0):
        raise SystemExit(f"bench_accuracy: --depth-sd must be > 0, got {a.depth_sd}")
    refine = [v == "on" for v in _csv_list(a.refine, ("off", "on"), "refine value")]
    from electrolocation.twin.images import image_step_problem
    problem = image_step_problem(a.image_step * 1e-3, math.inf)
    if problem:
        raise SystemExit(f"bench_accuracy: --image-step: {problem}")
    arms = arms_for([] if a.only_paper else controllers, rules, switching, paper=not a.no_paper, stop_mm=a.stop_mm,
                    depth=depth, depth_sd_mm=a.depth_sd, refine=refine, image_step_mm=a.image_step,
                    n_particles=a.particles)
    if not arms:
        raise SystemExit("bench_accuracy: no configurations to run (--no-paper with --only-paper)")
    if a.docs:                                   # checked before the study runs, not after it
        doc = Path(a.docs)
        if not doc.is_file():
            raise SystemExit(f"bench_accuracy: --docs {doc}: no such file")
        text = doc.read_text(encoding="utf-8")
        if BEGIN not in text or END not in text:
            raise SystemExit(f"bench_accuracy: --docs {doc} has no {BEGIN} ... {END} section to replace")
    extra = {"ideal": True} if a.ideal else {}
    out = Path(a.out)
    started = time.perf_counter()
    trials = []
    for seed in seeds:
        folder = out / f"seed-{seed}"
        if not a.report_only:
            t = time.perf_counter()
            res = run_table(conditions, folder, table="table1", trials=a.trials, workers=a.workers,
                            resume=a.resume and (folder / "trials.jsonl").exists(), backend=a.backend, seed=seed,
                            arms=arms, progress=sys.stderr.isatty(), **extra)
            print(f"seed {seed}: {len(res['trials'])} trials in {time.perf_counter() - t:.0f} s"
                  + (f", {len(res['failures'])} could not be run" if res["failures"] else ""))
        wanted = {a_.label for a_ in arms}
        trials += [t for t in read_trials(folder / "trials.jsonl") if t.get("arm") in wanted
                   and t["condition"] in conditions and t["start_index"] < a.trials]
    if not trials:
        raise SystemExit(f"bench_accuracy: no trials in {out}")
    rows = summarise(trials, arms)
    n_cond = len({t["condition"] for t in trials})
    size_note = (f"{len(trials)} trials: {n_cond} condition(s) x {a.trials} starts x seed(s) "
                 f"{','.join(map(str, seeds))} x {len(arms)} configurations, backend {a.backend}"
                 f"{', ideal' if a.ideal else ''}, M = {a.particles}")
    md = markdown(rows, arms, size_note=size_note, precise_label=profile_label())
    md += "\n" + by_condition_markdown(rows, arms)
    (out / "accuracy.md").write_text(md, encoding="utf-8")
    (out / "accuracy.json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
    print(md)
    print(f"wrote {out / 'accuracy.md'} and {out / 'accuracy.json'}")
    if a.docs:
        write_docs(Path(a.docs), md)
        print(f"wrote the study section of {a.docs}")
    from electrolocation.lab.figures_crb import plot_error_against_steps, plot_information_maps
    plot = Path(a.plot) if a.plot else out / "accuracy.png"
    targets = {}
    for g in ("large", "small"):
        vals = [r["target_error_mm"] for r in rows if r["group"] == g and math.isfinite(r["target_error_mm"])]
        if vals:
            targets[g] = vals[0]
    plot_error_against_steps([r for r in rows if r["group"] in ("large", "small")], plot, targets_mm=targets)
    print(f"wrote {plot}")
    if a.fisher:
        plot_information_maps(conditions, a.fisher)
        print(f"wrote {a.fisher}")
    print(f"total {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
