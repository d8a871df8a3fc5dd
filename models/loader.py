"""Reading a scene file (TOML) into a :class:`~electrolocation.models.scene_data.Scene`.

A scene file speaks millimetres, microsiemens per centimetre and microvolts, the units of the
paper; :func:`parse_scene` converts once, at this edge, and checks every table, key, type and
range, naming the file, the key and the problem. Generated clutter is
:mod:`electrolocation.models.clutter`'s.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from electrolocation.models import clutter
from electrolocation.models.scene_data import (Amplifier, Box, Electrodes, Identify, ImageGrid, Imperfections, Scene,
                                               SceneObject)
from electrolocation.models.schema import (DETECTORS, DOUBLE_LAYER_DEFAULTS, FIELD_COLUMNS, FIELD_MODELS, FIELD_SHAPES,
                                           FIELD_SPHERES, IDENTIFY_CLASSES, IMPERFECTION_KEYS, INTERFACES, MATERIALS_S_PER_M,
                                           OBJECT_KEYS, REQUIRED_KEYS,
                                           SHAPES, TABLE_KEYS, SceneError, fail, models_dir, series_min_gap_m)


def _typename(t) -> str:
    if isinstance(t, tuple):
        return "a number"
    return {str: "a string", list: "a list", bool: "true or false"}.get(t, t.__name__)


def _check_type(source, key, value, t):
    if t == (int, float) and isinstance(value, bool):
        raise fail(source, key, f"expected a number, got {value!r}")
    if not isinstance(value, t):
        raise fail(source, key, f"expected {_typename(t)}, got {type(value).__name__} {value!r}")
    if t == (int, float) and not math.isfinite(value):
        raise fail(source, key, f"expected a finite number, got {value!r}")


def _pair(source, key, value, *, n=2, positive=False) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise fail(source, key, f"expected a list of {n} numbers, got {value!r}")
    if positive and any(v <= 0 for v in value):
        raise fail(source, key, f"sizes must be > 0, got {value!r}")
    return tuple(float(v) for v in value)


def _interval(source, key, value) -> tuple[float, float]:
    lo, hi = _pair(source, key, value)
    if not lo < hi:
        raise fail(source, key, f"expected [min, max] with min < max, got {value!r}")
    return lo, hi


def _positive(source, key, value, *, allow_zero=False):
    if value < 0 or (value == 0 and not allow_zero):
        raise fail(source, key, f"must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return float(value)


def parse_scene(text: str, source: str = "<string>") -> Scene:
    """Parse a scene from TOML text. Errors name ``source``, the key and the problem."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{source}: not valid TOML: {exc}") from None
    known = set(TABLE_KEYS) | {"objects", "clutter"}
    for table in raw:
        if table not in known:
            raise fail(source, table, f"unknown table; expected one of {sorted(known)}")
    for table, keys in TABLE_KEYS.items():
        sub = raw.get(table, {})
        if not isinstance(sub, dict):
            raise fail(source, table, "expected a table")
        for k, v in sub.items():
            if k not in keys:
                raise fail(source, f"{table}.{k}", f"unknown key; expected one of {sorted(keys)}")
            _check_type(source, f"{table}.{k}", v, keys[k])
        for k in REQUIRED_KEYS.get(table, ()):
            if k not in sub:
                raise fail(source, f"{table}.{k}", "missing required key")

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
        raise fail(source, "electrodes.depth_mm", f"electrode tips ({electrodes.depth_m*1e3:g} mm) must be above the floor ({depth*1e3:g} mm)")

    if am["gain"] <= 0:
        raise fail(source, "amplifier.gain", f"must be > 0, got {am['gain']!r}")
    amp = Amplifier(
        gain=float(am["gain"]),
        input_noise_v=_positive(source, "amplifier.input_noise_uv", am["input_noise_uv"], allow_zero=True) * 1e-6,
        output_noise_v=_positive(source, "amplifier.output_noise_mv", am["output_noise_mv"], allow_zero=True) * 1e-3,
        rail_v=_positive(source, "amplifier.rail_v", am.get("rail_v", 10.0)),
        lowpass_tau_s=_positive(source, "amplifier.lowpass_tau_ms", am.get("lowpass_tau_ms", 10.0)) * 1e-3,
        detector=_detector(source, am.get("detector", "in-phase")),
    )

    half_x, half_y = tank_m[0] / 2, tank_m[1] / 2
    ws_x = _interval(source, "workspace.x_mm", raw["workspace"]["x_mm"])
    ws_y = _interval(source, "workspace.y_mm", raw["workspace"]["y_mm"])
    workspace = Box(ws_x[0] * 1e-3, ws_x[1] * 1e-3, ws_y[0] * 1e-3, ws_y[1] * 1e-3)
    reach = max(electrodes.emitter_spacing_m, electrodes.sensor_spacing_m) / 2 + 0.005  # as Scene.tank_box
    if (workspace.x_min_m - reach < -half_x or workspace.x_max_m + reach > half_x
            or workspace.y_min_m - reach < -half_y or workspace.y_max_m + reach > half_y):
        raise fail(source, "workspace", "the electrodes would come within 5 mm of the tank walls at the "
                                         "workspace edge")
    st = raw.get("start", {})
    st_x = _interval(source, "start.x_mm", st["x_mm"]) if "x_mm" in st else ws_x
    st_y = _interval(source, "start.y_mm", st["y_mm"]) if "y_mm" in st else ws_y
    start_box = Box(st_x[0] * 1e-3, st_x[1] * 1e-3, st_y[0] * 1e-3, st_y[1] * 1e-3)
    if not (workspace.contains([start_box.x_min_m, start_box.y_min_m]) and
            workspace.contains([start_box.x_max_m, start_box.y_max_m])):
        raise fail(source, "start", "the start box must lie inside the workspace")
    try:
        grid = ImageGrid(_positive(source, "image.half_width_mm", im["half_width_mm"]) * 1e-3,
                         _positive(source, "image.step_mm", im["step_mm"]) * 1e-3)
    except ValueError as exc:
        raise fail(source, "image", str(exc)) from None

    objs_raw = raw.get("objects", [])
    if not isinstance(objs_raw, list) or not objs_raw:
        raise fail(source, "objects", "expected at least one [[objects]] entry")
    objects: list[SceneObject] = []
    names: set[str] = set()
    for i, o in enumerate(objs_raw):
        where = f"objects[{i}]"
        if not isinstance(o, dict):
            raise fail(source, where, "expected a table")
        for k, v in o.items():
            if k not in OBJECT_KEYS:
                raise fail(source, f"{where}.{k}", f"unknown key; expected one of {sorted(OBJECT_KEYS)}")
            _check_type(source, f"{where}.{k}", v, OBJECT_KEYS[k])
        for k in ("shape", "position_mm"):
            if k not in o:
                raise fail(source, f"{where}.{k}", "missing required key")
        name = o.get("name", f"object{i}")
        where = f"objects[{i}] ({name})"
        if o["shape"] not in SHAPES:
            raise fail(source, f"{where}.shape", f"expected one of {list(SHAPES)}, got {o['shape']!r}")
        need = {"sphere": "diameter_mm", "cylinder": "diameter_mm", "ellipsoid": "semi_axes_mm", "mesh": "mesh"}
        if need[o["shape"]] not in o:
            raise fail(source, f"{where}.{need[o['shape']]}", f"missing required key for a {o['shape']}")
        if ("material" in o) + ("conductivity_us_per_cm" in o) + ("resistance_kohm" in o) != 1:
            raise fail(source, where, "give exactly one of 'material', 'conductivity_us_per_cm' or 'resistance_kohm'")
        if "material" in o:
            if o["material"] not in MATERIALS_S_PER_M:
                raise fail(source, f"{where}.material",
                            f"unknown material {o['material']!r}; known: {sorted(MATERIALS_S_PER_M)}")
            sigma_t = MATERIALS_S_PER_M[o["material"]]
        elif "conductivity_us_per_cm" in o:
            sigma_t = _positive(source, f"{where}.conductivity_us_per_cm", o["conductivity_us_per_cm"], allow_zero=True) * 1e-4
        semi, rot, mesh_file, mesh_scale, euler = None, None, None, 1e-3, None
        if o["shape"] in ("sphere", "cylinder"):
            radius = _positive(source, f"{where}.diameter_mm", o["diameter_mm"]) * 1e-3 / 2
        else:
            euler = _pair(source, f"{where}.euler_deg", o.get("euler_deg", [0, 0, 0]), n=3)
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
        sigma_t, eps_t = _bulk_rc(source, where, o, radius, sigma_t if "resistance_kohm" not in o else None,
                                  field_model=raw.get("field", {}).get("model", "dipole"))
        pos_raw = o["position_mm"]
        if o["shape"] == "cylinder" and isinstance(pos_raw, list) and len(pos_raw) == 2:
            pos_raw = [*pos_raw, -depth * 1e3 / 2]
        pos = tuple(v * 1e-3 for v in _pair(source, f"{where}.position_mm", pos_raw, n=3))
        x, y, z = pos
        if abs(x) + radius > half_x or abs(y) + radius > half_y:
            raise fail(source, f"{where}.position_mm", "object lies outside the tank")
        solid = o["shape"] != "cylinder"
        half_z = radius
        if semi is not None:  # vertical half-extent of the rotated ellipsoid
            half_z = float(np.sqrt(np.sum((np.asarray(rot).reshape(3, 3)[2] * np.asarray(semi)) ** 2)))
        if solid and (z + half_z > 0 or z - half_z < -depth):
            raise fail(source, f"{where}.position_mm", f"{o['shape']} must lie wholly under water and above the floor")
        if solid and z + half_z > -electrodes.depth_m:
            raise fail(source, f"{where}.position_mm",
                        f"{o['shape']} top is above the electrode tips: the carriage would hit it")
        if name in names:
            raise fail(source, f"{where}.name", f"duplicate object name {name!r}")
        names.add(name)
        c_dl, r_ct = _interface(source, where, o, sigma_w, field_model=raw.get("field", {}).get("model", "dipole"))
        obj = SceneObject(name=name, shape=o["shape"], position_m=pos, radius_m=radius,
                          conductivity_s_per_m=sigma_t, material=o.get("material"), semi_axes_m=semi,
                          rotation=rot, mesh_file=mesh_file, mesh_scale=mesh_scale, group=o.get("group"),
                          double_layer_f_per_m2=c_dl, charge_transfer_ohm_m2=r_ct, euler_deg=euler,
                          permittivity_f_per_m=eps_t)
        objects.append(obj)
    # overlaps and generated clutter (models.clutter): spatial look-ups, not every pair
    hit = clutter.first_overlap(objects)
    if hit is not None:
        j, i = hit
        raise fail(source, f"objects[{j}] ({objects[j].name})", f"overlaps object {objects[i].name!r}")
    tables: tuple = ()
    if "clutter" in raw:
        tables, made = clutter.clutter_tables(raw["clutter"], source=source, placed=objects, tank_m=tank_m,
                                              water_depth_m=depth, electrode_depth_m=electrodes.depth_m)
        objects += made

    imp_raw = raw.get("imperfections", {})
    imperfections = Imperfections(
        enabled=imp_raw.get("enabled", True),
        **{field: (float(imp_raw[key]) if key == "sensor_misalignment_um" else
                   _positive(source, f"imperfections.{key}", imp_raw[key], allow_zero=True)) * scale
           for key, (field, scale) in IMPERFECTION_KEYS.items() if key in imp_raw})

    task = sc.get("task", "target")
    if task not in ("target", "map"):
        raise fail(source, "scene.task", f"expected 'target' or 'map', got {task!r}")
    fd = raw.get("field", {})
    for key in ("model", "image_model"):
        if key in fd and fd[key] not in FIELD_MODELS:
            raise fail(source, f"field.{key}", f"expected one of {list(FIELD_MODELS)}, got {fd[key]!r}")
    field_model = fd.get("model", "dipole")
    image_field_model = fd.get("image_model")
    for key, allowed, default in (("shapes", FIELD_SHAPES, "dipole"), ("spheres", FIELD_SPHERES, "series"),
                                  ("columns", FIELD_COLUMNS, "dipole")):
        if key in fd and fd[key] not in allowed:
            raise fail(source, f"field.{key}", f"expected one of {list(allowed)}, got {fd[key]!r}")
        if fd.get(key, default) != default and field_model != "exact":
            raise fail(source, f"field.{key}", f'{fd[key]!r} needs model = "exact" (the dipole model is Eq. 1 for every object)')
    if fd.get("columns") == "series" and field_model == "exact":
        # the series is the column between the two insulating planes; the side walls' images of a
        # column and its emitters are not that geometry (electrolocation.twin.column_series)
        if not tk.get("boundary_images", False):
            raise fail(source, "field.columns", '"series" needs [tank] boundary_images = true (the column spans the '
                       'water between the insulating surface and floor)')
        if tk.get("side_walls", False):
            raise fail(source, "field.columns", '"series" with [tank] side_walls = true is not supported (the walls\' '
                       'images break the column-between-two-planes geometry the series solves)')
    if image_field_model == field_model:
        image_field_model = None
    if "exact" in (field_model, image_field_model):
        for i, o in enumerate(objects):
            gap = -electrodes.depth_m - (o.position_m[2] + o.radius_m)
            if o.shape == "sphere" and gap < series_min_gap_m(o.radius_m):
                raise fail(source, f"objects[{i}] ({o.name}).position_mm",
                            f"the sphere's top is {gap * 1e3:.3g} mm under the electrode tips, closer than the exact "
                            f"series' tolerance allows ({series_min_gap_m(o.radius_m) * 1e3:.2g} mm, [field] model = "
                            f"\"exact\"); move it down or use model = \"dipole\"")
    identify = _identify(source, raw.get("identify"), objects, task, electrodes, depth,
                         exact="exact" in (field_model, image_field_model))
    return Scene(name=sc["name"], description=sc.get("description", ""),
                 water_conductivity_s_per_m=sigma_w, tank_size_m=tank_m, water_depth_m=depth,
                 electrodes=electrodes, amplifier=amp, objects=tuple(objects), workspace=workspace,
                 start_box=start_box, image_grid=grid, boundary_images=tk.get("boundary_images", False),
                 side_walls=tk.get("side_walls", False),
                 imperfections=imperfections, task=task, source=source, clutter=tables, field_model=field_model,
                 image_field_model=image_field_model, field_shapes=fd.get("shapes", "dipole"),
                 field_spheres=fd.get("spheres", "series"), field_columns=fd.get("columns", "dipole"),
                 identify=identify)


