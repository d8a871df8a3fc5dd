"""Gymnasium environment steps per second on the model backend, single and vectorised, with the
cost of each part of a step.

    python bench/bench_env.py [--particles 2500] [--steps 300] [--repeats 5]

Target: >= 500 steps/s single at M = 2,500. Every figure is the median of ``--repeats`` runs of
``--steps`` steps (random actions, seeded; auto-resets included). Measured in the same run:

* reference: the loop itself, ``estimator.loop.localise`` with the random walk on the same
  backend and image, in readings per second (the same filter work without the environment);
* single: ``gymnasium.make`` (its wrappers included) and the bare ``LocaliseEnv``;
* parts: in one single-env run, the time spent in the backend (move and measurement), the filter's
  update, the estimate (mean and P), the resampling, the observation summary (observation
  dict, histogram, info), and the Cramer-Rao bookkeeping (``info["crb_mm"]`` each step, and
  ``crb_belief_mm`` over the final belief at an episode's end); the rest is the environment's
  bookkeeping and Gymnasium's wrappers. A part called inside another (the update's own P, for
  its kernel bandwidth) counts in the outer one, so the parts add up to the step;
* vectorised: ``AsyncVectorEnv`` with 2 processes (and ``SyncVectorEnv`` with 2, for comparison),
  in environment steps per second summed over the sub-envs;
* compiled parts: the compiled single env's step split by exclusive CPU timers (:func:`compiled_parts`),
  without and with the off-grid table;
* what-if: the single env with ``belief_bound=False`` (no ``crb_belief_mm`` at an episode's end, as
  ``examples/train_cem.py`` trains);
* compiled: the single env on the compiled filter (``compiled=True``, ``estimator.filter_kernels``), with
  and without the final bound, against the numpy filter's single env above (the reference);
* batched: ``BatchLocaliseEnv`` (``lab.gym_vector``) of ``--batch`` (64) episodes at M and at M = 500,
  in environment steps per second summed over the episodes, against the single env;
* table: the kinds ending ``-table`` (and ``table-no-belief-bound``, the numpy filter) with the image's
  off-grid model tabulated at 1 mm (``off_grid_table_mm``, ``estimator.image.OffGridTable``).

``--kinds single,compiled,...`` runs only those kinds (the reference, ``single``, always runs). The load
average is printed at the start and the end: on a shared machine the ratios are the figures.
Targets (issue 33): >= 5,000 steps/s single at M = 2,500; >= 20,000 steps/s batched with 64 episodes.

``--pair-with CHECKOUT`` measures a change instead: two worker processes, one importing this
checkout's package and one another checkout's (a git worktree of the code before, say), take turns
at blocks of 200 steps of ``gymnasium.make`` with random actions (the same seeds), ``--pairs`` blocks
each, and the median of the per-pair ratios is printed. On a shared machine whose speed moves by more
than a change within minutes, the pairs are the change's figure; single runs are not.

    python bench/bench_env.py --pair-with ../old-checkout [--pairs 16] [--no-belief-bound]
"""

from __future__ import annotations

import argparse
import functools
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import gymnasium as gym

import electrolocation.lab.gym_env  # noqa: F401 - registers the ids
from electrolocation.estimator import likelihood as likelihood_module
from electrolocation.estimator.controllers import RandomWalk
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.loop import localise
from electrolocation.models.scene import load_scene
from electrolocation.twin.images import model_image
from electrolocation.twin.model_backend import ModelBackend

ENV_ID = "electrolocation.lab.gym_env:electrolocation/Localise-v0"
TABLE_MM = 1.0          # the tabulated off-grid model's step (off_grid_table_mm) of the "-table" kinds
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
        res = localise(b, image, scene.prior_box, RandomWalk(), rng, config=EstimatorConfig(n_particles=m))
        readings += res.steps
    return readings / (time.perf_counter() - t), readings / (time.process_time() - c)


