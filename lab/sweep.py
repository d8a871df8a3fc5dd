"""Run a sweep (``electrolocate sweep SWEEP.toml``): every cell of the grid, many trials each.

For each scene variant the electric image is obtained once (recorded on the
sweep's backend, or from the field model) and shipped inside each trial's spec
to whichever worker runs it: local processes or a Dask cluster (see
:mod:`electrolocation.lab.executors`). The start positions are drawn once from the base
scene's start box and are the same in every cell. A trial's seed is a function
of (sweep seed, variant, particle count, start, controller), never of the
worker that runs it, so ``--workers 1``, ``--workers 2`` and a Dask cluster
give identical per-trial results.

Output folder: ``trials.jsonl`` (one line per trial as it finishes; ``--resume``
skips keys already there), ``failed.jsonl`` (trials that could not be run),
``images/variant-XXXXXXXX.npz`` (named by the grid point), ``summary.csv`` and ``summary.md`` (success rate,
median error and median steps per cell).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.image import ElectricImage
from electrolocation.lab.backends import survey
from electrolocation.lab.executors import ExecutorSpec, run_keyed
from electrolocation.lab.experiments import TableError, TrialLog, _bar, stable_id
from electrolocation.lab.sweep_spec import Sweep
from electrolocation.lab.trial import TrialSpec, run_spec
from electrolocation.twin.field import field_metadata
from electrolocation.twin.images import load_image, model_image


def _variant_image(job) -> ElectricImage:
    scene, how, backend, seed, n = job
    if how == "model":
        # off the grid: the baseline policy, as for a recorded image (a variant's own scene
        # text does not exist, so the image could not re-create its model on reload)
        return model_image(scene, off_grid="baseline")
    return survey(backend, scene, np.random.default_rng(np.random.SeedSequence(list(seed))), n_readings=n)


def variant_label(params) -> str:
    """A grid point's name: every value in full (repr), so no two points share one."""
    return ",".join(f"{k}={v!r}" for k, v in params) or "base"


def sweep_specs(sweep: Sweep, images: dict[int, ElectricImage]) -> tuple[dict[str, TrialSpec], dict[str, dict]]:
    """Every trial of the sweep, keyed by cell, seed, start and controller; and each key's cell.
    The estimator grid's variants of a scene variant share its image, starts and seeds."""
    specs, cells = {}, {}
    variants = sweep.variants()
    settings = sweep.estimator_variants()
    for seed in sweep.seeds:
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EEB]))
        starts = sweep.scene.start_box.sample(rng, sweep.trials)
        for vi, (params, scene) in enumerate(variants):
            scene_label = variant_label(params)
            for eparams, values in settings:
                label = variant_label(params + eparams)
                for m in sweep.particles:
                    cell = {"params": dict(params + eparams), "n_particles": m}
                    for si, st in enumerate(starts):
                        for ctrl in sweep.controllers:
                            s = TrialSpec(condition=sweep.scene.name, start_index=si,
                                          start_mm=(float(st[0] * 1e3), float(st[1] * 1e3)),
                                          seed=(seed, stable_id(scene_label), m, si, stable_id(ctrl)),
                                          backend=sweep.backend, config=sweep.config(values, ctrl, m),
                                          scene_obj=scene, image_obj=images[vi],
                                          key_prefix=f"{label};M={m};seed={seed};{ctrl}/")
                            specs[s.key] = s
                            cells[s.key] = {**cell, "controller": ctrl, "sweep_seed": seed}
    return specs, cells


