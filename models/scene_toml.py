"""Writing a scene back to its file's TOML: :meth:`Scene.to_toml`.

The text is written from the dataclass, every table the loader reads ([scene], [water], [field],
[tank], [electrodes], [amplifier], [[objects]], [[clutter]], [imperfections], [workspace], [start],
[image], [identify]), in the file's units, so that ``parse_scene(scene.to_toml()) == scene`` (with the same
``source``). It is the text an image stores for its scene and a run folder's ``run.json`` names.

Numbers are exact: each is written as the shortest decimal that the loader's own arithmetic
(``value * scale``) turns back into the very same float, not merely a close one. The source file's
comments and layout are not kept (a scene carries its ``source``, the file's name, instead). A
[[clutter]] table is written as a table, and its objects are made again from it when the text is
read. What the writer cannot say exactly:

- an object whose rotation was set in memory without its ``euler_deg`` (the file's angles) is
  written with angles computed from the matrix, which read back to within rounding;
- a mesh target is written by its file (relative to ``models/`` when it lies there), so its text
  reads back only where that file is.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from electrolocation.models.schema import LISTS, MATERIALS_S_PER_M, SETTINGS, models_dir

# the tables in the order a scene file is written (the built-in files' order)
_ORDER = ("scene", "water", "field", "tank", "electrodes", "amplifier", "objects", "clutter", "imperfections",
          "workspace", "start", "image", "identify")
# keys written only when they differ from the loader's default
_DEFAULTS = {"tank.side_walls": False, "field.model": "dipole", "field.image_model": None, "field.shapes": "dipole", "field.spheres": "series"}


def file_number(si: float, scale: float) -> float:
    """The number to write for the SI value ``si`` of a key whose loader computes ``value * scale``:
    the shortest (in ``repr``) of the floats next to ``si / scale`` that gives ``si`` back exactly,
    else ``si / scale`` itself (an SI value no file number gives, as a value computed in memory may be)."""
    si = float(si)
    if scale == 1.0 or not math.isfinite(si):
        return si
    return _exact(si, lambda f: f * scale)


def toml_value(v) -> str:
    """One TOML value: a string, a boolean, a number (``repr``: exact), or a list of them."""
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, int):
        return str(v)
    return repr(float(v))


_NONE = object()
# the tables whose keys, when absent, leave their dataclass's defaults (models.loader): a value at its
# default is not written (an SI default such as 0.01 / sqrt(60) has no file number that gives it exactly)
_DEFAULTED = ("electrodes", "amplifier", "imperfections")


def _part_default(scene, path: str):
    part, _, name = path.partition(".")
    if part not in _DEFAULTED or not name:
        return _NONE
    for f in dataclasses.fields(getattr(scene, part)):
        if f.name == name:
            return _NONE if f.default is dataclasses.MISSING else f.default
    return _NONE


def _get(obj, path: str):
    for part in path.split("."):
        obj = obj[int(part)] if part.isdigit() else getattr(obj, part)
    return obj


def scene_tables(scene) -> dict:
    """The scene as the file's tables: {"scene": {...}, ..., "objects": [{...}, ...], ...}."""
    tables: dict[str, dict] = {}
    for key, (path, scale) in SETTINGS.items():
        table, name = key.split(".")
        v = _get(scene, path)
        if _DEFAULTS.get(key, _NONE) == v or _part_default(scene, path) == v:
            continue
        tables.setdefault(table, {})[name] = v if scale is None else file_number(v, scale)
    for key, (paths, scale) in LISTS.items():
        table, name = key.split(".")
        tables.setdefault(table, {})[name] = [file_number(_get(scene, p), scale) for p in paths]
    field = tables.get("field", {})
    if scene.field_model != "exact":       # shapes / spheres are keys of the exact model only
        field.pop("shapes", None)
        field.pop("spheres", None)
        field.pop("columns", None)
    tables["field"] = {"model": scene.field_model, **field}
    n_generated = sum(t.count for t in scene.clutter)
    explicit = scene.objects[:len(scene.objects) - n_generated]
    generated = scene.objects[len(explicit):]
    groups = [t.name for t in scene.clutter for _ in range(t.count)]
    if [o.group for o in generated] != groups:
        raise ValueError(f"Scene {scene.name!r}: its last {n_generated} objects are not the ones its [[clutter]] "
                         f"tables make (objects changed in memory: replace the clutter tables too, or set clutter=())")
    tables["objects"] = [object_table(o, scene.water_depth_m) for o in explicit]
    if scene.clutter:
        tables["clutter"] = [t.file_values() for t in scene.clutter]
    if scene.identify is not None:
        ident = scene.identify
        if ident.yaw:
            tables["identify"] = {"yaw": True}
        else:
            tables["identify"] = {"classes": list(ident.classes),
                                  "diameter_mm": [file_number(v, 1e-3) for v in ident.diameter_range_m],
                                  "hold": ident.hold}
    return {name: tables[name] for name in _ORDER if name in tables}


