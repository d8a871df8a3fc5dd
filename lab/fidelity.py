"""The fidelity study's pieces (``bench/fidelity_study.py`` runs them; ``docs/fidelity.md`` shows them).

* :func:`failure_kind` / :func:`kind_counts`: a trial's outcome in the paper's words (VI-B): a
  success, a run that did not stop within 35 steps ("out of steps", the paper's "robot getting
  lost"), or one that stopped more than 15 mm off ("wrong stop").
* :data:`SENSITIVITY` and :func:`sensitivity_levels`: each imperfection's magnitude at zero, at its
  default and at the top of its plausible range, in the scene file's units. The defaults are read
  from :class:`electrolocation.models.scene.Imperfections`; the tops are the upper ends of the ranges
  stated in that class's comments (each with its physical source there).
* :func:`sweep_text`: a sweep file (``lab.sweep_spec``) for one panel of the sensitivity figure,
  run by ``lab.sweep.run_sweep``.
* :func:`reliable_stats`: where a recorded image reads reliably (|ave| > k sigma) against the
  paper's "within roughly 45 mm" (VI-B).
* :func:`run_prior_trial`: one trial with a particle prior other than the scene's workspace.
* :func:`binomial_sd`, :func:`wilson_interval`: the uncertainty of a failure count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from electrolocation.estimator.controllers import make_controller
from electrolocation.estimator.loop import localise
from electrolocation.lab.backends import build_backend, streams, truth_of
from electrolocation.models.scene import IMPERFECTION_KEYS, Box, Imperfections

# The paper's stated figures (Table I text, VI-B and VII), large Delrin sphere in fresh water.
PAPER = {
    "rw_failures": 15, "mv_failures": 1, "n": 50,
    "steps": "about 10", "mean_error": "2-3 mm", "median_error": "about 3 % of the diameter (1.1 mm)",
    "reliable_radius_mm": 45, "reliable_share_of_starts": 0.53,
}
# The pattern the study checks the twin against (issue: the paper's Table I pattern).
PATTERN = {"rw_min_failure_rate": 0.20, "mv_max_failure_rate": 0.05, "median_steps": (6, 12)}

KINDS = ("success", "out of steps", "wrong stop", "aborted")


def failure_kind(rec: dict) -> str:
    """'success', 'out of steps' (no stop within the step budget), 'wrong stop' (stopped, but more than
    15 mm off) or 'aborted' (the backend failed mid-run) for a trial record (``TrialResult.to_json``)."""
    if rec.get("aborted"):
        return "aborted"
    if rec["success"]:
        return "success"
    return "wrong stop" if rec["stopped"] else "out of steps"


def kind_counts(recs) -> dict:
    """{'n', 'success', 'out of steps', 'wrong stop', 'aborted', 'failures'} over trial records."""
    out = {k: 0 for k in KINDS}
    for r in recs:
        out[failure_kind(r)] += 1
    out["n"] = sum(out[k] for k in KINDS)
    out["failures"] = out["n"] - out["success"]
    return out


def binomial_sd(k: int, n: int) -> float:
    """Standard deviation of a rate k/n (binomial, at the observed rate)."""
    if n <= 0:
        return math.nan
    if not 0 <= k <= n:
        raise ValueError(f"binomial_sd: need 0 <= k <= n, got k={k}, n={n}")
    return rate_sd(k / n, n)


def rate_sd(p: float, n: int) -> float:
    """Standard deviation of an observed rate over n trials when the true rate is p."""
    return math.sqrt(p * (1 - p) / n)


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a rate k/n (95 % by default); sound at k = 0 and k = n."""
    if n <= 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


# --------------------------------------------------------------------------- sensitivity levels

# Top of each plausible range, scene-file units, as models/scene.py's Imperfections comments state
# them. conductivity_temp_coeff_per_c is left out of the figure: its range (1.8-2.2 %/degC) only
# scales the temperature drift's effect by +/-10 %, and that drift has its own panel.
SENSITIVITY = {
    "sensor_misalignment_um": 25.0,            # |m| <= ~25 um (nulling against the noise)
    "baseline_offset_sd_uv": 5.0,              # 0-5 uV
    "baseline_drift_uv_per_sqrt_min": 2.0,     # 0-2 uV/sqrt(min)
    "temperature_drift_c_per_sqrt_min": 0.05,  # 0-0.05 degC/sqrt(min)
    "placement_sd_mm": 5.0,                    # 0-5 mm
    "placement_depth_sd_mm": 3.0,              # 0-3 mm
    "backlash_mm": 0.2,                        # 0.02 (preloaded nut) - 0.2 mm (plain nut)
    "lead_error_um_per_300mm": 200.0,          # 0-200 um/300 mm
    "screw_wobble_um": 25.0,                   # 0-25 um
    "motor_interference_uv_per_a": 20.0,       # 0-20 uV/A
}


