"""The target's property layers: its model image at a grid of diameters for each material class
of a scene's ``[identify]`` table, for a belief that carries the target's properties
(:mod:`electrolocation.estimator.identity`; docs/estimator.md, "What is it"). The physics is the
scene's own field model (``[field] model = "exact"``: the sphere's full multipole series, whose
near field separates the size from the contrast; Eq. 1's point dipole reads chi a^3 alone)."""

from __future__ import annotations

import hashlib
import os
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from electrolocation.estimator.height import layer_offsets_m
from electrolocation.estimator.identity import PropertyLayers, layer_log_diameters
from electrolocation.estimator.identity_yaw import YawLayers, yaw_coefficients
from electrolocation.estimator.image import ElectricImage, GainImages
from electrolocation.models.loader import target_yaw_rad
from electrolocation.models.scene import MATERIALS_S_PER_M, Scene, SceneObject
from electrolocation.models.schema import IDENTIFY_CLASSES
from electrolocation.twin.electronics import Electronics
from electrolocation.twin import field_bem_objects as fb
from electrolocation.twin.field import FieldModel, contrast_sphere
from electrolocation.twin.images import SceneModel, _image_field, height_range_m, scene_at_gain
from electrolocation.twin.realism import placed

__all__ = ["candidate_heights_m", "candidate_scene", "truth_properties", "with_property_layers", "with_yaw_layers",
           "yaw_reference", "yawed_signal_v"]

# [identify] yaw = true: the target's image at YAW_NODES yaws psi_k = k pi / N over its period (N odd: the
# trigonometric interpolant in 2 psi holds harmonics up to (N - 1) / 2 exactly,
# estimator.identity_yaw.yaw_coefficients). The 30 x 12 mm capsule 3 mm under the tips (boundary-element
# solve, 24 yaws): its readings' harmonics in 2 psi are 0.49, 0.22, 0.030, 0.0050, 7.6e-4, 1.1e-4,
# 1.6e-5 of the peak (h = 0..6), so 9 nodes (h <= 4) leave ~1.3e-4 of the 193 V unclipped peak where
# it is largest (0.025 V; a reading's noise is 0.4 V), and the dipole regime's tensor (h <= 1) alone
# would leave 3 % (docs/estimator.md, "The yaw of an elongated target").
YAW_NODES = 9
# ... on a grid of this step [m] over the image's own half-width, read bilinearly: on the ellipsoid's
# dipole (which the solve resembles in shape) 2 mm cells leave 1.4 % of the points more than one
# reading's noise sd off (at most 7 sd, where the output leaves the rails), 1.5 mm cells 0.9 % (at most
# 3.1 sd), 1 mm 0.2 % (at most 1.6 sd). 1.5 mm: 65 x 65 x 9 = 38,000 boundary-element readings (~3 ms
# each on the 2-core machine, and shared), which are cached (nested_yaw_layers)
YAW_LAYER_STEP_M = 0.0015


def candidate_scene(scene: Scene, diameter_m: float, cls: str) -> Scene:
    """``scene`` with its target (the first object) replaced by a sphere of ``diameter_m`` of class
    ``cls`` (its material, ``schema.IDENTIFY_CLASSES``), held as the scene's ``[identify] hold``
    says: its top where the target's top is (the stand's gap under the electrode tips), or its
    centre where the target's centre is."""
    ident = scene.identify
    if ident is None:
        raise ValueError(f"{scene.source}: candidate_scene needs an [identify] table")
    t = scene.objects[0]
    r = float(diameter_m) / 2
    x, y, z = t.position_m
    if ident.hold == "top":
        z = z + t.radius_m - r
    material = IDENTIFY_CLASSES[cls]
    obj = SceneObject(name=t.name, shape="sphere", position_m=(x, y, z), radius_m=r,
                      conductivity_s_per_m=MATERIALS_S_PER_M[material], material=material)
    return replace(scene, objects=(obj, *scene.objects[1:]), name=f"{scene.name} ({cls}, {diameter_m * 1e3:.3g} mm)")


