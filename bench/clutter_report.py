"""A target among clutter: success, median error and steps against the number of stones, for the
three ways of treating them (locate --clutter known|unknown|ignore), on the paper's protocol.

    python bench/clutter_report.py [--starts 20] [--counts 0,5,20,50] [--controllers random-walk,min-variance]
                                   [--particles 2500] [--seed 0] [--out clutter-report] [--docs]

The scene is ``clutter-20-large-delrin-fresh`` with its stone table's count set to each value (the
first k stones do not depend on the count, so 5 stones are the 20-stone scene's first five; 0 is
the target alone). For each count the same starts (uniform in the start box, paper V-D) are run
by each mode and controller; 2,500 particles, stop at sqrt(trace P) <= 10 mm, fail after 35 steps
or beyond 15 mm (the paper's rule). Readings come from the field-model backend (the twin's
physics without its dynamics; docs/clutter.md says why). Writes OUT/trials.jsonl, OUT/clutter.md
and OUT/clutter.png; with --docs also docs/clutter.png and the table into docs/clutter.md
(between its CLUTTER_TABLE markers).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENE = "clutter-20-large-delrin-fresh"
MODES = ("known", "unknown", "ignore")


def scene_with(count: int):
    from dataclasses import replace

    from electrolocation.models.scene import load_scene, parse_scene
    base = load_scene(SCENE)
    if count == 0:
        return replace(base, objects=base.objects[:1])
    text = re.sub(r"(?m)^count = \d+", f"count = {count}", Path(base.source).read_text(encoding="utf-8"))
    return parse_scene(text, source=f"{base.source} (count {count})")


def run(args) -> list[dict]:
    from electrolocation.estimator.controllers import make_controller
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.estimator.loop import localise
    from electrolocation.twin.images import clutter_setup
    from electrolocation.twin.model_backend import ModelBackend
    out = []
    log = (Path(args.out) / "trials.jsonl").open("w", encoding="utf-8")
    t0 = time.perf_counter()
    for count in args.counts:
        scene = scene_with(count)
        starts = scene.start_box.sample(np.random.default_rng([args.seed, 0xC1]), args.starts)
        for mode in MODES:
            image, clutter = clutter_setup(scene, mode)
            for ctrl in args.controllers:
                for i, start in enumerate(starts):
                    ss = np.random.SeedSequence([args.seed, count, i, MODES.index(mode), len(ctrl)])
                    b_rng, rng = (np.random.default_rng(c) for c in ss.spawn(2))
                    backend = ModelBackend(scene, b_rng, start_xy_m=start)
                    res = localise(backend, image, scene.prior_box, make_controller(ctrl), rng,
                                   config=EstimatorConfig(n_particles=args.particles), truth_xy_m=scene.truth_xy_m,
                                   clutter=clutter)
                    rec = dict(count=count, mode=mode, controller=ctrl, start=i, success=bool(res.success),
                               error_mm=res.error_m * 1e3, steps=res.steps)
                    out.append(rec)
                    log.write(json.dumps(rec) + "\n")
                    log.flush()
            done = len(out)
            print(f"{count:3d} stones, {mode:8s}: {done} trials, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    log.close()
    return out


def table(recs, counts, controllers) -> str:
    lines = ["| stones | controller | " + " | ".join(f"{m}: success, median error, median steps" for m in MODES) + " |",
             "| --- | --- |" + " --- |" * len(MODES)]
    for count in counts:
        for ctrl in controllers:
            cells = []
            for mode in MODES:
                r = [t for t in recs if t["count"] == count and t["mode"] == mode and t["controller"] == ctrl]
                ok = sum(t["success"] for t in r)
                cells.append(f"{ok}/{len(r)}, {np.median([t['error_mm'] for t in r]):.1f} mm, "
                             f"{np.median([t['steps'] for t in r]):.0f}")
            lines.append(f"| {count} | {ctrl} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def figure(recs, counts, controllers, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    colours = {"known": "tab:green", "unknown": "tab:blue", "ignore": "tab:red"}
    styles = {"min-variance": "-", "random-walk": "--", "expected-variance": ":"}
    for mode in MODES:
        for ctrl in controllers:
            r = [[t for t in recs if t["count"] == c and t["mode"] == mode and t["controller"] == ctrl] for c in counts]
            succ = [100 * np.mean([t["success"] for t in x]) for x in r]
            err = [np.median([t["error_mm"] for t in x]) for x in r]
            steps = [np.median([t["steps"] for t in x]) for x in r]
            kw = dict(color=colours[mode], ls=styles.get(ctrl, "-"), marker="o", label=f"{mode}, {ctrl}")
            axes[0].plot(counts, succ, **kw)
            axes[1].plot(counts, err, **kw)
            axes[2].plot(counts, steps, **kw)
    for ax, title in zip(axes, ("success [%]", "median error [mm]", "median steps")):
        ax.set_xlabel("stones")
        ax.set_title(title)
        ax.set_xticks(counts)
        ax.grid(alpha=0.3)
    axes[1].set_yscale("log")
    axes[0].legend(fontsize=7)
    n = len([t for t in recs if t["count"] == counts[0] and t["mode"] == MODES[0] and t["controller"] == controllers[0]])
    fig.suptitle(f"Large Delrin sphere among stones: {n} starts per point, field-model backend", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", type=int, default=20)
    ap.add_argument("--counts", default="0,5,20,50")
    ap.add_argument("--controllers", default="random-walk,min-variance")
    ap.add_argument("--particles", type=int, default=2500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="clutter-report")
    ap.add_argument("--docs", action="store_true", help="also write docs/clutter.png and the table in docs/clutter.md")
    args = ap.parse_args(argv)
    args.counts = [int(c) for c in args.counts.split(",")]
    args.controllers = [c.strip() for c in args.controllers.split(",")]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    recs = run(args)
    md = table(recs, args.counts, args.controllers)
    note = (f"\n{args.starts} starts per row, {args.particles} particles, seed {args.seed}, field-model backend; "
            f"{time.perf_counter() - t0:.0f} s on one core of a shared 2-core machine.\n")
    (out / "clutter.md").write_text(md + note, encoding="utf-8")
    figure(recs, args.counts, args.controllers, out / "clutter.png")
    print(md + note)
    if args.docs:
        figure(recs, args.counts, args.controllers, ROOT / "docs" / "clutter.png")
        doc = ROOT / "docs" / "clutter.md"
        text = doc.read_text(encoding="utf-8")
        a, b = "<!-- CLUTTER_TABLE -->", "<!-- /CLUTTER_TABLE -->"
        if a in text and b in text:
            text = text[:text.index(a) + len(a)] + "\n" + md + note + text[text.index(b):]
            doc.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
