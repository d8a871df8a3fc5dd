"""The field sensor as a MuJoCo engine plugin (``electrolocation.field``, ``twin/plugin/field_sensor.c``).

The plugin is a shared library built at ``pip install`` (``setup.py``) against the installed
mujoco's headers and engine library, and loaded with ``mujoco.mj_loadPluginLibrary``. A model
that uses it carries its whole configuration: the scalars (the emitters' potential scale
k = I / (4 pi sigma_w), the water depth, the mirrors, the amplifier's gain and rails, the
electrode sites, the objects' body or geom names) as plugin attributes, the arrays (each
solid's polarisation tensor, each column's strength and radius, the depth quadrature's
Gauss-Legendre nodes, each exact sphere's radius, c_n table and max |c_n|, the tank's reflection
group) as ``<custom><numeric>`` fields, all written with 17 significant digits, so
the numbers the plugin reads are the bits :class:`electrolocation.twin.field.FieldModel` uses.
Each model is its own plugin instance with its own per-``MjData`` scratch: twins in threads
do not share anything, and nothing goes through MuJoCo's one process-wide ``mjcb_sensor``.

What it covers (:func:`covers` decides per model; the Python callback serves the rest, never a
silently different field): both scene field models: solid objects (spheres, ellipsoids, meshes'
equivalent ellipsoids) as point dipoles and vertical columns by the depth quadrature, in free space
or with the surface's and floor's first-order mirrors, and under ``[field] model = "exact"`` each
near sphere's exact series with the tank's reflection group (``field_kernels.spheres``' sums, its
c_n tables, double layers' included, in ``sphere_coef``), plus the amplifier's gain and rails. A rig with imperfections active is covered too (``RigState.pose_signal_v``): its carriage error
(backlash, lead error, screw wobble) and sensor misalignment are attributes, its last move's
direction, baseline and the field at the water's conductivity now (k, tensors, column strengths)
are the instance's state, which the twin copies from the rig at each reading (the exact spheres'
c_n with them). Boundary-element objects (``[field] spheres / shapes / columns = "bem"``): their carriage table
(``CarriageTable``: the values, NaN nodes apart as ``bem_nan`` indices, the grid's origin and steps,
the tips' offsets, the objects' set-up centres) travels as numerics and ``twin/plugin/bem_sensor.c``
reads it in ``bem_table._table_point``'s operations (Keys cubic convolution, the bilinear fallback
by a NaN node); where the table does not serve a pose (an object moved, the tips out of the
carriage's rigid pattern, off the grid, a NaN reading: FieldModel's direct solves) the plugin
reads NaN and :class:`electrolocation.twin.sim.Twin` reads that pose by the Python path. Not
(yet): any other scene field model or object model, the bem objects with the rig's imperfections
(misaligned sensors are off the table at every reading; the drifting water is a new table), which
:func:`covers` refuses by name: among them the columns' exact series (``[field] columns = "series"``,
``column-series``), which needs K_0 and K_1 at every tip and mode and the columns' complex interaction
matrices: the twin reads it through the Python callback (twin.column_series, compiled by numba).

Fallback. If the library was not built (no compiler, a failed build), is hidden
(``ELECTROLOCATION_NO_PLUGIN=1``), or does not match the running engine, the twin keeps the
Python callback and one warning line says why, once per process.
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
from pathlib import Path

import mujoco
import numpy as np

from electrolocation.twin import field as field_mod
from electrolocation.twin import mjcf, realism, sphere
from electrolocation.twin.field import object_models

PLUGIN_NAME = "electrolocation.field"
INSTANCE_NAME = "field"
DATA_PREFIX = "field/"
HIDE_ENV = "ELECTROLOCATION_NO_PLUGIN"
_LIB_STEM = "_field_plugin"
# the scene field models this plugin computes; a scene naming another keeps the callback
FIELD_MODELS = ("dipole", "exact")
# the objects' models (twin.field.object_models) the plugin computes, whatever the scene's field model
OBJECT_MODELS = ("dipole", "sphere-far-dipole", "sphere-series", "column-line-dipoles", "ellipsoid-dipole",
                 "mesh-ellipsoid-dipole", "bem")

_log = logging.getLogger(__name__)
_state: dict = {}      # {"loaded": bool, "reason": str, "warned": bool}


def library_path() -> Path | None:
    """The built plugin library beside this module (``twin/_field_plugin*.so``), or None."""
    here = Path(__file__).resolve().parent
    for suffix in (".so", ".dylib", ".dll", ".pyd"):
        found = sorted(here.glob(f"{_LIB_STEM}*{suffix}"))
        if found:
            return found[0]
    return None


def _load() -> tuple[bool, str]:
    if os.environ.get(HIDE_ENV, "") not in ("", "0"):
        return False, f"{HIDE_ENV} is set"
    path = library_path()
    if path is None:
        return False, "its library was not built at install (no compiler, or the build failed)"
    try:
        lib = ctypes.CDLL(str(path))        # runs its registration (the engine is already loaded)
        if not lib.electrolocation_field_registered():
            return False, (f"{path.name} was built against mujoco headers "
                           f"{lib.electrolocation_field_header_version()}, the engine is {mujoco.mj_version()}")
        mujoco.mj_loadPluginLibrary(str(path))
    except (OSError, AttributeError) as exc:
        return False, f"{path.name} does not load: {exc}"
    return True, ""


def available() -> bool:
    """Whether the plugin is loaded in this process (loads it the first time)."""
    if "loaded" not in _state:
        _state["loaded"], _state["reason"] = _load()
    return _state["loaded"]


def unavailable_reason() -> str:
    available()
    return _state["reason"]


def warn_fallback_once() -> None:
    """One warning line per process that the twin's sensor runs as the Python callback."""
    if not _state.get("warned"):
        _state["warned"] = True
        _log.warning("electrolocation: the field sensor plugin is not available (%s); "
                     "using the slower Python sensor callback", unavailable_reason())


