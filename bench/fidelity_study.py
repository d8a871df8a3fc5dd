"""The fidelity study: regenerate docs/fidelity.md, its tables and its figures with one command.

    python bench/fidelity_study.py --out /work/study/fidelity --workers 2 [--resume]

Four parts, each resumable (its trials are appended to OUT/<part>/trials.jsonl as they finish, and a
``--resume`` skips the ones there):

1. ``reliable``: the large Delrin sphere's recorded image (model backend, default imperfections) with
   and without the tank's surface/floor images; where |mean| > 3 sigma against the paper's 45 mm.
2. ``table1-ideal`` and ``table1-default``: Table I (8 conditions, ``--trials`` starts, random walk,
   min-variance and expected-variance) with every imperfection off (``--ideal``) and at the scene
   defaults, on ``--table1-backend`` (default the MuJoCo twin), by ``lab.experiments.run_table``.
3. ``sensitivity/<name>``: large Delrin sphere, fresh water, random walk and min-variance, each
   imperfection at 0 and at the top of its plausible range (all others at their defaults), the
   defaults, all off and all at the top, on ``--sensitivity-backend`` (default the field model), by
   ``lab.sweep.run_sweep`` over generated sweep files (``lab.fidelity.sweep_text``).
4. ``prior``: the particle prior at the workspace (+/-60 mm) and at +/-100 mm (the paper's "central
   200 mm region", V-B), same starts, random walk and min-variance (``--prior-trials``; 0 skips it).

Then docs/fidelity.md (``--docs``) and the figures (``--sensitivity-png``, ``--reliable-png``) are
written from the trial files. Wall times of each part are kept in OUT/timing.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from electrolocation.estimator.backend import UsageError
from electrolocation.lab.experiments import (TABLE1_CONDITIONS, TableError, TrialLog, _bar, read_trials,
                                             run_table, starts_for, stable_id)
from electrolocation.lab.executors import ExecutorSpec, run_keyed
from electrolocation.lab.fidelity import (PAPER, PATTERN, SENSITIVITY, PriorJob, binomial_sd, default_level, rate_sd,
                                          kind_counts, reliable_mask, reliable_stats, run_prior_trial,
                                          sensitivity_levels, sweep_text, wilson_interval)
from electrolocation.lab.stats import _f, describe, table_rows
from electrolocation.lab.sweep import run_sweep
from electrolocation.lab.sweep_spec import parse_sweep
from electrolocation.models.scene import load_scene

LDF = "large-delrin-fresh"
CTRL3 = ("random-walk", "min-variance", "expected-variance")
CTRL2 = ("random-walk", "min-variance")
SHORT = {"random-walk": "rnd wlk", "min-variance": "min var", "expected-variance": "exp var"}

# what each imperfection is, in a line (the physical source and range: models/scene.py's comments)
WHAT = {
    "sensor_misalignment_um": "sensing tips off the emitters' bisector (x offset); a reading with no object",
    "baseline_offset_sd_uv": "common-mode error left by re-nulling, per run (CMRR x common-mode potential)",
    "baseline_drift_uv_per_sqrt_min": "random walk of that error (electrode polarisation, temperature)",
    "temperature_drift_c_per_sqrt_min": "water temperature random walk; conductivity follows at 2 %/degC",
    "placement_sd_mm": "target put back by hand before each trial, sd per axis",
    "placement_depth_sd_mm": "its height on the stand, sd",
    "backlash_mm": "lead-screw nut backlash, unseen by the motor encoder",
    "lead_error_um_per_300mm": "cumulative lead error of the screw",
    "screw_wobble_um": "once-per-turn periodic error of the 8 mm-lead screw",
    "motor_interference_uv_per_a": "reading noise per ampere of slide current while settling",
}


def sweep_plan() -> dict:
    """name -> grid of the sensitivity sweeps."""
    plan = {"defaults": {}, "all-off": {f"imperfections.{k}": [0.0] for k in SENSITIVITY},
            "all-max": {f"imperfections.{k}": [v] for k, v in SENSITIVITY.items()}}
    for k in SENSITIVITY:
        _, _, top = sensitivity_levels(k)
        plan[k] = {f"imperfections.{k}": [0.0, top]}
    return plan


# --------------------------------------------------------------------------- parts

class Timer:
    """Wall time per part, kept in OUT/timing.json; a part that ran nothing new keeps its old time."""

    def __init__(self, out: Path, resume: bool):
        self.path = out / "timing.json"
        self.data = json.loads(self.path.read_text()) if resume and self.path.exists() else {}

    def mark(self, key: str, keep_first: bool) -> None:
        """Wall-clock time (UTC) of the study's first start (kept over resumes) or last finish."""
        if not (keep_first and key in self.data.get("clock", {})):
            self.data.setdefault("clock", {})[key] = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())
            self.path.write_text(json.dumps(self.data, indent=1))

    def record(self, part: str, seconds: float, new_trials: int, total_trials: int) -> None:
        """A resumed part adds this run's time to the time its earlier runs took."""
        if new_trials or part not in self.data:
            old = self.data.get(part, {}).get("wall_s", 0.0) if new_trials else 0.0
            self.data[part] = {"wall_s": round(old + seconds, 1), "trials": total_trials}
            self.path.write_text(json.dumps(self.data, indent=1))


