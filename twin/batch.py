"""Twin runs in native batches: ``mujoco.rollout`` steps the carriage, the field plugin reads in threads.

What :class:`electrolocation.twin.backend.TwinBackend` does pose by pose (``move_to``, then
``measure(n)``), :func:`run_poses` does for a list of poses, on one or several backends at once,
with the same result bit for bit (tests/twin/test_batch.py compares whole images):

1. **The carriage** (physics only). Each pose is open-loop rollouts (``mujoco.rollout.Rollout``)
   from the path's current state with its setpoint held (``move_to`` commands the setpoint once
   and steps until settled; the readings' windows hold it): the settling check (``Twin.move_to``'s,
   every ``check_every`` steps, ``math.hypot``) is applied to the recorded states, and the readings'
   states are those one window, two windows, ... after it settled. The rollouts step a copy of the
   model without the field sensors (its state is time, qpos, qvel and the motors' activations, 11
   numbers instead of the plugin's state's 1,500 or so; the same physics, tests compare the states
   bit for bit), sensors off as ``Twin`` steps them. A pose's rollouts never run past its end (the
   first is its readings' windows long, then to its next settling check plus those windows, then to
   where it settled plus them), so each continues from the last one's ``MjData`` with its warm start
   (``initial_warmstart``): the slides' friction is a constraint solved from it, and a rollout begun
   from a recorded state with a cleared warm start drifted by 1e-11 m within a pose.
2. **The run's own state, in order** (Python, no physics): the rig's moves and drifting water and
   baseline (``RigState.moved``/``advance``), the motors' interference and the amplifier's noise are
   drawn from the run's generator in the order ``TwinBackend`` draws them. None of those draws
   depends on a reading's value (the interference's size is the motors' current, the noise the
   amplifier's), so the readings need not be known yet. What the field sensor will read with at each
   reading (the plugin's state: gain, rails, the last move's direction, the baseline and the field at
   the water now, as ``Twin.sense`` would have set it) is noted.
3. **The readings** through the engine plugin, each at its reading's state with the plugin's state
   noted for it: ``Twin.sense``'s own position stage (``mj_kinematics``, ``mj_sensorPos``) on a
   scratch ``MjData``, or (``read_in_rollout``) one batch of one-step rollouts with the sensors on
   in native threads, whose step computes the sensor in the same position stage (the same values;
   each item also pays the rollout's reset and a whole step, so on two cores it is the slower).
   Then the readings' noise and rails as ``Electronics.readings``.

Several paths (several backends) are stepped side by side, one Python thread each:
``mujoco.rollout`` releases the GIL while it steps. One path's poses cannot be: each pose starts
where the last one ended (and its warm start: each rollout of a pose ends exactly where the next
begins, and continues from the last one's MjData). So one survey is as fast as the pose-by-pose
path, whose cost is the same ``mj_step`` calls (bench/bench_rollout.py, docs/twin.md).

It needs the twin on the field sensor plugin (``Twin.sensor_path == "plugin"``); on the Python
callback (no plugin built, ``ELECTROLOCATION_NO_PLUGIN=1``) :func:`available` says why not and the
callers keep the pose-by-pose path.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from electrolocation.estimator.backend import BackendError, Measurement, check_limits
from electrolocation.estimator.image import ElectricImage
from electrolocation.estimator.survey import serpentine
from electrolocation.twin import mjcf
from electrolocation.twin import plugin as field_plugin

_FULL = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
_PHYS = int(mujoco.mjtState.mjSTATE_TIME) | int(mujoco.mjtState.mjSTATE_PHYSICS)
_CTRL = int(mujoco.mjtState.mjSTATE_CTRL)
_DSBL_SENSOR = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
_kinematics, _sensor_pos = mujoco.mj_kinematics, mujoco.mj_sensorPos
HIDE_ENV = "ELECTROLOCATION_NO_ROLLOUT"
READING_CHUNK = 512          # readings per sensor batch (each carries the plugin's whole state)


def default_threads() -> int:
    """Native threads for a batch: the machine's cores (at least 1)."""
    return max(1, os.cpu_count() or 1)


