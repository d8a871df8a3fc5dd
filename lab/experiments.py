"""Table I and Table II runners (paper sections V-C, V-D, VI-B, VI-C).

For each condition: record the electric image with the named backend (the
paper's grid, 10 readings per point), draw the start positions uniformly in
the start box (the same starts for both controllers), and run both
controllers. A trial is a pure function of its :class:`TrialSpec`
(:func:`run_trial`), so trials can run in any ``concurrent.futures.Executor``;
per-trial seeds come from (seed, condition, start, controller), so results do
not depend on the worker count or the order trials finish in.

Output folder: ``images/NAME.npz`` per condition, ``trials.jsonl`` (one line
per trial, appended and flushed as each finishes; ``resume`` skips keys
already there), ``table1.md`` / ``table1.csv`` (or table2), ``images.png``
(Fig. 5 style) and ``summary.png``.

Beyond the paper: the stop rule and threshold, the jitter and gain switching (amplifier gains
as factors of each scene's; the image of every further gain is recorded as
``images/NAME-gainF.npz``) apply to every controller of a run; or a run takes ``arms``, labelled
configurations (:class:`Arm`) run side by side on the same starts and per-trial seeds (a
controller's seed does not depend on its arm), each trial keyed ``LABEL/condition/start/controller``.
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from electrolocation.estimator.backend import UsageError
from electrolocation.lab.backends import build_backend, rig_draw, streams, survey, truth_of
from electrolocation.lab.outputs import json_text
from electrolocation.lab.stats import CONTROLLER_ORDER, counted, stop_words, table_rows, to_csv, to_markdown

TABLE1_CONDITIONS = ("small-steel-fresh", "small-delrin-fresh", "large-steel-fresh", "large-delrin-fresh",
                     "small-steel-salt", "small-delrin-salt", "large-steel-salt", "large-delrin-salt")
TABLE2_CONDITIONS = ("global-six-cylinders",)


class TableError(RuntimeError):
    """A table run could not go on (an electric image could not be recorded)."""


@dataclass(frozen=True)
class TrialSpec:
    condition: str            # scene name or path
    controller: str
    start_index: int
    start_mm: tuple[float, float]
    seed: tuple[int, ...]     # SeedSequence entropy
    backend: str
    image_path: str
    method: str = "fast"
    n_particles: int = 2500
    paper_filter: bool = False
    rrd_path: str | None = None       # write this trial's rerun recording here
    rrd_connect: str | None = None    # and/or stream it to a viewer at this URL
    scene_obj: object = None          # a Scene shipped with the spec (sweep variants); else load `condition`
    image_obj: object = None          # an ElectricImage shipped with the spec; else load `image_path`
    key_prefix: str = ""
    rig: str | None = None            # rig config path, for backend "rig"
    ideal: bool = False               # every imperfection of the scene off (--ideal)
    stop_rule: str = "trace"          # the loop's stop rule (estimator.stopping)
    stop_mm: float = 10.0             # its threshold on sqrt(trace P)
    jitter: str = "fixed"             # "fixed" (1 mm), "adaptive" or "move" (resample-move)
    gain_factors: tuple[float, ...] = (1.0,)   # gain switching: the gains, as factors of the scene's
    gain_images: tuple = ()           # the ElectricImages of gain_factors[1:], shipped with the spec
    arm: str = ""                     # the label of the configuration this trial belongs to, if any
    depth_sd_mm: float = 0.0          # > 0: the target's height in the belief, this prior sd (estimator.depth)
    image_step_mm: float = 0.0        # > 0: the image refined to this step with the field model (twin.images.refined)

    @property
    def key(self) -> str:
        return f"{self.key_prefix}{self.condition}/{self.start_index:03d}/{self.controller}"


@dataclass(frozen=True)
class Arm:
    """A labelled estimator configuration for a table run (``run_table(arms=...)``)."""

    label: str
    controller: str
    stop_rule: str = "trace"
    stop_mm: float = 10.0
    jitter: str = "fixed"
    gain_factors: tuple[float, ...] = (1.0,)
    paper_filter: bool = False
    depth_sd_mm: float = 0.0          # > 0: the target's height in the belief (estimator.depth)
    image_step_mm: float = 0.0        # > 0: the image refined to this step with the field model (twin.images.refined)

    def __post_init__(self):
        from electrolocation.estimator.controllers import CONTROLLERS
        from electrolocation.estimator.particles import JITTERS
        from electrolocation.estimator.stopping import STOP_RULES
        object.__setattr__(self, "gain_factors", tuple(float(f) for f in self.gain_factors))
        if self.controller not in CONTROLLERS:
            raise ValueError(f"Arm {self.label!r}: unknown controller {self.controller!r}")
        if self.stop_rule not in STOP_RULES or self.jitter not in JITTERS or not self.stop_mm > 0:
            raise ValueError(f"Arm {self.label!r}: bad stop rule, threshold or jitter")
        if not self.gain_factors or self.gain_factors[0] != 1.0:
            raise ValueError(f"Arm {self.label!r}: the first gain factor must be 1, got {self.gain_factors}")
        if "/" in self.label:
            raise ValueError(f"Arm {self.label!r}: a label cannot hold '/'")
        if not (math.isfinite(self.depth_sd_mm) and self.depth_sd_mm >= 0):
            raise ValueError(f"Arm {self.label!r}: depth_sd_mm must be >= 0, got {self.depth_sd_mm!r}")
        if not (math.isfinite(self.image_step_mm) and self.image_step_mm >= 0):
            raise ValueError(f"Arm {self.label!r}: image_step_mm must be >= 0, got {self.image_step_mm!r}")


def check_depth_scene(scene, *, where: str = "") -> None:
    """UsageError unless the target's height can go in the belief for ``scene``: a target scene
    whose target (its first object) has a finite height."""
    what = where or f"scene {scene.name!r}"
    if scene.task != "target":
        raise UsageError(f"the target's height in the belief (--depth-sd): {what} is a map (task 'map'), "
                         f"which has no one target to raise or lower")
    if scene.objects and scene.objects[0].shape == "cylinder":
        raise UsageError(f"the target's height in the belief (--depth-sd): {what}'s target is a vertical "
                         f"cylinder, which spans the water")


def gain_image_path(image_path: str, factor: float) -> str:
    """Where a condition's image at ``factor`` times its gain sits beside the one at its own gain."""
    p = Path(image_path)
    return str(p.with_name(f"{p.stem}-gain{factor:g}{p.suffix}"))



