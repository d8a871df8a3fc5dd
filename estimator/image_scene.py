"""Whether an electric image can serve a scene: the setups compared (:func:`scene_mismatch`) and the
refusal a command gives before any work (:func:`check_image_for_scene`).

An image carries the scene it was recorded or made for (``ElectricImage.scene_text``,
:mod:`electrolocation.estimator.image`); a reading means the same only on the same objects,
electrodes, water, amplifier and boundary model.
"""

from __future__ import annotations

import numpy as np

from electrolocation.estimator.image import ElectricImage, ImageError
from electrolocation.models.scene import SceneError, parse_scene


def scene_mismatch(image: ElectricImage, scene) -> tuple[list[str], list[str]]:
    """How ``image`` (recorded, or made, for the scene in its ``scene_text``) differs from ``scene``.

    Returns (errors, warnings). Errors: differences that change what the readings mean, so the
    image cannot predict this scene's readings: the task (a map image for a target scene, or
    the reverse), the objects (number, shape, size, orientation, conductivity, position), the
    electrode geometry and drive, the water, the amplifier's gain and rails, the boundary
    model. Warnings: a different scene name, or noise settings (a different noise draw is
    what a recording is). An image without its scene text gives one warning.
    """
    if not image.scene_text:
        return [], ["the image does not say which scene it was recorded for (no 'scene' in the npz)"]
    try:
        theirs = parse_scene(image.scene_text, source="<the image's scene>")
    except SceneError as exc:
        return [], [f"the image's own scene could not be read ({exc})"]
    errors, warnings = [], []

    def differs(va, vb) -> bool:
        if isinstance(va, str) or va is None or vb is None:
            return va != vb
        va, vb = np.ravel(np.asarray(va, float)), np.ravel(np.asarray(vb, float))
        return va.shape != vb.shape or not np.allclose(va, vb, rtol=1e-9, atol=1e-12)

    if theirs.task != scene.task:
        errors.append(f"it is a {theirs.task} image ({theirs.name!r}), the scene is a {scene.task} scene")
    if len(theirs.objects) != len(scene.objects):
        errors.append(f"its scene has {len(theirs.objects)} object(s), this one {len(scene.objects)}")
    else:
        for a, b in zip(theirs.objects, scene.objects):
            diff = [k for k in ("shape", "radius_m", "semi_axes_m", "rotation", "conductivity_s_per_m",
                                "position_m") if differs(getattr(a, k), getattr(b, k))]
            if diff:
                errors.append(f"object {b.name!r} differs in {', '.join(diff)}")
    for what, va, vb in (("the electrode geometry or drive", theirs.electrodes, scene.electrodes),
                         ("the water conductivity", theirs.water_conductivity_s_per_m, scene.water_conductivity_s_per_m),
                         ("the water depth", theirs.water_depth_m, scene.water_depth_m),
                         ("the amplifier gain", theirs.amplifier.gain, scene.amplifier.gain),
                         ("the amplifier rails", theirs.amplifier.rail_v, scene.amplifier.rail_v),
                         ("the boundary model", theirs.boundary_images, scene.boundary_images)):
        if va != vb:
            errors.append(f"{what} differs")
    if (theirs.amplifier.input_noise_v, theirs.amplifier.output_noise_v) != \
            (scene.amplifier.input_noise_v, scene.amplifier.output_noise_v):
        warnings.append("its amplifier noise settings differ")
    if getattr(theirs, "field_model", "dipole") != getattr(scene, "field_model", "dipole"):
        warnings.append(f"it was made with the {theirs.field_model!r} field model, the scene says "
                        f"{scene.field_model!r} ([field] model)")
    if theirs.name != scene.name and not errors:
        warnings.append(f"it was recorded for scene {theirs.name!r}, not {scene.name!r} (the setups agree)")
    return errors, warnings


def check_image_for_scene(image: ElectricImage, scene, *, source: str = "the image") -> list[str]:
    """Raise ImageError if ``image`` cannot serve ``scene`` (:func:`scene_mismatch`); return the warnings."""
    errors, warnings = scene_mismatch(image, scene)
    if errors:
        raise ImageError(f"{source} was made for another setup than scene {scene.name!r}: {'; '.join(errors)}")
    return warnings
