"""The sense-move loop (paper sections IV and V-D).

Each step: measure where the carriage is, update the belief, and stop if
sqrt(trace P) <= 10 mm (the estimate is the particle mean); otherwise
resample, draw 16 options, let the controller choose one and move there. The
update always uses the position the backend reports it reached.

Beyond the paper (all off by default, where the loop is the paper's):

* ``stop_rule="unimodal"`` stops only when the spread is under the threshold and the cloud is
  one mode (:mod:`electrolocation.estimator.stopping`); ``stop_spread_m`` sets the threshold.
* ``jitter="adaptive"``: the filter's regularised resampling kernel instead of the 1 mm jitter
  (:mod:`electrolocation.estimator.particles`). ``jitter="move"``: resample-move, the belief the
  posterior of every reading so far (Metropolis-Hastings moves after resampling); the estimate,
  P and the stop rule's cloud are taken after the moves, and when the spread is under the stop
  threshold a second cloud from the prior with every reading checks it first
  (``MoveFilter.second_opinion``).
* Gain switching: given a :class:`electrolocation.estimator.image.GainImages` instead of one
  image, each option is a move and a gain: the 16 positions once for every gain (option
  ``k`` is position ``k % 16`` at gain ``k // 16``). When the chosen gain differs from the
  present one the loop calls ``backend.set_gain`` (the settling it costs is the backend's
  time) before moving, and every reading is weighed with the image of the gain it was taken at.
  The loop starts by setting the first gain (the scene's).
* ``depth_sd_m > 0``: the particles also carry the target's height, with that prior sd
  (:mod:`electrolocation.estimator.depth`; every image must carry depth layers, or with the
  target's properties in the belief, property layers over the height too). The result
  reports the height's estimate, ``depth_mm``, and the bound with the height unknown too,
  ``crb_height_mm``.
* Every result carries the Cramer-Rao bound of its readings (:mod:`electrolocation.estimator.crb`):
  ``crb_mm`` at the truth (when known) and ``crb_belief_mm`` over the final belief.

``steps`` counts measurement updates: a trial that stops on its first reading
has taken 1 step. A trial fails if it has not stopped within ``max_steps``
(35) updates, or if its final error exceeds 15 mm. Estimate and P are those
of the weighted cloud just after the update (the expectation of the
resampled cloud's, without its sampling noise).

The loop runs unchanged against any backend; it never asks which one it has.
Its pieces (:func:`new_filter`, :func:`sense_update`, :func:`stop_reached`,
:func:`choose_move`, :func:`switch_gain`, :func:`trial_outcome`) are public for callers that
drive the steps themselves (``electrolocation.lab.gym_env``); :func:`localise` is built from
them, so both apply the same filter, gain switching, stop, success and Cramer-Rao rules.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from electrolocation.estimator import crb
from electrolocation.estimator.backend import BackendError
from electrolocation.estimator.controllers import make_options
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.depth import bound_with_height, layers_of
from electrolocation.estimator.identity import decided, identity_json, information, properties_of
from electrolocation.estimator.image import GainImages
from electrolocation.estimator.particles import Belief, make_filter
from electrolocation.estimator.recorder import NullRecorder
from electrolocation.estimator.stopping import should_stop

@dataclass(frozen=True)
class TrialResult:
    """One localisation run. Positions in metres; ``to_json`` speaks mm."""

    steps: int
    stopped: bool                      # the spread fell below the threshold
    success: bool                      # stopped, and error <= fail_error (None-safe: False if no truth)
    estimate_m: np.ndarray             # (2,)
    error_m: float                     # |estimate - truth|, NaN if the truth is unknown
    spread_m: float                    # final sqrt(trace P)
    path_m: np.ndarray                 # (n, 2) carriage positions where readings were taken
    readings_v: list                   # per step, the readings taken
    move_time_s: float
    measure_time_s: float
    n_nan: int = 0
    n_fallback: int = 0
    n_censored: int = 0
    meta: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = {
            "steps": int(self.steps),
            "stopped": bool(self.stopped),
            "success": bool(self.success),
            "estimate_mm": [float(v) * 1e3 for v in self.estimate_m],
            "error_mm": float(self.error_m) * 1e3 if np.isfinite(self.error_m) else None,
            "spread_mm": float(self.spread_m) * 1e3,
            "path_mm": [[float(x) * 1e3, float(y) * 1e3] for x, y in self.path_m],
            "readings_v": [[float(v) for v in r] for r in self.readings_v],
            # times to the microsecond: a clock's sum is not more exact than that
            "move_time_s": round(float(self.move_time_s), 6),
            "measure_time_s": round(float(self.measure_time_s), 6),
            "n_nan": int(self.n_nan), "n_fallback": int(self.n_fallback),
            "n_censored": int(self.n_censored),
        }
        d.update(self.meta)
        return d


class LocaliseAborted(RuntimeError):
    """The backend failed mid-run. ``partial`` is the result record up to the last finished step
    (``stopped`` and ``success`` False, ``meta["aborted"]`` the reason); ``__cause__`` the fault."""

    def __init__(self, message: str, partial: "TrialResult"):
        super().__init__(message)
        self.partial = partial


@dataclass(frozen=True)
class Sensed:
    """One sense step (:func:`sense_update`): the measurement and the belief just after its update.

    ``estimate_m`` and ``cov_m2`` are those of the weighted cloud before resampling (the loop's
    convention; with resample-move, of the cloud after the moves, the posterior of the readings);
    ``particles_m`` and ``weights`` are that cloud (the filter itself holds the resampled one
    afterwards); ``bound_step`` is the step's entry for the Cramer-Rao bound
    (the image of the gain the readings were taken at, where, how many entered the update)."""

    measurement: object                # the backend's Measurement
    update: object                     # the filter's UpdateInfo
    estimate_m: np.ndarray             # (2,)
    cov_m2: np.ndarray                 # (2, 2)
    spread_m: float                    # sqrt(trace P)
    particles_m: np.ndarray            # (M, 2) before resampling (resample-move: after the moves)
    weights: np.ndarray                # (M,) before resampling (resample-move: after the moves)
    bound_step: crb.Step
    identity: dict | None = None       # the same cloud's identity (Identity.summary), with an [identify]


def as_gain_images(image) -> GainImages:
    """``image`` as a GainImages: itself, or one ElectricImage as a single gain."""
    return image if isinstance(image, GainImages) else GainImages.single(image)


def filter_settings(config: EstimatorConfig) -> dict:
    """The keywords ``config``'s filter class takes (:data:`electrolocation.estimator.particles.FILTERS`
    ``[config.jitter]``): where an estimator setting reaches the filter. A new filter setting is
    one entry here, beside its field in EstimatorConfig and its keyword in the class."""
    settings = dict(n_particles=config.n_particles, resampler=config.resampler, compiled=config.compiled)
    if config.jitter == "move":
        return dict(settings, n_moves=config.n_moves, second_opinion_factor=config.second_opinion_factor)
    plain = dict(smooth=False, temper_sigma=None, ess_min_frac=0.0) if config.paper_filter else {}
    return dict(settings, jitter_m=config.jitter_m, **plain)


def new_filter(image, prior, rng: np.random.Generator, config: EstimatorConfig = EstimatorConfig(), *,
               clutter=None) -> Belief:
    """The particle filter a run starts from: M particles uniform over ``prior``, drawn from ``rng``,
    with ``config``'s filter and its settings (:func:`filter_settings`) and ``clutter``'s likelihood.
    ``image``: an ElectricImage, or a GainImages (gain switching; the filter holds the first gain's
    image). Gain switching with known clutter is refused (ValueError) before anything is drawn."""
    images = as_gain_images(image)
    if len(images) > 1 and clutter is not None and clutter.mode == "known":
        raise ValueError("gain switching with known clutter is not supported: the clutter's reading is "
                         "computed at the scene's gain only; use one gain, or clutter 'ignore'/'unknown'")
    if getattr(images.images[0], "property_layers", None) is not None:
        for im in images.images:
            properties_of(im)                      # every gain's image has its layers, before anything is drawn
        if clutter is not None or config.compiled:
            raise ValueError("the target's properties in the belief do not combine with clutter or with the "
                             "compiled filter yet")
        for im in images.images:                   # the height (depth_sd_mm > 0) is the layers' own axis
            if properties_of(im).has_height != (config.depth_sd_m > 0):
                raise ValueError(f"the image's property layers {'run' if properties_of(im).has_height else 'do not run'} "
                                 f"over the target's height, but depth_sd_mm is {config.depth_sd_m * 1e3:g}: build them "
                                 f"with the config's (electrolocation.lab.trial.trial_image)")
        if config.depth_sd_m > 0:
            return make_filter(images.images[0], prior, rng, kind=config.jitter, identify=True,
                               depth_sd_m=config.depth_sd_m, **filter_settings(config))
        return make_filter(images.images[0], prior, rng, kind=config.jitter, identify=True, **filter_settings(config))
    if config.depth_sd_m > 0:
        for im in images.images:
            layers_of(im)                          # every gain's image has its layers, before anything is drawn
    return make_filter(images.images[0], prior, rng, kind=config.jitter, depth_sd_m=config.depth_sd_m,
                       clutter=clutter, **filter_settings(config))


def sense_update(backend, pf: Belief, here_xy_m, config: EstimatorConfig = EstimatorConfig(), *,
                 image=None) -> Sensed:
    """Measure where the carriage is (``config.n_readings`` readings), update the belief, resample.
    ``image``: the image of the gain the backend is at now (gain switching); None weighs the
    readings with the filter's own image."""
    meas = backend.measure(config.n_readings)
    info = pf.update(meas.readings_v, here_xy_m, image=image)
    step = crb.Step(pf.image if image is None else image, np.array(here_xy_m, float), info.n_used)
    particles = pf.particles
    weights, estimate, cov = pf.moments()
    ident = pf.identity_summary(weights) if getattr(pf, "identity", None) is not None else None
    pf.resample(weights)
    if pf.jitter == "move":           # the moved cloud is the posterior of the readings; the weighted one only its proposal
        particles = pf.particles
        weights, estimate, cov = pf.moments()
        # near a stop, a second cloud from the prior with every reading (MoveFilter.second_opinion)
        if np.sqrt(max(np.trace(cov), 0.0)) <= config.stop_spread_m and pf.second_opinion():
            pf.resample()
            particles = pf.particles
            weights, estimate, cov = pf.moments()
        if ident is not None:
            ident = pf.identity_summary(weights)
    spread = float(np.sqrt(max(np.trace(cov), 0.0)))
    return Sensed(meas, info, estimate, cov, spread, particles, weights, step, ident)