def truth_properties(scene: Scene):
    """(diameter [m], class) of ``scene``'s target as ``[identify]`` names them: the class whose
    contrast has the sign of the target's (a conductor reads as one above the water's conductivity,
    an insulator below); with ``yaw = true`` (yaw [rad], class); None for a scene without
    ``[identify]``."""
    if scene.identify is None or not scene.objects:
        return None
    t = scene.objects[0]
    if scene.identify.yaw:
        return target_yaw_rad(t), _class_of(scene, t)
    chi = float(contrast_sphere(t.conductivity_s_per_m, scene.water_conductivity_s_per_m))
    return 2.0 * t.radius_m, "conductor" if chi > 0 else "insulator"


def candidate_heights_m(scene: Scene, depth_sd_m: float, log_d: np.ndarray) -> np.ndarray:
    """The heights [m] of the property layers with the target's height in the belief: those of
    :func:`~electrolocation.estimator.height.layer_offsets_m` for the prior sd ``depth_sd_m``
    (-3 sd .. 3 sd in steps of min(sd, 1 mm)), cut where any candidate (every class at every
    diameter ``exp(log_d)``, held as ``[identify] hold`` says) would touch the floor or come
    closer to the electrode tips than its series allows
    (:func:`~electrolocation.twin.images.height_range_m`): one height axis for every candidate."""
    lo, hi = -np.inf, np.inf
    for c in scene.identify.classes:
        for u in log_d:
            a, b = height_range_m(candidate_scene(scene, float(np.exp(u)), c))
            lo, hi = max(lo, a), min(hi, b)
    return layer_offsets_m(depth_sd_m, lo, hi)


def with_property_layers(images, *, scene: Scene, depth_sd_m: float = 0.0):
    """One image, or each image of a GainImages, with the target's property layers
    (:class:`~electrolocation.estimator.identity.PropertyLayers`) for ``scene``'s ``[identify]``:
    for each class and each diameter of
    :func:`~electrolocation.estimator.identity.layer_log_diameters` over its range, the model
    image (noise-free, the field model of the scene's model image, at the image's gain) of the
    candidate (:func:`candidate_scene`) on the image's own grid, reading the candidate's field
    model off the grid. The image itself is kept as it is (its target's image: the known-object
    bound ``crb_mm`` is taken on it); the filter predicts with the layers alone.

    ``depth_sd_m > 0``: the target's height in the belief too, with that prior sd: each candidate
    also at the heights of :func:`candidate_heights_m`, moved up by each (the point the scene
    holds it by, its top or its centre, that much higher, as the twin's placement error moves the
    target: ``twin.realism``, ``placement_depth_sd``), a grid over (log diameter, height) per
    class. The layers share one variance array (the noise's, the same in every cell)."""
    if scene.identify is None:
        raise ValueError(f"{scene.source}: property layers need an [identify] table")
    sd = float(depth_sd_m)
    if not (np.isfinite(sd) and sd >= 0):
        raise ValueError(f"with_property_layers: depth_sd_m must be >= 0 (0: the height as held), got {depth_sd_m!r}")
    ident = scene.identify
    if ident.yaw:
        return with_yaw_layers(images, scene=scene)
    log_d = layer_log_diameters(*ident.diameter_range_m)
    dz = candidate_heights_m(scene, sd, log_d) if sd > 0 else None
    chis = tuple(float(contrast_sphere(MATERIALS_S_PER_M[IDENTIFY_CLASSES[c]], scene.water_conductivity_s_per_m))
                 for c in ident.classes)

    def one(im: ElectricImage, gain: float | None) -> ElectricImage:
        sc = scene if gain is None else scene_at_gain(scene, gain)
        gx, gy = np.meshgrid(im.x_m, im.y_m, indexing="ij")
        rel = np.column_stack([gx.ravel(), gy.ravel()])
        elec = Electronics(sc.amplifier, sc.electrodes.drive_hz)
        shared_var = np.full(im.ave_v.shape, elec.noise_v ** 2)

        def layer(cand: Scene, var) -> ElectricImage:
            ave = elec.output_v(_image_field(cand).sensor_frame_signal_v(rel)).reshape(im.ave_v.shape)
            return ElectricImage(x_m=im.x_m, y_m=im.y_m, ave_v=np.asarray(ave, float), var_v=var, scene_text="",
                                 off_grid="model", rail_v=im.rail_v, off_grid_model=SceneModel(cand))

        rows = []
        for c in ident.classes:
            row = []
            for u in log_d:
                cand = candidate_scene(sc, float(np.exp(u)), c)
                if dz is None:
                    row.append(layer(cand, np.full(im.ave_v.shape, elec.noise_v ** 2)))
                else:
                    row.append(tuple(layer(cand if d == 0.0 else placed(cand, (0.0, 0.0, float(d))), shared_var)
                                     for d in dz))
            rows.append(tuple(row))
        return replace(im, property_layers=PropertyLayers(ident.classes, log_d, tuple(rows), chis, dz_m=dz))

    if isinstance(images, GainImages):
        return GainImages(images.gains, tuple(one(im, g) for g, im in zip(images.gains, images.images)))
    return one(images, None)


