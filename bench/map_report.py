"""Mapping every object: detection, position error and steps on 2, 3, 5 and 8 objects, for the
information-seeking explorer and the raster baseline (electrolocate map).

    python bench/map_report.py [--counts 2,3,5,8] [--seeds 2] [--steps 150] [--out map-report] [--docs]

Each scene: spheres of 12.7-25.4 mm, steel or Delrin, their tops 3-15 mm below the electrode tips,
at least 25 mm apart, within +/-80 mm, in the large-Delrin scene's water and amplifier, workspace
+/-100 mm; the first a 19.05 mm steel sphere, the others from a [[clutter]] table with the seed.
Readings from the field-model backend. Writes OUT/maps.jsonl and OUT/map.md; with --docs the table
goes into docs/clutter.md (between its MAP_TABLE markers) and the last 5-object map to docs/map.png.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def map_scene(n: int, seed: int):
    from electrolocation.models.scene import load_scene, parse_scene
    base = Path(load_scene("large-delrin-fresh").source).read_text(encoding="utf-8")
    head, tail = base.split("[[objects]]")[0], "[workspace]" + base.split("[workspace]")[1]
    tail = tail.replace("x_mm = [-60, 60]", "x_mm = [-100, 100]").replace("y_mm = [-60, 60]", "y_mm = [-100, 100]")
    text = head + """
[[objects]]
name = "first"
shape = "sphere"
material = "440C"
diameter_mm = 19.05
position_mm = [40, 30, -63]
"""
    if n > 1:
        text += f"""
[[clutter]]
name = "obj"
count = {n - 1}
seed = {seed}
x_mm = [-80, 80]
y_mm = [-80, 80]
depth_mm = [53, 80]
diameter_mm = [12.7, 25.4]
shapes = ["sphere"]
materials = ["440C", "delrin"]
min_separation_mm = 25
"""
    return parse_scene(text + tail, source=f"map-{n}-seed{seed}")


def main(argv=None) -> int:
    from electrolocation.lab.mapping import MapConfig, map_dictionary, plot_map, run_map, truth_xy_m
    from electrolocation.twin.model_backend import ModelBackend
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="2,3,5,8")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--out", default="map-report")
    ap.add_argument("--docs", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    counts = [int(c) for c in args.counts.split(",")]
    recs, t_all = [], time.perf_counter()
    log = (out / "maps.jsonl").open("w", encoding="utf-8")
    for n in counts:
        for seed in range(args.seeds):
            scene = map_scene(n, seed)
            atoms = map_dictionary(scene)
            for ctrl in ("information", "raster"):
                cfg = MapConfig(controller=ctrl, max_steps=args.steps)
                backend = ModelBackend(scene, np.random.default_rng([seed, n, 1]), start_xy_m=[0.0, 0.0])
                t0 = time.perf_counter()
                res = run_map(backend, scene, atoms, np.random.default_rng([seed, n, 2]), cfg)
                j = res.to_json(truth_xy_m(scene), config=cfg)
                rec = dict(n=n, seed=seed, controller=ctrl, steps=j["steps"], wall_s=time.perf_counter() - t0,
                           **{k: j["score"][k] for k in ("ospa_mm", "precision", "recall", "matched", "found",
                                                         "mean_error_mm")})
                recs.append(rec)
                log.write(json.dumps(rec) + "\n")
                log.flush()
                print(json.dumps(rec), flush=True)
                if args.docs and n == 5 and seed == args.seeds - 1:
                    plot_map(res, scene, ROOT / "docs" / f"map-{ctrl}.png",
                             title=f"5 objects, {ctrl}: {j['score']['matched']} of 5 found within 15 mm, "
                                   f"{j['score']['found']} reported, {j['steps']} readings")
    log.close()
    lines = ["| objects | explorer | detection (recall) | precision | position error (matched, mean) | OSPA (c = 20 mm) "
             "| readings (median) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for n in counts:
        for ctrl in ("information", "raster"):
            r = [x for x in recs if x["n"] == n and x["controller"] == ctrl]
            err = [x["mean_error_mm"] for x in r if np.isfinite(x["mean_error_mm"])]
            lines.append(f"| {n} | {ctrl} | {sum(x['matched'] for x in r)}/{n * len(r)} | "
                         f"{np.mean([x['precision'] for x in r]):.2f} | "
                         f"{np.mean(err) if err else float('nan'):.1f} mm | {np.mean([x['ospa_mm'] for x in r]):.1f} mm | "
                         f"{np.median([x['steps'] for x in r]):.0f} |")
    md = "\n".join(lines) + (f"\n\n{args.seeds} scenes (seeds) per count, field-model backend, at most {args.steps} "
                             f"readings for the explorer, 121 for the raster; {time.perf_counter() - t_all:.0f} s on "
                             f"one core of a shared 2-core machine.\n")
    (out / "map.md").write_text(md, encoding="utf-8")
    print(md)
    if args.docs:
        doc = ROOT / "docs" / "clutter.md"
        text = doc.read_text(encoding="utf-8")
        a, b = "<!-- MAP_TABLE -->", "<!-- /MAP_TABLE -->"
        if a in text and b in text:
            doc.write_text(text[:text.index(a) + len(a)] + "\n" + md + text[text.index(b):], encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