def condition_scene(condition: str, ideal: bool = False):
    """The scene of a condition (a built-in name or a path), with its imperfections off if ``ideal``."""
    from electrolocation.models.scene import load_scene
    scene = load_scene(condition)
    return scene.as_ideal() if ideal else scene


@functools.lru_cache(maxsize=16)
def _load(condition: str, image_path: str, ideal: bool):
    from electrolocation.twin.images import load_image
    return condition_scene(condition, ideal), load_image(image_path)


def trial_image(scene, image, gain_images, gain_factors, *, image_step_mm: float = 0.0, depth_sd_mm: float = 0.0):
    """The image a trial weighs its readings with: ``image`` (at the scene's gain) and
    ``gain_images`` (at ``gain_factors[1:]``) as a GainImages when there is more than one gain,
    refined to ``image_step_mm`` and with depth layers for ``depth_sd_mm`` where those are > 0."""
    if len(gain_factors) > 1:
        from electrolocation.estimator.image import GainImages
        image = GainImages(tuple(scene.amplifier.gain * f for f in gain_factors), (image, *gain_images))
    if image_step_mm > 0:               # before the layers, which are built on the refined grid
        from electrolocation.twin.images import refined_all
        image = refined_all(image, image_step_mm * 1e-3, scene=scene)
    if depth_sd_mm > 0:
        from electrolocation.twin.images import with_depth_layers_all
        image = with_depth_layers_all(image, depth_sd_mm * 1e-3, scene=scene)
    return image