class Parts:
    """Time spent in each part of a step, by wrapping the live objects' methods; a timed call
    inside another timed call counts in the outer one only."""

    NAMES = ("backend", "update", "estimate", "resample", "observation", "crb")

    def __init__(self):
        self.s = dict.fromkeys(self.NAMES, 0.0)
        self.active = False

    def wrap(self, obj, attr, part):
        fn = getattr(obj, attr)
        if getattr(fn, "_bench_part", None):
            return

        @functools.wraps(fn)
        def timed(*a, **kw):
            if self.active:
                return fn(*a, **kw)
            self.active, t = True, time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                self.s[part] += time.perf_counter() - t
                self.active = False
        timed._bench_part = part
        setattr(obj, attr, timed)

    def instrument(self, u):
        for attr in ("move_to", "measure"):
            self.wrap(u._backend, attr, "backend")
        self.wrap(u._pf, "update", "update")
        self.wrap(u._pf, "mean", "estimate")
        self.wrap(u._pf, "cov", "estimate")
        self.wrap(u._pf, "moments", "estimate")
        self.wrap(u._pf, "resample", "resample")
        self.wrap(u, "_obs", "observation")
        self.wrap(u, "_make_info", "observation")
        self.wrap(u, "_bounds", "crb")


def parts_run(m: int, n_steps: int, seed: int) -> tuple[float, dict]:
    """(wall time per step, {part: wall time per step})."""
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
            kept = dict(parts.s)
            env.reset()                  # not a step: what the reset spends in the parts is not counted
            parts.s = kept
            parts.instrument(u)
    env.close()
    per_step = {k: v / n_steps for k, v in parts.s.items()}
    per_step["rest"] = total / n_steps - sum(per_step.values())
    return total / n_steps, per_step


def compiled_parts(m: int, n_steps: int, seed: int, table_mm: float) -> tuple[float, dict]:
    """(CPU time per step, {part: CPU time per step}) of the compiled single env (``compiled=True``,
    ``belief_bound=False``, ``off_grid_table_mm=table_mm``) by exclusive timers: a part called inside
    another is taken out of the outer one (the lookup out of the update, the model out of the lookup),
    so the parts and "rest" (the loop, Gymnasium's wrappers, the env's own glue) add up to the step."""
    from electrolocation.estimator import filter_kernels, image as image_module, importance
    from electrolocation.lab import gym_env
    from electrolocation.twin import model_backend
    wrapped = [(image_module.ElectricImage, "_off_grid_model_at", "off-grid model (exact)"),
               (image_module.OffGridTable, "__call__", "off-grid table"),
               (image_module.ElectricImage, "_evaluate", "image lookup (numpy glue)"),
               (filter_kernels, "lookup_sq", "lookup (compiled pass)"),
               (filter_kernels, "step", "filter step (compiled)"),
               (filter_kernels, "draw_resampling", "draws (compiled)"),
               (filter_kernels, "resample_one", "resampling (compiled)"),
               (importance.PaperFilter, "_update_compiled", "update glue"),
               (importance.PaperFilter, "_resample_compiled", "resampling glue"),
               (model_backend.ModelBackend, "measure", "backend measure"),
               (model_backend.ModelBackend, "move_to", "backend move"),
               (gym_env.LocaliseEnv, "_bounds", "Cramer-Rao at the truth"),
               (gym_env.LocaliseEnv, "_obs", "observation"),
               (gym_env.LocaliseEnv, "_make_info", "info"),
               (gym_env.LocaliseEnv, "reset", "reset (per step)")]
    spent, stack, saved = {}, [], []

    def wrap(owner, attr, name):
        fn = owner.__dict__[attr] if isinstance(owner, type) else getattr(owner, attr)
        saved.append((owner, attr, fn))

        @functools.wraps(fn)
        def timed(*a, **kw):
            t = time.process_time()
            stack.append(name)
            try:
                return fn(*a, **kw)
            finally:
                dt = time.process_time() - t
                stack.pop()
                spent[name] = spent.get(name, 0.0) + dt
                if stack:
                    spent[stack[-1]] = spent.get(stack[-1], 0.0) - dt
        setattr(owner, attr, timed)

    env = gym.make(ENV_ID, n_particles=m, compiled=True, belief_bound=False, off_grid_table_mm=table_mm)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    for _ in range(20):                                   # warm: the compiled loops loaded
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    for w in wrapped:
        wrap(*w)
    try:
        c = time.process_time()
        for _ in range(n_steps):
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            if term or trunc:
                env.reset()
        total = time.process_time() - c
    finally:
        for owner, attr, fn in reversed(saved):
            setattr(owner, attr, fn)
        env.close()
    per = {k: v / n_steps for k, v in spent.items()}
    per["rest"] = total / n_steps - sum(per.values())
    return total / n_steps, per


