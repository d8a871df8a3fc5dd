"""Gymnasium environment steps per second on the model backend, single and vectorised, with the
cost of each part of a step.

    python bench/bench_env.py [--particles 2500] [--steps 300] [--repeats 5]

Target: >= 500 steps/s single at M = 2,500. Every figure is the median of ``--repeats`` runs of
``--steps`` steps (random actions, seeded; auto-resets included). Measured in the same run:

* reference: the loop itself, ``estimator.loop.localise`` with the random walk on the same
  backend and image, in readings per second (the same filter work without the environment);
* single: ``gymnasium.make`` (its wrappers included) and the bare ``LocaliseEnv``;
* parts: in one single-env run, the time spent in the backend (move and measurement), the filter's
  update, the estimate (mean and P), the resampling, and the observation summary (observation
  dict, histogram, info); the rest is the environment's bookkeeping and Gymnasium's wrappers;
* vectorised: ``AsyncVectorEnv`` with 2 processes (and ``SyncVectorEnv`` with 2, for comparison),
  in environment steps per second summed over the sub-envs;
* what-if: the single env with ``scipy.special.logsumexp`` in ``estimator.particles`` replaced, in
  this process only, by a plain numpy one (same maths, other rounding; the package keeps scipy's).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import numpy as np

import gymnasium as gym

import electrolocation.lab.gym_env  # noqa: F401 - registers the ids
from electrolocation.estimator import particles as particles_module
from electrolocation.estimator.controllers import RandomWalk
from electrolocation.estimator.loop import LoopConfig, localise
from electrolocation.models.scene import load_scene
from electrolocation.twin.images import model_image
from electrolocation.twin.model_backend import ModelBackend

ENV_ID = "electrolocation.lab.gym_env:electrolocation/Localise-v0"
SCENE = "large-delrin-fresh"


def run_steps(env, n_steps: int, seed: int) -> tuple[float, float]:
    """(steps per second of wall time, of this process's CPU time) over ``n_steps`` random
    actions (resets when an episode ends; summed over the sub-envs of a vector env)."""
    env.action_space.seed(seed)
    env.reset(seed=seed)
    t, c = time.perf_counter(), time.process_time()
    for _ in range(n_steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if np.any(term) or np.any(trunc):
            if not hasattr(env, "num_envs"):     # a vector env resets its own sub-envs
                env.reset()
    n = n_steps * getattr(env, "num_envs", 1)
    return n / (time.perf_counter() - t), n / (time.process_time() - c)


def reference_readings_per_s(m: int, n_steps: int, seed: int) -> tuple[float, float]:
    """The loop's own speed: localise with the random walk, readings per second (wall, CPU)."""
    scene, image = load_scene(SCENE), model_image(load_scene(SCENE))
    rng = np.random.default_rng(seed)
    readings, t, c = 0, time.perf_counter(), time.process_time()
    while readings < n_steps:
        b = ModelBackend(scene, rng, start_xy_m=scene.start_box.sample(rng, 1)[0])
        res = localise(b, image, scene.prior_box, RandomWalk(), rng, config=LoopConfig(n_particles=m))
        readings += res.steps
    return readings / (time.perf_counter() - t), readings / (time.process_time() - c)


class Parts:
    """Time spent in each part of a step, by wrapping the live objects' methods."""

    NAMES = ("backend", "update", "estimate", "resample", "observation")

    def __init__(self):
        self.s = dict.fromkeys(self.NAMES, 0.0)

    def wrap(self, obj, attr, part):
        fn = getattr(obj, attr)
        if getattr(fn, "_bench_part", None):
            return

        @functools.wraps(fn)
        def timed(*a, **kw):
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                self.s[part] += time.perf_counter() - t
        timed._bench_part = part
        setattr(obj, attr, timed)

    def instrument(self, u):
        for attr in ("move_to", "measure"):
            self.wrap(u._backend, attr, "backend")
        self.wrap(u._pf, "update", "update")
        self.wrap(u._pf, "mean", "estimate")
        self.wrap(u._pf, "cov", "estimate")
        self.wrap(u._pf, "resample", "resample")
        self.wrap(u, "_obs", "observation")
        self.wrap(u, "_make_info", "observation")


def parts_run(m: int, n_steps: int, seed: int) -> tuple[float, dict]:
    env = gym.make(ENV_ID, n_particles=m)
    u = env.unwrapped
    parts = Parts()
    env.action_space.seed(seed)
    env.reset(seed=seed)
    parts.instrument(u)
    parts.s = dict.fromkeys(Parts.NAMES, 0.0)
    total = 0.0
    for _ in range(n_steps):
        t = time.perf_counter()
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        total += time.perf_counter() - t
        if term or trunc:
            env.reset()
            parts.instrument(u)
    env.close()
    per_step = {k: v / n_steps for k, v in parts.s.items()}
    per_step["rest"] = total / n_steps - sum(per_step.values())
    return total / n_steps, per_step


def numpy_logsumexp(a, axis=None, b=None, keepdims=False, return_sign=False):
    """The plain max-shifted logsumexp (1-D use in the filter); -inf for an all -inf input."""
    a = np.asarray(a, float)
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    out = np.log(np.sum(np.exp(a - m), axis=axis, keepdims=True)) + m
    return out if keepdims else np.squeeze(out, axis=axis) if axis is not None else out.reshape(())[()]


def median_of(fn, repeats) -> tuple[float, float]:
    """Medians of the (wall, CPU) rates of ``repeats`` runs."""
    vals = [fn(i) for i in range(repeats)]
    return statistics.median(v[0] for v in vals), statistics.median(v[1] for v in vals)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--particles", type=int, default=2500)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    m, n, r = a.particles, a.steps, a.repeats
    print(f"M = {m}, {n} steps per run, median of {r} runs, model backend, scene {SCENE}, random actions")
    print("rates per second of wall time, and (in brackets) of this process's CPU time: on a shared machine the "
          "second is what the code costs, the first what it got")
    ref, ref_cpu = median_of(lambda i: reference_readings_per_s(m, n, 100 + i), r)
    wrapped, wrapped_cpu = median_of(lambda i: run_steps(gym.make(ENV_ID, n_particles=m), n, 200 + i), r)
    bare, bare_cpu = median_of(lambda i: run_steps(gym.make(ENV_ID, n_particles=m).unwrapped, n, 300 + i), r)
    print(f"reference  localise (random walk)      {ref:8.0f} readings/s ({ref_cpu:.0f})")
    print(f"single     gymnasium.make              {wrapped:8.0f} steps/s    ({wrapped_cpu:.0f})   "
          f"{wrapped / ref:.2f} x the reference ({wrapped_cpu / ref_cpu:.2f})")
    print(f"single     LocaliseEnv (no wrappers)   {bare:8.0f} steps/s    ({bare_cpu:.0f})   "
          f"{bare / ref:.2f} x the reference ({bare_cpu / ref_cpu:.2f})")
    runs = [parts_run(m, n, 400 + i) for i in range(r)]
    step_s = statistics.median(t for t, _ in runs)
    print(f"parts of a step (median over runs; a step took {step_s * 1e3:.2f} ms with the timers on):")
    for k in (*Parts.NAMES, "rest"):
        v = statistics.median(p[k] for _, p in runs)
        print(f"  {k:12s} {v * 1e3:7.3f} ms  {100 * v / step_s:5.1f} %")
    for kind, cls in (("async", gym.vector.AsyncVectorEnv), ("sync", gym.vector.SyncVectorEnv)):
        def vec_run(i, cls=cls):
            fns = [functools.partial(gym.make, ENV_ID, n_particles=m) for _ in range(2)]
            v = cls(fns)
            try:
                return run_steps(v, n // 2, 500 + i)
            finally:
                v.close()
        vs, _ = median_of(vec_run, r)
        label = "AsyncVectorEnv, 2 processes" if kind == "async" else "SyncVectorEnv, 2 envs, 1 process"
        print(f"vectorised {label:33s} {vs:6.0f} steps/s   {vs / wrapped:.2f} x single (wall)")
    saved = particles_module.logsumexp
    particles_module.logsumexp = numpy_logsumexp
    try:
        fast, fast_cpu = median_of(lambda i: run_steps(gym.make(ENV_ID, n_particles=m), n, 200 + i), r)
    finally:
        particles_module.logsumexp = saved
    print(f"what-if    numpy logsumexp in the filter {fast:6.0f} steps/s    ({fast_cpu:.0f})   "
          f"{fast / wrapped:.2f} x single ({fast_cpu / wrapped_cpu:.2f})")
    print(f"target >= 500 steps/s single: {'met' if wrapped >= 500 else 'not met'} ({wrapped:.0f})")


if __name__ == "__main__":
    main()
