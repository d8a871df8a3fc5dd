"""The target's property layers: its model image at a grid of diameters for each material class
of a scene's ``[identify]`` table, for a belief that carries the target's properties
(:mod:`electrolocation.estimator.identity`; docs/estimator.md, "What is it"). The physics is the
scene's own field model (``[field] model = "exact"``: the sphere's full multipole series, whose
near field separates the size from the contrast; Eq. 1's point dipole reads chi a^3 alone)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from electrolocation.estimator.identity import PropertyLayers, layer_log_diameters
from electrolocation.estimator.image import ElectricImage, GainImages
from electrolocation.models.scene import MATERIALS_S_PER_M, Scene, SceneObject
from electrolocation.models.schema import IDENTIFY_CLASSES
from electrolocation.twin.electronics import Electronics
from electrolocation.twin.field import contrast_sphere
from electrolocation.twin.images import SceneModel, _image_field, scene_at_gain

__all__ = ["candidate_scene", "truth_properties", "with_property_layers"]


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


def with_property_layers(images, *, scene: Scene):
    """One image, or each image of a GainImages, with the target's property layers
    (:class:`~electrolocation.estimator.identity.PropertyLayers`) for ``scene``'s ``[identify]``:
    for each class and each diameter of
    :func:`~electrolocation.estimator.identity.layer_log_diameters` over its range, the model
    image (noise-free, the field model of the scene's model image, at the image's gain) of the
    candidate (:func:`candidate_scene`) on the image's own grid, reading the candidate's field
    model off the grid. The image itself is kept as it is (its target's image: the known-object
    bound ``crb_mm`` is taken on it); the filter predicts with the layers alone."""
    if scene.identify is None:
        raise ValueError(f"{scene.source}: property layers need an [identify] table")
    ident = scene.identify
    log_d = layer_log_diameters(*ident.diameter_range_m)
    chis = tuple(float(contrast_sphere(MATERIALS_S_PER_M[IDENTIFY_CLASSES[c]], scene.water_conductivity_s_per_m))
                 for c in ident.classes)

    def one(im: ElectricImage, gain: float | None) -> ElectricImage:
        sc = scene if gain is None else scene_at_gain(scene, gain)
        gx, gy = np.meshgrid(im.x_m, im.y_m, indexing="ij")
        rel = np.column_stack([gx.ravel(), gy.ravel()])
        elec = Electronics(sc.amplifier, sc.electrodes.drive_hz)
        rows = []
        for c in ident.classes:
            row = []
            for u in log_d:
                cand = candidate_scene(sc, float(np.exp(u)), c)
                ave = elec.output_v(_image_field(cand).sensor_frame_signal_v(rel)).reshape(im.ave_v.shape)
                row.append(ElectricImage(x_m=im.x_m, y_m=im.y_m, ave_v=np.asarray(ave, float),
                                         var_v=np.full(ave.shape, elec.noise_v ** 2), scene_text="",
                                         off_grid="model", rail_v=im.rail_v, off_grid_model=SceneModel(cand)))
            rows.append(tuple(row))
        return replace(im, property_layers=PropertyLayers(ident.classes, log_d, tuple(rows), chis))

    if isinstance(images, GainImages):
        return GainImages(images.gains, tuple(one(im, g) for g, im in zip(images.gains, images.images)))
    return one(images, None)
