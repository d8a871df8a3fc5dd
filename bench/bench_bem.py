"""Boundary-element benchmark (twin.bem, issue 29's speed targets), each figure beside the Eq. 1 path
(``FieldModel(scene).carriage_signal_v``) measured in the same run.

- set-up (assembly + LU) of a 2,000-panel sphere, the large-steel-fresh target with the tank's
  surface and floor (target <= 10 s);
- ms per reading, direct solves: one pose, and a batch of 1,000 poses (target <= 1 ms);
- the reduced response (twin.bem.BemSolver.reduce, a low-rank form of the solve for the emitters in
  the electrodes' region): its set-up, ms per direct reading (one pose, checked; a batch of 1,000)
  and its error against the full LU solve at random poses with every tip moved by +-1 mm (a
  misaligned rig, off the carriage table); ``--reduced`` runs only the one-object part;
- the carriage table (twin.bem.BemSolver.carriage_table): build time, ms per reading from it, and
  its interpolation error against direct solves at random poses;
- the six-column map (global-six-cylinders, each column floor to surface, open at the two
  insulating planes, rings graded about the electrodes' depth): set-up, table over the workspace,
  then 100,000 readings (target <= 5 s after set-up);
- the FieldModel path (``[field] spheres / shapes = "bem"``, twin.field): readings a second of a
  boundary-element object through ``FieldModel.tips_signal_v`` (the twin's one-pose reading) and
  ``carriage_signal_v`` (a batch of 1,000), each as a ratio to the same scene's Eq. 1 path
  (``model = "dipole"``) in the same run: the 12.7 mm steel sphere (2,000 panels) and the capsule
  mesh (refined to the clearance rule); ``--field-model`` runs only this;
- ``--convergence``: the sphere against the Legendre series by panel count, and the two-plane
  image series by order (the tables of docs/bem.md);
- ``--columns``: the refined column meshes (``column_body(fine_sections=...)``): the map's refused
  poses under the clearance rule for each (no solve), and their self-convergence on the map's brass
  column against a much finer mesh (``--columns-reference`` its sides, fine sides and growth);
  ``--columns-map``: the six-column map with those columns (8,960 panels) against the line dipoles.

    python bench/bench_bem.py [--repeats 3] [--map-step-mm 2] [--sphere-step-mm 2] [--convergence] [--field-model] [--reduced]
    python bench/bench_bem.py --columns [--columns-reference 64 128 1.08]
    python bench/bench_bem.py --columns-map
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
from numpy.polynomial import legendre

from electrolocation.models.scene import load_scene
from electrolocation.twin import bem
from electrolocation.twin.field import FieldModel

TIPS = ("emitter_pos", "emitter_neg", "sensor_a", "sensor_b")


def timed(fn, repeats):
    out, times = None, []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return out, statistics.median(times)


def offsets(scene):
    o = scene.electrodes.offsets_m()
    return np.array([o[k] for k in TIPS])


def carriage_tips(offs, xy):
    return offs[None] + np.c_[xy, np.zeros(len(xy))][:, None]


def direct(solver, offs, k, xy, check=False):
    t = carriage_tips(offs, xy)
    d = solver.perturbation(t[:, 2:4], t[:, 0:2], np.array([k, -k]), check=check)
    return d[:, 0] - d[:, 1]


def series(points, source, centre, a, st, sw, nmax=80):
    """The sphere's Legendre series for a unit point source (as tests/twin/test_bem.py)."""
    r, d = points - centre, source - centre
    rn, dn = np.linalg.norm(r, axis=-1), np.linalg.norm(d, axis=-1)
    cg = np.sum(r * d, axis=-1) / (rn * dn)
    out = 0.0
    for n in range(1, nmax + 1):
        c = np.zeros(n + 1)
        c[n] = 1.0
        out = out + n * (sw - st) / (n * st + (n + 1) * sw) * (a / (dn * rn)) * (a * a / (dn * rn)) ** n * legendre.legval(cg, c)
    return out


