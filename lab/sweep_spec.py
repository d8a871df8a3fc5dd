"""Sweep files: a grid over scene parameters, controllers, particle counts and seeds.

A sweep file (TOML) looks like::

    [sweep]
    name = "gain-x-controller"
    scene = "large-delrin-fresh"        # built-in name, or a path relative to this file
    controllers = ["random-walk", "min-variance"]   # any of the CLI's: also expected-variance, info-gain
    method = "fast"                     # or "exact": min-variance's, expected-variance's, info-gain's
    particles = [2500]                  # default: EstimatorConfig's n_particles (the paper's 2500)
    trials = 20                         # start positions per cell, the same in every cell
    seeds = [0]                         # each seed draws its own set of starts
    backend = "twin"                    # where images are recorded and trials run
    image = "record"                    # "record" (on the backend) or "model" (field solver)
    image_readings = 10

    [grid]                              # every combination of these values is one scene variant
    "amplifier.gain" = [2.5e4, 5e4, 1e5]

    [estimator]                         # settings of every cell (electrolocation.estimator.config keys)
    jitter = "adaptive"

Grid keys are a scene's or the estimator's. ``estimator.<key>`` is any setting of
:class:`electrolocation.estimator.config.EstimatorConfig` but the controller (``controllers``
above): e.g. ``"estimator.stop_spread_mm" = [5, 10]``; its variants share their scene's image,
starts and per-trial seeds, so they are compared trial by trial. Scene keys speak the scene file's units: ``amplifier.gain``,
``amplifier.input_noise_uv``, ``amplifier.output_noise_mv``,
``water.conductivity_us_per_cm``, ``target.diameter_mm`` (a sphere keeps its top
where it was, so the gap under the electrodes stays the paper's 3 mm) and
``target.conductivity_us_per_cm``, and every ``imperfections.<key>`` of the scene's
``[imperfections]`` table (e.g. ``imperfections.baseline_drift_uv_per_sqrt_min``).
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

from electrolocation.estimator.config import KEYS, ConfigError, EstimatorConfig
from electrolocation.estimator.controllers import CONTROLLERS, METHODS    # the same controllers as every command
from electrolocation.models.scene import IMPERFECTION_KEYS, Scene, SceneError, builtin_scenes, load_scene

_PAPER = EstimatorConfig()           # a sweep's defaults: the paper's (the [sweep] table's particles and method)
ESTIMATOR = "estimator."             # grid keys of the estimator's settings


def _gain(scene, v):
    return scene.replace("amplifier.gain", float(v))


def _input_noise(scene, v):
    return replace(scene, amplifier=replace(scene.amplifier, input_noise_v=float(v) * 1e-6))


def _output_noise(scene, v):
    return replace(scene, amplifier=replace(scene.amplifier, output_noise_v=float(v) * 1e-3))


def _water(scene, v):
    return replace(scene, water_conductivity_s_per_m=float(v) * 1e-4)


def _target_diameter(scene, v):
    t = scene.target
    r = float(v) * 1e-3 / 2
    x, y, z = t.position_m
    if t.shape == "sphere":
        z = z + t.radius_m - r  # keep the top in place
    new = replace(t, radius_m=r, position_m=(x, y, z))
    return replace(scene, objects=(new,) + scene.objects[1:])


def _target_conductivity(scene, v):
    t = replace(scene.target, conductivity_s_per_m=float(v) * 1e-4, material=None)
    return replace(scene, objects=(t,) + scene.objects[1:])


def _imperfection(field: str, scale: float, signed: bool = False):
    def set_(scene, v):
        return replace(scene, imperfections=replace(scene.imperfections, enabled=True, **{field: float(v) * scale}))
    return set_, ((lambda v: math.isfinite(v)) if signed else (lambda v: v >= 0))


PARAMETERS = {
    "amplifier.gain": (_gain, lambda v: v > 0),
    "amplifier.input_noise_uv": (_input_noise, lambda v: v >= 0),
    "amplifier.output_noise_mv": (_output_noise, lambda v: v >= 0),
    "water.conductivity_us_per_cm": (_water, lambda v: v > 0),
    "target.diameter_mm": (_target_diameter, lambda v: v > 0),
    "target.conductivity_us_per_cm": (_target_conductivity, lambda v: v >= 0),
    # every [imperfections] key, in the scene file's units (models.scene.IMPERFECTION_KEYS)
    **{f"imperfections.{key}": _imperfection(field, scale, signed=key == "sensor_misalignment_um")
       for key, (field, scale) in IMPERFECTION_KEYS.items()},
}


@dataclass(frozen=True)
class Cell:
    """One point of the grid: a scene variant, a controller and a particle count."""

    params: tuple[tuple[str, float], ...]
    controller: str
    n_particles: int

    @property
    def label(self) -> str:
        p = ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.params)
        return f"{p}|{self.controller}|M={self.n_particles}"


@dataclass(frozen=True)
class Sweep:
    name: str
    scene: Scene
    grid: tuple[tuple[str, tuple[float, ...]], ...]
    controllers: tuple[str, ...]
    particles: tuple[int, ...]
    trials: int
    seeds: tuple[int, ...]
    backend: str
    image: str
    image_readings: int
    source: str
    text: str
    method: str = "fast"               # min-variance's, expected-variance's and info-gain's (--method)
    estimator: tuple = ()              # ((key, value), ...): the [estimator] table, every cell's settings

    @property
    def scene_grid(self):
        return tuple((k, v) for k, v in self.grid if not k.startswith(ESTIMATOR))

    @property
    def estimator_grid(self):
        return tuple((k, v) for k, v in self.grid if k.startswith(ESTIMATOR))

    def estimator_variants(self) -> list[tuple[tuple[tuple[str, object], ...], dict]]:
        """Every combination of the estimator grid's values, with the settings it makes (the
        [estimator] table's and the grid's; the cell adds controller, method and particles)."""
        keys = [k for k, _ in self.estimator_grid]
        return [(tuple(zip(keys, values)), {**dict(self.estimator), **{k[len(ESTIMATOR):]: v for k, v in zip(keys, values)}})
                for values in itertools.product(*(vals for _, vals in self.estimator_grid))]

    def config(self, settings: dict, controller: str, n_particles: int) -> EstimatorConfig:
        """A cell's EstimatorConfig."""
        return EstimatorConfig.from_dict({**settings, "controller": controller, "method": self.method,
                                          "n_particles": n_particles})

    def variants(self) -> list[tuple[tuple[tuple[str, float], ...], Scene]]:
        """Every combination of the scene grid's values, with the scene it makes."""
        keys = [k for k, _ in self.scene_grid]
        out = []
        for values in itertools.product(*(vals for _, vals in self.scene_grid)):
            scene = self.scene
            for k, v in zip(keys, values):
                scene = PARAMETERS[k][0](scene, v)
            out.append((tuple(zip(keys, values)), scene))
        return out

    def cells(self) -> list[Cell]:
        return [Cell(params + eparams, c, m) for params, _ in self.variants() for eparams, _ in self.estimator_variants()
                for c in self.controllers for m in self.particles]


