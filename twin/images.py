"""Electric images from the physics: the paper's section VII option of an image "derived from a
mathematical model" instead of recorded, and the field model behind the ``"model"`` off-grid
policy of :class:`electrolocation.estimator.image.ElectricImage`.

The estimator only ever sees an ``ElectricImage``; this module is where the field solver and
the electronics chain turn a scene into one. Each transform (:func:`model_image` with ``gains``,
:func:`refined`, :func:`with_depth_layers`) takes one image or a
:class:`~electrolocation.estimator.image.GainImages` (one image per gain), and returns the same
kind. An image made here stores its scene's ``to_toml()``, which names the gain it was made at.

scipy's interpolation is imported where it is used (a lazy load, as the field's numba kernels).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from electrolocation.estimator.clutter import ClutterModel
from electrolocation.estimator.depth import DepthLayers, layer_offsets_m
from electrolocation.estimator.image import ElectricImage, GainImages
from electrolocation.estimator.mapping import Atoms
from electrolocation.estimator.particles import RAIL_TOL_V
from electrolocation.models.scene import ImageGrid, Scene, SceneObject, parse_scene, series_min_gap_m
from electrolocation.twin.electronics import Electronics
from electrolocation.twin.field import FieldModel, contrast_sphere, field_metadata
from electrolocation.twin.realism import placed

__all__ = ["SceneModel", "model_image", "load_image", "refined", "with_depth_layers", "scene_at_gain",
           "height_range_m", "MIN_IMAGE_STEP_M", "image_step_problem", "refine_problem",
           "target_alone", "ClutterBackground", "clutter_setup",
           "MAP_REFERENCE_DIAMETER_M", "MAP_REFERENCE_SIGMA_S_PER_M", "map_atoms",
           # aliases of the above, kept for their callers: each transform takes one image or a GainImages
           "refined_all", "with_depth_layers_all", "model_gain_images"]


def _image_field(scene: Scene) -> FieldModel:
    """The field model of the estimator's model images of ``scene``: its ``[field] image_model``
    (Scene.for_model_image), which may differ from the twin's ``model``: an exact twin imaged with
    Eq. 1 is the model mismatch a real rig imposes on the paper's estimator."""
    return FieldModel(scene.for_model_image())


def _model_image_meta(scene: Scene) -> str:
    """The JSON a model image carries (ElectricImage.meta_json): the field it was computed with."""
    return json.dumps({"made_by": "field model", "field": {**field_metadata(scene.for_model_image()),
                                                           "twin_model": scene.field_model}})


