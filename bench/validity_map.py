"""Where Eq. 1 holds: its error against the exact sphere series, over the sphere's size and its gap
under the electrodes, with the paper's scenes marked; and the convergence tables of docs/physics.md.

    PYTHONPATH=. python bench/validity_map.py [--out docs/physics-validity.png] [--tables]

The rig is the paper's (tips 51 mm apart in a cross, fresh water), in free space: the map is about
the object model, not the tank. For each sphere radius a and gap g (from the sphere's top to the
electrodes' plane), the image is taken on the sensor-frame grid +/-(a + 50) mm at 2 mm, and Eq. 1's
error is |eq1 - exact| / |exact| over the cells where the exact reading exceeds a tenth of its
peak: the map shows the median, and the contours the median and the maximum. Steel (a conductor)
and Delrin (an insulator) in two panels. ``--tables`` prints the series' and the reflections'
convergence tables (docs/physics.md) instead.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from electrolocation.models.scene import SceneObject, load_scene
from electrolocation.twin import field, sphere
from electrolocation.twin.field import FieldModel

RADII_MM = np.geomspace(2.0, 30.0, 14)
GAPS_MM = np.geomspace(1.0, 80.0, 15)
PAPER = {"38.1 mm spheres": (19.05, 3.0), "12.7 mm spheres": (6.35, 3.0)}


def eq1_error(base, material_s_per_m: float, a_mm: float, gap_mm: float) -> tuple[float, float, float]:
    """(median, max) relative error of Eq. 1 where the exact reading exceeds 10 % of its peak, and
    the peak ratio exact / Eq. 1."""
    a = a_mm * 1e-3
    z = -base.electrodes.depth_m - gap_mm * 1e-3 - a
    obj = SceneObject(name="target", shape="sphere", position_m=(0.0, 0.0, z), radius_m=a,
                      conductivity_s_per_m=material_s_per_m)
    sc = replace(base, objects=(obj,), boundary_images=False, water_depth_m=max(base.water_depth_m, -z + a + 0.01))
    half = a + 0.05
    ax = np.arange(-half, half + 1e-9, 0.002)
    rel = np.array([[x, y] for x in ax for y in ax])
    exact = FieldModel(replace(sc, field_model="exact")).sensor_frame_signal_v(rel)
    eq1 = FieldModel(replace(sc, field_model="dipole")).sensor_frame_signal_v(rel)
    big = np.abs(exact) > 0.1 * np.max(np.abs(exact))
    err = np.abs(eq1[big] - exact[big]) / np.abs(exact[big])
    return float(np.median(err)), float(np.max(err)), float(np.max(np.abs(exact)) / np.max(np.abs(eq1)))


def validity_map(out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    base = load_scene("large-steel-fresh")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), sharey=True, constrained_layout=True)
    for axis, (label, sigma) in zip(axes, (("steel (conductor)", 1 / 60e-8), ("Delrin (insulator)", 1e-13))):
        med = np.zeros((len(GAPS_MM), len(RADII_MM)))
        mx = np.zeros_like(med)
        for i, g in enumerate(GAPS_MM):
            for j, a in enumerate(RADII_MM):
                med[i, j], mx[i, j], _ = eq1_error(base, sigma, a, g)
        pc = axis.pcolormesh(RADII_MM * 2, GAPS_MM, np.log10(np.maximum(med, 1e-4)), shading="gouraud",
                             cmap="viridis", vmin=-4, vmax=0.3)
        cs = axis.contour(RADII_MM * 2, GAPS_MM, med, levels=[0.01, 0.03, 0.1, 0.3, 1.0], colors="w", linewidths=1)
        axis.clabel(cs, fmt=lambda v: f"{v:.0%}", fontsize=8)
        cs2 = axis.contour(RADII_MM * 2, GAPS_MM, mx, levels=[0.1, 1.0], colors="r", linestyles="--", linewidths=1)
        axis.clabel(cs2, fmt=lambda v: f"max {v:.0%}", fontsize=8)
        for name, (a, g) in PAPER.items():
            axis.plot(2 * a, g, "o", mfc="none", mec="orange", mew=2, ms=9)
            axis.annotate(name, (2 * a, g), xytext=(6, 6), textcoords="offset points", color="orange", fontsize=9)
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xlabel("sphere diameter [mm]")
        axis.set_title(f"Eq. 1's error, {label}")
    axes[0].set_ylabel("gap: sphere top to the electrodes' plane [mm]")
    fig.colorbar(pc, ax=axes, label="log10 median |Eq.1 - exact| / |exact| (reading > 10 % of peak)")
    fig.suptitle("Where Eq. 1 holds (free space, the paper's electrode cross, 51 mm): white the median, "
                 "red dashed the maximum", fontsize=10)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")
    for name, (a, g) in PAPER.items():
        for label, sigma in (("steel", 1 / 60e-8), ("Delrin", 1e-13)):
            m, x, r = eq1_error(base, sigma, a, g)
            print(f"{name}, {label}, gap {g:g} mm: median {m:.1%}, max {x:.0%}, exact/Eq.1 peak {r:.2f}")


def tables() -> None:
    coef_ins = sphere.coefficients(0.0, 1.0, 0.019)
    print("| x = a^2/(d rho) | where | terms N | tail bound / Eq. 1 term | measured error / Eq. 1 term |")
    print("| --- | --- | --- | --- | --- |")
    a, c = 0.019, np.zeros(3)
    for x, where in ((1e-3, "a pebble 0.1 m away"), (0.05, "the 38.1 mm sphere, 80 mm off"),
                     (0.3, "the 12.7 mm sphere under a tip"), (0.5, ""), (0.746, "the 38.1 mm sphere under a tip"),
                     (0.9, ""), (0.98, "X_MAX")):
        d = a / np.sqrt(x)                 # d = rho = a / sqrt(x)
        src, pts = np.array([[0, 0, d]]), np.array([[d * np.sin(1.0), 0, d * np.cos(1.0)]])
        got = sphere.perturbation(1.0, c, a, coef_ins, src, np.ones(1), pts)[0]
        full = sphere.perturbation(1.0, c, a, coef_ins, src, np.ones(1), pts, rel_tol=1e-16)[0]
        n = int(sphere.series_order(x, coef_ins))
        dip = sphere.c_star(coef_ins) * a ** 3 / d ** 4
        print(f"| {x:g} | {where} | {n} | {x ** n / (1 - x):.1e} | {abs(got - full) / dip:.1e} |")
    print()
    print("| scene | Eq. 1's term, reflections | multipoles, reflections | worst change against 512 / 8, of the peak |")
    print("| --- | --- | --- | --- |")
    for name in ("large-steel-fresh", "small-delrin-fresh"):
        sc = replace(load_scene(name), field_model="exact")
        grid = np.array([[x, y] for x in np.linspace(-0.04, 0.04, 9) for y in np.linspace(-0.04, 0.04, 9)])
        saved = field.DIPOLE_REFLECTIONS, field.MULTIPOLE_REFLECTIONS

        def signal(r1, r2):
            field.DIPOLE_REFLECTIONS, field.MULTIPOLE_REFLECTIONS = r1, r2
            return FieldModel(sc).sensor_frame_signal_v(grid)

        ref = signal(512, 8)
        peak = np.max(np.abs(ref))
        for r1, r2 in ((1, 1), (16, 1), (64, 2), (128, 2), (128, 4), (256, 4), (128, 6)):
            print(f"| {name} | {r1} | {r2} | {np.max(np.abs(signal(r1, r2) - ref)) / peak:.1e} |")
        field.DIPOLE_REFLECTIONS, field.MULTIPOLE_REFLECTIONS = saved


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/physics-validity.png"))
    ap.add_argument("--tables", action="store_true", help="print the convergence tables instead of the map")
    args = ap.parse_args(argv)
    if args.tables:
        tables()
    else:
        validity_map(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
