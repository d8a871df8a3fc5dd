"""One filter step, the numpy filter against the compiled one (``compiled=True``), in the same run.

    python bench/bench_filter.py [--particles 2500] [--states 40] [--repeats 5]

Belief states are recorded from random-action episodes of the single environment (the model image of
the large Delrin sphere, fresh water), with the reading each next update takes. On each state, in
turn, each path runs the loop's step: the update (``ParticleFilter.update``: the image lookup and the
rest), the moments and the resampling, from the same generator state; the CPU time of each part is
the median over states and repeats. The compiled path's parts are timed the same way, and its
update is split into the image lookup (``filter_kernels.lookup_sq``, the image's numbers in one pass)
and the rest; ``--off-grid-table-mm 1`` tabulates the image's off-grid model for both. Printed: the
medians, the ratios numpy / compiled, and the load average at the start and the end.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import time

import numpy as np


def record_states(m: int, n_states: int, table_mm: float = 0.0):
    from electrolocation.lab.gym_env import LocaliseEnv
    env = LocaliseEnv(n_particles=m, belief_bound=False, off_grid_table_mm=table_mm)
    rng = np.random.default_rng(7)
    states, seed = [], 0
    while len(states) < n_states:
        env.reset(seed=seed)
        seed += 1
        done = False
        while not done and len(states) < n_states:
            z = copy.deepcopy(env._backend).measure(1).readings_v      # the reading the next update takes
            states.append((env._pf.particles.copy(), env._pf.log_w.copy(), env._here.copy(), z,
                           copy.deepcopy(env._pf.rng)))
            _, _, te, tr, _ = env.step(rng.uniform(-10, 10, 2))
            done = te or tr
    return env, states


def time_step(pf, state, compiled: bool) -> dict:
    parts, log_w, here, z, rng = state
    pf.compiled = compiled
    pf.particles, pf.log_w, pf.rng = parts.copy(), log_w.copy(), copy.deepcopy(rng)
    if compiled:
        # a generator's first pass into compiled code costs ~50 us more than the next ones (numba's
        # unboxing of a new Generator object); an episode pays it once, on its first step, so the copy
        # made here is passed in once, drawing nothing, before the timing
        from electrolocation.estimator import filter_kernels
        filter_kernels.draw_resampling(pf.rng, False, 0.0, np.empty(0), np.empty((0, 2)))
    out = {}
    t = time.process_time()
    if compiled:
        from electrolocation.estimator import filter_kernels
        filter_kernels.lookup_sq(pf.image, pf.particles[None], here[None])
        out["lookup"] = time.process_time() - t
        pf.particles, pf.log_w = parts.copy(), log_w.copy()
        t = time.process_time()
    pf.update(z, here)
    out["update"] = time.process_time() - t
    t = time.process_time()
    w, _, _ = pf.moments()
    out["moments"] = time.process_time() - t
    t = time.process_time()
    pf.resample(w)
    out["resample"] = time.process_time() - t
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--particles", type=int, default=2500)
    ap.add_argument("--states", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--off-grid-table-mm", type=float, default=0.0,
                    help="> 0: the image's off-grid model tabulated at this step (off_grid_table_mm), both paths")
    a = ap.parse_args()
    print(f"load average at the start: {' '.join(f'{v:.2f}' for v in os.getloadavg())} ({os.cpu_count()} cores)")
    env, states = record_states(a.particles, a.states, a.off_grid_table_mm)
    pf = env._pf
    for s in states[:3]:                        # the compiled loops loaded
        time_step(pf, s, True)
        time_step(pf, s, False)
    got = {False: [], True: []}
    for _ in range(a.repeats):
        for s in states:
            for compiled in (False, True):
                got[compiled].append(time_step(pf, s, compiled))
    med = {c: {k: statistics.median(d[k] for d in got[c]) for k in got[c][0]} for c in got}
    for c in got:
        med[c]["step"] = med[c]["update"] + med[c]["moments"] + med[c]["resample"]
    print(f"M = {a.particles}, {len(states)} recorded belief states x {a.repeats}, off_grid_table_mm = "
          f"{a.off_grid_table_mm:g}, CPU time, median [ms]:")
    print(f"  {'part':30s} {'numpy':>8s} {'compiled':>9s}  numpy / compiled")
    for k, label in (("update", "update (lookup included)"), ("moments", "moments (mean, P)"),
                     ("resample", "resampling (draws included)"), ("step", "the three"),):
        n, c = med[False][k] * 1e3, med[True][k] * 1e3
        print(f"  {label:30s} {n:8.3f} {c:9.3f}  {n / c:5.2f}x")
    look = med[True]["lookup"] * 1e3
    print(f"  of the compiled update, the image lookup (filter_kernels.lookup_sq, the image's numbers): {look:.3f} ms, the rest "
          f"{med[True]['update'] * 1e3 - look:.3f} ms")
    print(f"load average at the end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