class SceneModel:
    """The noise-free reading and the amplifier's noise variance of a scene, at sensor-frame
    points: the ``off_grid_model`` of a model image. A callable object (not a closure) so that
    an image carrying it can be pickled to a worker process."""

    def __init__(self, scene: Scene, linear: bool = False):
        self.scene = scene
        self.linear = bool(linear)          # gain only, no rails (a known-clutter target image)
        self._field = _image_field(scene)
        self._electronics = Electronics(scene.amplifier, scene.electrodes.drive_hz)

    def __call__(self, rel_xy_m) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) sensor-frame points [m] -> ave (N,) [V], var (N,) [V^2]."""
        return self._ave_var(self._field.sensor_frame_signal_v(np.atleast_2d(np.asarray(rel_xy_m, float))))

    def _ave_var(self, signal) -> tuple[np.ndarray, np.ndarray]:
        """(ave, var) for signals [V]: the output (the gain times the signal for a linear model, else
        the electronics' clipped output) and the amplifier's noise variance."""
        ave = signal * self.scene.amplifier.gain if self.linear else self._electronics.output_v(signal)
        ave = np.asarray(ave, float)
        return ave, np.full(ave.shape, self._electronics.noise_v ** 2)

    def value_and_slope(self, rel_xy_m):
        """(ave (N,) [V], var (N,) [V^2], d ave / d rel (N, 2) [V/m]) at (N, 2) sensor-frame points:
        :meth:`__call__` and the exact slope of ave (the gain times the signal's slope, 0 where the
        output is at a rail). None for a scene with columns (``FieldModel.sensor_frame_slope_v``)."""
        got = self._field.sensor_frame_slope_v(rel_xy_m)
        if got is None:
            return None
        signal, slope = got
        ave, var = self._ave_var(signal)
        gain = self.scene.amplifier.gain
        d = slope * gain
        if not self.linear:
            flat = ~(np.abs(gain * signal) < self._electronics.amp.rail_v)       # flat at the rails
            d[flat, 0] = 0.0
            d[flat, 1] = 0.0
        return ave, var, d

    def value_and_slope_point(self, x_m: float, y_m: float):
        """:meth:`value_and_slope` at one sensor-frame point, in scalars: (ave [V], var [V^2],
        d ave / dx, d ave / dy [V/m]), the same numbers (``FieldModel.sensor_frame_slope_point``,
        ``Electronics.output_scalar_v``). None for a scene with columns."""
        got = self._field.sensor_frame_slope_point(x_m, y_m)
        if got is None:
            return None
        signal, sx, sy = got
        gain = self.scene.amplifier.gain
        ave = signal * gain if self.linear else self._electronics.output_scalar_v(signal)
        dx, dy = sx * gain, sy * gain
        if not self.linear and not abs(gain * signal) < self._electronics.amp.rail_v:
            dx = dy = 0.0                                                       # flat at the rails
        return ave, self._electronics.noise_v ** 2, dx, dy

    def __reduce__(self):
        return SceneModel, (self.scene, self.linear)


def model_image(scene: Scene, *, gains=None, step_m: float | None = None, half_width_m: float | None = None,
                n_readings: int = 0, rng: np.random.Generator | None = None,
                off_grid: str = "model", linear: bool = False) -> ElectricImage | GainImages:
    """An image computed from the field solver instead of recorded; with ``gains`` (total gains),
    a GainImages of one such image at each (``scene_at_gain``).

    Noise-free by default: ave is the settled electronics output (clipped at the rails) and
    var the amplifier's noise variance. With ``n_readings`` and ``rng`` each cell instead holds
    the mean and sample variance of that many simulated readings, like a recorded image
    without the robot. Off the grid it uses the model too, unless told otherwise. ``linear``:
    ave is the gain times the signal, without the rails (for known clutter, whose reading is
    added before the rails clip the sum: electrolocation.estimator.clutter).
    """
    if gains is not None:
        gains = tuple(float(g) for g in gains)
        return GainImages(gains, tuple(model_image(scene_at_gain(scene, g), step_m=step_m, half_width_m=half_width_m,
                                                   n_readings=n_readings, rng=rng, off_grid=off_grid, linear=linear)
                                       for g in gains))
    step = scene.image_grid.step_m if step_m is None else float(step_m)
    half = scene.image_grid.half_width_m if half_width_m is None else float(half_width_m)
    n = int(round(2 * half / step)) + 1
    axis = np.linspace(-half, half, n)
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    rel = np.column_stack([gx.ravel(), gy.ravel()])
    elec = Electronics(scene.amplifier, scene.electrodes.drive_hz)
    signal = _image_field(scene).sensor_frame_signal_v(rel)
    if n_readings:
        if rng is None:
            raise ValueError("model_image: n_readings needs an rng")
        if n_readings < 2:
            raise ValueError(f"model_image: n_readings must be >= 2 for a variance, got {n_readings}")
        r = elec.readings(signal, int(n_readings), rng)
        ave, var = r.mean(axis=-1), r.var(axis=-1, ddof=1)
    elif linear:
        ave = signal * scene.amplifier.gain
        var = np.full(ave.shape, elec.noise_v ** 2)
    else:
        ave = elec.output_v(signal)
        var = np.full(ave.shape, elec.noise_v ** 2)
    return ElectricImage(x_m=axis, y_m=axis.copy(), ave_v=ave.reshape(n, n), var_v=var.reshape(n, n),
                         scene_text=scene.to_toml(), n_readings=int(n_readings), off_grid=off_grid,
                         rail_v=scene.amplifier.rail_v, meta_json=_model_image_meta(scene),
                         off_grid_model=SceneModel(scene, linear) if off_grid == "model" else None)


def load_image(path: str | Path, *, off_grid: str | None = None,
               var_floor_frac: float | None = None) -> ElectricImage:
    """:meth:`ElectricImage.load`, with the field model of the image's own scene attached when
    its off-grid policy is ``"model"``."""
    return ElectricImage.load(path, off_grid=off_grid, var_floor_frac=var_floor_frac,
                              model_for=lambda text: SceneModel(parse_scene(text, source=f"{path} (its scene)")))


def with_depth_layers(images, depth_sd_m: float, *, scene: Scene | None = None):
    """One image, or each image of a GainImages, with the target's height layers
    (:func:`_with_depth_layers_one`). ``scene``: for an image that names no scene of its own (an
    image made or recorded here names its own), the run's scene, at each image's gain."""
    return _per_image(images, scene, lambda im, sc: _with_depth_layers_one(im, depth_sd_m, sc))


def _with_depth_layers_one(image: ElectricImage, depth_sd_m: float, scene: Scene | None) -> ElectricImage:
    """``image`` with :class:`~electrolocation.estimator.depth.DepthLayers` attached: itself at
    the recorded height and, at each other offset ``dz`` of
    :func:`~electrolocation.estimator.depth.layer_offsets_m` (+/- 3 ``depth_sd_m``), the image
    plus the field model's change of the reading when the target (the scene's first object) is
    ``dz`` higher: ``clip(ave + gain (s_dz - s_0), rails)``, with ``s`` the noise-free signal on
    the image's grid; a cell at a rail (in the image or the model) starts from the model's
    unclipped ``gain s_0`` instead, so a model image's layers are the moved scene's model image.
    The recording's own features (the rig's offsets, its noise) are kept; the variance is the
    image's. The heights stop where the target would touch the electrodes or the floor. Off the grid a layer's model is the moved scene's, where the image's
    policy is ``"model"``. ``scene``: the image's scene (default: parsed from its text, which
    names the gain it was taken at)."""
    if scene is None:
        if not image.scene_text:
            raise ValueError("with_depth_layers: the image names no scene; pass scene=")
        scene = parse_scene(image.scene_text, source="the image's scene")
    if not scene.objects:
        raise ValueError(f"{scene.source}: the target's height needs a target (the scene has no objects)")
    if scene.objects[0].shape == "cylinder":
        raise ValueError(f"{scene.source}: the target's height needs a target of finite height "
                         f"(its first object is a vertical cylinder, which spans the water)")
    dz = layer_offsets_m(depth_sd_m, *height_range_m(scene))
    gx, gy = np.meshgrid(image.x_m, image.y_m, indexing="ij")
    rel = np.column_stack([gx.ravel(), gy.ravel()])
    gain, rail = scene.amplifier.gain, float(image.rail_v)
    s0 = _image_field(scene).sensor_frame_signal_v(rel).reshape(image.ave_v.shape)
    # a saturated cell (at a rail in the image, or in the model) says only that the reading is beyond
    # the rail: it starts from the model's unclipped reading, so a lower target can leave the rail
    sat = (np.abs(image.ave_v) >= rail - RAIL_TOL_V) | ~(np.abs(gain * s0) < rail)
    start = np.where(sat, gain * s0, image.ave_v)
    base = replace(image, depth_layers=None)
    layers = []
    for d in dz:
        if d == 0.0:
            layers.append(base)
            continue
        moved = placed(scene, (0.0, 0.0, float(d)))
        change = gain * (_image_field(moved).sensor_frame_signal_v(rel).reshape(image.ave_v.shape) - s0)
        ave = np.clip(start + change, -rail, rail)
        model = SceneModel(moved) if image.off_grid == "model" else None
        layers.append(replace(base, ave_v=ave, off_grid_model=model))
    return replace(image, depth_layers=DepthLayers(dz, tuple(layers)))


MIN_IMAGE_STEP_M = 0.25e-3      # the finest refinement: 481 x 481 cells over a +/-60 mm image


def image_step_problem(image_step_m: float, grid_step_m: float, *, source: str = "the image") -> str | None:
    """Why ``image_step_m`` cannot refine an image whose cells are ``grid_step_m`` apart, or None."""
    if not (np.isfinite(image_step_m) and image_step_m >= MIN_IMAGE_STEP_M):
        return f"the refined image's step must be >= {MIN_IMAGE_STEP_M * 1e3:g} mm, got {image_step_m * 1e3:g} mm"
    if image_step_m > grid_step_m * (1 + 1e-9):
        return (f"the refined image's step ({image_step_m * 1e3:g} mm) is coarser than the grid of {source} "
                f"({grid_step_m * 1e3:g} mm)")
    return None


def refine_problem(image: ElectricImage, step_m: float, *, source: str = "the image") -> str | None:
    """Why :func:`refined` cannot refine ``image`` to ``step_m``, or None: each axis evenly spaced,
    the step no coarser than either axis's, and >= 0.25 mm."""
    steps = []
    for name, axis in (("x", image.x_m), ("y", image.y_m)):
        d = np.diff(axis)
        if not np.allclose(d, d[0], rtol=1e-6, atol=0):
            return f"the cells of {source} are not evenly spaced along {name}, which a refinement needs"
        steps.append(float(d.mean()))
    return image_step_problem(float(step_m), min(steps), source=source)