def stop_reached(spread_m: float, config: EstimatorConfig = EstimatorConfig(), particles_m=None, weights=None,
                 identity: dict | None = None) -> bool:
    """``config``'s stop rule: ``"trace"``, sqrt(trace P) <= ``config.stop_spread_m`` (the paper's,
    10 mm); ``"unimodal"``, that and the weighted cloud (``particles_m``, ``weights``, as in
    :class:`Sensed`: before resampling, or after the moves) is one mode (:mod:`electrolocation.estimator.stopping`).
    With an ``identity`` (the belief carries the target's properties) also its class at least
    ``config.stop_class_p`` probable and its diameter's sd at most ``config.stop_diameter_frac`` of it,
    and an elongated target's yaw's circular sd at most ``config.stop_yaw_sd_deg``."""
    if not decided(identity, config.stop_class_p, config.stop_diameter_frac, np.radians(config.stop_yaw_sd_deg)):
        return False
    if config.stop_rule == "trace":
        return bool(spread_m <= config.stop_spread_m)
    if particles_m is None or weights is None:
        raise ValueError(f"stop_reached: the stop rule {config.stop_rule!r} needs the weighted cloud "
                         f"(particles_m, weights)")
    return bool(should_stop(config.stop_rule, spread_m, config.stop_spread_m, particles_m, weights))


