"""The objects' field models: Eq. 1's contrasts, the ellipsoids' polarisation tensors, which model each
object of a scene is read with (the near/far rule) and what every run's metadata says of it.

Objects. A sphere of radius a and contrast chi = (sigma_t - sigma_w) /
(sigma_t + 2 sigma_w) in the local field E_f becomes a dipole (paper Eq. 1):

    dphi(r) = chi a^3 E_f . r / |r|^3,        r from the sphere centre.

An ellipsoid with semi-axes a_i polarises along each principal axis with
alpha_i = (a1 a2 a3 / 3) (sigma_t - sigma_w) / (sigma_w + L_i (sigma_t - sigma_w)),
L_i its depolarisation factors (a sphere: L = 1/3, which gives back Eq. 1);
a mesh target (STL, loaded with trimesh) is replaced by its inertia-equivalent
ellipsoid, exact for an ellipsoid and a fair first approximation for compact
convex shapes.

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
sum (tests/twin/test_side_walls.py). The MuJoCo plugin sums the same wall images (twin/plugin/field_sensor.c,
the ``walls`` attribute), held to the callback to 1e-12.
"""

from __future__ import annotations

import numpy as np

from electrolocation.models.scene import Scene
from electrolocation.twin import sphere
from electrolocation.twin.field_sources import _FOUR_PI, emitter_current_a

# The exact spheres' reflections in the mirrored tank (module docstring, "Boundaries"): Eq. 1's term
# over 128 reflections (257 images of each emitter and of each sensor; its tail falls like 1/R^2,
# 128 against 512: below 1e-6 of the image's peak) and the higher multipoles over 4 (9 and 9;
# against 8: below 4e-6 of the peak). docs/physics.md has the convergence table.
DIPOLE_REFLECTIONS = 128
MULTIPOLE_REFLECTIONS = 4
# [tank] side_walls: whole cells of the walls' image lattice on each side (twin.sphere.wall_group;
# docs/physics.md has the convergence)
WALL_CELLS = 4

OBJECT_MODELS = {
    "sphere-series": "the sphere's exact multipole series (twin.sphere), reflections to convergence",
    "sphere-far-dipole": "a far sphere under the exact model: Eq. 1, its higher multipoles below FAR_NOISE_FRACTION "
                         "of the input noise wherever the electrodes go; first-order mirrors",
    "dipole": "Eq. 1's point dipole, first-order mirrors",
    "ellipsoid-dipole": "the ellipsoid's polarisation tensor (a point dipole), first-order mirrors",
    "mesh-ellipsoid-dipole": "the inertia-equivalent ellipsoid's point dipole, first-order mirrors",
    "column-line-dipoles": "a depth-resolved line of 2-D dipoles, first-order mirrors",
    "column-series": "the exact series of a column spanning the slab (twin.column_series): the cosine series in "
                     "depth (the surface's and floor's images to convergence) and the modified-Bessel transmission "
                     "series at its surface, each column alone in the emitters' field",
    "bem": "a boundary-element solve of the object's own surface (twin.bem), jointly with the scene's other bem "
           "objects (they polarise each other), the surface and floor by the image series (bem.IMAGE_ORDER "
           "reflections); summed with the other objects' terms",
}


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
    never far (its orders' contrasts differ), nor one with a bulk capacitance (its contrast is complex)."""
    if obj.shape != "sphere" or scene.field_model != "exact" or obj.double_layer_f_per_m2 is not None \
            or obj.permittivity_f_per_m is not None:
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
    a vertical column with ``[field] columns = "bem"``."""
    if scene.field_model != "exact":
        return False
    if obj.shape == "sphere":
        return scene.field_spheres == "bem"
    if obj.shape == "cylinder":
        return getattr(scene, "field_columns", "dipole") == "bem"
    return obj.shape in ("ellipsoid", "mesh") and scene.field_shapes == "bem"


def object_models(scene: Scene) -> tuple[str, ...]:
    """The field model each object of ``scene`` is read with (keys of OBJECT_MODELS): under
    ``[field] model = "exact"`` a sphere takes its exact series (a far one Eq. 1, FAR_NOISE_FRACTION),
    or the boundary-element solve with ``[field] spheres = "bem"``; ellipsoids and meshes the
    boundary-element solve with ``[field] shapes = "bem"``, else their dipole model; columns their
    line dipoles, the boundary-element solve with ``[field] columns = "bem"`` (:func:`is_bem_object`), or
    their exact series with ``[field] columns = "series"`` (twin.column_series)."""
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
        elif o.shape == "cylinder" and scene.field_model == "exact" and \
                getattr(scene, "field_columns", "dipole") == "series":
            out.append("column-series")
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
    if scene.boundary_images and "column-series" in counts:
        refl += "; series columns: the surface and floor to convergence (the cosine series in depth)"
    if scene.boundary_images and "bem" in counts:
        from electrolocation.twin.bem import IMAGE_ORDER
        refl += f"; bem objects: the two-plane image series, {IMAGE_ORDER} reflections"
    if getattr(scene, "side_walls", False):
        refl += (f"; side walls {scene.tank_size_m[0] * 1e3:.0f} x {scene.tank_size_m[1] * 1e3:.0f} mm: the exact "
                 f"spheres' Eq. 1 term, {WALL_CELLS} image cells a side")
    out = {"model": scene.field_model, "image_model": scene.image_model, "objects": counts,
           "reflections": refl}
    if scene.amplifier.detector != "in-phase":        # said only when not the rig's (the records before it)
        out["detector"] = scene.amplifier.detector
    if scene.field_model == "exact":
        out["shapes"], out["spheres"] = scene.field_shapes, scene.field_spheres
        if getattr(scene, "field_columns", "dipole") != "dipole":     # said only when on (the records before it)
            out["columns"] = scene.field_columns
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