def _class_of(scene: Scene, t) -> str:
    chi = float(contrast_sphere(t.conductivity_s_per_m, scene.water_conductivity_s_per_m))
    return "conductor" if chi > 0 else "insulator"


def _rz(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_reference(scene: Scene, *, shapes: str | None = None) -> Scene:
    """``scene``'s target alone, turned about the vertical through its centre to yaw 0 (its long
    axis along +x), the field model the model image's (``[field] image_model``), and with ``shapes``
    its ellipsoids' and meshes' model replaced ("dipole": the inertia-equivalent ellipsoid's
    polarisation tensor; "bem": the boundary-element solve of the mesh). What the estimator's yaw
    layers are computed from: not the target at its own (unknown) yaw."""
    t = scene.objects[0]
    rot = _rz(-target_yaw_rad(t)) @ np.asarray(t.rotation_matrix, float)
    ref = replace(t, rotation=tuple(float(v) for v in rot.ravel()), euler_deg=None)
    sc = replace(scene, objects=(ref,), clutter=(), name=f"{scene.name} (target at yaw 0)").for_model_image()
    return sc if shapes is None else replace(sc, field_shapes=shapes)


def yawed_signal_v(field: FieldModel, rel_xy_m, yaw_rad) -> np.ndarray:
    """The signal [V] of ``field``'s one object (at yaw 0, :func:`yaw_reference`) turned to yaws
    ``yaw_rad`` (N,) about the vertical through its centre, at (N, 2) sensor-frame points (target
    minus carriage centre): the object kept and the carriage's tips turned by -yaw about that axis
    instead. The tank's surface and floor are horizontal planes, unchanged by the turn, so the two
    readings are the same (the side walls are not: a scene with ``side_walls`` is refused)."""
    if field.scene.side_walls:
        raise ValueError("yawed_signal_v: the side walls are not symmetric under a turn about the target")
    rel = np.atleast_2d(np.asarray(rel_xy_m, float))
    yaw = np.broadcast_to(np.asarray(yaw_rad, float), (len(rel),))
    c = np.asarray(field.centres_m[0], float)
    cs, sn = np.cos(-yaw), np.sin(-yaw)
    tips = []
    for off in field._tip_offsets:             # emitter +, emitter -, sensor a, sensor b
        px, py = off[0] - rel[:, 0], off[1] - rel[:, 1]          # the tip from the target's centre, in x-y
        tips.append(np.column_stack([c[0] + cs * px - sn * py, c[1] + sn * px + cs * py,
                                     np.full(len(rel), off[2])]))
    return np.asarray(field.site_signal_v(*tips), float)


class YawDipoleModel:
    """The off-grid model of the yaw layers: the unclipped output [V] (gain times the signal) of the
    target's inertia-equivalent ellipsoid's dipole (:func:`yaw_reference` with shapes "dipole") at
    (N, 2) sensor-frame points and yaws (N,). Far from the grid (beyond the image's half-width) the
    dipole is within a few % of the boundary-element solve (docs/estimator.md, "Yaw"). A callable
    object, picklable to a worker process."""

    def __init__(self, scene: Scene, gain: float):
        self.scene, self.gain = scene, float(gain)
        self._field = FieldModel(yaw_reference(scene, shapes="dipole"))

    def __call__(self, rel_xy_m, yaw_rad) -> np.ndarray:
        return self.gain * yawed_signal_v(self._field, rel_xy_m, yaw_rad)

    def __reduce__(self):
        return YawDipoleModel, (self.scene, self.gain)


def yaw_layers(scene: Scene, *, gain: float | None = None, half_width_m: float | None = None,
               step_m: float = YAW_LAYER_STEP_M, nodes: int = YAW_NODES, field: FieldModel | None = None,
               off_grid_model=None) -> YawLayers:
    """The :class:`~electrolocation.estimator.identity_yaw.YawLayers` of ``scene``'s target (``[identify]
    yaw = true``): its unclipped output at ``nodes`` yaws on a grid of ``step_m`` over
    ``half_width_m`` (the image's), computed with the scene's own model of the target (the
    boundary-element solve where ``[field] shapes = "bem"``) on the target turned to yaw 0
    (:func:`yaw_reference`), the tips turned instead of the object (:func:`yawed_signal_v`);
    ``field`` that model, if built already. Off the grid ``off_grid_model`` (default: the
    inertia-equivalent ellipsoid's dipole, :class:`YawDipoleModel`)."""
    gain = scene.amplifier.gain if gain is None else float(gain)
    hw = scene.image_grid.half_width_m if half_width_m is None else float(half_width_m)
    n = int(round(2 * hw / step_m)) + 1
    ax = np.linspace(-hw, hw, n)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    rel = np.column_stack([gx.ravel(), gy.ravel()])
    field = FieldModel(yaw_reference(scene), bem_table=False) if field is None else field
    psi = np.arange(nodes) * np.pi / nodes
    vals = np.stack([gain * yawed_signal_v(field, rel, p).reshape(n, n) for p in psi])
    t = scene.objects[0]
    semi = np.sort(np.asarray(t.semi_axes_m, float))
    elec = Electronics(scene_at_gain(scene, gain).amplifier, scene.electrodes.drive_hz)
    return YawLayers(x_m=ax, y_m=ax, coef=yaw_coefficients(vals), noise_var=elec.noise_v ** 2,
                     rail_v=scene.amplifier.rail_v, cls=_class_of(scene, t),
                     contrast=float(contrast_sphere(t.conductivity_s_per_m, scene.water_conductivity_s_per_m)),
                     diameter_m=2.0 * float(semi[0]), aspect=float(semi[-1] / semi[0]),
                     off_grid_model=YawDipoleModel(scene, gain) if off_grid_model is None else off_grid_model)


# the yaw layers' outer grid: this many times the image's half-width at this step [m] (the particles'
# offsets from the carriage reach the workspace's half-width plus the prior box's, 90 mm), the dipole
# beyond it; the inertia-equivalent ellipsoid's dipole is up to 5 noise sd off the solve at 45 mm
# from the capsule (docs/estimator.md, "Yaw"). On the dipole, 6 mm cells there leave at most 0.67
# noise sd (4 mm: 0.32)
YAW_OUTER_FACTOR = 2.0
YAW_OUTER_STEP_M = 0.006


YAW_LAYERS_VERSION = 1                 # part of the cache key: bump when the layers' numbers change


def _yaw_cache_path(scene: Scene) -> Path:
    """Where :func:`nested_yaw_layers` keeps a scene's layers: a SHA-256 of everything they depend
    on (the target turned to yaw 0, its mesh file's bytes, the water, tank, electrodes, drive and
    gain, the field model, the grids, the solver's panel rule) in :func:`cache_dir`."""
    ref = yaw_reference(scene)
    t = ref.objects[0]
    digest = hashlib.sha256()
    mesh = b""
    if t.mesh_file:
        with open(t.mesh_file, "rb") as fh:
            mesh = fh.read()
    parts = (repr((t.shape, t.position_m, t.rotation, t.semi_axes_m, t.conductivity_s_per_m, t.mesh_scale)),
             repr((ref.water_conductivity_s_per_m, ref.water_depth_m, ref.boundary_images, ref.side_walls,
                   ref.field_model, ref.field_shapes, ref.electrodes, ref.amplifier.gain, ref.amplifier.rail_v,
                   ref.image_grid.half_width_m)),
             repr((YAW_NODES, YAW_LAYER_STEP_M, YAW_OUTER_FACTOR, YAW_OUTER_STEP_M, YAW_LAYERS_VERSION,
                   fb.BEM_PANELS, fb.BEM_MAX_PANELS, fb.BEM_TABLE_VERSION)))
    for p in parts:
        digest.update(p.encode())
    digest.update(mesh)
    return fb.cache_dir() / f"yaw-layers-{digest.hexdigest()[:32]}.npz"


def nested_yaw_layers(scene: Scene) -> YawLayers:
    """The yaw layers the filter reads, at the scene's gain: :func:`yaw_layers` on the image's
    half-width at YAW_LAYER_STEP_M, off that grid on YAW_OUTER_FACTOR times it at YAW_OUTER_STEP_M,
    off that the ellipsoid's dipole; one solver for both grids. Kept in :func:`cache_dir` (the
    boundary-element set-up and 48,000 readings take minutes on the 2-core machine) and loaded
    from there when every input is the same (:func:`_yaw_cache_path`)."""
    path = _yaw_cache_path(scene)
    hw = scene.image_grid.half_width_m
    try:
        with np.load(path) as z:
            outer = yaw_layers_from(scene, z["outer_x"], z["outer_coef"], YawDipoleModel(scene, scene.amplifier.gain))
            return yaw_layers_from(scene, z["inner_x"], z["inner_coef"], outer)
    except (OSError, ValueError, KeyError):
        pass
    field = FieldModel(yaw_reference(scene), bem_table=False)
    outer = yaw_layers(scene, half_width_m=YAW_OUTER_FACTOR * hw, step_m=YAW_OUTER_STEP_M, field=field)
    inner = yaw_layers(scene, half_width_m=hw, field=field, off_grid_model=outer)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
        np.savez(tmp, outer_x=outer.x_m, outer_coef=outer.coef, inner_x=inner.x_m, inner_coef=inner.coef)
        os.replace(tmp, path)
    except OSError as exc:
        warnings.warn(f"the yaw layers could not be cached in {path.parent}: {exc}")
    return inner


def yaw_layers_from(scene: Scene, ax, coef, off_grid_model) -> YawLayers:
    """:class:`YawLayers` of ``scene``'s target at its gain from a square grid's axis and coefficients."""
    t = scene.objects[0]
    semi = np.sort(np.asarray(t.semi_axes_m, float))
    elec = Electronics(scene.amplifier, scene.electrodes.drive_hz)
    return YawLayers(x_m=np.asarray(ax, float), y_m=np.asarray(ax, float).copy(), coef=np.asarray(coef, float),
                     noise_var=elec.noise_v ** 2, rail_v=scene.amplifier.rail_v, cls=_class_of(scene, t),
                     contrast=float(contrast_sphere(t.conductivity_s_per_m, scene.water_conductivity_s_per_m)),
                     diameter_m=2.0 * float(semi[0]), aspect=float(semi[-1] / semi[0]), off_grid_model=off_grid_model)


def with_yaw_layers(images, *, scene: Scene):
    """One image, or each image of a GainImages, with the target's yaw layers
    (:func:`nested_yaw_layers`, at the scene's gain; another gain's scaled, the unclipped output
    being linear in the gain, with that gain's noise) as its ``property_layers``. The image itself
    is kept (the known target's: ``crb_mm`` is taken on it)."""
    if scene.identify is None or not scene.identify.yaw:
        raise ValueError(f"{scene.source}: yaw layers need [identify] yaw = true")
    base = nested_yaw_layers(scene)
    g0 = scene.amplifier.gain

    def one(im: ElectricImage, gain: float | None) -> ElectricImage:
        if gain is None or gain == g0:
            return replace(im, property_layers=base)
        noise = Electronics(scene_at_gain(scene, gain).amplifier, scene.electrodes.drive_hz).noise_v
        return replace(im, property_layers=base.scaled(gain / g0, noise ** 2))

    if isinstance(images, GainImages):
        return GainImages(images.gains, tuple(one(im, g) for g, im in zip(images.gains, images.images)))
    return one(images, None)
