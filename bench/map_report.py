"""Mapping every object: detection, position error, class and size on 2, 3, 5 and 8 spheres and on
the Table II six-column map, for the information-seeking explorer and the raster baseline
(electrolocate map), on the scenes' exact field; and the dictionary's own error against that field.

    python bench/map_report.py [--counts 2,3,5,8] [--seeds 3] [--steps 150] [--six-seeds 3] [--scenes A,B --scene-seeds 3]
                               [--controllers information,raster] [--atom-error 40] [--out map-report] [--docs]

Each sphere scene: spheres of 12.7-25.4 mm, steel or Delrin, wholly 3-30 mm below the electrode
tips, at least 25 mm apart, within +/-80 mm, in the large-Delrin scene's water, amplifier and exact
field, workspace +/-100 mm; the first a 19.05 mm steel sphere, the others from a [[clutter]] table
with the seed. Readings from the field-model backend (the twin's physics and imperfections without
its dynamics); the truth is each run's placed scene. Precision and recall are pooled over the
seeds (matched / reported, matched / present, at 15 mm); OSPA (cutoff 20 mm, p = 1) is the mean.

``--atom-error N``: N spheres of random diameter (12.7-38.1 mm), gap (3-20 mm) and contrast
(perfect conductor or insulator) and N/4 flat capsules at a random yaw and gap, off the
dictionary's grid, each read under a 4 mm raster of +/-60 mm at unit gain with the scene's exact
field (the gaps where a 12.7 mm sphere reads at least 30x the input noise; deeper, near 25-30 mm,
the image's central lobe vanishes, its shape changes by 10 % per mm of depth, but it reads at the
noise, where a relative error does not matter); the best one-object fit of the dictionary (estimator.mapping: the atom, its position,
amplitude and yaw) leaves a residual whose rms over the readings above a tenth of the peak, as a
fraction of theirs, is the dictionary's relative error (the noise model's MODEL_ERROR).

The reported sd are checked against the errors (each matched object's error over its sd, position per
axis, diameter, capsule yaw: the share within 1 and 1.96 sd). Writes OUT/maps.jsonl and OUT/map.md; with
--docs the tables go into docs/clutter.md (between its MAP_TABLE, SD_CALIBRATION and ATOM_ERROR markers) and the last 5-object maps to docs/map-<controller>.png.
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


def run_one(scene, label, n, seed, ctrl, steps, atoms):
    from electrolocation.lab.mapping import MapConfig, run_map, run_scene, truth_objects, truth_xy_m
    from electrolocation.twin.model_backend import ModelBackend
    cfg = MapConfig(controller=ctrl, max_steps=steps)
    backend = ModelBackend(scene, np.random.default_rng([seed, n, 1]), start_xy_m=[0.0, 0.0])
    t0 = time.perf_counter()
    res = run_map(backend, scene, atoms, np.random.default_rng([seed, n, 2]), cfg)
    placed = run_scene(backend, scene)
    j = res.to_json(truth_xy_m(placed), config=cfg, truth=truth_objects(placed))
    s = j["score"]
    rec = dict(scene=label, n=n, seed=seed, controller=ctrl, steps=j["steps"], wall_s=round(time.perf_counter() - t0, 1),
               **{k: s.get(k) for k in ("ospa_mm", "precision", "recall", "matched", "found", "truth", "mean_error_mm",
                                        "class_right", "material_right", "diameter_error_median")},
               **calibration(j, truth_xy_m(placed), truth_objects(placed)))
    return rec, res, placed, j


def calibration(j: dict, truth_m, truth: list) -> dict:
    """Each matched object's errors over its reported sd (z-scores): the position per axis, the
    diameter (its class right) and a capsule's yaw; a calibrated sd gives |z| <= 1.96 for 95 % of them."""
    from electrolocation.estimator import mapping as em
    found = j["objects"]
    xy = np.array([[o["x_mm"], o["y_mm"]] for o in found]).reshape(-1, 2)
    t = np.asarray(truth_m, float).reshape(-1, 2) * 1e3
    pairs = em.precision_recall(xy, t, threshold=15.0)["pairs"] if len(xy) and len(t) else []
    zp, zd, zy, zpf, zyf = [], [], [], [], []
    for i, k, _ in pairs:
        o, tr = found[i], truth[k]
        zp += [(o["x_mm"] - t[k, 0]) / o["sd_x_mm"], (o["y_mm"] - t[k, 1]) / o["sd_y_mm"]]
        f = o.get("fisher_sd")
        if f:
            zpf += [(o["x_mm"] - t[k, 0]) / f["sd_x_mm"], (o["y_mm"] - t[k, 1]) / f["sd_y_mm"]]
            if o["yaw_deg"] is not None and tr["yaw_deg"] is not None and f["yaw_sd_deg"]:
                zyf.append(((o["yaw_deg"] - tr["yaw_deg"] + 90.0) % 180.0 - 90.0) / f["yaw_sd_deg"])
        if o["class"] == tr["class"] and o["diameter_mm"] is not None and o["diameter_sd_mm"]:
            zd.append((o["diameter_mm"] - tr["diameter_mm"]) / o["diameter_sd_mm"])
        if o["yaw_deg"] is not None and tr["yaw_deg"] is not None and o["yaw_sd_deg"]:
            zy.append(((o["yaw_deg"] - tr["yaw_deg"] + 90.0) % 180.0 - 90.0) / o["yaw_sd_deg"])
    return dict(z_position=zp, z_diameter=zd, z_yaw=zy, z_position_fisher=zpf, z_yaw_fisher=zyf)


