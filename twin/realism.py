"""A rig as imperfect as a real tank: one run's realisation of a scene's ``[imperfections]``.

:class:`RigState` draws, from the run's generator, what differs between this run and the ideal
twin (``electrolocation.models.scene.Imperfections`` gives every magnitude, its source and its
plausible range), and evolves it in the run's own time. Both backends use it the same way: the
field-model backend (``twin.model_backend``) and the MuJoCo twin (``twin.backend``, whose field
sensor reads at the true electrode positions it gives).

What a run sees:

* **Target placement.** The target (a target scene's first object) is put back by hand: the run's
  scene has it displaced by N(0, placement_sd) in x and y and N(0, placement_depth_sd) in depth
  from where the image was recorded. The truth a trial is scored against is this placement.
* **Carriage positioning.** The reported position is the encoder's; the carriage (and so the
  electrodes) is off it by half the backlash against the last motion along each axis, plus the
  lead screw's cumulative error (lead_error x position) and its once-per-turn wobble
  (8 mm lead, the twin's screw). The estimator only ever sees the reported position.
* **Sensor misalignment.** sensor_a sits misalignment / 2 along +x from its nominal place, sensor_b
  as far along -x: off the emitters' bisector, the unperturbed emitter potential no longer cancels
  between them, a baseline that follows the field (so the water's conductivity) exactly.
* **Water temperature** wanders (a random walk from an offset drawn at the run's start: runs begin
  up to ``RUN_GAP_S`` after the rig's reference state, when the conductivity was measured and the
  sensors nulled); the conductivity follows it by ``conductivity_temp_coeff`` per degC, and with it
  the field, the contrast and the baseline.
* **Baseline drift**: an input-referred offset drawn at the start of the run, then a random walk.
* **Motor interference**: extra input-referred noise per reading, ``motor_interference`` per
  ampere of motor current (the twin's dcmotor current; the field-model backend a decaying
  settling current, ``SETTLE_CURRENT_A`` and ``SETTLE_TAU_S`` measured on the twin).

An ideal scene (``Scene.ideal``) gets a state that changes nothing, so an ideal run is the same
draw for draw as before the imperfections existed.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace

import numpy as np

from electrolocation.models.scene import Scene
from electrolocation.twin.field import FieldModel

SCREW_LEAD_M = 0.008          # the twin's lead screws (models/gantry.xml, docs/twin.md)
RUN_GAP_S = 1200.0            # runs start within about 20 minutes of the rig's reference state
SETTLE_CURRENT_A = 0.07       # the twin's motor current when a 10 mm move has just settled
SETTLE_TAU_S = 0.1            # and its decay time (docs/twin.md: 10 mm settle in ~0.22 s)
_WOBBLE_PHASE = (0.0, 0.5 * math.pi)   # of the x and y screws: fixed by the rig, not by the run


class RigState:
    """One run (a trial, or an image survey) of a rig with ``scene.imperfections``.

    Args:
        scene: the scene as the image was recorded (nominal placement).
        rng: the run's generator (the backend's noise stream).
        place_target: draw a placement error for the target (False for an image survey, which
            defines where the target is: the image's frame).
    """

    def __init__(self, scene: Scene, rng: np.random.Generator, *, place_target: bool = True):
        imp = scene.imperfections
        self.imperfections = imp
        self.active = imp.active
        self.rng = rng
        self.nominal_scene = scene
        self.placement_m = np.zeros(3)
        self.temperature_c = 0.0
        self.baseline_v = 0.0
        self.t_s = 0.0
        self.last_dir = np.zeros(2)
        if not self.active:
            self.scene = scene
            self._field = FieldModel(scene)
            return
        if place_target and scene.task == "target":
            self.placement_m = np.array([*rng.normal(0.0, imp.placement_sd_m, 2),
                                         rng.normal(0.0, imp.placement_depth_sd_m)])
        self.scene = placed(scene, self.placement_m)
        self.temperature_c = float(rng.normal(0.0, imp.temperature_drift_c_per_sqrt_s * math.sqrt(RUN_GAP_S)))
        self.baseline_v = float(rng.normal(0.0, imp.baseline_offset_sd_v))
        self._field = None
        self._field_sigma = None

    # ------------------------------------------------------------------ truth
    @property
    def truth_xy_m(self) -> np.ndarray:
        """What the run is scored against: the target as placed (or the map origin)."""
        return self.scene.truth_xy_m

    # ------------------------------------------------------------------ time
    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` of the run's time pass: the temperature and the baseline wander."""
        if not self.active or dt_s <= 0:
            return
        imp = self.imperfections
        self.t_s += dt_s
        root = math.sqrt(dt_s)
        if imp.temperature_drift_c_per_sqrt_s:
            self.temperature_c += float(self.rng.normal(0.0, imp.temperature_drift_c_per_sqrt_s * root))
        if imp.baseline_drift_v_per_sqrt_s:
            self.baseline_v += float(self.rng.normal(0.0, imp.baseline_drift_v_per_sqrt_s * root))

    # ------------------------------------------------------------------ the water
    @property
    def conductivity_s_per_m(self) -> float:
        sigma = self.nominal_scene.water_conductivity_s_per_m
        if not self.active:
            return sigma
        return sigma * (1.0 + self.imperfections.conductivity_temp_coeff_per_c * self.temperature_c)

    @property
    def field(self) -> FieldModel:
        """The field solver of the run's scene at the water's conductivity now."""
        if not self.active:
            return self._field
        sigma = self.conductivity_s_per_m
        # rebuilt when the water has changed by 1e-4 (0.005 degC): a stale field is off by less
        # than that, far below the noise, and a 10,000-object scene is not rebuilt every reading
        if self._field is None or abs(sigma / self._field_sigma - 1.0) > 1e-4:
            self._field = FieldModel(replace(self.scene, water_conductivity_s_per_m=sigma))
            self._field_sigma = sigma
        return self._field

    # ------------------------------------------------------------------ the carriage
    def moved(self, from_xy_m, to_xy_m) -> None:
        """A move from the reported position ``from`` to ``to``: remembers its direction per axis
        (the backlash takes the side of the last motion)."""
        d = np.asarray(to_xy_m, float) - np.asarray(from_xy_m, float)
        self.last_dir = np.where(np.abs(d) > 1e-9, np.sign(d), self.last_dir)

    def carriage_error_m(self, reported_xy_m) -> np.ndarray:
        """(2,) where the carriage really is, less where it is reported [m]."""
        if not self.active:
            return np.zeros(2)
        xy = np.asarray(reported_xy_m, float).reshape(2)
        return np.array(self._carriage_error(float(xy[0]), float(xy[1])))

    def _carriage_error(self, x: float, y: float) -> tuple[float, float]:
        """:meth:`carriage_error_m` in scalars (a twin reading calls it every time)."""
        imp = self.imperfections
        d = self.last_dir
        err = [-0.5 * imp.backlash_m * float(d[0]) + imp.lead_error_per_m * x,
               -0.5 * imp.backlash_m * float(d[1]) + imp.lead_error_per_m * y]
        if imp.screw_wobble_m:        # per axis
            err[0] += imp.screw_wobble_m * math.sin(2 * math.pi * x / SCREW_LEAD_M + _WOBBLE_PHASE[0])
            err[1] += imp.screw_wobble_m * math.sin(2 * math.pi * y / SCREW_LEAD_M + _WOBBLE_PHASE[1])
        return err[0], err[1]

    def true_tips(self, ep, en, sa, sb, reported_xy_m) -> tuple[np.ndarray, ...]:
        """The electrode tips (3,) each where they really are, from where the ideal geometry puts
        them with the carriage at its reported position: shifted by the carriage's error, and the
        sensors by the misalignment. With :meth:`sites_signal_v`, the reference form of
        :meth:`pose_signal_v` (the twin's reading), which tests/twin/test_realism.py holds it to."""
        if not self.active:
            return ep, en, sa, sb
        err = self.carriage_error_m(reported_xy_m)
        shift = np.array([err[0], err[1], 0.0])
        half = np.array([0.5 * self.imperfections.sensor_misalignment_m, 0.0, 0.0])
        return (np.asarray(ep, float) + shift, np.asarray(en, float) + shift,
                np.asarray(sa, float) + shift + half, np.asarray(sb, float) + shift - half)

    # ------------------------------------------------------------------ the signal
    def sites_signal_v(self, ep, en, sa, sb, centres_m=None) -> float:
        """The differential input [V] at true electrode tip positions (3,): the objects'
        perturbation, the unperturbed field's difference between the sensors, and the baseline."""
        f = self.field
        s = f.site_signal_v(ep, en, sa, sb, centres_m)
        if self.active:
            s += f.potential_difference_v(sa, sb, ep, en) + self.baseline_v
        return float(s)

    def pose_signal_v(self, sites, x_m: float, y_m: float, centres_m=None) -> float:
        """:meth:`sites_signal_v` at :meth:`true_tips` of the electrode sites ``sites`` (4, 3), rows
        emitter +, emitter -, sensor a, sensor b, with the carriage reported at (``x_m``, ``y_m``):
        the twin's field sensor. The same sums as those two, the tips shifted in one (4, 3) array."""
        if not self.active:
            return self._field.tips_signal_v(np.array(sites, float), centres_m)
        ex, ey = self._carriage_error(x_m, y_m)
        tips = np.array(sites, float)
        tips[:, 0] += ex                     # x + ex, y + ey, z + 0.0: true_tips' shift
        tips[:, 1] += ey
        half = 0.5 * self.imperfections.sensor_misalignment_m
        tips[2, 0] += half                   # (sa + shift) + half and (sb + shift) - half
        tips[3, 0] -= half
        f = self.field
        s = f.tips_signal_v(tips, centres_m)
        s += f.tips_potential_difference_v(tips) + self.baseline_v
        return float(s)

    def carriage_signal_v(self, reported_xy_m) -> float:
        """The differential input [V] with the carriage reported at ``reported_xy_m`` (2,): the
        electrode sites of the ideal geometry there (the carriage centre plus each tip's offset),
        then :meth:`pose_signal_v`."""
        xy = np.asarray(reported_xy_m, float).reshape(2)
        x, y = float(xy[0]), float(xy[1])
        sites = self._tip_offsets.copy()     # (4, 3): offset + (x, y, 0), as the carriage + offset
        sites[:, 0] += x
        sites[:, 1] += y
        return self.pose_signal_v(sites, x, y)

    @functools.cached_property
    def _tip_offsets(self) -> np.ndarray:
        """(4, 3) the tips' offsets from the carriage centre, rows emitter +, emitter -, sensor a, sensor b."""
        o = self.scene.electrodes.offsets_m()
        return np.array([o[k] for k in ("emitter_pos", "emitter_neg", "sensor_a", "sensor_b")], float)

    def interference_sd_v(self, motor_current_a) -> float:
        """Input-referred rms of the motors' interference on one reading."""
        if not self.active:
            return 0.0
        total = 0.0            # the sum of |current| over the motors, in order (np.sum's for so few)
        for a in np.ravel(motor_current_a):
            total += abs(float(a))
        return self.imperfections.motor_interference_v_per_a * total

    def describe(self) -> dict:
        """The run's draw, for its record (mm, degC, uV)."""
        return {"placement_mm": [round(float(v) * 1e3, 4) for v in self.placement_m],
                "temperature_c": round(self.temperature_c, 5), "baseline_uv": round(self.baseline_v * 1e6, 5)}


def placed(scene: Scene, offset_m) -> Scene:
    """``scene`` with its target moved by ``offset_m`` (3,) [m]."""
    if not np.any(offset_m):
        return scene
    target = scene.objects[0]
    pos = tuple(float(a + b) for a, b in zip(target.position_m, offset_m))
    return replace(scene, objects=(replace(target, position_m=pos), *scene.objects[1:]))


def settling_current_a(time_since_move_s: float, moved: bool = True) -> float:
    """The field-model backend's motor current a time after a move ends (the twin's, measured)."""
    if not moved:
        return 0.0
    return SETTLE_CURRENT_A * math.exp(-max(time_since_move_s, 0.0) / SETTLE_TAU_S)
