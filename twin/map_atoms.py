"""The map's dictionary computed with a scene's own field model (``electrolocate map``).

Each atom is the reading (gain applied, no rails) of one reference object under the carriage,
on a sensor-frame grid: the physics is here, the estimator (electrolocation.estimator.mapping)
receives the grids as data (:class:`~electrolocation.estimator.mapping.AtomImage`).

The classes (issue 30):

- **Spheres** of SPHERE_DIAMETERS_M, each a perfect conductor and a perfect insulator, with their
  tops SPHERE_GAPS_M below the electrode tips. Under ``[field] model = "exact"`` each is its exact
  multipole series with the tank's reflections (twin.sphere): a sphere's near field is not a scaled
  smaller one (a 38.1 mm steel sphere 3 mm under the tips leaves 20 % of its image unexplained by
  the best scaled 12.7 mm atom at its centre's depth; with the 38.1 mm atom, nothing), and a
  conductor's higher orders differ from an insulator's (c_n = -1 against n / (n + 1)), so each size
  and each class is its own atom. Amplitude 1 is the reference itself; a sphere of another size or
  a weaker contrast is the atom scaled (Eq. 1: chi a^3), exact in the far field.
- **Capsules** (a prolate spheroid of CAPSULE_ASPECTS, length over diameter, lying flat, diameter
  CAPSULE_DIAMETER_M): the field layer's ellipsoid model (a mesh is its inertia-equivalent
  ellipsoid, twin.field), whose dipole is linear in the polarisation tensor. Lying flat at yaw y,
  the tensor's horizontal part is alpha_perp + (alpha_par - alpha_perp) u u^T, u = (cos y, sin y),
  so the reading is exactly M + cos(2y) C + sin(2y) S with M = (R_0 + R_90) / 2,
  C = (R_0 - R_90) / 2, S = R_45 - M, R_y the reading of the capsule at yaw y: three images per
  depth give every yaw, and the yaw is a fitted parameter.
- **Columns**: a vertical cylinder from the floor to the surface (Table II's rods), the field
  layer's depth-resolved line of dipoles, linear in chi2 a^2: one atom, scaled.

The sphere images are antisymmetric in x and in y (the emitters along one axis, the sensors on
the other, both pairs symmetric about the carriage: tested), so a quarter is computed and
mirrored. Images are cached on disk (twin.field.cache_dir(), ``map-atoms/``) keyed by a hash
of the scene's water, tank, electrodes and field model and of the dictionary's settings; they
are computed at unit gain and scaled by the scene's.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import replace

import numpy as np

from electrolocation.estimator.mapping import Atom, AtomImage, Atoms
from electrolocation.models.scene import ImageGrid, SceneObject
from electrolocation.twin.field import FieldModel, cache_dir, emitter_current_a

SPHERE_DIAMETERS_M = (0.0127, 0.01905, 0.0254, 0.0381)   # the paper's 1/2", 1" and 1.5" balls and the 3/4" between
# tops below the tips, their centres ~1.15x apart in depth below the tips for the 12.7 mm sphere (at 1.3x apart
# the best atom left 10-16 % of a deep sphere's image, whose width follows its centre's depth); from 1 mm: a
# target set at the paper's 3 mm gap is placed by hand to within 1 mm sd in depth (models.scene_data,
# placement_depth_sd_m), so gaps down to 0-1 mm occur (3 sd), and a sphere shallower than the shallowest atom is
# an image sharper than any in the dictionary (a 38.1 mm steel sphere at a 0 mm gap came out as a conductor
# and a larger insulator on top of each other)
SPHERE_GAPS_M = (0.001, 0.002, 0.003, 0.004, 0.0055, 0.007, 0.009, 0.0115, 0.0145, 0.018, 0.022, 0.027, 0.033, 0.040, 0.048)
MAX_CENTRE_BELOW_TIPS_M = 0.060    # deeper objects read below the noise at the built-in gains (docs/clutter.md)
CAPSULE_DIAMETER_M = 0.012         # the capsule scene's 30 x 12 mm capsule (models/assets/capsule_30x12mm.stl)
CAPSULE_ASPECTS = (2.64,)          # length over diameter of its inertia-equivalent ellipsoid (34.1 / 12.9 mm)
CAPSULE_GAPS_M = (0.003, 0.004, 0.0055, 0.007, 0.009, 0.0115, 0.0145, 0.018, 0.022, 0.027, 0.033)
COLUMN_DIAMETER_M = 0.0127         # the reference column (chi2 a^2 scales it exactly)
CONDUCTOR_S_PER_M = 1e8            # a perfect conductor (chi = 1; 440C is 1.7e6 S/m, 1e8 of fresh water's)
INSULATOR_S_PER_M = 0.0            # a perfect insulator (chi = -1/2; Delrin is 1e-13 S/m)
HALF_WIDTH_M = 0.12                # beyond +/-120 mm a reference sphere reads below a tenth of the noise
STEP_M = 0.002
VERSION = 2                        # part of the cache key: bump when the numbers change


def _ref_scene(scene, obj, half_width_m, step_m):
    return replace(scene.with_amplifier(gain=1.0), objects=(obj,), task="target", clutter=(),
                   name=f"{scene.name} (map reference)", image_grid=ImageGrid(half_width_m, step_m))


def _signal(scene, obj, rel_xy_m) -> np.ndarray:
    """The noise-free signal [V, unit gain] of ``obj`` alone at sensor-frame points, the scene's model."""
    s = _ref_scene(scene, obj, HALF_WIDTH_M, STEP_M)
    return FieldModel(s.for_model_image()).sensor_frame_signal_v(np.atleast_2d(np.asarray(rel_xy_m, float)))