def inside_update(m: int, repeats: int) -> dict:
    """Median time [s] of the pieces of one filter update, on the prior and the beliefs after 1..4 readings."""
    env = gym.make(ENV_ID, n_particles=m).unwrapped
    rng = np.random.default_rng(7)
    states = []
    for seed in range(3):                  # the prior and the beliefs after 1..4 readings, three episodes
        env.reset(seed=seed)
        for k in range(5):
            if k:
                env.step(rng.uniform(-10, 10, 2))
            z = env._backend.measure(1).readings_v[0]        # the reading the next update would take
            states.append((env._pf.particles.copy(), env._pf.log_w.copy(), env._here.copy(), z))
    pf, image = env._pf, env.image
    out = {k: [] for k in ("update", "lookup (ave, var)", "gradient_sq", "off-grid field model", "logsumexp")}

    def t(fn):
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0

    off = []
    for _ in range(repeats):
        for parts, log_w, here, z in states:
            rel = parts - here
            inside = image.inside(rel)
            off.append(1 - inside.mean())
            out["lookup (ave, var)"].append(t(lambda: image.lookup(rel)))
            out["gradient_sq"].append(t(lambda: image.gradient_sq(rel)))
            out["off-grid field model"].append(t(lambda: image.off_grid_model(rel[~inside])) if (~inside).any() else 0.0)
            out["logsumexp"].append(t(lambda: likelihood_module.logsumexp(log_w)))
            pf.particles, pf.log_w = parts.copy(), log_w.copy()
            out["update"].append(t(lambda: pf.update(np.array([z]), here)))
    res = {k: statistics.median(v) for k, v in out.items()}
    res["off-grid fraction"] = statistics.median(off)
    return res


BLOCK_STEPS = 200


def pair_worker(m: int, belief_bound: bool) -> None:
    """``--worker``: say which package it imported, warm up, then for each seed read from stdin run
    BLOCK_STEPS steps of ``gymnasium.make`` with random actions and print their wall time [s]."""
    from electrolocation.estimator import particles as imported
    print(Path(imported.__file__).resolve().parents[1], flush=True)
    env = gym.make(ENV_ID, n_particles=m, belief_bound=belief_bound)
    run_steps(env, 100, 0)
    for line in sys.stdin:
        print(BLOCK_STEPS / run_steps(env, BLOCK_STEPS, int(line))[0], flush=True)


def checkout_root(path) -> Path:
    """A checkout's root (the folder holding ``estimator/`` and ``lab/gym_env.py``), or SystemExit."""
    root = Path(path).expanduser().resolve()
    if not ((root / "lab" / "gym_env.py").is_file() and (root / "estimator" / "particles.py").is_file()):
        raise SystemExit(f"bench_env.py: --pair-with {path}: not a checkout of this project (no lab/gym_env.py "
                         f"and estimator/particles.py under {root})")
    return root