def convergence(sw=0.016):
    offs = np.array([[0.0255, 0, -0.05], [-0.0255, 0, -0.05], [0, 0.0255, -0.05], [0, -0.0255, -0.05]])
    xs = np.linspace(-0.04, 0.04, 17)
    gx, gy = np.meshgrid(xs, xs)
    tips = carriage_tips(offs, np.stack([gx.ravel(), gy.ravel()], axis=1))
    print("sphere 3 mm under the tips, free space, against the series: max |error| / peak over a 17 x 17 scan")
    print("| radius | material | panels | panel size / gap | error / peak | set-up s |")
    print("| --- | --- | --- | --- | --- | --- |")
    for a in (0.0127, 0.01905):
        c = np.array([0, 0, -0.053 - a])
        for name, st in (("steel", 1 / 60e-8), ("Delrin", 1e-13)):
            exact = sum(sg * (series(tips[:, 2], tips[:, k], c, a, st, sw) - series(tips[:, 3], tips[:, k], c, a, st, sw))
                        for k, sg in ((0, 1.0), (1, -1.0)))
            for panels in (320, 720, 1280, 2000, 3380, 4500):
                t = time.perf_counter()
                s = bem.BemSolver([bem.sphere_body("s", c, a, st, panels=panels)], sw)
                ts = time.perf_counter() - t
                got = s.perturbation(tips[:, 2:4], tips[:, 0:2], np.array([1.0, -1.0]), check=False)
                err = np.abs(got[:, 0] - got[:, 1] - exact).max() / np.abs(exact).max()
                print(f"| {a * 1e3:.2f} mm | {name} | {s.panels} | {s.panel_size.mean() / 0.003:.2f} | {err * 100:.2f} % | {ts:.2f} |")
    print("\nimage series (surface and floor, D = 160 mm), 2,000-panel large steel sphere and one column: "
          "max change of the readings against order 16, / peak")
    sc = load_scene("large-steel-fresh")
    col = load_scene("global-six-cylinders").objects[4]
    offs = offsets(sc)
    xy = np.random.default_rng(0).uniform(-0.05, 0.05, size=(60, 2))
    for label, body in (("sphere", bem.body_from_object(sc.target, panels=2000)),
                        ("column", bem.body_from_object(col, depth_m=0.16, focus_z_m=-0.05))):
        rows = {}
        pts = xy + (np.array(col.position_m[:2]) + [0.0, 0.04] if label == "column" else 0.0)
        for order in (1, 2, 4, 8, 16):
            s = bem.BemSolver([body], sw, planes=(0.0, -0.16), image_order=order)
            rows[order] = direct(s, offs, 1.0, pts)
        peak = np.abs(rows[16]).max()
        print(label, {o: f"{np.abs(r - rows[16]).max() / peak:.1e}" for o, r in rows.items() if o != 16})


COLUMN_MESHES = (("16 sides, growth 1.1 (the default)", {}), ("16, growth 1.05", dict(growth=1.05)),
                 ("24, growth 1.05", dict(sections=24, growth=1.05)), ("16, fine 32, growth 1.1", dict(fine_sections=32)),
                 ("16, fine 32, growth 1.05 (REFINED_COLUMN)", bem.REFINED_COLUMN),
                 ("16, fine 64, growth 1.05", dict(fine_sections=64, growth=1.05)),
                 ("32, fine 64, growth 1.05", dict(sections=32, fine_sections=64, growth=1.05)))