def available(backend) -> tuple[bool, str]:
    """(whether :func:`run_poses` can drive ``backend``, why not)."""
    if os.environ.get(HIDE_ENV, "") not in ("", "0"):
        return False, f"{HIDE_ENV} is set"
    twin = getattr(backend, "twin", None)
    if twin is None:
        return False, "not a MuJoCo twin backend"
    if twin.sensor_path != "plugin":
        return False, f"the twin's field sensor is the Python callback ({twin.sensor_path_reason})"
    if twin._bem_fill:
        return False, ("the twin's boundary-element objects: the plugin reads their carriage table only, and "
                       "the poses off it are read by the Python path, which a native batch cannot call")
    if twin.sensors_every_step:
        return False, "the twin evaluates its sensors at every step"
    return True, ""


class _Chain:
    """One backend's run through :func:`run_poses`: its physics model, its rollout, where it is."""

    def __init__(self, backend, poses, n_readings):
        twin = backend.twin
        self.b, self.twin, self.poses, self.n = backend, twin, list(poses), int(n_readings)
        self.model = _physics_model(backend)
        self.data = mujoco.MjData(self.model)          # the rollouts' scratch: it ends where they end
        nstate = mujoco.mj_stateSize(self.model, _FULL)
        if nstate != mujoco.mj_stateSize(twin.model, _PHYS):
            raise RuntimeError("the physics copy of the twin's model has another state size")
        self.x = np.empty(nstate)
        mujoco.mj_getState(twin.model, twin.data, self.x, _PHYS)
        self.warmstart = twin.data.qacc_warmstart.copy()
        nq, nv = twin.model.nq, twin.model.nv
        self.iqx, self.iqy = 1 + twin._qx, 1 + twin._qy
        self.ivx, self.ivy = 1 + nq + twin._vx, 1 + nq + twin._vy
        self.icur = 1 + nq + nv + np.asarray(twin._current_adr)
        self.hold = max(0, int(round(twin.electronics.window_s / twin.timestep_s)))
        # the plugin's state as sense() keeps it: one copy per field the rig has had (the water's
        # conductivity; the first is the twin's now), the per-reading scalars noted with each reading
        self.field_states = [twin.data.plugin_state.copy()]
        self.synced_field = twin._synced_field
        self.measurements: list = []
        self.reached: list[np.ndarray] = []
        self.readings: list = []        # (state, field state, plugin scalars, ctrl, pose, reading)

    def xy(self, x) -> np.ndarray:
        return np.array([x[self.iqx], x[self.iqy]])


def _datas(holder, model, nthread) -> list:
    """Scratch MjData for a rollout's threads (mujoco.rollout's ``data``: one per thread), kept on
    ``holder`` (the backend) for its life."""
    store = holder.__dict__.setdefault("_batch_datas", {})
    got = store.get(id(model))
    if got is None or got[0] is not model or len(got[1]) < max(1, nthread):
        got = store[id(model)] = (model, [mujoco.MjData(model) for _ in range(max(1, nthread))])
    return got[1][:max(1, nthread)]


def _physics_model(backend) -> mujoco.MjModel:
    """The twin's model without the field plugin (user sensors, never evaluated), sensors off;
    kept on the backend for its life."""
    m = getattr(backend, "_batch_physics_model", None)
    if m is None:
        twin = backend.twin
        m = mjcf.build_model(twin.scene)
        m.opt.disableflags = twin.model.opt.disableflags | _DSBL_SENSOR
        backend._batch_physics_model = m
    return m


def run_poses(backends, poses, n_readings: int, *, nthread: int | None = None,
              on_pose=None, read_in_rollout: bool = False) -> list[list[Measurement]]:
    """For each backend (TwinBackend on the plugin) and its list of poses, the Measurements of
    ``b.move_to(p)`` then ``b.measure(n_readings)`` at each pose in turn (``position_m`` where the
    carriage is after the readings, as measure's), each backend left where that would leave it (its
    twin's state, clocks, counters, rig and generator). ``poses``: one list of (2,) targets per
    backend. ``nthread``: native threads (default :func:`default_threads`): one path's readings are
    read in that many; several paths are stepped side by side, one per thread (a path's poses are a
    chain: each starts where the last one ended). ``on_pose(k)`` is called as each pose is stepped
    (a progress bar). ``read_in_rollout``: the readings through one-step rollouts in ``nthread``
    native threads rather than each at its state in the position stage (the same values; slower
    on this machine, :func:`_read`)."""
    backends = list(backends)
    if len(poses) != len(backends):
        raise ValueError(f"run_poses: {len(backends)} backends but {len(poses)} lists of poses")
    for b in backends:
        ok, why = available(b)
        if not ok:
            raise ValueError(f"run_poses: cannot batch this backend: {why}")
    if int(n_readings) < 1:
        raise ValueError(f"measure: n must be >= 1, got {n_readings}")
    if len({id(b) for b in backends}) != len(backends):
        raise ValueError("run_poses: a backend appears twice (its poses are one path: give them as one list)")
    nthread = default_threads() if nthread is None else max(1, int(nthread))
    chains = [_Chain(b, p, n_readings) for b, p in zip(backends, poses)]
    if len(chains) == 1:
        _run_chain(chains[0], nthread, on_pose, read_in_rollout)
    else:
        # mujoco.rollout releases the GIL while it steps: paths in Python threads step in parallel
        with ThreadPoolExecutor(max_workers=min(nthread, len(chains))) as pool:
            for f in [pool.submit(_run_chain, c, 1, on_pose, read_in_rollout) for c in chains]:
                f.result()
    return [c.measurements for c in chains]