def _identify(source, raw, objects, task, electrodes, water_depth_m, *, exact: bool):
    """The [identify] table (models.scene_data.Identify), or None; every problem one SceneError
    naming the file and the key."""
    if raw is None:
        return None
    if task != "target":
        raise fail(source, "identify", "a map (task 'map') has no one target to identify")
    if not objects:
        raise fail(source, "identify", "the scene has no target (no [[objects]])")
    t = objects[0]
    if "yaw" in raw:
        return _identify_yaw(source, raw, t)
    if t.shape != "sphere":
        raise fail(source, "identify", f"the target is a {t.shape}; its diameter and material class are identified "
                                       f"for spheres so far (an elongated target's yaw: yaw = true)")
    for key in ("classes", "diameter_mm"):
        if key not in raw:
            raise fail(source, f"identify.{key}", "missing required key")
    classes = raw["classes"]
    if not (classes and all(isinstance(c, str) for c in classes)):
        raise fail(source, "identify.classes", f"expected a list of class names from {list(IDENTIFY_CLASSES)}, "
                                               f"got {classes!r}")
    lo, hi = _pair(source, "identify.diameter_mm", raw["diameter_mm"], positive=True)
    try:
        ident = Identify(tuple(classes), (lo * 1e-3, hi * 1e-3), raw.get("hold", "top"))
    except ValueError as exc:
        raise fail(source, "identify", str(exc)) from None
    r_max = ident.diameter_range_m[1] / 2
    top = t.position_m[2] + t.radius_m
    centre = top - r_max if ident.hold == "top" else t.position_m[2]
    gap = -electrodes.depth_m - (centre + r_max)
    need = series_min_gap_m(r_max) if exact else 0.0
    if gap < need:
        raise fail(source, "identify.diameter_mm", f"the largest candidate ({hi:g} mm, held by its "
                                                   f"{ident.hold}) would reach {gap * 1e3:.3g} mm from the electrode "
                                                   f"tips, closer than {need * 1e3:.2g} mm")
    if centre - r_max < -water_depth_m:
        raise fail(source, "identify.diameter_mm", f"the largest candidate ({hi:g} mm, held by its {ident.hold}) "
                                                   f"would go through the tank's floor")
    return ident


