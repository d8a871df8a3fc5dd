"""The estimator's model of an elongated target's yaw against the twin: how far each model is off.

    python bench/yaw_model_report.py [--objects unknown-capsule-steel-fresh,...] [--points 3000] [--seed 0]

For each object (a scene with ``[identify] yaw = true``) at its own yaw, which is not one of the
layers' nodes, it reads the twin (``twin.field.FieldModel`` of the scene, as the twin backend reads
it: the boundary-element solve and its carriage table) at random sensor-frame points, clipped at the
rails as a reading is, and against it:

* ``layers``: the filter's model (``twin.identify_images.nested_yaw_layers``: the solve at 9 yaw
  nodes, the trigonometric interpolant in 2 psi, bilinear on a 1.5 mm grid within the image's
  half-width, 6 mm beyond, then the ellipsoid's dipole);
* ``layers, h <= 1``: the same with the yaw harmonics above the first dropped (the yaw dependence
  of the dipole regime, A(psi) = R A0 R^T linear in cos 2 psi and sin 2 psi, with the solve's near field);
* ``dipole``: the inertia-equivalent ellipsoid's polarisation tensor (the twin's model of the mesh
  without ``[field] shapes = "bem"``), the tensor decomposition's model.

Each row gives the error in units of one reading's noise sd (the amplifier's), median, 95th
percentile and largest, within the image's half-width ("inner") and between it and 90 mm ("outer").
Prints a markdown table.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

OBJECTS = ("unknown-capsule-steel-fresh", "unknown-capsule-delrin-fresh")


def rows_for(name: str, n: int, rng: np.random.Generator) -> list[str]:
    from dataclasses import replace

    from electrolocation.models.scene import load_scene
    from electrolocation.twin.electronics import Electronics
    from electrolocation.twin.field import FieldModel
    from electrolocation.twin.identify_images import nested_yaw_layers, truth_properties
    scene = load_scene(name).as_ideal()
    yaw, _ = truth_properties(scene)
    t0 = time.time()
    lay = nested_yaw_layers(scene)
    t_lay = time.time() - t0
    twin = FieldModel(scene)
    dip = FieldModel(replace(scene, field_shapes="dipole"))
    elec = Electronics(scene.amplifier, scene.electrodes.drive_hz)
    gain, rail, sd = scene.amplifier.gain, scene.amplifier.rail_v, elec.noise_v
    hw = scene.image_grid.half_width_m
    inner = rng.uniform(-hw, hw, (n, 2))
    r = np.sqrt(rng.uniform(hw ** 2, 0.09 ** 2, n))
    a = rng.uniform(0, 2 * np.pi, n)
    outer = np.column_stack([r * np.cos(a), r * np.sin(a)])
    outer = outer[np.max(np.abs(outer), axis=1) > hw]
    out = []
    trunc = replace(lay, coef=lay.coef.copy())
    trunc.coef[3:] = 0.0
    for where, pts in (("inner", inner), ("outer", outer)):
        u = np.full(len(pts), yaw)
        want = np.clip(gain * twin.sensor_frame_signal_v(pts), -rail, rail)
        models = {"layers (9 yaw nodes, the solve)": lay.evaluate(pts, u, 0)[0],
                  "layers, h <= 1 (the tensor's yaw dependence)": trunc.evaluate(pts, u, 0)[0],
                  "dipole (the ellipsoid's tensor)": np.clip(gain * dip.sensor_frame_signal_v(pts), -rail, rail)}
        if where == "outer":           # the truncation is the inner grid's: beyond it the rows would be the layers'
            models.pop("layers, h <= 1 (the tensor's yaw dependence)")
        for label, got in models.items():
            e = np.abs(got - want) / sd
            out.append(f"| {name} | {where} ({len(pts)} points) | {label} | {np.median(e):.3f} | "
                       f"{np.percentile(e, 95):.3f} | {e.max():.2f} |")
    print(f"{name}: yaw {np.degrees(yaw):.2f} deg, layers {t_lay:.0f} s, noise sd {sd:.3f} V")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", default=",".join(OBJECTS))
    ap.add_argument("--points", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    lines = ["| object | where | model | error, median [noise sd] | 95th pct | largest |", "|---|---|---|---|---|---|"]
    for name in [s.strip() for s in args.objects.split(",") if s.strip()]:
        lines += rows_for(name, args.points, rng)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
