"""The backends the command line and the experiments can run on, by name, and the seeds' streams.

``BACKENDS`` maps each ``--backend`` name to ``"module:factory"``; a factory is
``factory(scene, args, rng) -> Backend`` (``args`` a namespace with ``limits``, ``start``,
``noise_free``, ``rig``). They are imported lazily, so a command pulls in only what it needs
(mujoco for the twin, pyserial for the rig).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from dataclasses import replace

import numpy as np

from electrolocation.estimator.backend import UsageError
from electrolocation.estimator.survey import record_image
from electrolocation.lab.outputs import json_text
from electrolocation.twin.field import field_metadata

BACKENDS = {
    "twin": "electrolocation.twin.backend:backend_from_args",
    "model": "electrolocation.twin.model_backend:backend_from_args",
    "rig": "electrolocation.hardware.rig:backend_from_args",
}


class BackendUnavailable(UsageError):
    """The backend asked for cannot be built here (its package is missing)."""


def make_backend(name: str, scene, args, rng):
    """Build the backend called ``name`` for ``scene`` (see BACKENDS)."""
    try:
        target = BACKENDS[name]
    except KeyError:
        raise UsageError(f"unknown backend {name!r}; choose from {', '.join(BACKENDS)}") from None
    if name == "rig" and not getattr(args, "rig", None):
        raise UsageError("--backend rig needs --rig RIG.toml (start from hardware/rig.example.toml)")
    mod, _, attr = target.partition(":")
    return getattr(importlib.import_module(mod), attr)(scene, args, rng)


def streams(seed) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """Three independent generators from one seed: (image survey, backend noise, estimator).

    The backend's noise has its own stream so that a backend elsewhere (the virtual
    rig's twin, started with the same ``--seed``) draws exactly what a local one would.
    """
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return tuple(np.random.default_rng(c) for c in ss.spawn(3))


def backend_stream(seed) -> np.random.Generator:
    """The backend-noise generator of :func:`streams` (for a backend served elsewhere)."""
    return streams(seed)[1]


def build_backend(name: str, scene, rng, *, limits=None, start_xy_m=None, rig=None, place_target: bool = True):
    """The backend registered as ``name`` (BACKENDS), with a clear error if it cannot be built here.

    ``place_target``: the target is put back by hand for this run, off where the image was
    recorded, by the scene's placement error (twin.realism); an image survey defines the
    image's frame, so it is not.
    """
    args = argparse.Namespace(backend=name, rig=rig, limits=limits, noise_free=False, place_target=place_target,
                              start=None if start_xy_m is None else np.asarray(start_xy_m, float))
    try:
        return make_backend(name, scene, args, rng)
    except ModuleNotFoundError as exc:
        raise BackendUnavailable(f"backend {name!r} is not available here ({BACKENDS.get(name)}: {exc}); "
                                 f"try --backend model") from None


def survey(backend_name: str, scene, rng, *, n_readings: int = 10, rig=None, progress: bool = False,
           gain: float | None = None):
    """Record ``scene``'s electric image with a fresh backend of that name over its survey box.
    ``gain``: set the amplifier to this total gain first (``backend.set_gain``; on the rig, the
    board's GAIN command), for an image at another gain than the backend starts with."""
    if progress:                     # the bar's first line: how long it will take
        line = survey_plan(scene, n_readings=n_readings, simulated=backend_name != "rig")[0][0]
        print(f"electrolocate: {line}", file=sys.stderr, flush=True)
    b = build_backend(backend_name, scene, rng, limits=scene.survey_box, rig=rig, place_target=False)
    try:
        if gain is not None:
            b.set_gain(gain)
        image = record_image(b, scene, n_readings=n_readings, rng=rng, progress=progress)
    finally:
        b.close()
    made = {"made_by": f"recorded on the {backend_name} backend"}
    if getattr(b, "simulated", True):
        made["field"] = field_metadata(scene)
    return replace(image, meta_json=json_text(made))


def truth_of(backend, scene) -> np.ndarray:
    """What a run is scored against: a simulated backend's own truth (the target as placed for
    this run, twin.realism), else the placement the scene states (a real rig)."""
    own = getattr(backend, "truth_xy_m", None) if getattr(backend, "simulated", True) else None
    return np.asarray(scene.truth_xy_m if own is None else own, float)


def rig_draw(backend) -> dict | None:
    """The run's draw of the scene's imperfections (placement, temperature, baseline), if any."""
    rig = getattr(backend, "rig", None)
    describe = getattr(rig, "describe", None)
    return describe() if callable(describe) and getattr(rig, "active", False) else None


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 2 * 3600:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def survey_plan(scene, *, step_m: float | None = None, n_readings: int = 10,
                simulated: bool = False) -> tuple[list[str], float]:
    """What a survey of ``scene``'s image grid will do, said before it starts: (lines, step used [m]).

    The first line is the survey's size and its time: points x readings x the time a reading
    takes (the amplifier's measurement window, 7 low-pass time constants; a rig takes that per
    reading, and a move to each point besides; ``simulated``: the twin or the model, which
    simulate the same and compute faster, and say so).
    A second line, only when the step asked for does not divide the grid's width, says the step
    used: the grid always runs from edge to edge, +/- the half-width, in equal steps."""
    grid = scene.image_grid if step_m is None else replace(scene.image_grid, step_m=float(step_m))
    ax = grid.axis_m()
    used = float(ax[1] - ax[0])
    n = len(ax) ** 2
    window = scene.amplifier.window_s
    lines = [f"survey of {scene.name}: {n:,} points ({len(ax)} x {len(ax)}, {used * 1e3:.4g} mm apart) x "
             f"{n_readings} readings x {window * 1e3:.3g} ms a reading = {_duration(n * n_readings * window)} of "
             f"readings on a rig, plus a move to each point"
             + ("; simulated here, and computed faster (the progress bar estimates the computation)"
                if simulated else "")]
    if step_m is not None and abs(used - step_m) > 1e-9 * step_m:
        width = 2 * grid.half_width_m * 1e3
        lines.append(f"note: --step-mm {step_m * 1e3:g} does not divide the grid's width, {width:g} mm "
                     f"(+/-{width / 2:g} mm): the grid is {len(ax)} points {used * 1e3:.4g} mm apart, the step "
                     f"nearest {step_m * 1e3:g} mm that spans it edge to edge")
    return lines, used
