"""What is it: identification in locate on the unknown-object scenes, against issue 30's targets.

    python bench/identify_report.py [--objects unknown-small-steel-fresh,...] [--starts 50] [--seed 0]
                                    [--ideal] [--workers 2] [--profile precise] [--set KEY=VALUE ...]
                                    [--out identify-report]

Each object is a built-in scene with an [identify] table (models/scenes/unknown-*.toml: the 12.7,
19.05 and 38.1 mm spheres, steel and Delrin, fresh water, 3 mm under the electrode tips; the belief
starts from classes {conductor, insulator} and a diameter log-uniform over 10-45 mm). Each start
is a run of ``locate`` on the field-model backend (the twin's physics and, without ``--ideal``, its
imperfections, without its dynamics), started where the estimator stream draws it in the start box,
with the profile's settings (default ``precise``: with its target's height in the belief, 1 mm sd,
the twin's ``placement_depth_sd``, the layers run over (log diameter, height) per class;
``--set depth_sd_mm=0`` takes the height as held; the property layers are built once per object
on the profile's refined grid, their CPU seconds reported). Per object it reports the issue's targets: the median position error as a % of the
diameter (<= 3 %), the median diameter error (<= 5 %), the class right (>= 99 %), the median
steps (<= 15), and beside them the stops, the median diameter sd and the diameter's Cramer-Rao
bound (median), and the seconds per trial. Writes OUT/trials.jsonl and OUT/identify.md.
"""

from __future__ import annotations

import argparse
import functools
import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

OBJECTS = ("unknown-small-steel-fresh", "unknown-small-delrin-fresh", "unknown-medium-steel-fresh",
           "unknown-medium-delrin-fresh", "unknown-large-steel-fresh", "unknown-large-delrin-fresh")
# the elongated objects ([identify] yaw = true: the yaw in the belief, shape, size and material known)
YAW_OBJECTS = ("unknown-capsule-steel-fresh", "unknown-capsule-delrin-fresh")


def config_of(profile: str, sets: tuple[str, ...]):
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.lab.profiles import load_profile
    _, _, values = load_profile(profile, source=f"--profile {profile}")
    for s in sets:
        k, _, v = s.partition("=")
        values[k.strip()] = v.strip()
    return EstimatorConfig.from_dict(values)


@functools.lru_cache(maxsize=8)
def prepared(name: str, ideal: bool, profile: str, sets: tuple[str, ...]):
    """(scene, image with its property layers, the config with the refinement done) for an object."""
    from electrolocation.lab.trial import trial_image
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    scene = load_scene(name)
    scene = scene.as_ideal() if ideal else scene
    cfg = config_of(profile, sets)
    gains = tuple(scene.amplifier.gain * f for f in cfg.gain_factors)
    image = model_image(scene, gains=gains) if len(gains) > 1 else model_image(scene)
    image = trial_image(scene, image, cfg)
    return scene, image, replace(cfg, image_step_mm=0.0)


def one(job) -> dict:
    name, i, seed, ideal, profile, sets = job
    from electrolocation.lab.trial import run_trial
    from electrolocation.twin.identify_images import truth_properties
    t0 = time.process_time()
    scene, image, cfg = prepared(name, ideal, profile, sets)
    t1 = time.process_time()
    trial = run_trial(scene, image, cfg, None, (seed, i), "model")
    rec = trial.result.to_json()
    ident = rec["identity"]
    rec.update(object=name, start_index=i, seed=[seed, i], start_mm=[float(v) * 1e3 for v in trial.start_m],
               cpu_s=time.process_time() - t1, build_cpu_s=t1 - t0)
    if scene.identify.yaw:            # (yaw, class): the yaw's error on the half-turn circle; D the known width
        yaw_true, cls_true = truth_properties(scene)
        d_true = ident["diameter_mm"] * 1e-3
        err = abs((ident["yaw_deg"] - np.degrees(yaw_true) + 90.0) % 180.0 - 90.0) if ident["yaw_deg"] is not None \
            else 90.0
        rec.update(yaw_true_deg=float(np.degrees(yaw_true)), yaw_error_deg=float(err), diameter_error_pct=0.0)
    else:
        d_true, cls_true = truth_properties(scene)
        rec.update(diameter_error_pct=100.0 * abs(ident["diameter_mm"] / (d_true * 1e3) - 1.0))
    rec.update(diameter_true_mm=d_true * 1e3, class_true=cls_true,
               position_error_pct=100.0 * rec["error_mm"] / (d_true * 1e3), class_right=ident["class"] == cls_true)
    return rec


