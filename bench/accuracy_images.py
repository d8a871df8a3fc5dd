"""The precise profile with a noise-free model image against simulated recordings of the same
scene (``model_image(n_readings=N)``: N readings a cell, no robot), on the same starts and
per-trial seeds: how much of the error, and of error/CRB, comes from the image's own noise. On
the ideal twin the model image is the field the readings come from; on the default twin it lacks
the rig's imperfections, which a recording through the backend (``bench/bench_accuracy.py``)
carries. Not a speed benchmark.

    PYTHONPATH=. python bench/accuracy_images.py [--trials 50] [--images model,record10] [--ideal]
        [--conditions A,B] [--workers 2]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import concurrent.futures as cf  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from electrolocation.lab.experiments import TABLE1_CONDITIONS  # noqa: E402
from electrolocation.lab.profiles import load_profile  # noqa: E402
from electrolocation.lab.trial import TrialSpec, run_spec  # noqa: E402
from electrolocation.models.scene import load_scene  # noqa: E402
from electrolocation.twin.images import model_image, scene_at_gain  # noqa: E402


def trial(job):
    cond, i, kind, ideal = job
    pr = load_profile("precise")[0]
    scene = load_scene(cond)
    scene = scene.as_ideal() if ideal else scene
    g = scene.amplifier.gain
    if kind == "model":
        ims = [model_image(scene_at_gain(scene, f * g)) for f in pr.gain_factors]
    else:
        n = int(kind.removeprefix("record"))
        ims = [model_image(scene_at_gain(scene, f * g), n_readings=n,
                           rng=np.random.default_rng([i, 9, k])) for k, f in enumerate(pr.gain_factors)]
    start = tuple(float(v) * 1e3 for v in scene.start_box.sample(np.random.default_rng([i, 7]), 1)[0])
    spec = TrialSpec(condition=cond, start_index=i, start_mm=start, seed=(i, 3), backend="model", config=pr,
                     scene_obj=scene, image_obj=ims[0], gain_images=tuple(ims[1:]))
    r = run_spec(spec)
    return r["error_mm"], r["crb_mm"], r.get("crb_height_mm"), r["steps"], r["success"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=50, help="starts per condition")
    ap.add_argument("--images", default="model,record10", help="model and/or recordN (N readings a cell)")
    ap.add_argument("--conditions", default=",".join(TABLE1_CONDITIONS))
    ap.add_argument("--ideal", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    conds = [c.strip() for c in a.conditions.split(",") if c.strip()]
    kinds = [k.strip() for k in a.images.split(",") if k.strip()]
    for k in kinds:
        if k != "model" and not (k.startswith("record") and k.removeprefix("record").isdigit()
                                 and int(k.removeprefix("record")) >= 2):
            raise SystemExit(f"accuracy_images: --images: {k!r} is neither 'model' nor recordN with N >= 2")
    print(f"--profile precise, {len(conds)} condition(s) x {a.trials} starts, {'ideal' if a.ideal else 'default'} "
          f"twin, field-model backend")
    with cf.ProcessPoolExecutor(a.workers) as ex:
        for kind in kinds:
            res = list(ex.map(trial, [(c, i, kind, a.ideal) for c in conds for i in range(a.trials)]))
            e, c, h, s, ok = (np.array([r[j] for r in res], float) for j in range(5))
            print(f"  {kind:9s} median error {np.median(e):.3f} mm, error/CRB {np.median(e / c):.2f} "
                  f"({np.median(e / h):.2f} with the height unknown), median CRB {np.median(c):.3f} mm, "
                  f"median steps {np.median(s):.1f}, failures {int(np.sum(ok == 0))}/{len(res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
