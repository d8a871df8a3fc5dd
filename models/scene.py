"""Scene description: water, tank, electrodes, amplifier, objects, workspace.

A scene file (``models/scenes/*.toml``) speaks millimetres, microsiemens per
centimetre and microvolts, the units of the paper; :func:`load_scene` converts
once, at this edge, and everything inside the package is SI.

Frames: the tank frame has its origin at the water surface above the tank
centre, z up. The water fills ``-water_depth_m <= z <= 0``. The carriage
position is the (x, y) of the centre of the electrode cross; the electrode
tips sit ``electrodes.depth_m`` below the surface.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np

# Conductivities in S/m. Sources: handbook resistivities (CRC Handbook of
# Chemistry and Physics; manufacturers' data sheets for the plastics).
MATERIALS_S_PER_M: dict[str, float] = {
    "440C": 1.0 / 60e-8,          # 440C stainless steel, 60 uOhm cm
    "304": 1.0 / 72e-8,           # 304 stainless steel, 72 uOhm cm
    "aluminium": 3.5e7,           # 6061 aluminium alloy
    "brass": 1.5e7,               # C360 brass
    "copper": 5.96e7,
    "graphite": 7.0e4,            # extruded graphite rod (very anisotropic; mean)
    "delrin": 1e-13,              # acetal homopolymer, 1e15 Ohm cm
    "pvc": 1e-14,                 # rigid PVC, 1e16 Ohm cm
    "nylon": 1e-12,
    "glass": 1e-12,               # borosilicate
    "agar-salt": 5.6,             # agar gel made up in marine water: low contrast
}

SHAPES = ("sphere", "cylinder", "ellipsoid", "mesh")

# A metal's double layer, the interface impedance in series with the metal at its surface
# ([[objects]] interface = "double-layer"; electrolocation.twin.sphere.coefficients):
# Z_s = R_ct / (1 + j w R_ct C_dl) per unit area. Defaults for stainless steel, per water:
# - C_dl, the double-layer capacitance: 30 uF/cm^2, range 20-50 uF/cm^2 (metal electrodes in aqueous
#   electrolytes, 10-40 uF/cm^2: Bard & Faulkner, Electrochemical Methods, 2nd ed., sec. 13.3;
#   impedance spectra of passive stainless steel in NaCl solutions put it at 20-50 uF/cm^2).
# - R_ct, the charge-transfer (polarisation) resistance of passive stainless steel: fresh water
#   ~1e5 ohm cm^2 (range 1e4-1e6), marine ~3e4 ohm cm^2 (range 1e3-1e5), the order of corrosion
#   studies' linear-polarisation figures for 300- and 400-series steels. At 1 kHz the capacitance's
#   1/(w C_dl) = 5.3 ohm cm^2 shorts it, so R_ct barely matters there.
# Fresh is below 1 S/m (the paper's 160 uS/cm), marine above (56,000 uS/cm).
DOUBLE_LAYER_DEFAULTS = {"fresh": (30e-6 / 1e-4, 1e5 * 1e-4), "marine": (30e-6 / 1e-4, 3e4 * 1e-4)}   # (F/m^2, ohm m^2)
INTERFACES = ("none", "double-layer")
# [field] model: "dipole", the paper's Eq. 1 for every object and the tank's first-order mirrors
# (the default of a scene file that does not say: old files read as they always did); "exact", the
# most exact model the twin has for each object (electrolocation.twin.field: a sphere's full
# multipole series and the surface and floor reflected to convergence; other shapes keep Eq. 1's
# dipole model for now, and say so in every run's metadata).
FIELD_MODELS = ("dipole", "exact")
# [field] shapes / spheres (only with model = "exact"; electrolocation.twin.field, docs/physics.md):
# "bem" solves the ellipsoids and meshes (shapes) or the spheres too (spheres) by the boundary-element
# method (electrolocation.twin.bem), together, so that they polarise each other. Off by default: a
# direct BEM reading costs 2-7 ms against Eq. 1's ~10 us (docs/bem.md), too slow for the built-in
# scenes' trials and tables; columns always keep their line dipoles (the BEM refuses the poses
# near them that the map needs).
FIELD_SHAPES = ("dipole", "bem")
FIELD_SPHERES = ("series", "bem")
# The exact sphere series meets its tolerance within its N_MAX = 1024 terms for a ratio
# x = a^2 / (d rho) <= SERIES_X_MAX (electrolocation.twin.sphere), so under the exact model a
# sphere must keep a gap of at least a (1 / sqrt(SERIES_X_MAX) - 1), 1 % of its radius, from the
# electrodes' plane. Beyond it the series is still summed (to N_MAX terms), short of its tolerance.
SERIES_X_MAX = 0.98


def series_min_gap_m(radius_m: float) -> float:
    """The least gap [m] between an exact sphere's surface and the electrodes' plane."""
    return radius_m * (1.0 / math.sqrt(SERIES_X_MAX) - 1.0)


class SceneError(ValueError):
    """A scene file or value is invalid. The message names file, key and problem."""


def _fail(source: str, key: str, problem: str) -> SceneError:
    return SceneError(f"{source}: [{key}] {problem}")


@dataclass(frozen=True)
class Box:
    """Axis-aligned rectangle in the tank frame [m]."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float

    def __post_init__(self):
        if not (self.x_min_m < self.x_max_m and self.y_min_m < self.y_max_m):
            raise ValueError(f"Box: empty rectangle {self}")

    def contains(self, xy_m, *, tol_m: float = 1e-9) -> np.ndarray:
        """(..., 2) points -> (...) bool, inside or on the edge."""
        xy = np.asarray(xy_m, dtype=float)
        return ((xy[..., 0] >= self.x_min_m - tol_m) & (xy[..., 0] <= self.x_max_m + tol_m)
                & (xy[..., 1] >= self.y_min_m - tol_m) & (xy[..., 1] <= self.y_max_m + tol_m))

    def clip(self, xy_m) -> np.ndarray:
        xy = np.asarray(xy_m, dtype=float)
        lo = np.array([self.x_min_m, self.y_min_m])
        hi = np.array([self.x_max_m, self.y_max_m])
        return np.clip(xy, lo, hi)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n, 2) points uniform in the box."""
        u = rng.random((n, 2))
        lo = np.array([self.x_min_m, self.y_min_m])
        return lo + u * np.array([self.x_max_m - self.x_min_m, self.y_max_m - self.y_min_m])

    @property
    def center_m(self) -> np.ndarray:
        return np.array([(self.x_min_m + self.x_max_m) / 2, (self.y_min_m + self.y_max_m) / 2])


@dataclass(frozen=True)
class Electrodes:
    """The electrode cross on the carriage (paper section III-A).

    Emitters lie on the carriage x axis at +/- emitter_spacing/2, sensors on the
    y axis at +/- sensor_spacing/2, so with no object both sensors sit on the
    emitters' perpendicular bisector and read the same potential (Fig. 3).
    """

    emitter_spacing_m: float = 0.051       # paper III-A: 51 mm apart
    sensor_spacing_m: float = 0.051        # paper III-A: 51 mm apart
    depth_m: float = 0.050                 # tips below the surface; our choice (tank is 160 mm deep)
    wire_diameter_m: float = 0.38e-3       # paper III-A: 0.38 mm silver wire
    exposed_length_m: float = 2.0e-3       # bare tip beyond the glass pipette; our choice
    interface_impedance_ohm: float = 1000.0  # Ag/AgCl-water interface per electrode at 1 kHz, see electrolocation.twin.field
    drive_v_rms: float = 2.0               # paper III-A: 2 V RMS biphasic square wave
    drive_hz: float = 1000.0               # paper III-A: 1 kHz

    def __post_init__(self):
        for name in ("emitter_spacing_m", "sensor_spacing_m", "depth_m", "wire_diameter_m",
                     "exposed_length_m", "drive_v_rms", "drive_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Electrodes.{name} must be > 0, got {v!r}")
        if not (math.isfinite(self.interface_impedance_ohm) and self.interface_impedance_ohm >= 0):
            raise ValueError(f"Electrodes.interface_impedance_ohm must be >= 0, got {self.interface_impedance_ohm!r}")

    def offsets_m(self) -> dict[str, np.ndarray]:
        """Electrode tip offsets from the carriage centre, (3,) each [m]."""
        e, s, z = self.emitter_spacing_m / 2, self.sensor_spacing_m / 2, -self.depth_m
        return {
            "emitter_pos": np.array([+e, 0.0, z]),
            "emitter_neg": np.array([-e, 0.0, z]),
            "sensor_a": np.array([0.0, +s, z]),
            "sensor_b": np.array([0.0, -s, z]),
        }


@dataclass(frozen=True)
class Amplifier:
    """Differential amplifier, synchronous detector and low-pass (Fig. 2)."""

    gain: float
    input_noise_v: float            # input-referred noise of one time-averaged reading, rms
    output_noise_v: float           # noise added downstream of the amplifier, rms
    rail_v: float = 10.0            # paper III-B / VI-A: the output saturates at +/-10 V
    lowpass_tau_s: float = 0.010    # RC low-pass after the analog switch; our choice

    def __post_init__(self):
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"Amplifier.gain must be > 0, got {self.gain!r}")
        for name in ("input_noise_v", "output_noise_v"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"Amplifier.{name} must be >= 0, got {v!r}")
        for name in ("rail_v", "lowpass_tau_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Amplifier.{name} must be > 0, got {v!r}")

    @property
    def noise_v(self) -> float:
        """Output noise of one reading, rms: input noise amplified by G plus downstream noise."""
        return math.hypot(self.gain * self.input_noise_v, self.output_noise_v)

    @property
    def window_s(self) -> float:
        """Measurement window for one reading: 7 low-pass time constants (settled to 0.1 %)."""
        return 7.0 * self.lowpass_tau_s


@dataclass(frozen=True)
class SceneObject:
    """One object in the water.

    A sphere has its centre at ``position_m``; a vertical cylinder spans the
    whole water column and only the (x, y) of ``position_m`` matters (z is kept
    at mid-depth for drawing). An ellipsoid has ``semi_axes_m`` along the axes
    of ``rotation`` (a row-major 3x3 matrix, body to tank frame). A mesh target
    is reduced to its inertia-equivalent ellipsoid when loaded (``mesh_file``
    keeps the STL path for drawing; its centre of mass sits at ``position_m``).
    ``radius_m`` is the radius, or for ellipsoids and meshes the largest semi-axis.
    """

    name: str
    shape: str
    position_m: tuple[float, float, float]
    radius_m: float
    conductivity_s_per_m: float
    material: str | None = None
    semi_axes_m: tuple[float, float, float] | None = None
    rotation: tuple[float, ...] | None = None
    mesh_file: str | None = None
    mesh_scale: float = 1e-3
    group: str | None = None   # objects built and drawn together (a [[clutter]] table's name), see models.clutter
    # the metal-water interface (INTERFACES): its double layer's capacitance [F/m^2] and charge-transfer
    # resistance [ohm m^2], or None (no interface impedance: the plain conductor)
    double_layer_f_per_m2: float | None = None
    charge_transfer_ohm_m2: float | None = None

    def __post_init__(self):
        if self.shape not in SHAPES:
            raise ValueError(f"SceneObject {self.name!r}: shape must be one of {SHAPES}, got {self.shape!r}")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"SceneObject {self.name!r}: radius must be > 0, got {self.radius_m!r}")
        if not (math.isfinite(self.conductivity_s_per_m) and self.conductivity_s_per_m >= 0):
            raise ValueError(f"SceneObject {self.name!r}: conductivity must be >= 0, got {self.conductivity_s_per_m!r}")
        if len(self.position_m) != 3 or not all(math.isfinite(v) for v in self.position_m):
            raise ValueError(f"SceneObject {self.name!r}: position must be 3 finite numbers, got {self.position_m!r}")
        if self.shape in ("ellipsoid", "mesh"):
            if self.semi_axes_m is None or len(self.semi_axes_m) != 3 or min(self.semi_axes_m) <= 0:
                raise ValueError(f"SceneObject {self.name!r}: an {self.shape} needs 3 semi-axes > 0, got {self.semi_axes_m!r}")
            if self.rotation is None or len(self.rotation) != 9:
                raise ValueError(f"SceneObject {self.name!r}: rotation must be a 3x3 matrix (9 numbers)")

    @property
    def rotation_matrix(self) -> np.ndarray:
        return np.eye(3) if self.rotation is None else np.array(self.rotation, float).reshape(3, 3)


@dataclass(frozen=True)
class Imperfections:
    """What makes a real rig differ from the ideal twin (the ``[imperfections]`` table).

    Every magnitude is off at zero; ``enabled = false`` (``--ideal``) turns them all off. The
    defaults are a plausible rig, each with its source and plausible range below (SI here; the
    scene file's keys are in um, mm, uV and minutes, as named). ``electrolocation.twin.realism``
    simulates them, identically in the field-model and the MuJoCo backends.
    """

    enabled: bool = True
    # Sensor misalignment: the x offset (along the emitter axis) of sensor_a from sensor_b, either
    # sign (the baseline's sign follows it). Off the
    # emitters' bisector the unperturbed field no longer cancels: 1 um gives 0.34 uV at the input in
    # fresh water (2 V drive, twin.field). Paper III-A: the tips were "positioned to give identical
    # readings", so to within what nulling against the ~0.4 V noise resolves at gain 5e4 (8 uV at
    # the input): |m| <= ~25 um. Default 5 um.
    sensor_misalignment_m: float = 5e-6
    # Baseline offset at the start of each run, sd, input-referred: what re-nulling leaves of the
    # common-mode error (the amplifier's finite CMRR, 80-100 dB at 1 kHz for an instrumentation
    # amplifier, times a common-mode potential of ~0.1-1 V, nulled by the tip positioning, then
    # changing as the tips' interface impedances polarise). Range 0-5 uV. Default 0.5 uV.
    baseline_offset_sd_v: float = 0.5e-6
    # Baseline drift: a random walk of that common-mode error, input-referred, per sqrt(minute)
    # (electrode polarisation and temperature). Range 0-2 uV/sqrt(min). Default 0.2 uV/sqrt(min).
    baseline_drift_v_per_sqrt_s: float = 0.2e-6 / math.sqrt(60.0)
    # Water temperature: a random walk (a tank of ~90 l exchanging heat with the room over hours;
    # a 1 degC/h room swing reaches the water attenuated). Range 0-0.05 degC/sqrt(min). Default 0.01.
    temperature_drift_c_per_sqrt_s: float = 0.01 / math.sqrt(60.0)
    # Conductivity per degC, relative: ~2 %/degC for NaCl solutions near 25 degC (textbook value
    # used for conductivity temperature compensation). Range 1.8-2.2 %/degC.
    conductivity_temp_coeff_per_c: float = 0.02
    # Target placement: the target is put back on its stand by hand before each trial, a few mm
    # off where the image was recorded (paper V-D: "placed at the center"). sd per axis. Range 0-5 mm.
    placement_sd_m: float = 2e-3
    # and its height on the stand, sd. Range 0-3 mm. Default 1 mm.
    placement_depth_sd_m: float = 1e-3
    # Carriage backlash between the lead-screw nut and the screw: the encoder on the motor shaft does
    # not see it, so the carriage lags the reported position by half of it against the last motion.
    # 0.02 mm (preloaded nut) to 0.2 mm (plain nut). Default 0.05 mm.
    backlash_m: float = 0.05e-3
    # Cumulative lead error of the screw: accuracy class C7 ball screws +/-50 um per 300 mm, rolled
    # lead screws 100-200 um per 300 mm. Range 0-200 um/300 mm. Default 50 um/300 mm.
    lead_error_per_m: float = 50e-6 / 0.3
    # Periodic error once per turn of the 8 mm-lead screw (wobble, eccentricity). Range 0-25 um.
    # Default 10 um.
    screw_wobble_m: float = 10e-6
    # Motor interference: extra reading noise while the slides draw current, input-referred, rms per
    # ampere of motor current (PWM and brush noise of the drivers coupling into the electrode leads;
    # README "Grounds"). At a move's end the PID still drives the settling; held, it draws almost
    # none. Range 0-20 uV/A. Default 2 uV/A.
    motor_interference_v_per_a: float = 2e-6

    _OFF_WHEN_ZERO = ("sensor_misalignment_m", "baseline_offset_sd_v", "baseline_drift_v_per_sqrt_s",
                      "temperature_drift_c_per_sqrt_s", "placement_sd_m", "placement_depth_sd_m", "backlash_m",
                      "lead_error_per_m", "screw_wobble_m", "motor_interference_v_per_a")

    def __post_init__(self):
        for name in (*self._OFF_WHEN_ZERO, "conductivity_temp_coeff_per_c"):
            v = getattr(self, name)
            if not math.isfinite(v) or (v < 0 and name != "sensor_misalignment_m"):
                raise ValueError(f"Imperfections.{name} must be {'finite' if name == 'sensor_misalignment_m' else '>= 0'}, "
                                 f"got {v!r}")

    @property
    def active(self) -> bool:
        """Any imperfection is on."""
        return self.enabled and any(getattr(self, n) for n in self._OFF_WHEN_ZERO)

    @classmethod
    def ideal(cls) -> "Imperfections":
        return cls(enabled=False)


# [imperfections] keys: scene-file key -> (field, scale to SI)
IMPERFECTION_KEYS = {
    "sensor_misalignment_um": ("sensor_misalignment_m", 1e-6),
    "baseline_offset_sd_uv": ("baseline_offset_sd_v", 1e-6),
    "baseline_drift_uv_per_sqrt_min": ("baseline_drift_v_per_sqrt_s", 1e-6 / math.sqrt(60.0)),
    "temperature_drift_c_per_sqrt_min": ("temperature_drift_c_per_sqrt_s", 1.0 / math.sqrt(60.0)),
    "conductivity_temp_coeff_per_c": ("conductivity_temp_coeff_per_c", 1.0),
    "placement_sd_mm": ("placement_sd_m", 1e-3),
    "placement_depth_sd_mm": ("placement_depth_sd_m", 1e-3),
    "backlash_mm": ("backlash_m", 1e-3),
    "lead_error_um_per_300mm": ("lead_error_per_m", 1e-6 / 0.3),
    "screw_wobble_um": ("screw_wobble_m", 1e-6),
    "motor_interference_uv_per_a": ("motor_interference_v_per_a", 1e-6),
}


@dataclass(frozen=True)
class ImageGrid:
    """The electric-image grid (paper V-C): target positions in the sensor frame [m]."""

    half_width_m: float
    step_m: float

    def __post_init__(self):
        if not (self.half_width_m > 0 and self.step_m > 0 and self.step_m <= 2 * self.half_width_m):
            raise ValueError(f"ImageGrid: need 0 < step <= 2 half_width, got {self}")

    def axis_m(self) -> np.ndarray:
        n = int(round(2 * self.half_width_m / self.step_m)) + 1
        return np.linspace(-self.half_width_m, self.half_width_m, n)


@dataclass(frozen=True)
class Scene:
    name: str
    water_conductivity_s_per_m: float
    tank_size_m: tuple[float, float]
    water_depth_m: float
    electrodes: Electrodes
    amplifier: Amplifier
    objects: tuple[SceneObject, ...]
    workspace: Box
    start_box: Box
    image_grid: ImageGrid
    description: str = ""
    boundary_images: bool = False
    side_walls: bool = False        # [tank] side_walls: the glass walls (tank_size_m) mirrored too (twin.field)
    imperfections: Imperfections = Imperfections()
    # the field model of the twin's readings ([field] model, FIELD_MODELS) and, if it differs, of
    # the estimator's model image (--image model; [field] image_model): "exact" / "dipole" is the
    # model mismatch a real rig imposes on an estimator that images with Eq. 1
    field_model: str = "dipole"
    image_field_model: str | None = None
    # under field_model "exact": the ellipsoids' and meshes' model ([field] shapes, FIELD_SHAPES) and
    # the spheres' ([field] spheres, FIELD_SPHERES); "bem" is the boundary-element solve
    field_shapes: str = "dipole"
    field_spheres: str = "series"
    # "target": the first object is a target to localise (Table I);
    # "map": the whole layout is a map the robot localises itself in (Table II).
    task: str = "target"
    source: str = "<memory>"
    text: str = ""

    def __post_init__(self):
        if not (self.water_conductivity_s_per_m > 0):
            raise ValueError(f"Scene {self.name!r}: water conductivity must be > 0")
        if self.task not in ("target", "map"):
            raise ValueError(f"Scene {self.name!r}: task must be 'target' or 'map', got {self.task!r}")
        for what, v in (("field_model", self.field_model), ("image_field_model", self.image_field_model)):
            if v is not None and v not in FIELD_MODELS:
                raise ValueError(f"Scene {self.name!r}: {what} must be one of {FIELD_MODELS}, got {v!r}")
        if self.field_shapes not in FIELD_SHAPES or self.field_spheres not in FIELD_SPHERES:
            raise ValueError(f"Scene {self.name!r}: field shapes / spheres must be one of {FIELD_SHAPES} / "
                             f"{FIELD_SPHERES}, got {self.field_shapes!r} / {self.field_spheres!r}")

    @property
    def target(self) -> SceneObject:
        return self.objects[0]

    @property
    def truth_xy_m(self) -> np.ndarray:
        """What the estimator is after: the target's (x, y), or the map origin."""
        if self.task == "map":
            return np.zeros(2)
        return np.array(self.objects[0].position_m[:2])

    @property
    def survey_box(self) -> Box:
        """Where the carriage goes to record the electric image: truth -/+ the grid half-width."""
        t, h = self.truth_xy_m, self.image_grid.half_width_m
        return Box(t[0] - h, t[0] + h, t[1] - h, t[1] + h)

    @property
    def tank_box(self) -> Box:
        """Carriage-centre positions that keep every electrode inside the tank walls."""
        reach = max(self.electrodes.emitter_spacing_m, self.electrodes.sensor_spacing_m) / 2 + 0.005
        hx, hy = self.tank_size_m[0] / 2 - reach, self.tank_size_m[1] / 2 - reach
        return Box(-hx, hx, -hy, hy)

    @property
    def prior_box(self) -> Box:
        """Where the estimator's particles start: the workspace for a target; for a map,
        the possible map-origin offsets (the start box: the robot starts within it)."""
        return self.start_box if self.task == "map" else self.workspace

    def with_amplifier(self, **changes) -> "Scene":
        return replace(self, amplifier=replace(self.amplifier, **changes))

    @property
    def ideal(self) -> bool:
        """No imperfection is simulated (``[imperfections] enabled = false``, or all zero)."""
        return not self.imperfections.active

    @property
    def image_model(self) -> str:
        """The field model of the estimator's model image: ``image_field_model``, else the twin's."""
        return self.image_field_model or self.field_model

    def for_model_image(self) -> "Scene":
        """This scene as the estimator's model image sees it: its field model is ``image_model``."""
        if self.image_model == self.field_model:
            return self
        return replace(self, field_model=self.image_model, image_field_model=None)

    def with_field(self, model: str, image_model: str | None = None) -> "Scene":
        """This scene with ``[field] model`` (and ``image_model``) set, its text rewritten to match,
        so that an image made for it, whose model is rebuilt from that text, reads the same field."""
        for v in (model, image_model):
            if v is not None and v not in FIELD_MODELS:
                raise ValueError(f"Scene.with_field: expected one of {FIELD_MODELS}, got {v!r}")
        text = self.text
        if text:
            lines, out, skip = text.splitlines(), [], False
            for line in lines:                       # drop the old [field] table
                head = line.strip()
                if head.startswith("["):
                    skip = head.split("#")[0].strip() == "[field]"
                if not skip:
                    out.append(line)
            text = "\n".join(out).rstrip("\n") + f'\n\n[field]\nmodel = "{model}"\n'
            if model == "exact" and self.field_shapes != "dipole":
                text += f'shapes = "{self.field_shapes}"\n'
            if model == "exact" and self.field_spheres != "series":
                text += f'spheres = "{self.field_spheres}"\n'
            if image_model is not None and image_model != model:
                text += f'image_model = "{image_model}"\n'
        keep = model == "exact"          # shapes / spheres are keys of the exact model only
        return replace(self, field_model=model, image_field_model=None if image_model == model else image_model,
                       text=text, field_shapes=self.field_shapes if keep else "dipole",
                       field_spheres=self.field_spheres if keep else "series")

    def as_ideal(self) -> "Scene":
        """This scene with every imperfection off (``--ideal``)."""
        return replace(self, imperfections=Imperfections.ideal())


# --------------------------------------------------------------------------- loading

_SCHEMA: dict[str, dict[str, type | tuple]] = {
    "scene": {"name": str, "description": str, "task": str},
    "water": {"conductivity_us_per_cm": (int, float), "depth_mm": (int, float)},
    "tank": {"size_mm": list, "boundary_images": bool, "side_walls": bool},
    "field": {"model": str, "image_model": str, "shapes": str, "spheres": str},
    "electrodes": {"emitter_spacing_mm": (int, float), "sensor_spacing_mm": (int, float),
                   "depth_mm": (int, float), "wire_diameter_mm": (int, float),
                   "exposed_length_mm": (int, float), "interface_impedance_ohm": (int, float),
                   "drive_v_rms": (int, float), "drive_hz": (int, float)},
    "amplifier": {"gain": (int, float), "input_noise_uv": (int, float),
                  "output_noise_mv": (int, float), "rail_v": (int, float),
                  "lowpass_tau_ms": (int, float)},
    "workspace": {"x_mm": list, "y_mm": list},
    "start": {"x_mm": list, "y_mm": list},
    "image": {"half_width_mm": (int, float), "step_mm": (int, float)},
    "imperfections": {"enabled": bool, **{k: (int, float) for k in IMPERFECTION_KEYS}},
}
_OBJECT_KEYS = {"name": str, "shape": str, "material": str, "conductivity_us_per_cm": (int, float),
                "diameter_mm": (int, float), "position_mm": list, "semi_axes_mm": list,
                "euler_deg": list, "mesh": str, "mesh_unit_mm": (int, float), "group": str,
                "interface": str, "double_layer_uf_per_cm2": (int, float), "charge_transfer_ohm_cm2": (int, float)}
_REQUIRED = {"scene": ("name",), "water": ("conductivity_us_per_cm", "depth_mm"),
             "amplifier": ("gain", "input_noise_uv", "output_noise_mv"),
             "workspace": ("x_mm", "y_mm"), "image": ("half_width_mm", "step_mm")}


def _typename(t) -> str:
    if isinstance(t, tuple):
        return "a number"
    return {str: "a string", list: "a list", bool: "true or false"}.get(t, t.__name__)


def _check_type(source, key, value, t):
    if t == (int, float) and isinstance(value, bool):
        raise _fail(source, key, f"expected a number, got {value!r}")
    if not isinstance(value, t):
        raise _fail(source, key, f"expected {_typename(t)}, got {type(value).__name__} {value!r}")
    if t == (int, float) and not math.isfinite(value):
        raise _fail(source, key, f"expected a finite number, got {value!r}")


def _pair(source, key, value, *, n=2, positive=False) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise _fail(source, key, f"expected a list of {n} numbers, got {value!r}")
    if positive and any(v <= 0 for v in value):
        raise _fail(source, key, f"sizes must be > 0, got {value!r}")
    return tuple(float(v) for v in value)


def _interval(source, key, value) -> tuple[float, float]:
    lo, hi = _pair(source, key, value)
    if not lo < hi:
        raise _fail(source, key, f"expected [min, max] with min < max, got {value!r}")
    return lo, hi


def _positive(source, key, value, *, allow_zero=False):
    if value < 0 or (value == 0 and not allow_zero):
        raise _fail(source, key, f"must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return float(value)


def parse_scene(text: str, source: str = "<string>") -> Scene:
    """Parse a scene from TOML text. Errors name ``source``, the key and the problem."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{source}: not valid TOML: {exc}") from None
    known = set(_SCHEMA) | {"objects", "clutter"}
    for table in raw:
        if table not in known:
            raise _fail(source, table, f"unknown table; expected one of {sorted(known)}")
    for table, keys in _SCHEMA.items():
        sub = raw.get(table, {})
        if not isinstance(sub, dict):
            raise _fail(source, table, "expected a table")
        for k, v in sub.items():
            if k not in keys:
                raise _fail(source, f"{table}.{k}", f"unknown key; expected one of {sorted(keys)}")
            _check_type(source, f"{table}.{k}", v, keys[k])
        for k in _REQUIRED.get(table, ()):
            if k not in sub:
                raise _fail(source, f"{table}.{k}", "missing required key")

    sc, wa, tk = raw.get("scene", {}), raw["water"], raw.get("tank", {})
    el, am, im = raw.get("electrodes", {}), raw["amplifier"], raw["image"]
    sigma_w = _positive(source, "water.conductivity_us_per_cm", wa["conductivity_us_per_cm"]) * 1e-4
    depth = _positive(source, "water.depth_mm", wa["depth_mm"]) * 1e-3
    tank = _pair(source, "tank.size_mm", tk.get("size_mm", [750, 750]), positive=True)
    tank_m = (tank[0] * 1e-3, tank[1] * 1e-3)

    d = Electrodes()
    el_kw = {}
    for key, attr, scale in (("emitter_spacing_mm", "emitter_spacing_m", 1e-3),
                             ("sensor_spacing_mm", "sensor_spacing_m", 1e-3),
                             ("depth_mm", "depth_m", 1e-3),
                             ("wire_diameter_mm", "wire_diameter_m", 1e-3),
                             ("exposed_length_mm", "exposed_length_m", 1e-3),
                             ("interface_impedance_ohm", "interface_impedance_ohm", 1.0),
                             ("drive_v_rms", "drive_v_rms", 1.0), ("drive_hz", "drive_hz", 1.0)):
        if key in el:
            el_kw[attr] = _positive(source, f"electrodes.{key}", el[key],
                                    allow_zero=(key == "interface_impedance_ohm")) * scale
    electrodes = Electrodes(**{**d.__dict__, **el_kw})
    if electrodes.depth_m >= depth:
        raise _fail(source, "electrodes.depth_mm", f"electrode tips ({electrodes.depth_m*1e3:g} mm) must be above the floor ({depth*1e3:g} mm)")

    if am["gain"] <= 0:
        raise _fail(source, "amplifier.gain", f"must be > 0, got {am['gain']!r}")
    amp = Amplifier(
        gain=float(am["gain"]),
        input_noise_v=_positive(source, "amplifier.input_noise_uv", am["input_noise_uv"], allow_zero=True) * 1e-6,
        output_noise_v=_positive(source, "amplifier.output_noise_mv", am["output_noise_mv"], allow_zero=True) * 1e-3,
        rail_v=_positive(source, "amplifier.rail_v", am.get("rail_v", 10.0)),
        lowpass_tau_s=_positive(source, "amplifier.lowpass_tau_ms", am.get("lowpass_tau_ms", 10.0)) * 1e-3,
    )

    half_x, half_y = tank_m[0] / 2, tank_m[1] / 2
    ws_x = _interval(source, "workspace.x_mm", raw["workspace"]["x_mm"])
    ws_y = _interval(source, "workspace.y_mm", raw["workspace"]["y_mm"])
    workspace = Box(ws_x[0] * 1e-3, ws_x[1] * 1e-3, ws_y[0] * 1e-3, ws_y[1] * 1e-3)
    reach = max(electrodes.emitter_spacing_m, electrodes.sensor_spacing_m) / 2 + 0.005  # as Scene.tank_box
    if (workspace.x_min_m - reach < -half_x or workspace.x_max_m + reach > half_x
            or workspace.y_min_m - reach < -half_y or workspace.y_max_m + reach > half_y):
        raise _fail(source, "workspace", "the electrodes would come within 5 mm of the tank walls at the "
                                         "workspace edge")
    st = raw.get("start", {})
    st_x = _interval(source, "start.x_mm", st["x_mm"]) if "x_mm" in st else ws_x
    st_y = _interval(source, "start.y_mm", st["y_mm"]) if "y_mm" in st else ws_y
    start_box = Box(st_x[0] * 1e-3, st_x[1] * 1e-3, st_y[0] * 1e-3, st_y[1] * 1e-3)
    if not (workspace.contains([start_box.x_min_m, start_box.y_min_m]) and
            workspace.contains([start_box.x_max_m, start_box.y_max_m])):
        raise _fail(source, "start", "the start box must lie inside the workspace")
    try:
        grid = ImageGrid(_positive(source, "image.half_width_mm", im["half_width_mm"]) * 1e-3,
                         _positive(source, "image.step_mm", im["step_mm"]) * 1e-3)
    except ValueError as exc:
        raise _fail(source, "image", str(exc)) from None

    objs_raw = raw.get("objects", [])
    if not isinstance(objs_raw, list) or not objs_raw:
        raise _fail(source, "objects", "expected at least one [[objects]] entry")
    objects: list[SceneObject] = []
    names: set[str] = set()
    for i, o in enumerate(objs_raw):
        where = f"objects[{i}]"
        if not isinstance(o, dict):
            raise _fail(source, where, "expected a table")
        for k, v in o.items():
            if k not in _OBJECT_KEYS:
                raise _fail(source, f"{where}.{k}", f"unknown key; expected one of {sorted(_OBJECT_KEYS)}")
            _check_type(source, f"{where}.{k}", v, _OBJECT_KEYS[k])
        for k in ("shape", "position_mm"):
            if k not in o:
                raise _fail(source, f"{where}.{k}", "missing required key")
        name = o.get("name", f"object{i}")
        where = f"objects[{i}] ({name})"
        if o["shape"] not in SHAPES:
            raise _fail(source, f"{where}.shape", f"expected one of {list(SHAPES)}, got {o['shape']!r}")
        need = {"sphere": "diameter_mm", "cylinder": "diameter_mm", "ellipsoid": "semi_axes_mm", "mesh": "mesh"}
        if need[o["shape"]] not in o:
            raise _fail(source, f"{where}.{need[o['shape']]}", f"missing required key for a {o['shape']}")
        if ("material" in o) == ("conductivity_us_per_cm" in o):
            raise _fail(source, where, "give exactly one of 'material' or 'conductivity_us_per_cm'")
        if "material" in o:
            if o["material"] not in MATERIALS_S_PER_M:
                raise _fail(source, f"{where}.material",
                            f"unknown material {o['material']!r}; known: {sorted(MATERIALS_S_PER_M)}")
            sigma_t = MATERIALS_S_PER_M[o["material"]]
        else:
            sigma_t = _positive(source, f"{where}.conductivity_us_per_cm", o["conductivity_us_per_cm"], allow_zero=True) * 1e-4
        semi, rot, mesh_file, mesh_scale = None, None, None, 1e-3
        if o["shape"] in ("sphere", "cylinder"):
            radius = _positive(source, f"{where}.diameter_mm", o["diameter_mm"]) * 1e-3 / 2
        else:
            rot = _rotation(source, where, o.get("euler_deg", [0, 0, 0]))
            if o["shape"] == "ellipsoid":
                semi = tuple(v * 1e-3 for v in _pair(source, f"{where}.semi_axes_mm", o["semi_axes_mm"], n=3,
                                                     positive=True))
            else:
                mesh_scale = _positive(source, f"{where}.mesh_unit_mm", o.get("mesh_unit_mm", 1.0)) * 1e-3
                mesh_file = _resolve_mesh(source, where, o["mesh"])
                semi, body_rot = mesh_ellipsoid(mesh_file, scale_m=mesh_scale, source=f"{source}: [{where}.mesh]")
                rot = rot @ body_rot
            radius = max(semi)
            rot = tuple(float(v) for v in np.asarray(rot).ravel())
        pos_raw = o["position_mm"]
        if o["shape"] == "cylinder" and isinstance(pos_raw, list) and len(pos_raw) == 2:
            pos_raw = [*pos_raw, -depth * 1e3 / 2]
        pos = tuple(v * 1e-3 for v in _pair(source, f"{where}.position_mm", pos_raw, n=3))
        x, y, z = pos
        if abs(x) + radius > half_x or abs(y) + radius > half_y:
            raise _fail(source, f"{where}.position_mm", "object lies outside the tank")
        solid = o["shape"] != "cylinder"
        half_z = radius
        if semi is not None:  # vertical half-extent of the rotated ellipsoid
            half_z = float(np.sqrt(np.sum((np.asarray(rot).reshape(3, 3)[2] * np.asarray(semi)) ** 2)))
        if solid and (z + half_z > 0 or z - half_z < -depth):
            raise _fail(source, f"{where}.position_mm", f"{o['shape']} must lie wholly under water and above the floor")
        if solid and z + half_z > -electrodes.depth_m:
            raise _fail(source, f"{where}.position_mm",
                        f"{o['shape']} top is above the electrode tips: the carriage would hit it")
        if name in names:
            raise _fail(source, f"{where}.name", f"duplicate object name {name!r}")
        names.add(name)
        c_dl, r_ct = _interface(source, where, o, sigma_w, field_model=raw.get("field", {}).get("model", "dipole"))
        obj = SceneObject(name=name, shape=o["shape"], position_m=pos, radius_m=radius,
                          conductivity_s_per_m=sigma_t, material=o.get("material"), semi_axes_m=semi,
                          rotation=rot, mesh_file=mesh_file, mesh_scale=mesh_scale, group=o.get("group"),
                          double_layer_f_per_m2=c_dl, charge_transfer_ohm_m2=r_ct)
        objects.append(obj)
    # overlaps and generated clutter (models.clutter): spatial look-ups, not every pair
    from electrolocation.models import clutter
    hit = clutter.first_overlap(objects)
    if hit is not None:
        j, i = hit
        raise _fail(source, f"objects[{j}] ({objects[j].name})", f"overlaps object {objects[i].name!r}")
    if "clutter" in raw:
        objects += clutter.clutter_objects(raw["clutter"], source=source, placed=objects, tank_m=tank_m,
                                           water_depth_m=depth, electrode_depth_m=electrodes.depth_m)

    imp_raw = raw.get("imperfections", {})
    imperfections = Imperfections(
        enabled=imp_raw.get("enabled", True),
        **{field: (float(imp_raw[key]) if key == "sensor_misalignment_um" else
                   _positive(source, f"imperfections.{key}", imp_raw[key], allow_zero=True)) * scale
           for key, (field, scale) in IMPERFECTION_KEYS.items() if key in imp_raw})

    task = sc.get("task", "target")
    if task not in ("target", "map"):
        raise _fail(source, "scene.task", f"expected 'target' or 'map', got {task!r}")
    fd = raw.get("field", {})
    for key in ("model", "image_model"):
        if key in fd and fd[key] not in FIELD_MODELS:
            raise _fail(source, f"field.{key}", f"expected one of {list(FIELD_MODELS)}, got {fd[key]!r}")
    field_model = fd.get("model", "dipole")
    image_field_model = fd.get("image_model")
    for key, allowed, default in (("shapes", FIELD_SHAPES, "dipole"), ("spheres", FIELD_SPHERES, "series")):
        if key in fd and fd[key] not in allowed:
            raise _fail(source, f"field.{key}", f"expected one of {list(allowed)}, got {fd[key]!r}")
        if fd.get(key, default) != default and field_model != "exact":
            raise _fail(source, f"field.{key}", f'{fd[key]!r} needs model = "exact" (the dipole model is Eq. 1 for every object)')
    if image_field_model == field_model:
        image_field_model = None
    if "exact" in (field_model, image_field_model):
        for i, o in enumerate(objects):
            gap = -electrodes.depth_m - (o.position_m[2] + o.radius_m)
            if o.shape == "sphere" and gap < series_min_gap_m(o.radius_m):
                raise _fail(source, f"objects[{i}] ({o.name}).position_mm",
                            f"the sphere's top is {gap * 1e3:.3g} mm under the electrode tips, closer than the exact "
                            f"series' tolerance allows ({series_min_gap_m(o.radius_m) * 1e3:.2g} mm, [field] model = "
                            f"\"exact\"); move it down or use model = \"dipole\"")
    return Scene(name=sc["name"], description=sc.get("description", ""),
                 water_conductivity_s_per_m=sigma_w, tank_size_m=tank_m, water_depth_m=depth,
                 electrodes=electrodes, amplifier=amp, objects=tuple(objects), workspace=workspace,
                 start_box=start_box, image_grid=grid, boundary_images=tk.get("boundary_images", False),
                 side_walls=tk.get("side_walls", False),
                 imperfections=imperfections, task=task, source=source, text=text, field_model=field_model,
                 image_field_model=image_field_model, field_shapes=fd.get("shapes", "dipole"),
                 field_spheres=fd.get("spheres", "series"))


def _interface(source, where, o, sigma_w, *, field_model) -> tuple[float | None, float | None]:
    """An object's interface keys -> (C_dl [F/m^2], R_ct [ohm m^2]) or (None, None)."""
    kind = o.get("interface", "none")
    if kind not in INTERFACES:
        raise _fail(source, f"{where}.interface", f"expected one of {list(INTERFACES)}, got {kind!r}")
    given = [k for k in ("double_layer_uf_per_cm2", "charge_transfer_ohm_cm2") if k in o]
    if kind == "none":
        if given:
            raise _fail(source, f"{where}.{given[0]}", 'needs interface = "double-layer"')
        return None, None
    if o["shape"] != "sphere" or field_model != "exact":
        raise _fail(source, f"{where}.interface", 'a double layer is modelled for a sphere under [field] model = '
                                                  '"exact" only')
    c_dl, r_ct = DOUBLE_LAYER_DEFAULTS["fresh" if sigma_w < 1.0 else "marine"]
    if "double_layer_uf_per_cm2" in o:
        c_dl = _positive(source, f"{where}.double_layer_uf_per_cm2", o["double_layer_uf_per_cm2"]) * 1e-6 / 1e-4
    if "charge_transfer_ohm_cm2" in o:
        r_ct = _positive(source, f"{where}.charge_transfer_ohm_cm2", o["charge_transfer_ohm_cm2"]) * 1e-4
    return c_dl, r_ct


def _rotation(source, where, euler) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    angles = _pair(source, f"{where}.euler_deg", euler, n=3)
    return Rotation.from_euler("xyz", angles, degrees=True).as_matrix()


def _resolve_mesh(source: str, where: str, name: str) -> str:
    """A mesh path relative to the scene file, or to ``models/``."""
    candidates = [Path(name)]
    if not Path(name).is_absolute():
        if source and not source.startswith("<"):
            candidates.insert(0, Path(source).parent / name)
        candidates.append(models_dir() / name)
    for c in candidates:
        if c.is_file():
            return str(c.resolve())
    raise _fail(source, f"{where}.mesh", f"mesh file {name!r} not found (looked in {[str(c) for c in candidates]})")


def mesh_ellipsoid(path: str, *, scale_m: float = 1e-3, source: str = "") -> tuple[tuple[float, float, float], np.ndarray]:
    """The inertia-equivalent solid ellipsoid of a closed mesh: (semi-axes [m], body rotation).

    For a solid ellipsoid of unit density and volume V, the principal moments are
    I_1 = V (b^2 + c^2) / 5 and so on, so a^2 = 5 (I_2 + I_3 - I_1) / (2 V).
    """
    import trimesh
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many types for bad files
        raise SceneError(f"{source or path}: cannot load mesh {path}: {exc}") from None
    mesh.apply_scale(scale_m)
    if not mesh.is_watertight or mesh.volume <= 0:
        raise SceneError(f"{source or path}: mesh {path} is not a closed solid (watertight, positive volume)")
    vol = float(mesh.volume)
    inertia = mesh.moment_inertia  # about the centre of mass, unit density
    moments, axes = np.linalg.eigh(inertia)
    total = moments.sum()
    semi2 = 5.0 * (total - 2.0 * moments) / (2.0 * vol)
    if np.any(semi2 <= 0):
        raise SceneError(f"{source or path}: mesh {path} has a degenerate inertia tensor")
    if np.linalg.det(axes) < 0:
        axes[:, 0] *= -1
    return tuple(float(v) for v in np.sqrt(semi2)), axes


def scenes_dir() -> Path:
    """The built-in scene folder, whether installed or run from a checkout."""
    return Path(str(resources.files("electrolocation.models") / "scenes"))


def models_dir() -> Path:
    return Path(str(resources.files("electrolocation.models")))


def builtin_scenes() -> dict[str, Path]:
    return {p.stem: p for p in sorted(scenes_dir().glob("*.toml"))}


def load_scene(name_or_path: str | Path) -> Scene:
    """A built-in scene by name, or a TOML file by path."""
    builtin = builtin_scenes()
    key = str(name_or_path)
    if key in builtin:
        path = builtin[key]
    else:
        path = Path(key)
        if not path.is_file():
            raise SceneError(f"{key}: no such scene file, and not a built-in scene "
                             f"(built-in: {', '.join(builtin)})")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read scene file: {exc}") from None
    return parse_scene(text, source=str(path))


DEFAULT_SCENE = "large-delrin-fresh"