def columns(reference=(64, 128, 1.08)):
    """The refined columns: the map's refused poses per mesh, and the brass column's convergence."""
    sc = load_scene("global-six-cylinders")
    offs, d, ze = offsets(sc), sc.water_depth_m, -sc.electrodes.depth_m
    step = 0.002
    xs = np.arange(sc.workspace.x_min_m, sc.workspace.x_max_m + step / 2, step)
    ys = np.arange(sc.workspace.y_min_m, sc.workspace.y_max_m + step / 2, step)
    tips = carriage_tips(offs, np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)).reshape(-1, 3)
    print(f"the map's {len(xs)} x {len(ys)} poses at 2 mm, refused by the clearance rule ({bem.MIN_CLEARANCE_RATIO:g} panel sizes)")
    print("| six columns' mesh | panels | refused | a tip inside a column | too near |")
    print("| --- | --- | --- | --- | --- |")
    for label, cfg in COLUMN_MESHES:
        bodies = bem.scene_bodies(sc, column_mesh=cfg)
        cl = bem.Clearance(bodies, bem.MIN_CLEARANCE_RATIO)
        ins = (cl.inside(tips) >= 0).reshape(-1, 4).any(axis=1)
        bad = ~cl.clear_mask(tips).reshape(-1, 4).all(axis=1)
        print(f"| {label} | {sum(len(b.faces) for b in bodies):,} | {bad.mean() * 100:.1f} % | {ins.mean() * 100:.1f} % | "
              f"{(bad & ~ins).mean() * 100:.1f} % |")
    col = next(o for o in sc.objects if o.name == "brass_16mm")
    c, a = np.array(col.position_m[:2]), col.radius_m
    gaps = np.array([1.5, 2.5, 4, 6, 9, 14]) * 1e-3
    # the carriage placed so that sensor a stands at each gap from the surface, in two directions
    t = np.array([offs + np.array([*(c + (a + g) * np.array([np.cos(th), np.sin(th)]) - offs[2, :2]), 0.0])
                  for g in gaps for th in (0.0, 2.0)])

    def read(cfg):
        s = bem.BemSolver([bem.column_body("c", c, a, d, col.conductivity_s_per_m, focus_z_m=ze, **cfg)],
                          sc.water_conductivity_s_per_m, planes=(0.0, -d), clearance_ratio=0.0)
        v = s.perturbation(t[:, 2:4], t[:, 0:2], np.array([1.0, -1.0]), check=False)
        dist, j = s._nearest_panel(t[:, 2])
        return v[:, 0] - v[:, 1], s.panels, (dist / s.panel_size[j])[::2]

    ns, nf, gr = reference
    ref, nref, _ = read(dict(sections=int(ns), fine_sections=int(nf), growth=float(gr)))
    peak = np.abs(ref).max()
    print(f"\nbrass column (15.9 mm), sensor a at a gap from its surface (two directions), both planes: the "
          f"largest difference from a {int(ns)}-sided mesh, {int(nf)} sides near the electrodes, growth {gr:g} "
          f"({nref:,} panels), / the largest reading; (gap / panel size at 1.5 and 4 mm)")
    print("| mesh (panels) | " + " | ".join(f"gap {g * 1e3:g} mm" for g in gaps) + " | gap / size |")
    print("| --- " * (len(gaps) + 2) + "|")
    for label, cfg in COLUMN_MESHES:
        v, n, ratio = read(cfg)
        e = np.abs(v - ref).reshape(len(gaps), 2).max(axis=1) / peak
        print(f"| {label} ({n:,}) | " + " | ".join(f"{x * 100:.2f} %" for x in e) + f" | {ratio[0]:.2f}, {ratio[2]:.2f} |")


def columns_map(step_mm: float = 4.0) -> None:
    """The six-column map with the default and the REFINED_COLUMN columns: set-up, the readings on a
    pose grid by direct (LU) solves, against the line-dipole Eq. 1 path (FieldModel) on the same
    valid poses, and the two meshes against each other where both accept the pose."""
    sc = load_scene("global-six-cylinders")
    fm = FieldModel(sc)
    offs, k = offsets(sc), fm.k
    step = step_mm * 1e-3
    xs = np.arange(sc.workspace.x_min_m, sc.workspace.x_max_m + step / 2, step)
    ys = np.arange(sc.workspace.y_min_m, sc.workspace.y_max_m + step / 2, step)
    xy = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    eq1 = fm.carriage_signal_v(xy)
    out = {}
    for label, mesh in (("default columns", None), ("REFINED_COLUMN", bem.REFINED_COLUMN)):
        t = time.perf_counter()
        solver = bem.scene_solver(sc, column_mesh=mesh)
        setup = time.perf_counter() - t
        ok = solver.clear_mask(carriage_tips(offs, xy).reshape(-1, 3)).reshape(-1, 4).all(axis=1)
        t = time.perf_counter()
        vals = np.full(len(xy), np.nan)
        idx = np.flatnonzero(ok)
        for i in range(0, len(idx), 256):
            vals[idx[i:i + 256]] = direct(solver, offs, k, xy[idx[i:i + 256]])
        solve = time.perf_counter() - t
        peak = np.nanmax(np.abs(vals))
        diff = np.abs(eq1[ok] - vals[ok])
        print(f"global-six-cylinders, {label}: {solver.panels:,} panels, set-up {setup:.0f} s; {len(xs)} x {len(ys)} "
              f"poses at {step_mm:g} mm, {(~ok).mean() * 100:.1f} % refused; {ok.sum()} readings by LU in {solve:.0f} s")
        print(f"  Eq. 1 (line dipoles) against it over its valid poses: median |difference| {np.median(diff) / peak:.1e} "
              f"of the BEM peak, max {diff.max() / peak:.2f}; BEM peak / Eq. 1 peak {peak / np.abs(eq1[ok]).max():.2f}")
        out[label] = (vals, peak)
        del solver
    (a, pa), (b, pb) = out.values()
    both = np.isfinite(a) & np.isfinite(b)
    e = np.abs(a[both] - b[both]) / pb
    print(f"  the two meshes at the {both.sum()} poses both accept: median |difference| {np.median(e):.1e}, max {e.max():.1e} "
          f"of the refined peak")


