"""The paper's Fig. 5 on the exact twin: the eight images, their zero rings and reliable reach
against the paper's 45 mm, and the gain range the paper's statements allow.

    python bench/fig5_exact.py [--out DIR] [--png docs/fig5-exact.png] [--seed 0]

- Records each Table I scene's image on the twin (`electrolocate image SCENE --backend twin`,
  10 readings a point, the scene's 4 mm grid, its noise and imperfections), kept in --out.
- From the noise-free field model on a 0.5 mm grid (`FieldModel.sensor_frame_signal_v`): the
  unclipped peak, the share of the image at the +/-10 V rails (exact, and Eq. 1 at the same
  gain), along the diagonal (where the paper quotes its reach) the zero ring (where the reading
  first changes sign) and the reliable reach (the farthest point with |G s| > 3 sd), the share of
  the 45 mm disc that reads reliably, and the farthest reliable point in any direction.
- The range of the setting-148 gain that VI-A's description of Fig. 5(a)/(b) allows: the small
  Delrin sphere's image reaches +10 V (a +10 V region exists) and its +10 V area is at most half
  of the small steel sphere's ("a much smaller region" than "two relatively large white lobes").
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

from electrolocation.lab.figures import plot_image, plt
from electrolocation.models.scene import load_scene
from electrolocation.twin.field import FieldModel
from electrolocation.twin.images import load_image

# Fig. 5's panels (the caption: (g) large metal, salt; (h) large plastic, salt; VI-B: 5(d) the
# large Delrin sphere in fresh water; VI-A: 5(a)/(b) differ only in the target, 5(e)/(f) the
# order-of-magnitude gain)
PANELS = [("a", "small-steel-fresh"), ("b", "small-delrin-fresh"), ("c", "large-steel-fresh"),
          ("d", "large-delrin-fresh"), ("e", "small-steel-salt"), ("f", "small-delrin-salt"),
          ("g", "large-steel-salt"), ("h", "large-delrin-salt")]
FINE_M = 0.0005
PAPER_REACH_MM = 45.0
# the gains chosen on Eq. 1's images, before the recalibration (for the table's "before")
OLD_GAINS = {"small-steel-fresh": 6e4, "small-delrin-fresh": 6e4, "large-steel-fresh": 5e4, "large-delrin-fresh": 5e4,
             "small-steel-salt": 1e6, "small-delrin-salt": 1e6, "large-steel-salt": 1e5, "large-delrin-salt": 1e5}


def signal_grid(scene, model: str, step_m: float = FINE_M):
    f = FieldModel(scene.with_field(model))
    h = scene.image_grid.half_width_m
    ax = np.arange(-h, h + step_m / 2, step_m)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    s = f.sensor_frame_signal_v(np.column_stack([gx.ravel(), gy.ravel()])).reshape(gx.shape)
    return ax, s


def diagonal(scene, model: str):
    f = FieldModel(scene.with_field(model))
    r = np.arange(0.0005, 0.095, 0.0001)
    return r, f.sensor_frame_signal_v(np.column_stack([r, r]) / math.sqrt(2))


def measures(scene, model: str = "exact", gain: float | None = None) -> dict:
    amp = scene.amplifier
    g = amp.gain if gain is None else float(gain)
    sd = math.hypot(g * amp.input_noise_v, amp.output_noise_v)
    ax, s = signal_grid(scene, model)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    rad = np.hypot(gx, gy)
    ok = np.abs(g * s) > 3 * sd
    r, d = diagonal(scene, model)
    sign = np.sign(d)
    flips = np.nonzero(sign[1:] != sign[:-1])[0]
    rel = np.nonzero(np.abs(g * d) > 3 * sd)[0]
    disc = rad <= PAPER_REACH_MM * 1e-3
    return dict(gain=g, sd=sd, peak_v=float(g * np.abs(s).max()), rail_share=float(np.mean(np.abs(g * s) >= amp.rail_v)),
                zero_mm=float(r[flips[0]] * 1e3) if len(flips) else float("nan"),
                reach_mm=float(r[rel.max()] * 1e3) if len(rel) else 0.0,
                disc_share=float(ok[disc].mean()), farthest_mm=float(rad[ok].max() * 1e3) if ok.any() else 0.0)


def gain_range() -> dict:
    """The setting-148 gain that Fig. 5(a)/(b)'s description allows, on each field model."""
    out = {}
    for model in ("exact", "dipole"):
        _, st = signal_grid(load_scene("small-steel-fresh"), model, 0.00025)
        _, de = signal_grid(load_scene("small-delrin-fresh"), model, 0.00025)
        rail = load_scene("small-steel-fresh").amplifier.rail_v
        lo = rail / de.max()

        def ratio(g):
            return np.mean(g * de >= rail) / np.mean(g * st >= rail)
        a, b = lo, 1e6
        for _ in range(60):
            m = 0.5 * (a + b)
            a, b = (m, b) if ratio(m) < 0.5 else (a, m)
        out[model] = (lo, a)
    return out