def run_trial(spec: TrialSpec) -> dict:
    """Run one trial; returns its JSON record (TrialResult.to_json plus the spec)."""
    from electrolocation.estimator.controllers import make_controller
    from electrolocation.estimator.loop import LoopConfig, localise
    if spec.scene_obj is not None and spec.image_obj is not None:
        scene, image = spec.scene_obj, spec.image_obj
    else:
        scene, image = _load(spec.condition, spec.image_path, spec.ideal)
    extra = ()
    if len(spec.gain_factors) > 1:
        extra = spec.gain_images or tuple(_load(spec.condition, gain_image_path(spec.image_path, f), spec.ideal)[1]
                                          for f in spec.gain_factors[1:])
    image = trial_image(scene, image, extra, spec.gain_factors, image_step_mm=spec.image_step_mm,
                        depth_sd_mm=spec.depth_sd_mm)
    _, backend_rng, rng = streams(np.random.SeedSequence(list(spec.seed)))
    start = np.array(spec.start_mm) * 1e-3
    backend = build_backend(spec.backend, scene, backend_rng, start_xy_m=start, rig=spec.rig)
    recorder, failing = None, None
    try:
        if spec.rrd_path or spec.rrd_connect:
            from electrolocation.lab.recording import RerunRecorder, open_recording
            from electrolocation.lab.rerun_scene import default_blueprint
            stream = open_recording(rrd=spec.rrd_path, connect=spec.rrd_connect,
                                    blueprint=default_blueprint(scene),
                                    name=f"{scene.name} {spec.controller} #{spec.start_index}")
            if stream is not None:
                recorder = RerunRecorder(stream, scene=scene, owns_stream=True, live=bool(spec.rrd_connect))
        backend.move_to(start)       # a no-op where the backend honours the start; timing is by difference
        res = localise(backend, image, scene.prior_box, make_controller(spec.controller, method=spec.method),
                       rng, config=LoopConfig(n_particles=spec.n_particles, paper_filter=spec.paper_filter,
                                              stop_rule=spec.stop_rule, stop_spread_m=spec.stop_mm * 1e-3,
                                              jitter=spec.jitter, depth_sd_m=spec.depth_sd_mm * 1e-3),
                       truth_xy_m=truth_of(backend, scene), scene=scene, recorder=recorder)
    except BaseException as exc:
        failing = exc                      # the trial's own error (it goes on up)
        raise
    finally:
        recording_error = None
        try:
            backend.close()
        except BaseException as exc:
            failing = failing or exc
            raise
        finally:
            if recorder is not None:
                from electrolocation.lab.recording import RecordingError
                try:
                    recorder.close()       # the file is complete when this returns
                except RecordingError as exc:  # the trial stands; the table run reports the recording
                    recording_error = str(exc)
                    if failing is not None:    # the trial failed too: say it here, or it is lost
                        print(f"electrolocate: {spec.key}: {exc}", file=sys.stderr)
    rec = res.to_json()
    rec.update(key=spec.key, condition=spec.condition, controller=spec.controller,
               start_index=spec.start_index, start_mm=list(spec.start_mm), seed=list(spec.seed),
               backend=spec.backend, method=spec.method, scene=scene.name, paper_filter=spec.paper_filter)
    draw = rig_draw(backend)
    if draw is not None:
        rec["imperfections"] = draw      # this run's draw of the scene's imperfections
    rec.update(stop_rule=spec.stop_rule, stop_mm=spec.stop_mm, jitter=spec.jitter,
               gain_factors=list(spec.gain_factors))
    if spec.arm:
        rec["arm"] = spec.arm
    if spec.depth_sd_mm > 0:
        rec["depth_sd_mm"] = float(spec.depth_sd_mm)
    if spec.image_step_mm > 0:
        rec["image_step_mm"] = float(spec.image_step_mm)
    if recording_error is not None:
        rec["recording_error"] = recording_error
    return rec


