"""What every particle filter holds: the weighted cloud over the truth position (and the height).

:class:`Belief` is the common base of the filters (:class:`~electrolocation.estimator.importance.PaperFilter`,
:class:`~electrolocation.estimator.importance.AdaptiveFilter`, :class:`~electrolocation.estimator.move.MoveFilter`):
M particles drawn from the prior, their log-weights, the moments, the roulette wheel, the image's
prediction for each particle, and the split of an update's readings. A filter adds what its update
and its resampling do (:meth:`Belief.weigh`, :meth:`Belief.resample`).

The state: ``particles`` (M, 2) x, y [m] in the tank frame (the target, or a map scene's origin),
and with a :class:`~electrolocation.estimator.height.Height` also ``depth`` (M,) [m], the target's
height offset; :meth:`Belief.state` is the (M, d) array of both, d = 2 or 3. The estimate, P and
the stop rules are over x and y. These attribute names (``particles``, ``log_w``, ``weights``,
``image``, ``clutter``, ``moments()``, ``cov()``) are what the loop, the controllers, the Cramer-Rao
code and the Gymnasium environments read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from electrolocation.estimator.height import Height
from electrolocation.estimator.identity import Identity
from electrolocation.estimator.image import ElectricImage
from electrolocation.estimator.likelihood import RAIL_TOL_V, _kernels, weighted_cov
from electrolocation.models.scene import Box

RESAMPLERS = ("multinomial", "systematic")


@dataclass(frozen=True)
class UpdateInfo:
    """What one measurement update did."""

    n_used: int              # readings that entered the likelihood
    n_nan: int               # NaN readings skipped
    n_censored: int          # readings at a rail, used as censored observations
    uniform_fallback: bool   # every weight underflowed or was NaN: reset to uniform
    ess: float               # effective sample size after the update
    max_loglik: float        # best particle's log-likelihood (very low: an outlier reading)
    temper: float = 1.0      # variance inflation used (1: none)


class Belief:
    """Belief over the truth position: (M, 2) particles [m] with log-weights (and with ``height``,
    (M,) height offsets ``depth`` [m]). A base class: the filters subclass it."""

    jitter = ""              # the filter's name in LoopConfig.jitter's vocabulary ("fixed", "adaptive", "move")
    # the height's prior drawn as the truncated normal (a filter whose moves take the prior's density),
    # else the normal clipped to the layers' range
    truncated_height_prior = False

    def __init__(self, image: ElectricImage, prior: Box, rng: np.random.Generator, *, n_particles: int = 2500,
                 resampler: str = "multinomial", clutter=None, compiled: bool = False,
                 height: Height | None = None, identity: Identity | None = None):
        name = type(self).__name__
        if n_particles < 2:
            raise ValueError(f"{name}: n_particles must be >= 2, got {n_particles}")
        if resampler not in RESAMPLERS:
            raise ValueError(f"{name}: resampler must be one of {RESAMPLERS}, got {resampler!r}")
        self.image = image
        self.prior = prior
        self.rng = rng
        self.resampler = resampler
        # objects other than the target (electrolocation.estimator.clutter.ClutterModel); None: none
        self.clutter = clutter
        # the step by compiled loops where the filter is their case (x and y only, no clutter); the
        # numpy form stays the reference
        self.compiled = bool(compiled)
        self.height = height
        if identity is not None and identity.has_height != (height is not None):
            raise ValueError(f"{name}: the image's property layers {'run' if identity.has_height else 'do not run'} "
                             f"over the target's height, but the belief {'has no' if height is None else 'has a'} "
                             f"height: build the layers with the height's prior (with_property_layers(depth_sd_m=...))")
        self.identity = identity
        self.particles = prior.sample(rng, int(n_particles))
        self.log_w = np.full(int(n_particles), -np.log(n_particles))
        if height is not None:           # drawn after x and y
            self.depth = height.draw(rng, self.n, truncated=self.truncated_height_prior)
            self.depth_estimate_m = float(np.mean(self.depth))
        if identity is not None:         # drawn after x and y
            self.log_d, self.cls = identity.draw(rng, self.n)
        self.n_nan = 0
        self.n_fallback = 0

    # --- the cloud ---------------------------------------------------------------------------

    @property
    def n(self) -> int:
        return len(self.particles)

    @property
    def weights(self) -> np.ndarray:
        return np.exp(self.log_w)

    def state(self) -> np.ndarray:
        """(M, d) what the belief is over: x, y [m], and the height offset [m] with a height, or the
        log diameter [log m] and the class (an index, as a float: the last column) with an identity;
        with both, x, y, the height, the log diameter and the class."""
        if self.identity is not None:
            if self.height is not None:
                return np.column_stack([self.particles, self.depth, self.log_d, self.cls.astype(float)])
            return np.column_stack([self.particles, self.log_d, self.cls.astype(float)])
        if self.height is None:
            return np.array(self.particles, float)
        return np.column_stack([self.particles, self.depth])

    def identity_summary(self, weights=None) -> dict | None:
        """The identity of the weighted cloud (:meth:`Identity.summary`), None without one."""
        if self.identity is None:
            return None
        return self.identity.summary(self.log_d, self.cls, self.weights if weights is None else weights)

    def ess(self) -> float:
        return float(1.0 / np.sum(self.weights ** 2))

    def mean(self) -> np.ndarray:
        """(2,) weighted mean [m]: the estimate."""
        return self.weights @ self.particles

    def cov(self) -> np.ndarray:
        """(2, 2) weighted covariance [m^2] (the paper's P)."""
        return weighted_cov(self.particles, self.weights)

    def moments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(weights (M,), :meth:`mean`, :meth:`cov`) with the weights and the mean computed once."""
        w = self.weights
        mean = w @ self.particles
        return w, mean, weighted_cov(self.particles, w, mean)

    def spread_m(self) -> float:
        """sqrt(trace P) [m], the stopping statistic."""
        return float(np.sqrt(max(np.trace(self.cov()), 0.0)))

    def depth_moments(self, weights=None) -> tuple[float, float]:
        """(weighted mean, weighted variance) of the heights [m, m^2] (a belief with a height)."""
        return Height.moments(self.depth, self.weights if weights is None else np.asarray(weights, float))

    def equal_weights(self) -> None:
        self.log_w = np.full(self.n, -np.log(self.n))

    # --- predictions -------------------------------------------------------------------------

    def relative(self, carriage_xy_m) -> np.ndarray:
        """(M, 2) the particles in the sensor frame with the carriage at ``carriage_xy_m`` (2,)."""
        c = np.asarray(carriage_xy_m, float)
        p = np.asarray(self.particles, float)
        if c.size == 2 and p.ndim == 2 and p.shape[1] == 2:
            rel = np.empty(p.shape)
            _kernels().minus_point(p, float(c.flat[0]), float(c.flat[1]), rel)     # p - c[None, :]
            return rel
        return p - c[None, :]

    def lookup_relative(self, image: ElectricImage, rel_xy_m) -> tuple[np.ndarray, np.ndarray]:
        """ave, var of every particle at (..., M, 2) sensor-frame points (the controllers'
        predictions): ``image.lookup``, or with a height its layers at each particle's height."""
        if self.identity is not None:
            dz = None if self.height is None else self.depth
            return self.identity.evaluate(image, rel_xy_m, self.log_d, self.cls, dz=dz)
        if self.height is None:
            return image.lookup(rel_xy_m)
        return self.height.evaluate(image, rel_xy_m, self.depth)

    def exact_predict(self, s: np.ndarray, carriage_xy_m, image: ElectricImage):
        """ave, var of states ``s`` (M, d) with the carriage at ``carriage_xy_m``: the image alone
        (its layers at each state's height), no kernel smoothing, no clutter."""
        rel = s[:, :2] - np.asarray(carriage_xy_m, float)[None, :]
        if self.identity is not None:      # the log diameter and the class are the last two columns
            dz = None if self.height is None else s[:, 2]
            return self.identity.evaluate(image, rel, s[:, -2], s[:, -1].astype(np.int64), dz=dz)
        if self.height is None:
            return image.lookup(rel)
        return self.height.evaluate(image, rel, s[:, 2])

    # --- the update and the resampling -------------------------------------------------------

    def update(self, readings_v, carriage_xy_m, image: ElectricImage | None = None) -> UpdateInfo:
        """Weight the particles by readings taken with the carriage at ``carriage_xy_m``, predicted
        by ``image`` (default the filter's own; gain switching passes the image of the reading's gain).
        NaN readings are skipped and counted; with none left the weights stay."""
        z = np.atleast_1d(np.asarray(readings_v, float)).ravel()
        ok = np.isfinite(z)
        n_nan = int((~ok).sum())
        self.n_nan += n_nan
        z = z[ok]
        image = self.image if image is None else image
        n_cens = int((np.abs(z) >= image.rail_v - RAIL_TOL_V).sum())
        if z.size == 0:
            return UpdateInfo(0, n_nan, 0, False, self.ess(), float("nan"))
        return self.weigh(z, n_nan, n_cens, carriage_xy_m, image)

    def is_compiled(self) -> bool:
        """Whether the update and the resampling run on compiled loops (only the paper filter's can)."""
        return False

    def weigh(self, z, n_nan: int, n_cens: int, carriage_xy_m, image: ElectricImage) -> UpdateInfo:
        """The filter's update for the finite readings ``z`` (at least one) by ``image``."""
        raise NotImplementedError(f"{type(self).__name__} does not say how it weighs a reading")

    def resample(self, weights=None) -> None:
        """The filter's resampling; leaves equal weights. ``weights``: :attr:`weights` if the
        caller has them already (the loop's :meth:`moments`)."""
        raise NotImplementedError(f"{type(self).__name__} does not say how it resamples")

    def uniforms(self) -> np.ndarray:
        """(M,) the resampling's uniform draws: M independent (multinomial) or one shifted grid
        (systematic)."""
        m = self.n
        if self.resampler == "multinomial":
            return self.rng.random(m)
        return (self.rng.random() + np.arange(m)) / m

    def indices(self, weights=None) -> np.ndarray:
        """(M,) the resampled particles' indices: the first whose cumulative weight exceeds each
        uniform draw (the paper's roulette wheel; ``np.searchsorted(c, u, side="right")``, by a
        compiled bucket search that gives its numbers)."""
        w = self.weights if weights is None else weights
        c = np.cumsum(w)
        c[-1] = 1.0
        m = self.n
        u = self.uniforms()
        idx = np.empty(m, np.int64)
        _kernels().count_at_most(c, u, idx)
        return np.minimum(idx, m - 1, out=idx)