def record(name: str, out: Path, seed: int) -> Path:
    path = out / f"{name}-seed{seed}.npz"
    if not path.is_file():
        exe = Path(sys.executable).with_name("electrolocate")
        subprocess.run([str(exe), "image", name, "--out", str(path), "--seed", str(seed), "--backend", "twin",
                        "--no-progress"], check=True, stdout=subprocess.DEVNULL)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/tmp/fig5-exact", help="folder for the recorded images")
    ap.add_argument("--png", default="docs/fig5-exact.png")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    old = OLD_GAINS

    lo_hi = gain_range()
    for model, (lo, hi) in lo_hi.items():
        print(f"Fig. 5(a)/(b) gain range, {model}: {lo:,.0f} <= G <= {hi:,.0f}")

    fig, axes = plt.subplots(2, 4, figsize=(14.5, 7.6), dpi=110, squeeze=False, layout="constrained")
    print("| panel | scene | gain (before) | exact peak, unclipped | at the rails: exact / Eq. 1 | "
          "diagonal zero ring | diagonal reach (> 3 sd) | 45 mm disc reliable | farthest reliable | "
          "recorded: at the rails, farthest cell > 3 own sd |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    art = None
    for ax, (panel, name) in zip(axes.flat, PANELS):
        scene = load_scene(name)
        ex = measures(scene, "exact")
        eq = measures(scene, "dipole")
        img = load_image(record(name, out, a.seed))
        rail = scene.amplifier.rail_v
        at_rail = float(np.mean(np.abs(img.ave_v) >= rail - 1e-3))
        gx, gy = np.meshgrid(img.x_m, img.y_m, indexing="ij")
        rec_ok = np.abs(img.ave_v) > 3 * np.sqrt(img.var_v)
        rec_far = float(np.hypot(gx, gy)[rec_ok].max() * 1e3) if rec_ok.any() else 0.0
        before = old.get(name)
        gtxt = f"{scene.amplifier.gain:,.0f}" + (f" ({before:,.0f})" if before and before != scene.amplifier.gain else "")
        print(f"| 5({panel}) | {name} | {gtxt} | {ex['peak_v']:.1f} V | {100 * ex['rail_share']:.0f} % / "
              f"{100 * eq['rail_share']:.0f} % | {ex['zero_mm']:.1f} mm | {ex['reach_mm']:.1f} mm | "
              f"{100 * ex['disc_share']:.0f} % | {ex['farthest_mm']:.1f} mm | {100 * at_rail:.0f} %, {rec_far:.0f} mm |")
        art = plot_image(ax, img, scene, title=f"({panel}) {name}, gain {scene.amplifier.gain:,.0f}")
        # the noise-free exact model's zero ring (where the reading changes sign) and reliable edge
        axf, s = signal_grid(scene, "exact", 0.001)
        ax.contour(axf * 1e3, axf * 1e3, s.T, levels=[0.0], colors="orange", linewidths=1.0)
        ax.contour(axf * 1e3, axf * 1e3, (np.abs(s) * scene.amplifier.gain / (3 * ex["sd"])).T, levels=[1.0],
                   colors="magenta", linewidths=1.0)
        ax.add_patch(plt.Circle((0, 0), PAPER_REACH_MM, fill=False, color="cyan", lw=1.0, ls=":"))
        if panel != "a":
            ax.set_ylabel("")
    if art is not None:
        fig.colorbar(art, ax=axes, shrink=0.8, label="sensor output [V]")
    fig.suptitle("Fig. 5 on the exact twin (recorded, 10 readings a point, seed %d). Orange: the zero ring; "
                 "magenta: |G s| = 3 sd (the reliable edge), both noise-free; cyan dotted: the paper's 45 mm"
                 % a.seed, fontsize=9)
    Path(a.png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.png)
    print(f"wrote {a.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