def choose_move(pf: Belief, here_xy_m, limits, controller, rng: np.random.Generator, images=None):
    """Draw the 16 options around the carriage and let ``controller`` pick.

    Returns (options, Decision, gain index). With ``images`` a GainImages of more than one gain,
    each option is a move and a gain: the 16 positions once for every gain (option ``k`` is
    position ``k % 16`` at gain ``k // 16``, weighed by the controller with that gain's image),
    and the gain index is the chosen option's; otherwise the options are the 16 positions and
    the gain index is 0."""
    options = make_options(here_xy_m, limits, rng)
    if images is None or len(images) == 1:
        return options, controller.choose(pf, options, rng), 0
    n_pos = len(options)
    options = np.tile(options, (len(images), 1))
    decision = controller.choose(pf, options, rng, [im for im in images.images for _ in range(n_pos)])
    return options, decision, decision.index // n_pos


def switch_gain(backend, images: GainImages, gain_i: int, new_gain: int) -> int:
    """Set the backend to gain ``new_gain`` of ``images`` if it is not at it already (``gain_i``);
    the settling it costs is the backend's time. Returns the gain index now set."""
    if new_gain != gain_i:
        backend.set_gain(images.gains[new_gain])
    return int(new_gain)


def trial_outcome(estimate_m, truth_xy_m, stopped: bool, config: EstimatorConfig = EstimatorConfig()) -> tuple[float, bool]:
    """(error [m], success): success is a stop with the estimate within ``config.fail_error_m``
    (15 mm) of the truth; without a truth the error is NaN and success is the stop alone."""
    if truth_xy_m is None:
        return float("nan"), bool(stopped)
    error = float(np.linalg.norm(np.asarray(estimate_m, float) - np.asarray(truth_xy_m, float)))
    return error, bool(stopped and error <= config.fail_error_m)