def object_table(o, water_depth_m: float) -> dict:
    """One [[objects]] table of the file."""
    d: dict = {"name": o.name, "shape": o.shape}
    if o.shape in ("sphere", "cylinder"):
        d["diameter_mm"] = _diameter_mm(o.radius_m)
    elif o.shape == "ellipsoid":
        d["semi_axes_mm"] = [file_number(v, 1e-3) for v in o.semi_axes_m]
    else:
        d["mesh"] = _mesh_name(o.mesh_file)
        d["mesh_unit_mm"] = file_number(o.mesh_scale, 1e-3)
    if o.shape in ("ellipsoid", "mesh"):
        d["euler_deg"] = list(o.euler_deg) if o.euler_deg is not None else _euler_deg(o.rotation)
    if o.material is not None and MATERIALS_S_PER_M.get(o.material) == o.conductivity_s_per_m:
        d["material"] = o.material
    else:
        d["conductivity_us_per_cm"] = file_number(o.conductivity_s_per_m, 1e-4)
    d["position_mm"] = [file_number(v, 1e-3) for v in o.position_m]
    if o.group is not None:
        d["group"] = o.group
    if o.double_layer_f_per_m2 is not None:
        d["interface"] = "double-layer"
        d["double_layer_uf_per_cm2"] = _exact(o.double_layer_f_per_m2, lambda f: f * 1e-6 / 1e-4)
        d["charge_transfer_ohm_cm2"] = file_number(o.charge_transfer_ohm_m2, 1e-4)
    if o.permittivity_f_per_m is not None:     # the loader's eps_t = 2 C / (pi a), C in nF
        d["capacitance_nf"] = _exact(o.permittivity_f_per_m, lambda c: 2.0 * c * 1e-9 / (math.pi * o.radius_m))
    return d


def _exact(si: float, forward) -> float:
    """:func:`file_number` for a loader that computes ``forward(value)``, linear in the value."""
    def gives(f):                          # the very float, its sign too (0.0 is not -0.0)
        g = forward(f)
        return g == si and math.copysign(1.0, g) == math.copysign(1.0, si)
    first = si / forward(1.0)
    best = first if gives(first) else None
    f = first
    for _ in range(8):                     # a few floats either side
        f = math.nextafter(f, -math.inf)
    for _ in range(17):
        if gives(f) and (best is None or len(repr(f)) < len(repr(best))):
            best = f
        f = math.nextafter(f, math.inf)
    return first if best is None else best


def _diameter_mm(radius_m: float) -> float:
    return _exact(radius_m, lambda f: f * 1e-3 / 2)      # the loader: diameter_mm * 1e-3 / 2


def _mesh_name(path: str) -> str:
    p = Path(path)
    try:
        return p.resolve().relative_to(models_dir().resolve()).as_posix()
    except ValueError:
        return str(p)


def _euler_deg(rotation) -> list[float]:
    # scipy: a lazy load (the loader's own rotation convention, "xyz" in degrees), as in models.loader
    from scipy.spatial.transform import Rotation
    return [float(v) for v in Rotation.from_matrix(np.asarray(rotation, float).reshape(3, 3)).as_euler("xyz", degrees=True)]


def to_toml(scene) -> str:
    """The scene file of ``scene`` (module docstring): TOML that the loader reads back to ``scene``."""
    out = [f"# {scene.name}: written from the scene's data (Scene.to_toml); a scene file's comments are not kept"]
    for name, table in scene_tables(scene).items():
        rows = table if isinstance(table, list) else [table]
        for row in rows:
            out.append("")
            out.append(f"[[{name}]]" if isinstance(table, list) else f"[{name}]")
            out += [f"{k} = {toml_value(v)}" for k, v in row.items() if v is not None]
    return "\n".join(out) + "\n"
