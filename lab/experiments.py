"""Table I and Table II runners (paper sections V-C, V-D, VI-B, VI-C).

For each condition: record the electric image with the named backend (the
paper's grid, 10 readings per point), draw the start positions uniformly in
the start box (the same starts for both controllers), and run both
controllers. A trial is a pure function of its :class:`~electrolocation.lab.trial.TrialSpec`
(:func:`electrolocation.lab.trial.run_spec`), so trials can run in any ``concurrent.futures.Executor``;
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

import fcntl
import json
import os
import zlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from electrolocation.estimator.backend import UsageError
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.controllers import CONTROLLERS
from electrolocation.lab.backends import survey
from electrolocation.lab.executors import ExecutorSpec, run_keyed
from electrolocation.lab.figures import plot_images
from electrolocation.lab.figures_loc import plot_summary
from electrolocation.lab.outputs import json_text
from electrolocation.lab.recording import trial_rrd_path
from electrolocation.lab.stats import (
    CONTROLLER_ORDER, RULE_OF_SETTINGS, counted, rule_in_force, table_rows, to_csv, to_markdown,
)
from electrolocation.lab.trial import TrialSpec, condition_scene, gain_image_path, run_spec
from electrolocation.models.scene import load_scene
from electrolocation.twin.field import field_metadata
from electrolocation.twin.images import image_step_problem, load_image, scene_at_gain

TABLE1_CONDITIONS = ("small-steel-fresh", "small-delrin-fresh", "large-steel-fresh", "large-delrin-fresh",
                     "small-steel-salt", "small-delrin-salt", "large-steel-salt", "large-delrin-salt")
TABLE2_CONDITIONS = ("global-six-cylinders",)


class TableError(RuntimeError):
    """A table run could not go on (an electric image could not be recorded)."""


@dataclass(frozen=True)
class Arm:
    """A labelled estimator configuration for a table run (``run_table(arms=...)``): its trials
    are keyed ``LABEL/condition/start/controller`` and its column is the label."""

    label: str
    config: EstimatorConfig

    def __post_init__(self):
        if "/" in self.label:
            raise ValueError(f"Arm {self.label!r}: a label cannot hold '/'")


def check_depth_scene(scene, *, where: str = "") -> None:
    """UsageError unless the target's height can go in the belief for ``scene``: a target scene
    whose target (its first object) has a finite height."""
    what = where or f"scene {scene.name!r}"
    if scene.task != "target":
        raise UsageError(f"the target's height in the belief (depth_sd_mm): {what} is a map (task 'map'), "
                         f"which has no one target to raise or lower")
    if scene.objects and scene.objects[0].shape == "cylinder":
        raise UsageError(f"the target's height in the belief (depth_sd_mm): {what}'s target is a vertical "
                         f"cylinder, which spans the water")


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
    return field_metadata(scene)


INFORMATIONAL = ("field",)      # run.json keys derived from others (the scenes' field models)


def _differing(old: dict, new: dict) -> list[str]:
    """The keys whose values differ, a config's (a dict value: ``estimator``) by its own keys
    (``estimator.stop_spread_mm``)."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict) and k not in ("scenes", "field"):
            out += [f"{k}.{j}" for j in sorted(set(a) | set(b)) if a.get(j) != b.get(j)]
        elif a != b:
            out.append(k)
    return out


def _change(old: dict, new: dict, key: str) -> str:
    def get(d):
        for part in key.split("."):
            d = d.get(part) if isinstance(d, dict) else None
        return d
    if key in ("scenes", "field"):
        return f"{key} differ"
    return f"{key}: {get(old)!r} -> {get(new)!r}"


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
            diff = [k for k in _differing(old, manifest) if not (k in INFORMATIONAL and k not in old)]
            if diff:
                self._lock.close()
                raise UsageError(f"{path.parent}: --resume with other settings than the run it would continue "
                                 f"({'; '.join(_change(old, manifest, k) for k in diff)}); use the same ones, "
                                 f"or another --out")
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


