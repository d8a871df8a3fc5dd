"""The scene file's vocabulary: materials, field models, the tables and keys a scene file may
hold, with their types and the scale from the file's units to SI, and the error every bad value
raises. Data only: :mod:`electrolocation.models.scene_data` holds the scene's dataclasses,
:mod:`electrolocation.models.loader` reads a file into them and
:mod:`electrolocation.models.scene_toml` writes them back.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path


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

# [identify] (an unknown target: its size and material in the belief; electrolocation.estimator.identity):
# the material classes a candidate can be, each modelled by one material of MATERIALS_S_PER_M. A metal
# in fresh water and a plastic are both far from the water's 0.016 S/m, so each class's contrast
# factor (sigma - sigma_w) / (sigma + 2 sigma_w) is its limit to 1e-7: +1 (a perfect conductor) and
# -1/2 (a perfect insulator); another metal or plastic of the class reads the same.
IDENTIFY_CLASSES: dict[str, str] = {"conductor": "440C", "insulator": "delrin"}
# "top": every candidate's top where the scene's target's top is (the rig's stand and the paper's
# 3 mm gap under the electrode tips, Fig. 3: what an experimenter sets, whatever the object);
# "centre": every candidate's centre at the target's centre
IDENTIFY_HOLDS = ("top", "centre")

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
# An object's bulk capacitance, the R-C contrast (``[[objects]] capacitance_nf``, with ``resistance_kohm``
# or the material / conductivity for its resistance; electrolocation.twin.sphere.rc_sphere): a sphere given
# as efish-physics-model's "worm", R = 2 / (pi a sigma_t) and C = pi a eps_t / 2. Living tissue and coated
# or painted metal. efish's own examples: a 1 cm worm of 10 kOhm and 10 nF (example-simulation.ipynb), a
# 0.75 cm one of 2.5 kOhm and 50 nF (figures/figures.ipynb). Under [field] model = "exact" only, as the
# double layer.
# [amplifier] detector: the synchronous detector's output the reading is, "in-phase" (the rig's, the
# default) or "quadrature" (the square-wave reference a quarter period earlier: zero for a resistive object,
# the R-C and double-layer objects' phase shift; electrolocation.twin.sphere.detected_coefficients).
DETECTORS = ("in-phase", "quadrature")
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
# [field] columns: the vertical columns as depth-resolved line dipoles ("dipole"), in the boundary-element
# solve ("bem"), or by the exact series of a column spanning the slab between the insulating surface and
# floor ("series": the cosine series in depth and modified Bessel functions, electrolocation.twin.column_series;
# needs [tank] boundary_images, and not with side_walls)
FIELD_COLUMNS = ("dipole", "bem", "series")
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


def fail(source: str, key: str, problem: str) -> SceneError:
    return SceneError(f"{source}: [{key}] {problem}")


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

# The tables of a scene file and their keys' types; [[objects]] and [[clutter]] are arrays of tables
# (OBJECT_KEYS here, models.clutter's for clutter).
TABLE_KEYS: dict[str, dict[str, type | tuple]] = {
    "scene": {"name": str, "description": str, "task": str},
    "water": {"conductivity_us_per_cm": (int, float), "depth_mm": (int, float)},
    "tank": {"size_mm": list, "boundary_images": bool, "side_walls": bool},
    "field": {"model": str, "image_model": str, "shapes": str, "spheres": str, "columns": str},
    "electrodes": {"emitter_spacing_mm": (int, float), "sensor_spacing_mm": (int, float),
                   "depth_mm": (int, float), "wire_diameter_mm": (int, float),
                   "exposed_length_mm": (int, float), "interface_impedance_ohm": (int, float),
                   "drive_v_rms": (int, float), "drive_hz": (int, float)},
    "amplifier": {"gain": (int, float), "input_noise_uv": (int, float),
                  "output_noise_mv": (int, float), "rail_v": (int, float),
                  "lowpass_tau_ms": (int, float), "detector": str},
    "workspace": {"x_mm": list, "y_mm": list},
    "start": {"x_mm": list, "y_mm": list},
    "image": {"half_width_mm": (int, float), "step_mm": (int, float)},
    "imperfections": {"enabled": bool, **{k: (int, float) for k in IMPERFECTION_KEYS}},
    "identify": {"classes": list, "diameter_mm": list, "hold": str, "yaw": bool},
}
OBJECT_KEYS = {"name": str, "shape": str, "material": str, "conductivity_us_per_cm": (int, float),
               "diameter_mm": (int, float), "position_mm": list, "semi_axes_mm": list,
               "euler_deg": list, "mesh": str, "mesh_unit_mm": (int, float), "group": str,
               "interface": str, "double_layer_uf_per_cm2": (int, float), "charge_transfer_ohm_cm2": (int, float),
               "capacitance_nf": (int, float), "resistance_kohm": (int, float)}
REQUIRED_KEYS = {"scene": ("name",), "water": ("conductivity_us_per_cm", "depth_mm"),
                 "amplifier": ("gain", "input_noise_uv", "output_noise_mv"),
                 "workspace": ("x_mm", "y_mm"), "image": ("half_width_mm", "step_mm")}


# The scene file's keys of one value, each with where it lands in the Scene (a dotted attribute path)
# and the scale from the file's unit to SI (the loader's ``value * scale``; None: not a number, taken
# as it is). Scene.replace and the writer (models.scene_toml) take them from here.
SETTINGS: dict[str, tuple[str, float | None]] = {
    "scene.name": ("name", None),
    "scene.description": ("description", None),
    "scene.task": ("task", None),
    "water.conductivity_us_per_cm": ("water_conductivity_s_per_m", 1e-4),
    "water.depth_mm": ("water_depth_m", 1e-3),
    "tank.boundary_images": ("boundary_images", None),
    "tank.side_walls": ("side_walls", None),
    "field.model": ("field_model", None),
    "field.image_model": ("image_field_model", None),
    "field.shapes": ("field_shapes", None),
    "field.spheres": ("field_spheres", None),
    "field.columns": ("field_columns", None),
    **{f"electrodes.{key}": (f"electrodes.{key.removesuffix('_mm') + '_m' if key.endswith('_mm') else key}",
                             1e-3 if key.endswith("_mm") else 1.0)
       for key in TABLE_KEYS["electrodes"]},
    "amplifier.gain": ("amplifier.gain", 1.0),
    "amplifier.input_noise_uv": ("amplifier.input_noise_v", 1e-6),
    "amplifier.output_noise_mv": ("amplifier.output_noise_v", 1e-3),
    "amplifier.rail_v": ("amplifier.rail_v", 1.0),
    "amplifier.lowpass_tau_ms": ("amplifier.lowpass_tau_s", 1e-3),
    "amplifier.detector": ("amplifier.detector", None),
    "image.half_width_mm": ("image_grid.half_width_m", 1e-3),
    "image.step_mm": ("image_grid.step_m", 1e-3),
    "imperfections.enabled": ("imperfections.enabled", None),
    **{f"imperfections.{key}": (f"imperfections.{field}", scale) for key, (field, scale) in IMPERFECTION_KEYS.items()},
}
# ... and its keys of a list of numbers: (the attribute paths of its entries, scale)
LISTS: dict[str, tuple[tuple[str, ...], float]] = {
    "tank.size_mm": (("tank_size_m.0", "tank_size_m.1"), 1e-3),
    "workspace.x_mm": (("workspace.x_min_m", "workspace.x_max_m"), 1e-3),
    "workspace.y_mm": (("workspace.y_min_m", "workspace.y_max_m"), 1e-3),
    "start.x_mm": (("start_box.x_min_m", "start_box.x_max_m"), 1e-3),
    "start.y_mm": (("start_box.y_min_m", "start_box.y_max_m"), 1e-3),
}


def models_dir() -> Path:
    """The models folder (scene files, assets, MJCF), whether installed or run from a checkout."""
    return Path(str(resources.files("electrolocation.models")))
