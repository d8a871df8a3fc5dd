"""Field of the emitter pair and the perturbation of a scene's objects (paper section II).

SI units, vectorised over many carriage positions and many objects. The terms are written here
in numpy (``FieldModel.perturbation``, the reference); ``perturbation_fast``, which every reading
uses, sums the same terms by the compiled loops of :mod:`electrolocation.twin.field_kernels`.

Emitters. The two emitter tips are point current electrodes, +I and -I, in water
of conductivity sigma_w (an infinite medium, optionally with mirror images of
the insulating water surface and tank floor):

    phi(r) = I / (4 pi sigma_w) * (1/|r - r+| - 1/|r - r-|),    E = -grad phi.

The current follows from the drive. A 2 V RMS biphasic square wave (paper
III-A; a square wave's amplitude equals its RMS) is applied across

    R_water = 2 R_tip - 2 / (4 pi sigma_w d),   R_tip = ln(2 L / r) / (2 pi sigma_w L),

the spreading resistance of two bare wire tips of radius r = 0.19 mm and
exposed length L (Sunde's thin-cylinder formula; the second term is the mutual
resistance of tips d = 51 mm apart), in series with the electrode-water
interface impedance Z_i of each tip:

    I = V / (R_water + 2 Z_i).

This is why fresh and salt water give different fields for a physical reason:
in fresh water (160 uS/cm, R_water ~ 30 kOhm) the water limits the current, so
I / sigma_w, which sets the field, does not depend on the conductivity; in marine
water (56,000 uS/cm, R_water ~ 86 Ohm) the interface impedance takes part of the
drive (I = 12 mA, not the 23 mA the water alone would pass), and I / sigma_w is
about half the fresh-water value. Z_i = 40 Ohm per tip is a chlorided silver wire
of this area (0.024 cm^2) at ~1 Ohm cm^2, the order of a non-polarisable Ag/AgCl
interface at 1 kHz (range 0.3-10 Ohm cm^2, so 12-400 Ohm, and 0.85-0.15 of the
fresh-water field per volt). With it, the large spheres in marine water need about
twice the fresh gain, as the paper's Fig. 5 used the same gain setting for every
condition but the small spheres in salt water, which took ten times more (VI-A).

Objects. A sphere of radius a and contrast chi = (sigma_t - sigma_w) /
(sigma_t + 2 sigma_w) in the local field E_f becomes a dipole (paper Eq. 1):

    dphi(r) = chi a^3 E_f . r / |r|^3,        r from the sphere centre.

An ellipsoid with semi-axes a_i polarises along each principal axis with
alpha_i = (a1 a2 a3 / 3) (sigma_t - sigma_w) / (sigma_w + L_i (sigma_t - sigma_w)),
L_i its depolarisation factors (a sphere: L = 1/3, which gives back Eq. 1);
a mesh target (STL, loaded with trimesh) is replaced by its inertia-equivalent
ellipsoid, exact for an ellipsoid and a fair first approximation for compact
convex shapes.

A vertical cylinder spanning the water column (section VI-C) is resolved in
depth. A long cylinder in a transverse field that varies slowly along it polarises
locally like the infinite one, whose 2-D potential chi2 a^2 E_h . r_h / |r_h|^2
(chi2 = (sigma_t - sigma_w) / (sigma_t + sigma_w)) is the field of a line of point
dipoles of density q(z) = chi2 a^2 E_h(z) / 2 (integrating the point-dipole kernel
along an infinite line gives 2 r_h / |r_h|^2). So each column is that line over
the water depth, -D <= z <= 0, with E_h(z) the emitters' horizontal field at each
height on the axis:

    dphi(r) = int_{-D}^{0} q(z) . r_h / (|r_h|^2 + (z_r - z)^2)^(3/2) dz,

by Gauss-Legendre quadrature in theta = atan((z - z_r) / rho_0), which takes out
the kernel's peak at the sensor depth (COLUMN_NODES = 10 nodes on each side of it, on the scale rho_0 of
the nearest sensor's distance from the axis; tested against
scipy's adaptive quadrature). With ``boundary_images`` the insulating surface and
floor add the column's first mirror images, as they do the emitters'. The 2-D form
with E_h at the electrode depth, used before, overstates the reading: the field of
point emitters falls off above and below their depth, and the column ends at the
surface and the floor. Over the six-cylinder map, where the 2-D reading is over a tenth of
its peak (and no electrode touches a column), the depth-resolved one is 0.15-0.9 of it, a
median of about 0.5 (tests/twin/test_field_shapes.py).

Field models (``[field] model``, electrolocation.models.scene.FIELD_MODELS). ``"dipole"``: every
object as above and the tank's first-order mirrors, the paper's Eq. 1 (bit for bit the model of
every release before the key existed, and the default of a scene file that does not say).
``"exact"``: a sphere takes its exact multipole series for the two point sources
(electrolocation.twin.sphere; n = 1 is Eq. 1), summed to a stated tolerance, with the surface and
floor reflected to convergence (below). Ellipsoids, meshes and columns keep the dipole models above
in either mode, first-order mirrors included, unless ``[field] shapes = "bem"`` (``spheres = "bem"``
for the spheres too) puts the ellipsoids and meshes into one boundary-element solve
(electrolocation.twin.bem: jointly, so they polarise each other; summed with the other objects'
terms; read from a carriage table built at set-up and cached on disk, :func:`cache_dir`; columns
never). Each object's model is named in every run's metadata (:func:`field_metadata`), never silently. At the built-in scenes' gap (the sphere's top 3 mm under
the tips) Eq. 1 is far off for the 38.1 mm spheres: the exact image's peak is 2.2x Eq. 1's (steel)
and 2.6x (Delrin), its error a median 70-76 % where the reading exceeds a tenth of its peak; 2 %
and 7-9 % for the 12.7 mm spheres (docs/physics.md has the map of its error against size and gap).
``[field] image_model`` sets the estimator's model image apart from the twin (Scene.image_model).
Near and far: a sphere whose higher multipoles stay below FAR_NOISE_FRACTION of the input noise
wherever the electrodes go (:func:`far_sphere`) is read with Eq. 1 (its series to that tolerance),
by the dipole loop, with first-order mirrors: a 10,000-pebble bed costs what Eq. 1 costs.

A scene's perturbation is the sum over its objects: first order, object-object
interaction (the dipole of one object polarising another) is neglected. For two
objects a distance s apart that term is smaller by about (a/s)^3.

Boundaries. With ``scene.boundary_images`` the water surface (z = 0) and the
tank floor (z = -D) are insulating mirrors to first order: each emitter gets an
image of the same sign above the surface and below the floor, and each
induced dipole gets mirror dipoles (z component flipped). For the default
geometry (tips 50 mm under the surface, 110 mm above the floor, 51 mm apart,
the large sphere's centre 72 mm down) the images change the applied field at
the target by 2-5 %, but the differential reading by more, since the direct
terms at the two sensors largely cancel: a median of 19 % where the reading
exceeds a tenth of its peak, 4 % of the peak in rms over the image
(large-steel-fresh), and they end the large Delrin sphere's reliable range (|mean|
> 3 sigma) at about 50 mm instead of 60 mm on the diagonals, which is what the paper
found on its rig ("within roughly 45 mm", VI-B; docs/fidelity.md). The Table I
and Table II scenes have them on, as the real tank does; the many-object clutter
scenes keep them off (the mirrors triple the terms of their field sums);
``[tank] boundary_images = false`` gives the paper's free-space model (Eq. 1,
Fig. 3(A)), and is the default of a scene file that does not say. In ``"dipole"`` mode the
images are not iterated. That is not negligible against the model's own tolerance: reflected to
convergence, the exact spheres' readings move by up to 1.0 % of the image's peak (38.1 mm
spheres; 0.5 % for the 12.7 mm ones), a median 1.2-1.4 % where the reading exceeds a tenth of its
peak (0.5-0.6 %), below the ~1e-3-of-peak noise only at the image's edge (the same change is 2.2 %
of Eq. 1's smaller peak: docs/physics.md). The side walls are off unless ``[tank] side_walls``
(below).

Reflections to convergence (``"exact"``, exact spheres). The surface and floor make the images
z -> eps z + 2 m D of every point (twin.sphere.reflection_group); the sphere sees the emitters
with all their images, and its response is mirrored with all of them, which makes both planes
carry no current. Eq. 1's term factorises (the dipole in the total field, seen at every image of
the sensors) and is summed over DIPOLE_REFLECTIONS = 128 reflections: its tail falls like
1/R^2, and 128 is within 1e-6 of the peak of 512. The higher multipoles go pair by pair over
MULTIPOLE_REFLECTIONS = 4 (within 4e-6 of the peak of 8). Against a plain brute-force image sum
(64 orders a side, every pair's full series, extrapolated in the order) the readings agree to
2e-5 of the peak (tests/twin/test_sphere_series.py). The sphere's dipole is polarised again by its own
images (twin.sphere.dipole_factors: p = chi a^3 (E0 + G p), G the images' field at the centre,
diagonal, from the same maps): for the 38.1 mm steel sphere its dipole changes by 0.4-0.65 % and
the readings by up to 5.5e-4 of the peak, a tenth of a reading's noise. Neglected: the higher
multipoles' part of that interaction, a factor ~a^2 / (2 h d) ~ 0.1 smaller (docs/physics.md).
The emitters' own potential at the
sensors (:meth:`FieldModel.potential`, the misalignment baseline) keeps its first-order mirrors.

Side walls (``[tank] side_walls = true``; needs the surface and floor and the exact model). The
four glass walls (x = +-W_x / 2, y = +-W_y / 2, the scene's ``size_mm``) are insulating too. Between
the surface and floor the far field is two-dimensional (it falls like 1/r^2, not 1/r^3), so walls
375 mm away are not far: they move the built-in scenes' exact readings by 0.36-0.75 % of the peak
(1.3 noise sd at the 38.1 mm steel sphere). Each wall image (twin.sphere.wall_group: whole cells of
the image lattice, WALL_CELLS = 4 a side, within 3e-5 of the peak of 16) carries its whole line of
surface and floor images, summed in closed form, 2 t / (D |t|^2) (twin.sphere.wall_lines; to
~exp(-pi R / D), 1e-5 of the walls' term, at R >= 0.6 m); it enters Eq. 1's term of the exact
spheres, for the emitters' field at the centre and for the dipole seen at the sensors. Left out:
the walls' images of the higher multipoles (~2 % of the walls' term, ~1.5e-4 of the peak), of the
other objects and in the dipole's self-polarisation (~3 % of it, 2e-5 of the peak). Tested against a plain 3-D image
sum (tests/twin/test_side_walls.py). The MuJoCo plugin has not got them: such a twin reads through the
callback (``Twin.sensor_path_reason`` says so).

The differential signal is dphi(sensor_a) - dphi(sensor_b): with no object
both sensors sit on the emitters' bisector and read the same potential.
"""