def _run_chain(c, nthread, on_pose, read_in_rollout=False) -> None:
    """One path, pose by pose, its readings in batches of READING_CHUNK (read as :func:`_read` says;
    ``read_in_rollout``: through a rollout on ``nthread`` threads)."""
    with mj_rollout.Rollout(nthread=0) as steps:
        reads = mj_rollout.Rollout(nthread=nthread if nthread > 1 else 0) if read_in_rollout else None
        try:
            for k in range(len(c.poses)):
                _pose(steps, c, k)
                if on_pose is not None:
                    on_pose(k)
                if len(c.readings) >= READING_CHUNK:
                    _read(reads, c, nthread)
            _read(reads, c, nthread)
        finally:
            if reads is not None:
                reads.close()
    _finish(c)


def _pose(steps, c, k) -> None:
    """The chain's pose ``k``: its move and its readings' states, and the run's draws.

    The pose's rollouts end exactly where the next begins (the first after the readings'
    windows, which it cannot need fewer than; then to the next settling check plus those
    windows; then to where it settled plus them), so each continues from the last one's MjData,
    its warm start included (the slides' friction is a constraint solved from it)."""
    b, twin = c.b, c.twin
    xy = check_limits(b._limits, c.poses[k])
    b.rig.moved(c.xy(c.x), xy)
    twin._check_range(xy)
    ctrl = twin.data.ctrl.copy()
    ctrl[twin._act] = twin.gear * xy
    timeout_s = 2.0 + float(np.max(np.abs(xy - c.xy(c.x)))) / 0.025
    p = dict(chain=c, xy=xy, ctrl=ctrl, n_max=int(math.ceil(timeout_s / twin.timestep_s)),
             states=[c.x[None].copy()], length=0, settled=None)
    want = c.n * c.hold or _need(p)
    while want > 0:
        p["states"].append(_steps(steps, c, p["states"][-1][-1], ctrl, want))
        p["length"] += want
        want = _need(p)
    _take(p)


def _steps(steps, c, x0, ctrl, nstep) -> np.ndarray:
    """One rollout of ``nstep`` steps from ``x0`` (with the chain's warm start), the setpoint held:
    the states (nstep, nstate); the chain's warm start is then the rollout's last. The shapes are
    made here, so mujoco.rollout's checks are skipped (they cost as much as a few steps)."""
    state = np.empty((1, nstep, len(x0)))
    sensordata = np.empty((1, nstep, c.model.nsensordata))
    steps.rollout([c.model], [c.data], np.ascontiguousarray(x0[None]),
                  np.ascontiguousarray(np.repeat(ctrl[None, None, :], nstep, axis=1)),
                  control_spec=_CTRL, skip_checks=True, nstep=nstep,
                  initial_warmstart=np.ascontiguousarray(c.warmstart[None]), state=state, sensordata=sensordata)
    c.warmstart = c.data.qacc_warmstart.copy()
    return state[0]


def _state(p, i) -> np.ndarray:
    """The state after ``i`` steps of the pose (0: where it started)."""
    if "flat" not in p or len(p["flat"]) != p["length"] + 1:
        p["flat"] = np.concatenate(p["states"])
    return p["flat"][i]