def default_level(key: str) -> float:
    """An imperfection's default in the scene file's units (from Imperfections())."""
    field, scale = IMPERFECTION_KEYS[key]
    return float(getattr(Imperfections(), field)) / scale


def sensitivity_levels(key: str) -> tuple[float, float, float]:
    """(0, default, top of the plausible range) for an [imperfections] key, scene-file units."""
    if key not in SENSITIVITY:
        raise KeyError(f"no plausible range for imperfections.{key}; expected one of {sorted(SENSITIVITY)}")
    d, top = default_level(key), SENSITIVITY[key]
    if not 0 < d <= top:
        raise ValueError(f"imperfections.{key}: default {d:g} is not inside (0, {top:g}]")
    return (0.0, round(d, 12), top)


def sweep_text(name: str, grid: dict, *, trials: int, controllers, backend: str = "model",
               scene: str = "large-delrin-fresh", seed: int = 0, image: str = "record") -> str:
    """A sweep file over ``grid`` ({'imperfections.KEY': [values]}; empty: the scene as it is)."""
    lines = ["[sweep]", f'name = "{name}"', f'scene = "{scene}"',
             "controllers = [" + ", ".join(f'"{c}"' for c in controllers) + "]",
             "particles = [2500]", f"trials = {int(trials)}", f"seeds = [{int(seed)}]",
             f'backend = "{backend}"', f'image = "{image}"', "image_readings = 10", "", "[grid]"]
    for k, vals in grid.items():
        lines.append(f'"{k}" = [' + ", ".join(repr(float(v)) for v in vals) + "]")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- reliable region

@dataclass(frozen=True)
class Reliable:
    n_box: int                 # image cells inside the start box
    share_box: float           # of those, the share that reads reliably
    share_inside: float        # of the cells within the radius, the share that reads reliably
    share_beyond: float        # of the reliable cells, the share beyond the radius
    max_radius_mm: float       # the farthest reliable cell
    disc_share_of_box: float   # the radius's disc as a share of the start box (the paper's 53 %)


def reliable_mask(image, k: float = 3.0) -> np.ndarray:
    """Cells whose mean is more than k standard deviations from zero (|ave| > k sqrt(var))."""
    return np.abs(image.ave_v) > k * np.sqrt(image.var_v)


def reliable_stats(image, *, box_half_m: float = 0.055, radius_m: float = 0.045, k: float = 3.0) -> Reliable:
    """Where ``image`` reads reliably, over its cells inside the square start box (|x|, |y| <=
    box_half_m in the sensor frame; the cells are a regular grid, so counts are areas)."""
    X, Y = np.meshgrid(image.x_m, image.y_m, indexing="ij")
    tol = 1e-9
    in_box = (np.abs(X) <= box_half_m + tol) & (np.abs(Y) <= box_half_m + tol)
    r = np.hypot(X, Y)
    rel = reliable_mask(image, k) & in_box
    inside = in_box & (r < radius_m)
    n_rel = int(rel.sum())
    return Reliable(
        n_box=int(in_box.sum()),
        share_box=n_rel / max(int(in_box.sum()), 1),
        share_inside=float((rel & inside).sum()) / max(int(inside.sum()), 1),
        share_beyond=float((rel & ~inside).sum()) / n_rel if n_rel else math.nan,
        max_radius_mm=float(r[rel].max() * 1e3) if n_rel else math.nan,
        disc_share_of_box=math.pi * radius_m ** 2 / (2 * box_half_m) ** 2)


# --------------------------------------------------------------------------- prior width

@dataclass(frozen=True)
class PriorJob:
    key: str
    scene: object
    image: object
    controller: str
    start_index: int
    start_mm: tuple[float, float]
    half_width_mm: float
    seed: tuple[int, ...]
    backend: str = "model"


def run_prior_trial(job: PriorJob) -> dict:
    """One trial whose particles start uniform in +/-half_width_mm around the workspace centre
    (the scene's prior is its workspace; the paper does not state its own)."""
    _, backend_rng, rng = streams(np.random.SeedSequence(list(job.seed)))
    start = np.array(job.start_mm) * 1e-3
    backend = build_backend(job.backend, job.scene, backend_rng, start_xy_m=start)
    try:
        backend.move_to(start)
        cx = 0.5 * (job.scene.workspace.x_min_m + job.scene.workspace.x_max_m)
        cy = 0.5 * (job.scene.workspace.y_min_m + job.scene.workspace.y_max_m)
        h = job.half_width_mm * 1e-3
        res = localise(backend, job.image, Box(cx - h, cx + h, cy - h, cy + h), make_controller(job.controller),
                       rng, truth_xy_m=truth_of(backend, job.scene), scene=job.scene)
    finally:
        backend.close()
    rec = res.to_json()
    rec.update(key=job.key, controller=job.controller, start_index=job.start_index, start_mm=list(job.start_mm),
               half_width_mm=job.half_width_mm, seed=list(job.seed), condition=job.scene.name)
    return rec