def refined(images, step_m: float, *, scene: Scene | None = None):
    """One image, or each image of a GainImages, on a finer grid (:func:`_refined_one`). ``scene``:
    for an image that names no scene of its own (an image made or recorded here names its own), the
    run's scene, at each image's gain."""
    return _per_image(images, scene, lambda im, sc: _refined_one(im, step_m, sc))


def _refined_one(image: ElectricImage, step_m: float, scene: Scene | None) -> ElectricImage:
    """``image`` on a finer grid, interpolated with the field model's shape. The image's difference
    from the model's unclipped reading ``gain s`` on its own cells is interpolated bilinearly, and
    the model's reading on the fine cells is added back:
    ``clip(gain s_fine + bilinear(ave - gain s), rails)``. Each axis's cells are split evenly into
    steps of at most ``step_m``, so the image's own cells stay on the grid, and on them the recording keeps its own readings. A cell at
    a rail says only that the reading is beyond it: its difference is the nearest in-range cell's,
    but no less than what keeps the cell at its rail.

    A steep image on the paper's 4 mm grid (a small steel sphere's lobes are a few mm wide) is
    otherwise interpolated with straight lines between cells, which cuts its peaks and shifts its
    slopes; the difference from the model (the rig's offsets, a target a little off where the model
    has it, the model's own errors) is most often smoother than the image, though not always:
    ``bench/image_refine_check.py`` measures both against the field between cells. A cell just
    inside a rail in a noisy recording (a mean of readings some of which were clipped) carries the
    clipping's bias into its difference. A model image refines to the model image at the fine step.
    The variance is interpolated bilinearly. Off the grid the refined image reads the field model
    (``off_grid="model"``): a recording's edge is not where the field ends (a small steel sphere in
    salt water at its high gain reads 0.7 V at (30, 42) mm, past its grid's 40 mm edge), and a
    filter that takes the likelihood at its word is misled by the recording's 0 V out there.
    ``scene``: the image's scene (default: parsed from its text, which names the gain it was taken
    at). The image's depth layers, if any, are dropped: attach them to the refined image
    (:func:`with_depth_layers`)."""
    from scipy.interpolate import RegularGridInterpolator      # scipy: a lazy load (module docstring)
    from scipy.ndimage import distance_transform_edt
    if scene is None:
        if not image.scene_text:
            raise ValueError("refined: the image names no scene; pass scene=")
        scene = parse_scene(image.scene_text, source="the image's scene")
    problem = refine_problem(image, step_m)
    if problem:
        raise ValueError(f"refined: {problem}")

    def axis(a):                     # each cell split into k equal steps of at most step_m
        k = int(np.ceil((a[1] - a[0]) / step_m - 1e-9))
        return np.linspace(a[0], a[-1], (len(a) - 1) * k + 1)

    fx, fy = axis(image.x_m), axis(image.y_m)
    gain, rail = scene.amplifier.gain, float(image.rail_v)
    field = _image_field(scene)

    def model_on(ax, ay):            # the unclipped reading gain * s on a grid
        gx, gy = np.meshgrid(ax, ay, indexing="ij")
        s = field.sensor_frame_signal_v(np.column_stack([gx.ravel(), gy.ravel()]))
        return gain * s.reshape(len(ax), len(ay))

    model = model_on(image.x_m, image.y_m)
    diff = image.ave_v - model
    high, low = image.ave_v >= rail - RAIL_TOL_V, image.ave_v <= -rail + RAIL_TOL_V
    at_rail = high | low
    if at_rail.all():
        diff = np.zeros_like(diff)
    elif at_rail.any():              # each rail cell takes its nearest in-range cell's difference
        nearest = distance_transform_edt(at_rail, return_distances=False, return_indices=True)
        diff = diff[tuple(nearest)]
    # and stays beyond its rail: the reading there is at least the rail
    diff = np.where(high, np.maximum(diff, rail - model), np.where(low, np.minimum(diff, -rail - model), diff))
    gx, gy = np.meshgrid(fx, fy, indexing="ij")
    fine = np.column_stack([gx.ravel(), gy.ravel()])
    both = RegularGridInterpolator((image.x_m, image.y_m), np.stack([diff, image.var_v], axis=-1),
                                   method="linear")(fine).reshape(len(fx), len(fy), 2)
    ave = np.clip(model_on(fx, fy) + both[..., 0], -rail, rail)
    var = np.maximum(both[..., 1], 0.0)
    # off the grid, the model too: a recording says nothing there (its "baseline" policy reads 0 V,
    # where a strong target at a high gain still reads most of a volt past the grid's edge)
    return replace(image, x_m=fx, y_m=fy, ave_v=ave, var_v=var, depth_layers=None, property_layers=None, off_grid="model",
                   off_grid_model=SceneModel(scene))


