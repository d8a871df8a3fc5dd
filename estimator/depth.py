"""The target's height in the belief (beyond the paper; off unless asked, ``--depth-sd MM``).

An image is recorded with the target at one height. A target put back on its stand by hand sits
a millimetre or so higher or lower (the realism twin's ``placement_depth_sd``, 1 mm), and the
image's lobes grow and shrink with the distance to the sensors. A filter over x and y alone
reads the changed shape as a shifted position: on the default twin that mismatch, not the
sensor's noise, is what keeps the precise profile's error at 3-4x its Cramer-Rao bound
(docs/estimator.md, "Which imperfection costs the accuracy").

Here each particle also carries the target's height offset ``dz`` from where the image was
recorded (up positive, as the twin's placement): the filters' state gains a column, the
:class:`~electrolocation.estimator.height.Height` dimension, whose module holds the images at
several heights (:class:`DepthLayers`), the height's prior, its part of the prediction and its
resampling kernel. Every filter takes it (``make_filter(..., depth_sd_m=...)``; :func:`DepthFilter`
keeps the constructor call of before). Everything else is over x and y: the estimate, P, the
spread, the stop rules and the controllers' variances; the result reports the height's estimate
(``depth_mm``).

The Cramer-Rao bound: ``crb_mm`` stays the bound of a known height (the recorded one).
:func:`bound_with_height` is the bound on x and y when the height is unknown too, the yardstick
of this filter's three unknowns (``crb_height_mm``): the 3 x 3 information of x, y and dz, with
each reading's slope ``(d ave/dx, d ave/dy, d ave/d dz)`` from the layers and the height's
Gaussian prior ``1 / depth_sd^2``; the bound is ``sqrt`` of the trace of the x-y block of its
inverse. An unknown nuisance never lowers the bound (the x-y block of J^-1 is at least the
inverse of the x-y block of J). It is evaluated at the recorded height (dz = 0), where the
prior is centred: the loop is handed the truth's x and y (what a trial is scored against), not
its height. On an inner layer the height slope is the central difference of the two layers
around it (the blend's own slope is one-sided at a layer).
"""

from __future__ import annotations

import numpy as np

from electrolocation.estimator import crb
from electrolocation.estimator.belief import Belief
from electrolocation.estimator.height import DepthLayers, Height, layer_offsets_m, layers_of
from electrolocation.estimator.image import ElectricImage
from electrolocation.estimator.particles import ParticleFilter
from electrolocation.models.scene import Box

__all__ = ["DepthFilter", "DepthLayers", "Height", "bound_with_height", "information_with_height",
           "layer_offsets_m", "layers_of"]


def DepthFilter(image: ElectricImage, prior: Box, rng: np.random.Generator, *, depth_sd_m: float,  # noqa: N802
                **kw) -> Belief:
    """A filter whose particles also carry the target's height offset: ``depth`` (M,) [m] beside the
    (M, 2) ``particles`` (:class:`electrolocation.estimator.height.Height`). Every image it is handed
    (its own, and a gain's with gain switching) must carry :class:`DepthLayers`. ``kw``: those of
    :func:`electrolocation.estimator.particles.ParticleFilter` (``jitter=`` chooses the class). The
    classes and :func:`~electrolocation.estimator.particles.make_filter` (``depth_sd_m=``) are the
    API; this keeps the calls of before working."""
    layers_of(image)
    sd = float(depth_sd_m)
    if not (np.isfinite(sd) and sd > 0):
        raise ValueError(f"DepthFilter: depth_sd_m must be > 0, got {depth_sd_m!r}")
    return ParticleFilter(image, prior, rng, height=Height(image, sd), **kw)


def information_with_height(steps, truth_xy_m, depth_sd_m: float, dz_m: float = 0.0) -> np.ndarray:
    """(3, 3) information [1/m^2] about (x, y, dz) of the readings taken (``crb.Step``, every image
    with depth layers), at the truth (2,) and height ``dz_m``, plus the height's prior
    ``1 / depth_sd_m^2``; the x-y prior is the caller's (:func:`bound_with_height`)."""
    sd = float(depth_sd_m)
    if not (np.isfinite(sd) and sd > 0):
        raise ValueError(f"information_with_height: depth_sd_m must be > 0, got {depth_sd_m!r}")
    j = np.zeros((3, 3))
    j[2, 2] = 1.0 / sd ** 2
    t = np.asarray(truth_xy_m, float).reshape(2)
    for st in steps:
        if st.n_readings <= 0:
            continue
        layers = layers_of(st.image)
        dz = layers.dz_m
        d = float(np.clip(dz_m, *layers.range_m))
        rel = (t - np.asarray(st.carriage_xy_m, float).reshape(2))[None, :]
        node = np.flatnonzero(np.abs(dz - d) <= 1e-12)
        if len(node) and 0 < node[0] < len(dz) - 1:
            # on an inner layer: its own values, and the height slope as the central difference
            # of its neighbours (the blend's own slope is one-sided there)
            n = int(node[0])
            ave, var, gxy = (x[0] for x in layers.images[n].lookup_gradient(rel))
            lo_ave = layers.images[n - 1].lookup(rel)[0][0]
            hi_ave = layers.images[n + 1].lookup(rel)[0][0]
            g = np.array([*gxy, (hi_ave - lo_ave) / (dz[n + 1] - dz[n - 1])])
        else:
            k = int(np.clip(np.searchsorted(dz, d, side="right") - 1, 0, len(dz) - 2))
            span = float(dz[k + 1] - dz[k])
            a = (d - float(dz[k])) / span
            a0, v0, g0 = layers.images[k].lookup_gradient(rel)
            a1, v1, g1 = layers.images[k + 1].lookup_gradient(rel)
            ave, var = (1 - a) * a0[0] + a * a1[0], (1 - a) * v0[0] + a * v1[0]
            g = np.array([*((1 - a) * g0[0] + a * g1[0]), (a1[0] - a0[0]) / span])
        kappa = float(crb.censoring_factor(ave, np.sqrt(var), float(st.image.rail_v)))
        j += st.n_readings * kappa / var * np.outer(g, g)
    return j


def bound_with_height(steps, prior: Box, truth_xy_m, depth_sd_m: float, dz_m: float = 0.0) -> float:
    """The bound [m] on the x-y error with the height unknown too (module docstring): sqrt of the
    trace of the x-y block of J^-1, inf if J is singular."""
    j = information_with_height(steps, truth_xy_m, depth_sd_m, dz_m)
    j[:2, :2] += crb.prior_information(prior)
    try:
        inv = np.linalg.inv(j)
    except np.linalg.LinAlgError:
        return float("inf")
    t = float(inv[0, 0] + inv[1, 1])
    return float(np.sqrt(t)) if np.isfinite(t) and t >= 0 else float("inf")