def part_reliable(out: Path, args) -> dict:
    """{(boundary images on?, 'recorded' | 'expected'): image}: the image recorded on the field model
    (noisy mean, 10-reading variance) and the expected one (the field model's noise-free mean and the
    electronics' variance, ``twin.images.model_image``)."""
    from electrolocation.lab.backends import survey
    from electrolocation.twin.images import load_image, model_image
    d = out / "reliable"
    d.mkdir(parents=True, exist_ok=True)
    res = {}
    for on in (True, False):
        p = d / f"boundary-{'on' if on else 'off'}.npz"
        scene = replace(load_scene(LDF), boundary_images=on)
        if args.resume and p.exists():
            img = load_image(p)
        else:
            img = survey("model", scene, np.random.default_rng(np.random.SeedSequence([args.seed, 0x7E1, int(on)])),
                         n_readings=10)
            img.save(p)
        res[on, "recorded"] = img
        res[on, "expected"] = model_image(scene)
    return res


def part_table1(out: Path, args, ideal: bool) -> list[dict]:
    name = f"table1-{'ideal' if ideal else 'default'}"
    r = run_table(args.conditions, out / name, trials=args.trials, workers=args.workers, resume=args.resume,
                  backend=args.table1_backend, seed=args.seed, controllers=CTRL3, ideal=ideal,
                  progress=not args.quiet)
    if r["failures"]:
        print(f"fidelity_study: {name}: {len(r['failures'])} trial(s) could not be run; see "
              f"{out / name / 'failed.jsonl'}", file=sys.stderr)
    return r["trials"]


def part_sensitivity(out: Path, args) -> dict:
    res = {}
    for name, grid in sweep_plan().items():
        text = sweep_text(name, grid, trials=args.sensitivity_trials, controllers=CTRL2,
                          backend=args.sensitivity_backend, seed=args.seed, image=args.sensitivity_image)
        sweep = parse_sweep(text, source=f"<fidelity {name}>")
        r = run_sweep(sweep, out / "sensitivity" / name, executor_spec=ExecutorSpec(workers=args.workers),
                      resume=args.resume, progress=not args.quiet)
        res[name] = r["trials"]
    return res


def part_prior(out: Path, args) -> list[dict]:
    from electrolocation.lab.backends import survey
    from electrolocation.twin.images import load_image
    d = out / "prior"
    scene = load_scene(LDF)
    widths = (60.0, 100.0)
    log = TrialLog(d, resume=args.resume, manifest=dict(scene=scene.to_toml(), seed=args.seed, widths=widths,
                                                        backend=args.sensitivity_backend))
    p = d / "image.npz"
    if args.resume and p.exists():
        img = load_image(p)
    else:
        img = survey(args.sensitivity_backend, scene,
                     np.random.default_rng(np.random.SeedSequence([args.seed, stable_id(LDF), 0x1A6E])), n_readings=10)
        img.save(p)
    starts = starts_for(stable_id(LDF), scene, args.prior_trials, args.seed)
    jobs = {}
    for h in widths:
        for si, st in enumerate(starts):
            for c in CTRL2:
                key = f"prior={h:g}/{si:03d}/{c}"
                if key not in log.done:
                    jobs[key] = PriorJob(key, scene, img, c, si, (float(st[0] * 1e3), float(st[1] * 1e3)), h,
                                         (args.seed, stable_id(LDF), si, stable_id(c)), args.sensitivity_backend)
    bar = _bar(len(jobs), "trials", not args.quiet)
    with log:
        run_keyed(run_prior_trial, jobs, executor_spec=ExecutorSpec(workers=args.workers),
                  on_result=log.write, on_failure=log.fail, on_progress=bar.update)
    bar.close()
    log.release()
    wanted = {f"prior={h:g}/{si:03d}/{c}" for h in widths for si in range(args.prior_trials) for c in CTRL2}
    return [t for t in log.records() if t["key"] in wanted]


# --------------------------------------------------------------------------- figures

