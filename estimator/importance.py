"""The importance-resampling filters: the paper's (fixed 1 mm jitter) and the adaptive kernel's.

Both weigh a reading the same way (:meth:`ImportanceFilter.weigh`) and differ in the kernel that
follows the roulette wheel (:meth:`PaperFilter.resample`, :meth:`AdaptiveFilter.resample`) and so
in the kernel width a particle stands for (:meth:`ImportanceFilter.kernel_sq`).

The update, with the carriage at ``c`` and particle ``p`` predicting ``ave(p - c)``, ``var(p - c)``:

* Gaussian likelihood in log space (censored at the rails; the clutter's if there is clutter:
  :func:`electrolocation.estimator.likelihood.reading_log_likelihood`), log-weights normalised with
  log-sum-exp; if every log-weight is -inf or NaN the weights fall back to uniform (counted).
* Misfit tempering: if even the best particle is more than ``temper_sigma`` (3) sd off
  (:func:`~electrolocation.estimator.likelihood.least_misfit`), the cloud cannot represent where the
  reading points (M particles are ~2.4 mm apart, a large steel sphere's image changes by ~1 V/mm
  near the sensors, the noise is 0.4 V); taken at face value the update would put all weight on the
  one particle that happens to fit. The variances of this update are inflated by
  (r_min / temper_sigma)^2 so that the best particle sits at ``temper_sigma``; counted as tempered.
  ``temper_sigma=None`` gives the paper's plain update.
* Depletion guard: if an update would leave fewer than ``ess_min_frac`` (2 %) of M effective, its
  log-likelihood is scaled by the largest beta < 1 that keeps that many (the same as inflating the
  variances by 1 / beta); the information left out is supplied by the next readings.
  ``ess_min_frac=0`` turns it off.
* Kernel smoothing (``smooth=True``): each particle stands for a neighbourhood of size h (half the
  mean particle spacing, sqrt(1.5 trace P / M), combined with the resampling kernel's size), so its
  predicted variance is var + |grad ave|^2 h^2 (and with the height, + (d ave / d dz)^2 h_z^2).
  Without it a likelihood band narrower than the particle spacing (sd / |grad| ~ 0.4 mm near a large
  steel sphere) keeps only the few particles in it, and the cloud collapses onto a wrong spot.
  ``smooth=False`` gives the paper's plain update.

The resampling: the roulette wheel (multinomial, the paper's, or systematic), then the filter's
kernel on x and y, then (with a height) the height's own kernel
(:meth:`electrolocation.estimator.height.Height.resample`), drawing its normals last.

* :class:`PaperFilter`: 1 mm Gaussian jitter (paper IV), clipped to the prior box. The search,
  gather, jitter and clip are compiled loops that give numpy's numbers. ``compiled=True``: the whole
  step (the image's lookup in one pass, with its numbers) by :mod:`electrolocation.estimator.filter_kernels`,
  with the same draws in the same order (drawn in compiled code from the same Generator); its numbers are this form's to rounding (1e-12), not to the bit, so this
  form stays the default and the reference (tests/estimator/test_filter_kernels.py). Its case: x and y only,
  no clutter.
* :class:`AdaptiveFilter`: Liu and West's regularised kernel for a static parameter (J. Liu and
  M. West, "Combined parameter and state estimation in simulation-based filtering", 2001). With P
  the weighted covariance before resampling and mu its mean, each resampled particle becomes
  ``mu + A (p - mu) + Q^(1/2) eps``, Q = h^2 P (eigenvalues capped at ``jitter_m^2``, so a broad
  cloud is jittered no more than the paper's 1 mm), A P A^T + Q = P, h = M^(-1/6) (Silverman's
  bandwidth in 2-D; 0.27 at M = 2,500). The mean and covariance are kept; the fixed jitter's floor
  of sqrt(2) mm under sqrt(trace P) is gone.
"""

from __future__ import annotations

import numpy as np

from electrolocation.estimator.belief import Belief, UpdateInfo
from electrolocation.estimator.image import ElectricImage
from electrolocation.estimator.likelihood import (
    RAIL_TOL_V, _kernels, largest_beta, least_misfit, logsumexp, reading_log_likelihood,
)


def _filter_kernels():
    """The compiled whole step (numba), imported when first needed (``compiled=True`` only)."""
    from electrolocation.estimator import filter_kernels
    return filter_kernels