from __future__ import annotations

import hashlib
import math
import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from electrolocation.models.scene import Scene, SceneError
from electrolocation.twin import sphere

_FOUR_PI = 4.0 * math.pi
# Depth quadrature of a vertical column: Gauss-Legendre nodes on each side of the sensors'
# depth, in theta = atan((z - z_r) / rho_0), rho_0 the nearest sensor's distance from the axis
# (module docstring). 10 a side: within 1e-5 of scipy's adaptive quadrature at every pose of
# tests/twin/test_field_shapes.py, and within 4e-7 of the map's peak over 150 random poses of the
# six-column map (bench/bench_field.py's reference), far below the noise (~1e-3 of the peak);
# 16 a side gave 4e-9 at 1.65x the cost, 8 gave 2e-6 at 0.8x.
COLUMN_NODES = 10
_GL_X, _GL_W = np.polynomial.legendre.leggauss(COLUMN_NODES)
# perturbation_fast's threads: numba's loops release the GIL, so blocks of poses run side by side
FIELD_THREADS = max(1, min(2, os.cpu_count() or 1))
THREAD_MIN_WORK = 20_000                 # pose-object terms below which one thread is quicker
CHUNK_POSES = 50_000                     # poses per call of the compiled loops (memory: a few MB)
_POOL: tuple[int, int, ThreadPoolExecutor] | None = None       # (process id, threads, the pool)
SPHERE_WORK = 50                         # an exact sphere's cost in point-dipole terms (the thread rule)
# The exact spheres' reflections in the mirrored tank (module docstring, "Boundaries"): Eq. 1's term
# over 128 reflections (257 images of each emitter and of each sensor; its tail falls like 1/R^2,
# 128 against 512: below 1e-6 of the image's peak) and the higher multipoles over 4 (9 and 9;
# against 8: below 4e-6 of the peak). docs/physics.md has the convergence table.
DIPOLE_REFLECTIONS = 128
MULTIPOLE_REFLECTIONS = 4
# [tank] side_walls: whole cells of the walls' image lattice on each side (twin.sphere.wall_group;
# docs/physics.md has the convergence)
WALL_CELLS = 4


def _thread_pool(threads: int) -> ThreadPoolExecutor:
    """The threads of :meth:`FieldModel.perturbation_fast`, started once per process (a pool per
    call cost more than a mid-sized batch's sums). A forked child (a worker process) starts its own:
    threads do not survive a fork."""
    global _POOL
    if _POOL is None or _POOL[0] != os.getpid() or _POOL[1] != threads:
        _POOL = (os.getpid(), threads, ThreadPoolExecutor(threads, thread_name_prefix="field"))
    return _POOL[2]


def _close_pool_before_fork() -> None:
    """Join the idle threads before a fork (Gymnasium's AsyncVectorEnv forks its workers): forking
    a process with threads alive is unsafe, and Python 3.12 warns about it. The next batch after
    the fork starts the pool again."""
    global _POOL
    if _POOL is not None and _POOL[0] == os.getpid():
        _POOL[2].shutdown(wait=True)
    _POOL = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(before=_close_pool_before_fork)


OBJECT_MODELS = {
    "sphere-series": "the sphere's exact multipole series (twin.sphere), reflections to convergence",
    "sphere-far-dipole": "a far sphere under the exact model: Eq. 1, its higher multipoles below FAR_NOISE_FRACTION "
                         "of the input noise wherever the electrodes go; first-order mirrors",
    "dipole": "Eq. 1's point dipole, first-order mirrors",
    "ellipsoid-dipole": "the ellipsoid's polarisation tensor (a point dipole), first-order mirrors",
    "mesh-ellipsoid-dipole": "the inertia-equivalent ellipsoid's point dipole, first-order mirrors",
    "column-line-dipoles": "a depth-resolved line of 2-D dipoles, first-order mirrors",
    "bem": "a boundary-element solve of the object's own surface (twin.bem), jointly with the scene's other bem "
           "objects (they polarise each other), the surface and floor by the image series (bem.IMAGE_ORDER "
           "reflections); summed with the other objects' terms",
}

# The boundary-element objects ([field] shapes / spheres = "bem", docs/physics.md): each object's
# surface starts at BEM_PANELS panels (docs/bem.md: a sphere within 0.5 % of the series' peak at
# 2,000) and is refined, up to BEM_MAX_PANELS for all of them together, until no electrode on the
# electrodes' plane can come nearer a panel than bem.MIN_CLEARANCE_RATIO panel sizes (the solver's
# 0.5 % rule); beyond that the scene is refused. 8,000 panels is a 512 MB matrix and ~30 s of set-up
# on the 2-core machine. Columns are never bem (their carriage poses beside the column are refused
# by that rule: 48 % of the six-column map's grid, docs/bem.md).
BEM_PANELS = 2000
BEM_MAX_PANELS = 8000
BEM_SOLVERS = 4                         # solvers kept for moved objects (each a factorised matrix)
BEM_CHUNK = 256                         # poses per batched solve (the densities: M x 256 floats)
# The bem objects' carriage table (twin.bem.CarriageTable, built at set-up over the workspace and the
# image's survey box, CACHE_DIR on disk keyed by a hash of the geometry): 2 mm steps, within 3.7e-4 of
# the peak of direct solves, a median 1.2e-5 (docs/bem.md). A reading off the table (another carriage
# height, moved objects, tips out of their rigid pattern, outside the box) is a direct solve.
BEM_TABLE_STEP_M = 0.002
BEM_TABLE_VERSION = 1                   # part of the cache key: bump when the solve's numbers change