def table(rows: list[dict]) -> str:
    out = ["| object | trials | position error, median [% of D] (<= 3) | diameter error, median [%] (<= 5) | "
           "class right [%] (>= 99) | median steps (<= 15) | stopped | diameter sd, median [mm] | "
           "diameter CRB, median [mm] | position error median [mm] | CPU s / trial | layers' build, CPU s |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    names = list(dict.fromkeys(r["object"] for r in rows))
    for name in [*names, "all"]:
        rs = [r for r in rows if name in ("all", r["object"])]
        med = lambda k: float(np.median([r[k] for r in rs]))          # noqa: E731
        crb = [r["crb_diameter_mm"] for r in rs if r.get("crb_diameter_mm") is not None]
        out.append(f"| {name} | {len(rs)} | {med('position_error_pct'):.2f} | {med('diameter_error_pct'):.2f} | "
                   f"{100.0 * np.mean([r['class_right'] for r in rs]):.1f} | {med('steps'):.0f} | "
                   f"{sum(r['stopped'] for r in rs)}/{len(rs)} | "
                   f"{float(np.median([r['identity']['diameter_sd_mm'] for r in rs])):.3f} | "
                   f"{(float(np.median(crb)) if crb else float('nan')):.3f} | {med('error_mm'):.3f} | "
                   f"{med('cpu_s'):.1f} | {max(r.get('build_cpu_s', 0.0) for r in rs):.1f} |")
    return "\n".join(out)


def yaw_table(rows: list[dict]) -> str:
    """The elongated objects' table: the yaw's error (<= 5 degrees, median), the position's as a %
    of the known width D and in mm, the steps, the stops, the yaw's sd and Cramer-Rao bound."""
    out = ["| object | trials | yaw error, median [deg] (<= 5) | yaw error, 90th pct [deg] | position error, median "
           "[% of D] (<= 3) | position error median [mm] | median steps (<= 15) | stopped | yaw sd, median [deg] | "
           "yaw CRB, median [deg] | CPU s / trial |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    names = list(dict.fromkeys(r["object"] for r in rows))
    for name in names + (["all"] if len(names) > 1 else []):
        rs = [r for r in rows if name in ("all", r["object"])]
        med = lambda k: float(np.median([r[k] for r in rs]))          # noqa: E731
        crb = [r["crb_yaw_deg"] for r in rs if r.get("crb_yaw_deg") is not None]
        sd = [r["identity"]["yaw_sd_deg"] for r in rs if r["identity"]["yaw_sd_deg"] is not None]
        out.append(f"| {name} | {len(rs)} | {med('yaw_error_deg'):.2f} | "
                   f"{float(np.percentile([r['yaw_error_deg'] for r in rs], 90)):.2f} | "
                   f"{med('position_error_pct'):.2f} | {med('error_mm'):.3f} | {med('steps'):.0f} | "
                   f"{sum(r['stopped'] for r in rs)}/{len(rs)} | {(float(np.median(sd)) if sd else float('nan')):.2f} | "
                   f"{(float(np.median(crb)) if crb else float('nan')):.2f} | {med('cpu_s'):.1f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", default=",".join(OBJECTS))
    ap.add_argument("--starts", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ideal", action="store_true", help="every imperfection of the twin off")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--profile", default="precise")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default="identify-report")
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.objects.split(",") if n.strip()]
    config_of(args.profile, tuple(args.set))              # a bad setting: refused before any work
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # object by object, so that a worker builds each object's layers once
    jobs = [(n, i, args.seed, args.ideal, args.profile, tuple(args.set)) for n in names for i in range(args.starts)]
    rows = []
    t0 = time.time()
    for n in dict.fromkeys(names):         # the layers built once here, before the workers fork (they inherit them)
        prepared(n, args.ideal, args.profile, tuple(args.set))
    with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("fork")) as ex, \
            open(out / "trials.jsonl", "w") as f:
        for rec in ex.map(one, jobs, chunksize=max(1, args.starts // max(args.workers, 1))):
            rows.append(rec)
            f.write(json.dumps(rec) + "\n")
            f.flush()
    spheres = [r for r in rows if "yaw_error_deg" not in r]
    yawed = [r for r in rows if "yaw_error_deg" in r]
    cfg = config_of(args.profile, tuple(args.set))
    height = f"the height in the belief, sd {cfg.depth_sd_mm:g} mm" if cfg.depth_sd_mm > 0 else "the height as held"
    text = (f"{len(rows)} trials, profile {args.profile} ({height}), {'ideal' if args.ideal else 'default'} "
            f"twin (field-model backend), seed {args.seed}, {time.time() - t0:.0f} s on {args.workers} worker(s)\n\n"
            + "\n\n".join(([table(spheres)] if spheres else []) + ([yaw_table(yawed)] if yawed else [])))
    (out / "identify.md").write_text(text + "\n", encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