def _per_image(images, scene: Scene | None, fn):
    """``fn(image, scene)`` of one image, or of every image of a GainImages (a GainImages back). The
    scene passed is None for an image that names its own (its text names the gain it was taken at),
    else ``scene`` (the run's) at the image's gain."""
    def one(im, gain=None):
        sc = None if im.scene_text or scene is None else (scene if gain is None else scene_at_gain(scene, gain))
        return fn(im, sc)
    if isinstance(images, GainImages):
        return GainImages(images.gains, tuple(one(im, g) for g, im in zip(images.gains, images.images)))
    return one(images)


refined_all = refined                      # the names of the GainImages forms, kept for their callers
with_depth_layers_all = with_depth_layers


def height_range_m(scene: Scene) -> tuple[float, float]:
    """How far [m] the target (the scene's first object) can go down and up from where it is: to
    the floor, and to the electrode tips (a target above them would hit the carriage)."""
    t = scene.objects[0]
    if t.semi_axes_m is None:
        half_z = t.radius_m
    else:                                   # the vertical half-extent of the rotated ellipsoid
        half_z = float(np.sqrt(np.sum((t.rotation_matrix[2] * np.asarray(t.semi_axes_m)) ** 2)))
    z = t.position_m[2]
    # an exact sphere stops where its series would fall short of its tolerance (1 % of its radius)
    gap = series_min_gap_m(t.radius_m) if t.shape == "sphere" and "exact" in (scene.field_model, scene.image_model) else 0.0
    return (-scene.water_depth_m - (z - half_z)), max(-scene.electrodes.depth_m - (z + half_z) - gap, 0.0)