_KEYS = {"name": str, "scene": str, "controllers": list, "method": str, "particles": list, "trials": int,
         "seeds": list, "backend": str, "image": str, "image_readings": int}


def parse_sweep(text: str, source: str = "<string>") -> Sweep:
    def fail(key, problem):
        return SceneError(f"{source}: [{key}] {problem}")

    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{source}: not valid TOML: {exc}") from None
    for t in raw:
        if t not in ("sweep", "grid", "estimator"):
            raise fail(t, "unknown table; expected 'sweep', 'grid' and 'estimator'")
    sw = raw.get("sweep")
    if not isinstance(sw, dict):
        raise fail("sweep", "missing [sweep] table")
    for k, v in sw.items():
        if k not in _KEYS:
            raise fail(f"sweep.{k}", f"unknown key; expected one of {sorted(_KEYS)}")
        if not isinstance(v, _KEYS[k]) or isinstance(v, bool):
            raise fail(f"sweep.{k}", f"expected {_KEYS[k].__name__}, got {v!r}")
    if "scene" not in sw:
        raise fail("sweep.scene", "missing required key")
    scene_ref = sw["scene"]
    if scene_ref not in builtin_scenes() and source and not source.startswith("<"):
        cand = Path(source).parent / scene_ref
        if cand.is_file():
            scene_ref = str(cand)
    scene = load_scene(scene_ref)
    controllers = tuple(sw.get("controllers", ["random-walk", "min-variance"]))
    for c in controllers:
        if c == "min-variance-exact":
            raise fail("sweep.controllers", "'min-variance-exact' is now controllers = [\"min-variance\"] with "
                                            "method = \"exact\" (as --method exact everywhere else)")
        if c not in CONTROLLERS:
            raise fail("sweep.controllers", f"unknown controller {c!r}; expected one of {list(CONTROLLERS)}")
    method = sw.get("method", _PAPER.method)
    if method not in METHODS:
        raise fail("sweep.method", f"expected one of {list(METHODS)}, got {method!r}")
    particles = tuple(sw.get("particles", [_PAPER.n_particles]))
    if not particles or not all(isinstance(m, int) and not isinstance(m, bool) and m >= 10 for m in particles):
        raise fail("sweep.particles", f"expected whole numbers >= 10, got {list(particles)!r}")
    trials = sw.get("trials", 10)
    if trials < 1:
        raise fail("sweep.trials", f"must be >= 1, got {trials}")
    seeds = tuple(sw.get("seeds", [0]))
    if not seeds or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
        raise fail("sweep.seeds", f"expected whole numbers >= 0, got {list(seeds)!r}")
    image = sw.get("image", "record")
    if image not in ("record", "model"):
        raise fail("sweep.image", f"expected 'record' or 'model', got {image!r}")
    readings = sw.get("image_readings", 10)
    if readings < 2:
        raise fail("sweep.image_readings", f"must be >= 2, got {readings}")
    fixed = raw.get("estimator", {})
    if not isinstance(fixed, dict) or {"controller", "method", "n_particles"} & set(fixed):
        raise fail("estimator", "a table of settings other than controller, method and n_particles (the [sweep] "
                                "table's controllers, method and particles)")
    try:
        EstimatorConfig.from_dict(fixed)
    except ConfigError as exc:
        raise fail("estimator", str(exc)) from None
    grid_raw = raw.get("grid", {})
    grid = []
    for k, vals in grid_raw.items():
        if k.startswith(ESTIMATOR):
            key = k[len(ESTIMATOR):]
            if key not in KEYS or key in ("controller", "method", "n_particles"):
                raise fail(f"grid.{k}", f"unknown estimator setting; expected one of "
                                        f"{', '.join(x for x in KEYS if x not in ('controller', 'method', 'n_particles'))}"
                                        f" (controllers, method and particles are the [sweep] table's)")
            if not isinstance(vals, list) or not vals:
                raise fail(f"grid.{k}", f"expected a non-empty list of values, got {vals!r}")
            for v in vals:
                try:
                    EstimatorConfig.from_dict({**fixed, key: v})
                except ConfigError as exc:
                    raise fail(f"grid.{k}", f"value {v!r}: {exc}") from None
            if len({repr(v) for v in vals}) != len(vals):
                raise fail(f"grid.{k}", f"repeated values in {vals!r}")
            grid.append((k, tuple(tuple(v) if isinstance(v, list) else v for v in vals)))
            continue
        if k not in PARAMETERS:
            raise fail(f"grid.{k}", f"unknown parameter; expected one of {sorted(PARAMETERS)}")
        if not isinstance(vals, list) or not vals or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vals):
            raise fail(f"grid.{k}", f"expected a non-empty list of numbers, got {vals!r}")
        for v in vals:
            if not PARAMETERS[k][1](v):
                raise fail(f"grid.{k}", f"value {v!r} is out of range")
        if len(set(vals)) != len(vals):
            raise fail(f"grid.{k}", f"repeated values in {vals!r}")
        grid.append((k, tuple(float(v) for v in vals)))
    if any(k.startswith("target.") for k, _ in grid) and scene.task != "target":
        raise fail("grid", "target.* parameters need a target scene, not a map")
    if any(k == "target.diameter_mm" for k, _ in grid) and scene.target.shape not in ("sphere", "cylinder"):
        raise fail("grid.target.diameter_mm", f"only for a sphere or cylinder target, not a {scene.target.shape}")
    return Sweep(name=sw.get("name", Path(source).stem), scene=scene, grid=tuple(grid), controllers=controllers,
                 particles=particles, trials=trials, seeds=seeds, backend=sw.get("backend", "twin"), image=image,
                 image_readings=readings, source=source, text=text, method=method,
                 estimator=tuple(fixed.items()))


def load_sweep(path: str | Path) -> Sweep:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SceneError(f"{path}: cannot read sweep file: {exc}") from None
    return parse_sweep(text, source=str(path))