def table_trial_specs(conditions, trials: int, seed: int, arms, *, backend: str, images: dict,
                      rig: str | None = None, rrd_for=None, gain_images=None, ideal: bool = False) -> list[TrialSpec]:
    """Every trial of a table, in order: for each condition, ``trials`` starts (:func:`starts_for`),
    each run by every :class:`Arm` (unlabelled: one column per controller). ``images``: condition ->
    (image path, ElectricImage) shipped in the specs; ``gain_images``: condition -> {gain factor:
    ElectricImage} for the configs that switch gains; ``rrd_for(condition, controller, start_index)``
    -> (rrd path, viewer URL) or (None, None), the trial's recording."""
    out = []
    for cond in conditions:
        scene = condition_scene(cond, ideal)
        cid = stable_id(Path(cond).stem)
        image_path, image = images[cond]
        for si, st in enumerate(starts_for(cid, scene, trials, seed)):
            for arm in arms:
                cfg = arm.config
                rrd, connect = rrd_for(cond, cfg.controller, si) if rrd_for is not None and not arm.label else (None, None)
                extra = tuple(gain_images[cond][f] for f in cfg.gain_factors[1:]) if cfg.switching else ()
                out.append(TrialSpec(cond, si, (float(st[0] * 1e3), float(st[1] * 1e3)),
                                     (seed, cid, si, stable_id(cfg.controller)), backend, cfg, image_path, rrd, connect,
                                     scene_obj=scene, image_obj=image, rig=rig, ideal=ideal,
                                     key_prefix=f"{arm.label}/" if arm.label else "", gain_images=extra,
                                     arm=arm.label))
    return out