class ImportanceFilter(Belief):
    """Importance resampling with kernel smoothing, misfit tempering and the depletion guard (module
    docstring); a subclass gives the resampling kernel (:meth:`resample_xy`, :meth:`kernel_sq`)."""

    def __init__(self, image: ElectricImage, prior, rng: np.random.Generator, *, jitter_m: float = 1e-3,
                 temper_sigma: float | None = 3.0, smooth: bool = True, ess_min_frac: float = 0.02, **kw):
        if not (jitter_m >= 0):
            raise ValueError(f"{type(self).__name__}: jitter_m must be >= 0, got {jitter_m!r}")
        super().__init__(image, prior, rng, **kw)
        self.jitter_m = float(jitter_m)
        self.temper_sigma = temper_sigma
        self.smooth = bool(smooth)
        self.ess_min_frac = float(ess_min_frac)
        self.n_tempered = 0

    def kernel_sq(self, cov) -> float:
        """The resampling kernel's variance per axis [m^2] for a cloud of covariance ``cov``."""
        raise NotImplementedError

    def bandwidth_m(self) -> float:
        """Kernel half-width h [m] a particle stands for (module docstring)."""
        cov = self.cov()
        spacing_sq = 6.0 * max(np.trace(cov), 0.0) / self.n
        return float(np.sqrt(0.25 * spacing_sq + self.kernel_sq(cov)))

    def predict(self, carriage_xy_m, image: ElectricImage | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(M,) predicted ave [V] and var [V^2] with the carriage at (2,) position (with ``image``,
        or the filter's own): the image's (its layers at each particle's height), the clutter's
        reading added, the kernel smoothing's variance added."""
        image = self.image if image is None else image
        rel = self.relative(carriage_xy_m)
        dave_dz = None
        if self.identity is not None and self.height is not None:
            if self.smooth:
                ave, var, grad_sq, dave, dave_dz = self.identity.evaluate(image, rel, self.log_d, self.cls,
                                                                          dz=self.depth, slope=True)
            else:
                ave, var = self.identity.evaluate(image, rel, self.log_d, self.cls, dz=self.depth)
        elif self.identity is not None:
            if self.smooth:
                ave, var, grad_sq, dave = self.identity.evaluate(image, rel, self.log_d, self.cls, slope=True)
            else:
                ave, var = self.identity.evaluate(image, rel, self.log_d, self.cls)
        elif self.height is None:
            if self.smooth:
                ave, var, grad_sq = image.lookup_gradient_sq(rel)
            else:
                ave, var = image.lookup(rel)
        elif self.smooth:
            ave, var, grad_sq, dave = self.height.evaluate(image, rel, self.depth, slope=True)
        else:
            ave, var = self.height.evaluate(image, rel, self.depth)
        if self.clutter is not None:
            ave = self.clutter.predict_ave(ave, carriage_xy_m, image.rail_v)
        if self.smooth:
            var = var + grad_sq * self.bandwidth_m() ** 2
            if self.height is not None:
                var = var + (dave if dave_dz is None else dave_dz) ** 2 * self.height.kernel_sq(self.depth, self.weights)
            if self.identity is not None:
                var = var + dave ** 2 * self.identity.kernel_sq(self.log_d, self.cls, self.weights)
        return ave, var

    def weigh(self, z, n_nan: int, n_cens: int, carriage_xy_m, image: ElectricImage) -> UpdateInfo:
        """The update (module docstring) of the finite readings ``z``."""
        rail = image.rail_v
        ave, var = self.predict(carriage_xy_m, image)
        temper = 1.0
        free = z[np.abs(z) < rail - RAIL_TOL_V]
        if self.temper_sigma is not None and free.size:
            r_min = least_misfit(free, ave, var)
            if np.isfinite(r_min) and r_min > self.temper_sigma:
                temper = (r_min / self.temper_sigma) ** 2
                var = var * temper
                self.n_tempered += 1
        ll = reading_log_likelihood(z, ave, var, rail_v=rail, clutter=self.clutter)
        if ll.shape != self.log_w.shape:
            ll = np.array(np.broadcast_to(ll, self.log_w.shape))
        # lw = log_w + ll (NaN as -inf) and the best finite ll, in one pass
        lw = np.empty(ll.shape)
        add = _kernels().add_log_likelihood
        mx, any_finite, other = add(np.ascontiguousarray(self.log_w, dtype=float), ll, lw)
        total = logsumexp(lw)
        # the depletion guard's ESS at beta = 1 is that of this lw, unless an ll of +inf (which it reads as
        # -inf) or a NaN sum made them differ
        beta = largest_beta(self.log_w, ll, self.ess_min_frac * self.n, any_finite,
                            None if other else (lw, total))
        if beta < 1.0:
            temper /= beta
            ll = beta * ll
            mx, _, _ = add(np.ascontiguousarray(self.log_w, dtype=float), ll, lw)
            total = logsumexp(lw)
        fallback = not np.isfinite(total)
        if fallback:
            self.n_fallback += 1
            self.equal_weights()
        else:
            self.log_w = lw - total
        return UpdateInfo(int(z.size), n_nan, n_cens, fallback, self.ess(), float(mx), temper)

    def resample_xy(self, weights=None) -> np.ndarray | None:
        """The roulette wheel and the kernel on x and y; returns the indices drawn (None if a
        compiled pass drew them)."""
        raise NotImplementedError

    def resample(self, weights=None) -> None:
        """Importance resampling, then the kernel (:meth:`resample_xy`), then with a height the
        height's kernel; leaves equal weights. ``weights``: :attr:`weights` if the caller has them
        already (the loop's :meth:`moments`)."""
        if self.identity is not None:
            w = self.weights if weights is None else np.asarray(weights, float)
            moments = self.identity.class_moments(self.log_d, self.cls, w)
            if self.height is not None:
                mu, var = self.depth_moments(w)
                self.depth_estimate_m = mu
            idx = self.resample_xy(weights)
            if idx is None:
                raise RuntimeError(f"{type(self).__name__}.resample: the x-y resampling drew no indices "
                                   f"to carry the properties")
            self.cls = self.cls[idx]
            self.log_d = self.identity.resample(self.rng, self.log_d[idx], self.cls, moments)
            if self.height is not None:      # the heights' kernel after the diameters' (its normals last)
                self.depth = self.height.resample(self.rng, self.depth[idx], mu, var)
            return
        if self.height is None:
            self.resample_xy(weights)
            return
        mu, var = self.depth_moments(weights)
        self.depth_estimate_m = mu
        idx = self.resample_xy(weights)
        if idx is None:
            raise RuntimeError(f"{type(self).__name__}.resample: the x-y resampling drew no indices "
                               f"to carry the heights")
        self.depth = self.height.resample(self.rng, self.depth[idx], mu, var)


class PaperFilter(ImportanceFilter):
    """The paper's filter: importance resampling and the fixed ``jitter_m`` (1 mm) Gaussian jitter,
    clipped to the prior box; the whole step compiled with ``compiled=True`` (module docstring)."""

    jitter = "fixed"

    def kernel_sq(self, cov) -> float:
        return self.jitter_m ** 2

    def jitter_draws(self) -> np.ndarray:
        """(M, 2) the jitter's normals [m] (zeros without jitter)."""
        m = self.n
        return self.rng.normal(0.0, self.jitter_m, (m, 2)) if self.jitter_m > 0 else np.zeros((m, 2))

    def resample_xy(self, weights=None) -> np.ndarray | None:
        if self.is_compiled():
            self._resample_compiled(weights)
            return None
        m = self.n
        idx = self.indices(weights)
        noise = self.jitter_draws()
        p = np.empty((m, 2))
        box = self.prior
        _kernels().gather_jitter_clip(np.ascontiguousarray(self.particles, dtype=float), idx, noise,
                                      float(box.x_min_m), float(box.x_max_m), float(box.y_min_m),
                                      float(box.y_max_m), p)
        self.particles = p
        self.log_w = np.empty(m)
        self.log_w.fill(-np.log(m))                      # np.full's number, without its wrapper
        return idx

    # --- the compiled step (compiled=True; electrolocation.estimator.filter_kernels) ---------------

    def is_compiled(self) -> bool:
        """Whether this filter's step runs on the compiled loops: asked for, and their case (no
        clutter, a belief over x and y alone)."""
        return self.compiled and self.clutter is None and self.height is None and self.identity is None

    def weigh(self, z, n_nan: int, n_cens: int, carriage_xy_m, image: ElectricImage) -> UpdateInfo:
        if self.is_compiled():
            return self._update_compiled(z, n_nan, n_cens, carriage_xy_m, image)
        return super().weigh(z, n_nan, n_cens, carriage_xy_m, image)

    def moments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.is_compiled():
            return super().moments()
        cached = getattr(self, "_compiled_moments", None)
        if cached is not None and cached[0] is self.log_w and cached[1] is self.particles:
            return cached[2].copy(), cached[3].copy(), cached[4].copy()
        w = np.empty(self.n)
        mx, my, pxx, pxy, pyy = _filter_kernels().moments(np.ascontiguousarray(self.particles, dtype=float),
                                                          np.ascontiguousarray(self.log_w, dtype=float), w)
        return w, np.array([mx, my]), np.array([[pxx, pxy], [pxy, pyy]])

    def _update_compiled(self, z, n_nan, n_cens, carriage_xy_m, image) -> UpdateInfo:
        """:meth:`weigh` by ``filter_kernels.step`` (one episode, no resampling): the image's numbers
        (``filter_kernels.lookup_sq``), then the compiled passes."""
        fk = _filter_kernels()
        c = np.asarray(carriage_xy_m, float).reshape(2)
        particles = np.ascontiguousarray(self.particles, dtype=float)[None]
        ave, var, gsq = fk.lookup_sq(image, particles, c[None])     # gsq unused without smoothing
        s1, s2, mean, n_free, n_hi, n_lo = fk.reading_sums(z, float(image.rail_v), RAIL_TOL_V)
        log_w = np.array(self.log_w, dtype=float)[None, :]
        one = np.ones(1, np.bool_)
        mom, flags, stats, w = fk.step(
            ave, var, gsq, log_w, particles, one, np.array([[s1, s2, mean]]),
            np.array([[n_free, n_hi, n_lo]], np.int64), rail=float(image.rail_v), jitter_sq=self.jitter_m ** 2,
            smooth=self.smooth, temper_sigma=-1.0 if self.temper_sigma is None else float(self.temper_sigma),
            ess_min_frac=self.ess_min_frac, resample=False, u=np.zeros((1, 0)), noise=np.zeros((1, 0, 2)),
            box=np.zeros(4), carriages=c[None], hist_k=1.0, hist=np.zeros((1, 0, 0)), weights=True)
        self.log_w = log_w[0]
        # the moments of these weights, as the batched environment's step computes them (moments() returns
        # them while the cloud is unchanged)
        mx, my, pxx, pxy, pyy = mom[0]
        self._compiled_moments = (self.log_w, self.particles, w[0], np.array([mx, my]),
                                  np.array([[pxx, pxy], [pxy, pyy]]))
        fallback, tempered = bool(flags[0, 0]), bool(flags[0, 1])
        self.n_tempered += int(tempered)
        self.n_fallback += int(fallback)
        return UpdateInfo(int(z.size), n_nan, n_cens, fallback, float(stats[0, 2]), float(stats[0, 1]),
                          float(stats[0, 0]))

    def _resample_compiled(self, weights=None) -> None:
        """:meth:`resample_xy` by ``filter_kernels.resample_one``, with the same draws (numpy's, in its
        order, drawn from the filter's Generator in compiled code: ``filter_kernels.draw_resampling``)."""
        m = self.n
        fk = _filter_kernels()
        w = self.weights if weights is None else np.ascontiguousarray(weights, dtype=float)
        u, noise = np.empty(m), np.empty((m, 2))
        fk.draw_resampling(self.rng, self.resampler == "systematic", float(self.jitter_m), u, noise)
        out = np.empty((m, 2))
        box = self.prior
        fk.resample_one(np.ascontiguousarray(self.particles, dtype=float), w, u, noise,
                                       float(box.x_min_m), float(box.x_max_m), float(box.y_min_m),
                                       float(box.y_max_m), np.empty(m), np.empty(m, np.int64), out)
        self.particles = out
        self.equal_weights()


class AdaptiveFilter(ImportanceFilter):
    """Importance resampling with Liu and West's regularised kernel (module docstring): the mean and
    covariance kept, the kernel shrinking with the cloud (at most ``jitter_m`` per axis)."""

    jitter = "adaptive"

    def kernel(self, cov):
        """The kernel for covariance ``cov``: (eigenvalues of Q, eigenvalues of P, eigenvectors)."""
        lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
        lam = np.maximum(lam, 0.0)
        h_sq = float(self.n) ** (-1.0 / 3.0)          # h = M^(-1/6), Silverman in 2-D
        q = np.minimum(h_sq * lam, self.jitter_m ** 2)
        return q, lam, vec

    def kernel_sq(self, cov) -> float:
        return float(np.mean(self.kernel(cov)[0]))

    def resample_xy(self, weights=None) -> np.ndarray:
        """The roulette wheel on the filter's own weights, then the kernel about their mean."""
        mu, cov = self.mean(), self.cov()
        q, lam, vec = self.kernel(cov)
        shrink = np.sqrt(np.where(lam > 0, 1.0 - q / np.where(lam > 0, lam, 1.0), 1.0))
        a = (vec * shrink) @ vec.T
        root_q = (vec * np.sqrt(q)) @ vec.T
        idx = self.indices()
        p = self.particles[idx]
        p = mu + (p - mu) @ a.T + self.rng.normal(0.0, 1.0, p.shape) @ root_q.T
        self.particles = self.prior.clip(p)
        self.equal_weights()
        return idx
