"""How far a run's belief is from the posterior of its own readings.

For every trial of a study folder (one seed's ``trials.jsonl`` and ``images/``, as
``bench/bench_accuracy.py`` writes them), the exact posterior of the trial's readings is summed on
a grid around its estimate: x and y in 0.05 mm cells over +/-5 mm, the target's height in 0.25 mm
steps over +/-3 prior sd, under the trial's own image (its gains, refined and with depth layers as
the trial had them) and the plain censored Gaussian likelihood. Printed, per sphere size, the
medians of: the filter's error and spread (sqrt(trace P)), the grid posterior mean's error and its
spread, and the Cramer-Rao bound with the height unknown. A filter that keeps the information of its
readings has the grid's error and spread; docs/estimator.md ("Resample-move") quotes this check
on the adaptive kernel's trials.

    python bench/posterior_check.py STUDY/seed-0 [--arm LABEL] [--limit N]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from electrolocation.estimator.depth import layers_of  # noqa: E402
from electrolocation.estimator.image import GainImages  # noqa: E402
from electrolocation.estimator.particles import log_likelihood  # noqa: E402
from electrolocation.estimator.config import EstimatorConfig  # noqa: E402
from electrolocation.lab.trial import condition_scene, gain_image_path, trial_image  # noqa: E402
from electrolocation.twin.images import load_image  # noqa: E402

HALF_M, CELL_M, DZ_STEP_SD = 5e-3, 0.05e-3, 0.25


def trial_images(folder: Path, r: dict, cache: dict):
    """The images the trial ``r`` weighed its readings with (``lab.trial.trial_image``)."""
    if r.get("depth_sd_mm", 0.0) <= 0:
        raise SystemExit("posterior_check: the trials must carry the target's height (depth_sd_mm)")
    key = (r["condition"], tuple(r["gain_factors"]), r.get("image_step_mm", 0.0), r["depth_sd_mm"])
    if key not in cache:
        scene = condition_scene(r["condition"])
        path = str(folder / "images" / f"{r['condition']}.npz")
        extra = tuple(load_image(gain_image_path(path, f)) for f in r["gain_factors"][1:])
        image = load_image(path)
        if len(r["gain_factors"]) > 1:
            image = GainImages(tuple(scene.amplifier.gain * f for f in r["gain_factors"]), (image, *extra))
        images = trial_image(scene, image, EstimatorConfig(gain_factors=r["gain_factors"],
                                                           image_step_mm=r.get("image_step_mm", 0.0),
                                                           depth_sd_mm=r["depth_sd_mm"]))
        cache[key] = images if isinstance(images, GainImages) else GainImages.single(images)
    return cache[key]


def grid_posterior(r: dict, images: GainImages):
    """(mean (2,) [m], sqrt(trace) of its covariance [m]) of the trial's readings' posterior."""
    sd = r["depth_sd_mm"] * 1e-3
    est = np.array(r["estimate_mm"]) * 1e-3
    g = np.arange(-HALF_M, HALF_M + CELL_M / 2, CELL_M)
    gx, gy = np.meshgrid(est[0] + g, est[1] + g, indexing="ij")
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    dzs = np.arange(-3.0, 3.0 + 1e-9, DZ_STEP_SD) * sd
    lp = -0.5 * (dzs[:, None] / sd) ** 2 + np.zeros((len(dzs), len(pts)))
    for c, z, gain in zip(r["path_mm"], r["readings_v"], r["gains"]):
        im = images.images[int(np.argmin([abs(g_ - gain) for g_ in images.gains]))]
        rel = pts - np.array(c) * 1e-3
        lay = layers_of(im)
        for k, dz in enumerate(dzs):
            ave, var = lay.evaluate(rel, dz)
            lp[k] += log_likelihood(np.array(z), ave, var, rail_v=im.rail_v)
    w = np.exp(lp - lp.max())
    wxy = w.sum(axis=0) / w.sum()
    mean = wxy @ pts
    d = pts - mean
    return mean, float(np.sqrt(np.trace((d * wxy[:, None]).T @ d)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="one seed's study folder (trials.jsonl and images/)")
    ap.add_argument("--arm", default=None, help="only this arm's trials (default: every arm with the height)")
    ap.add_argument("--limit", type=int, default=0, help="at most this many trials (0: all)")
    a = ap.parse_args(argv)
    rows = [json.loads(line) for line in (a.folder / "trials.jsonl").read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r.get("depth_sd_mm", 0) > 0 and (a.arm is None or r.get("arm") == a.arm)
            and r.get("error_mm") is not None and ("imperfections" in r or "rig" in r)]
    if a.limit:
        rows = rows[:a.limit]
    if not rows:
        raise SystemExit(f"posterior_check: no trial with the height in {a.folder}")
    cache, out = {}, []
    for r in rows:
        mean, spread = grid_posterior(r, trial_images(a.folder, r, cache))
        draw = r.get("imperfections", r.get("rig"))          # "rig" in folders made before the rename
        truth = np.array(draw["placement_mm"][:2]) * 1e-3
        out.append((r["condition"].startswith("small"), r["error_mm"], r["spread_mm"],
                    float(np.linalg.norm(mean - truth)) * 1e3, spread * 1e3, r["crb_height_mm"]))
    o = np.array(out, float)
    print(f"{len(o)} trials of {a.folder}; medians [mm]:")
    print("| spheres | trials | filter: error | filter: spread | posterior of the readings: error | its spread "
          "| CRB, height unknown |")
    print("|---|---|---|---|---|---|---|")
    for name, m in (("all", np.ones(len(o), bool)), ("large", o[:, 0] == 0), ("small", o[:, 0] == 1)):
        if m.any():
            print(f"| {name} | {m.sum()} | " + " | ".join(f"{np.median(o[m, i]):.3f}" for i in range(1, 6)) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