def run_table(conditions, out_dir, *, configs=None, arms=None, table: str = "table1", trials: int = 50,
              workers: int = 1, resume: bool = False, overwrite: bool = False, backend: str = "twin", seed: int = 0,
              executor_spec=None, progress: bool = True, rrd_dir=None, first_rrd=None, rrd_connect=None,
              rig: str | None = None, ideal: bool = False, profile: str | None = None) -> dict:
    """Run a table's trials and write its files; returns {'rows', 'paths', 'trials', 'failures',
    'recording_errors', 'columns'} (recording errors: recordings that could not be completed, one line each).

    ``configs``: the estimator configurations compared, one column each, named by its controller
    (they may differ in nothing else; default the paper's two controllers); or ``arms`` (a list of
    :class:`Arm`), labelled configurations side by side, each column its label. ``profile``, the
    profile's name, only titles the figures.

    ``executor_spec``: an :class:`electrolocation.lab.executors.ExecutorSpec` (local processes or a
    Dask cluster); default ``workers`` local processes. Recordings: every trial into
    ``rrd_dir`` if given; otherwise the first trial of each condition (start 0, min-variance, or
    the first controller where min-variance does not run) into ``first_rrd`` (a folder, or a FILE.rrd stem suffixed with the
    condition; default ``OUT/recordings``), and streamed to ``rrd_connect`` if set (a URL, or a function
    that returns one, called once the run's checks have passed: a viewer to spawn, a page to serve).
    """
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
    labelled = arms is not None
    if arms is None:
        configs = list(configs or [EstimatorConfig(controller=c) for c in CONTROLLER_ORDER])
        shared = {replace(c, controller=configs[0].controller) for c in configs}
        if len(shared) != 1 or len({c.controller for c in configs}) != len(configs):
            raise UsageError("run_table: unlabelled configs are one per controller and differ in nothing else; "
                             "give labelled arms")
        arms = [Arm("", c) for c in configs]
    else:
        arms = list(arms)
        if not arms or len({a.label for a in arms}) != len(arms) or not all(a.label for a in arms):
            raise UsageError("run_table: arms need distinct, non-empty labels")
    if any(a.config.depth_sd_mm > 0 for a in arms):
        for cond in conditions:      # the target's height needs a target of finite height, checked here
            check_depth_scene(load_scene(cond), where=f"condition {cond!r}")
    steps = sorted({a.config.image_step_mm for a in arms if a.config.image_step_mm > 0})
    for cond in conditions if steps else ():   # the refined image's step against each condition's image grid
        grid = load_scene(cond).image_grid.step_m
        for step in steps:
            problem = image_step_problem(step * 1e-3, grid, source=f"the image of condition {cond!r}")
            if problem:
                raise UsageError(f"image_step_mm: {problem}")
    factors = sorted({f for a in arms for f in a.config.gain_factors if f != 1.0})
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    # everything a trial depends on but its key; the number of starts may grow on resume
    # (the starts are drawn in order, so the first N stay the same). Settings beyond the
    # paper's enter only when they are not the default, so older folders resume as before.
    manifest = dict(table=table, conditions=list(conditions), seed=seed, backend=backend,
                    scenes={c: load_scene(c).to_toml() for c in conditions}, **({"ideal": True} if ideal else {}),
                    field={c: _field_metadata(load_scene(c)) for c in conditions})
    if labelled:
        manifest["arms"] = [{"label": a.label, **a.config.to_dict()} for a in arms]
    else:                            # the config as written; the controllers are the columns (a resume may add some)
        manifest["estimator"] = {k: v for k, v in arms[0].config.to_dict().items() if k != "controller"}
    log = TrialLog(out, resume=resume, overwrite=overwrite, manifest=manifest)
    if callable(rrd_connect):        # the run starts: now its viewers may
        try:
            rrd_connect = rrd_connect()
        except BaseException:
            log.release()
            raise
    # 1. images, in parallel, reused on resume; recorded on the workers, saved here, and
    #    shipped inside every trial's spec (a remote worker needs no shared disk)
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

    running = [a.config.controller for a in arms]
    recorded = "min-variance" if "min-variance" in running else running[0]

    def rrd_for(cond, ctrl, si):
        if rrd_dir is not None:
            return str(trial_rrd_path(rrd_dir, Path(cond).stem, ctrl, si)), None
        if si == 0 and ctrl == recorded:
            return _first_rrd_path(first_rrd, out, cond), rrd_connect
        return None, None

    all_specs = table_trial_specs(conditions, trials, seed, arms, backend=backend,
                                  images={c: (img_paths[c], images[c]) for c in conditions}, rig=rig,
                                  rrd_for=rrd_for, ideal=ideal, gain_images=gain_imgs)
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
        run_keyed(run_spec, specs, executor_spec=ex_spec, on_result=keep, on_failure=log.fail,
                  on_progress=bar.update)
    bar.close()
    failures = log.failures
    found = log.records()
    recs = [t for t in found if t["key"] in wanted_keys]  # a resume with fewer starts: only these
    columns = [a.label if labelled else a.config.controller for a in arms]
    if resume and not labelled:
        # a resume with other controllers adds columns: the folder's earlier controllers keep
        # their rows (the same starts, which depend on the condition and seed only)
        earlier = [t for t in found if t["key"] not in wanted_keys and t["controller"] not in columns
                   and t["condition"] in conditions and int(t["start_index"]) < trials]
        if earlier:
            every = set(columns) | {t["controller"] for t in earlier}
            columns = [c for c in CONTROLLERS if c in every] + sorted(every - set(CONTROLLERS))
            recs += earlier
    recs.sort(key=lambda t: (list(conditions).index(t["condition"]), t["start_index"], t.get("arm", ""),
                             t["controller"]))
    by = "arm" if labelled else "controller"
    rows = table_rows(recs, controllers=columns, by=by)
    title = {"table1": "Table I: target electrolocation", "table2": "Table II: global localisation"}.get(table, table)
    paths = {"md": out / f"{table}.md", "csv": out / f"{table}.csv"}
    rules = {(a.config.stop_rule, a.config.stop_spread_mm, a.config.max_steps, a.config.fail_error_mm) for a in arms}
    rule = rule_in_force(arms[0].config) if len(rules) == 1 else RULE_OF_SETTINGS
    md = to_markdown(rows, title=f"{title} (backend {backend}, {counted(trials, 'start')} per condition and controller)",
                     table=table, rule=rule)
    if failures:
        md += (f"\n{len(failures)} trial(s) could not be run and are not counted above; "
               f"see failed.jsonl (`--resume` retries them).\n")
    paths["md"].write_text(md, encoding="utf-8")
    paths["csv"].write_text(to_csv(rows), encoding="utf-8")
    imgs = {}
    for c in conditions:                # each condition's image, then the ones at its other gains
        scene_c = condition_scene(c, ideal)
        imgs[Path(c).stem] = (images[c], scene_c)
        if factors:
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
    return tqdm(total=total, desc=desc, unit=desc.rstrip("s"), smoothing=0.05)


def spec_dict(spec: TrialSpec) -> dict:
    return asdict(spec)
