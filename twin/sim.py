"""The MuJoCo twin: model and data, the field sensor, stepping and moving the carriage.

The field sensor. ``field_signal`` (dim 1) is a MuJoCo ``user`` sensor on the
carriage: its value in ``data.sensordata`` is the field solver's noise-free
differential signal dphi(sensor_a) - dphi(sensor_b) [V]
(:meth:`electrolocation.twin.field.FieldModel.site_signal_v`), computed from the electrode sites'
``data.site_xpos`` and the object bodies' ``data.xpos`` in that very ``MjData``, and
summed over every object in the scene. ``field_output`` is the same after the
amplifier's gain and rails (noise free). Noise is added by the backend
(:mod:`electrolocation.twin.backend`) from the run's generator.

Two ways to compute it, chosen per model (``Twin.sensor_path``):

* ``"plugin"`` (the default when it is available and covers the scene): the sensors are the
  engine plugin ``electrolocation.field`` (:mod:`electrolocation.twin.plugin`, C, built at
  install), one instance per model, configured inside the model. Nothing goes through Python at
  a reading, no process-wide callback is involved, and twins in threads are independent.
* ``"callback"`` (the fallback: no plugin built, ``ELECTROLOCATION_NO_PLUGIN=1``, or a scene the
  plugin does not cover yet): ``user`` sensors filled by a
  Python ``mjcb_sensor``. MuJoCo has one sensor callback per process; this
  module has a single dispatcher that looks the calling ``MjModel`` up in a
  registry of live twins (keyed by the model object's id, held weakly), so several
  twins, of different scenes, can run in one process. A model that is not
  registered gets its user sensors left at zero. The dispatcher is installed only
  while it is needed (during :meth:`Twin.sense`, or while a twin has
  ``sensors_every_step`` on) and the previous callback is put back afterwards,
  because while any Python sensor callback is installed MuJoCo cannot compile a
  model with user sensors (the compiler's forward pass has no Python model to pass):
  :func:`electrolocation.twin.mjcf.compile_spec` lifts it for the compile.

Both compute the same terms (tests/twin/test_plugin.py holds them to 1e-12).

Speed. Evaluating the field in Python at every ``mj_step`` would cost far more than
the step itself (see ``bench/bench_twin.py``), and nothing reads the sensor while the
carriage moves. So sensors are disabled (``mjDSBL_SENSOR``) while stepping and
evaluated on demand by :meth:`Twin.sense`, which runs ``mj_forward`` with sensors on:
the value is exactly the sensor at the current state. ``Twin.sensors_every_step``
turns per-step evaluation back on.
"""

from __future__ import annotations

import math

import weakref

import mujoco
import numpy as np

from electrolocation.twin import mjcf
from electrolocation.twin import plugin as field_plugin
from electrolocation.twin.electronics import Electronics
from electrolocation.twin.field import FieldModel
from electrolocation.models.scene import Scene

_REGISTRY: "weakref.WeakValueDictionary[int, Twin]" = weakref.WeakValueDictionary()
_STAGE_POS = int(mujoco.mjtStage.mjSTAGE_POS)
_DSBL_SENSOR = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
_previous = None
_kinematics, _sensor_pos = mujoco.mj_kinematics, mujoco.mj_sensorPos


class SettleError(RuntimeError):
    """The carriage did not settle at its target within the time allowed."""


def _dispatch(m: mujoco.MjModel, d: mujoco.MjData, stage) -> None:
    """The process-wide mjcb_sensor: hand the call to the twin that owns ``m``."""
    if int(stage) != _STAGE_POS:
        return
    twin = _REGISTRY.get(id(m))
    if twin is None or twin.model is not m:
        return
    try:
        twin._fill_sensors(d)
    except Exception as exc:  # noqa: BLE001 - re-raised by Twin.sense, outside MuJoCo's call
        twin._callback_error = exc


