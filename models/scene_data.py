"""The scene as data: water, tank, electrodes, amplifier, objects, workspace (SI units).

The frames and units are :mod:`electrolocation.models.scene`'s. A scene is read from a file by
:mod:`electrolocation.models.loader` and written back by :meth:`Scene.to_toml`
(:mod:`electrolocation.models.scene_toml`); one setting is changed by :meth:`Scene.replace`,
which takes the scene file's dotted key in its units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from electrolocation.models.scene_toml import to_toml
from electrolocation.models.schema import (DETECTORS, FIELD_COLUMNS, FIELD_MODELS, FIELD_SHAPES, FIELD_SPHERES,
                                           IDENTIFY_CLASSES, IDENTIFY_HOLDS, LISTS, SETTINGS, SHAPES, TABLE_KEYS, SceneError)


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
    detector: str = "in-phase"      # the detector's output read: "in-phase" (the rig's) or "quadrature" (DETECTORS)

    def __post_init__(self):
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"Amplifier.gain must be > 0, got {self.gain!r}")
        for name in ("input_noise_v", "output_noise_v"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"Amplifier.{name} must be >= 0, got {v!r}")
        if self.detector not in DETECTORS:
            raise ValueError(f"Amplifier.detector must be one of {list(DETECTORS)}, got {self.detector!r}")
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
    ``radius_m`` is the radius, or for ellipsoids and meshes the largest semi-axis. ``euler_deg``:
    the file's angles of an ellipsoid or mesh (its rotation is built from them), kept so that the
    scene is written back exactly (:meth:`Scene.to_toml`).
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
    euler_deg: tuple[float, float, float] | None = None
    # the bulk capacitance (the R-C contrast, models.schema's note above DETECTORS): the sphere's permittivity
    # eps_t [F/m] (efish's C = pi a eps_t / 2), or None (a resistive object)
    permittivity_f_per_m: float | None = None

    def __post_init__(self):
        if self.permittivity_f_per_m is not None and not (math.isfinite(self.permittivity_f_per_m)
                                                          and self.permittivity_f_per_m > 0):
            raise ValueError(f"SceneObject {self.name!r}: permittivity must be > 0, got {self.permittivity_f_per_m!r}")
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



@dataclass(frozen=True)
class Identify:
    """The ``[identify]`` table: the target is not known, and its properties go in the belief
    (electrolocation.estimator.identity). ``classes``: the material classes it can be
    (``schema.IDENTIFY_CLASSES``), equally likely a priori; ``diameter_range_m``: its diameter,
    uniform in log diameter over this range; ``hold``: where a candidate of another size sits
    (``schema.IDENTIFY_HOLDS``: its top where the scene's target's top is, or its centre). ``yaw``: instead,
    a flat ellipsoid's or mesh's yaw, uniform over [0, 180) degrees, its shape, size and material known
    (``classes``, ``diameter_range_m`` empty; estimator.identity_yaw.YawLayers)."""

    classes: tuple[str, ...] = ()
    diameter_range_m: tuple[float, float] | None = None
    hold: str = "top"
    yaw: bool = False

    def __post_init__(self):
        if self.yaw:
            if self.classes or self.diameter_range_m is not None:
                raise ValueError("yaw = true is for a target of known material and size: leave out classes and diameter_mm")
            return
        if not self.classes or len(set(self.classes)) != len(self.classes) or \
                any(c not in IDENTIFY_CLASSES for c in self.classes):
            raise ValueError(f"classes must be one or more of {list(IDENTIFY_CLASSES)}, each once, got {list(self.classes)}")
        if self.diameter_range_m is None:
            raise ValueError("diameter_mm is required (or yaw = true)")
        lo, hi = self.diameter_range_m
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise ValueError(f"diameter_mm must be [low, high] with 0 < low < high, got "
                             f"[{lo * 1e3:g}, {hi * 1e3:g}]")
        if self.hold not in IDENTIFY_HOLDS:
            raise ValueError(f"hold must be one of {list(IDENTIFY_HOLDS)}, got {self.hold!r}")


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
    # and the vertical columns' ([field] columns, FIELD_COLUMNS): "dipole" the depth-resolved line
    # dipoles, "bem" the boundary-element solve with the refined column mesh (docs/bem.md), "series"
    # their exact series between the surface and floor (electrolocation.twin.column_series)
    field_columns: str = "dipole"
    # "target": the first object is a target to localise (Table I);
    # "map": the whole layout is a map the robot localises itself in (Table II).
    task: str = "target"
    # the [[clutter]] tables (models.clutter.ClutterTable) whose objects end ``objects``, in order:
    # the scene file says them so (Scene.to_toml), and its loader makes the objects again
    clutter: tuple = ()
    # the [identify] table (Identify): the target's size and material unknown, in the belief; None: known
    identify: Identify | None = None
    # where the scene was read from (errors name it); not written into its TOML
    source: str = "<memory>"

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
        if self.field_columns not in FIELD_COLUMNS:
            raise ValueError(f"Scene {self.name!r}: field columns must be one of {FIELD_COLUMNS}, got {self.field_columns!r}")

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
        """The scene with its amplifier's fields (SI) changed: ``with_amplifier(gain=1e5)``; an alias of
        ``dataclasses.replace`` on the amplifier, kept for its callers (:meth:`replace` takes the file's keys)."""
        return replace(self, amplifier=replace(self.amplifier, **changes))

    def replace(self, key: str, value) -> "Scene":
        """The scene with one setting changed, named by the scene file's dotted key in its units:
        ``scene.replace("amplifier.gain", 1e5)``, ``scene.replace("water.conductivity_us_per_cm", 500)``,
        ``scene.replace("workspace.x_mm", [-40, 40])``, any key of ``[imperfections]``. The value is
        converted as the loader converts it, and checked by the dataclass it lands in; an unknown key,
        or a value of the wrong kind, raises a :class:`SceneError` that names the key. (The checks
        across tables, an object inside the tank, are the loader's: ``parse_scene(s.to_toml())``.)"""
        return _replaced(self, key, value)

    def to_toml(self) -> str:
        """The scene file of this scene, written from its fields (models.scene_toml):
        ``parse_scene(scene.to_toml(), source=scene.source) == scene``. The source file's comments are
        not kept; ``source`` names the file."""
        return to_toml(self)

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
        """This scene with ``[field] model`` (and ``image_model``) set; ``shapes`` and ``spheres``
        are keys of the exact model only, so another model drops them."""
        for v in (model, image_model):
            if v is not None and v not in FIELD_MODELS:
                raise ValueError(f"Scene.with_field: expected one of {FIELD_MODELS}, got {v!r}")
        keep = model == "exact"          # shapes / spheres are keys of the exact model only
        return replace(self, field_model=model, image_field_model=None if image_model == model else image_model,
                       field_shapes=self.field_shapes if keep else "dipole",
                       field_spheres=self.field_spheres if keep else "series",
                       field_columns=self.field_columns if keep else "dipole")

    def as_ideal(self) -> "Scene":
        """This scene with every imperfection off (``--ideal``)."""
        return replace(self, imperfections=Imperfections.ideal())



def _replaced(scene: Scene, key: str, value) -> Scene:
    """:meth:`Scene.replace`."""
    where = f"{scene.source}: [{key}]"
    if key in LISTS:
        paths, scale = LISTS[key]
        if not (isinstance(value, (list, tuple)) and len(value) == len(paths) and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
            raise SceneError(f"{where} expected a list of {len(paths)} numbers, got {value!r}")
        changes = [(p, float(v) * scale) for p, v in zip(paths, value)]
    elif key in SETTINGS:
        path, scale = SETTINGS[key]
        want = TABLE_KEYS[key.split(".")[0]][key.split(".")[1]]
        if want == (int, float) and (isinstance(value, bool) or not isinstance(value, (int, float))
                                     or not math.isfinite(value)):
            raise SceneError(f"{where} expected a finite number, got {value!r}")
        if want in (str, bool) and not isinstance(value, want) and not (key == "field.image_model" and value is None):
            raise SceneError(f"{where} expected {'a string' if want is str else 'true or false'}, got {value!r}")
        changes = [(path, value if scale is None else float(value) * scale)]
    else:
        raise SceneError(f"{where} not a setting Scene.replace knows; expected one of "
                         f"{sorted([*SETTINGS, *LISTS])}")
    try:
        if key in ("field.model", "field.image_model"):       # as the loader: the exact model's keys go with it
            model, image = (value, scene.image_field_model) if key == "field.model" else (scene.field_model, value)
            if model != "exact" and any(o.double_layer_f_per_m2 is not None for o in scene.objects):
                raise ValueError('an object has a double layer, which is modelled under model = "exact" only')
            if model != "exact" and any(o.permittivity_f_per_m is not None for o in scene.objects):
                raise ValueError('an object has a bulk capacitance, which is modelled under model = "exact" only')
            return scene.with_field(model, image)
        if key in ("field.shapes", "field.spheres", "field.columns") and scene.field_model != "exact" and \
                value != {"field.shapes": "dipole", "field.spheres": "series", "field.columns": "dipole"}[key]:
            raise ValueError(f'{value!r} needs model = "exact" (the dipole model is Eq. 1 for every object)')
        return _set(scene, [(path.split("."), v) for path, v in changes])
    except ValueError as exc:
        raise SceneError(f"{where} {exc}") from None


def _set(obj, changes: list[tuple[list[str], object]]):
    """``obj`` (a frozen dataclass, or a tuple) with the attributes at the paths of ``changes`` set,
    together (a box's two edges move at once)."""
    heads: dict[str, list] = {}
    for parts, value in changes:
        heads.setdefault(parts[0], []).append((parts[1:], value))
    new = {}
    for head, subs in heads.items():
        current = obj[int(head)] if isinstance(obj, tuple) else getattr(obj, head)
        new[head] = subs[0][1] if not subs[0][0] else _set(current, subs)
    if isinstance(obj, tuple):
        return tuple(new.get(str(i), v) for i, v in enumerate(obj))
    return replace(obj, **new)