def plot_reliable(images: dict, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.8), dpi=110, layout="constrained")
    art = None
    for ax, on in zip(axes, (True, False)):
        exp, rec = images[on, "expected"], images[on, "recorded"]
        with np.errstate(divide="ignore", invalid="ignore"):   # a saturated cell has no variance
            snr = np.where(exp.var_v > 0, np.abs(exp.ave_v) / np.sqrt(exp.var_v), np.inf)
        x, y = exp.x_m * 1e3, exp.y_m * 1e3
        art = ax.pcolormesh(x, y, np.clip(snr, 0, 20).T, cmap="viridis", shading="nearest", vmin=0, vmax=20)
        ax.contour(x, y, np.clip(snr, 0, 20).T, levels=[3.0], colors="white", linewidths=1.5)
        X, Y = np.meshgrid(rec.x_m * 1e3, rec.y_m * 1e3, indexing="ij")
        m = reliable_mask(rec)
        ax.plot(X[m], Y[m], ".", color="orange", ms=2.5, label="recorded image: |ave| > 3 sd")
        t = np.linspace(0, 2 * np.pi, 200)
        ax.plot(45 * np.cos(t), 45 * np.sin(t), "r--", lw=1.5, label="r = 45 mm (paper VI-B)")
        ax.plot([-55, 55, 55, -55, -55], [-55, -55, 55, 55, -55], "w:", lw=1, label="start box +/-55 mm")
        s = reliable_stats(exp)
        ax.set_title(f"boundary images {'on (tank surface, floor)' if on else 'off (free space)'}: expected "
                     f"reliable\nin {s.share_box:.0%} of the box, {s.share_inside:.0%} of r<45, "
                     f"{s.share_beyond:.0%} of it beyond 45 mm", fontsize=8)
        ax.set_xlabel("target x in sensor frame [mm]")
        ax.set_ylabel("target y [mm]")
        ax.set_aspect("equal")
    axes[0].legend(loc="lower left", fontsize=7)
    fig.colorbar(art, ax=axes, shrink=0.85, label="expected |mean| / sigma (white line: 3)")
    fig.suptitle("Large Delrin sphere, fresh water: where the image reads reliably", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _cell(recs, ctrl, key=None, value=None):
    out = [r for r in recs if r["controller"] == ctrl]
    if key is not None:
        out = [r for r in out if math.isclose(float(r["params"][key]), value, rel_tol=1e-9, abs_tol=1e-12)]
    return out


def sensitivity_points(sens: dict) -> dict:
    """panel -> [(level label, value, ctrl -> kind_counts)] for the figure and the table."""
    panels = {}
    dflt = sens["defaults"]
    for k in SENSITIVITY:
        zero, d, top = sensitivity_levels(k)
        rk = sens[k]
        pts = []
        for lab, v, recs in (("0", zero, rk), ("default", d, dflt), ("max", top, rk)):
            pts.append((lab, v, {c: kind_counts(_cell(recs, c, None if lab == "default" else f"imperfections.{k}",
                                                      None if lab == "default" else v)) for c in CTRL2}))
        panels[k] = pts
    panels["all imperfections"] = [(lab, math.nan, {c: kind_counts(_cell(sens[n], c)) for c in CTRL2})
                                   for lab, n in (("off", "all-off"), ("default", "defaults"), ("all max", "all-max"))]
    return panels


def plot_sensitivity(panels: dict, path: Path, n_trials: int, backend: str) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(panels)
    ncols = 4
    nrows = math.ceil((len(names) + 1) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.3 * ncols, 2.9 * nrows), dpi=110, layout="constrained",
                             squeeze=False, sharey=True)
    colors = {"random-walk": ("#c0392b", "#f1948a"), "min-variance": ("#1f618d", "#85c1e9")}
    w = 0.38
    for ax, name in zip(axes.flat, names):
        pts = panels[name]
        for j, c in enumerate(CTRL2):
            xs = np.arange(len(pts)) + (j - 0.5) * w
            oos = np.array([p[2][c]["out of steps"] / max(p[2][c]["n"], 1) for p in pts]) * 100
            wrong = np.array([(p[2][c]["wrong stop"] + p[2][c]["aborted"]) / max(p[2][c]["n"], 1) for p in pts]) * 100
            err = np.array([binomial_sd(p[2][c]["failures"], p[2][c]["n"]) for p in pts]) * 100
            ax.bar(xs, oos, w, color=colors[c][0], label=f"{SHORT[c]}: out of steps")
            ax.bar(xs, wrong, w, bottom=oos, color=colors[c][1], label=f"{SHORT[c]}: wrong stop")
            ax.errorbar(xs, oos + wrong, yerr=err, fmt="none", ecolor="k", capsize=2, lw=0.8)
        ax.axhline(PATTERN["rw_min_failure_rate"] * 100, color=colors["random-walk"][0], ls="--", lw=0.8)
        ax.axhline(PATTERN["mv_max_failure_rate"] * 100, color=colors["min-variance"][0], ls="--", lw=0.8)
        ax.set_xticks(np.arange(len(pts)))
        ax.set_xticklabels([p[0] if math.isnan(p[1]) else f"{p[1]:g}" + ("\n(default)" if p[0] == "default" else "")
                            for p in pts], fontsize=8)
        ax.set_title(name, fontsize=9)
    for ax in axes[:, 0]:
        ax.set_ylabel("failures [% of trials]")
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    leg_ax = list(axes.flat)[len(names)]
    leg_ax.legend(handles, labels, loc="center", fontsize=8,
                  title=f"{n_trials} starts per bar; whiskers 1 sd (binomial)\n"
                        f"dashed: paper pattern (rnd wlk >= 20 %, min var <= 5 %)", title_fontsize=7)
    fig.suptitle(f"Large Delrin sphere, fresh water ({backend} backend): failures against each imperfection's "
                 f"magnitude (scene-file units), the others at their defaults", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- docs

def _kinds_cell(k: dict) -> str:
    return f"{k['success']} ({k['failures']}: {k['out of steps']} / {k['wrong stop'] + k['aborted']})"


def table1_markdown(ideal_recs, default_recs, n_trials: int) -> str:
    conds = list(dict.fromkeys(r["condition"] for r in default_recs + ideal_recs))
    lines = ["| Target | Water | Controller | Imperfections | Success (failures: out of steps / wrong stop) "
             "| Mean error [mm] | Median error [mm] | Median error [% of D] | Mean steps | Median steps |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for cond in conds + ["overall"]:
        for ctrl in CTRL3:
            for label, recs in (("off", ideal_recs), ("default", default_recs)):
                rs = recs if cond == "overall" else [r for r in recs if r["condition"] == cond]
                # paper statistics: means over the starts where both of the paper's controllers
                # succeeded (VI-B); expected-variance's own means are over its own successes
                paired_with = CTRL2 if ctrl in CTRL2 else (ctrl,)
                if cond == "overall":
                    rows = [x for x in table_rows([r for r in rs if r["controller"] in paired_with],
                                                  controllers=paired_with) if x.condition == "overall"]
                    if not rows:   # one condition only: no overall row from table_rows
                        rows = table_rows([r for r in rs if r["controller"] in paired_with], controllers=paired_with)
                else:
                    rows = table_rows([r for r in rs if r["controller"] in paired_with], controllers=paired_with)
                row = next((x for x in rows if x.controller == ctrl), None)
                k = kind_counts([r for r in rs if r["controller"] == ctrl])
                if row is None or k["n"] == 0:
                    continue
                d_mm = 38.1 if cond.startswith("large") else 12.7 if cond.startswith("small") else math.nan
                pct = row.median_error_mm / d_mm * 100 if cond != "overall" else math.nan
                tgt, water = ("Overall", "") if cond == "overall" else describe(cond)
                lines.append(f"| {tgt} | {water} | {SHORT[ctrl]} | {label} | {_kinds_cell(k)} | "
                             f"{_f(row.mean_error_mm)} | {_f(row.median_error_mm)} | {_f(pct, 0)} | "
                             f"{_f(row.mean_steps)} | {_f(row.median_steps)} |")
    return "\n".join(lines) + "\n"


def ldf_summary(recs, ctrl):
    rs = [r for r in recs if r["condition"] == LDF and r["controller"] == ctrl]
    k = kind_counts(rs)
    rows = table_rows([r for r in recs if r["condition"] == LDF and r["controller"] in CTRL2], controllers=CTRL2)
    row = next(x for x in rows if x.controller == ctrl)
    return k, row


def pattern_check(k_rw, k_mv, med_rw, med_mv) -> dict:
    rw_rate = k_rw["failures"] / max(k_rw["n"], 1)
    mv_rate = k_mv["failures"] / max(k_mv["n"], 1)
    return {"rw >= 20 %": rw_rate >= PATTERN["rw_min_failure_rate"],
            "rw mostly out of steps": k_rw["failures"] > 0 and k_rw["out of steps"] > k_rw["failures"] / 2,
            "mv <= 5 %": mv_rate <= PATTERN["mv_max_failure_rate"],
            "median steps 6-12": all(PATTERN["median_steps"][0] <= m <= PATTERN["median_steps"][1]
                                     for m in (med_rw, med_mv))}


def _steps_median(recs, ctrl):
    s = [r["steps"] for r in recs if r["controller"] == ctrl]
    return float(np.median(s)) if s else math.nan


def write_docs(args, out: Path, rel: dict, t_ideal, t_default, sens, prior, timing: dict) -> str:
    doc = Path(args.docs)
    base = doc.parent
    rel_png = Path(args.reliable_png)
    sens_png = Path(args.sensitivity_png)

    def link(p: Path) -> str:
        return os.path.relpath(p.resolve(), base.resolve())

    scene_link = link(Path(__file__).resolve().parent.parent / "models" / "scene.py")
    L = []
    L += ["# Fidelity: does the twin fail the way the paper's rig failed?", "",
          "Generated by `python bench/fidelity_study.py` (this page, its tables and figures; the trials "
          f"are kept under `--out`). This run: `--trials {args.trials}` starts per Table I condition and "
          f"controller on the **{args.table1_backend}** backend, `--sensitivity-trials {args.sensitivity_trials}` "
          f"starts per sensitivity bar and `--prior-trials {args.prior_trials}` on the "
          f"**{args.sensitivity_backend}** backend (the field model behind the twin's sensor, without MuJoCo's "
          f"carriage dynamics; the imperfections are simulated identically in both, `twin/realism.py`), "
          f"seed {args.seed}.", "",
          f"Field model of the Table I scenes: `[field] model = \"{load_scene(LDF).field_model}\"` "
          "([docs/physics.md](physics.md)).", ""]
    parts = {k: v for k, v in timing.items() if k != "clock"}
    if parts:
        tot = sum(v["wall_s"] for v in parts.values())
        clock = timing.get("clock", {})
        span = ""
        if "first start" in clock and "last finish" in clock:
            t0, t1 = (time.mktime(time.strptime(clock[k], "%Y-%m-%d %H:%M:%S")) for k in ("first start", "last finish"))
            span = (f" From the first start ({clock['first start']} UTC) to the last finish "
                    f"({clock['last finish']} UTC): {(t1 - t0) / 60:.0f} min, resumes and pauses included.")
        L += ["Wall time on the shared 2-core machine, loaded by other work (`--workers " + str(args.workers) +
              "`): " + ", ".join(f"{k} {v['wall_s'] / 60:.1f} min ({v['trials']} trials)" for k, v in parts.items())
              + f"; {tot / 60:.0f} min in all (a part counts only the run that finished it, not an interrupted one before it)."
              + span, ""]
    L += ["The paper's pattern (section VI-B, Table I; large Delrin sphere in fresh water): the random walk "
          "fails 15 of 50 starts, \"in almost all of the failure trials the robot took more than 35 steps\"; "
          "min-variance fails 1 of 50; about 10 steps; a mean error of 2-3 mm (VII) and a median error of "
          "about 3 % of the diameter. The study asks whether the twin, with every imperfection inside its "
          "plausible range, shows: random walk >= 20 % failures, mostly out of steps; min-variance <= 5 %; "
          "median steps 6-12.", ""]

    # imperfections
    L += ["## The imperfections", "",
          f"Scene keys of the `[imperfections]` table (scene-file units), simulated by `twin/realism.py` in both "
          f"backends; `--ideal` (or `enabled = false`) turns them all off. Each key's physical source and range "
          f"are in the comments of `Imperfections` in [models/scene.py]({scene_link}).", "",
          "| key | what | default | plausible range (study levels: 0, default, top) |", "|---|---|---|---|"]
    for k in SENSITIVITY:
        z, d, top = sensitivity_levels(k)
        L.append(f"| `{k}` | {WHAT[k]} | {d:g} | 0 - {top:g} |")
    L.append(f"| `conductivity_temp_coeff_per_c` | conductivity change per degC | "
             f"{default_level('conductivity_temp_coeff_per_c'):g} | 0.018 - 0.022 (not swept: it only scales the "
             f"temperature drift's effect by +/-10 %) |")
    L += ["", "Two model corrections are on in the Table I scenes and part of every run below: the tank's "
          "insulating surface and floor as first-order images (`[tank] boundary_images = true`), and the tips' "
          "interface impedance of 40 ohm.", ""]

    # Table I
    L += ["## Table I with imperfections off and on", "",
          f"{args.trials} starts per condition (the same starts for every controller and both settings), "
          f"{args.table1_backend} backend, images recorded on it (10 readings a point), success as the paper: "
          "stop (sqrt(trace P) <= 10 mm) within 35 steps and end within 15 mm. Failures split into *out of "
          "steps* (no stop within 35 steps; the paper's \"robot getting lost\") and *wrong stop* (stopped "
          "more than 15 mm off). Mean error and mean steps over the starts where both of the paper's "
          "controllers succeeded (VI-B; expected-variance: over its own successes); medians over all trials.",
          ""]
    L.append(table1_markdown(t_ideal, t_default, args.trials))
    if any(r["condition"] == LDF for r in t_default):
        L += ["### Against the paper (large Delrin sphere, fresh water)", "",
              "| | failures rnd wlk | of which out of steps | failures min var | median steps rnd wlk / min var "
              "| mean error rnd wlk / min var | median error rnd wlk / min var |", "|---|---|---|---|---|---|---|",
              f"| paper (VI-B, VII) | {PAPER['rw_failures']}/50 (30 %) | almost all | {PAPER['mv_failures']}/50 (2 %) "
              f"| about 10 | 2-3 mm | about 3 % of D (~1.1 mm) |"]
        for label, recs in (("twin, imperfections off", t_ideal), ("twin, defaults", t_default)):
            krw, rrw = ldf_summary(recs, "random-walk")
            kmv, rmv = ldf_summary(recs, "min-variance")
            L.append(f"| {label} | {krw['failures']}/{krw['n']} ({krw['failures'] / krw['n']:.0%}) | "
                     f"{krw['out of steps']} | {kmv['failures']}/{kmv['n']} ({kmv['failures'] / kmv['n']:.0%}) | "
                     f"{_f(rrw.median_steps)} / {_f(rmv.median_steps)} | {_f(rrw.mean_error_mm)} / "
                     f"{_f(rmv.mean_error_mm)} mm | {_f(rrw.median_error_mm)} / {_f(rmv.median_error_mm)} mm "
                     f"({rrw.median_error_mm / 38.1:.0%} / {rmv.median_error_mm / 38.1:.0%} of D) |")
        n = args.trials
        lo, hi = wilson_interval(PAPER["rw_failures"], 50)
        L += ["", f"Binomial uncertainty: at {n} starts a failure count k has an sd of sqrt(k (1 - k/n)); "
              f"the paper's 15/50 itself has a 95 % interval of {lo:.0%}-{hi:.0%}, its 1/50 one of "
              f"{wilson_interval(1, 50)[0]:.0%}-{wilson_interval(1, 50)[1]:.0%}.", ""]

    # sensitivity
    panels = sensitivity_points(sens)
    L += ["## Sensitivity: each imperfection over its plausible range", "",
          f"![failures against each imperfection's magnitude]({link(sens_png)})", "",
          f"Large Delrin sphere in fresh water, {args.sensitivity_backend} backend, {args.sensitivity_trials} starts "
          "per bar (the same starts in every bar; each bar its own image recording and noise draws). One "
          "imperfection at 0 and at the top of its plausible range with the others at their defaults; the "
          "default bar is shared by every panel; the last panel has them all off, all at default and all at "
          f"the top together. With {args.sensitivity_trials} starts a rate's sd is "
          f"{rate_sd(0.1, args.sensitivity_trials):.0%} at 10 % and {rate_sd(0.2, args.sensitivity_trials):.0%} "
          "at 20 %: differences of one or two failures between bars are noise.", "",
          "| imperfection | level | rnd wlk: failures (out of steps / wrong stop) | min var: failures "
          "(out of steps / wrong stop) | median steps rnd wlk / min var |", "|---|---|---|---|---|"]
    for name, pts in panels.items():
        for lab, v, kc in pts:
            lv = lab if math.isnan(v) else (f"{v:g} (default)" if lab == "default" else f"{v:g}")
            cells = [f"{kc[c]['failures']}/{kc[c]['n']} ({kc[c]['out of steps']} / "
                     f"{kc[c]['wrong stop'] + kc[c]['aborted']})" for c in CTRL2]
            L.append(f"| {name} | {lv} | {cells[0]} | {cells[1]} | {_steps_cell(sens, name, lab, v)} |")
    L.append("")

    # reliable region
    L += ["## The reliable region against the paper's 45 mm", "",
          f"![reliable region with and without boundary images]({link(rel_png)})", "",
          "The large Delrin sphere in fresh water (default imperfections, 4 mm grid), cells inside the "
          "+/-55 mm start box. *Expected*: the field model's noise-free mean against the electronics' noise "
          "sd (`twin.images.model_image`; colour and white line). *Recorded*: an image recorded on the field "
          "model as the paper's (10 readings a point), its mean against its own 10-reading sd (orange dots); "
          "where the expected ratio is 1-3 the recorded one crosses 3 by chance in scattered cells, so its "
          "share beyond 45 mm is a noisy upper bound. Paper VI-B: the system reads reliably \"if the target "
          "was within roughly 45 mm of the center of the robot\", and the 45 mm disc covers "
          f"{reliable_stats(rel[True, 'expected']).disc_share_of_box:.0%} of the start box (the paper's "
          "\"about 53 % of the time\").", "",
          "| boundary images | image | reliable share of the start box | share of r < 45 mm reliable | "
          "share of the reliable area beyond 45 mm | farthest reliable cell |", "|---|---|---|---|---|---|"]
    for on in (True, False):
        for kind in ("expected", "recorded"):
            s = reliable_stats(rel[on, kind])
            L.append(f"| {'on (the Table I scenes)' if on else 'off (free space)'} | {kind} | {s.share_box:.0%} | "
                     f"{s.share_inside:.0%} | {s.share_beyond:.0%} | {s.max_radius_mm:.0f} mm |")
    L.append("")

    # prior
    if prior:
        L += ["## The particle prior's width", "",
              "The paper does not state its prior. The scene's is the workspace (+/-60 mm); +/-100 mm is the "
              f"\"central region of 200 mm by 200 mm\" of V-B. Same {args.prior_trials} starts (those of Table I), "
              f"{args.sensitivity_backend} backend, default imperfections.", "",
              "| prior | rnd wlk: failures (out of steps / wrong stop) | min var: failures (out of steps / wrong stop) "
              "| median steps rnd wlk / min var |", "|---|---|---|---|"]
        for h in (60.0, 100.0):
            rs = [r for r in prior if float(r["half_width_mm"]) == h]
            kc = {c: kind_counts([r for r in rs if r["controller"] == c]) for c in CTRL2}
            L.append(f"| +/-{h:g} mm | {_kinds_short(kc['random-walk'])} | {_kinds_short(kc['min-variance'])} | "
                     f"{_f(_steps_median(rs, 'random-walk'), 0)} / {_f(_steps_median(rs, 'min-variance'), 0)} |")
        L.append("")

    # where failures start
    groups = {}
    if any(r["condition"] == LDF for r in t_default):
        groups[f"Table I, defaults ({args.table1_backend})"] = [r for r in t_default if r["condition"] == LDF]
    if sens.get("all-max"):
        groups[f"all imperfections at the top ({args.sensitivity_backend})"] = sens["all-max"]
    if prior:
        groups[f"prior +/-100 mm ({args.sensitivity_backend})"] = [r for r in prior
                                                                    if float(r["half_width_mm"]) == 100.0]
    if groups:
        L += ["## Where the failures start", "",
              "Large Delrin sphere in fresh water. The paper explains its random walk's failures by the starts "
              "beyond the 45 mm reliable range (VI-B).", ""]
        L += start_radius_lines(groups)

    # conclusion
    L += ["## Conclusion", ""]
    L += conclusion(t_ideal, t_default, panels, prior, args)
    text = "\n".join(L) + "\n"
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text(text, encoding="utf-8")
    return text


def start_radius_lines(groups: dict) -> list[str]:
    """Failures by where the trial started: within the paper's 45 mm of the target, or beyond."""
    L = ["| trials | controller | starts within 45 mm: failures (out of steps / wrong stop) | "
         "starts beyond 45 mm: failures (out of steps / wrong stop) |", "|---|---|---|---|"]
    for label, recs in groups.items():
        for c in CTRL2:
            rs = [r for r in recs if r["controller"] == c]
            near = [r for r in rs if math.hypot(*r["start_mm"]) < 45]
            far = [r for r in rs if math.hypot(*r["start_mm"]) >= 45]
            L.append(f"| {label} | {SHORT[c]} | {_kinds_short(kind_counts(near))} | {_kinds_short(kind_counts(far))} |")
    return L + [""]


def _kinds_short(k):
    return f"{k['failures']}/{k['n']} ({k['out of steps']} / {k['wrong stop'] + k['aborted']})"


def _steps_cell(sens, name, lab, v):
    if name == "all imperfections":
        recs = sens[{"off": "all-off", "default": "defaults", "all max": "all-max"}[lab]]
        sel = {c: _cell(recs, c) for c in CTRL2}
    elif lab == "default":
        sel = {c: _cell(sens["defaults"], c) for c in CTRL2}
    else:
        sel = {c: _cell(sens[name], c, f"imperfections.{name}", v) for c in CTRL2}
    return " / ".join(_f(_steps_median(sel[c], c), 0) for c in CTRL2)


def conclusion(t_ideal, t_default, panels, prior, args) -> list[str]:
    L = []
    checks = []
    for label, recs in (("imperfections off", t_ideal), ("defaults", t_default)):
        if not any(r["condition"] == LDF for r in recs):
            continue
        krw, rrw = ldf_summary(recs, "random-walk")
        kmv, rmv = ldf_summary(recs, "min-variance")
        chk = pattern_check(krw, kmv, rrw.median_steps, rmv.median_steps)
        checks.append((label, chk))
        L.append(f"- Table I, large Delrin sphere in fresh water, {label} ({args.table1_backend}): random walk "
                 f"{krw['failures']}/{krw['n']} failures ({krw['out of steps']} out of steps), min-variance "
                 f"{kmv['failures']}/{kmv['n']}, median steps {_f(rrw.median_steps, 0)} / {_f(rmv.median_steps, 0)}. "
                 "Pattern: " + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in chk.items()) + ".")
    # the worst plausible random-walk setting in the sensitivity study
    best = None
    for name, pts in panels.items():
        for lab, v, kc in pts:
            rw, mv = kc["random-walk"], kc["min-variance"]
            if rw["n"] == 0:
                continue
            rate = rw["failures"] / rw["n"]
            if best is None or rate > best[0]:
                best = (rate, name, lab, v, rw, mv)
    if best is not None:
        rate, name, lab, v, rw, mv = best
        lv = lab if math.isnan(v) else f"{v:g}"
        L.append(f"- Sensitivity ({args.sensitivity_backend}): the most random-walk failures inside the plausible "
                 f"ranges are {rw['failures']}/{rw['n']} ({rate:.0%}; {rw['out of steps']} out of steps) at "
                 f"{name} = {lv}, where min-variance fails {mv['failures']}/{mv['n']} "
                 f"({mv['failures'] / mv['n']:.0%}).")
        both = [(n, lab, v) for n, pts in panels.items() for lab, v, kc in pts
                if kc["random-walk"]["n"] and kc["random-walk"]["failures"] / kc["random-walk"]["n"] >= 0.2
                and kc["min-variance"]["failures"] / max(kc["min-variance"]["n"], 1) <= 0.05]
        L.append("- Settings with random walk >= 20 % and min-variance <= 5 % together: " +
                 (", ".join(f"{n} = {lab if math.isnan(v) else f'{v:g}'}" for n, lab, v in both) if both else "none")
                 + ".")
    if prior:
        rs = [r for r in prior if float(r["half_width_mm"]) == 100.0]
        krw = kind_counts([r for r in rs if r["controller"] == "random-walk"])
        kmv = kind_counts([r for r in rs if r["controller"] == "min-variance"])
        L.append(f"- A +/-100 mm prior: random walk {krw['failures']}/{krw['n']} ({krw['out of steps']} out of steps), "
                 f"min-variance {kmv['failures']}/{kmv['n']} ({kmv['out of steps']} out of steps).")
    L.append("")
    L.append(CONCLUSION_TEXT)
    return L


# The reading of the numbers above. It is prose, written for the full-size run recorded in this page
# (seed 0, 50 Table I starts, 50 sensitivity starts); a rerun that changes the lines above must be
# read against it.
CONCLUSION_TEXT = """\
**Verdict: the paper's pattern is not reproduced, by the default twin or by any setting inside the
plausible ranges.** On the large Delrin sphere the random walk fails a few per cent of the starts, not
30 %; min-variance fails about as often, not 15 times less; min-variance's median is 4-6 steps, below
the paper's "about 10" (the random walk's 6-9 is inside 6-12). Over all eight conditions at the
defaults, min-variance fails *more* often than the random walk (see the Overall rows), and the
expected-variance controller least. Why, from the figures:

1. *The imperfections make the twin wrong, not lost, and they do not favour the active controller.* At
   their defaults they change Table I by a failure or two, inside the binomial noise (the "off" and
   "default" rows; the sensitivity figure's default bars against its "off" bar). One at a time at the
   top of its range, none takes the random walk above 7/50 (baseline offset 5 uV); the ones that hurt
   most hurt min-variance more (target placement 5 mm: 10/50, its depth 3 mm: 9/50), the opposite of
   the paper's contrast. All at the top together take *both* controllers to about 30 %, and nearly all
   of those failures are wrong stops: a target put back off the spot where the image was recorded, a
   misaligned sensor's or a drifting baseline's offset and the screw's errors make the readings
   disagree with the image by an amount the filter puts down to the target's position, so the cloud
   converges, confidently, somewhere else. None of them shortens the image's reach, so none makes the
   random walk wander for 35 steps.
2. *The reach is now the paper's, and the random walk still finds the target.* With the tank's
   insulating surface and floor (the Table I scenes) the expected reliable region is a disc ending at
   about 51 mm, only 2 % of it beyond 45 mm: the paper's "within roughly 45 mm", where the free-space
   model reached 60 mm. Yet most starts beyond 45 mm succeed (the start-radius table: on the twin at
   the defaults the random walk fails 3 of its 19 far starts; the paper's 15 failures would need most
   of its ~24 far starts to fail). Two reasons: 35 random-walk steps (15 of the 16 options a move
   uniform in a 20 mm square) spread the carriage by about 33 mm per axis, so from 45-78 mm it usually
   reaches the disc; and before it does, readings near zero are informative too: inside a +/-60 mm
   prior they rule out the particles near the carriage, so when a signal comes the cloud is already
   small and stops within a few steps.
3. *A wider prior gives the paper's failure kind, not its contrast.* With +/-100 mm (the paper's
   "central 200 mm region"; the paper does not state its prior) the random walk's failures grow and are
   mostly out of steps, as the paper's were, and they come from the far starts; but min-variance's are
   out of steps too and at least as many: the wide prior does not let the active controller rescue the
   runs the random walk loses.

Draw-to-draw noise is larger than one bar suggests: min-variance at the defaults failed 2/50, 4/50
and 10/50 in three independent draws of starts and noise (the sensitivity defaults, Table I on the twin,
the +/-60 mm prior row), so a difference of a few failures between two bars, even up to 8, is not by
itself evidence. That
does not change the verdict: no draw comes near 15 against 1.

What would produce the paper's numbers lies outside what the twin models with plausible values: the
paper's own filter and random-walk implementation (its prior, its resampling, how its random walk met
the workspace edges), a real image less informative at its edges than its Fig. 5(d) shows, or chance
(the paper's 15/50 has a 95 % interval of 19-44 %, its 1/50 one of 0-10 %). The study does not tune
parameters beyond their ranges to hit the paper's figures.
"""


# --------------------------------------------------------------------------- main

def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Regenerate docs/fidelity.md (the fidelity study).")
    ap.add_argument("--out", default="fidelity-study", help="folder for the trials (default ./fidelity-study)")
    ap.add_argument("--trials", type=int, default=50, help="Table I starts per condition and controller (50)")
    ap.add_argument("--sensitivity-trials", type=int, default=30, help="starts per sensitivity bar (30)")
    ap.add_argument("--prior-trials", type=int, default=50, help="starts per prior width and controller (50; 0 skips)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--resume", action="store_true", help="carry on the trials already under --out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--conditions", default=",".join(TABLE1_CONDITIONS),
                    help="Table I conditions, comma-separated (default all eight)")
    ap.add_argument("--table1-backend", default="twin", choices=("twin", "model"))
    ap.add_argument("--sensitivity-backend", default="model", choices=("twin", "model"))
    ap.add_argument("--sensitivity-image", default="record", choices=("record", "model"),
                    help="sensitivity images: recorded on the backend (default, as the paper) or the field "
                         "model's noise-free image (fast; for trying the script out)")
    ap.add_argument("--docs", default="docs/fidelity.md")
    ap.add_argument("--sensitivity-png", default="docs/fidelity-sensitivity.png")
    ap.add_argument("--reliable-png", default="docs/fidelity-reliable.png")
    ap.add_argument("--parts", default="reliable,table1,sensitivity,prior",
                    help="parts to run; the others are read from --out as they are (default all)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    args.conditions = [c for c in args.conditions.split(",") if c]
    for name in ("trials", "sensitivity_trials", "workers"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.prior_trials < 0:
        ap.error(f"--prior-trials must be >= 0, got {args.prior_trials}")
    args.parts = set(p for p in args.parts.split(",") if p)
    bad = args.parts - {"reliable", "table1", "sensitivity", "prior"}
    if bad:
        ap.error(f"--parts: unknown part(s) {', '.join(sorted(bad))}")
    for c in args.conditions:
        try:
            load_scene(c)
        except Exception as exc:  # noqa: BLE001 - any load problem is a usage error here
            ap.error(f"--conditions: {exc}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    timer = Timer(out, args.resume)
    timer.mark("first start", keep_first=True)
    try:
        t0 = time.perf_counter()
        fresh = not all((out / "reliable" / f"boundary-{s}.npz").exists() for s in ("on", "off")) or not args.resume
        rel = part_reliable(out, args)
        timer.record("reliable region", time.perf_counter() - t0, 2 if fresh else 0, 2)
        tables = {}
        for ideal in (True, False):
            name = f"table1-{'ideal' if ideal else 'default'}"
            before = len(read_trials(out / name / "trials.jsonl"))
            t0 = time.perf_counter()
            if "table1" in args.parts:
                tables[ideal] = part_table1(out, args, ideal)
            else:
                tables[ideal] = read_trials(out / name / "trials.jsonl")
            timer.record(f"Table I ({'off' if ideal else 'defaults'})", time.perf_counter() - t0,
                         len(tables[ideal]) - before if "table1" in args.parts else 0, len(tables[ideal]))
        t0 = time.perf_counter()
        before = sum(len(read_trials(p)) for p in (out / "sensitivity").glob("*/trials.jsonl"))
        if "sensitivity" in args.parts:
            sens = part_sensitivity(out, args)
        else:
            sens = {n: read_trials(out / "sensitivity" / n / "trials.jsonl") for n in sweep_plan()}
        n_sens = sum(len(v) for v in sens.values())
        timer.record("sensitivity", time.perf_counter() - t0, n_sens - before, n_sens)
        prior = []
        if args.prior_trials:
            t0 = time.perf_counter()
            before = len(read_trials(out / "prior" / "trials.jsonl"))
            prior = part_prior(out, args) if "prior" in args.parts else read_trials(out / "prior" / "trials.jsonl")
            timer.record("prior width", time.perf_counter() - t0, len(prior) - before, len(prior))
    except (UsageError, TableError) as exc:
        print(f"fidelity_study: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, UsageError) else 1
    if args.parts:
        timer.mark("last finish", keep_first=False)
    plot_reliable(rel, Path(args.reliable_png))
    plot_sensitivity(sensitivity_points(sens), Path(args.sensitivity_png), args.sensitivity_trials,
                     args.sensitivity_backend)
    write_docs(args, out, rel, tables[True], tables[False], sens, prior, timer.data)
    print(f"wrote {args.docs}, {args.sensitivity_png}, {args.reliable_png}; trials under {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
