"""Twin runs in native batches (electrolocation.twin.batch) against today's pose-by-pose path, in one run.

    PYTHONPATH=. python bench/bench_rollout.py [--runs 3] [--condition small-steel-fresh] [--paths 2]
                                               [--twins 4] [--cycles 10] [--readings 2000]

Three measurements, each a median over ``--runs`` runs, each ratio between figures of this run:

1. **An image survey** of a Table I condition (its scene's grid, 10 readings a point, the scene's
   imperfections on, ``lab.backends.build_backend`` as ``lab.backends.survey`` builds it):
   ``record_image`` pose by pose against ``record_image(batched=True)`` (mujoco.rollout for the
   carriage, the readings through the plugin in native threads); the two images are checked equal
   bit for bit. Then ``--paths`` conditions' surveys one after another against
   ``batch.survey_images`` stepping the paths side by side, one per thread. Target: >= 10x.
2. **The twin's real-time factor** on ``global-six-cylinders``: bench/bench_twin.py's cycle (a
   10 mm move, settled, then 10 readings of a 70 ms window) on one TwinBackend pose by pose,
   against ``--twins`` backends each running the same cycles through ``batch.run_poses``, side by
   side (simulated seconds summed over the twins, per wall second). Target: >= 2,000x.
3. **Readings** on ``global-six-cylinders`` at ``--readings`` poses: ``Twin.sense()`` through the
   Python callback and through the plugin (one thread, pose by pose), against the plugin's readings
   in one ``mujoco.rollout`` batch (a one-step rollout from each pose with the sensors on) on one
   and on two native threads. Targets: plugin >= 5x the callback on one thread, about 2x more on two.

The machine (2 cores) is shared: the absolute figures move with its load, the ratios less.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import mujoco
import numpy as np
from mujoco import rollout

from electrolocation.estimator.survey import record_image
from electrolocation.lab.backends import build_backend
from electrolocation.lab.experiments import TABLE1_CONDITIONS
from electrolocation.lab.trial import condition_scene
from electrolocation.models.scene import load_scene
from electrolocation.twin import batch
from electrolocation.twin.backend import TwinBackend
from electrolocation.twin.sim import Twin

FULL = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)


def _survey(scene, seed, batched, nthread=2):
    rng = np.random.default_rng(seed)
    b = build_backend("twin", scene, rng, limits=scene.survey_box, place_target=False)
    t0 = time.perf_counter()
    img = record_image(b, scene, n_readings=10, rng=rng, batched=batched) if batched is not None else None
    wall = time.perf_counter() - t0
    b.close()
    return wall, img


def survey_figures(condition, runs, n_paths):
    scene = condition_scene(condition, False)
    today, batched = [], []
    for r in range(runs):
        w0, a = _survey(scene, r, False)
        w1, c = _survey(scene, r, True)
        if not (np.array_equal(a.ave_v, c.ave_v) and np.array_equal(a.var_v, c.var_v)):
            raise SystemExit("bench_rollout: the batched survey's image differs from the pose-by-pose one")
        today.append(w0)
        batched.append(w1)
    conds = [c for c in TABLE1_CONDITIONS if c != condition][:max(0, n_paths - 1)]
    scenes = [scene] + [condition_scene(c, False) for c in conds]
    seq, side = [], []
    for r in range(runs):
        t0 = time.perf_counter()
        for k, s in enumerate(scenes):
            _survey(s, 100 + k, False)
        seq.append(time.perf_counter() - t0)
        made = [(s, np.random.default_rng(100 + k)) for k, s in enumerate(scenes)]
        bs = [build_backend("twin", s, g, limits=s.survey_box, place_target=False) for s, g in made]
        t0 = time.perf_counter()
        batch.survey_images(bs, scenes, n_readings=10, nthread=2)
        side.append(time.perf_counter() - t0)
        for b in bs:
            b.close()
    return (len(scene.image_grid.axis_m()) ** 2, statistics.median(today), statistics.median(batched),
            [s.name for s in scenes], statistics.median(seq), statistics.median(side))


def _cycle_poses(b, cycles):
    lim = b.limits
    x = np.array([lim.x_min_m + 0.01, lim.center_m[1]])
    poses = [x.copy()]
    for k in range(cycles):
        x = x + [0.010 if k % 20 < 10 else -0.010, 0.0]
        poses.append(x.copy())
    return poses


def rtf_figures(runs, n_twins, cycles):
    six = load_scene("global-six-cylinders")
    today, batched, single = [], [], []
    for r in range(runs):
        b = TwinBackend(six, np.random.default_rng(r), limits=six.survey_box)
        poses = _cycle_poses(b, cycles)
        t0, c0 = time.perf_counter(), b.clock_s
        for p in poses:
            b.move_to(p)
            b.measure(10)
        today.append((b.clock_s - c0) / (time.perf_counter() - t0))
        b.close()
        b = TwinBackend(six, np.random.default_rng(r), limits=six.survey_box)
        batch._physics_model(b)          # built once per backend, not timed (as the twin's own model)
        t0, c0 = time.perf_counter(), b.clock_s
        b.measure_poses(poses, 10, nthread=2)
        single.append((b.clock_s - c0) / (time.perf_counter() - t0))
        b.close()
        bs = [TwinBackend(six, np.random.default_rng(1000 * r + k), limits=six.survey_box) for k in range(n_twins)]
        for b in bs:
            batch._physics_model(b)
        c0 = sum(b.clock_s for b in bs)
        t0 = time.perf_counter()
        batch.run_poses(bs, [poses] * n_twins, 10, nthread=2)
        batched.append((sum(b.clock_s for b in bs) - c0) / (time.perf_counter() - t0))
        for b in bs:
            b.close()
    return statistics.median(today), statistics.median(single), statistics.median(batched)


def readings_figures(runs, n):
    six = load_scene("global-six-cylinders")
    rng = np.random.default_rng(0)
    lim = six.survey_box
    poses = np.column_stack([rng.uniform(lim.x_min_m, lim.x_max_m, n), rng.uniform(lim.y_min_m, lim.y_max_m, n)])
    cb, pl = Twin(six, sensor="callback"), Twin(six, sensor="plugin")
    m, d = pl.model, pl.data
    states = np.empty((n, mujoco.mj_stateSize(m, FULL)))
    for row, xy in zip(states, poses):
        pl.reset(xy)
        mujoco.mj_getState(m, d, row, FULL)
    ctrl = np.repeat(d.ctrl[None, None, :], n, axis=0)
    for twin in (cb, pl):            # compile the callback's numba loops before timing
        twin.sense()
    out = {"callback": [], "plugin": [], "rollout 1": [], "rollout 2": []}
    check = None
    for _ in range(runs):
        for label, twin in (("callback", cb), ("plugin", pl)):
            busy = 0.0
            vals = []
            for xy in poses[: n // 4]:
                twin.reset(xy)
                t0 = time.perf_counter()
                vals.append(twin.sense()[0])
                busy += time.perf_counter() - t0
            out[label].append(len(vals) / busy)
            if label == "plugin":
                check = np.array(vals)
        flags = m.opt.disableflags
        m.opt.disableflags = flags & ~int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        try:
            for nt in (1, 2):
                with rollout.Rollout(nthread=nt) as r:
                    datas = [mujoco.MjData(m) for _ in range(nt)]
                    t0 = time.perf_counter()
                    _, sd = r.rollout(m, datas, states, ctrl, nstep=1)
                    out[f"rollout {nt}"].append(n / (time.perf_counter() - t0))
                if not np.array_equal(sd[: n // 4, 0, pl._sig_adr], check):
                    raise SystemExit("bench_rollout: the rollout's readings differ from Twin.sense()'s")
        finally:
            m.opt.disableflags = flags
    cb.close()
    pl.close()
    return {k: statistics.median(v) for k, v in out.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--condition", default="small-steel-fresh", choices=TABLE1_CONDITIONS)
    ap.add_argument("--paths", type=int, default=2)
    ap.add_argument("--twins", type=int, default=4)
    ap.add_argument("--cycles", type=int, default=10)
    ap.add_argument("--readings", type=int, default=2000)
    args = ap.parse_args(argv)
    for b in (args.runs, args.paths, args.twins, args.cycles, args.readings):
        if b < 1:
            ap.error("--runs, --paths, --twins, --cycles and --readings must be >= 1")
    probe = TwinBackend(load_scene("global-six-cylinders"), np.random.default_rng(0))
    ok, why = batch.available(probe)
    probe.close()
    if not ok:
        raise SystemExit(f"bench_rollout: no native batch here: {why}")
    print(f"bench_rollout: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; medians of {args.runs} runs")

    pts, t0, t1, names, seq, side = survey_figures(args.condition, args.runs, args.paths)
    print(f"\n1. image survey of {args.condition} ({pts} points x 10 readings; images equal bit for bit)")
    print(f"   pose by pose {t0:8.2f} s   batched {t1:8.2f} s   ratio {t0 / t1:5.2f}x   (target 10x)")
    print(f"   {len(names)} surveys ({', '.join(names)}): one after another {seq:.2f} s, side by side "
          f"{side:.2f} s, ratio {seq / side:.2f}x")

    today, single, many = rtf_figures(args.runs, args.twins, args.cycles)
    print(f"\n2. real-time factor, global-six-cylinders, {args.cycles} cycles of a 10 mm move + 10 readings")
    print(f"   one twin pose by pose {today:7.0f}x   one twin batched {single:7.0f}x   "
          f"{args.twins} twins side by side {many:7.0f}x   ratio {many / today:5.2f}x   (target 2,000x)")

    r = readings_figures(args.runs, args.readings)
    print(f"\n3. readings/s, global-six-cylinders ({args.readings} poses; the rollout's equal Twin.sense()'s)")
    print(f"   callback {r['callback']:9.0f}   plugin, Twin.sense() {r['plugin']:9.0f} ({r['plugin'] / r['callback']:.2f}x)")
    print(f"   plugin in a rollout: 1 thread {r['rollout 1']:9.0f} ({r['rollout 1'] / r['callback']:.2f}x the callback;"
          f" target 5x), 2 threads {r['rollout 2']:9.0f} ({r['rollout 2'] / r['rollout 1']:.2f}x one thread; target ~2x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