def scene_at_gain(scene: Scene, gain: float) -> Scene:
    """The scene with its amplifier at another total ``gain`` (``scene.replace("amplifier.gain", gain)``);
    every other field is the scene's own, and an image made for it names that gain (its ``to_toml()``)."""
    g = float(gain)
    if not (np.isfinite(g) and g > 0):
        raise ValueError(f"scene_at_gain: gain must be > 0, got {gain!r}")
    if g == scene.amplifier.gain:
        return scene
    return scene.replace("amplifier.gain", g)


def model_gain_images(scene: Scene, gains, **kw) -> GainImages:
    """``model_image(scene, gains=gains, **kw)``, the name kept for its callers."""
    return model_image(scene, gains=gains, **kw)


# ------------------------------------------------------------------------------ a target among clutter

def target_alone(scene: Scene) -> Scene:
    """The scene with its target only (the first object): what a target's image is made of
    when the other objects are clutter (the paper records each target's image alone, V-C)."""
    return replace(scene, objects=scene.objects[:1], clutter=(), name=f"{scene.name} (target alone)")


class ClutterBackground:
    """The known clutter's reading: carriage positions (n, 2) [m] -> (n,) output [V] of every
    object but the target, gain applied, rails not (they clip the sum with the target's part).

    Positions seen before are not computed again (the path revisits its places: the "stay" option,
    each step's candidates around the carriage).
    """

    def __init__(self, scene: Scene):
        self.scene = scene
        self._field = _image_field(replace(scene, objects=scene.objects[1:])) if len(scene.objects) > 1 else None
        self._gain = scene.amplifier.gain
        self._cache: dict[tuple[float, float], float] = {}

    def __call__(self, carriage_xy_m) -> np.ndarray:
        xy = np.atleast_2d(np.asarray(carriage_xy_m, float))
        if self._field is None:
            return np.zeros(len(xy))
        keys = [(round(float(x), 9), round(float(y), 9)) for x, y in xy]
        todo = [i for i, k in enumerate(keys) if k not in self._cache]
        if todo:
            values = self._field.carriage_signal_v(xy[todo]) * self._gain
            for i, v in zip(todo, values):
                self._cache[keys[i]] = float(v)
        return np.array([self._cache[k] for k in keys])

    def __reduce__(self):
        return ClutterBackground, (self.scene,)