def _log_events(backend, rec) -> None:
    """What the backend says happened (a rig's ``take_events``: an operator's feed hold), on the
    recorder's ``event`` if it has one."""
    take, log = getattr(backend, "take_events", None), getattr(rec, "event", None)
    if take is not None:
        for text in take():
            if log is not None:
                log(text)


def localise(backend, image, prior, controller, rng: np.random.Generator, *,
             config: EstimatorConfig = EstimatorConfig(), truth_xy_m=None, recorder=None, scene=None,
             clutter=None, truth_properties=None) -> TrialResult:
    """Run the sense-move loop from wherever the backend's carriage is.

    Args:
        backend: any electrolocation.estimator.backend.Backend (with ``set_gain`` for gain switching).
        image: the ElectricImage predicting readings, or a GainImages (gain switching; the
            first gain is where the run starts).
        prior: electrolocation.models.scene.Box, where the particles start (``scene.prior_box``).
        controller: RandomWalk or MinVariance (electrolocation.estimator.controllers).
        rng: the one generator for particles, options and the random walk.
        truth_xy_m: (2,) truth for the error, if known; handed to the recorder too
            (``truth/target``) unless the backend is not ``simulated`` (a real rig).
        recorder: electrolocation.estimator.recorder.Recorder; default records nothing.
        clutter: electrolocation.estimator.clutter.ClutterModel, objects other than the target
            (known clutter's readings, or a robust likelihood); default none.
        truth_properties: (diameter [m], class name) of the target, if known, for the bound of
            the diameter when the belief carries the target's properties (an image with property layers).
    """
    rec = recorder or NullRecorder()
    m0, t0 = backend.move_time_s, backend.measure_time_s
    clock0 = backend.clock_s
    images = as_gain_images(image)
    switching = len(images) > 1
    pf = new_filter(images, prior, rng, config, clutter=clutter)     # refuses known clutter with switching
    gain_i = 0
    image = images.images[0]
    rec.set_time(0, 0.0)
    if scene is not None:
        rec.scene(scene, backend)
    rec.image(image)
    if truth_xy_m is not None and getattr(backend, "simulated", True):
        rec.truth(np.asarray(truth_xy_m, float))
    here = np.asarray(backend.position(), float)
    rec.carriage(here, backend)
    rec.belief(pf.particles, pf.mean(), pf.cov(), pf.spread_m())
    path, readings = [here.copy()], []
    stopped, n_cens = False, 0
    estimate, spread = pf.mean(), pf.spread_m()
    belief = (pf.particles, pf.weights)
    steps = 0
    aborted = None
    taken: list[crb.Step] = []
    gains_used: list[float] = []
    identity = pf.identity_summary() if getattr(pf, "identity", None) is not None else None
    try:
        if switching:
            backend.set_gain(images.gains[0])
        for step in range(1, config.max_steps + 1):
            steps = step
            sensed = sense_update(backend, pf, here, config, image=image if switching else None)
            rec.set_time(step, backend.clock_s - clock0)
            rec.reading(sensed.measurement)
            readings.append(np.asarray(sensed.measurement.readings_v, float))
            taken.append(sensed.bound_step)
            gains_used.append(images.gains[gain_i])
            n_cens += sensed.update.n_censored
            estimate, cov, spread = sensed.estimate_m, sensed.cov_m2, sensed.spread_m
            belief = (sensed.particles_m, sensed.weights)
            identity = sensed.identity
            rec.belief(pf.particles, estimate, cov, spread)
            if identity is not None and hasattr(rec, "identity"):
                rec.identity(identity, pf.identity.recorded(pf.log_d), pf.weights, estimate)
            if stop_reached(spread, config, *belief, identity=identity):
                stopped = True
                break
            if step == config.max_steps:
                break
            options, decision, new_gain = choose_move(pf, here, backend.limits, controller, rng,
                                                      images if switching else None)
            gain_i = switch_gain(backend, images, gain_i, new_gain)
            image = images.images[gain_i]
            rec.options(options, decision.index, decision.votes)
            here = np.asarray(backend.move_to(options[decision.index]), float)
            rec.set_time(step, backend.clock_s - clock0)
            rec.carriage(here, backend)
            _log_events(backend, rec)
            path.append(here.copy())
            rec.path(np.array(path))
    except BackendError as exc:
        aborted = exc
        _log_events(backend, rec)
    error, success = trial_outcome(estimate, truth_xy_m, stopped, config)
    if aborted is not None:
        steps, success = len(readings), False
    meta = {} if aborted is None else {"aborted": str(aborted)}
    meta.update(bound_fields(taken, prior, truth_xy_m, *belief))
    if switching:
        meta["gains"] = [float(g) for g in gains_used]
    if identity is not None:           # the target's properties: the belief's, and the bound of the diameter
        meta["identity"] = identity_json(identity)
        meta.update(bound_properties(taken, prior, truth_xy_m, truth_properties, images.images[0],
                                     depth_sd_m=config.depth_sd_m if config.depth_sd_m > 0 else None))
    if config.depth_sd_m > 0:          # the height's prior, its estimate at the last update, the bound with it
        meta["depth_sd_mm"] = float(config.depth_sd_m) * 1e3
        meta["depth_mm"] = round(float(pf.depth_estimate_m) * 1e3, 4)
        if identity is None:           # with the properties, bound_properties gave it (the diameter known)
            b = None if truth_xy_m is None else bound_with_height(taken, prior, truth_xy_m, config.depth_sd_m)
            meta["crb_height_mm"] = None if b is None or not np.isfinite(b) else round(b * 1e3, 6)
    result = TrialResult(steps=steps, stopped=stopped, success=bool(success), estimate_m=estimate,
                         error_m=error, spread_m=spread, path_m=np.array(path), readings_v=readings,
                         move_time_s=_safe_clock(backend, "move_time_s") - m0,
                         measure_time_s=_safe_clock(backend, "measure_time_s") - t0,
                         n_nan=pf.n_nan, n_fallback=pf.n_fallback, n_censored=n_cens,
                         meta=meta)
    if aborted is not None:
        raise LocaliseAborted(f"the run stopped after {len(readings)} reading(s): {aborted}", result) from aborted
    return result