def paired(other: Path, m: int, pairs: int, belief_bound: bool) -> None:
    """Interleaved blocks of this checkout and ``other`` (module docstring), printed."""
    roots = {"this": Path(__file__).resolve().parents[1], "other": other}
    procs, tmp = {}, tempfile.mkdtemp(prefix="bench-env-pair-")
    try:
        for name, root in roots.items():
            site = Path(tmp) / name
            site.mkdir()
            (site / "electrolocation").symlink_to(root, target_is_directory=True)     # the package is the root
            cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--particles", str(m)]
            if not belief_bound:
                cmd.append("--no-belief-bound")
            procs[name] = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=tmp,
                                           env=dict(os.environ, PYTHONPATH=str(site)))
        def answer(name):
            line = procs[name].stdout.readline()
            if not line:
                raise SystemExit(f"bench_env.py: the {name} worker ({roots[name]}) stopped; its error is above")
            return line.strip()

        for name in procs:
            got = Path(answer(name))
            if got != roots[name]:
                raise SystemExit(f"bench_env.py: the {name} worker imported {got}, not {roots[name]}")
        times = {name: [] for name in procs}
        for i in range(pairs):
            for name, p in procs.items():
                p.stdin.write(f"{1000 + i}\n")
                p.stdin.flush()
                times[name].append(float(answer(name)))
    finally:
        for p in procs.values():
            if p.stdin:
                p.stdin.close()
            p.wait()
        shutil.rmtree(tmp)          # removes the links, not what they point to
    ratios = [o / t for t, o in zip(times["this"], times["other"])]
    print(f"interleaved pairs: {pairs} blocks of {BLOCK_STEPS} steps each, gymnasium.make, M = {m}, "
          f"belief_bound={belief_bound}")
    for name in procs:
        v = times[name]
        print(f"  {name:5s} {roots[name]}: steps/s best {BLOCK_STEPS / min(v):.0f}, median "
              f"{BLOCK_STEPS / statistics.median(v):.0f}")
    print(f"  this checkout against the other: {statistics.median(ratios):.3f}x in the median pair "
          f"(range {min(ratios):.3f}-{max(ratios):.3f})")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--particles", type=int, default=2500)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--pair-with", metavar="CHECKOUT", help="measure this checkout against another one in "
                    "interleaved pairs (module docstring)")
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--no-belief-bound", action="store_true", help="with --pair-with: belief_bound=False")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--kinds", default=None, help="comma-separated kinds to run (default all; module docstring)")
    ap.add_argument("--batch", type=int, default=64, help="episodes of the batched environment")
    ap.add_argument("--no-parts", action="store_true", help="skip the parts of a step and the inside of an update")
    a = ap.parse_args()
    if a.worker:
        pair_worker(a.particles, not a.no_belief_bound)
        return
    if a.pair_with is not None:
        if a.pairs < 1:
            raise SystemExit(f"bench_env.py: --pairs must be >= 1, got {a.pairs}")
        paired(checkout_root(a.pair_with), a.particles, a.pairs, not a.no_belief_bound)
        return
    m, n, r = a.particles, a.steps, a.repeats
    print(f"load average at the start: {' '.join(f'{v:.2f}' for v in os.getloadavg())} ({os.cpu_count()} cores)")
    print(f"M = {m}, {n} steps per run, median of {r} runs, model backend, scene {SCENE}, random actions")
    print("rates per second of wall time and, in brackets, of this process's CPU time (on a shared machine the "
          "second is what the code costs, the first what it got); the runs of each kind are interleaved, so that "
          "a change of load falls on all of them")

    def batched(m_, i, table=0.0):
        from electrolocation.lab.gym_vector import BatchLocaliseEnv
        v = BatchLocaliseEnv(a.batch, n_particles=m_, off_grid_table_mm=table)
        v.action_space.seed(600 + i)
        v.reset(seed=600 + i * a.batch)
        v.step(v.action_space.sample())                    # the compiled loops loaded
        try:
            return run_steps(v, max(10, n // 4), 600 + i * a.batch)
        finally:
            v.close()

    def vec(cls, i):
        v = cls([functools.partial(gym.make, ENV_ID, n_particles=m) for _ in range(2)])
        try:
            return run_steps(v, n // 2, 500 + i)
        finally:
            v.close()

    kinds = {
        "reference": lambda i: reference_readings_per_s(m, n, 100 + i),
        "single": lambda i: run_steps(gym.make(ENV_ID, n_particles=m), n, 200 + i),
        "bare": lambda i: run_steps(gym.make(ENV_ID, n_particles=m).unwrapped, n, 300 + i),
        "async": lambda i: vec(gym.vector.AsyncVectorEnv, i),
        "sync": lambda i: vec(gym.vector.SyncVectorEnv, i),
        "no-belief-bound": lambda i: run_steps(gym.make(ENV_ID, n_particles=m, belief_bound=False), n, 200 + i),
        "compiled": lambda i: run_steps(gym.make(ENV_ID, n_particles=m, compiled=True), n, 200 + i),
        "compiled-no-belief-bound": lambda i: run_steps(gym.make(ENV_ID, n_particles=m, compiled=True,
                                                                 belief_bound=False), n, 200 + i),
        "table-no-belief-bound": lambda i: run_steps(gym.make(ENV_ID, n_particles=m, belief_bound=False,
                                                              off_grid_table_mm=TABLE_MM), n, 200 + i),
        "compiled-table": lambda i: run_steps(gym.make(ENV_ID, n_particles=m, compiled=True, belief_bound=False,
                                                       off_grid_table_mm=TABLE_MM), n, 200 + i),
        "batched": lambda i: batched(m, i),
        "batched-500": lambda i: batched(500, i),
        "batched-table": lambda i: batched(m, i, TABLE_MM),
        "batched-500-table": lambda i: batched(500, i, TABLE_MM),
    }
    if a.kinds:
        want = {"reference", "single", *a.kinds.split(",")}
        unknown = want - set(kinds)
        if unknown:
            raise SystemExit(f"bench_env.py: --kinds: unknown {sorted(unknown)}; choose from {', '.join(kinds)}")
        kinds = {k: v for k, v in kinds.items() if k in want}
    got = {k: [] for k in kinds}
    for i in range(r):
        for k, fn in kinds.items():
            got[k].append(fn(i))
    wall = {k: statistics.median(v[0] for v in got[k]) for k in kinds}
    cpu = {k: statistics.median(v[1] for v in got[k]) for k in kinds}
    ref, ref_c = wall["reference"], cpu["reference"]
    single, single_c = wall["single"], cpu["single"]
    print(f"reference  localise (random walk)          {ref:6.0f} readings/s ({ref_c:.0f})")
    rows = (("single", "single", "gymnasium.make (numpy filter)"), ("single", "bare", "LocaliseEnv (no wrappers)"),
            ("what-if", "no-belief-bound", "belief_bound=False"),
            ("compiled", "compiled", "gymnasium.make, compiled=True"),
            ("compiled", "compiled-no-belief-bound", "compiled, belief_bound=False"),
            ("table", "table-no-belief-bound", f"belief_bound=False, table {TABLE_MM:g} mm"),
            ("compiled", "compiled-table", f"compiled, no bound, table {TABLE_MM:g} mm"),
            ("batched", "batched", f"BatchLocaliseEnv {a.batch} x M={m}"),
            ("batched", "batched-500", f"BatchLocaliseEnv {a.batch} x M=500"),
            ("batched", "batched-table", f"Batch {a.batch} x M={m}, table"),
            ("batched", "batched-500-table", f"Batch {a.batch} x M=500, table"))
    for group, k, label in rows:
        if k in wall:
            print(f"{group:10s} {label:32s} {wall[k]:7.0f} steps/s ({cpu[k]:.0f} CPU)   {wall[k] / single:5.2f} x "
                  f"single ({cpu[k] / single_c:.2f} CPU)")
    for k, label in (("async", "AsyncVectorEnv, 2 processes"), ("sync", "SyncVectorEnv, 2 envs, 1 process")):
        if k in wall:
            print(f"vectorised {label:32s} {wall[k]:7.0f} steps/s            {wall[k] / single:.2f} x single (wall)")
    print(f"load average at the end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    for k in ("compiled-no-belief-bound", "compiled-table"):
        if k in wall:
            v = wall[k]
            print(f"target >= 5,000 steps/s single ({k}): {'met' if v >= 5000 else 'not met'} "
                  f"({v:.0f} wall, {cpu[k]:.0f} CPU)")
    for k in ("batched", "batched-table", "batched-500-table"):
        if k in wall:
            print(f"target >= 20,000 steps/s batched, {a.batch} episodes ({k}): "
                  f"{'met' if wall[k] >= 20000 else 'not met'} ({wall[k]:.0f} wall, {cpu[k]:.0f} CPU)")
    if a.no_parts:
        return
    for table_mm in (0.0, TABLE_MM):
        runs = [compiled_parts(m, n, 450 + i, table_mm) for i in range(r)]
        step_s = statistics.median(t for t, _ in runs)
        names = sorted({k for _, p in runs for k in p}, key=lambda k: -statistics.median(p.get(k, 0.0) for _, p in runs))
        print(f"parts of a compiled single-env step, belief_bound=False, off_grid_table_mm={table_mm:g} (exclusive "
              f"CPU time, median over runs; a step took {step_s * 1e6:.0f} us of CPU with the timers on):")
        for k in names:
            v = statistics.median(p.get(k, 0.0) for _, p in runs)
            print(f"  {k:28s} {v * 1e6:8.1f} us  {100 * v / step_s:5.1f} %")
    runs = [parts_run(m, n, 400 + i) for i in range(r)]
    step_s = statistics.median(t for t, _ in runs)
    print(f"parts of a step (median over runs; a step took {step_s * 1e3:.2f} ms of wall time with the timers on):")
    for k in (*Parts.NAMES, "rest"):
        v = statistics.median(p[k] for _, p in runs)
        print(f"  {k:12s} {v * 1e3:7.3f} ms  {100 * v / step_s:5.1f} %")
    ins = inside_update(m, r)
    print(f"inside one update (isolated, median; {100 * ins['off-grid fraction']:.0f} % of the particles off the "
          f"image grid):")
    for k in ("update", "lookup (ave, var)", "gradient_sq", "off-grid field model", "logsumexp"):
        print(f"  {k:22s} {ins[k] * 1e3:7.3f} ms" + ("  per call" if k == "logsumexp" else ""))


if __name__ == "__main__":
    main()