def calibration_table(recs) -> str:
    """Coverage of the reported sd: the share of matched objects whose error is within 1.96 sd (95 %
    if the sd is right) and within 1 sd (68 %), and the median |error| / sd (0.67 if right)."""
    lines = ["| quantity | errors | within 1 sd (68 % if right) | within 1.96 sd (95 %) | median abs(error) / sd (0.67) |",
             "| --- | --- | --- | --- | --- |"]
    for key, name in (("z_position", "position (x and y)"), ("z_position_fisher", "position, the Fisher sd alone"),
                      ("z_diameter", "diameter (class right)"), ("z_yaw", "capsule yaw"),
                      ("z_yaw_fisher", "capsule yaw, the Fisher sd alone")):
        z = np.abs(np.concatenate([np.asarray(r.get(key, []), float) for r in recs] + [np.zeros(0)]))
        z = z[np.isfinite(z)]
        if len(z):
            lines.append(f"| {name} | {len(z)} | {np.mean(z <= 1.0):.2f} | {np.mean(z <= 1.96):.2f} | {np.median(z):.2f} |")
    return "\n".join(lines) + "\n"


def table(recs, rows) -> list[str]:
    lines = ["| scene | explorer | recall (pooled) | precision (pooled) | OSPA (c = 20 mm, mean) | position error "
             "(matched, mean) | class / material right | diameter error (median) | readings (median) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for label, ctrl in rows:
        r = [x for x in recs if x["scene"] == label and x["controller"] == ctrl]
        if not r:
            continue
        m, f, t = (sum(x[k] for x in r) for k in ("matched", "found", "truth"))
        err = [x["mean_error_mm"] for x in r if x["mean_error_mm"] is not None]
        cls = [x["class_right"] for x in r if x["class_right"] is not None]
        mat = [x["material_right"] for x in r if x["material_right"] is not None]
        de = [x["diameter_error_median"] for x in r if x["diameter_error_median"] is not None]
        lines.append(f"| {label} | {ctrl} | {m}/{t} = {m / t:.2f} | {m}/{f} = {(m / f if f else float('nan')):.2f} | "
                     f"{np.mean([x['ospa_mm'] for x in r]):.1f} mm | {np.mean(err) if err else float('nan'):.1f} mm | "
                     f"{np.mean(cls) if cls else float('nan'):.2f} / {np.mean(mat) if mat else float('nan'):.2f} | "
                     f"{100 * np.median(de) if de else float('nan'):.0f} % | {np.median([x['steps'] for x in r]):.0f} |")
    return lines


def atom_error(n: int, seed: int = 0) -> tuple[str, dict]:
    """The dictionary's relative error against the exact field (module docstring)."""
    from electrolocation.estimator import mapping as em
    from electrolocation.models.scene import load_scene
    from electrolocation.twin import map_atoms as ma
    scene = load_scene("large-delrin-fresh").with_amplifier(gain=1.0)
    atoms = ma.dictionary(scene)
    rng = np.random.default_rng(seed)
    ax = np.arange(-0.06, 0.06 + 1e-9, 0.004)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    c = np.column_stack([gx.ravel(), gy.ravel()])
    rows = []
    for k in range(n + n // 4):
        centre = rng.uniform(-0.003, 0.003, 2)
        conductor = bool(rng.integers(2))
        gap = rng.uniform(0.003, 0.020)
        if k < n:
            d = rng.uniform(0.0127, 0.0381)
            obj = ma.sphere_object(scene, d, gap, conductor)
            label = f"sphere {d * 1e3:.1f} mm"
        else:
            d, yaw = ma.CAPSULE_DIAMETER_M, rng.uniform(-np.pi / 2, np.pi / 2)
            obj = ma.capsule_object(scene, d, ma.CAPSULE_ASPECTS[0], gap, yaw, conductor)
            label = "capsule"
        z = ma._signal(scene, obj, centre[None, :] - c)
        peak = np.abs(z).max()
        sigma = 1e-3 * peak
        sd = np.full(len(z), sigma)
        best = None
        for lv, _, amp, yaw0 in em.rank_atoms(atoms, centre, c, z, 1.0 / sd ** 2, top=6):
            fit, chi2, _ = em._solve([em.FoundObject(centre.copy(), lv, amp, yaw_rad=yaw0)], atoms, c, z, sd, np.inf,
                                     (-np.inf, np.inf, -np.inf, np.inf))
            if best is None or chi2 < best[1]:
                best = (fit, chi2)
        o = best[0][0]
        resid = z - em.predict([o], atoms, c, np.inf)
        strong = np.abs(z) > 0.1 * peak
        rel = float(np.sqrt(np.sum(resid[strong] ** 2) / np.sum(z[strong] ** 2)))
        rows.append(dict(label=label, conductor=conductor, gap_mm=gap * 1e3, rel=rel,
                         pos_err_mm=float(np.linalg.norm(o.xy_m - centre) * 1e3),
                         kind=atoms.entries[o.level].kind))
        print(json.dumps(rows[-1]), flush=True)
    sph = np.array([r["rel"] for r in rows if r["label"] != "capsule"])
    cap = np.array([r["rel"] for r in rows if r["label"] == "capsule"])
    allr = np.array([r["rel"] for r in rows])
    stats = dict(median=float(np.median(allr)), p90=float(np.percentile(allr, 90)), max=float(allr.max()))
    md = (f"| objects | relative error: median | 90th percentile | max | position of the fit (median) |\n"
          f"| --- | --- | --- | --- | --- |\n"
          f"| {len(sph)} spheres, 12.7-38.1 mm, gaps 3-20 mm | {np.median(sph):.3f} | {np.percentile(sph, 90):.3f} | "
          f"{sph.max():.3f} | {np.median([r['pos_err_mm'] for r in rows if r['label'] != 'capsule']):.2f} mm |\n"
          f"| {len(cap)} capsules, random yaw, gaps 3-20 mm | {np.median(cap):.3f} | {np.percentile(cap, 90):.3f} | "
          f"{cap.max():.3f} | {np.median([r['pos_err_mm'] for r in rows if r['label'] == 'capsule']):.2f} mm |\n"
          f"| all | {stats['median']:.3f} | {stats['p90']:.3f} | {stats['max']:.3f} | |\n")
    return md, stats


def main(argv=None) -> int:
    from electrolocation.lab.mapping import map_dictionary, plot_map
    from electrolocation.models.scene import load_scene
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="2,3,5,8")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--six-seeds", type=int, default=3, help="runs of global-six-cylinders (0: none)")
    ap.add_argument("--scenes", default="", help="built-in scenes mapped too, comma-separated (e.g. large-steel-fresh)")
    ap.add_argument("--scene-seeds", type=int, default=3, help="runs of each --scenes scene")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--controllers", default="information,raster")
    ap.add_argument("--atom-error", type=int, default=0, help="spheres for the dictionary's error (0: skip)")
    ap.add_argument("--out", default="map-report")
    ap.add_argument("--docs", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    counts = [int(c) for c in args.counts.split(",") if c]
    ctrls = [c for c in args.controllers.split(",") if c]
    t_all = time.perf_counter()
    md = ""
    if args.atom_error:
        amd, stats = atom_error(args.atom_error)
        (out / "atom-error.md").write_text(amd, encoding="utf-8")
        print(amd)
        if args.docs:
            _into_docs("ATOM_ERROR", amd)
    recs = []
    log = (out / "maps.jsonl").open("w", encoding="utf-8")
    jobs = [(f"{n} spheres", n, seed, lambda n=n, seed=seed: map_scene(n, seed)) for n in counts for seed in range(args.seeds)]
    jobs += [("global-six-cylinders", 6, seed, lambda: load_scene("global-six-cylinders")) for seed in range(args.six_seeds)]
    extra = [name for name in args.scenes.split(",") if name]
    jobs += [(name, len(load_scene(name).objects), seed, lambda name=name: load_scene(name))
             for name in extra for seed in range(args.scene_seeds)]
    for label, n, seed, make in jobs:
        scene = make()
        atoms = map_dictionary(scene)
        for ctrl in ctrls:
            rec, res, placed, j = run_one(scene, label, n, seed, ctrl, args.steps, atoms)
            recs.append(rec)
            log.write(json.dumps(rec) + "\n")
            log.flush()
            print(json.dumps(rec), flush=True)
            if args.docs and n == 5 and seed == args.seeds - 1 and label.endswith("spheres"):
                plot_map(res, placed, ROOT / "docs" / f"map-{ctrl}.png",
                         title=f"5 objects, {ctrl}: {j['score']['matched']} of 5 found within 15 mm, "
                               f"{j['score']['found']} reported, {j['steps']} readings")
            if args.docs and label == "global-six-cylinders" and seed == 0 and ctrl == "information":
                plot_map(res, placed, ROOT / "docs" / "map-six-columns.png",
                         title=f"global-six-cylinders: {j['score']['matched']} of 6 found, {j['score']['found']} "
                               f"reported, {j['steps']} readings")
    log.close()
    if recs:
        labels = [f"{n} spheres" for n in counts] + (["global-six-cylinders"] if args.six_seeds else []) + extra
        lines = table(recs, [(lab, c) for lab in labels for c in ctrls])
        pooled = []
        for c in ctrls:
            r = [x for x in recs if x["controller"] == c]
            m, f, t = (sum(x[k] for x in r) for k in ("matched", "found", "truth"))
            pooled.append(f"{c}: recall {m}/{t} = {m / t:.3f}, precision {m}/{f} = {m / f if f else float('nan'):.3f}")
        md = "\n".join(lines) + (f"\n\nPooled over every row: " + "; ".join(pooled) + f". {args.seeds} scenes (seeds) "
                                 f"per sphere count, {args.six_seeds} runs (seeds) of the six-column map; field-model "
                                 f"backend, exact field; at most {args.steps} readings for the explorer, 121 for the "
                                 f"raster; {time.perf_counter() - t_all:.0f} s on a shared 2-core machine.\n")
        cal = calibration_table(recs)
        (out / "map.md").write_text(md + "\n" + cal, encoding="utf-8")
        print(md)
        print(cal)
        if args.docs:
            _into_docs("MAP_TABLE", md)
            _into_docs("SD_CALIBRATION", cal)
    return 0


def _into_docs(marker: str, md: str) -> None:
    doc = ROOT / "docs" / "clutter.md"
    text = doc.read_text(encoding="utf-8")
    a, b = f"<!-- {marker} -->", f"<!-- /{marker} -->"
    if a in text and b in text:
        doc.write_text(text[:text.index(a) + len(a)] + "\n" + md + text[text.index(b):], encoding="utf-8")


if __name__ == "__main__":
    raise SystemExit(main())