def _need(p) -> int:
    """How many more steps the pose needs recorded (0: enough); finds where it settled."""
    c = p["chain"]
    b = c.b
    if p["settled"] is None:
        tx, ty = float(p["xy"][0]), float(p["xy"][1])
        done = p.get("done", 0)
        while done <= p["length"]:
            x = _state(p, done)
            err = math.hypot(float(x[c.iqx]) - tx, float(x[c.iqy]) - ty)
            speed = math.hypot(float(x[c.ivx]), float(x[c.ivy]))
            if err <= b.settle_tol_m and speed <= b.settle_speed_m_per_s:
                p["settled"] = done
                break
            if done >= p["n_max"]:
                pos = c.xy(x)
                raise BackendError(
                    f"twin: scene {c.twin.scene.name!r}: carriage did not settle at ({p['xy'][0]*1e3:.2f}, "
                    f"{p['xy'][1]*1e3:.2f}) mm within {p['n_max'] * c.twin.timestep_s:.2f} s: at "
                    f"({pos[0]*1e3:.3f}, {pos[1]*1e3:.3f}) mm, error {err*1e3:.3f} mm, speed {speed*1e3:.3f} mm/s")
            done += b.check_every
        p["done"] = done
        if p["settled"] is None:
            return done - p["length"] + c.n * c.hold
    return p["settled"] + c.n * c.hold - p["length"]


def _take(p) -> None:
    """The pose's move and readings, as TwinBackend.move_to and measure would book and draw them."""
    c = p["chain"]
    b, twin, rig, n, s = c.b, c.twin, c.b.rig, c.n, p["settled"]
    x_move = _state(p, s)
    dt = float(x_move[0] - _state(p, 0)[0])
    b._move_s += dt
    rig.advance(dt)
    b.n_moves += 1
    c.settle_guess = s
    gain, rail = twin.electronics.amp.gain, twin.electronics.amp.rail_v
    extra = np.zeros(n)
    drawn = np.zeros(n, bool)
    duration = 0.0
    for i in range(n):
        x0, x1 = _state(p, s + i * c.hold), _state(p, s + (i + 1) * c.hold)
        dt = float(x1[0] - x0[0])          # Twin.hold: the time stepped
        duration += dt
        rig.advance(dt)
        # what Twin._sync_amplifier would write into the plugin's state before this reading
        if twin._rig_active:
            f = rig.field
            if f is not c.synced_field:
                st = c.field_states[-1].copy()
                field_plugin.write_field(st, twin._plugin_state, f, twin.field)
                c.field_states.append(st)
                c.synced_field = f
            scalars = (gain, rail, rig.last_dir[0], rig.last_dir[1], rig.baseline_v)
        else:
            scalars = (gain, rail)
        c.readings.append((x1, len(c.field_states) - 1, scalars, p["ctrl"], len(c.measurements), i))
        if rig.active and not b.noise_free:     # the motors' interference over the window
            sd = rig.interference_sd_v(x1[c.icur])
            if sd > 0:
                extra[i] = b.rng.normal(0.0, sd)
                drawn[i] = True
    noise = None if b.noise_free else b.electronics.noise_draw((n, 1), b.rng)   # readings(signals, 1, rng)
    b._measure_s += duration
    b.n_readings += n
    c.x = _state(p, s + n * c.hold).copy()
    pos = c.xy(x_move)
    c.reached.append(pos)
    c.measurements.append(dict(extra=extra, drawn=drawn, noise=noise, duration=duration, position=c.xy(c.x),
                               signals=np.full(n, np.nan), amp=twin.electronics.amp))


def _read(reads, c, nthread) -> None:
    """The chain's noted readings' field sensor values through the plugin, each at its state.

    ``reads`` None (the default path): each reading on a scratch MjData of the twin's model, the
    position stage only (``mj_setState``, the plugin's state, ``mj_kinematics``, ``mj_sensorPos``:
    ``Twin.sense``'s own calls). A ``mujoco.rollout.Rollout``: one batch of one-step rollouts with the
    sensors on, in its native threads; the same values (a step's position stage is those calls), but
    each item also pays the rollout's reset and a whole step, about 4x a reading's cost
    (bench/bench_rollout.py), more than two threads win back on two cores."""
    if not c.readings:
        return
    m = c.twin.model
    n_phys, n_full = len(c.readings[0][0]), mujoco.mj_stateSize(m, _FULL)
    if n_full != n_phys + m.npluginstate:
        raise RuntimeError("the model's full physics state is not its physics, then its plugins' state")
    a = c.twin._plugin_state
    sig = c.twin._sig_adr
    flags = m.opt.disableflags
    m.opt.disableflags = flags & ~_DSBL_SENSOR
    try:
        if reads is None:
            d = _datas(c.b, m, 1)[0]
            ps, sd = d.plugin_state, d.sensordata
            version = -1
            for x, v, scalars, _, j, i in c.readings:
                mujoco.mj_setState(m, d, x, _PHYS)
                if v != version:
                    ps[:] = c.field_states[v]
                    version = v
                ps[a:a + len(scalars)] = scalars
                _kinematics(m, d)
                _sensor_pos(m, d)
                c.measurements[j]["signals"][i] = sd[sig]
        else:
            states = np.empty((len(c.readings), n_full))
            states[:, :n_phys] = [r[0] for r in c.readings]
            states[:, n_phys:] = np.asarray(c.field_states)[[r[1] for r in c.readings]]
            scalars = np.array([r[2] for r in c.readings])
            states[:, n_phys + a:n_phys + a + scalars.shape[1]] = scalars
            ctrls = np.stack([r[3] for r in c.readings])[:, None, :]
            _, sd = reads.rollout(m, _datas(c.b, m, nthread), states, ctrls, nstep=1)
            for (_, _, _, _, j, i), v in zip(c.readings, sd[:, 0, sig]):
                c.measurements[j]["signals"][i] = v
    finally:
        m.opt.disableflags = flags
    c.readings = []