# [identify] yaw = true: the target's long axis is horizontal within this [rad] (a capsule lying on the
# stand) and longer than its other axes by at least this factor (a yaw to find: a sphere has none)
YAW_LEVEL_TOL_RAD = 1e-6
YAW_MIN_ELONGATION = 1.05


def target_yaw_rad(obj) -> float:
    """The yaw [rad, in [0, pi)] of an ellipsoid's or mesh's long axis (its largest semi-axis's
    direction in the tank frame, projected on the horizontal): the angle from +x toward +y."""
    a = np.asarray(obj.rotation_matrix, float)[:, int(np.argmax(obj.semi_axes_m))]
    return float(np.mod(np.arctan2(a[1], a[0]), np.pi))


def _identify_yaw(source, raw, t):
    """[identify] yaw = true: the checks of an elongated target whose yaw goes in the belief."""
    if raw["yaw"] is not True:
        raise fail(source, "identify.yaw", f"expected true (the target's yaw in the belief) or no key, got {raw['yaw']!r}")
    extra = [k for k in ("classes", "diameter_mm", "hold") if k in raw]
    if extra:
        raise fail(source, f"identify.{extra[0]}", "not with yaw = true: the yaw is estimated for a target of known "
                                                   "material and size (leave out classes, diameter_mm and hold)")
    if t.shape not in ("ellipsoid", "mesh"):
        raise fail(source, "identify.yaw", f"the target is a {t.shape}; a yaw needs an elongated target "
                                           f"(an ellipsoid or a mesh)")
    semi = np.asarray(t.semi_axes_m, float)
    k = int(np.argmax(semi))
    axis = np.asarray(t.rotation_matrix, float)[:, k]
    if abs(axis[2]) > YAW_LEVEL_TOL_RAD:
        raise fail(source, "identify.yaw", f"the target's long axis is tilted {np.degrees(np.arcsin(min(1.0, abs(axis[2])))):.3g} "
                                           f"degrees from the horizontal; the yaw is estimated for a target lying flat")
    if semi[k] < YAW_MIN_ELONGATION * float(np.delete(semi, k).max()):
        raise fail(source, "identify.yaw", f"the target's long axis ({2e3 * semi[k]:.3g} mm) is not longer than its others "
                                           f"({2e3 * float(np.delete(semi, k).max()):.3g} mm) by {YAW_MIN_ELONGATION:g}x: "
                                           f"it has no yaw to find")
    return Identify(yaw=True)


