"""Generated clutter: the ``[[clutter]]`` tables of a scene file.

A table describes many objects at once (stones, shells, debris, gravel) and a seed; the
loader (:func:`electrolocation.models.scene.parse_scene`) turns each table into that many
:class:`~electrolocation.models.scene.SceneObject` after the explicit ``[[objects]]``,
deterministically from the seed. Keys (scene-file units, like ``[[objects]]``):

=====================  =========================================================================
``name``               prefix of the objects' names (``<name>_00000``, ...); default ``clutter<N>``
``count``              how many objects, 1 .. :data:`MAX_OBJECTS` (for the whole scene)
``seed``               integer >= 0: the same seed, the same objects
``x_mm``, ``y_mm``     [min, max]: the objects' centres lie in this box
``depth_mm``           [top, bottom] below the surface: each solid object lies wholly in this
                       band (a vertical cylinder spans the water column and ignores it)
``diameter_mm``        [min, max], drawn uniformly; an ellipsoid's largest axis
``shapes``             any of ``sphere``, ``cylinder`` (vertical), ``ellipsoid``; default sphere
``shape_weights``      relative frequency of each shape; default equal
``aspect``             [min, max] for ellipsoids: each smaller axis over the largest, uniform;
                       default [0.5, 1]; orientations are uniform random rotations
``materials``          names from the materials table, with ``material_weights`` (default equal)
``conductivity_us_per_cm``  or [min, max], drawn log-uniformly (conductivities span decades)
``min_separation_mm``  smallest gap between the surfaces of two objects (bounding spheres; for a
                       cylinder the horizontal gap), against every object of the scene; default 0
=====================  =========================================================================

Placement is random sequential: candidates are drawn in batches of :data:`BATCH` with every
attribute, and a candidate is kept unless it comes closer than the separation to an object
already placed or to an earlier candidate of its batch (found with a k-d tree, so 10,000 objects
take well under a second). Because the batch size never depends on ``count``, the first k
objects of a table are the same whatever its count: the 5-stone scene is the 50-stone scene's
first five stones. Every value is rounded (positions and sizes to 1 um, angles to 1e-6 degree,
conductivities to 6 digits) before it is converted to SI, exactly as the loader converts a
number written in a file, so the expanded scene (:func:`expand_scene_text`) loads to the very
same objects.

Errors name the table and the key, in the loader's style:
``scene.toml: [clutter[0] (stones).count] 30000 is over the maximum of 20000 objects``.

A scene keeps each table as a :class:`ClutterTable` (``Scene.clutter``) beside the objects it made,
and writes the table back, not the objects (``Scene.to_toml``). scipy's k-d tree and rotations are
imported where they are used (lazy loads: a scene without clutter or ellipsoids never needs them).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace

import numpy as np

from electrolocation.models.scene_data import SceneObject
from electrolocation.models.scene_toml import toml_value
from electrolocation.models.schema import MATERIALS_S_PER_M, SceneError

MAX_OBJECTS = 20_000          # per scene, explicit and generated together
BATCH = 1024                  # candidates drawn at a time (fixed: the first k objects never depend on count)
MAX_CANDIDATES_PER_OBJECT = 200
CLUTTER_SHAPES = ("sphere", "cylinder", "ellipsoid")
# Random sequential adsorption of equal discs jams at a covered fraction of 0.547 (Feder 1980); the
# closest packing of discs covers 0.9069. A count needing more than the latter is refused at once.
_HEX_PACKING = math.pi / (2.0 * math.sqrt(3.0))

_KEYS = {"name": str, "count": int, "seed": int, "x_mm": list, "y_mm": list, "depth_mm": list,
         "diameter_mm": list, "shapes": list, "shape_weights": list, "aspect": list, "materials": list,
         "material_weights": list, "conductivity_us_per_cm": list, "min_separation_mm": (int, float)}
_REQUIRED = ("count", "seed", "x_mm", "y_mm", "depth_mm", "diameter_mm")


@dataclass(frozen=True)
class ClutterTable:
    """One [[clutter]] table as checked, its defaults filled in (file units): what a scene keeps
    (``Scene.clutter``) and writes back (:meth:`file_values`); its objects follow from it."""

    name: str
    count: int
    seed: int
    x_mm: tuple[float, float]
    y_mm: tuple[float, float]
    depth_mm: tuple[float, float]
    diameter_mm: tuple[float, float]
    shapes: tuple[str, ...] = ("sphere",)
    shape_weights: tuple[float, ...] | None = None
    aspect: tuple[float, float] = (0.5, 1.0)
    materials: tuple[str, ...] | None = None
    material_weights: tuple[float, ...] | None = None
    conductivity_us_per_cm: tuple[float, float] | None = None
    min_separation_mm: float = 0.0

    def file_values(self) -> dict:
        """The table as a scene file writes it (keys left at their default are written too, but for
        the weights, whose default is "equal")."""
        d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}
        return {k: v for k, v in d.items() if v is not None}


class _Where:
    def __init__(self, source: str, index: int, name: str):
        self.source, self.index, self.name = source, index, name

    def fail(self, key: str | None, problem: str) -> SceneError:
        where = f"clutter[{self.index}] ({self.name})" + (f".{key}" if key else "")
        return SceneError(f"{self.source}: [{where}] {problem}")


def _numbers(w: _Where, key: str, value, *, n: int | None = 2, positive: bool = False) -> list[float]:
    ok = isinstance(value, list) and (n is None or len(value) == n) and len(value) > 0 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    if not ok:
        raise w.fail(key, f"expected a list of {n if n else 'one or more'} numbers, got {value!r}")
    if positive and any(v <= 0 for v in value):
        raise w.fail(key, f"values must be > 0, got {value!r}")
    return [float(v) for v in value]


def _range(w: _Where, key: str, value, *, positive=False, strict=True) -> tuple[float, float]:
    lo, hi = _numbers(w, key, value, positive=positive)
    if lo > hi or (strict and lo == hi):
        raise w.fail(key, f"expected [min, max] with min {'<' if strict else '<='} max, got {value!r}"
                          + (" (an empty region)" if strict else ""))
    return lo, hi


def _weights(w: _Where, key: str, value, n: int, of: str) -> np.ndarray:
    if value is None:
        return np.full(n, 1.0 / n)
    v = _numbers(w, key, value, n=None)
    if len(v) != n:
        raise w.fail(key, f"expected {n} weights, one per entry of '{of}', got {len(v)}")
    if any(x < 0 for x in v) or sum(v) <= 0:
        raise w.fail(key, f"weights must be >= 0 and not all 0, got {value!r}")
    a = np.array(v)
    return a / a.sum()


class _Table:
    """One [[clutter]] table, checked."""

    def __init__(self, raw, w: _Where, *, tank_m, water_depth_m: float, electrode_depth_m: float):
        if not isinstance(raw, dict):
            raise w.fail(None, "expected a table")
        for k, v in raw.items():
            if k not in _KEYS:
                raise w.fail(k, f"unknown key; expected one of {sorted(_KEYS)}")
            t = _KEYS[k]
            bad = isinstance(v, bool) or not isinstance(v, t)
            if bad:
                kind = {str: "a string", int: "a whole number", list: "a list"}.get(t, "a number")
                raise w.fail(k, f"expected {kind}, got {type(v).__name__} {v!r}")
        for k in _REQUIRED:
            if k not in raw:
                raise w.fail(k, "missing required key")
        self.w = w
        self.name = raw.get("name", w.name)
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", self.name):
            raise w.fail("name", f"use letters, digits, '_', '-' or '.', got {self.name!r}")
        self.count = raw["count"]
        if self.count < 1:
            raise w.fail("count", f"must be >= 1, got {self.count}")
        if self.count > MAX_OBJECTS:
            raise w.fail("count", f"{self.count} is over the maximum of {MAX_OBJECTS} objects per scene")
        self.seed = raw["seed"]
        if self.seed < 0:
            raise w.fail("seed", f"must be >= 0, got {self.seed}")
        self.x_mm = _range(w, "x_mm", raw["x_mm"])
        self.y_mm = _range(w, "y_mm", raw["y_mm"])
        self.d_mm = _range(w, "diameter_mm", raw["diameter_mm"], positive=True, strict=False)
        top, bottom = _range(w, "depth_mm", raw["depth_mm"])
        self.depth_mm = (top, bottom)
        shapes = raw.get("shapes", ["sphere"])
        if not shapes or not all(isinstance(s, str) for s in shapes):
            raise w.fail("shapes", f"expected a list of shape names, got {shapes!r}")
        for s in shapes:
            if s not in CLUTTER_SHAPES:
                raise w.fail("shapes", f"unknown shape {s!r}; expected any of {list(CLUTTER_SHAPES)}")
        self.shapes = tuple(shapes)
        self.shape_p = _weights(w, "shape_weights", raw.get("shape_weights"), len(shapes), "shapes")
        self.aspect = _range(w, "aspect", raw.get("aspect", [0.5, 1.0]), positive=True, strict=False)
        if self.aspect[1] > 1:
            raise w.fail("aspect", f"ratios of a smaller axis to the largest must be <= 1, got {raw['aspect']!r}")
        if ("materials" in raw) == ("conductivity_us_per_cm" in raw):
            raise w.fail(None, "give exactly one of 'materials' or 'conductivity_us_per_cm'")
        if "material_weights" in raw and "materials" not in raw:
            raise w.fail("material_weights", "needs 'materials'")
        self.materials, self.material_p, self.sigma_us = None, None, None
        if "materials" in raw:
            mats = raw["materials"]
            if not mats or not all(isinstance(m, str) for m in mats):
                raise w.fail("materials", f"expected a list of material names, got {mats!r}")
            for m in mats:
                if m not in MATERIALS_S_PER_M:
                    raise w.fail("materials", f"unknown material {m!r}; known: {sorted(MATERIALS_S_PER_M)}")
            self.materials = tuple(mats)
            self.material_p = _weights(w, "material_weights", raw.get("material_weights"), len(mats), "materials")
        else:
            self.sigma_us = _range(w, "conductivity_us_per_cm", raw["conductivity_us_per_cm"], positive=True,
                                   strict=False)
        sep = raw.get("min_separation_mm", 0.0)
        if not math.isfinite(sep) or sep < 0:
            raise w.fail("min_separation_mm", f"must be >= 0, got {sep!r}")
        self.sep_mm = float(sep)
        # the region against the tank, the water and the carriage
        half_x, half_y = tank_m[0] * 1e3 / 2, tank_m[1] * 1e3 / 2
        r_max = self.d_mm[1] / 2
        if self.x_mm[0] - r_max < -half_x or self.x_mm[1] + r_max > half_x:
            raise w.fail("x_mm", f"objects up to {self.d_mm[1]:g} mm across would reach outside the tank "
                                 f"(+/-{half_x:g} mm)")
        if self.y_mm[0] - r_max < -half_y or self.y_mm[1] + r_max > half_y:
            raise w.fail("y_mm", f"objects up to {self.d_mm[1]:g} mm across would reach outside the tank "
                                 f"(+/-{half_y:g} mm)")
        self.solid = any(s != "cylinder" for s in self.shapes)
        if self.solid:
            depth_mm, tips_mm = water_depth_m * 1e3, electrode_depth_m * 1e3
            if bottom > depth_mm:
                raise w.fail("depth_mm", f"the band reaches {bottom:g} mm, below the floor ({depth_mm:g} mm)")
            if top < tips_mm:
                raise w.fail("depth_mm", f"the band starts at {top:g} mm, above the electrode tips "
                                         f"({tips_mm:g} mm): the carriage would hit the objects")
            if bottom - top < self.d_mm[1]:
                raise w.fail("depth_mm", f"the band is {bottom - top:g} mm thick, thinner than the largest "
                                         f"object ({self.d_mm[1]:g} mm)")
        self._check_room()
        weights = lambda key: None if key not in raw else tuple(float(v) for v in raw[key])  # noqa: E731
        self.spec = ClutterTable(name=self.name, count=self.count, seed=self.seed, x_mm=self.x_mm, y_mm=self.y_mm,
                                 depth_mm=self.depth_mm, diameter_mm=self.d_mm, shapes=self.shapes,
                                 shape_weights=weights("shape_weights"), aspect=self.aspect,
                                 materials=self.materials, material_weights=weights("material_weights"),
                                 conductivity_us_per_cm=self.sigma_us, min_separation_mm=self.sep_mm)

    def _check_room(self) -> None:
        """Refuse at once a count that could not fit even in a closest packing."""
        pitch = self.d_mm[0] + self.sep_mm
        area = (self.x_mm[1] - self.x_mm[0] + pitch) * (self.y_mm[1] - self.y_mm[0] + pitch)
        layers = 1
        if self.solid and "cylinder" not in self.shapes:
            band = self.depth_mm[1] - self.depth_mm[0]
            layers = int((band - self.d_mm[0]) // pitch) + 1
        capacity = _HEX_PACKING * area * layers / (math.pi * pitch ** 2 / 4.0)
        if self.count > capacity:
            raise self.w.fail("count", f"{self.count} objects of {self.d_mm[0]:g} mm or more, "
                                       f"{self.sep_mm:g} mm apart, cannot fit in the region "
                                       f"({layers} layer(s)): at most about {int(capacity)} even closely packed")

    # ---------------------------------------------------------------- drawing
    def draw(self, rng: np.random.Generator, n: int, water_depth_m: float) -> dict:
        """n candidates with every attribute, in scene-file units, rounded (module docstring)."""
        xy = rng.random((n, 2))
        size = rng.random(n)
        shape_u = rng.random(n)
        mat_u = rng.random(n)
        aspect_u = rng.random((n, 2))
        quat = rng.standard_normal((n, 4))
        z_u = rng.random(n)
        x = np.round(self.x_mm[0] + xy[:, 0] * (self.x_mm[1] - self.x_mm[0]), 3)
        y = np.round(self.y_mm[0] + xy[:, 1] * (self.y_mm[1] - self.y_mm[0]), 3)
        d = np.round(self.d_mm[0] + size * (self.d_mm[1] - self.d_mm[0]), 3)
        shape = np.minimum(np.searchsorted(np.cumsum(self.shape_p), shape_u, side="right"), len(self.shapes) - 1)
        if self.materials is not None:
            mat = np.minimum(np.searchsorted(np.cumsum(self.material_p), mat_u, side="right"),
                             len(self.materials) - 1)
            sigma = None
        else:
            lo, hi = np.log(self.sigma_us[0]), np.log(self.sigma_us[1])
            sigma = np.array([float(f"{v:.6g}") for v in np.exp(lo + mat_u * (hi - lo))])
            mat = None
        ratios = self.aspect[0] + aspect_u * (self.aspect[1] - self.aspect[0])
        semi = np.round(np.column_stack([d / 2, d / 2 * ratios[:, 0], d / 2 * ratios[:, 1]]), 3)
        semi = np.maximum(semi, 1e-3)
        ellipsoid = np.array([self.shapes[i] == "ellipsoid" for i in shape])
        cylinder = np.array([self.shapes[i] == "cylinder" for i in shape])
        euler = np.zeros((n, 3))
        rot = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        half_z = d / 2
        if ellipsoid.any():
            from scipy.spatial.transform import Rotation
            q = quat[ellipsoid]
            euler[ellipsoid] = np.round(Rotation.from_quat(q / np.linalg.norm(q, axis=1, keepdims=True))
                                        .as_euler("xyz", degrees=True), 6)
            rot[ellipsoid] = Rotation.from_euler("xyz", euler[ellipsoid], degrees=True).as_matrix()
            # vertical half-extent of each rotated ellipsoid, as the loader computes it
            half_z = np.where(ellipsoid, np.sqrt(np.sum((rot[:, 2, :] * semi * 1e-3) ** 2, axis=1)) * 1e3, half_z)
        top, bottom = self.depth_mm
        z = np.round(-(top + half_z + z_u * np.maximum(bottom - top - 2 * half_z, 0.0)), 3)
        # rounding may push a snug object out of its band by a micrometre: pull it back in
        z = np.minimum(z, -(top + half_z) - 0.0)
        z = np.where(cylinder, -water_depth_m * 1e3 / 2, z)
        return dict(x=x, y=y, z=z, d=d, shape=shape, mat=mat, sigma=sigma, semi=semi, euler=euler, rot=rot,
                    half_z=half_z, ellipsoid=ellipsoid, cylinder=cylinder)


def _pairs_within(tree_a, tree_b, r_mm: float):
    """(i, j) index pairs with horizontal distance < r between a's and b's points (b may be a)."""
    if tree_b is None:
        p = tree_a.query_pairs(r_mm, output_type="ndarray")
        return p[:, 0], p[:, 1]
    m = tree_a.sparse_distance_matrix(tree_b, r_mm, output_type="ndarray")
    return m["i"], m["j"]


def _conflicts(ai, aj, A: dict, B: dict, sep_mm: float) -> np.ndarray:
    """Which candidate pairs are closer than the separation (bounding spheres; horizontal for cylinders)."""
    dx = A["x"][ai] - B["x"][aj]
    dy = A["y"][ai] - B["y"][aj]
    dz = np.where(A["cyl"][ai] | B["cyl"][aj], 0.0, A["z"][ai] - B["z"][aj])
    need = A["r"][ai] + B["r"][aj] + sep_mm
    return dx * dx + dy * dy + dz * dz < need * need


def _placed(objects) -> dict:
    """Placed objects as arrays in mm (bounding radius r, cylinder flag)."""
    if not objects:
        e = np.zeros(0)
        return dict(x=e, y=e, z=e, r=e, cyl=np.zeros(0, bool))
    pos = np.array([o.position_m for o in objects]) * 1e3
    return dict(x=pos[:, 0], y=pos[:, 1], z=pos[:, 2], r=np.array([o.radius_m for o in objects]) * 1e3,
                cyl=np.array([o.shape == "cylinder" for o in objects]))


def _cat(*parts: dict) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def generate(table: _Table, placed: list, water_depth_m: float) -> list[SceneObject]:
    """The table's objects, kept clear of ``placed`` (the scene's objects so far)."""
    from scipy.spatial import cKDTree
    w = table.w
    rng = np.random.default_rng(table.seed)
    fixed = _placed(placed)
    kept: list[dict] = []
    n_kept, drawn = 0, 0
    limit = max(MAX_CANDIDATES_PER_OBJECT * table.count, 20 * BATCH)
    r_new = table.d_mm[1] / 2
    while n_kept < table.count:
        if drawn >= limit:
            raise w.fail("count", f"placed only {n_kept} of {table.count} objects after {drawn} random "
                                  f"candidates: lower the count or min_separation_mm, or enlarge the region "
                                  f"(random placement covers at most about 55 % of a floor)")
        c = table.draw(rng, BATCH, water_depth_m)
        drawn += BATCH
        cand = dict(x=c["x"], y=c["y"], z=c["z"], r=c["d"] / 2, cyl=c["cylinder"])
        ok = np.ones(BATCH, bool)
        tree_c = cKDTree(np.column_stack([cand["x"], cand["y"]]))
        others = _cat(fixed, *[_sub(k) for k in kept]) if kept else fixed
        if len(others["x"]):
            r_other = float(others["r"].max())
            tree_o = cKDTree(np.column_stack([others["x"], others["y"]]))
            i, j = _pairs_within(tree_c, tree_o, r_new + r_other + table.sep_mm)
            bad = _conflicts(i, j, cand, others, table.sep_mm)
            ok[i[bad]] = False
        i, j = _pairs_within(tree_c, None, 2 * r_new + table.sep_mm)
        bad = _conflicts(i, j, cand, cand, table.sep_mm)
        ok[np.maximum(i[bad], j[bad])] = False          # the later of two clashing candidates goes
        idx = np.flatnonzero(ok)[:table.count - n_kept]
        kept.append({k: (v[idx] if isinstance(v, np.ndarray) else v) for k, v in c.items()})
        n_kept += len(idx)
    return _objects(table, kept)


def _sub(c: dict) -> dict:
    return dict(x=c["x"], y=c["y"], z=c["z"], r=c["d"] / 2, cyl=c["cylinder"])


def _objects(table: _Table, kept: list[dict]) -> list[SceneObject]:
    out = []
    k = 0
    for c in kept:
        for i in range(len(c["x"])):
            shape = table.shapes[int(c["shape"][i])]
            if table.materials is not None:
                material = table.materials[int(c["mat"][i])]
                sigma = MATERIALS_S_PER_M[material]
            else:
                material, sigma = None, float(c["sigma"][i]) * 1e-4
            semi = rot = euler = None
            if shape == "ellipsoid":
                semi = tuple(float(v) * 1e-3 for v in c["semi"][i])
                radius = max(semi)
                rot = tuple(float(v) for v in c["rot"][i].ravel())
                euler = tuple(float(v) for v in c["euler"][i])
            else:
                radius = float(c["d"][i]) * 1e-3 / 2
            pos = (float(c["x"][i]) * 1e-3, float(c["y"][i]) * 1e-3, float(c["z"][i]) * 1e-3)
            out.append(SceneObject(name=f"{table.name}_{k:05d}", shape=shape, position_m=pos, radius_m=radius,
                                   conductivity_s_per_m=sigma, material=material, semi_axes_m=semi, rotation=rot,
                                   group=table.name, euler_deg=euler))
            k += 1
    return out


def clutter_tables(raw_tables, *, source: str, placed: list, tank_m, water_depth_m: float,
                   electrode_depth_m: float) -> tuple[tuple[ClutterTable, ...], list[SceneObject]]:
    """The [[clutter]] tables, checked, and their objects in table order, clear of ``placed`` and of
    each other."""
    if not isinstance(raw_tables, list):
        raise SceneError(f"{source}: [clutter] expected [[clutter]] tables (an array of tables)")
    tables: list[ClutterTable] = []
    out: list[SceneObject] = []
    names = {o.name for o in placed}
    total = len(placed)
    for n, raw in enumerate(raw_tables):
        name = raw.get("name", f"clutter{n}") if isinstance(raw, dict) else f"clutter{n}"
        w = _Where(source, n, name if isinstance(name, str) else f"clutter{n}")
        table = _Table(raw, w, tank_m=tank_m, water_depth_m=water_depth_m, electrode_depth_m=electrode_depth_m)
        total += table.count
        if total > MAX_OBJECTS:
            raise w.fail("count", f"the scene would hold {total} objects, over the maximum of {MAX_OBJECTS}")
        if any(nm.startswith(table.name + "_") for nm in names) or table.name in {t.group for t in out}:
            raise w.fail("name", f"another table or object already uses the name {table.name!r}")
        made = generate(table, placed + out, water_depth_m)
        tables.append(table.spec)
        out += made
        names |= {o.name for o in made}
    return tuple(tables), out


def clutter_objects(raw_tables, **kw) -> list[SceneObject]:
    """Every [[clutter]] table's objects (:func:`clutter_tables`, keywords passed on)."""
    return clutter_tables(raw_tables, **kw)[1]