def axis_m(half_width_m: float = HALF_WIDTH_M, step_m: float = STEP_M) -> np.ndarray:
    n = int(round(2 * half_width_m / step_m)) + 1
    return np.linspace(-half_width_m, half_width_m, n)


def grid_signal(scene, obj, *, antisymmetric: bool, half_width_m: float = HALF_WIDTH_M,
                step_m: float = STEP_M) -> np.ndarray:
    """(n, n) signal of ``obj`` on the atom grid; with ``antisymmetric`` the quarter x, y >= 0 only,
    mirrored (f(-x, y) = f(x, -y) = -f(x, y); an object with that symmetry under a centred carriage)."""
    ax = axis_m(half_width_m, step_m)
    n = len(ax)
    if not antisymmetric:
        gx, gy = np.meshgrid(ax, ax, indexing="ij")
        return _signal(scene, obj, np.column_stack([gx.ravel(), gy.ravel()])).reshape(n, n)
    h = n // 2                         # ax[h] == 0
    q = ax[h:]
    gx, gy = np.meshgrid(q, q, indexing="ij")
    quarter = _signal(scene, obj, np.column_stack([gx.ravel(), gy.ravel()])).reshape(len(q), len(q))
    out = np.zeros((n, n))
    out[h:, h:] = quarter
    out[:h + 1, h:] = -quarter[::-1, :]
    out[h:, :h + 1] = -quarter[:, ::-1]
    out[:h + 1, :h + 1] = quarter[::-1, ::-1]
    out[h, :] = 0.0                    # the axes: antisymmetry makes them 0
    out[:, h] = 0.0
    return out


def sphere_object(scene, diameter_m: float, gap_m: float, conductor: bool):
    a = diameter_m / 2
    return SceneObject(name="reference sphere", shape="sphere",
                       position_m=(0.0, 0.0, -(scene.electrodes.depth_m + gap_m + a)), radius_m=a,
                       conductivity_s_per_m=CONDUCTOR_S_PER_M if conductor else INSULATOR_S_PER_M)


def capsule_object(scene, diameter_m: float, aspect: float, gap_m: float, yaw_rad: float, conductor: bool):
    r = diameter_m / 2
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    rot = (c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
    return SceneObject(name="reference capsule", shape="ellipsoid",
                       position_m=(0.0, 0.0, -(scene.electrodes.depth_m + gap_m + r)), radius_m=aspect * r,
                       conductivity_s_per_m=CONDUCTOR_S_PER_M if conductor else INSULATOR_S_PER_M,
                       semi_axes_m=(aspect * r, r, r), rotation=rot)


def column_object(scene, diameter_m: float = COLUMN_DIAMETER_M, conductor: bool = True):
    return SceneObject(name="reference column", shape="cylinder", position_m=(0.0, 0.0, -scene.water_depth_m / 2),
                       radius_m=diameter_m / 2,
                       conductivity_s_per_m=CONDUCTOR_S_PER_M if conductor else INSULATOR_S_PER_M)


def _fits(scene, diameter_m, gap_m) -> bool:
    """Whether a reference object of this size and gap fits the water, within the depth that reads."""
    centre = gap_m + diameter_m / 2
    return (centre <= MAX_CENTRE_BELOW_TIPS_M
            and scene.electrodes.depth_m + gap_m + diameter_m < scene.water_depth_m)


def _key(scene, spec) -> str:
    s = scene.for_model_image()
    parts = dict(version=VERSION, spec=spec, sigma_w=s.water_conductivity_s_per_m, depth=s.water_depth_m,
                 electrodes=repr(s.electrodes), boundary=s.boundary_images, field=s.field_model,
                 shapes=getattr(s, "field_shapes", None), spheres=getattr(s, "field_spheres", None),
                 current=emitter_current_a(s), tank=repr(getattr(s, "tank_size_m", None)))
    if getattr(s, "field_columns", "dipole") != "dipole":      # said only when on: the cached atoms before it keep their keys
        parts["columns"] = s.field_columns
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=repr).encode()).hexdigest()[:24]