def bound_fields(steps, prior, truth_xy_m, particles, weights) -> dict:
    """``crb_mm`` (at the truth; None if unknown) and ``crb_belief_mm`` of the readings taken."""
    def mm(v):
        return round(float(v) * 1e3, 6) if np.isfinite(v) else None
    at_truth = None if truth_xy_m is None else mm(crb.bound_at(steps, prior, truth_xy_m))
    return {"crb_mm": at_truth, "crb_belief_mm": mm(crb.bound_over_belief(steps, prior, particles, weights))}


def bound_properties(steps, prior, truth_xy_m, truth_properties, image, *, depth_sd_m: float | None = None) -> dict:
    """With the target's properties in the belief: ``crb_diameter_mm``, the bound on the diameter's
    error at the truth (the 3 x 3 information of x, y and log diameter, the class known; the
    diameter's sd is d times the log diameter's), and ``crb_identify_mm``, the bound on the position
    with the diameter unknown too. None where the truth is unknown or its class is not a candidate.
    With the height in the belief too (``depth_sd_m``): the 4 x 4 information of x, y, log d and
    the height (at the height it is held at, where the prior is centred), so both bounds have the
    height unknown too, and ``crb_height_mm``, the position's bound with the height unknown and the
    diameter known (the 4 x 4 less its log-d row and column)."""
    out = {"crb_diameter_mm": None, "crb_identify_mm": None}
    if depth_sd_m is not None:
        out["crb_height_mm"] = None
    if truth_xy_m is None or truth_properties is None:
        return out
    d_m, name = truth_properties
    layers = properties_of(image)
    if name not in layers.classes:
        return out
    if getattr(layers, "kind", "diameter") == "yaw":      # (yaw [rad], class): the bound on the yaw instead
        out = {"crb_yaw_deg": None, "crb_identify_mm": None}
        j = information(steps, truth_xy_m, float(d_m), 0, layers.range)
        j[:2, :2] += crb.prior_information(prior)
        try:
            inv = np.linalg.inv(j)
        except np.linalg.LinAlgError:
            return out
        if np.isfinite(inv[2, 2]) and inv[2, 2] >= 0:
            out["crb_yaw_deg"] = round(float(np.degrees(np.sqrt(inv[2, 2]))), 6)
        t = float(inv[0, 0] + inv[1, 1])
        if np.isfinite(t) and t >= 0:
            out["crb_identify_mm"] = round(float(np.sqrt(t)) * 1e3, 6)
        return out
    j = information(steps, truth_xy_m, float(np.log(d_m)), layers.classes.index(name), layers.range,
                    **({} if depth_sd_m is None else {"depth_sd_m": depth_sd_m}))
    j[:2, :2] += crb.prior_information(prior)

    def inverse(m):
        try:
            return np.linalg.inv(m)
        except np.linalg.LinAlgError:
            return None

    def xy_bound(inv):
        t = float(inv[0, 0] + inv[1, 1])
        return round(float(np.sqrt(t)) * 1e3, 6) if np.isfinite(t) and t >= 0 else None

    if depth_sd_m is not None:
        keep = [0, 1, 3]
        sub = inverse(j[np.ix_(keep, keep)])
        if sub is not None:
            out["crb_height_mm"] = xy_bound(sub)
    inv = inverse(j)
    if inv is None:
        return out
    if np.isfinite(inv[2, 2]) and inv[2, 2] >= 0:
        out["crb_diameter_mm"] = round(float(d_m * np.sqrt(inv[2, 2])) * 1e3, 6)
    out["crb_identify_mm"] = xy_bound(inv)
    return out


def _safe_clock(backend, name: str) -> float:
    """A backend clock, or NaN if the backend can no longer say."""
    try:
        return float(getattr(backend, name))
    except Exception:  # noqa: BLE001 - the device may be gone
        return float("nan")