def install_dispatcher() -> None:
    """Make the dispatcher MuJoCo's (process-global) sensor callback, remembering the previous one."""
    global _previous
    current = mujoco.get_mjcb_sensor()
    if current is not _dispatch:
        _previous = current
        mujoco.set_mjcb_sensor(_dispatch)


def _release_dispatcher() -> None:
    """Give the callback back unless a live twin evaluates sensors at every step."""
    if any(t._every_step for t in list(_REGISTRY.values())):
        return
    if mujoco.get_mjcb_sensor() is _dispatch:
        mujoco.set_mjcb_sensor(_previous)


def model_warnings(data: mujoco.MjData) -> dict[str, int]:
    """MuJoCo warnings raised so far, {name: count}; empty if none."""
    return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(data.warning) if w.number}


class Twin:
    """One scene's MuJoCo model and data, with the field sensor wired in.

    Positions are the carriage centre (x, y) in the tank frame [m]; the slide joints
    ``x`` and ``y`` measure exactly that (qpos = 0 at the tank centre).
    """

    def __init__(self, scene: Scene, *, start_xy_m=None, rig=None, sensor: str = "auto"):
        """``rig``: a :class:`electrolocation.twin.realism.RigState` whose imperfections the field
        sensor reads with (true electrode positions, misalignment, the water now, the baseline).
        ``sensor``: ``"auto"`` (the engine plugin where it is available and covers this twin, else
        the Python callback), ``"plugin"`` (ValueError if it cannot) or ``"callback"``."""
        if sensor not in ("auto", "plugin", "callback"):
            raise ValueError(f"Twin: sensor must be 'auto', 'plugin' or 'callback', got {sensor!r}")
        self.scene = scene
        self.rig = rig
        self.field = FieldModel(scene)
        self.electronics = Electronics(scene.amplifier, scene.electrodes.drive_hz)
        use_plugin, why = False, ""
        if sensor != "callback":
            ok, why = field_plugin.covers(scene, rig)
            n_series = field_plugin.series_spheres(scene) if ok and sensor == "auto" else 0
            if n_series > field_plugin.AUTO_MAX_SERIES_SPHERES:
                ok, why = False, (f"{n_series} spheres on their exact series: the compiled callback is faster "
                                  f"there (bench/bench_plugin.py)")
            if ok and not field_plugin.available():
                ok, why = False, field_plugin.unavailable_reason()
                if sensor == "auto":
                    field_plugin.warn_fallback_once()
            if sensor == "plugin" and not ok:
                raise ValueError(f"scene {scene.name!r}: the field sensor plugin cannot serve this twin: {why}")
            use_plugin = ok
        #: "plugin" or "callback": how this twin's field sensors are computed; and why not the plugin
        self.sensor_path = "plugin" if use_plugin else "callback"
        self.sensor_path_reason = "" if use_plugin else (why or "asked for the callback")
        self.model = mjcf.build_model(scene, sensor_plugin=use_plugin, field=self.field, electronics=self.electronics,
                                      rig=rig)
        self.data = mujoco.MjData(self.model)
        self._plugin_state = field_plugin.state_address(self.model) if use_plugin else -1
        self._plugin_state_view = self.data.plugin_state       # views of MjData's buffers, fixed for its life
        self._sensordata = self.data.sensordata
        self._rig_active = rig is not None and rig.active
        # the plugin reads boundary-element objects from their carriage table only and leaves NaN
        # where it does not serve the pose (moved objects, off the grid, a stencil by an object):
        # sense() reads those poses by the Python path (twin/plugin/bem_sensor.c)
        self._bem_fill = bool(use_plugin and self.field.has_bem)
        self._synced_field = None          # the rig's FieldModel last copied into the plugin's state
        m = self.model
        obj = mujoco.mjtObj
        self._site_ids = np.array([mujoco.mj_name2id(m, obj.mjOBJ_SITE, n) for n in mjcf.ELECTRODE_SITES])
        self._carriage_site = mujoco.mj_name2id(m, obj.mjOBJ_SITE, mjcf.CARRIAGE_SITE)
        # ungrouped objects' centres are their bodies' xpos, grouped ones' their geoms' geom_xpos
        self._object_ids, self._object_is_geom = mjcf.object_position_ids(m, scene)
        jids = [mujoco.mj_name2id(m, obj.mjOBJ_JOINT, n) for n in mjcf.SLIDE_JOINTS]
        self._qadr = np.array([m.jnt_qposadr[j] for j in jids])
        self._vadr = np.array([m.jnt_dofadr[j] for j in jids])
        self.joint_range_m = np.array([m.jnt_range[j] for j in jids])      # (2, 2) [[lo, hi] x, y]
        self._act = np.array([mujoco.mj_name2id(m, obj.mjOBJ_ACTUATOR, n) for n in mjcf.MOTORS])
        self.gear = np.array([m.actuator_gear[a, 0] for a in self._act])    # motor rad per metre
        s_sig = mujoco.mj_name2id(m, obj.mjOBJ_SENSOR, mjcf.FIELD_SENSOR)
        s_out = mujoco.mj_name2id(m, obj.mjOBJ_SENSOR, mjcf.OUTPUT_SENSOR)
        self._sig_adr, self._out_adr = int(m.sensor_adr[s_sig]), int(m.sensor_adr[s_out])
        if min(self._site_ids.min(), self._object_ids.min(initial=0), min(jids), self._act.min(),
               s_sig, s_out, self._carriage_site) < 0:
            raise ValueError(f"scene {scene.name!r}: the assembled model lacks a named element the twin needs")
        self.timestep_s = float(m.opt.timestep)
        # scalars and views for the per-reading paths (each ``model.opt`` and fancy index builds
        # a new Python object: at a reading every 35 steps, that was as much time as the physics)
        self._opt = m.opt
        self._qx, self._qy = (int(i) for i in self._qadr)
        self._vx, self._vy = (int(i) for i in self._vadr)
        self._current_adr = m.actuator_actadr[self._act] + 2        # the dcmotors' current states
        self._callback_error: Exception | None = None
        self._every_step = False
        self.model.opt.disableflags |= _DSBL_SENSOR
        if not use_plugin:
            _REGISTRY[id(self.model)] = self
        self._closed = False
        self.reset(np.zeros(2) if start_xy_m is None else start_xy_m)

    # ------------------------------------------------------------------ state
    @property
    def sensors_every_step(self) -> bool:
        """Evaluate the sensors (the field solver) at every mj_step; off by default.

        While on, the dispatcher stays installed; compile other models that have
        user sensors with :func:`electrolocation.twin.mjcf.compile_spec` meanwhile.
        """
        return self._every_step

    @sensors_every_step.setter
    def sensors_every_step(self, on: bool) -> None:
        self._every_step = bool(on)
        if on:
            self.model.opt.disableflags &= ~_DSBL_SENSOR
            if self._plugin_state < 0:
                install_dispatcher()
            else:
                self._sync_amplifier()
        else:
            self.model.opt.disableflags |= _DSBL_SENSOR
            if self._plugin_state < 0:
                _release_dispatcher()

    def reset(self, xy_m) -> None:
        """Put the carriage at rest at ``xy_m`` (an initial condition, not a move); time = 0."""
        xy = np.asarray(xy_m, float).reshape(2)
        self._check_range(xy)
        mujoco.mj_resetDataKeyframe(self.model, self.data, 0)
        if self._synced_field is not None:   # the reset gave the plugin's state the configured field:
            # put back the one in use (not rig.field: when the rig rebuilds its field for the drifting
            # water depends on when it is asked, and the callback's path asks at readings only)
            field_plugin.write_field(self._plugin_state_view, self._plugin_state, self._synced_field, self.field)
        self.data.qpos[self._qadr] = xy
        self.data.ctrl[self._act] = self.gear * xy
        # dcmotor activations are [slew-limited setpoint, integrator, current] (mujoco 4.0.1):
        # start the slew limiter at the setpoint, or it would ramp in from zero
        # (tests/twin/test_actuation.py checks that a reset carriage stays put).
        self.data.act[self.model.actuator_actadr[self._act]] = self.gear * xy
        mujoco.mj_forward(self.model, self.data)

    def _check_range(self, xy) -> None:
        lo, hi = self.joint_range_m[:, 0], self.joint_range_m[:, 1]
        if np.any(xy < lo) or np.any(xy > hi):
            raise ValueError(f"({xy[0]*1e3:.1f}, {xy[1]*1e3:.1f}) mm is beyond the slides' travel "
                             f"x [{lo[0]*1e3:g}, {hi[0]*1e3:g}] mm, y [{lo[1]*1e3:g}, {hi[1]*1e3:g}] mm")

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    def position(self) -> np.ndarray:
        """(2,) carriage centre now [m] (the slide joints' positions)."""
        return self.data.qpos[self._qadr].copy()

    def motor_current_a(self) -> np.ndarray:
        """(2,) the slides' motor currents now [A] (the dcmotor's third activation state)."""
        return self.data.act[self._current_adr]

    def velocity(self) -> np.ndarray:
        """(2,) carriage velocity [m/s]."""
        return self.data.qvel[self._vadr].copy()

    def command(self, xy_m) -> None:
        """Set the slides' PID setpoints to ``xy_m`` [m] (motor angle = gear * position)."""
        xy = np.asarray(xy_m, float).reshape(2)
        self._check_range(xy)
        self.data.ctrl[self._act] = self.gear * xy

    def step(self, n: int = 1) -> None:
        if n > 0:
            if self._every_step and self._plugin_state >= 0:
                self._sync_amplifier()
            mujoco.mj_step(self.model, self.data, nstep=int(n))

    def hold(self, duration_s: float) -> float:
        """Step for ``duration_s`` with the setpoint unchanged; returns the time stepped [s]."""
        n = max(0, int(round(duration_s / self.timestep_s)))
        t0 = self.data.time
        self.step(n)
        return float(self.data.time - t0)

    def move_to(self, xy_m, *, tol_m: float = 1e-4, speed_tol_m_per_s: float = 1e-3,
                timeout_s: float | None = None, check_every: int = 2) -> float:
        """Command ``xy_m`` and step until settled; returns the simulated time taken [s].

        Settled: the distance to the target is within ``tol_m`` and the speed is below
        ``speed_tol_m_per_s``. Raises SettleError after ``timeout_s`` (default: 2 s plus
        the travel at a tenth of the slew limit).
        """
        target = np.asarray(xy_m, float).reshape(2)
        self.command(target)
        if timeout_s is None:
            timeout_s = 2.0 + float(np.max(np.abs(target - self.position()))) / 0.025
        t0 = self.data.time
        n_max = int(math.ceil(timeout_s / self.timestep_s))
        done = 0
        qpos, qvel = self.data.qpos, self.data.qvel      # views of MjData's buffers, fixed for its life
        qx, qy, vx, vy = self._qx, self._qy, self._vx, self._vy
        tx, ty = float(target[0]), float(target[1])
        while True:           # in scalars: this check runs every ``check_every`` steps of a move
            err = math.hypot(float(qpos[qx]) - tx, float(qpos[qy]) - ty)
            speed = math.hypot(float(qvel[vx]), float(qvel[vy]))
            if err <= tol_m and speed <= speed_tol_m_per_s:
                return float(self.data.time - t0)
            if done >= n_max:
                p = self.position()
                raise SettleError(
                    f"scene {self.scene.name!r}: carriage did not settle at ({target[0]*1e3:.2f}, "
                    f"{target[1]*1e3:.2f}) mm within {timeout_s:.2f} s: at ({p[0]*1e3:.3f}, {p[1]*1e3:.3f}) mm, "
                    f"error {err*1e3:.3f} mm, speed {speed*1e3:.3f} mm/s; warnings {model_warnings(self.data)}")
            self.step(check_every)
            done += check_every

    # ------------------------------------------------------------------ sensing
    def _fill_sensors(self, d: mujoco.MjData) -> None:
        sites = d.site_xpos[self._site_ids]
        centres = mjcf.object_centres(d, self._object_ids, self._object_is_geom)
        if self.rig is not None and self.rig.active:
            s = self.rig.pose_signal_v(sites, float(d.qpos[self._qx]), float(d.qpos[self._qy]), centres)
        else:
            s = self.field.tips_signal_v(sites, centres)
        d.sensordata[self._sig_adr] = s
        d.sensordata[self._out_adr] = self.electronics.output_scalar_v(s)

    def _sync_amplifier(self) -> None:
        """The plugin's state from the twin: [gain, rail] from ``self.electronics`` (its gain can be
        switched) and, with a rig, its last move's direction, its baseline and its field at the
        water's conductivity now (copied when the rig rebuilds it)."""
        amp, st, a = self.electronics.amp, self._plugin_state_view, self._plugin_state
        st[a] = amp.gain
        st[a + 1] = amp.rail_v
        if self._rig_active:
            rig = self.rig
            st[a + 2] = rig.last_dir[0]
            st[a + 3] = rig.last_dir[1]
            st[a + 4] = rig.baseline_v
            f = rig.field
            if f is not self._synced_field:
                field_plugin.write_field(st, a, f, self.field)
                self._synced_field = f

    def sense(self) -> tuple[float, float]:
        """Evaluate the sensors at the current state: (field_signal [V], field_output [V]).

        The plugin's path runs the position stage's kinematics and sensors only
        (``mj_kinematics``, ``mj_sensorPos``: the field reads nothing else, the model has no
        velocity or acceleration sensor, and the next ``mj_step`` recomputes everything); the
        callback's runs ``mj_forward``."""
        if self._plugin_state >= 0:
            self._sync_amplifier()
            m, d, opt = self.model, self.data, self._opt
            flags = opt.disableflags
            opt.disableflags = flags & ~_DSBL_SENSOR
            try:
                _kinematics(m, d)
                _sensor_pos(m, d)
            finally:
                opt.disableflags = flags
            sd = self._sensordata
            if self._bem_fill and sd[self._sig_adr] != sd[self._sig_adr]:
                self._fill_sensors(d)
            return float(sd[self._sig_adr]), float(sd[self._out_adr])
        previous = mujoco.get_mjcb_sensor()
        if previous is not _dispatch:
            mujoco.set_mjcb_sensor(_dispatch)
        opt = self._opt
        flags = opt.disableflags
        opt.disableflags = flags & ~_DSBL_SENSOR
        try:
            mujoco.mj_forward(self.model, self.data)
        finally:
            opt.disableflags = flags
            if previous is not _dispatch:
                mujoco.set_mjcb_sensor(previous)
        if self._callback_error is not None:
            exc, self._callback_error = self._callback_error, None
            raise RuntimeError(f"scene {self.scene.name!r}: the field sensor failed: {exc!r}") from exc
        return float(self.data.sensordata[self._sig_adr]), float(self.data.sensordata[self._out_adr])

    def electrode_positions_m(self) -> dict[str, np.ndarray]:
        """Current electrode tip positions (3,) [m] from ``site_xpos`` (after a forward pass)."""
        return {n: self.data.site_xpos[i].copy() for n, i in zip(mjcf.ELECTRODE_SITES, self._site_ids)}

    def object_centres_m(self) -> np.ndarray:
        """(K, 3) object body positions [m], in the scene's object order."""
        return mjcf.object_centres(self.data, self._object_ids, self._object_is_geom)

    def warnings(self) -> dict[str, int]:
        return model_warnings(self.data)

    def close(self) -> None:
        if not self._closed:
            self._every_step = False
            _REGISTRY.pop(id(self.model), None)
            _release_dispatcher()
            self._closed = True