def _detector(source, value) -> str:
    if not isinstance(value, str) or value not in DETECTORS:
        raise fail(source, "amplifier.detector", f"expected one of {list(DETECTORS)}, got {value!r}")
    return value


def _bulk_rc(source, where, o, radius_m, sigma_t, *, field_model) -> tuple[float, float | None]:
    """An object's R-C keys -> (sigma_t [S/m], eps_t [F/m] or None). ``resistance_kohm`` (in place of a
    material or conductivity) and ``capacitance_nf`` are efish-physics-model's R = 2 / (pi a sigma_t) and
    C = pi a eps_t / 2 of a sphere of radius a (models.schema, twin.sphere.rc_sphere)."""
    if "capacitance_nf" not in o and "resistance_kohm" not in o:
        return sigma_t, None
    key = "capacitance_nf" if "capacitance_nf" in o else "resistance_kohm"
    if o["shape"] != "sphere" or field_model != "exact":
        raise fail(source, f"{where}.{key}", 'an R-C contrast (a bulk capacitance) is modelled for a sphere under '
                                             '[field] model = "exact" only')
    if "capacitance_nf" not in o:
        raise fail(source, f"{where}.resistance_kohm", "needs capacitance_nf (an R-C object; else give its "
                                                       "conductivity_us_per_cm)")
    if "resistance_kohm" in o:
        sigma_t = 2.0 / (math.pi * radius_m * _positive(source, f"{where}.resistance_kohm", o["resistance_kohm"]) * 1e3)
    eps_t = 2.0 * _positive(source, f"{where}.capacitance_nf", o["capacitance_nf"]) * 1e-9 / (math.pi * radius_m)
    return sigma_t, eps_t