def _finish(c) -> None:
    """The chain's Measurements from its readings, and its twin left at the last state."""
    out = []
    for m, reached in zip(c.measurements, c.reached):
        signals = m["signals"].copy()
        signals[m["drawn"]] += m["extra"][m["drawn"]]     # TwinBackend.measure's signals[i] += ...
        if m["noise"] is None:
            r = np.asarray(c.b.electronics.output_v(signals), float)
        else:
            r = c.b.electronics.noisy_readings(signals, m["noise"], amp=m["amp"])[:, 0]
        n = len(r)
        out.append(Measurement(readings_v=r, mean_v=float(r.mean()), var_v=float(r.var(ddof=1)) if n > 1 else 0.0,
                               saturated=bool(np.any(c.b.electronics.is_saturated(r))), duration_s=m["duration"],
                               position_m=m["position"]))
    c.measurements = out
    twin = c.twin
    mujoco.mj_setState(twin.model, twin.data, c.x, _PHYS)
    twin.data.qacc_warmstart[:] = c.warmstart          # so that stepping on goes on as it would have
    if c.poses:
        twin.data.ctrl[twin._act] = twin.gear * check_limits(c.b._limits, c.poses[-1])
    last = c.field_states[-1].copy()
    a = twin._plugin_state
    amp = twin.electronics.amp
    last[a], last[a + 1] = amp.gain, amp.rail_v
    if twin._rig_active and c.measurements:
        rig = c.b.rig
        last[a + 2], last[a + 3], last[a + 4] = rig.last_dir[0], rig.last_dir[1], rig.baseline_v
    twin.data.plugin_state[:] = last
    twin._synced_field = c.synced_field
    mujoco.mj_kinematics(twin.model, twin.data)


def survey_images(backends, scenes, *, n_readings: int = 10, step_m: float | None = None,
                  nthread: int | None = None, on_pose=None) -> list:
    """Each backend's electric image of its scene, as
    :func:`electrolocation.estimator.survey.record_image` records it pose by pose (the same
    serpentine path, the same image bit for bit), the paths side by side in up to ``nthread``
    threads (:func:`run_poses`: each path is a chain of moves, so it is the paths, not one path's
    poses, that run side by side)."""
    if n_readings < 2:
        raise ValueError(f"record_image: need n_readings >= 2 for a variance, got {n_readings}")
    backends, scenes = list(backends), list(scenes)
    if len(backends) != len(scenes):
        raise ValueError(f"survey_images: {len(backends)} backends but {len(scenes)} scenes")
    plans = []
    for scene in scenes:
        grid = scene.image_grid if step_m is None else replace(scene.image_grid, step_m=float(step_m))
        ax = grid.axis_m()
        order = serpentine(len(ax), len(ax))
        plans.append((ax, order, [scene.truth_xy_m - np.array([ax[i], ax[j]]) for i, j in order]))
    done = run_poses(backends, [p[2] for p in plans], n_readings, nthread=nthread, on_pose=on_pose)
    images = []
    for scene, (ax, order, _), ms in zip(scenes, plans, done):
        ave = np.full((len(ax), len(ax)), np.nan)
        var = np.full_like(ave, np.nan)
        for (i, j), m in zip(order, ms):
            ave[i, j] = m.mean_v
            var[i, j] = m.var_v
        images.append(ElectricImage(x_m=ax.copy(), y_m=ax.copy(), ave_v=ave, var_v=var,
                                    scene_text=scene.to_toml(), n_readings=int(n_readings)))
    return images