def field_model_path(repeats: int) -> None:
    """Readings a second through FieldModel for a bem object, against Eq. 1's path in the same run:
    by direct solves (``bem_table=False``) and from the carriage table (built in a fresh cache
    folder, then loaded from it)."""
    import os
    import tempfile
    from dataclasses import replace
    from electrolocation.models.scene import parse_scene
    rng = np.random.default_rng(1)
    print("FieldModel path: readings a second of a boundary-element object, ratio to Eq. 1 (model = \"dipole\")")
    print("| scene, key | panels | path | set-up s | one-pose readings/s (tips_signal_v) | ratio to Eq. 1 | "
          "batched readings/s | ratio to Eq. 1 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    old = os.environ.get("ELECTROLOCATION_CACHE")
    with tempfile.TemporaryDirectory() as cache:
        os.environ["ELECTROLOCATION_CACHE"] = cache
        try:
            for name, key in (("small-steel-fresh", 'spheres = "bem"'), ("capsule-steel-fresh", 'shapes = "bem"')):
                sc = load_scene(name)
                bem_sc = parse_scene(Path(sc.source).read_text(encoding="utf-8").replace('model = "exact"', f'model = "exact"\n{key}', 1), source=sc.source)
                eq1 = FieldModel(replace(sc, field_model="dipole"))
                t = time.perf_counter()
                direct = FieldModel(bem_sc, bem_table=False)
                t_direct = time.perf_counter() - t
                t = time.perf_counter()
                FieldModel(bem_sc)
                t_build = time.perf_counter() - t
                t = time.perf_counter()
                tab = FieldModel(bem_sc)
                t_cached = time.perf_counter() - t
                for fm, label, setup, n_batch in ((direct, "direct", f"{t_direct:.1f}", 1000),
                                                  (tab, "table", f"{t_build:.1f} built, {t_cached:.2f} cached", 100_000)):
                    xy = rng.uniform(-0.04, 0.04, (n_batch, 2))
                    n_one = 20 if label == "direct" else 2000
                    tips = [np.ascontiguousarray(fm._tip_offsets + np.array([*p, 0.0])) for p in xy[:n_one]]
                    for f in (fm, eq1):
                        f.tips_signal_v(tips[0])
                        f.carriage_signal_v(xy[:10])
                    _, one = timed(lambda: [fm.tips_signal_v(t) for t in tips], repeats)
                    _, one_eq1 = timed(lambda: [eq1.tips_signal_v(t) for t in tips], repeats)
                    _, batch = timed(lambda: fm.carriage_signal_v(xy), repeats)
                    _, batch_eq1 = timed(lambda: eq1.carriage_signal_v(xy), repeats)
                    r1, r1e, rb, rbe = n_one / one, n_one / one_eq1, n_batch / batch, n_batch / batch_eq1
                    print(f"| {name}, {key} | {fm.bem_panels} | {label} | {setup} | {r1:,.0f} | 1/{r1e / r1:,.1f} | "
                          f"{rb:,.0f} ({n_batch:,}) | 1/{rbe / rb:,.1f} |")
        finally:
            if old is None:
                os.environ.pop("ELECTROLOCATION_CACHE", None)
            else:
                os.environ["ELECTROLOCATION_CACHE"] = old


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--map-step-mm", type=float, default=2.0)
    ap.add_argument("--sphere-step-mm", type=float, default=2.0)
    ap.add_argument("--convergence", action="store_true")
    ap.add_argument("--field-model", action="store_true", help="only the FieldModel path's readings a second")
    ap.add_argument("--reduced", action="store_true", help="only the one-object part (direct, reduced, table)")
    ap.add_argument("--columns", action="store_true", help="the refined column meshes: refused poses, convergence")
    ap.add_argument("--columns-map", action="store_true", help="the six-column map with refined BEM columns "
                    "against the line dipoles (4 mm poses; minutes)")
    ap.add_argument("--columns-reference", type=float, nargs=3, default=(64, 128, 1.08),
                    metavar=("SIDES", "FINE", "GROWTH"), help="the reference mesh of --columns")
    args = ap.parse_args(argv)
    if args.convergence:
        convergence()
        return
    if args.field_model:
        field_model_path(args.repeats)
        return
    if args.columns:
        columns(args.columns_reference)
        return
    if args.columns_map:
        columns_map()
        return
    rng = np.random.default_rng(0)
    r = args.repeats

    # ---- one 2,000-panel object
    sc = load_scene("large-steel-fresh")
    fm = FieldModel(sc)
    offs, k, d = offsets(sc), fm.k, sc.water_depth_m
    body = bem.body_from_object(sc.target, panels=2000)
    # 2,000 panels put the tips 1.27 panel sizes from this sphere: 0.44 % of the peak (steel, the
    # convergence table), under the 1.5 of the default rule, so the rule is relaxed to 1.25 here
    make = lambda: bem.BemSolver([body], sc.water_conductivity_s_per_m, planes=(0.0, -d), clearance_ratio=1.25)  # noqa: E731
    t = time.perf_counter()
    solver = make()
    first = time.perf_counter() - t
    solver, setup = timed(make, r)
    xy1 = np.array([[0.011, -0.007]])
    fm.carriage_signal_v(xy1)
    _, eq1_one = timed(lambda: fm.carriage_signal_v(xy1), 20)
    _, bem_one = timed(lambda: direct(solver, offs, k, xy1, check=True), 5)
    xyb = rng.uniform(-0.06, 0.06, size=(1000, 2))
    _, eq1_batch = timed(lambda: fm.carriage_signal_v(xyb), 5)
    _, bem_batch = timed(lambda: direct(solver, offs, k, xyb), r)
    print(f"large-steel-fresh target, {solver.panels} panels, surface and floor ({len(solver.images)} image maps)")
    print(f"  set-up (assembly + LU): {setup:.2f} s median (first in this process, numba's cache loaded: {first:.2f} s)")
    print(f"  one reading, direct: {bem_one * 1e3:.2f} ms; Eq. 1 {eq1_one * 1e6:.1f} us; ratio {bem_one / eq1_one:.0f}x")
    print(f"  1,000 readings, direct: {bem_batch / 1e3 * 1e3:.3f} ms a reading; Eq. 1 {eq1_batch / 1e3 * 1e6:.2f} us; "
          f"ratio {bem_batch / eq1_batch:.0f}x")
    # the reduced response: sources in the workspace plus the tips' spread, the tips' plane +- 2 mm
    ze = offs[0, 2]
    lo, hi = np.array([-0.09, -0.09, ze - 0.002]), np.array([0.09, 0.09, ze + 0.002])
    t = time.perf_counter()
    red = solver.reduce(lo, hi)
    red_setup = time.perf_counter() - t
    red_one_t = [offs + np.array([*p, 0.0]) for p in rng.uniform(-0.05, 0.05, (20, 2))]
    one = lambda: [direct(red, t, k, np.zeros((1, 2)), check=True) for t in red_one_t]  # noqa: E731
    lu_one = lambda: [direct(solver, t, k, np.zeros((1, 2)), check=True) for t in red_one_t]  # noqa: E731
    one()
    _, red_one = timed(one, max(r, 5))
    _, lu_one_t = timed(lu_one, max(r, 5))
    red_one, lu_one_t = red_one / len(red_one_t), lu_one_t / len(red_one_t)
    _, red_batch = timed(lambda: direct(red, offs, k, xyb), r)
    jit = rng.uniform(-0.001, 0.001, (300, 4, 3))
    tips = carriage_tips(offs, rng.uniform(-0.06, 0.06, (300, 2))) + jit
    tips = tips[solver.clear_mask(tips.reshape(-1, 3)).reshape(-1, 4).all(axis=1)]
    q = np.array([k, -k])
    full = np.subtract(*solver.perturbation(tips[:, 2:4], tips[:, 0:2], q, check=False).T)
    got = np.subtract(*red.perturbation(tips[:, 2:4], tips[:, 0:2], q, check=False).T)
    rerr = np.abs(got - full) / np.abs(full).max()
    print(f"  reduced response: set-up {red_setup:.2f} s (rank {red.rank}, {red.samples} sample sources, rtol "
          f"{red.rtol:g}); one reading, checked: {red_one * 1e3:.3f} ms, ratio {red_one / eq1_one:.0f}x to Eq. 1 "
          f"(the LU's, same poses: {lu_one_t * 1e3:.2f} ms, {lu_one_t / red_one:.1f}x the reduced)")
    print(f"  1,000 readings, reduced: {red_batch / 1e3 * 1e3:.3f} ms a reading; ratio {red_batch / eq1_batch:.0f}x to Eq. 1")
    print(f"  its error against the full LU solve at {len(tips)} random poses, tips moved +-1 mm: median "
          f"{np.median(rerr):.1e}, max {rerr.max():.1e} of the peak")
    step = args.sphere_step_mm * 1e-3
    xs = np.arange(-0.06, 0.06 + step / 2, step)
    table, build = timed(lambda: solver.carriage_table(offs, k, xs, xs), 1)
    xyr = rng.uniform(-0.06, 0.06, size=(100_000, 2))
    _, tab_read = timed(lambda: table.signal_v(xyr), r)
    _, eq1_read = timed(lambda: fm.carriage_signal_v(xyr), r)
    chk = rng.uniform(-0.059, 0.059, size=(300, 2))
    ref = direct(solver, offs, k, chk)
    peak = np.nanmax(np.abs(table.values_v))
    err = np.abs(table.signal_v(chk) - ref) / peak
    print(f"  carriage table, {len(xs)}^2 poses at {step * 1e3:g} mm: built in {build:.1f} s "
          f"({build / table.values_v.size * 1e3:.2f} ms a pose)")
    print(f"  100,000 readings from it: {tab_read:.3f} s ({tab_read / 1e5 * 1e6:.2f} us a reading); Eq. 1 {eq1_read:.3f} s; "
          f"ratio {tab_read / eq1_read:.2f}x")
    print(f"  its error against direct solves at 300 random poses: median {np.median(err):.1e}, max {err.max():.1e} of the peak")
    if args.reduced:
        return

    # ---- the six-column map
    sc = load_scene("global-six-cylinders")
    fm = FieldModel(sc)
    offs, k, d = offsets(sc), fm.k, sc.water_depth_m
    bodies = [bem.body_from_object(o, depth_m=d, focus_z_m=-sc.electrodes.depth_m) for o in sc.objects]
    solver, setup = timed(lambda: bem.BemSolver(bodies, sc.water_conductivity_s_per_m, planes=(0.0, -d)), 1)
    step = args.map_step_mm * 1e-3
    xs = np.arange(sc.workspace.x_min_m, sc.workspace.x_max_m + step / 2, step)
    ys = np.arange(sc.workspace.y_min_m, sc.workspace.y_max_m + step / 2, step)
    table, build = timed(lambda: solver.carriage_table(offs, k, xs, ys), 1)
    xyr = np.c_[rng.uniform(sc.workspace.x_min_m, sc.workspace.x_max_m, 100_000), rng.uniform(sc.workspace.y_min_m, sc.workspace.y_max_m, 100_000)]
    vals, tab_read = timed(lambda: table.signal_v(xyr), r)
    eq1, eq1_read = timed(lambda: fm.carriage_signal_v(xyr), r)
    valid = np.isfinite(vals)
    chk = xyr[valid][:300]
    ref = direct(solver, offs, k, chk)
    peak = np.nanmax(np.abs(table.values_v))
    err = np.abs(table.signal_v(chk) - ref) / peak
    tips = carriage_tips(offs, np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2))
    inside = (solver.inside(tips.reshape(-1, 3)).reshape(-1, 4) >= 0).any(axis=1).mean()
    print(f"global-six-cylinders: {solver.panels} panels (six columns, floor to surface), {len(solver.images)} image maps")
    print(f"  set-up (assembly + LU): {setup:.2f} s")
    print(f"  carriage table, {len(xs)} x {len(ys)} poses at {step * 1e3:g} mm: built in {build:.1f} s; "
          f"{np.isnan(table.values_v).mean() * 100:.1f} % of the poses put a tip inside a column ({inside * 100:.1f} %) or "
          f"nearer than the clearance rule allows (NaN)")
    print(f"  100,000 readings: {tab_read:.3f} s from the table; Eq. 1 {eq1_read:.3f} s; ratio {tab_read / eq1_read:.2f}x; "
          f"{(~valid).mean() * 100:.1f} % NaN")
    print(f"  table error against direct solves at 300 random valid poses: median {np.median(err):.1e}, "
          f"max {err.max():.1e} of the peak")
    both = valid & np.isfinite(eq1)
    print(f"  Eq. 1 (line dipoles) against the BEM over the valid poses: median |difference| "
          f"{np.median(np.abs(eq1[both] - vals[both])) / peak:.1e} of the BEM peak, BEM peak / Eq. 1 peak "
          f"{peak / np.abs(eq1[both]).max():.2f}")
    print()
    field_model_path(r)


if __name__ == "__main__":
    main()