def record_condition_image(condition: str, backend: str, seed: tuple[int, ...], path: str | None = None,
                           n_readings: int = 10, rig: str | None = None, ideal: bool = False,
                           gain_factor: float = 1.0):
    """Record a condition's electric image with ``backend`` (at ``gain_factor`` times the scene's
    gain; every imperfection off if ``ideal``); save it to ``path`` if given.

    Returns the :class:`ElectricImage` (so a worker on another machine sends it back
    rather than writing to its own disk).
    """
    scene, gain = condition_scene(condition, ideal), None
    if gain_factor != 1.0:
        from electrolocation.twin.images import scene_at_gain
        gain = scene.amplifier.gain * float(gain_factor)
        scene = scene_at_gain(scene, gain)
    img = survey(backend, scene, np.random.default_rng(np.random.SeedSequence(list(seed))),
                 n_readings=n_readings, rig=rig, gain=gain)
    if path is not None:
        img.save(path)
    return img


def stable_id(text: str) -> int:
    """A seed component from a name (CRC-32), the same in every run and process.

    Seeds are built from names, not positions in a list, so a condition (or a
    controller) draws the same numbers whether it runs alone (``--conditions``)
    or with the others.
    """
    return zlib.crc32(text.encode("utf-8"))


def starts_for(condition_id: int, scene, n: int, seed: int) -> np.ndarray:
    """(n, 2) starts [m], uniform in the start box; the same for every controller."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, condition_id, 0xC0FFEE]))
    return scene.start_box.sample(rng, n)


def read_trials(path: Path) -> list[dict]:
    """Every complete line of a trials.jsonl (a torn last line from a crash is ignored)."""
    out = []
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _field_metadata(scene) -> dict:
    from electrolocation.twin.field import field_metadata
    return field_metadata(scene)


INFORMATIONAL = ("field",)      # run.json keys derived from others (the scenes' field models)


class TrialLog:
    """``trials.jsonl`` and ``failed.jsonl`` of an output folder.

    Each finished trial is appended, flushed and fsync'ed at once, so a crash or a
    Ctrl-C loses nothing finished; ``resume`` keeps what is there and ``done`` lists
    its keys. A trial that could not be run goes to ``failed.jsonl`` (and is run
    again on resume).
    """

    def __init__(self, out_dir, *, resume: bool, manifest: dict | None = None, overwrite: bool = False):
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        self.path, self.failed_path = out / "trials.jsonl", out / "failed.jsonl"
        # one run per folder: a second one (say a --resume while the first still runs) would
        # write every trial twice
        import fcntl
        self._lock = (out / ".lock").open("w")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise UsageError(f"{out} is in use by another run (its .lock is held); wait for it or "
                             f"choose another --out") from None
        if not resume:
            finished = read_trials(self.path)
            if finished and not overwrite:
                self._lock.close()
                raise UsageError(f"{out} already holds {len(finished)} finished trial(s) ({self.path}); "
                                 f"--resume carries that run on, --overwrite replaces it, or choose another --out")
            for p in (self.path, self.failed_path):
                if p.exists():
                    p.unlink()
        self.done = {t["key"] for t in read_trials(self.path)} if resume else set()
        self.failures = []
        if manifest is not None:
            self._check_manifest(out / "run.json", manifest, resume)
        self._fh = None

    def __enter__(self):
        self._fh = self.path.open("a", encoding="utf-8")
        return self

    def __exit__(self, *exc):
        self._fh.close()
        self._fh = None

    def _check_manifest(self, path: Path, manifest: dict, resume: bool) -> None:
        """The settings a run's trials depend on; a resume must use the same ones."""
        manifest = json.loads(json_text(manifest))  # as it reads back (tuples -> lists)
        if resume and path.exists():
            old = json.loads(path.read_text(encoding="utf-8"))
            # "field" says what the scenes' texts already pin; a folder written before it was recorded resumes
            diff = sorted(k for k in set(old) | set(manifest) if old.get(k) != manifest.get(k)
                          and not (k in INFORMATIONAL and k not in old))
            if diff:
                self._lock.close()
                raise UsageError(f"{path.parent}: --resume with other settings than the run it would continue "
                                 f"({', '.join(f'{k}: {old.get(k)!r} -> {manifest.get(k)!r}' for k in diff)}); "
                                 f"use the same ones, or another --out")
        path.write_text(json_text(manifest, indent=1), encoding="utf-8")

    def write(self, key: str, record: dict) -> None:
        self._fh.write(json_text(record) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def fail(self, failure) -> None:
        self.failures.append(failure)
        with self.failed_path.open("a", encoding="utf-8") as fh:
            fh.write(json_text({"key": failure.key, "reason": failure.reason, "attempts": failure.attempts}) + "\n")

    def records(self) -> list[dict]:
        return read_trials(self.path)

    def release(self) -> None:
        """Let another run use the folder (also happens when this object goes away)."""
        self._lock.close()


def table_trial_specs(conditions, trials: int, seed: int, controllers, *, backend: str, images: dict,
                      method: str = "fast", n_particles: int = 2500, paper_filter: bool = False,
                      rig: str | None = None, rrd_for=None, arms=None, gain_images=None,
                      ideal: bool = False) -> list[TrialSpec]:
    """Every trial of a table, in order: for each condition, ``trials`` starts (:func:`starts_for`),
    each run by every controller (or every :class:`Arm` of ``arms``). ``images``: condition ->
    (image path, ElectricImage) shipped in the specs; ``gain_images``: condition -> {gain factor:
    ElectricImage} for the arms that switch gains; ``rrd_for(condition, controller, start_index)``
    -> (rrd path, viewer URL) or (None, None), the trial's recording."""
    from electrolocation.models.scene import load_scene
    if arms is None:
        arms = [Arm("", c, paper_filter=paper_filter) for c in controllers]
    out = []
    for cond in conditions:
        scene = condition_scene(cond, ideal)
        cid = stable_id(Path(cond).stem)
        image_path, image = images[cond]
        for si, st in enumerate(starts_for(cid, scene, trials, seed)):
            for arm in arms:
                ctrl = arm.controller
                rrd, connect = rrd_for(cond, ctrl, si) if rrd_for is not None and not arm.label else (None, None)
                extra = tuple(gain_images[cond][f] for f in arm.gain_factors[1:]) if len(arm.gain_factors) > 1 else ()
                out.append(TrialSpec(cond, ctrl, si, (float(st[0] * 1e3), float(st[1] * 1e3)),
                                     (seed, cid, si, stable_id(ctrl)), backend, image_path, method, n_particles,
                                     arm.paper_filter, rrd, connect, scene_obj=scene, image_obj=image, rig=rig,
                                     ideal=ideal, key_prefix=f"{arm.label}/" if arm.label else "",
                                     stop_rule=arm.stop_rule, stop_mm=float(arm.stop_mm), jitter=arm.jitter,
                                     gain_factors=arm.gain_factors, gain_images=extra, arm=arm.label,
                                     depth_sd_mm=float(arm.depth_sd_mm),
                                     image_step_mm=float(arm.image_step_mm)))
    return out


def run_table(conditions, out_dir, *, table: str = "table1", trials: int = 50, workers: int = 1,
              resume: bool = False, overwrite: bool = False, backend: str = "twin", seed: int = 0,
              method: str = "fast",
              n_particles: int = 2500, executor_spec=None, progress: bool = True,
              controllers=CONTROLLER_ORDER, paper_filter: bool = False, rrd_dir=None,
              first_rrd=None, rrd_connect=None, rig: str | None = None, ideal: bool = False,
              stop_rule: str = "trace", stop_mm: float = 10.0, jitter: str = "fixed",
              gain_factors=(1.0,), arms=None, depth_sd_mm: float = 0.0, image_step_mm: float = 0.0,
              profile: str | None = None) -> dict:
    """Run a table's trials and write its files; returns {'rows', 'paths', 'trials', 'failures',
    'recording_errors'} (recordings that could not be completed, one line each).

    ``stop_rule``, ``stop_mm``, ``jitter``, ``gain_factors``, ``depth_sd_mm`` (the target's
    height in the belief, :mod:`electrolocation.estimator.depth`) and ``image_step_mm`` (the image
    refined with the field model, :func:`electrolocation.twin.images.refined`) apply to every controller
    (``profile``, the profile's name, only titles the figures); or
    ``arms`` (a list of :class:`Arm`) replaces ``controllers`` and those four (and
    ``paper_filter``) with labelled configurations side by side.

    ``executor_spec``: an :class:`electrolocation.lab.executors.ExecutorSpec` (local processes or a
    Dask cluster); default ``workers`` local processes. Recordings: every trial into
    ``rrd_dir`` if given; otherwise the first trial of each condition (start 0, min-variance, or
    the first controller where min-variance does not run) into ``first_rrd`` (a folder, or a FILE.rrd stem suffixed with the
    condition; default ``OUT/recordings``), and streamed to ``rrd_connect`` if set (a URL, or a function
    that returns one, called once the run's checks have passed: a viewer to spawn, a page to serve).
    """
    from electrolocation.lab.executors import ExecutorSpec, run_keyed
    from electrolocation.models.scene import load_scene
    ex_spec = executor_spec or ExecutorSpec(workers=max(1, int(workers)))
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if backend == "rig" and ex_spec.kind != "inline":
        raise UsageError("a rig runs one trial at a time: use --workers 1 (and no --scheduler) with --backend rig")
    task = {"table1": "target", "table2": "map"}.get(table)
    for cond in conditions:          # a typo stops the run here, not inside a worker
        found = load_scene(cond).task
        if task is not None and found != task:   # Table I's columns are a target's, Table II's a map's
            raise UsageError(f"--conditions {cond}: a {found} scene, but {table} localises "
                             f"{'one target (Table I)' if task == 'target' else 'a map (Table II)'}; "
                             f"{'table2' if task == 'target' else 'table1'} takes {found} scenes")
    stems = [Path(c).stem for c in conditions]
    if len(set(stems)) != len(stems):
        raise UsageError(f"two conditions share a file name ({', '.join(conditions)}): their images and "
                         f"seeds would clash; rename one")
    settings = dict(stop_rule=stop_rule, stop_mm=float(stop_mm), jitter=jitter,
                    gain_factors=tuple(float(f) for f in gain_factors), depth_sd_mm=float(depth_sd_mm),
                    image_step_mm=float(image_step_mm))
    labelled = arms is not None
    if arms is None:
        arms = [Arm("", c, paper_filter=paper_filter, **settings) for c in controllers]
    else:
        arms = list(arms)
        if not arms or len({a.label for a in arms}) != len(arms) or not all(a.label for a in arms):
            raise UsageError("run_table: arms need distinct, non-empty labels")
    if any(a.depth_sd_mm > 0 for a in arms):
        for cond in conditions:      # the target's height needs a target of finite height, checked here
            check_depth_scene(load_scene(cond), where=f"condition {cond!r}")
    steps = sorted({a.image_step_mm for a in arms if a.image_step_mm > 0})
    if steps:
        from electrolocation.twin.images import image_step_problem
        for cond in conditions:      # the refined image's step against each condition's image grid
            grid = load_scene(cond).image_grid.step_m
            for step in steps:
                problem = image_step_problem(step * 1e-3, grid, source=f"the image of condition {cond!r}")
                if problem:
                    raise UsageError(f"--image-step: {problem}")
    factors = sorted({f for a in arms for f in a.gain_factors if f != 1.0})
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    # everything a trial depends on but its key; the number of starts may grow on resume
    # (the starts are drawn in order, so the first N stay the same). Settings beyond the
    # paper's enter only when they are not the default, so older folders resume as before.
    manifest = dict(table=table, conditions=list(conditions), seed=seed, backend=backend, method=method,
                    n_particles=n_particles, paper_filter=paper_filter,
                    scenes={c: load_scene(c).to_toml() for c in conditions}, **({"ideal": True} if ideal else {}),
                    field={c: _field_metadata(load_scene(c)) for c in conditions})
    if labelled:
        # an arm's height prior enters only when it is on, so older studies resume as before
        manifest["arms"] = [{k: v for k, v in asdict(a).items()
                             if not (k in ("depth_sd_mm", "image_step_mm") and v == 0.0)}
                            for a in arms]
    else:
        defaults = dict(stop_rule="trace", stop_mm=10.0, jitter="fixed", gain_factors=(1.0,), depth_sd_mm=0.0,
                        image_step_mm=0.0)
        manifest.update({k: v for k, v in settings.items() if v != defaults[k]})
    log = TrialLog(out, resume=resume, overwrite=overwrite, manifest=manifest)
    if callable(rrd_connect):        # the run starts: now its viewers may
        try:
            rrd_connect = rrd_connect()
        except BaseException:
            log.release()
            raise
    # 1. images, in parallel, reused on resume; recorded on the workers, saved here, and
    #    shipped inside every trial's spec (a remote worker needs no shared disk)
    from electrolocation.twin.images import load_image
    img_paths, img_jobs, images = {}, {}, {}
    gain_imgs: dict[str, dict[float, object]] = {c: {} for c in conditions}
    for cond in conditions:
        p = out / "images" / f"{Path(cond).stem}.npz"
        img_paths[cond] = str(p)
        if resume and p.exists():
            images[cond] = load_image(p)
        else:
            img_jobs[f"image/{cond}"] = (cond, backend, (seed, stable_id(Path(cond).stem), 0x1A6E), None, 10, rig,
                                         ideal)
        for f in factors:
            pf = Path(gain_image_path(str(p), f))
            if resume and pf.exists():
                gain_imgs[cond][f] = load_image(pf)
            else:
                img_jobs[f"image/{cond}@{f!r}"] = (cond, backend, (seed, stable_id(Path(cond).stem), 0x1A6E,
                                                                   stable_id(f"gain {f!r}")), None, 10, rig, ideal, f)

    def keep_image(key, img):
        cond, _, factor = key[len("image/"):].partition("@")
        if factor:
            img.save(gain_image_path(img_paths[cond], float(factor)))
            gain_imgs[cond][float(factor)] = img
            return
        img.save(img_paths[cond])
        images[cond] = img

    bar = _bar(len(img_jobs), "images", progress)
    run_keyed(_record_image_job, img_jobs, executor_spec=ex_spec, on_result=keep_image,
              on_failure=log.fail, on_progress=bar.update)
    bar.close()
    bad = [f for f in log.failures if f.key.startswith("image/")]
    if bad:
        raise TableError(f"could not record the electric image for {', '.join(f.key[6:] for f in bad)}: "
                           f"{bad[0].reason}")
    # 2. trials

    running = [a.controller for a in arms]
    recorded = "min-variance" if "min-variance" in running else running[0]

    def rrd_for(cond, ctrl, si):
        if rrd_dir is not None:
            from electrolocation.lab.recording import trial_rrd_path
            return str(trial_rrd_path(rrd_dir, Path(cond).stem, ctrl, si)), None
        if si == 0 and ctrl == recorded:
            return _first_rrd_path(first_rrd, out, cond), rrd_connect
        return None, None

    all_specs = table_trial_specs(conditions, trials, seed, controllers, backend=backend,
                                  images={c: (img_paths[c], images[c]) for c in conditions}, method=method,
                                  n_particles=n_particles, paper_filter=paper_filter, rig=rig,
                                  rrd_for=rrd_for, ideal=ideal, arms=arms, gain_images=gain_imgs)
    wanted_keys = {s.key for s in all_specs}
    specs = {s.key: s for s in all_specs if s.key not in log.done}
    bar = _bar(len(specs), "trials", progress)
    recording_errors: list[str] = []

    def keep(key, record):
        error = record.pop("recording_error", None)     # not part of the trial's result
        if error is not None:
            recording_errors.append(f"{key}: {error}")
        log.write(key, record)

    with log:
        run_keyed(run_trial, specs, executor_spec=ex_spec, on_result=keep, on_failure=log.fail,
                  on_progress=bar.update)
    bar.close()
    failures = log.failures
    found = log.records()
    recs = [t for t in found if t["key"] in wanted_keys]  # a resume with fewer starts: only these
    columns = [a.label for a in arms] if labelled else list(controllers)
    if resume and not labelled:
        # a resume with other controllers adds columns: the folder's earlier controllers keep
        # their rows (the same starts, which depend on the condition and seed only)
        earlier = [t for t in found if t["key"] not in wanted_keys and t["controller"] not in columns
                   and t["condition"] in conditions and int(t["start_index"]) < trials]
        if earlier:
            from electrolocation.estimator.controllers import CONTROLLERS
            every = set(columns) | {t["controller"] for t in earlier}
            columns = [c for c in CONTROLLERS if c in every] + sorted(every - set(CONTROLLERS))
            recs += earlier
    recs.sort(key=lambda t: (list(conditions).index(t["condition"]), t["start_index"], t.get("arm", ""),
                             t["controller"]))
    by = "arm" if labelled else "controller"
    rows = table_rows(recs, controllers=columns, by=by)
    title = {"table1": "Table I: target electrolocation", "table2": "Table II: global localisation"}.get(table, table)
    paths = {"md": out / f"{table}.md", "csv": out / f"{table}.csv"}
    rules = {(a.stop_rule, float(a.stop_mm)) for a in arms}
    stop = (None if rules == {("trace", 10.0)} else stop_words(*rules.pop()) if len(rules) == 1
            else "by its configuration's stop rule")
    md = to_markdown(rows, title=f"{title} (backend {backend}, {counted(trials, 'start')} per condition and controller)",
                     table=table, stop=stop)
    if failures:
        md += (f"\n{len(failures)} trial(s) could not be run and are not counted above; "
               f"see failed.jsonl (`--resume` retries them).\n")
    paths["md"].write_text(md, encoding="utf-8")
    paths["csv"].write_text(to_csv(rows), encoding="utf-8")
    from electrolocation.lab.figures import plot_images
    from electrolocation.lab.figures_loc import plot_summary
    imgs = {}
    for c in conditions:                # each condition's image, then the ones at its other gains
        scene_c = condition_scene(c, ideal)
        imgs[Path(c).stem] = (images[c], scene_c)
        if factors:
            from electrolocation.twin.images import scene_at_gain
            for f in factors:
                imgs[f"{Path(c).stem}, gain x{f:g}"] = (gain_imgs[c][f], scene_at_gain(scene_c, scene_c.amplifier.gain * f))
    what = f"backend {backend}" + (f", profile {profile}" if profile else "")
    n_read = sorted({int(im.n_readings) for im in images.values() if im.n_readings})
    grid = sorted({round(float(im.x_m[1] - im.x_m[0]) * 1e3, 3) for im in images.values()})
    paths["images"] = plot_images(imgs, out / "images.png",
                                  title=f"{title}: the electric images ({what}; {'/'.join(f'{g:g}' for g in grid)} mm grid"
                                        + (f", {'/'.join(map(str, n_read))} readings a point" if n_read else "")
                                        + (f"; each condition at gain x1 and x{', x'.join(f'{f:g}' for f in factors)}"
                                           if factors else "") + ")")
    paths["summary"] = plot_summary(recs, out / "summary.png", controllers=columns, by=by,
                                    title=f"{title} ({what}, {counted(trials, 'start')} per condition)")
    log.release()
    return {"rows": rows, "paths": paths, "trials": recs, "failures": failures,
            "recording_errors": recording_errors, "columns": columns}


def _record_image_job(job):
    return record_condition_image(*job)


def _first_rrd_path(first_rrd, out: Path, cond: str) -> str:
    stem = Path(cond).stem
    if first_rrd is None:
        return str(out / "recordings" / f"{stem}.rrd")
    p = Path(first_rrd)
    if p.suffix == ".rrd":
        return str(p.with_name(f"{p.stem}-{stem}.rrd"))
    return str(p / f"{stem}.rrd")


class _NoBar:
    def update(self, n=1):
        pass

    def close(self):
        pass


def _bar(total, desc, progress):
    if not progress or total == 0:
        return _NoBar()
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit=desc.rstrip("s"), smoothing=0.05)


def spec_dict(spec: TrialSpec) -> dict:
    return asdict(spec)