def _interface(source, where, o, sigma_w, *, field_model) -> tuple[float | None, float | None]:
    """An object's interface keys -> (C_dl [F/m^2], R_ct [ohm m^2]) or (None, None)."""
    kind = o.get("interface", "none")
    if kind not in INTERFACES:
        raise fail(source, f"{where}.interface", f"expected one of {list(INTERFACES)}, got {kind!r}")
    given = [k for k in ("double_layer_uf_per_cm2", "charge_transfer_ohm_cm2") if k in o]
    if kind == "none":
        if given:
            raise fail(source, f"{where}.{given[0]}", 'needs interface = "double-layer"')
        return None, None
    if o["shape"] != "sphere" or field_model != "exact":
        raise fail(source, f"{where}.interface", 'a double layer is modelled for a sphere under [field] model = '
                                                  '"exact" only')
    c_dl, r_ct = DOUBLE_LAYER_DEFAULTS["fresh" if sigma_w < 1.0 else "marine"]
    if "double_layer_uf_per_cm2" in o:
        c_dl = _positive(source, f"{where}.double_layer_uf_per_cm2", o["double_layer_uf_per_cm2"]) * 1e-6 / 1e-4
    if "charge_transfer_ohm_cm2" in o:
        r_ct = _positive(source, f"{where}.charge_transfer_ohm_cm2", o["charge_transfer_ohm_cm2"]) * 1e-4
    return c_dl, r_ct


def _rotation(source, where, euler) -> np.ndarray:
    # scipy and trimesh are loaded where they are used (the documented lazy loads: `import` of the
    # scene module, which every command does, stays light)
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
    raise fail(source, f"{where}.mesh", f"mesh file {name!r} not found (looked in {[str(c) for c in candidates]})")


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
