"""The target's property layers: its model image at a grid of diameters for each material class
of a scene's ``[identify]`` table, for a belief that carries the target's properties
(:mod:`electrolocation.estimator.identity`; docs/estimator.md, "What is it"). The physics is the
scene's own field model (``[field] model = "exact"``: the sphere's full multipole series, whose
near field separates the size from the contrast; Eq. 1's point dipole reads chi a^3 alone)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from electrolocation.estimator.height import layer_offsets_m
from electrolocation.estimator.identity import PropertyLayers, layer_log_diameters
from electrolocation.estimator.image import ElectricImage, GainImages
from electrolocation.models.scene import MATERIALS_S_PER_M, Scene, SceneObject
from electrolocation.models.schema import IDENTIFY_CLASSES
from electrolocation.twin.electronics import Electronics
from electrolocation.twin.field import contrast_sphere
from electrolocation.twin.images import SceneModel, _image_field, height_range_m, scene_at_gain
from electrolocation.twin.realism import placed

__all__ = ["candidate_heights_m", "candidate_scene", "truth_properties", "with_property_layers"]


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
    an insulator below); None for a scene without ``[identify]``."""
    if scene.identify is None or not scene.objects:
        return None
    t = scene.objects[0]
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