def first_overlap(objects) -> tuple[int, int] | None:
    """(j, i) with i < j, the first object j (in order) that overlaps an earlier object i, or None.

    Bounding spheres for solids, horizontal discs where a vertical cylinder is involved (the
    loader's rule), found with a k-d tree instead of comparing every pair.
    """
    if len(objects) < 2:
        return None
    from scipy.spatial import cKDTree
    a = _placed(objects)
    tree = cKDTree(np.column_stack([a["x"], a["y"]]))
    i, j = _pairs_within(tree, None, 2 * float(a["r"].max()))
    if not len(i):
        return None
    dx, dy = a["x"][i] - a["x"][j], a["y"][i] - a["y"][j]
    dz = np.where(a["cyl"][i] | a["cyl"][j], 0.0, a["z"][i] - a["z"][j])
    need = a["r"][i] + a["r"][j]
    bad = dx * dx + dy * dy + dz * dz < need * need - 1e-12
    if not bad.any():
        return None
    lo, hi = np.minimum(i[bad], j[bad]), np.maximum(i[bad], j[bad])
    k = np.lexsort((lo, hi))[0]
    return int(hi[k]), int(lo[k])


# ------------------------------------------------------------------------------- expanding

def expand_scene_text(scene) -> str:
    """The scene's TOML (``Scene.to_toml``) with each [[clutter]] table replaced by the [[objects]] it
    generated, each with its table in ``group``; the tables stay as comments at the top (what was
    generated from what). Loading the result gives the same objects."""
    if not scene.clutter:
        return scene.to_toml()
    head = [f"# {sum(t.count for t in scene.clutter)} objects generated from these [[clutter]] tables, written "
            f"below as [[objects]] (electrolocate scene --expand):"]
    for t in scene.clutter:
        head += ["# [[clutter]]"] + [f"#   {k} = {toml_value(v)}" for k, v in t.file_values().items()]
    return "\n".join(head) + "\n" + replace(scene, clutter=()).to_toml()


def object_counts(scene) -> dict[str, int]:
    """{"explicit": n, "<group>": n, ...}: how many objects come from where."""
    counts: dict[str, int] = {}
    for o in scene.objects:
        key = o.group or "explicit"
        counts[key] = counts.get(key, 0) + 1
    return counts