# "auto" keeps the callback for a scene with more spheres on their exact series than this: the
# plugin's series loops, built with portable flags, read one exact sphere 2.2x faster than the
# callback's numba loops but a lattice of 100 exact spheres 2x slower (bench/bench_plugin.py, one
# core); the crossover between 1 and 100 is not measured, and 10 is a round number inside it
AUTO_MAX_SERIES_SPHERES = 10


def series_spheres(scene) -> int:
    """How many of ``scene``'s objects are read by the exact sphere series (twin.field.object_models)."""
    if (getattr(scene, "field_model", None) or "dipole") != "exact":
        return 0
    return sum(m == "sphere-series" for m in object_models(scene))


def covers(scene, rig=None) -> tuple[bool, str]:
    """(whether the plugin computes this twin's sensor exactly, why not)."""
    # the scene's field model, wherever a scene file names it ([field] model); none named: today's
    model = getattr(scene, "field_model", None) or "dipole"
    if model not in FIELD_MODELS:
        return False, f"the scene's field model {model!r} is not in the plugin yet"
    if model == "exact":
        # under the exact model a near sphere takes its series (and the tank's reflections to
        # convergence: add_spheres); every other object (far spheres, ellipsoids, meshes, columns)
        # keeps its dipole model; an object model the plugin has not got keeps the callback
        models = object_models(scene)
        lacking = sorted({m for m in models if m not in OBJECT_MODELS})
        if lacking:
            return False, f"the exact field's {', '.join(lacking)} objects are not in the plugin yet"
        if "bem" in models and rig is not None and rig.active:
            # the plugin carries the set-up's carriage table only: misaligned sensors are off its rigid
            # pattern (direct solves every reading), and the drifting water is a new table per 1e-4
            return False, ("boundary-element objects with the rig's imperfections: the misaligned sensors' "
                           "direct solves and the drifting water's tables are not in the plugin yet")
    if scene.amplifier.detector == "quadrature" and (rig is not None and rig.active):
        # the misaligned sensors' share of the emitters' own potential is in phase (the water is
        # resistive): the plugin adds it, the quadrature output has none (FieldModel.potential_difference_v)
        return False, ("[amplifier] detector = \"quadrature\" with the rig's imperfections: the emitters' own "
                       "potential, in phase, is left out in the Python field only, not the plugin yet")
    if scene.boundary_images not in (True, False):      # e.g. converged reflections: not first order
        return False, f"boundary images {scene.boundary_images!r}: the plugin has the first-order mirrors only"
    for o in scene.objects:
        if any(ch.isspace() for ch in o.name):
            return False, f"object name {o.name!r} has whitespace"
    return True, ""