def _compute(scene, spec) -> dict:
    """Every atom's unit-gain grid and its description, as arrays."""
    sigs, meta = [], []
    for D in spec["sphere_diameters_m"]:
        for conductor in (True, False):
            for g in spec["sphere_gaps_m"]:
                if not _fits(scene, D, g):
                    continue
                sigs.append(grid_signal(scene, sphere_object(scene, D, g, conductor), antisymmetric=True))
                meta.append(dict(kind="sphere", material="conductor" if conductor else "insulator",
                                 diameter_m=D, depth_m=scene.electrodes.depth_m + g + D / 2, aspect=1.0))
    for aspect in spec["capsule_aspects"]:
        D = spec["capsule_diameter_m"]
        for conductor in (True, False):
            for g in spec["capsule_gaps_m"]:
                if not _fits(scene, D, g):
                    continue
                r0, r90, r45 = (grid_signal(scene, capsule_object(scene, D, aspect, g, y, conductor), antisymmetric=False)
                                for y in (0.0, np.pi / 2, np.pi / 4))
                m = (r0 + r90) / 2
                sigs += [m, (r0 - r90) / 2, r45 - m]
                meta.append(dict(kind="capsule", material="conductor" if conductor else "insulator",
                                 diameter_m=D, depth_m=scene.electrodes.depth_m + g + D / 2, aspect=aspect))
    if spec["columns"]:
        sigs.append(grid_signal(scene, column_object(scene), antisymmetric=True))
        meta.append(dict(kind="column", material="", diameter_m=COLUMN_DIAMETER_M, depth_m=float("nan"), aspect=1.0))
    return {"signals": np.stack(sigs), "meta": json.dumps(meta)}


def default_spec(*, columns: bool = True, capsules: bool = True) -> dict:
    return dict(sphere_diameters_m=list(SPHERE_DIAMETERS_M), sphere_gaps_m=list(SPHERE_GAPS_M),
                capsule_diameter_m=CAPSULE_DIAMETER_M, capsule_aspects=list(CAPSULE_ASPECTS) if capsules else [],
                capsule_gaps_m=list(CAPSULE_GAPS_M), columns=bool(columns),
                half_width_m=HALF_WIDTH_M, step_m=STEP_M)


def dictionary(scene, *, spec: dict | None = None, cache: bool = True):
    """The map's dictionary (electrolocation.estimator.mapping.Atoms) for ``scene``'s water, tank,
    electrodes, field model and gain (module docstring); ``spec`` as :func:`default_spec`."""
    spec = default_spec() if spec is None else spec
    data = None
    path = cache_dir() / "map-atoms" / f"{_key(scene, spec)}.npz"
    if cache and path.exists():
        try:
            with np.load(path, allow_pickle=False) as f:
                data = {"signals": f["signals"], "meta": str(f["meta"])}
        except (OSError, ValueError, KeyError):
            data = None
    if data is None:
        data = _compute(scene, spec)
        if cache:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")   # two processes may build it at once
                np.savez(tmp, signals=data["signals"], meta=np.array(data["meta"]))
                tmp.replace(path)
            except OSError:
                pass                   # a read-only cache: computed again next time
    ax = axis_m(spec["half_width_m"], spec["step_m"])
    gain = scene.amplifier.gain
    sig = data["signals"] * gain
    atoms, k = [], 0
    for m in json.loads(data["meta"]):
        if m["kind"] == "capsule":
            ims = tuple(AtomImage(ax, ax, sig[k + i]) for i in range(3))
            k += 3
        else:
            ims = (AtomImage(ax, ax, sig[k]),)
            k += 1
        atoms.append(Atom(kind=m["kind"], material=m["material"], diameter_m=float(m["diameter_m"]),
                          depth_m=float(m["depth_m"]), aspect=float(m["aspect"]), images=ims))
    models = f"{scene.for_model_image().field_model} field"
    return Atoms.from_atoms(tuple(atoms), reference=(
        f"spheres of {', '.join(f'{d * 1e3:g}' for d in spec['sphere_diameters_m'])} mm (perfect conductor and "
        f"insulator), capsules of aspect {', '.join(f'{a:g}' for a in spec['capsule_aspects']) or 'none'}, "
        f"{'a column' if spec['columns'] else 'no column'}; the scene's {models}"))
