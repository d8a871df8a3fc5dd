"""The target's height in the belief (beyond the paper; off unless asked, ``--depth-sd MM``).

An image is recorded with the target at one height. A target put back on its stand by hand sits
a millimetre or so higher or lower (the realism twin's ``placement_depth_sd``, 1 mm), and the
image's lobes grow and shrink with the distance to the sensors. A filter over x and y alone
reads the changed shape as a shifted position: on the default twin that mismatch, not the
sensor's noise, is what keeps the precise profile's error at 3-4x its Cramer-Rao bound
(docs/estimator.md, "Which imperfection costs the accuracy").

Here each particle also carries the target's height offset ``dz`` from where the image was
recorded (up positive, as the twin's placement):

* **Images at several heights** (:class:`DepthLayers`, attached to the image as its
  ``depth_layers``): the image at offsets ``dz_k``, interpolated linearly in ``dz`` between the
  two layers around each particle. The physics layer builds them
  (``electrolocation.twin.images.with_depth_layers``): the recorded image plus the field model's
  change of the reading with the target's height, so the recording's own features are kept.
* **Prior**: ``dz ~ N(0, depth_sd)``, clipped to the layers' range (+/- 3 sd, cut where the
  target would touch the electrodes or the floor). ``depth_sd`` is
  how well the user knows the target's height: for a target put back by hand, the placement's
  spread.
* **Prediction**: the blend of the two layers' ave and var. With kernel smoothing a particle
  also stands for a neighbourhood in height, so its variance gains ``(d ave / d dz)^2 h_z^2``,
  with ``h_z`` the height kernel below.
* **Resampling**: the heights go with their particles (the same indices), then get Liu and
  West's kernel for a static parameter in one dimension: shrunk toward the weighted mean by
  ``sqrt(1 - h^2)`` and jittered by ``h`` times the weighted sd, ``h = M^(-1/5)`` (Silverman's
  bandwidth in 1-D), which keeps the heights' mean and variance. The x and y resampling is the
  filter's own (fixed or adaptive jitter), and draws its random numbers first.
* **Everything else is over x and y**: the estimate, P, the spread, the stop rules and the
  controllers' variances. The height is a nuisance parameter; the result reports its estimate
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

from dataclasses import dataclass

import numpy as np

from electrolocation.estimator import crb
from electrolocation.estimator.image import ElectricImage, ImageError
from electrolocation.estimator.particles import ParticleFilter
from electrolocation.models.scene import Box

# the layers span +/- DEPTH_LAYER_SDS prior sd (cut where the target would leave the water or touch
# the electrodes) in steps of one sd, at most DEPTH_LAYER_MAX_STEP_M: 7 layers at sd <= 1 mm
DEPTH_LAYER_SDS = 3.0
DEPTH_LAYER_MAX_STEP_M = 1e-3


def layer_offsets_m(depth_sd_m: float, lowest_m: float = -np.inf, highest_m: float = np.inf) -> np.ndarray:
    """The heights [m] of the layers for a prior sd: -3 sd .. 3 sd in steps of min(sd, 1 mm), cut
    to [``lowest_m``, ``highest_m``] (where the target can physically be; the cut is a layer)."""
    sd = float(depth_sd_m)
    if not (np.isfinite(sd) and sd > 0):
        raise ValueError(f"depth sd must be a finite number > 0, got {depth_sd_m!r}")
    if not (lowest_m <= 0.0 <= highest_m and lowest_m < highest_m):
        raise ValueError(f"the target's height range [{lowest_m}, {highest_m}] m must hold 0 and have a width")
    step = min(sd, DEPTH_LAYER_MAX_STEP_M)
    lo, hi = max(-DEPTH_LAYER_SDS * sd, lowest_m), min(DEPTH_LAYER_SDS * sd, highest_m)
    nodes = np.arange(-int(np.floor(-lo / step + 1e-9)), int(np.floor(hi / step + 1e-9)) + 1) * step
    nodes = nodes[(nodes >= lo) & (nodes <= hi)]
    ends = [v for v in (lo, hi) if np.min(np.abs(nodes - v)) > 1e-9 * step]
    return np.unique(np.concatenate([nodes, ends]))


@dataclass(frozen=True, eq=False)
class DepthLayers:
    """One image at several heights of the target: ``images[k]`` at offset ``dz_m[k]`` [m]
    (strictly increasing, holding 0: the recorded height)."""

    dz_m: np.ndarray
    images: tuple[ElectricImage, ...]

    def __post_init__(self):
        dz = np.asarray(self.dz_m, float).ravel()
        object.__setattr__(self, "dz_m", dz)
        object.__setattr__(self, "images", tuple(self.images))
        if len(dz) < 2 or len(dz) != len(self.images):
            raise ImageError(f"DepthLayers: need >= 2 heights and one image per height, got {len(dz)} "
                             f"height(s) and {len(self.images)} image(s)")
        if not (np.all(np.isfinite(dz)) and np.all(np.diff(dz) > 0)) or not np.any(dz == 0.0):
            raise ImageError(f"DepthLayers.dz_m must be finite, strictly increasing and hold 0, got {dz}")
        for im in self.images:
            if not isinstance(im, ElectricImage):
                raise ImageError(f"DepthLayers.images: expected ElectricImage, got {type(im).__name__}")
        if len({float(im.rail_v) for im in self.images}) != 1:
            raise ImageError("DepthLayers: the layers have different rails")

    @property
    def range_m(self) -> tuple[float, float]:
        return float(self.dz_m[0]), float(self.dz_m[-1])

    def evaluate(self, rel_xy_m, dz_m, *, slope: bool = False):
        """ave, var (and with ``slope`` the squared x-y slope of ave and d ave / d dz) at (..., M, 2)
        sensor-frame points for M targets at heights ``dz_m`` ((M,) or a scalar, the same for every
        leading index; clipped to the layers' range): each the linear blend of the two layers
        around the height. The points are grouped by the pair of layers their height falls
        between, so each layer is looked up once per group."""
        rel = np.asarray(rel_xy_m, float)
        if rel.ndim == 1:
            rel = rel[None, :]
        shape = rel.shape[:-1]
        m = shape[-1]
        rel = rel.reshape(-1, m, 2)
        d = np.clip(np.broadcast_to(np.asarray(dz_m, float), (m,)), *self.range_m)
        k = np.clip(np.searchsorted(self.dz_m, d, side="right") - 1, 0, len(self.dz_m) - 2)
        span = self.dz_m[k + 1] - self.dz_m[k]
        a = (d - self.dz_m[k]) / span
        lead = len(rel)
        ave, var = np.empty((lead, m)), np.empty((lead, m))
        gsq, dave = (np.empty((lead, m)), np.empty((lead, m))) if slope else (None, None)
        for j in np.unique(k):
            sel = np.flatnonzero(k == j)
            pts = rel[:, sel, :].reshape(-1, 2)
            aj = a[sel][None, :]
            if slope:
                a0, v0, g0 = (x.reshape(lead, -1) for x in self.images[j].lookup_gradient_sq(pts))
                a1, v1, g1 = (x.reshape(lead, -1) for x in self.images[j + 1].lookup_gradient_sq(pts))
                gsq[:, sel] = (1.0 - aj) * g0 + aj * g1
                dave[:, sel] = (a1 - a0) / span[sel][None, :]
            else:
                a0, v0 = (x.reshape(lead, -1) for x in self.images[j].lookup(pts))
                a1, v1 = (x.reshape(lead, -1) for x in self.images[j + 1].lookup(pts))
            ave[:, sel] = (1.0 - aj) * a0 + aj * a1
            var[:, sel] = (1.0 - aj) * v0 + aj * v1
        out = [ave.reshape(shape), var.reshape(shape)]
        if slope:
            out += [gsq.reshape(shape), dave.reshape(shape)]
        return tuple(out)


def layers_of(image: ElectricImage) -> DepthLayers:
    layers = getattr(image, "depth_layers", None)
    if layers is None:
        raise ImageError("the target's height in the belief needs an image with depth layers "
                         "(electrolocation.twin.images.with_depth_layers builds them from the image's scene)")
    return layers


class DepthFilter(ParticleFilter):
    """A :class:`ParticleFilter` whose particles also carry the target's height offset (module
    docstring): ``depth`` (M,) [m] beside the (M, 2) ``particles``. Every image it is handed
    (its own, and a gain's with gain switching) must carry :class:`DepthLayers`."""

    def __init__(self, image: ElectricImage, prior, rng: np.random.Generator, *, depth_sd_m: float, **kw):
        layers = layers_of(image)
        sd = float(depth_sd_m)
        if not (np.isfinite(sd) and sd > 0):
            raise ValueError(f"DepthFilter: depth_sd_m must be > 0, got {depth_sd_m!r}")
        super().__init__(image, prior, rng, **kw)
        self.depth_sd_m = sd
        self.depth = self._height_draws(self.n, layers.range_m)
        self.depth_estimate_m = float(np.mean(self.depth))
        self._last_idx = None

    def depth_moments(self, weights=None) -> tuple[float, float]:
        """(weighted mean, weighted variance) of the heights [m, m^2]."""
        w = self.weights if weights is None else np.asarray(weights, float)
        mu = float(w @ self.depth)
        return mu, float(w @ (self.depth - mu) ** 2)

    def _height_kernel_sq(self, weights=None) -> float:
        """h_z^2 [m^2]: Silverman's 1-D bandwidth times the heights' weighted variance."""
        return float(self.n) ** (-2.0 / 5.0) * self.depth_moments(weights)[1]

    def predict(self, carriage_xy_m, image: ElectricImage | None = None) -> tuple[np.ndarray, np.ndarray]:
        image = self.image if image is None else image
        rel = np.asarray(self.particles, float) - np.asarray(carriage_xy_m, float).reshape(2)[None, :]
        if self.smooth:
            ave, var, gsq, dave = layers_of(image).evaluate(rel, self.depth, slope=True)
        else:
            ave, var = layers_of(image).evaluate(rel, self.depth)
        if self.clutter is not None:
            ave = self.clutter.predict_ave(ave, carriage_xy_m, self.image.rail_v)
        if self.smooth:
            var = var + gsq * self.bandwidth_m() ** 2 + dave ** 2 * self._height_kernel_sq()
        return ave, var

    def lookup_relative(self, image: ElectricImage, rel_xy_m) -> tuple[np.ndarray, np.ndarray]:
        """ave, var of every particle at (..., M, 2) sensor-frame points: the controllers' predictions."""
        return layers_of(image).evaluate(rel_xy_m, self.depth)

    def _indices(self, weights=None) -> np.ndarray:
        idx = super()._indices(weights)
        self._last_idx = idx
        return idx

    def state(self) -> np.ndarray:
        """(M, 3) x, y and the height offset [m]."""
        return np.column_stack([self.particles, self.depth])

    def _set_state(self, s: np.ndarray) -> None:
        super()._set_state(s)
        self.depth = np.array(s[:, 2])
        self.depth_estimate_m = float(np.mean(self.depth))

    def _take(self, idx: np.ndarray) -> None:
        super()._take(idx)
        self.depth = self.depth[idx]

    _KEPT = ParticleFilter._KEPT + ("depth", "depth_estimate_m")

    def _height_draws(self, n: int, range_m) -> np.ndarray:
        """(n,) heights from the prior: N(0, sd) clipped to the layers' range, or with resample-move,
        whose moves take the prior as a truncated normal, that truncated normal (drawn again where
        a draw falls outside)."""
        d = self.rng.normal(0.0, self.depth_sd_m, n)
        if self.jitter != "move":
            return np.clip(d, *range_m)
        lo, hi = range_m
        out = (d < lo) | (d > hi)
        while out.any():
            d[out] = self.rng.normal(0.0, self.depth_sd_m, int(out.sum()))
            out = (d < lo) | (d > hi)
        return d

    def _restart_extra(self) -> None:
        self.depth = self._height_draws(self.n, layers_of(self.image).range_m)

    def log_prior(self, s: np.ndarray) -> np.ndarray:
        """The box in x and y, the height's Gaussian prior cut to the layers' range."""
        lo, hi = layers_of(self.image).range_m
        dz = s[:, 2]
        return np.where((dz >= lo) & (dz <= hi), super().log_prior(s) - 0.5 * (dz / self.depth_sd_m) ** 2, -np.inf)

    def _exact_predict(self, s, carriage_xy_m, image):
        rel = s[:, :2] - np.asarray(carriage_xy_m, float)[None, :]
        return layers_of(image).evaluate(rel, s[:, 2])

    def resample(self, weights=None) -> None:
        if self.jitter == "move":              # the heights move with x and y (ParticleFilter._resample_move)
            super().resample(weights)
            return
        w = self.weights if weights is None else np.asarray(weights, float)
        mu, var = self.depth_moments(w)
        self.depth_estimate_m = mu
        self._last_idx = None
        super().resample(weights)
        idx = self._last_idx
        if idx is None:                       # a resampler that did not draw indices: nothing to carry
            raise RuntimeError("DepthFilter.resample: the filter's resampling drew no indices")
        h_sq = float(self.n) ** (-2.0 / 5.0)
        d = self.depth[idx]
        d = mu + np.sqrt(1.0 - h_sq) * (d - mu) + np.sqrt(h_sq * var) * self.rng.standard_normal(self.n)
        self.depth = np.clip(d, *layers_of(self.image).range_m)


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