def _num(x: float) -> str:
    """A float as text that reads back to the same bits."""
    x = float(x)
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)


# plugin_state: [gain, rail, last move's direction x, y, baseline, k, tensors (9 per solid),
# column strengths (1 per column), exact spheres' c_n (N + 1 each), their max |c_n| (1 each)]
# (twin/plugin/field_sensor.c)
S_GAIN, S_RAIL, S_DIRX, S_DIRY, S_BASELINE, S_K, S_FIELD = range(7)


def configure_spec(spec: mujoco.MjSpec, scene, field, electronics, *, signal_sensor: str,
                   output_sensor: str, rig=None) -> None:
    """Make ``spec``'s two user sensors ``signal_sensor``/``output_sensor`` the plugin's sensors
    of one new instance configured from ``field`` (:class:`FieldModel`) and ``electronics``, and,
    for a ``rig`` (:class:`electrolocation.twin.realism.RigState`) with imperfections active, its
    carriage error and sensor misalignment (its drifting water, baseline and last move's
    direction are the plugin's state, which the twin keeps up to date: :func:`sync_rig`)."""

    solid_words, column_words, sphere_words, bem_words = [], [], [], []
    for o, series, on_bem in zip(scene.objects, field.is_exact_sphere, field.is_bem):
        word = ("geom:" if o.group is not None else "body:") + mjcf.object_body_name(o.name)
        (bem_words if on_bem else column_words if o.shape == "cylinder" else sphere_words if series
         else solid_words).append(word)
    tensors = field.tensors[field.is_dipole_solid].reshape(-1)                 # (Ks, 3, 3) row-major
    cols = np.stack([field._column_strength, field._column_radius], axis=1).reshape(-1)
    gl = np.concatenate([field_mod._GL_X, field_mod._GL_W])
    arrays = [("solid_tensors", tensors), ("column_params", cols), ("gauss_legendre", gl)]
    if sphere_words:        # the exact spheres' series (field_kernels.spheres' arguments)
        arrays += [("sphere_radius", field._sphere_radius), ("sphere_coef", field._sphere_coef.reshape(-1)),
                   ("sphere_cstar", field._sphere_cstar),
                   ("sphere_group", np.concatenate([field._group[0], field._group[1]]))]
        if field._walls is not None:       # [tank] side_walls: the walls' images (field_kernels.spheres' walls)
            arrays.append(("sphere_walls", np.asarray(field._walls, float).reshape(-1)))
    if bem_words:           # the boundary-element objects' carriage table (twin/plugin/bem_sensor.c)
        table = field._bem_table
        if table is None:
            raise ValueError("the field sensor plugin reads boundary-element objects from their carriage table: "
                             "the FieldModel was built without it (bem_table=False)")
        nx, ny = table.values_v.shape
        arrays += [("bem_centres", field._bem_centres.reshape(-1)), ("bem_offsets", field._tip_offsets.reshape(-1)),
                   ("bem_grid", np.array([table.x_m[0], table.y_m[0], table._hx, table._hy, nx, ny], float)),
                   # the NaN nodes (poses too near an object) as their flat indices and 0 in the table:
                   # MuJoCo's XML reader warns at a NaN
                   ("bem_table", np.nan_to_num(table.values_v.reshape(-1), nan=0.0)),
                   ("bem_nan", np.flatnonzero(np.isnan(table.values_v.reshape(-1))).astype(float))]
    for name, data in arrays:
        if len(data):
            spec.add_numeric(name=DATA_PREFIX + name, data=[float(v) for v in data], size=len(data))
    spec.activate_plugin(PLUGIN_NAME)
    amp = electronics.amp
    inst = spec.add_plugin(name=INSTANCE_NAME, plugin_name=PLUGIN_NAME, active=True)
    inst.config = {
        "k": _num(field.k), "depth": _num(field.depth_m), "images": "1" if field.images else "0",
        "gain": _num(amp.gain), "rail": _num(amp.rail_v),
        "sites": " ".join(mjcf.ELECTRODE_SITES), "solids": " ".join(solid_words),
        "columns": " ".join(column_words), "data": DATA_PREFIX,
    }
    if bem_words:
        inst.config = dict(inst.config, bem=" ".join(bem_words))
    if sphere_words:
        inst.config = dict(inst.config, spheres=" ".join(sphere_words), series=" ".join(
            [str(field._sphere_coef.shape[1] - 1), str(int(field._g1)), str(int(field._g2)),
             _num(sphere.REL_TOL), _num(field._abs_tol)]))
        if field._walls is not None:
            inst.config = dict(inst.config, walls=f"{len(field._walls)} {_num(2.0 / float(field.depth_m))}")
    if rig is not None and rig.active:
        imp = rig.imperfections
        inst.config = dict(inst.config, **{
            "rig": "1", "joints": " ".join(mjcf.SLIDE_JOINTS), "misalignment": _num(imp.sensor_misalignment_m),
            "carriage_error": " ".join(_num(v) for v in (imp.backlash_m, imp.lead_error_per_m, imp.screw_wobble_m,
                                                         realism.SCREW_LEAD_M, *realism._WOBBLE_PHASE)),
        })
    for name in (signal_sensor, output_sensor):
        s = spec.sensor(name)
        if s is None:
            raise ValueError(f"the model has no sensor {name!r} to give the plugin")
        s.type = mujoco.mjtSensor.mjSENS_PLUGIN
        s.plugin = inst
        s.dim = 0              # the plugin says (nsensordata)


