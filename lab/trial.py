"""One trial, run one way: :func:`run_trial`, which ``locate``, the tables, the sweeps and (step by
step, through the same loop pieces) the Gymnasium environment share.

``run_trial(scene, image, config, start, seeds, backend)``: the image the readings are weighed
with is made from ``image`` by ``config`` (:func:`trial_image`: refined, with depth layers), the
streams come from ``seeds`` (:func:`electrolocation.lab.backends.streams`: image survey, backend
noise, estimator), the start is ``start`` or drawn from the estimator stream, and the loop is
:func:`electrolocation.estimator.loop.localise` with ``config``.

A table's or sweep's trial is a :class:`TrialSpec` (a picklable job: where, which start, which
seed, which config), run by :func:`run_spec` on any executor; its record is the result's JSON
plus the spec's fields.
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.controllers import make_controller
from electrolocation.estimator.image import GainImages, tabulate_off_grid
from electrolocation.estimator.loop import LocaliseAborted, TrialResult, localise
from electrolocation.lab.backends import build_backend, rig_draw, streams, truth_of
from electrolocation.lab.recording import RecordingError, RerunRecorder, open_recording
from electrolocation.lab.rerun_scene import default_blueprint
from electrolocation.models.scene import load_scene
from electrolocation.twin.identify_images import truth_properties, with_property_layers
from electrolocation.twin.images import load_image, refined_all, with_depth_layers_all


@dataclass(frozen=True)
class Trial:
    """What :func:`run_trial` returns: the result, where it started, the truth it is scored
    against, the backend's draw of the scene's imperfections, and the image it weighed with."""

    result: TrialResult
    start_m: np.ndarray
    truth_m: np.ndarray
    draw: dict | None
    image: object


def trial_image(scene, image, config: EstimatorConfig):
    """``image`` (an ElectricImage, or a GainImages at ``config.gain_factors``) refined to
    ``config.image_step_mm``, with depth layers for ``config.depth_sd_mm`` and its off-grid model
    tabulated at ``config.off_grid_table_mm``, where those are > 0, or, where the scene has an
    ``[identify]`` table, with the target's property layers instead of the depth layers (over the
    height too with ``config.depth_sd_mm > 0``)."""
    if config.image_step_mm > 0:               # before the layers, which are built on the refined grid
        image = refined_all(image, config.image_step_mm * 1e-3, scene=scene)
    if scene.identify is not None:
        # the target's properties in the belief: its images at other sizes and materials, and with
        # depth_sd_mm > 0 each at other heights too, the layers' own height axis (an image handed in
        # with its layers, a study's built once per scene, keeps them)
        image = tabulate_off_grid(image, scene.prior_box, scene.workspace, config.off_grid_table_mm * 1e-3)
        first = image.images[0] if isinstance(image, GainImages) else image
        if getattr(first, "property_layers", None) is None:
            image = with_property_layers(image, scene=scene, depth_sd_m=config.depth_sd_mm * 1e-3)
        return image
    if config.depth_sd_mm > 0:
        image = with_depth_layers_all(image, config.depth_sd_mm * 1e-3, scene=scene)
    # the off-grid model tabulated (opt-in, off_grid_table_mm; built once per process and image)
    image = tabulate_off_grid(image, scene.prior_box, scene.workspace, config.off_grid_table_mm * 1e-3)
    return image


def run_trial(scene, image, config: EstimatorConfig, start, seeds, backend: str, *, rig: str | None = None,
              clutter=None, recorder=None, keep_partial: bool = False) -> Trial:
    """One localisation of ``scene`` with ``config``.

    Args:
        image: the ElectricImage (or GainImages at ``config.gain_factors``) before ``config``'s
            refinement and layers (:func:`trial_image`).
        start: (2,) carriage start [m], or None: drawn from the estimator stream.
        seeds: an int (``--seed``) or a tuple of ints (SeedSequence entropy) for :func:`streams`.
        backend: a backend name (``electrolocation.lab.backends.BACKENDS``); ``rig`` its config for "rig".
        clutter: an ``electrolocation.estimator.clutter.ClutterModel`` (``config.clutter``'s), or None.
        recorder: where the run is recorded (the caller closes it).
        keep_partial: a backend failure mid-run returns the result up to there (``meta["aborted"]``)
            instead of raising LocaliseAborted.
    """
    _, backend_rng, rng = streams(seeds if isinstance(seeds, (int, np.integer)) else
                                  np.random.SeedSequence(list(seeds)))
    start = scene.start_box.sample(rng, 1)[0] if start is None else np.asarray(start, float)
    image = trial_image(scene, image, config)
    be = build_backend(backend, scene, backend_rng, start_xy_m=start, rig=rig)
    try:
        be.move_to(start)       # a no-op where the backend honours the start; timing is by difference
        truth = truth_of(be, scene)
        try:
            res = localise(be, image, scene.prior_box, make_controller(config.controller, method=config.method),
                           rng, config=config, truth_xy_m=truth, recorder=recorder, scene=scene, clutter=clutter,
                           truth_properties=truth_properties(scene))
        except LocaliseAborted as exc:
            if not keep_partial:
                raise
            res = exc.partial
    finally:
        be.close()
    return Trial(res, start, truth, rig_draw(be), image)


@dataclass(frozen=True)
class TrialSpec:
    """One trial of a table or sweep, as a job for an executor: everything it depends on."""

    condition: str            # scene name or path
    start_index: int
    start_mm: tuple[float, float]
    seed: tuple[int, ...]     # SeedSequence entropy
    backend: str
    config: EstimatorConfig = EstimatorConfig()
    image_path: str = ""
    rrd_path: str | None = None       # write this trial's rerun recording here
    rrd_connect: str | None = None    # and/or stream it to a viewer at this URL
    scene_obj: object = None          # a Scene shipped with the spec (sweep variants); else load `condition`
    image_obj: object = None          # an ElectricImage shipped with the spec; else load `image_path`
    key_prefix: str = ""
    rig: str | None = None            # rig config path, for backend "rig"
    ideal: bool = False               # every imperfection of the scene off (--ideal)
    gain_images: tuple = ()           # the ElectricImages of config.gain_factors[1:], shipped with the spec
    arm: str = ""                     # the label of the configuration this trial belongs to, if any

    @property
    def controller(self) -> str:
        return self.config.controller

    @property
    def key(self) -> str:
        return f"{self.key_prefix}{self.condition}/{self.start_index:03d}/{self.controller}"


def gain_image_path(image_path: str, factor: float) -> str:
    """Where a condition's image at ``factor`` times its gain sits beside the one at its own gain."""
    p = Path(image_path)
    return str(p.with_name(f"{p.stem}-gain{factor:g}{p.suffix}"))


def condition_scene(condition: str, ideal: bool = False):
    """The scene of a condition (a built-in name or a path), with its imperfections off if ``ideal``."""
    scene = load_scene(condition)
    return scene.as_ideal() if ideal else scene


@functools.lru_cache(maxsize=16)
def _load(condition: str, image_path: str, ideal: bool):
    return condition_scene(condition, ideal), load_image(image_path)


def spec_image(spec: TrialSpec):
    """(scene, image) of a spec: shipped, or loaded; a GainImages when its config switches gains."""
    if spec.scene_obj is not None and spec.image_obj is not None:
        scene, image = spec.scene_obj, spec.image_obj
    else:
        scene, image = _load(spec.condition, spec.image_path, spec.ideal)
    factors = spec.config.gain_factors
    if len(factors) > 1:
        extra = spec.gain_images or tuple(_load(spec.condition, gain_image_path(spec.image_path, f), spec.ideal)[1]
                                          for f in factors[1:])
        image = GainImages(tuple(scene.amplifier.gain * f for f in factors), (image, *extra))
    return scene, image


def run_spec(spec: TrialSpec) -> dict:
    """Run one table or sweep trial; returns its JSON record (TrialResult.to_json plus the spec)."""
    scene, image = spec_image(spec)
    cfg = spec.config
    recorder, failing, recording_error = None, None, None
    try:
        if spec.rrd_path or spec.rrd_connect:
            stream = open_recording(rrd=spec.rrd_path, connect=spec.rrd_connect, blueprint=default_blueprint(scene),
                                    name=f"{scene.name} {spec.controller} #{spec.start_index}")
            if stream is not None:
                recorder = RerunRecorder(stream, scene=scene, owns_stream=True, live=bool(spec.rrd_connect))
        trial = run_trial(scene, image, cfg, np.array(spec.start_mm) * 1e-3, spec.seed, spec.backend, rig=spec.rig,
                          recorder=recorder)
    except BaseException as exc:
        failing = exc                      # the trial's own error (it goes on up)
        raise
    finally:
        if recorder is not None:
            try:
                recorder.close()           # the file is complete when this returns
            except RecordingError as exc:  # the trial stands; the table run reports the recording
                recording_error = str(exc)
                if failing is not None:    # the trial failed too: say it here, or it is lost
                    print(f"electrolocate: {spec.key}: {exc}", file=sys.stderr)
    rec = trial.result.to_json()
    rec.update(key=spec.key, condition=spec.condition, controller=spec.controller,
               start_index=spec.start_index, start_mm=list(spec.start_mm), seed=list(spec.seed),
               backend=spec.backend, method=cfg.method, scene=scene.name, paper_filter=cfg.paper_filter)
    if trial.draw is not None:
        rec["imperfections"] = trial.draw      # this run's draw of the scene's imperfections
    rec.update(stop_rule=cfg.stop_rule, stop_mm=cfg.stop_spread_mm, jitter=cfg.jitter,
               gain_factors=list(cfg.gain_factors))
    if spec.arm:
        rec["arm"] = spec.arm
    if cfg.depth_sd_mm > 0:
        rec["depth_sd_mm"] = cfg.depth_sd_mm
    if cfg.image_step_mm > 0:
        rec["image_step_mm"] = cfg.image_step_mm
    if cfg.off_grid_table_mm > 0:
        rec["off_grid_table_mm"] = cfg.off_grid_table_mm
    if recording_error is not None:
        rec["recording_error"] = recording_error
    return rec