def clutter_setup(scene: Scene, mode: str, *, image=None):
    """(image, ClutterModel) for localising ``scene``'s target among its other objects.

    ``image``: an image of the target alone to use (ignore/unknown); default the model's. Known
    clutter needs the model's image without rails, so it always makes its own.
    """
    alone = target_alone(scene)
    if mode == "known":
        return model_image(alone, linear=True), ClutterModel("known", background=ClutterBackground(scene))
    return (image if image is not None else model_image(alone)), ClutterModel(mode)


# ------------------------------------------------------------------------------ mapping

MAP_REFERENCE_DIAMETER_M = 0.0127     # amplitude 1 = the paper's small sphere (12.7 mm) ...
MAP_REFERENCE_SIGMA_S_PER_M = 1e8     # ... as a perfect conductor (chi = 1)


def map_atoms(scene: Scene, *, depths_below_tips_m=(0.012, 0.022, 0.035, 0.055), half_width_m: float = 0.12,
              step_m: float = 0.002):
    """The mapping dictionary (electrolocation.estimator.mapping.Atoms) for ``scene``'s water and
    electrodes: the image, gain applied and no rails, of a 12.7 mm perfect conductor with its
    centre at each depth below the electrode tips (levels that fit the water), on a 2 mm grid of
    +/-120 mm (beyond it a reference sphere reads below a tenth of the noise at the default gain)."""
    a = MAP_REFERENCE_DIAMETER_M / 2
    depths, images = [], []
    for d in depths_below_tips_m:
        z = -(scene.electrodes.depth_m + d)
        if d < a or z - a < -scene.water_depth_m:
            continue
        ref = SceneObject(name="reference", shape="sphere", position_m=(0.0, 0.0, z), radius_m=a,
                          conductivity_s_per_m=MAP_REFERENCE_SIGMA_S_PER_M)
        s = replace(scene, objects=(ref,), task="target", clutter=(), name=f"{scene.name} (map reference)",
                    image_grid=ImageGrid(half_width_m, step_m))
        depths.append(-z)
        images.append(model_image(s, off_grid="baseline", linear=True))
    chi = float(contrast_sphere(MAP_REFERENCE_SIGMA_S_PER_M, scene.water_conductivity_s_per_m))
    return Atoms(tuple(depths), tuple(images), reference="12.7 mm perfect conductor", strength_m3=chi * a ** 3)