def write_field(state: np.ndarray, adr: int, field, layout=None) -> None:
    """The field part of the plugin's state from ``field`` (a FieldModel): k, the solids' tensors,
    the columns' strengths, the exact spheres' c_n tables and their max |c_n| (what a change of the
    water's conductivity changes), in the objects' partition of ``layout`` (the FieldModel the
    instance was configured from; default ``field``). The two differ only where the drifting water
    moved a sphere across the far-sphere bound (field.far_sphere): the plugin keeps the model it was
    built with, at the new water (the two models differ there by less than FAR_NOISE_FRACTION of the
    input noise)."""
    lay = field if layout is None else layout
    state[adr + S_K] = field.k
    a = adr + S_FIELD
    tensors = field.tensors[lay.is_dipole_solid].reshape(-1)
    state[a:a + len(tensors)] = tensors
    a += len(tensors)
    state[a:a + len(field._column_strength)] = field._column_strength
    a += len(field._column_strength)
    if lay.is_exact_sphere.any():
        if np.array_equal(lay.is_exact_sphere, field.is_exact_sphere) and field._sphere_coef.shape == lay._sphere_coef.shape:
            coef, cstar = field._sphere_coef, field._sphere_cstar
        else:
            width = lay._sphere_coef.shape[1] - 1
            coef = np.array([field._sphere_coefficients(o, width)
                             for o, e in zip(field.scene.objects, lay.is_exact_sphere) if e], float)
            cstar = np.array([sphere.c_star(c) for c in coef], float)
        coef = coef.reshape(-1)
        state[a:a + len(coef)] = coef
        state[a + len(coef):a + len(coef) + len(cstar)] = cstar


def state_address(model: mujoco.MjModel) -> int:
    """The address of the instance's [gain, rail] in ``data.plugin_state``."""
    pid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_PLUGIN, INSTANCE_NAME)
    if pid < 0:
        raise ValueError("the model has no field plugin instance")
    return int(model.plugin_stateadr[pid])
