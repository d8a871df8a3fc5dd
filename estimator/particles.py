"""The particle filters of paper section IV, and how to build one: belief over the truth position.

Particles are candidate truth positions in the tank frame (the target, or for a map scene the map
origin); with the carriage at ``c`` particle ``p`` predicts the reading ``ave(p - c)`` with variance
``var(p - c)`` (the electric image). The prior is M particles uniform over the scene's prior box;
there is no motion model (the gantry is precise, paper IV), so particles do not move between steps.

Three filters, each a class over one likelihood module (:mod:`electrolocation.estimator.likelihood`:
the censored Gaussian likelihood, the clutter-or-Gaussian choice, the misfit test, the weighted
covariance) and one base (:class:`electrolocation.estimator.belief.Belief`: the cloud, the moments,
the roulette wheel, the image's prediction):

=====================  ==========  ========================================================
class                  ``kind``    what it is
=====================  ==========  ========================================================
:class:`PaperFilter`   "fixed"     the paper's: importance resampling and 1 mm jitter, with
                                   kernel smoothing, misfit tempering and a depletion guard
                                   (``smooth``, ``temper_sigma``, ``ess_min_frac``; all three
                                   off is the paper's plain update); ``compiled=True`` runs
                                   its whole step on compiled loops
:class:`AdaptiveFilter` "adaptive" the same update, Liu and West's shrinking kernel instead of
                                   the fixed jitter (:mod:`~electrolocation.estimator.importance`)
:class:`MoveFilter`    "move"      resample-move: tempering stages and Metropolis-Hastings
                                   moves on the posterior of every reading
                                   (:mod:`~electrolocation.estimator.move`)
=====================  ==========  ========================================================

The state is x, y, or with ``depth_sd_m > 0`` x, y and the target's height offset (a
:class:`~electrolocation.estimator.height.Height` dimension, which needs an image with depth
layers): any filter takes it. Any update can weigh its readings with another image than the
filter's own (``image=``): gain switching hands in the image of the gain a reading was taken at.

New code builds a filter with :func:`make_filter` (or a class directly). :func:`ParticleFilter`
and :func:`electrolocation.estimator.depth.DepthFilter` keep the constructor calls of before
(``jitter=`` choosing the class); they are functions that return one of the classes.
"""

from __future__ import annotations

import numpy as np

from electrolocation.estimator.belief import RESAMPLERS, Belief, UpdateInfo
from electrolocation.estimator.height import Height
from electrolocation.estimator.identity import Identity
from electrolocation.estimator.identity_yaw import make_identity
from electrolocation.estimator.image import ElectricImage
from electrolocation.estimator.importance import AdaptiveFilter, ImportanceFilter, PaperFilter
from electrolocation.estimator.likelihood import RAIL_TOL_V, log_likelihood
from electrolocation.estimator.move import MoveFilter
from electrolocation.models.scene import Box

__all__ = ["FILTERS", "JITTERS", "RAIL_TOL_V", "RESAMPLERS", "AdaptiveFilter", "Belief", "ImportanceFilter",
           "MoveFilter", "PaperFilter", "ParticleFilter", "UpdateInfo", "log_likelihood", "make_filter"]

# a filter's name (LoopConfig.jitter's vocabulary) -> its class
FILTERS: dict[str, type[Belief]] = {"fixed": PaperFilter, "adaptive": AdaptiveFilter, "move": MoveFilter}
JITTERS = tuple(FILTERS)


def make_filter(image: ElectricImage, prior: Box, rng: np.random.Generator, *, kind: str = "fixed",
                depth_sd_m: float = 0.0, identify: bool = False, **settings) -> Belief:
    """The filter ``kind`` (a key of :data:`FILTERS`) with M particles drawn from ``prior`` by ``rng``:
    over x and y, or with ``depth_sd_m > 0`` also over the target's height (prior sd ``depth_sd_m``
    [m]; ``image`` must carry depth layers), and with ``identify`` over the target's diameter and
    material class (:mod:`~electrolocation.estimator.identity`; ``image`` must carry property
    layers). ``settings`` are the class's keywords (``n_particles``,
    ``resampler``, ``clutter``, ``compiled``; ``jitter_m``, ``smooth``, ``temper_sigma``,
    ``ess_min_frac`` for the importance filters; ``n_moves`` for resample-move): a keyword the
    class does not take is a TypeError."""
    if kind not in FILTERS:
        raise ValueError(f"make_filter: kind must be one of {JITTERS}, got {kind!r}")
    if not (np.isfinite(depth_sd_m) and depth_sd_m >= 0):
        raise ValueError(f"make_filter: depth_sd_m must be >= 0 (0: no height), got {depth_sd_m!r}")
    identity = make_identity(image) if identify else None
    if identity is not None and getattr(identity, "has_height", False) != (depth_sd_m > 0):
        raise ValueError(f"make_filter: the image's property layers {'run' if identity.has_height else 'do not run'} "
                         f"over the target's height, but the belief {'has a' if depth_sd_m > 0 else 'has no'} height "
                         f"(depth_sd_m {depth_sd_m:g}): build the layers with the height's prior "
                         f"(electrolocation.twin.identify_images.with_property_layers(depth_sd_m=...))")
    height = Height(image, depth_sd_m) if depth_sd_m > 0 else None
    return FILTERS[kind](image, prior, rng, height=height, identity=identity, **settings)


def ParticleFilter(image: ElectricImage, prior: Box, rng: np.random.Generator, *, n_particles: int = 2500,  # noqa: N802
                   jitter_m: float = 1e-3, resampler: str = "multinomial", temper_sigma: float | None = 3.0,
                   smooth: bool = True, ess_min_frac: float = 0.02, jitter: str = "fixed", clutter=None,
                   n_moves: int = 3, compiled: bool = False, height: Height | None = None,
                   identity: Identity | None = None) -> Belief:
    """The filter ``jitter`` names, built from the keywords every filter used to share: a
    :class:`PaperFilter` ("fixed"), an :class:`AdaptiveFilter` or a :class:`MoveFilter` ("move").
    The classes (and :func:`make_filter`) are the API; this keeps the calls of before working.
    Resample-move takes none of ``jitter_m``, ``smooth``, ``temper_sigma`` and ``ess_min_frac``, and
    the importance filters no ``n_moves``: they are checked and left out, as before; the adaptive
    filter has no compiled path, and ``compiled`` is left out for it."""
    if n_particles < 2:
        raise ValueError(f"ParticleFilter: n_particles must be >= 2, got {n_particles}")
    if resampler not in RESAMPLERS:
        raise ValueError(f"ParticleFilter: resampler must be one of {RESAMPLERS}, got {resampler!r}")
    if not (jitter_m >= 0):
        raise ValueError(f"ParticleFilter: jitter_m must be >= 0, got {jitter_m!r}")
    if jitter not in FILTERS:
        raise ValueError(f"ParticleFilter: jitter must be one of {JITTERS}, got {jitter!r}")
    if int(n_moves) < 1:
        raise ValueError(f"ParticleFilter: n_moves must be >= 1, got {n_moves!r}")
    common = dict(n_particles=n_particles, resampler=resampler, clutter=clutter, compiled=compiled, height=height)
    if identity is not None:             # only when asked: a filter class of before needs no new keyword
        common["identity"] = identity
    if jitter == "move":
        return MoveFilter(image, prior, rng, n_moves=n_moves, **common)
    return FILTERS[jitter](image, prior, rng, jitter_m=jitter_m, temper_sigma=temper_sigma, smooth=smooth,
                           ess_min_frac=ess_min_frac, **common)
