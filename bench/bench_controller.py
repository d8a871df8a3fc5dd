"""One decision at M = 2,500, all particles: min-variance (reference vs exact vs fast) and
info-gain (exact vs fast; the 16 positions alone, and x 2 gains as gain switching has them).

Also the agreement of each fast method with its exact one on belief states recorded from real
runs (model backend, recorded-style noisy images): min-variance states from min-variance runs,
info-gain states from info-gain runs (the precise profile's jitter and stop), with and without
gain switching.

One BLAS thread unless told otherwise (set before numpy loads): on the shared 2-core machine
BLAS threads oversubscribe the cores and make every matrix product slower and noisy.

    PYTHONPATH=. python bench/bench_controller.py [--states 40] [--repeats 5]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from reference_minvar import reference_decision  # noqa: E402

from electrolocation.estimator.controllers import InfoGain, MinVariance  # noqa: E402
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.loop import localise  # noqa: E402
from electrolocation.estimator.particles import ParticleFilter  # noqa: E402
from electrolocation.estimator.recorder import HistoryRecorder  # noqa: E402
from electrolocation.models.scene import load_scene  # noqa: E402
from electrolocation.twin.images import model_gain_images, model_image  # noqa: E402
from electrolocation.twin.model_backend import ModelBackend  # noqa: E402

SCENES = ["large-delrin-fresh", "small-steel-fresh", "large-steel-salt", "small-delrin-salt"]


def recorded_states(scenes, n_states, m, max_steps=12, controller=None, gains=False, config=None):
    """At least n_states (image, particles, options, option images or None) from runs of
    ``controller`` (default min-variance), scenes in turn."""
    out = []
    s = 100 if controller is None else 300 + 50 * gains
    controller = controller or MinVariance("fast")
    config = config or EstimatorConfig(n_particles=m, max_steps=max_steps)
    while len(out) < n_states:
        for name in scenes:
            scene = load_scene(name)
            s += 1
            rng = np.random.default_rng(s)
            if gains:
                g = scene.amplifier.gain
                im = model_gain_images(scene, (g, g / 10), n_readings=10, rng=rng, off_grid="baseline")
            else:
                im = model_image(scene, n_readings=10, rng=rng, off_grid="baseline")
            b = ModelBackend(scene, rng, start_xy_m=scene.start_box.sample(rng, 1)[0])
            h = HistoryRecorder()
            localise(b, im, scene.prior_box, controller, rng, recorder=h, config=config)
            by = {bl["step"]: bl for bl in h.beliefs}
            for d in h.decisions:
                images = None
                if gains:
                    n_pos = len(d["options"]) // 2
                    images = [im.images[k // n_pos] for k in range(len(d["options"]))]
                out.append((im.images[0] if gains else im, by[d["step"]]["particles"], d["options"], images))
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


def agreement(states, make):
    same = sum(make("exact").choose(pf_for(i, p), o, None, g).index == make("fast").choose(pf_for(i, p), o, None, g).index
               for i, p, o, g in states)
    return same, len(states)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--states", type=int, default=40, help="recorded states for each agreement figure")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--reference-repeats", type=int, default=1)
    a = ap.parse_args()
    m = 2500
    states = recorded_states(SCENES, a.states, m)
    im, particles, options, _ = states[len(states) // 2]
    pf = pf_for(im, particles)
    t_ref, (i_ref, _) = timed(lambda: reference_decision(im, particles, options, rail_v=im.rail_v),
                              a.reference_repeats)
    t_exact, d_exact = timed(lambda: MinVariance("exact").choose(pf, options, None), a.repeats)
    t_fast, d_fast = timed(lambda: MinVariance("fast").choose(pf, options, None), max(a.repeats, 20))
    print(f"one decision, M = {m}, 16 options, all particles voting (median; BLAS threads "
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}):")
    print(f"  min-variance reference (bench/reference_minvar.py): {t_ref * 1e3:9.1f} ms   choice {i_ref}")
    print(f"  min-variance exact:                                 {t_exact * 1e3:9.1f} ms   choice {d_exact.index}   "
          f"{t_ref / t_exact:6.1f}x faster than the reference")
    print(f"  min-variance fast (default):                        {t_fast * 1e3:9.1f} ms   choice {d_fast.index}   "
          f"{t_ref / t_fast:6.1f}x faster than the reference, {t_exact / t_fast:.1f}x than exact")
    # info-gain on the same belief: 16 positions, and the 16 positions at two gains (gain switching)
    scene = load_scene("large-delrin-fresh")
    low = model_image(scene.with_amplifier(gain=scene.amplifier.gain / 10), n_readings=10,
                      rng=np.random.default_rng(1), off_grid="baseline")
    both, both_images = np.vstack([options, options]), [im] * len(options) + [low] * len(options)
    for label, opts, images in (("16 options", options, None), ("32 options (x 2 gains)", both, both_images)):
        t_ie, d_ie = timed(lambda: InfoGain("exact").choose(pf, opts, None, images), a.repeats)
        t_if, d_if = timed(lambda: InfoGain("fast").choose(pf, opts, None, images), max(a.repeats, 20))
        print(f"  info-gain exact, {label:23s}: {t_ie * 1e3:9.1f} ms   choice {d_ie.index}")
        print(f"  info-gain fast,  {label:23s}: {t_if * 1e3:9.1f} ms   choice {d_if.index}   "
              f"{t_ie / t_if:.1f}x than exact, {t_if / t_fast:.2f}x min-variance fast (target <= 50 ms)")
    # the same with the target's height in the belief (estimator.depth): each particle looked up in
    # the two image layers around its height; then with the images refined to 1 mm as well
    # (twin.images.refined, the precise profile's): the same lookups on a 16x larger table
    from electrolocation.estimator.depth import DepthFilter
    from electrolocation.twin.images import refined, with_depth_layers
    for label, prepare in (("height in belief", lambda x: x),
                           ("height, 1 mm image (the precise profile)", lambda x: refined(x, 1e-3))):
        im_d, low_d = (with_depth_layers(prepare(x), 1e-3) for x in (im, low))
        pf_d = DepthFilter(im_d, scene.workspace, np.random.default_rng(0), depth_sd_m=1e-3, n_particles=len(particles))
        pf_d.particles = particles
        t_id, d_id = timed(lambda: InfoGain("fast").choose(pf_d, both, None, [im_d] * len(options) + [low_d] * len(options)),
                           max(a.repeats, 20))
        print(f"  info-gain fast,  32 options, {label}: {t_id * 1e3:9.1f} ms   choice {d_id.index}   "
              f"(target <= 50 ms)")
    sel = states[: a.states]
    same, n = agreement(sel, MinVariance)
    print(f"min-variance fast vs exact on {n} recorded belief states (M = {m}): same choice in "
          f"{same}/{n} = {100 * same / n:.1f} %")
    cfg = EstimatorConfig(n_particles=m, max_steps=12, jitter="adaptive", stop_rule="unimodal", stop_spread_mm=1.5)
    for gains in (False, True):
        st = recorded_states(SCENES, a.states, m, controller=InfoGain("fast"), gains=gains, config=cfg)[: a.states]
        same, n = agreement(st, InfoGain)
        print(f"info-gain fast vs exact on {n} recorded belief states ({'x 2 gains' if gains else 'one gain'}, "
              f"M = {m}): same choice in {same}/{n} = {100 * same / n:.1f} % (target >= 97 %)")


if __name__ == "__main__":
    main()
