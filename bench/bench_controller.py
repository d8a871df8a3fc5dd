"""One min-variance decision at M = 2,500, all particles voting: reference vs exact vs fast.

Also the agreement of the fast method with the exact one on belief states
recorded from real runs (model backend, recorded-style noisy images).

    PYTHONPATH=. python bench/bench_controller.py [--states 40] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from reference_minvar import reference_decision  # noqa: E402

from electrolocation.estimator.controllers import MinVariance  # noqa: E402
from electrolocation.twin.images import model_image
from electrolocation.estimator.loop import LoopConfig, localise  # noqa: E402
from electrolocation.estimator.particles import ParticleFilter  # noqa: E402
from electrolocation.estimator.recorder import HistoryRecorder  # noqa: E402
from electrolocation.twin.model_backend import ModelBackend  # noqa: E402
from electrolocation.models.scene import load_scene  # noqa: E402


def recorded_states(scenes, n_states, m, max_steps=12):
    """At least n_states (image, particles, options) from min-variance runs, scenes in turn."""
    out = []
    s = 100
    while len(out) < n_states:
        for name in scenes:
            scene = load_scene(name)
            s += 1
            rng = np.random.default_rng(s)
            im = model_image(scene, n_readings=10, rng=rng, off_grid="baseline")
            b = ModelBackend(scene, rng, start_xy_m=scene.start_box.sample(rng, 1)[0])
            h = HistoryRecorder()
            localise(b, im, scene.prior_box, MinVariance("fast"), rng, recorder=h,
                     config=LoopConfig(n_particles=m, max_steps=max_steps))
            by = {bl["step"]: bl for bl in h.beliefs}
            out += [(im, by[d["step"]]["particles"], d["options"]) for d in h.decisions]
    return out


def pf_for(im, particles):
    pf = ParticleFilter(im, load_scene("large-delrin-fresh").workspace, np.random.default_rng(0),
                        n_particles=len(particles))
    pf.particles = particles
    return pf


def timed(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        r = fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), r


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--states", type=int, default=40, help="recorded states for the agreement figure")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--reference-repeats", type=int, default=1)
    a = ap.parse_args()
    m = 2500
    states = recorded_states(["large-delrin-fresh", "small-steel-fresh", "large-steel-salt", "small-delrin-salt"],
                             a.states, m)
    im, particles, options = states[len(states) // 2]
    pf = pf_for(im, particles)
    t_ref, (i_ref, _) = timed(lambda: reference_decision(im, particles, options, rail_v=im.rail_v),
                              a.reference_repeats)
    t_exact, d_exact = timed(lambda: MinVariance("exact").choose(pf, options, None), a.repeats)
    t_fast, d_fast = timed(lambda: MinVariance("fast").choose(pf, options, None), max(a.repeats, 20))
    print(f"one decision, M = {m}, 16 options, all particles voting (median):")
    print(f"  reference (bench/reference_minvar.py): {t_ref * 1e3:9.1f} ms   choice {i_ref}")
    print(f"  exact  (electrolocation.estimator.controllers):        {t_exact * 1e3:9.1f} ms   choice {d_exact.index}   "
          f"{t_ref / t_exact:6.1f}x faster than the reference")
    print(f"  fast   (default):                      {t_fast * 1e3:9.1f} ms   choice {d_fast.index}   "
          f"{t_ref / t_fast:6.1f}x faster than the reference, {t_exact / t_fast:.1f}x than exact")
    sel = states[: a.states]
    same = sum(MinVariance("exact").choose(pf_for(i, p), o, None).index ==
               MinVariance("fast").choose(pf_for(i, p), o, None).index for i, p, o in sel)
    print(f"fast vs exact on {len(sel)} recorded belief states (M = {m}): same choice in "
          f"{same}/{len(sel)} = {100 * same / len(sel):.1f} %")


if __name__ == "__main__":
    main()
