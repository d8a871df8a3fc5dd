"""Electric images from the physics: the paper's section VII option of an image "derived from a
mathematical model" instead of recorded, and the field model behind the ``"model"`` off-grid
policy of :class:`electrolocation.estimator.image.ElectricImage`.

The estimator only ever sees an ``ElectricImage``; this module is where the field solver and
the electronics chain turn a scene into one.
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np

from electrolocation.estimator.image import ElectricImage, GainImages
from electrolocation.models.scene import Scene, parse_scene
from electrolocation.twin.electronics import Electronics
from electrolocation.twin.field import FieldModel


class SceneModel:
    """The noise-free reading and the amplifier's noise variance of a scene, at sensor-frame
    points: the ``off_grid_model`` of a model image. A callable object (not a closure) so that
    an image carrying it can be pickled to a worker process."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self._field = FieldModel(scene)
        self._electronics = Electronics(scene.amplifier, scene.electrodes.drive_hz)

    def __call__(self, rel_xy_m) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) sensor-frame points [m] -> ave (N,) [V], var (N,) [V^2]."""
        rel = np.atleast_2d(np.asarray(rel_xy_m, float))
        ave = np.asarray(self._electronics.output_v(self._field.sensor_frame_signal_v(rel)), float)
        return ave, np.full(ave.shape, self._electronics.noise_v ** 2)

    def __reduce__(self):
        return SceneModel, (self.scene,)


def model_image(scene: Scene, *, step_m: float | None = None, half_width_m: float | None = None,
                n_readings: int = 0, rng: np.random.Generator | None = None,
                off_grid: str = "model") -> ElectricImage:
    """An image computed from the field solver instead of recorded.

    Noise-free by default: ave is the settled electronics output (clipped at the rails) and
    var the amplifier's noise variance. With ``n_readings`` and ``rng`` each cell instead holds
    the mean and sample variance of that many simulated readings, like a recorded image
    without the robot. Off the grid it uses the model too, unless told otherwise.
    """
    step = scene.image_grid.step_m if step_m is None else float(step_m)
    half = scene.image_grid.half_width_m if half_width_m is None else float(half_width_m)
    n = int(round(2 * half / step)) + 1
    axis = np.linspace(-half, half, n)
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    rel = np.column_stack([gx.ravel(), gy.ravel()])
    elec = Electronics(scene.amplifier, scene.electrodes.drive_hz)
    signal = FieldModel(scene).sensor_frame_signal_v(rel)
    if n_readings:
        if rng is None:
            raise ValueError("model_image: n_readings needs an rng")
        if n_readings < 2:
            raise ValueError(f"model_image: n_readings must be >= 2 for a variance, got {n_readings}")
        r = elec.readings(signal, int(n_readings), rng)
        ave, var = r.mean(axis=-1), r.var(axis=-1, ddof=1)
    else:
        ave = elec.output_v(signal)
        var = np.full(ave.shape, elec.noise_v ** 2)
    return ElectricImage(x_m=axis, y_m=axis.copy(), ave_v=ave.reshape(n, n), var_v=var.reshape(n, n),
                         scene_text=scene.text, n_readings=int(n_readings), off_grid=off_grid,
                         rail_v=scene.amplifier.rail_v,
                         off_grid_model=SceneModel(scene) if off_grid == "model" else None)


def load_image(path: str | Path, *, off_grid: str | None = None,
               var_floor_frac: float | None = None) -> ElectricImage:
    """:meth:`ElectricImage.load`, with the field model of the image's own scene attached when
    its off-grid policy is ``"model"``."""
    return ElectricImage.load(path, off_grid=off_grid, var_floor_frac=var_floor_frac,
                              model_for=lambda text: SceneModel(parse_scene(text, source=f"{path} (its scene)")))


_TABLE = re.compile(r"^\s*\[\s*([A-Za-z0-9_.]+)\s*\]", re.M)
_GAIN_LINE = re.compile(r"^(\s*gain\s*=\s*)([^#\n]*?)(\s*(?:#.*)?)$", re.M)


def scene_at_gain(scene: Scene, gain: float) -> Scene:
    """The scene with its amplifier at another total ``gain``, its text rewritten to match (an
    image made for it names the gain it was made at, and an image's model is rebuilt from that
    text). Every other field is the scene's own (a scene changed in memory stays so); only the
    ``gain`` line of the text's ``[amplifier]`` table changes, checked by parsing it again."""
    g = float(gain)
    if not (np.isfinite(g) and g > 0):
        raise ValueError(f"scene_at_gain: gain must be > 0, got {gain!r}")
    if g == scene.amplifier.gain:
        return scene
    if not scene.text:
        return scene.with_amplifier(gain=g)
    text = scene.text
    heads = list(_TABLE.finditer(text))
    for i, h in enumerate(heads):
        if h.group(1) == "amplifier":
            end = heads[i + 1].start() if i + 1 < len(heads) else len(text)
            body = text[h.end():end]
            m = _GAIN_LINE.search(body)
            if m is None:
                break
            body = body[:m.start(2)] + repr(g) + body[m.end(2):]
            new_text = text[:h.end()] + body + text[end:]
            out = replace(scene.with_amplifier(gain=g), text=new_text)
            if parse_scene(new_text, source=scene.source).amplifier != out.amplifier:
                break
            return out
    raise ValueError(f"{scene.source}: could not set the amplifier gain in the scene's text (no single "
                     f"'gain = ...' line in its [amplifier] table)")


def model_gain_images(scene: Scene, gains, **kw) -> GainImages:
    """Model images (:func:`model_image`, keywords passed on) of ``scene`` at each total gain."""
    gains = tuple(float(g) for g in gains)
    return GainImages(gains, tuple(model_image(scene_at_gain(scene, g), **kw) for g in gains))