def run_sweep(sweep: Sweep, out_dir, *, executor_spec: ExecutorSpec = ExecutorSpec(), resume: bool = False,
              overwrite: bool = False,
              progress: bool = True) -> dict:
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    log = TrialLog(out, resume=resume, overwrite=overwrite, manifest={"sweep": sweep.text, "backend": sweep.backend,
                                                                      "field": field_metadata(sweep.scene)})
    (out / "sweep.toml").write_text(sweep.text, encoding="utf-8")

    # 1. one image per scene variant (reused on resume)
    images: dict[int, ElectricImage] = {}
    jobs = {}
    paths = {}
    for vi, (params, scene) in enumerate(sweep.variants()):
        sid = stable_id(variant_label(params))
        paths[vi] = out / "images" / f"variant-{sid:08x}.npz"
        if resume and paths[vi].exists():
            images[vi] = load_image(paths[vi])
        else:
            jobs[str(vi)] = (scene, sweep.image, sweep.backend, (0x1A6E, sid), sweep.image_readings)

    def keep_image(key, img):
        images[int(key)] = img
        img.save(paths[int(key)])

    bar = _bar(len(jobs), "images", progress)
    run_keyed(_variant_image, jobs, executor_spec=executor_spec, on_result=keep_image, on_failure=log.fail,
              on_progress=bar.update)
    bar.close()
    if log.failures:
        raise TableError(f"could not make the image of variant(s) {', '.join(f.key for f in log.failures)}: "
                         f"{log.failures[0].reason}")
    # 2. trials
    all_specs, cell_of = sweep_specs(sweep, images)
    specs = {k: s for k, s in all_specs.items() if k not in log.done}
    bar = _bar(len(specs), "trials", progress)
    with log:
        run_keyed(run_spec, specs, executor_spec=executor_spec,
                  on_result=lambda key, rec: log.write(key, {**rec, **cell_of[key]}), on_failure=log.fail,
                  on_progress=bar.update)
    bar.close()
    failures = log.failures
    recs = log.records()
    rows = summarise(recs, [k for k, _ in sweep.grid])
    (out / "summary.csv").write_text(summary_csv(rows), encoding="utf-8")
    md = summary_markdown(rows, title=f"Sweep {sweep.name} on {sweep.scene.name} (backend {sweep.backend})")
    if failures:
        md += f"\n{len(failures)} trial(s) could not be run; see failed.jsonl (`--resume` retries them).\n"
    (out / "summary.md").write_text(md, encoding="utf-8")
    log.release()
    return {"rows": rows, "trials": recs, "failures": failures,
            "paths": {"trials": log.path, "csv": out / "summary.csv", "md": out / "summary.md"}}


def summarise(recs, param_names) -> list[dict]:
    """Per cell (grid point x controller x particle count, seeds pooled): trials, success
    rate, median error (all trials, failures included) and median steps."""
    cells: dict[tuple, list] = {}
    for r in recs:
        key = (tuple(_value(r["params"][k]) for k in param_names), r["controller"], int(r["n_particles"]))
        cells.setdefault(key, []).append(r)
    rows = []
    for key in sorted(cells):
        params, ctrl, m = key
        rs = cells[key]
        errs = [r["error_mm"] for r in rs if r.get("error_mm") is not None]
        rows.append({**dict(zip(param_names, params)), "controller": ctrl, "particles": m, "trials": len(rs),
                     "success_rate": sum(bool(r["success"]) for r in rs) / len(rs),
                     "median_error_mm": float(np.median(errs)) if errs else float("nan"),
                     "median_steps": float(np.median([r["steps"] for r in rs]))})
    return rows


def _value(v):
    """A grid value as a row shows it: a number as a float, a list (gain factors) as a tuple, a name as it is."""
    if isinstance(v, bool) or isinstance(v, str):
        return v
    if isinstance(v, (list, tuple)):
        return tuple(float(x) for x in v)
    return float(v)


def summary_csv(rows) -> str:
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow(r)
    return buf.getvalue()


def summary_markdown(rows, *, title: str) -> str:
    if not rows:
        return f"# {title}\n\nNo trials.\n"
    names = [k for k in rows[0] if k not in ("success_rate", "median_error_mm", "median_steps")]
    head = names + ["success rate", "median error [mm]", "median steps"]
    lines = [f"# {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        vals = [f"{r[k]:g}" if isinstance(r[k], float) else str(r[k]) for k in names]
        vals += [f"{r['success_rate']:.0%}", f"{r['median_error_mm']:.1f}", f"{r['median_steps']:.1f}"]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"
