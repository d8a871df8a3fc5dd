"""The target's height as a dimension of the filters' state (beyond the paper; off unless asked).

An image is recorded with the target at one height; a target put back on its stand by hand sits a
millimetre or so higher or lower (docs/estimator.md, "The target's height in the belief"). With a
:class:`Height`, each particle also carries the target's height offset ``dz`` [m] from where the
image was recorded (up positive), and the filters' state is x, y and dz (three columns) instead
of x and y:

* **Images at several heights** (:class:`DepthLayers`, attached to the image as its
  ``depth_layers``): the image at offsets ``dz_k``, blended linearly in ``dz`` between the two
  layers around each particle (:meth:`DepthLayers.evaluate`). The physics layer builds them
  (``electrolocation.twin.images.with_depth_layers``).
* **Prior** (:meth:`Height.draw`, :meth:`Height.log_prior`): ``dz ~ N(0, sd)``, clipped to the
  layers' range (+/- 3 sd, cut where the target would touch the electrodes or the floor); for
  resample-move, whose moves take the prior as a truncated normal, that truncated normal.
* **Prediction** (:meth:`Height.evaluate`): the blend of the two layers' ave and var; with kernel
  smoothing also ``(d ave / d dz)^2 h_z^2`` (:meth:`Height.kernel_sq`, Silverman's 1-D bandwidth
  ``M^(-1/5)`` times the heights' weighted variance).
* **Resampling** for the importance filters (:meth:`Height.resample`): the heights go with their
  particles (the same indices), then get Liu and West's kernel for a static parameter in 1-D:
  shrunk toward the weighted mean by ``sqrt(1 - h^2)`` and jittered by ``h`` times the weighted sd,
  ``h^2 = M^(-2/5)``, which keeps the heights' mean and variance. Its normals are drawn after the
  x-y resampling's. Resample-move moves the heights with x and y, in its random walk.
* Everything else is over x and y (the estimate, P, the stop rules, the controllers' variances):
  the height is a nuisance parameter, reported by its estimate (``depth_estimate_m``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from electrolocation.estimator.image import ElectricImage, ImageError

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


class Height:
    """The height offset as a state dimension: the prior ``N(0, sd_m)`` cut to ``range_m`` (the
    layers' range of the filter's own image), the prediction from an image's layers, and the
    resampling kernel (module docstring). Holds no particles: the filter keeps them (``depth``)."""

    def __init__(self, image: ElectricImage, sd_m: float):
        sd = float(sd_m)
        props = getattr(image, "property_layers", None)
        if props is not None and props.has_height:
            # the target's properties in the belief too: its height axis is the property layers'
            # (electrolocation.estimator.identity.PropertyLayers.dz_m)
            range_m = props.height_range_m
        else:
            range_m = layers_of(image).range_m
        if not (np.isfinite(sd) and sd > 0):
            raise ValueError(f"the height's prior sd must be > 0, got {sd_m!r}")
        self.sd_m = sd
        self.range_m = range_m

    def draw(self, rng: np.random.Generator, n: int, *, truncated: bool) -> np.ndarray:
        """(n,) heights from the prior: N(0, sd) clipped to the range, or (``truncated``) that
        truncated normal (drawn again where a draw falls outside)."""
        d = rng.normal(0.0, self.sd_m, n)
        if not truncated:
            return np.clip(d, *self.range_m)
        lo, hi = self.range_m
        out = (d < lo) | (d > hi)
        while out.any():
            d[out] = rng.normal(0.0, self.sd_m, int(out.sum()))
            out = (d < lo) | (d > hi)
        return d

    def log_prior(self, dz: np.ndarray, xy_log_prior: np.ndarray) -> np.ndarray:
        """(M,) the log prior of states with heights ``dz`` whose x-y log prior is ``xy_log_prior``:
        the Gaussian's added within the range, -inf outside."""
        lo, hi = self.range_m
        return np.where((dz >= lo) & (dz <= hi), xy_log_prior - 0.5 * (dz / self.sd_m) ** 2, -np.inf)

    @staticmethod
    def evaluate(image: ElectricImage, rel_xy_m, dz_m, *, slope: bool = False):
        """``image``'s layers at sensor-frame points for targets at heights ``dz_m``
        (:meth:`DepthLayers.evaluate`): ave, var (and with ``slope`` |grad ave|^2 and d ave / d dz)."""
        return layers_of(image).evaluate(rel_xy_m, dz_m, slope=slope)

    @staticmethod
    def moments(dz: np.ndarray, w: np.ndarray) -> tuple[float, float]:
        """(weighted mean, weighted variance) of the heights [m, m^2]."""
        mu = float(w @ dz)
        return mu, float(w @ (dz - mu) ** 2)

    def kernel_sq(self, dz: np.ndarray, w: np.ndarray) -> float:
        """h_z^2 [m^2]: Silverman's 1-D bandwidth times the heights' weighted variance."""
        return float(len(dz)) ** (-2.0 / 5.0) * self.moments(dz, w)[1]

    def resample(self, rng: np.random.Generator, dz: np.ndarray, mu: float, var: float) -> np.ndarray:
        """Liu and West's 1-D kernel on the resampled heights ``dz`` (their particles' indices taken
        already), toward the weighted mean ``mu`` and keeping the variance ``var`` of before."""
        n = len(dz)
        h_sq = float(n) ** (-2.0 / 5.0)
        d = mu + np.sqrt(1.0 - h_sq) * (dz - mu) + np.sqrt(h_sq * var) * rng.standard_normal(n)
        return np.clip(d, *self.range_m)
