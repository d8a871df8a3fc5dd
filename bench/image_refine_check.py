"""How near the truth an image is between its cells, interpolated with straight lines and refined
with the field model (``twin.images.refined``), when the recording and the model disagree about
where the target is. Not a speed benchmark.

The recording is the model image of the scene with its target 1 or 2 mm higher or lower (a move
sideways leaves a sensor-frame image as it is), taken as if it were the nominal scene's; the truth is the moved scene's own field evaluated
directly at random points within the grid where the reading is in range. Prints the RMS error of
each interpolation [V] per condition and height.

    PYTHONPATH=. python bench/image_refine_check.py [--conditions A,B] [--points 8000]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from electrolocation.models.scene import load_scene  # noqa: E402
from electrolocation.twin.images import SceneModel, model_image, refined  # noqa: E402
from electrolocation.twin.realism import placed  # noqa: E402

MOVES = (1, -1, 2, -2)            # the target higher (+) or lower than the model has it [mm]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--conditions", default="large-delrin-fresh,large-steel-salt,small-steel-fresh,small-delrin-salt")
    ap.add_argument("--points", type=int, default=8000)
    ap.add_argument("--step-mm", type=float, default=1.0, help="the refined image's step (default 1)")
    a = ap.parse_args(argv)
    print(f"RMS error between cells [V], {a.points} points where the reading is in range; refined to {a.step_mm:g} mm")
    print(f"{'condition':20s} {'height [mm]':12s} {'straight lines':>15s} {'refined':>9s} {'ratio':>6s}")
    for name in (c.strip() for c in a.conditions.split(",") if c.strip()):
        scene = load_scene(name)
        half = 0.95 * scene.image_grid.half_width_m
        pts = np.random.default_rng(1).uniform(-half, half, (a.points, 2))
        for move in MOVES:
            moved = placed(scene, (0.0, 0.0, move * 1e-3))
            rec = replace(model_image(moved, off_grid="baseline"), scene_text=scene.to_toml())
            fine = refined(rec, a.step_mm * 1e-3)
            truth = SceneModel(moved)(pts)[0]
            inside = np.abs(truth) < scene.amplifier.rail_v - 0.1
            rms = [float(np.sqrt(np.mean((im.lookup(pts)[0] - truth)[inside] ** 2))) for im in (rec, fine)]
            print(f"{name:20s} {move:+12g} {rms[0]:15.3f} {rms[1]:9.3f} {rms[1] / rms[0]:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