def cache_dir():
    """Where the bem tables are kept: $ELECTROLOCATION_CACHE, else $XDG_CACHE_HOME/electrolocation,
    else ~/.cache/electrolocation."""
    if os.environ.get("ELECTROLOCATION_CACHE"):
        return Path(os.environ["ELECTROLOCATION_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "electrolocation"


# The near/far rule of the exact model: a sphere whose higher multipoles (n >= 2) stay below this
# fraction of the scene's input-referred noise even with a tip straight above it (the series' tail
# bound at its closest approach, the electrodes' plane) is read with Eq. 1's dipole kernel, which
# is its series to that tolerance. 1e-2 of 0.3 uV is 3 nV: a 4-8 mm pebble 90 mm under the tips
# (at most 0.3 nV) is far; the 38.1 mm sphere under the gravel scene's tips (7 uV) is near.
FAR_NOISE_FRACTION = 1e-2


def far_sphere(scene: Scene, obj, k: float | None = None) -> bool:
    """Whether an exact-model sphere is far (FAR_NOISE_FRACTION): its series' tail after n = 1,
    A x^2 / (1 - x) with A = k c* a / g^2, x = a^2 / g^2, g its centre's height over or under the
    electrodes' plane, is below that fraction of the input noise. A sphere with a double layer is
    never far (its orders' contrasts differ)."""
    if obj.shape != "sphere" or scene.field_model != "exact" or obj.double_layer_f_per_m2 is not None:
        return False
    if k is None:
        k = emitter_current_a(scene) / (_FOUR_PI * scene.water_conductivity_s_per_m)
    g = abs(obj.position_m[2] + scene.electrodes.depth_m)
    a = obj.radius_m
    x = a * a / (g * g)
    cs = sphere.c_star(sphere.coefficients(obj.conductivity_s_per_m, scene.water_conductivity_s_per_m, a, n_max=8))
    return bool(x < 1 and k * cs * a / (g * g) * x * x / (1 - x) <= FAR_NOISE_FRACTION * scene.amplifier.input_noise_v)


def is_bem_object(scene: Scene, obj) -> bool:
    """Whether ``obj`` is read by the boundary-element solve: under ``[field] model = "exact"``, an
    ellipsoid or mesh with ``[field] shapes = "bem"``, a sphere with ``[field] spheres = "bem"``
    (never a column)."""
    if scene.field_model != "exact":
        return False
    if obj.shape == "sphere":
        return scene.field_spheres == "bem"
    return obj.shape in ("ellipsoid", "mesh") and scene.field_shapes == "bem"


def object_models(scene: Scene) -> tuple[str, ...]:
    """The field model each object of ``scene`` is read with (keys of OBJECT_MODELS): under
    ``[field] model = "exact"`` a sphere takes its exact series (a far one Eq. 1, FAR_NOISE_FRACTION),
    or the boundary-element solve with ``[field] spheres = "bem"``; ellipsoids and meshes the
    boundary-element solve with ``[field] shapes = "bem"``, else their dipole model, as columns
    always (:func:`is_bem_object`)."""
    out = []
    k = emitter_current_a(scene) / (_FOUR_PI * scene.water_conductivity_s_per_m)
    for o in scene.objects:
        if is_bem_object(scene, o):
            out.append("bem")
        elif o.shape == "sphere":
            if scene.field_model != "exact":
                out.append("dipole")
            else:
                out.append("sphere-far-dipole" if far_sphere(scene, o, k) else "sphere-series")
        else:
            out.append({"cylinder": "column-line-dipoles", "ellipsoid": "ellipsoid-dipole",
                        "mesh": "mesh-ellipsoid-dipole"}[o.shape])
    return tuple(out)


def field_metadata(scene: Scene) -> dict:
    """What every run.json, image and ``--json`` says about the field: the twin's model, the model
    image's, each object's model (counted; the target's by name) and the tank's reflections."""
    models = object_models(scene)
    counts: dict[str, int] = {}
    for m in models:
        counts[m] = counts.get(m, 0) + 1
    if not scene.boundary_images:
        refl = "none (free space)"
    elif scene.field_model == "exact" and "sphere-series" in counts:
        refl = (f"surface and floor: exact spheres to convergence ({DIPOLE_REFLECTIONS} reflections for Eq. 1's "
                f"term, {MULTIPOLE_REFLECTIONS} for the higher multipoles, the dipole polarised again by its images); "
                f"other objects first-order mirrors")
    else:
        refl = "surface and floor, first-order mirrors"
    if scene.boundary_images and "bem" in counts:
        from electrolocation.twin.bem import IMAGE_ORDER
        refl += f"; bem objects: the two-plane image series, {IMAGE_ORDER} reflections"
    if getattr(scene, "side_walls", False):
        refl += (f"; side walls {scene.tank_size_m[0] * 1e3:.0f} x {scene.tank_size_m[1] * 1e3:.0f} mm: the exact "
                 f"spheres' Eq. 1 term, {WALL_CELLS} image cells a side")
    out = {"model": scene.field_model, "image_model": scene.image_model, "objects": counts,
           "reflections": refl}
    if scene.field_model == "exact":
        out["shapes"], out["spheres"] = scene.field_shapes, scene.field_spheres
    if scene.objects:
        out["target"] = f"{scene.objects[0].name}: {models[0]}"
    return out


def contrast_sphere(sigma_t, sigma_w):
    """Eq. 1's contrast factor chi in [-1/2, 1]."""
    return (np.asarray(sigma_t, float) - sigma_w) / (np.asarray(sigma_t, float) + 2.0 * sigma_w)


def contrast_cylinder(sigma_t, sigma_w):
    """The 2-D contrast factor chi2 in [-1, 1]."""
    return (np.asarray(sigma_t, float) - sigma_w) / (np.asarray(sigma_t, float) + sigma_w)


def depolarisation_factors(semi_axes_m) -> np.ndarray:
    """Depolarisation factors (L1, L2, L3) of an ellipsoid, summing to 1 (Carlson's R_D).

    L_i = (a1 a2 a3 / 3) R_D(a_j^2, a_k^2, a_i^2); a sphere gives 1/3 each.
    """
    from scipy.special import elliprd
    a = np.asarray(semi_axes_m, float)
    sq = a**2
    pre = a.prod() / 3.0
    return np.array([pre * elliprd(sq[1], sq[2], sq[0]), pre * elliprd(sq[0], sq[2], sq[1]),
                     pre * elliprd(sq[0], sq[1], sq[2])])


def polarisation_tensor(obj, sigma_w: float) -> np.ndarray:
    """(3, 3) tensor A with dphi(r) = (A E_f) . r / |r|^3 for a solid object.

    Sphere: A = chi a^3 I (Eq. 1). Ellipsoid (and a mesh's equivalent ellipsoid):
    along each principal axis alpha_i = (a1 a2 a3 / 3) (sigma_t - sigma_w) /
    (sigma_w + L_i (sigma_t - sigma_w)), rotated into the tank frame.
    """
    st = obj.conductivity_s_per_m
    if obj.shape == "sphere":
        return float(contrast_sphere(st, sigma_w)) * obj.radius_m**3 * np.eye(3)
    semi = np.asarray(obj.semi_axes_m, float)
    lf = depolarisation_factors(semi)
    alpha = semi.prod() / 3.0 * (st - sigma_w) / (sigma_w + lf * (st - sigma_w))
    r = obj.rotation_matrix
    return r @ np.diag(alpha) @ r.T


def tip_resistance_ohm(sigma_w: float, wire_radius_m: float, length_m: float) -> float:
    """Spreading resistance of one thin bare wire tip (Sunde)."""
    return math.log(2.0 * length_m / wire_radius_m) / (2.0 * math.pi * sigma_w * length_m)


def emitter_current_a(scene: Scene) -> float:
    """Amplitude of the emitter current [A] for the scene's water and electrodes."""
    el, sw = scene.electrodes, scene.water_conductivity_s_per_m
    r_tip = tip_resistance_ohm(sw, el.wire_diameter_m / 2, el.exposed_length_m)
    r_water = 2.0 * r_tip - 2.0 / (_FOUR_PI * sw * el.emitter_spacing_m)
    return el.drive_v_rms / (r_water + 2.0 * el.interface_impedance_ohm)


def _mirror_z(z, depth_m):
    """The first-order images of heights z under the surface (0) and floor (-depth): (3, ...)."""
    return np.stack([z, -z, -2.0 * depth_m - z])


class FieldModel:
    """The field solver for one scene.

    Objects can be moved (``centres_m``) without rebuilding: the MuJoCo sensor
    passes the bodies' current positions.
    """

    def __init__(self, scene: Scene, *, bem_table: bool = True):
        """``bem_table``: build (or load from :func:`cache_dir`) the bem objects' carriage table at
        set-up; False reads them by direct solves only."""
        self.scene = scene
        self.sigma_w = scene.water_conductivity_s_per_m
        self.current_a = emitter_current_a(scene)
        self.k = self.current_a / (_FOUR_PI * self.sigma_w)  # phi = k (1/r+ - 1/r-)
        self.depth_m = scene.water_depth_m
        self.images = bool(scene.boundary_images)
        objs = scene.objects
        self.names = tuple(o.name for o in objs)
        self.centres_m = np.array([o.position_m for o in objs], dtype=float).reshape(-1, 3)
        self.radius_m = np.array([o.radius_m for o in objs], dtype=float)
        sig = np.array([o.conductivity_s_per_m for o in objs], dtype=float)
        self.is_cylinder = np.array([o.shape == "cylinder" for o in objs], dtype=bool)
        # [field] model = "exact": spheres take the full series (electrolocation.twin.sphere); every
        # other object keeps its dipole model (object_models names each)
        self.model = scene.field_model
        self.is_bem = np.array([is_bem_object(scene, o) for o in objs], dtype=bool)
        self.is_exact_sphere = np.array([self.model == "exact" and o.shape == "sphere" and not far_sphere(scene, o, self.k)
                                         for o in objs], dtype=bool) & ~self.is_bem
        # cylinders: dphi = s E_h.r_h/|r_h|^2 with s = chi2 a^2; solids: dphi = (A E).r/|r|^3
        self.strength = contrast_cylinder(sig, self.sigma_w) * self.radius_m**2
        self.tensors = np.array([np.zeros((3, 3)) if o.shape == "cylinder" else polarisation_tensor(o, self.sigma_w)
                                 for o in objs]).reshape(-1, 3, 3)
        solid = ~self.is_cylinder & ~self.is_exact_sphere & ~self.is_bem        # the point dipoles
        self.is_dipole_solid = solid
        self._isotropic = bool(np.all([o.shape == "sphere" for o, s in zip(objs, solid) if s]))
        self._iso_strength = self.tensors[solid, 0, 0] if solid.any() else np.zeros(0)
        # the compiled loops' arguments (perturbation_fast)
        self._solid_tensors = np.ascontiguousarray(self.tensors[solid].transpose(1, 2, 0))   # (3, 3, K)
        self._column_strength = 0.5 * self.strength[self.is_cylinder]     # q = chi2 a^2 E_h / 2
        self._column_radius = np.ascontiguousarray(self.radius_m[self.is_cylinder])
        self._solid_centres = np.ascontiguousarray(self.centres_m[None, solid].transpose(0, 2, 1))   # (1, 3, K)
        self._column_centres = np.ascontiguousarray(self.centres_m[None, self.is_cylinder])
        self._last_centres = None       # _prepared_centres: the last centres given, as the loops take them
        self._setup_exact_spheres(scene, objs)
        offs = scene.electrodes.offsets_m()
        self.offsets_m = offs
        # (4, 3) the tips' offsets in the order field_kernels.carriage_poses takes them
        self._tip_offsets = np.array([offs[k] for k in ("emitter_pos", "emitter_neg", "sensor_a", "sensor_b")])
        self.electrode_z_m = float(offs["sensor_a"][2])
        self._bem_solvers: dict = {}
        self._bem_table = None
        self.bem_panels = 0
        self.bem_table_source = None                      # "built" / "cache" (its path), for the record
        self.has_bem = bool(self.is_bem.any())
        if self.has_bem:
            self._bem_centres = self.centres_m[self.is_bem].copy()
            self._bem_at_setup = self._bem_bodies(self._bem_centres)   # refuse a bad mesh before any reading
            self.bem_panels = sum(len(b.faces) for b in self._bem_at_setup)
            if bem_table:
                self._bem_table = self._bem_table_setup()
            else:
                self._bem_solver(self._bem_centres)

    def _setup_exact_spheres(self, scene: Scene, objs) -> None:
        """The exact spheres' arguments of ``field_kernels.spheres``: each sphere's c_n table, the
        truncation's bound and tolerances, and the tank's reflection group (module docstring)."""
        ex = self.is_exact_sphere
        spheres = [o for o, e in zip(objs, ex) if e]
        z_e = -scene.electrodes.depth_m
        width = max([sphere.table_order(o.radius_m, abs(z_e - o.position_m[2]) - o.radius_m) for o in spheres],
                    default=1)
        coef = [self._sphere_coefficients(o, width) for o in spheres]
        self._sphere_coef = np.ascontiguousarray(np.array(coef, float).reshape(len(spheres), width + 1))
        self._sphere_cstar = np.array([sphere.c_star(c) for c in coef], float)
        self._sphere_radius = np.ascontiguousarray(self.radius_m[ex])
        self._sphere_centres = np.ascontiguousarray(self.centres_m[None, ex].transpose(0, 2, 1))   # (1, 3, Ks)
        self.dipole_reflections = DIPOLE_REFLECTIONS if self.images else 0
        self.multipole_reflections = MULTIPOLE_REFLECTIONS if self.images else 0
        eps, shift, _ = sphere.reflection_group(self.dipole_reflections, self.depth_m)
        self._group = (np.ascontiguousarray(eps), np.ascontiguousarray(shift))
        self._g1, self._g2 = len(eps), sphere.group_size(self.multipole_reflections)
        self._abs_tol = sphere.ABS_TOL_NOISE * scene.amplifier.input_noise_v
        # [tank] side_walls: the glass walls' images for Eq. 1's term of the exact spheres (module
        # docstring, "Side walls"); they need the surface and floor (each wall image is a line of them)
        self.side_walls = bool(getattr(scene, "side_walls", False))
        if self.side_walls and not (self.images and self.model == "exact"):
            raise SceneError(f"{scene.source}: [tank] side_walls needs boundary_images = true and [field] model = "
                             f"\"exact\" (the walls mirror the exact spheres' field, with its surface and floor images)")
        self._walls = sphere.wall_group(WALL_CELLS, scene.tank_size_m) if self.side_walls else None

    def _sphere_coefficients(self, o, width: int) -> np.ndarray:
        """The in-phase c_n (n = 0..width) of one exact sphere: the plain sphere's, or with a double
        layer (``[[objects]] interface``) what the synchronous detector's in-phase output sees."""
        if o.double_layer_f_per_m2 is None:
            return sphere.coefficients(o.conductivity_s_per_m, self.sigma_w, o.radius_m, n_max=width)
        return sphere.detected_coefficients(o.conductivity_s_per_m, self.sigma_w, o.radius_m, o.double_layer_f_per_m2,
                                            o.charge_transfer_ohm_m2, self.scene.electrodes.drive_hz, n_max=width)

    # ---------------------------------------------------------------- boundary-element objects
    def _bem_solver(self, centres):
        """The :class:`~electrolocation.twin.bem.BemSolver` of the bem objects at ``centres`` (Kb, 3),
        assembled and factorised once per placement (BEM_SOLVERS kept). Each body is refined from
        BEM_PANELS until an electrode on the electrodes' plane stays MIN_CLEARANCE_RATIO panel sizes
        from every panel (the solver's 0.5 % rule), BEM_MAX_PANELS in all. Raises SceneError (one line
        naming the scene file, the object and, for a mesh, its file) for a bad mesh or a scene the
        rule cannot meet."""
        from electrolocation.twin import bem
        key = np.round(np.asarray(centres, float), 9).tobytes()
        got = self._bem_solvers.get(key)
        if got is not None:
            return got
        same = np.array_equal(np.asarray(centres, float), self._bem_centres)
        bodies = self._bem_at_setup if same else self._bem_bodies(centres)
        planes = (0.0, -self.depth_m) if self.images else ()
        try:
            solver = bem.BemSolver(bodies, self.sigma_w, planes=planes)
        except bem.BemError as exc:
            raise SceneError(f"{self.scene.source}: [field] boundary-element model: {exc}") from None
        if len(self._bem_solvers) >= BEM_SOLVERS:
            self._bem_solvers.pop(next(iter(self._bem_solvers)))
        self._bem_solvers[key] = solver
        return solver

    def _bem_bodies(self, centres):
        """The bem objects' surfaces at ``centres`` (Kb, 3), refined to the clearance rule and checked
        (closed, outward, not self-intersecting, not crossing each other or the planes) as
        :class:`~electrolocation.twin.bem.BemSolver` checks them, without its assembly; SceneError
        as :meth:`_bem_solver`."""
        from electrolocation.twin import bem
        objs = [replace(o, position_m=tuple(float(v) for v in c))
                for o, c in zip([o for o, b in zip(self.scene.objects, self.is_bem) if b], centres)]
        z_e = self.electrode_z_m
        bodies = []
        names = [o.name for o in objs]
        named = f"{names[:4]}" + (f" and {len(names) - 4} more" if len(names) > 4 else "")
        try:
            if len(objs) * BEM_PANELS > BEM_MAX_PANELS:
                raise bem.BemError(f"objects {named}: {len(objs)} boundary-element objects of at least {BEM_PANELS} "
                                   f"panels each, more than {BEM_MAX_PANELS} together; use the dipole model for some")
            for o in objs:
                panels = BEM_PANELS
                while True:
                    b = bem.body_from_object(o, panels=panels)
                    tri = b.triangles()
                    edges = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], axis=1)
                    size = np.linalg.norm(edges, axis=2).max(axis=1)
                    gap = z_e - tri.mean(axis=1)[:, 2]          # no tip on the plane comes nearer a centroid
                    need = float((bem.MIN_CLEARANCE_RATIO * size / np.maximum(gap, 1e-12)).max())
                    if need <= 1.0:
                        break
                    more = int(math.ceil(len(tri) * need * need * 1.1))
                    if more > BEM_MAX_PANELS or panels >= BEM_MAX_PANELS:
                        raise bem.BemError(
                            f"object {o.name!r}: its top is {(z_e - tri[:, :, 2].max()) * 1e3:.2f} mm under the electrode "
                            f"tips, too near for its {len(tri)}-panel surface (the 0.5 % rule needs "
                            f"{bem.MIN_CLEARANCE_RATIO:g} panel sizes, about {more} panels, more than {BEM_MAX_PANELS}); "
                            "move it down or use the dipole model")
                    panels = more
                bodies.append(b)
            total = sum(len(b.faces) for b in bodies)
            if total > BEM_MAX_PANELS:
                raise bem.BemError(f"objects {named}: {total} boundary-element panels together, "
                                   f"more than {BEM_MAX_PANELS} (a {total}^2 matrix); use the dipole model for some")
            planes = (0.0, -self.depth_m) if self.images else ()
            for b in bodies:
                bem._check_body(b, planes)
            bem._check_overlaps(bodies)
        except (bem.BemError, ValueError, OSError) as exc:
            msg = str(exc)
            for o in objs:
                if o.mesh_file and repr(o.name) in msg:
                    msg = f"{msg} (mesh file {o.mesh_file})"
                    break
            raise SceneError(f"{self.scene.source}: [field] boundary-element model: {msg}") from None
        return bodies

    def _bem_table_setup(self):
        """The bem objects' :class:`~electrolocation.twin.bem.CarriageTable` over the workspace, the
        survey box and the estimator's off-grid model's reach (BEM_TABLE_STEP_M), loaded from :func:`cache_dir` if a table of this very geometry
        (bodies, conductivities, planes, images, tips, drive, grid: a SHA-256 of them) was built
        before, else built (batched solves) and saved there."""
        from electrolocation.twin import bem
        bodies = self._bem_at_setup
        sc = self.scene
        ws, pr, t = sc.workspace, sc.prior_box, np.asarray(sc.truth_xy_m, float)
        # the carriages the readings ask for: the workspace, the survey box, and the estimator's
        # off-grid model at every particle - carriage offset (truth - (particle - carriage))
        lo = np.minimum.reduce([[ws.x_min_m, ws.y_min_m], [sc.survey_box.x_min_m, sc.survey_box.y_min_m],
                                t - [pr.x_max_m, pr.y_max_m] + [ws.x_min_m, ws.y_min_m]])
        hi = np.maximum.reduce([[ws.x_max_m, ws.y_max_m], [sc.survey_box.x_max_m, sc.survey_box.y_max_m],
                                t - [pr.x_min_m, pr.y_min_m] + [ws.x_max_m, ws.y_max_m]])
        h = BEM_TABLE_STEP_M
        lo, hi = np.floor(lo / h) * h - 2 * h, np.ceil(hi / h) * h + 2 * h
        x = lo[0] + h * np.arange(int(round((hi[0] - lo[0]) / h)) + 1)
        y = lo[1] + h * np.arange(int(round((hi[1] - lo[1]) / h)) + 1)
        digest = hashlib.sha256()
        planes = (0.0, -self.depth_m) if self.images else ()
        for part in (np.concatenate([b.triangles().ravel() for b in bodies]), [b.conductivity_s_per_m for b in bodies],
                     bem.image_maps(planes), self._tip_offsets, x, y,
                     np.array([self.k, self.sigma_w, bem.FAR_RATIO, BEM_TABLE_VERSION], float)):
            digest.update(np.ascontiguousarray(part, dtype=float).tobytes())
        path = cache_dir() / f"bem-table-{digest.hexdigest()[:32]}.npz"
        try:
            with np.load(path) as z:
                values = z["values_v"]
            if values.shape == (len(x), len(y)):
                self.bem_table_source = f"cache ({path})"
                return bem.CarriageTable(x, y, values)
        except (OSError, ValueError, KeyError):
            pass
        table = self._bem_solver(self._bem_centres).carriage_table(self._tip_offsets, self.k, x, y)
        self.bem_table_source = f"built ({len(x)} x {len(y)} poses)"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
            np.savez(tmp, values_v=table.values_v)
            os.replace(tmp, path)
            self.bem_table_source += f", saved to {path}"
        except OSError as exc:
            warnings.warn(f"the boundary-element carriage table could not be cached in {path.parent}: {exc}")
        return table

    def _bem_same_centres(self, centres) -> bool:
        """Whether (K, 3) centres put the bem objects where they were set up (the table's geometry)."""
        return np.ndim(centres) == 2 and np.array_equal(np.asarray(centres, float)[self.is_bem], self._bem_centres)

    def _bem_diff(self, pts, ep, en, centres) -> np.ndarray:
        """The bem objects' differential reading dphi(a) - dphi(b) (n,) at sensors ``pts`` (n, 2, 3)
        for emitters ``ep``, ``en`` (n, 3): from the carriage table where the tips are the carriage's
        rigid pattern at its height and the objects where they were set up, else direct solves."""
        n = len(pts)
        out = np.full(n, np.nan)
        table = self._bem_table
        if table is not None and (centres is None or self._bem_same_centres(centres)):
            xy = ep - self._tip_offsets[0]
            rigid = ((np.abs(xy[:, 2]) < 1e-12) & (np.abs(en - self._tip_offsets[1] - xy).max(axis=1) < 1e-12)
                     & (np.abs(pts[:, 0] - self._tip_offsets[2] - xy).max(axis=1) < 1e-12)
                     & (np.abs(pts[:, 1] - self._tip_offsets[3] - xy).max(axis=1) < 1e-12))
            if rigid.any():
                out[rigid] = table.signal_v(xy[rigid, :2])
        todo = np.flatnonzero(np.isnan(out))
        if len(todo):
            d = np.zeros((len(todo), 2))
            c = centres if centres is None or np.ndim(centres) == 2 else np.asarray(centres)[todo]
            self._bem_add(pts[todo], ep[todo], en[todo], c, d)
            out[todo] = d[:, 0] - d[:, 1]
        return out

    def _bem_add(self, pts, ep, en, centres, out) -> None:
        """Add the bem objects' perturbation at sensor points ``pts`` (n, P, 3) for emitters ``ep``,
        ``en`` (n, 3) into ``out`` (n, P): one joint solve of all of them. ``centres`` are all the
        objects' centres (K, 3), (n, K, 3) or None (the scene's). Moved objects: a common horizontal
        move is the tips moved the other way (the planes are horizontal); any other gets its own
        solver (:meth:`_bem_solver`)."""
        n = len(pts)
        if centres is None:
            groups = [(slice(0, n), np.zeros(3), self._bem_centres)]
        else:
            c = np.asarray(centres, float)
            c = c[None] if c.ndim == 2 else c
            groups = []
            for i in range(len(c)) if len(c) > 1 else [None]:
                cb = (c[0] if i is None else c[i])[self.is_bem]
                d = cb - self._bem_centres
                sl = slice(0, n) if i is None else slice(i, i + 1)
                if np.all(np.abs(d - d[0]) < 1e-12) and abs(d[0, 2]) < 1e-12:
                    groups.append((sl, d[0], self._bem_centres))
                else:
                    groups.append((sl, np.zeros(3), cb))
        q = np.array([self.k, -self.k])
        for sl, shift, cb in groups:
            solver = self._bem_solver(cb)
            p, src = pts[sl] - shift, np.stack([ep[sl], en[sl]], axis=1) - shift
            for s in range(0, len(p), BEM_CHUNK):
                out[sl][s:s + BEM_CHUNK] += solver.perturbation(p[s:s + BEM_CHUNK], src[s:s + BEM_CHUNK], q, check=False)

    def object_models(self) -> tuple[str, ...]:
        """The field model of each object, in the scene's order (what every run's metadata lists)."""
        return object_models(self.scene)

    # ---------------------------------------------------------------- emitter field
    def _source_images(self, src):
        """(..., 3) source positions -> (n_img, ..., 3)."""
        if not self.images:
            return src[None]
        z = _mirror_z(src[..., 2], self.depth_m)
        out = np.broadcast_to(src, (3,) + src.shape).copy()
        out[..., 2] = z
        return out

    def potential(self, points, emitter_pos, emitter_neg):
        """Emitter potential [V] at (..., 3) points; emitters broadcast against points."""
        points = np.asarray(points, float)
        px, py, pz = points[..., 0], points[..., 1], points[..., 2]
        phi = 0.0
        for src, sign in ((emitter_pos, 1.0), (emitter_neg, -1.0)):
            src = np.asarray(src, float)
            sz = src[..., 2]
            h2 = (px - src[..., 0]) ** 2 + (py - src[..., 1]) ** 2
            for z in ((sz, -sz, -2.0 * self.depth_m - sz) if self.images else (sz,)):   # _mirror_z's images
                phi = phi + sign / np.sqrt(h2 + (pz - z) ** 2)
        return self.k * phi

    def field(self, points, emitter_pos, emitter_neg):
        """Emitter field E = -grad phi [V/m] at (..., 3) points."""
        points = np.asarray(points, float)
        px, py, pz = points[..., 0], points[..., 1], points[..., 2]
        ex = ey = ez = 0.0
        for src, sign in ((emitter_pos, 1.0), (emitter_neg, -1.0)):
            for img in self._source_images(np.asarray(src, float)):
                dx, dy, dz = px - img[..., 0], py - img[..., 1], pz - img[..., 2]
                r2 = dx * dx + dy * dy + dz * dz
                w = sign / (r2 * np.sqrt(r2))
                ex = ex + dx * w
                ey = ey + dy * w
                ez = ez + dz * w
        return self.k * np.stack(np.broadcast_arrays(ex, ey, ez), axis=-1)

    # ---------------------------------------------------------------- perturbation
    def perturbation(self, points, emitter_pos, emitter_neg, centres_m=None):
        """Summed object perturbation dphi [V] at points.

        Args:
            points: (N, P, 3) observation points (the sensors) for N carriage poses.
            emitter_pos, emitter_neg: (N, 3) emitter tips.
            centres_m: (K, 3) or (N, K, 3) object centres; default the scene's.
        Returns:
            (N, P) perturbation potential [V] (amplitude, in phase with the drive).
        """
        points = np.asarray(points, float)
        ep = np.asarray(emitter_pos, float)[:, None, :]        # (N,1,3)
        en = np.asarray(emitter_neg, float)[:, None, :]
        c = self.centres_m if centres_m is None else np.asarray(centres_m, float)
        if c.ndim == 2:
            c = np.broadcast_to(c[None], (points.shape[0],) + c.shape)
        cyl = self.is_cylinder
        sph = self.is_dipole_solid
        out = np.zeros(points.shape[:2])
        if cyl.any():
            out += self._columns(points, ep, en, c[:, cyl])
        for o in np.flatnonzero(self.is_exact_sphere):
            j = int(np.flatnonzero(np.flatnonzero(self.is_exact_sphere) == o)[0])
            for i in range(points.shape[0]):
                out[i] += sphere.tank_perturbation(
                    self.k, c[i, o], self.radius_m[o], self._sphere_coef[j], np.stack([ep[i, 0], en[i, 0]]), points[i],
                    dipole_order=self.dipole_reflections, multipole_order=self.multipole_reflections,
                    depth_m=self.depth_m, abs_tol=self._abs_tol, walls=self._walls)
        if self.is_bem.any():
            self._bem_add(points, ep[:, 0], en[:, 0], None if centres_m is None else c, out)
        if sph.any():
            e_f = self.field(c[:, sph], ep, en)                   # (N,Ks,3) at each centre
            if self._isotropic:
                p = e_f * self._iso_strength[None, :, None]         # (N,Ks,3) dipole terms
            else:
                p = np.einsum("kij,nkj->nki", self.tensors[sph], e_f)
            cs = c[:, sph]
            centres = [cs]
            moments = [p]
            if self.images:
                zi = _mirror_z(cs[..., 2], self.depth_m)
                for j in (1, 2):
                    ci = cs.copy()
                    ci[..., 2] = zi[j]
                    pi = p.copy()
                    pi[..., 2] *= -1.0
                    centres.append(ci)
                    moments.append(pi)
            for ci, pi in zip(centres, moments):
                dx = points[:, :, None, 0] - ci[:, None, :, 0]     # (N,P,Ks)
                dy = points[:, :, None, 1] - ci[:, None, :, 1]
                dz = points[:, :, None, 2] - ci[:, None, :, 2]
                r2 = dx * dx + dy * dy + dz * dz
                dot = dx * pi[:, None, :, 0] + dy * pi[:, None, :, 1] + dz * pi[:, None, :, 2]
                out += (dot / (r2 * np.sqrt(r2))).sum(-1)
        return out

    def _column_nodes(self, z_ref, rho0) -> tuple[np.ndarray, np.ndarray]:
        """Heights z (n, Kc, 2Q) and weights of the depth quadrature over -D <= z <= 0, dense
        around each pose's sensor depth ``z_ref`` (n,) on the scale ``rho0`` (n, Kc): the
        nearest sensor's horizontal distance from each column's axis."""
        d = self.depth_m
        zr = z_ref[:, None, None]
        r0 = rho0[..., None]
        out_z, out_w = [], []
        for lo, hi in ((np.arctan((-d - zr) / r0), np.zeros_like(r0)), (np.zeros_like(r0), np.arctan(-zr / r0))):
            half = (hi - lo) / 2
            th = half * _GL_X + (hi + lo) / 2
            out_z.append(zr + r0 * np.tan(th))
            out_w.append(_GL_W * half * r0 / np.cos(th) ** 2)
        return np.concatenate(out_z, axis=-1), np.concatenate(out_w, axis=-1)

    def _columns(self, points, ep, en, c, *, block: int = 2_000_000) -> np.ndarray:
        """(N, P) perturbation of the vertical columns at ``c`` (N, Kc, 3) (module docstring)."""
        n_pose, n_pts = points.shape[:2]
        st = 0.5 * self.strength[self.is_cylinder]                      # q = chi2 a^2 E_h / 2
        kc = len(st)
        out = np.zeros((n_pose, n_pts))
        step = max(1, block // (kc * 2 * COLUMN_NODES * n_pts))
        for s in range(0, n_pose, step):
            pts, cc = points[s:s + step], c[s:s + step]
            rho = np.hypot(pts[:, :, None, 0] - cc[:, None, :, 0], pts[:, :, None, 1] - cc[:, None, :, 1])
            rho0 = np.maximum(rho.min(axis=1), self.radius_m[self.is_cylinder][None, :])   # (n, Kc)
            z, w = self._column_nodes(pts[..., 2].mean(axis=1), rho0)           # (n, Kc, Q2)
            # the emitters' horizontal field on each column's axis, at the nodes: (n, Kc, Q2)
            ex = ey = 0.0
            for src, sign in ((ep[s:s + step, 0], 1.0), (en[s:s + step, 0], -1.0)):    # (n, 3) tips
                for img in self._source_images(src):
                    hx = cc[:, :, None, 0] - img[:, None, None, 0]                 # (n, Kc, 1)
                    hy = cc[:, :, None, 1] - img[:, None, None, 1]
                    hz = z - img[:, None, None, 2]                                 # (n, Kc, Q2)
                    r2 = hx * hx + hy * hy + hz * hz
                    g = sign / (r2 * np.sqrt(r2))
                    ex = ex + hx * g
                    ey = ey + hy * g
            scale = self.k * st[None, :, None] * w
            qx, qy = scale * ex, scale * ey                                         # (n, Kc, Q2)
            dx = (pts[:, :, None, 0] - cc[:, None, :, 0])[..., None]            # (n, P, Kc, 1)
            dy = (pts[:, :, None, 1] - cc[:, None, :, 1])[..., None]
            rho2 = dx * dx + dy * dy
            heights = [z] if not self.images else [z, -z, -2.0 * self.depth_m - z]   # the column and its mirrors
            for zz in heights:
                dz = pts[:, :, None, None, 2] - zz[:, None, :, :]              # (n, P, Kc, Q2)
                r2 = rho2 + dz * dz
                out[s:s + step] += ((dx * qx[:, None] + dy * qy[:, None]) / (r2 * np.sqrt(r2))).sum(axis=(2, 3))
        return out

    def site_signal_v(self, emitter_pos, emitter_neg, sensor_a, sensor_b, centres_m=None):
        """Differential perturbation dphi(a) - dphi(b) [V] from electrode tip positions.

        All electrode arguments are (N, 3) (or (3,) for one pose). Returns (N,) or a float.
        """
        single = np.ndim(emitter_pos) == 1
        if single and np.ndim(sensor_a) == 1:
            return self.pose_signal_v(emitter_pos, emitter_neg, sensor_a, sensor_b, centres_m)
        ep, en, sa, sb = (np.atleast_2d(np.asarray(v, float)) for v in (emitter_pos, emitter_neg, sensor_a, sensor_b))
        pts = np.stack([sa, sb], axis=1)
        if centres_m is not None and np.ndim(centres_m) == 2 and single:
            centres_m = np.asarray(centres_m, float)
        dphi = self.perturbation_fast(pts, ep, en, centres_m, bem=False)
        sig = dphi[:, 0] - dphi[:, 1]
        if self.has_bem:
            sig = sig + self._bem_diff(pts, ep, en, centres_m)
        return float(sig[0]) if single else sig

    def pose_signal_v(self, emitter_pos, emitter_neg, sensor_a, sensor_b, centres_m=None) -> float:
        """:meth:`site_signal_v` for one pose (each tip (3,); ``centres_m`` (K, 3) or None): a twin's
        reading (:meth:`tips_signal_v`)."""
        tips = np.empty((4, 3))
        tips[0], tips[1], tips[2], tips[3] = emitter_pos, emitter_neg, sensor_a, sensor_b
        return self.tips_signal_v(tips, centres_m)

    def tips_signal_v(self, tips, centres_m=None) -> float:
        """:meth:`pose_signal_v` with the tips as one C-contiguous (4, 3) float array, rows emitter +,
        emitter -, sensor a, sensor b: the compiled loops called on views of it, without the batch's
        reshaping and thread hand-off. The same terms in the same order as
        :meth:`perturbation_fast` on one pose."""
        from electrolocation.twin import field_kernels
        pts, ep, en, out = tips[None, 2:4], tips[0:1], tips[1:2], np.zeros((1, 2))
        cs, cx, cc = self._prepared_centres(centres_m)
        if cs.shape[2]:
            field_kernels.solids(pts, ep, en, cs, self._solid_tensors, self.k, self.images, self.depth_m, out)
        if cx.shape[2]:
            self._spheres(pts, ep, en, cx, out)
        if cc.shape[1]:
            field_kernels.columns(pts, ep, en, cc, self._column_strength, self._column_radius, _GL_X, _GL_W, self.k,
                                  self.images, self.depth_m, out)
        if self.has_bem:
            table = self._bem_table
            if table is not None and (centres_m is None or self._bem_same_centres(centres_m)):
                o = self._tip_offsets
                x, y, z = tips[0, 0] - o[0, 0], tips[0, 1] - o[0, 1], tips[0, 2] - o[0, 2]
                if abs(z) < 1e-12 and all(abs(tips[r, 0] - o[r, 0] - x) < 1e-12 and abs(tips[r, 1] - o[r, 1] - y) < 1e-12
                                          and abs(tips[r, 2] - o[r, 2] - z) < 1e-12 for r in (1, 2, 3)):
                    v = table.signal_point(x, y)
                    if v == v:                                   # not NaN: on the table
                        return float(out[0, 0] - out[0, 1] + v)
            return float(out[0, 0] - out[0, 1] + self._bem_diff(pts, ep, en, centres_m)[0])
        return float(out[0, 0] - out[0, 1])

    def tips_potential_difference_v(self, tips) -> float:
        """:meth:`potential_difference_v` for the (4, 3) tips of :meth:`tips_signal_v`."""
        from electrolocation.twin import field_kernels
        return float(field_kernels.potential_difference(tips[2], tips[3], tips[0], tips[1], self.k, self.images,
                                                        self.depth_m))

    def potential_difference_v(self, sensor_a, sensor_b, emitter_pos, emitter_neg) -> float:
        """``potential(sensor_a) - potential(sensor_b)`` [V] for one pose (each (3,)), compiled."""
        from electrolocation.twin import field_kernels
        return float(field_kernels.potential_difference(
            np.asarray(sensor_a, float), np.asarray(sensor_b, float), np.asarray(emitter_pos, float),
            np.asarray(emitter_neg, float), self.k, self.images, self.depth_m))

    def _prepared_centres(self, centres_m):
        """(solid centres (1 or N, 3, Ks), column centres (1 or N, Kc, 3)) as the compiled loops take
        them, for centres (K, 3) or (N, K, 3) or None (the scene's). The last (K, 3) set is kept:
        a twin passes the same centres at every reading."""
        if centres_m is None:
            return self._solid_centres, self._sphere_centres, self._column_centres
        c = np.asarray(centres_m, float)
        last = self._last_centres
        # the same bytes are the same centres (a bit-level test: cheaper than np.array_equal's)
        if c.ndim == 2 and last is not None and last[0].shape == c.shape and last[0].tobytes() == c.tobytes():
            return last[1], last[2], last[3]
        c3 = c[None] if c.ndim == 2 else c              # (1 or N, K, 3)
        cs = np.ascontiguousarray(c3[:, self.is_dipole_solid].transpose(0, 2, 1))
        cx = np.ascontiguousarray(c3[:, self.is_exact_sphere].transpose(0, 2, 1))
        cc = np.ascontiguousarray(c3[:, self.is_cylinder])
        if c.ndim == 2:
            self._last_centres = (c.copy(), cs, cx, cc)
        return cs, cx, cc

    def _spheres(self, pts, ep, en, centres, out, slope=None) -> None:
        """Add the exact spheres' series (``field_kernels.spheres``) at ``centres`` (1 or n, 3, Ks)."""
        from electrolocation.twin import field_kernels
        field_kernels.spheres(pts, ep, en, centres, self._sphere_radius, self._sphere_coef, self._sphere_cstar,
                              self.k, self._group[0], self._group[1], self._g1, self._g2, sphere.REL_TOL,
                              self._abs_tol, out, slope, walls=self._walls, depth=self.depth_m)

    def carriage_signal_v(self, carriage_xy_m, centres_m=None, *, chunk: int = CHUNK_POSES):
        """Differential perturbation [V] with the carriage centre at (N, 2) positions."""
        return self._carriage_signal(np.zeros(2), 1.0, carriage_xy_m, centres_m, chunk)

    def sensor_frame_signal_v(self, rel_xy_m):
        """Signal [V] with the truth (target, or map origin) at (N, 2) sensor-frame offsets.

        ``rel_xy_m`` is the target position minus the carriage centre, the
        coordinates of the paper's electric image ave(x_s, y_s) (section III-B).
        """
        return self._carriage_signal(np.asarray(self.scene.truth_xy_m, float), -1.0, rel_xy_m, None, CHUNK_POSES)

    def sensor_frame_slope_v(self, rel_xy_m):
        """(signal [V] (N,), its slope d signal / d rel [V/m] (N, 2)) with the truth at (N, 2)
        sensor-frame offsets: :meth:`sensor_frame_signal_v` and its exact derivative, differentiated
        term by term in the compiled loop (``field_kernels.solids_slope``). None for a scene with
        columns (their depth nodes move with the sensors) or boundary-element objects (the caller takes
        central differences)."""
        from electrolocation.twin import field_kernels
        if self.is_cylinder.any() or self.is_bem.any():
            return None
        rel = np.atleast_2d(np.asarray(rel_xy_m, float))
        signal, slope = np.empty(len(rel)), np.empty((len(rel), 2))
        for s, pts, ep, en in self._pose_chunks(np.asarray(self.scene.truth_xy_m, float), -1.0, rel, CHUNK_POSES):
            out, d = np.zeros((len(pts), 2)), np.zeros((len(pts), 2, 2))
            if self._solid_centres.shape[2]:
                field_kernels.solids_slope(pts, ep, en, self._solid_centres, self._solid_tensors, self.k, self.images,
                                           self.depth_m, out, d)
            if self._sphere_centres.shape[2]:
                self._spheres(pts, ep, en, self._sphere_centres, out, d)
            signal[s:s + len(pts)] = out[:, 0] - out[:, 1]
            # the carriage is at truth - rel: d/d rel = -d/d carriage; one column at a time (numpy loops
            # over an (n, 2) difference of strided views two numbers at a time)
            for axis in (0, 1):
                np.subtract(d[:, 1, axis], d[:, 0, axis], out=slope[s:s + len(pts), axis])
        return signal, slope

    def sensor_frame_slope_point(self, x_m: float, y_m: float):
        """:meth:`sensor_frame_slope_v` at one sensor-frame point, in scalars: (signal [V], d signal /
        d x, d signal / d y [V/m]), the same compiled loops on one pose without the batch's chunking
        and reshaping (the Cramer-Rao bound at the truth, every step). None for a scene with columns or
        boundary-element objects."""
        from electrolocation.twin import field_kernels
        if self.is_cylinder.any() or self.is_bem.any():
            return None
        pts, ep, en = np.empty((1, 2, 3)), np.empty((1, 3)), np.empty((1, 3))
        field_kernels.carriage_poses(np.asarray(self.scene.truth_xy_m, float), -1.0, np.array([[x_m, y_m]], float),
                                     self._tip_offsets, pts, ep, en)
        out, d = np.zeros((1, 2)), np.zeros((1, 2, 2))
        if self._solid_centres.shape[2]:
            field_kernels.solids_slope(pts, ep, en, self._solid_centres, self._solid_tensors, self.k, self.images,
                                       self.depth_m, out, d)
        if self._sphere_centres.shape[2]:
            self._spheres(pts, ep, en, self._sphere_centres, out, d)
        o, g = out.tolist()[0], d.tolist()[0]
        return o[0] - o[1], g[1][0] - g[0][0], g[1][1] - g[0][1]

    def _carriage_signal(self, origin, sign, xy_m, centres_m, chunk: int) -> np.ndarray:
        """The differential perturbation [V] with the carriage at ``origin + sign * xy_m`` ((N, 2)),
        by :meth:`perturbation_fast` over :meth:`_pose_chunks` (per-pose centres (N, K, 3) chunked
        with their poses)."""
        xy = np.atleast_2d(np.asarray(xy_m, float))
        out = np.empty(len(xy))
        for s, pts, ep, en in self._pose_chunks(origin, sign, xy, chunk):
            n = len(pts)
            centres = centres_m[s:s + n] if centres_m is not None and np.ndim(centres_m) == 3 else centres_m
            dphi = self.perturbation_fast(pts, ep, en, centres, bem=False)
            np.subtract(dphi[:, 0], dphi[:, 1], out=out[s:s + n])
            if self.has_bem:
                out[s:s + n] += self._bem_diff(pts, ep, en, centres)
        return out

    def _pose_chunks(self, origin, sign: float, xy, chunk: int):
        """Yield (start, sensor tips (n, 2, 3), emitter + (n, 3), emitter - (n, 3)) for the carriages
        at ``origin + sign * xy`` ((N, 2)), ``chunk`` poses at a time, the tips built by a compiled
        loop (``field_kernels.carriage_poses``: numpy's ``(N, 3) + (3,)`` broadcast cost more than
        the field's sums)."""
        from electrolocation.twin import field_kernels
        xy = np.ascontiguousarray(xy, dtype=float)
        for s in range(0, len(xy), chunk):
            part = xy[s:s + chunk]
            n = len(part)
            pts, ep, en = np.empty((n, 2, 3)), np.empty((n, 3)), np.empty((n, 3))
            field_kernels.carriage_poses(origin, float(sign), part, self._tip_offsets, pts, ep, en)
            yield s, pts, ep, en

    def perturbation_fast(self, points, emitter_pos, emitter_neg, centres_m=None, *, bem: bool = True):
        """:meth:`perturbation`, summed by the compiled loops of :mod:`.field_kernels`: the same
        terms (tests/twin/test_field_kernels.py) in memory that does not grow with the objects, on up
        to FIELD_THREADS threads over blocks of poses. Arguments and result as there; ``bem=False``
        leaves out the boundary-element objects (the differential readings add them from their
        carriage table, :meth:`_bem_diff`)."""
        from electrolocation.twin import field_kernels  # numba (half a second), imported when first read
        points = np.ascontiguousarray(points, dtype=float)
        ep = np.ascontiguousarray(emitter_pos, dtype=float).reshape(-1, 3)
        en = np.ascontiguousarray(emitter_neg, dtype=float).reshape(-1, 3)
        cs, cx, cc = self._prepared_centres(centres_m)
        n = points.shape[0]
        parts = []
        if cs.shape[2]:
            parts.append((field_kernels.solids, cs, (self._solid_tensors,)))
        if cc.shape[1]:
            parts.append((field_kernels.columns, cc, (self._column_strength, self._column_radius, _GL_X, _GL_W)))
        out = np.zeros(points.shape[:2])

        def run(s, t):
            for kernel, centres, args in parts:
                kernel(points[s:t], ep[s:t], en[s:t], centres if len(centres) == 1 else centres[s:t], *args,
                       self.k, self.images, self.depth_m, out[s:t])
            if cx.shape[2]:
                self._spheres(points[s:t], ep[s:t], en[s:t], cx if len(cx) == 1 else cx[s:t], out[s:t])

        work = n * (cs.shape[2] + 2 * COLUMN_NODES * cc.shape[1] + SPHERE_WORK * cx.shape[2])
        threads = FIELD_THREADS if work >= THREAD_MIN_WORK and n > 1 else 1
        if threads == 1:
            run(0, n)
        else:
            edges = np.linspace(0, n, threads + 1).astype(int)
            list(_thread_pool(threads).map(run, edges[:-1], edges[1:]))
        if bem and self.has_bem:              # numba's own threads, after the others' sums
            self._bem_add(points, ep, en, centres_m, out)
        return out
