"""The particle filter of paper section IV: belief over the truth position.

Particles are candidate truth positions in the tank frame (the target, or for a
map scene the map origin); with the carriage at ``c`` particle ``p`` predicts
the reading ``ave(p - c)`` with variance ``var(p - c)`` (the electric image).

* Prior: M particles uniform over the scene's prior box.
* No motion model: the gantry is precise (paper IV), so particles do not move
  between steps; the update uses the position the backend reports it reached.
* Measurement update: Gaussian likelihood in log space, log-weights normalised
  with log-sum-exp. Each reading of a measurement counts once (one reading,
  the paper's ``z_i``, by default).
* Censored readings: a reading at the rail (``|z| >= rail - RAIL_TOL_V``) only
  says the true value is beyond the rail, so its likelihood is
  ``P(reading >= rail) = Phi((ave - rail) / sd)`` (mirrored for the negative
  rail), evaluated with ``scipy.special.log_ndtr``.
* NaN readings are skipped (counted in :class:`UpdateInfo`); if every
  log-weight is -inf or NaN the weights fall back to uniform (also counted).
* A reading far from what every particle predicts: if even the best particle
  is more than ``temper_sigma`` (3) standard deviations off, the cloud cannot
  represent where the reading points (M particles are ~2.4 mm apart, a large
  steel sphere's image changes by ~1 V/mm near the sensors, the noise is
  0.4 V). Taken at face value the update would put all weight on the one
  particle that happens to fit and collapse the cloud somewhere wrong; instead
  the variances of this update are inflated by (r_min / temper_sigma)^2 so
  that the best particle sits at ``temper_sigma``. The update is counted as
  tempered. ``temper_sigma=None`` gives the paper's plain update.
* Depletion guard: if an update would leave fewer than ``ess_min_frac`` (2 %)
  of M effective particles, its log-likelihood is scaled by the largest
  beta < 1 that keeps that many (bisection; the same as inflating the
  variances by 1 / beta). One lucky particle then cannot take all the weight,
  which would make the spread zero and stop the trial at a wrong spot; the
  information left out is supplied by the next readings. ``ess_min_frac=0``
  turns it off.
* Kernel smoothing (``smooth=True``, default): each particle stands for a
  neighbourhood of size h (half the mean particle spacing, sqrt(1.5 trace P /
  M), combined with the 1 mm jitter), so its predicted variance is
  var + |grad ave|^2 h^2. Without it a likelihood band narrower than the
  particle spacing (sd / |grad| ~ 0.4 mm near a large steel sphere) keeps
  only the few particles that happen to lie in it, and the next reading's band
  crosses it where there are none: the cloud collapses onto a wrong spot.
  ``smooth=False`` gives the paper's plain update.
* Resampling: multinomial (the paper's roulette wheel) or systematic, then
  1 mm Gaussian jitter (paper IV), clipped to the prior box (``jitter="fixed"``, default). The
  search, gather, jitter and clip are compiled loops (:mod:`electrolocation.estimator.kernels`)
  that give numpy's numbers.
* ``jitter="adaptive"``: a regularised resampling kernel that shrinks with the cloud instead
  (Liu and West's kernel for a static parameter, J. Liu and M. West, "Combined parameter and
  state estimation in simulation-based filtering", 2001). The target does not move, so the
  kernel should add diversity without adding variance: with P the weighted covariance before
  resampling and mu its mean, each resampled particle becomes
  ``mu + A (p - mu) + Q^(1/2) eps``, Q = h^2 P (eigenvalues capped at ``jitter_m^2``, so a
  broad cloud is jittered no more than the paper's 1 mm), A P A^T + Q = P, and h = M^(-1/6)
  (Silverman's optimal bandwidth for a Gaussian kernel in 2-D; 0.27 at M = 2,500). The mean and
  covariance are kept; the fixed jitter's floor of sqrt(2) mm under sqrt(trace P) is gone. The
  kernel smoothing then uses this kernel's size instead of 1 mm.
* ``jitter="move"``: resample-move (W. R. Gilks and C. Berzuini, "Following a moving target:
  Monte Carlo inference for dynamic Bayesian models", 2001; N. Chopin, "A sequential particle
  filter method for static models", 2002). The target does not move, so the exact posterior
  after k readings is the prior times the likelihood of every reading taken, which the filter
  can evaluate at any point: it keeps each update's carriage position, readings and image.
  After resampling, each particle makes ``n_moves`` (3) Metropolis-Hastings steps on that
  posterior (a Gaussian random walk with covariance 2.38^2 / d times the weighted cloud's P,
  d the belief's dimension). The update itself is the plain censored Gaussian likelihood (the
  clutter's, with clutter), brought in by tempering stages: the largest power of it that keeps
  half of M effective, then resampling and moves at that power, until the power is 1. The kernel
  smoothing, the misfit tempering and the depletion guard (and so ``smooth``, ``temper_sigma``,
  ``ess_min_frac`` and the paper filter's switches) play no part: the stages do what they did,
  keep a cloud from collapsing onto the few particles that fit, without widening the belief.
  A consequence: a reading is taken at its word, and an outlier stays in the posterior (a
  robust likelihood, the clutter's ``unknown`` mode, is the way to doubt readings). A reading
  that no particle explains within ``MOVE_LOST_SIGMA`` sd (Gaussian likelihood only) starts the
  cloud again from the prior with every reading; :meth:`ParticleFilter.second_opinion` does the
  same on request and keeps whichever cloud explains the readings better (their estimates of
  p(readings), ``log_evidence``). The other jitters only approximate the posterior, with a cloud
  several times wider than the information in the readings (docs/estimator.md, "Resample-move").
  The loop takes the estimate, P and the stop rule's cloud after the moves.
* Any update can weigh its readings with another image than the filter's own (``image=``):
  gain switching hands in the image of the gain a reading was taken at.

Speed only: the update's arithmetic over the particles (the relative positions, the covariance's
factors, the likelihood, the tempering's misfit test, the weights) runs in compiled loops
(:mod:`electrolocation.estimator.kernels`) that do numpy's operations in numpy's order, with numpy's
exp and log, so the numbers are the plain numpy form's (tests/test_estimator_particles.py keeps that
form and checks the update against it bit for bit).

``compiled=True`` (``LoopConfig.compiled``): the fixed-jitter filter's whole step (after the image's
lookup: kernel width, tempering, likelihood, weights, guard, moments, resampling) and resample-move's
likelihood of every reading by the compiled passes of :mod:`electrolocation.estimator.filter_kernels`,
with the same numpy draws in the same order; its numbers are this form's to rounding (1e-12), not to
the bit, so this form stays the default and the reference (tests/test_filter_kernels.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from electrolocation.estimator.backend import readings_mean
from electrolocation.estimator.image import ElectricImage
from electrolocation.models.scene import Box

RAIL_TOL_V = 1e-6
RESAMPLERS = ("multinomial", "systematic")
JITTERS = ("fixed", "adaptive", "move")
# resample-move: 2.38^2 / d, the random walk's optimal scale for a Gaussian target (Roberts,
# Gelman and Gilks 1997)
MOVE_SCALE_SQ = 2.38 ** 2
MOVE_ESS_FRAC = 0.5       # a tempering stage keeps at least half of M effective (the usual choice)
MOVE_MAX_STAGES = 30      # then the rest of the reading's likelihood is taken at once
MOVE_LOST_SIGMA = 5.0     # a reading no particle explains within this many sd: the cloud has lost the target
MOVE_EVIDENCE_MARGIN = float(np.log(100.0))   # a second cloud replaces the first if it explains the readings 100x better
_LOG_2PI = float(np.log(2 * np.pi))


def _logsumexp(a) -> float:
    """log(sum(exp(a))) of a 1-D array, shifted by its largest entry: -inf if every entry is -inf,
    +inf if one is +inf, NaN if one is NaN. The filter's only use, written out:
    ``scipy.special.logsumexp`` spends about 0.4 ms a call at M = 2,500 handling its arguments."""
    top = np.max(a)
    if not np.isfinite(top):
        return float(top)
    return float(top + np.log(np.sum(np.exp(a - top))))


def log_likelihood(z_v, ave_v, var_v, *, rail_v: float) -> np.ndarray:
    """Log-likelihood of readings for each particle.

    Args:
        z_v: (R,) readings [V]; NaN readings must be removed first.
        ave_v, var_v: (...) predicted mean [V] and variance [V^2] per particle.
        rail_v: saturation level; readings at +/- rail are censored.
    Returns:
        (...) sum over readings of log p(z_r | particle).
    """
    z = np.atleast_1d(np.asarray(z_v, float))
    ave = np.asarray(ave_v, float)
    sd = np.sqrt(np.asarray(var_v, float))
    out = np.zeros(np.broadcast(ave, sd).shape)
    hi = z >= rail_v - RAIL_TOL_V
    lo = z <= -rail_v + RAIL_TOL_V
    free = z[~(hi | lo)]
    if free.size:
        # sum_r log N(z_r; ave, var) without an (R, M) array for R > 1
        s1, s2 = free.sum(), (free ** 2).sum()
        n = free.size
        if ave.ndim == 1 and ave.shape == sd.shape:
            from electrolocation.estimator import kernels    # numba, imported when first needed
            # the numpy form's arithmetic in one pass, its log taken by numpy
            kernels.gaussian_loglik(np.ascontiguousarray(ave), np.ascontiguousarray(sd), np.log(sd), float(s1),
                                    float(s2), n, 0.5 * n * _LOG_2PI, out)
        else:
            sq = s2 - 2 * ave * s1 + n * ave ** 2
            out += -0.5 * sq / sd ** 2 - n * np.log(sd) - 0.5 * n * _LOG_2PI
    if hi.any() or lo.any():
        from scipy.special import log_ndtr       # imported when used: scipy.special costs a CLI 0.4-0.8 s
        if hi.any():
            out += hi.sum() * log_ndtr((ave - rail_v) / sd)
        if lo.any():
            out += lo.sum() * log_ndtr((-rail_v - ave) / sd)
    return out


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


class ParticleFilter:
    """Belief over the truth position: (M, 2) particles [m] with log-weights."""

    def __init__(self, image: ElectricImage, prior: Box, rng: np.random.Generator, *,
                 n_particles: int = 2500, jitter_m: float = 1e-3, resampler: str = "multinomial",
                 temper_sigma: float | None = 3.0, smooth: bool = True, ess_min_frac: float = 0.02,
                 jitter: str = "fixed", clutter=None, n_moves: int = 3, compiled: bool = False):
        if n_particles < 2:
            raise ValueError(f"ParticleFilter: n_particles must be >= 2, got {n_particles}")
        if resampler not in RESAMPLERS:
            raise ValueError(f"ParticleFilter: resampler must be one of {RESAMPLERS}, got {resampler!r}")
        if not (jitter_m >= 0):
            raise ValueError(f"ParticleFilter: jitter_m must be >= 0, got {jitter_m!r}")
        if jitter not in JITTERS:
            raise ValueError(f"ParticleFilter: jitter must be one of {JITTERS}, got {jitter!r}")
        if int(n_moves) < 1:
            raise ValueError(f"ParticleFilter: n_moves must be >= 1, got {n_moves!r}")
        self.jitter = jitter
        self.n_moves = int(n_moves)
        # the whole step by compiled loops (electrolocation.estimator.filter_kernels) where the filter is
        # their case (fixed jitter, no clutter, x and y only); the numpy form below stays the reference
        self.compiled = bool(compiled)
        # resample-move: every update's (carriage (2,), finite readings, image), and each particle's
        # log-likelihood of all of them; the moves' acceptance rate (the last resampling's)
        self.history: list[tuple[np.ndarray, np.ndarray, ElectricImage]] = []
        self.move_acceptance = float("nan")
        self.image = image
        # objects other than the target (electrolocation.estimator.clutter.ClutterModel); None: none
        self.clutter = clutter
        self.prior = prior
        self.rng = rng
        self.jitter_m = float(jitter_m)
        self.resampler = resampler
        self.temper_sigma = temper_sigma
        self.smooth = bool(smooth)
        self.ess_min_frac = float(ess_min_frac)
        self.n_tempered = 0
        self.particles = prior.sample(rng, int(n_particles))
        self.log_w = np.full(int(n_particles), -np.log(n_particles))
        self._prev_ll = np.zeros(int(n_particles))       # resample-move: every reading before the last's
        self._last_ll = np.zeros(int(n_particles))       # and the last's
        self.n_stages = 0                                # its tempering stages (beyond one a reading)
        self.n_restarts = 0                              # and its starts again from the prior
        self.n_second_opinions = 0                       # and the second clouds that replaced it (second_opinion)
        self.log_evidence = 0.0                          # its estimate of log p(every reading so far)
        self.n_nan = 0
        self.n_fallback = 0

    @property
    def n(self) -> int:
        return len(self.particles)

    @property
    def weights(self) -> np.ndarray:
        return np.exp(self.log_w)

    def bandwidth_m(self) -> float:
        """Kernel half-width h [m] a particle stands for (module docstring)."""
        cov = self.cov()
        spacing_sq = 6.0 * max(np.trace(cov), 0.0) / self.n
        if self.jitter == "adaptive":
            kernel_sq = float(np.mean(self._kernel(cov)[0]))
        else:
            kernel_sq = self.jitter_m ** 2
        return float(np.sqrt(0.25 * spacing_sq + kernel_sq))

    def _kernel(self, cov):
        """The adaptive kernel for covariance ``cov``: (eigenvalues of Q, eigenvalues of P, eigenvectors)."""
        lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
        lam = np.maximum(lam, 0.0)
        h_sq = float(self.n) ** (-1.0 / 3.0)          # h = M^(-1/6), Silverman in 2-D
        q = np.minimum(h_sq * lam, self.jitter_m ** 2)
        return q, lam, vec

    def predict(self, carriage_xy_m, image: ElectricImage | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(M,) predicted ave [V] and var [V^2] with the carriage at (2,) position (with ``image``,
        or the filter's own)."""
        image = self.image if image is None else image
        c = np.asarray(carriage_xy_m, float)
        p = np.asarray(self.particles, float)
        if c.size == 2 and p.ndim == 2 and p.shape[1] == 2:
            from electrolocation.estimator import kernels    # numba, imported when first needed
            rel = np.empty(p.shape)
            kernels.minus_point(p, float(c.flat[0]), float(c.flat[1]), rel)     # p - c[None, :]
        else:
            rel = p - c[None, :]
        if self.smooth:
            ave, var, grad_sq = image.lookup_gradient_sq(rel)
        else:
            ave, var = image.lookup(rel)
        if self.clutter is not None:
            ave = self.clutter.predict_ave(ave, carriage_xy_m, self.image.rail_v)
        if self.smooth:
            var = var + grad_sq * self.bandwidth_m() ** 2
        return ave, var

    def lookup_relative(self, image: ElectricImage, rel_xy_m) -> tuple[np.ndarray, np.ndarray]:
        """ave, var of every particle at (..., M, 2) sensor-frame points (the controllers'
        predictions): ``image.lookup``. A belief over more than the position overrides it
        (:class:`electrolocation.estimator.depth.DepthFilter`)."""
        return image.lookup(rel_xy_m)

    def update(self, readings_v, carriage_xy_m, image: ElectricImage | None = None) -> UpdateInfo:
        """Weight the particles by readings taken with the carriage at ``carriage_xy_m``, predicted
        by ``image`` (default the filter's own; gain switching passes the image of the reading's gain)."""
        z = np.atleast_1d(np.asarray(readings_v, float)).ravel()
        ok = np.isfinite(z)
        n_nan = int((~ok).sum())
        self.n_nan += n_nan
        z = z[ok]
        rail = (self.image if image is None else image).rail_v
        n_cens = int((np.abs(z) >= rail - RAIL_TOL_V).sum())
        if z.size == 0:
            return UpdateInfo(0, n_nan, 0, False, self.ess(), float("nan"))
        if self._is_compiled():
            return self._update_compiled(z, n_nan, n_cens, carriage_xy_m, self.image if image is None else image)
        if self.jitter == "move":
            fallback = self._update_move(z, carriage_xy_m, self.image if image is None else image)
            # temper 1: the reading's whole likelihood is in the belief at the end of its stages
            return UpdateInfo(int(z.size), n_nan, n_cens, fallback, self.ess(), float(np.max(self._last_ll)), 1.0)
        ave, var = self.predict(carriage_xy_m) if image is None else self.predict(carriage_xy_m, image)
        temper = 1.0
        free = z[np.abs(z) < rail - RAIL_TOL_V]
        from electrolocation.estimator import kernels    # numba, imported when first needed
        if self.temper_sigma is not None and free.size:
            # the least of |mean - ave| / sqrt(var / n) over the particles, NaN skipped (inf if none is finite)
            if ave.ndim == 1 and ave.shape == var.shape:
                r_min = float(kernels.least_misfit(readings_mean(free), np.ascontiguousarray(ave, dtype=float),
                                                   np.ascontiguousarray(var, dtype=float), free.size))
            else:
                r = np.abs(free.mean() - ave) / np.sqrt(var / free.size)
                r_min = float(np.nanmin(r)) if np.isfinite(r).any() else np.inf
            if np.isfinite(r_min) and r_min > self.temper_sigma:
                temper = (r_min / self.temper_sigma) ** 2
                var = var * temper
                self.n_tempered += 1
        ll = (self.clutter.log_likelihood if self.clutter is not None else log_likelihood)(z, ave, var, rail_v=rail)
        # NaN log-likelihoods as -inf, lw = log_w + ll (NaN as -inf), and the best finite ll, in one pass
        ll = np.array(ll)                    # a copy, of its own float type (a float32 ll stays float32)
        if ll.dtype.kind != "f":
            ll = ll.astype(float)
        if ll.shape != self.log_w.shape:
            ll = np.array(np.broadcast_to(ll, self.log_w.shape))
        lw = np.empty(ll.shape)
        mx, any_finite, other = kernels.add_log_likelihood(np.ascontiguousarray(self.log_w, dtype=float), ll, lw)
        total = _logsumexp(lw)
        # the depletion guard's ESS at beta = 1 is that of this lw, unless an ll of +inf (which it reads as
        # -inf) or a NaN sum made them differ
        beta = self._beta(ll, any_finite, None if other else (lw, total))
        if beta < 1.0:
            temper /= beta
            ll = beta * ll
            mx, _, _ = kernels.add_log_likelihood(np.ascontiguousarray(self.log_w, dtype=float), ll, lw)
            total = _logsumexp(lw)
        fallback = not np.isfinite(total)
        if fallback:
            self.n_fallback += 1
            self.log_w = np.full(self.n, -np.log(self.n))
        else:
            self.log_w = lw - total
        return UpdateInfo(int(z.size), n_nan, n_cens, fallback, self.ess(), float(mx), temper)

    def _beta(self, ll, any_finite: bool | None = None, at_one=None, frac: float | None = None) -> float:
        """Largest beta in (0, 1] with ESS(log_w + beta ll) >= frac * M (bisection; ``frac``
        default ``ess_min_frac``). ``any_finite``: whether ``ll`` has a finite entry, if known;
        ``at_one``: (log_w + ll, its log-sum-exp), if known (the update's own, the same numbers
        ESS(1) would compute)."""
        target = (self.ess_min_frac if frac is None else frac) * self.n
        if target <= 1.0 or not (np.isfinite(ll).any() if any_finite is None else any_finite):
            return 1.0

        def ess_of(lw, total):
            return float(1.0 / np.sum(np.exp(2.0 * (lw - total)))) if np.isfinite(total) else 0.0

        def ess(b):
            lw = self.log_w + b * ll
            return ess_of(lw, _logsumexp(lw))

        if at_one is not None and ess_of(*at_one) >= target:
            return 1.0
        ll = np.where(np.isfinite(ll), ll, -np.inf)
        if at_one is None and ess(1.0) >= target:
            return 1.0
        lo, hi = 0.0, 1.0
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            if ess(mid) >= target:
                lo = mid
            else:
                hi = mid
        return max(lo, 1e-12)

    def ess(self) -> float:
        return float(1.0 / np.sum(self.weights ** 2))

    def mean(self) -> np.ndarray:
        """(2,) weighted mean [m]: the estimate."""
        return self.weights @ self.particles

    def cov(self) -> np.ndarray:
        """(2, 2) weighted covariance [m^2] (the paper's P)."""
        return self._cov(self.weights)

    def _cov(self, w, mean=None) -> np.ndarray:
        """The covariance for weights ``w``, about their weighted mean ``mean`` (``w @ particles``
        if not given): ``d = particles - mean``, ``(d * w[:, None]).T @ d``."""
        p = np.asarray(self.particles)
        mu = w @ p if mean is None else mean
        if p.ndim == 2 and p.shape[1] == 2 and p.flags.c_contiguous and p.dtype == np.float64:
            from electrolocation.estimator import kernels    # numba, imported when first needed
            # the two factors by a compiled loop, laid out as numpy lays them out (C order), so the
            # product is the same call on the same numbers
            d, dw = np.empty(p.shape), np.empty(p.shape)
            kernels.deviations(p, float(mu[0]), float(mu[1]), np.ascontiguousarray(w, dtype=float), d, dw)
            return dw.T @ d
        d = p - mu
        return (d * w[:, None]).T @ d

    def moments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(weights (M,), :meth:`mean`, :meth:`cov`) with the weights and the mean computed once."""
        if self._is_compiled():
            from electrolocation.estimator import filter_kernels
            cached = getattr(self, "_compiled_moments", None)
            if cached is not None and cached[0] is self.log_w and cached[1] is self.particles:
                return cached[2].copy(), cached[3].copy(), cached[4].copy()
            w = np.empty(self.n)
            mx, my, pxx, pxy, pyy = filter_kernels.moments(np.ascontiguousarray(self.particles, dtype=float),
                                                           np.ascontiguousarray(self.log_w, dtype=float), w)
            return w, np.array([mx, my]), np.array([[pxx, pxy], [pxy, pyy]])
        w = self.weights
        mean = w @ self.particles
        return w, mean, self._cov(w, mean)

    def spread_m(self) -> float:
        """sqrt(trace P) [m], the stopping statistic."""
        return float(np.sqrt(max(np.trace(self.cov()), 0.0)))

    def resample(self, weights=None) -> None:
        """Importance resampling, then jitter (fixed or adaptive); leaves equal weights. ``weights``:
        :attr:`weights` if the caller has them already (the loop's :meth:`moments`)."""
        if self.jitter == "adaptive":
            self._resample_adaptive()
            return
        if self.jitter == "move":
            self._resample_move(weights)
            return
        if self._is_compiled():
            self._resample_compiled(weights)
            return
        from electrolocation.estimator import kernels    # numba, imported when first needed
        m = self.n
        idx = self._indices(weights)
        noise = self.rng.normal(0.0, self.jitter_m, (m, 2)) if self.jitter_m > 0 else np.zeros((m, 2))
        p = np.empty((m, 2))
        box = self.prior
        kernels.gather_jitter_clip(np.ascontiguousarray(self.particles, dtype=float), idx, noise, float(box.x_min_m),
                                   float(box.x_max_m), float(box.y_min_m), float(box.y_max_m), p)
        self.particles = p
        self.log_w = np.empty(m)
        self.log_w.fill(-np.log(m))                      # np.full's number, without its wrapper

    # --- the compiled step (compiled=True; electrolocation.estimator.filter_kernels) ---------------

    def _is_compiled(self) -> bool:
        """Whether this filter's step runs on the compiled loops: asked for, and their case (fixed
        jitter, no clutter, a belief over x and y alone)."""
        return (self.compiled and self.jitter == "fixed" and self.clutter is None
                and type(self).predict is ParticleFilter.predict)

    def _uniforms(self) -> np.ndarray:
        """The resampling's draws, as :meth:`_indices` draws them."""
        m = self.n
        if self.resampler == "multinomial":
            return self.rng.random(m)
        return (self.rng.random() + np.arange(m)) / m

    def _jitter_draws(self) -> np.ndarray:
        m = self.n
        return self.rng.normal(0.0, self.jitter_m, (m, 2)) if self.jitter_m > 0 else np.zeros((m, 2))

    def _update_compiled(self, z, n_nan, n_cens, carriage_xy_m, image) -> UpdateInfo:
        """:meth:`update` by ``filter_kernels.step`` (one episode, no resampling): the image's own
        lookup, then the compiled passes."""
        from electrolocation.estimator import filter_kernels
        c = np.asarray(carriage_xy_m, float).reshape(2)
        rel = np.asarray(self.particles, float) - c[None, :]
        if self.smooth:
            ave, var, gsq = image.lookup_gradient_sq(rel)
        else:
            (ave, var), gsq = image.lookup(rel), np.zeros(self.n)
        s1, s2, mean, n_free, n_hi, n_lo = filter_kernels.reading_sums(z, float(image.rail_v), RAIL_TOL_V)
        log_w = np.array(self.log_w, dtype=float)[None, :]
        particles = np.ascontiguousarray(self.particles, dtype=float)[None]
        one = np.ones(1, np.bool_)
        mom, flags, stats, w = filter_kernels.step(
            np.ascontiguousarray(ave, dtype=float)[None], np.array(var, dtype=float)[None],
            np.ascontiguousarray(gsq, dtype=float)[None], log_w, particles, one, np.array([[s1, s2, mean]]),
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
        """:meth:`resample` (fixed jitter) by ``filter_kernels.resample_one``, with the same draws."""
        from electrolocation.estimator import filter_kernels
        m = self.n
        w = self.weights if weights is None else np.ascontiguousarray(weights, dtype=float)
        u = self._uniforms()
        noise = self._jitter_draws()
        out = np.empty((m, 2))
        box = self.prior
        filter_kernels.resample_one(np.ascontiguousarray(self.particles, dtype=float), w, u, noise,
                                    float(box.x_min_m), float(box.x_max_m), float(box.y_min_m), float(box.y_max_m),
                                    np.empty(m), np.empty(m, np.int64), out)
        self.particles = out
        self.log_w = np.full(m, -np.log(m))

    def _indices(self, weights=None) -> np.ndarray:
        """(M,) the resampled particles' indices: the first whose cumulative weight exceeds each
        uniform draw (the paper's roulette wheel; ``np.searchsorted(c, u, side="right")``, by a
        compiled bucket search that gives its numbers)."""
        from electrolocation.estimator import kernels
        w = self.weights if weights is None else weights
        c = np.cumsum(w)
        c[-1] = 1.0
        m = self.n
        if self.resampler == "multinomial":
            u = self.rng.random(m)
        else:
            u = (self.rng.random() + np.arange(m)) / m
        idx = np.empty(m, np.int64)
        kernels.count_at_most(c, u, idx)
        return np.minimum(idx, m - 1, out=idx)

    def _resample_adaptive(self) -> None:
        """Resampling with the Liu-West kernel (module docstring): mean and covariance kept."""
        mu, cov = self.mean(), self.cov()
        q, lam, vec = self._kernel(cov)
        shrink = np.sqrt(np.where(lam > 0, 1.0 - q / np.where(lam > 0, lam, 1.0), 1.0))
        a = (vec * shrink) @ vec.T
        root_q = (vec * np.sqrt(q)) @ vec.T
        p = self.particles[self._indices()]
        p = mu + (p - mu) @ a.T + self.rng.normal(0.0, 1.0, p.shape) @ root_q.T
        self.particles = self.prior.clip(p)
        self.log_w = np.full(self.n, -np.log(self.n))

    # --- resample-move (jitter="move") -------------------------------------------------------

    def state(self) -> np.ndarray:
        """(M, d) what the belief is over: x, y [m] (a subclass adds its own columns)."""
        return np.array(self.particles, float)

    def _set_state(self, s: np.ndarray) -> None:
        self.particles = np.ascontiguousarray(s[:, :2])

    def _take(self, idx: np.ndarray) -> None:
        """Keep the particles ``idx`` (resampling), with everything they carry."""
        self.particles = np.ascontiguousarray(self.particles[idx])
        self._prev_ll = self._prev_ll[idx]
        self._last_ll = self._last_ll[idx]

    def log_prior(self, s: np.ndarray) -> np.ndarray:
        """(M,) the prior's log-density of states ``s`` up to a constant: 0 in the box, -inf out."""
        return np.where(self.prior.contains(s[:, :2], tol_m=0.0), 0.0, -np.inf)

    def _exact_predict(self, s: np.ndarray, carriage_xy_m, image: ElectricImage):
        """ave, var of states ``s`` with the carriage at ``carriage_xy_m``: the image alone, with no
        kernel smoothing."""
        return image.lookup(s[:, :2] - np.asarray(carriage_xy_m, float)[None, :])

    def _step_predict(self, s, carriage_xy_m, image):
        """ave, var of states ``s`` for a reading with the carriage at ``carriage_xy_m``: the image's,
        with the clutter's reading added if there is clutter."""
        ave, var = self._exact_predict(s, carriage_xy_m, image)
        if self.clutter is not None:
            ave = self.clutter.predict_ave(ave, carriage_xy_m, image.rail_v)
        return ave, var

    def _loglik_of(self, z, ave, var, image) -> np.ndarray:
        """(M,) the log-likelihood of readings ``z`` predicted as ``ave``, ``var`` (censored at the
        rails, the clutter's likelihood if there is clutter; NaN as -inf)."""
        fn = self.clutter.log_likelihood if self.clutter is not None else log_likelihood
        ll = np.broadcast_to(np.asarray(fn(z, ave, var, rail_v=image.rail_v), float), np.shape(ave))
        return np.where(np.isnan(ll), -np.inf, ll)

    def _step_loglik(self, s, carriage_xy_m, z, image) -> np.ndarray:
        """(M,) the log-likelihood of one update's readings ``z`` at states ``s``."""
        return self._loglik_of(z, *self._step_predict(s, carriage_xy_m, image), image)

    def _loglik_parts(self, s) -> tuple[np.ndarray, np.ndarray]:
        """(M,) log-likelihoods at states ``s`` of every reading before the last update's, and of the last's."""
        if self._move_compiled():
            return self._loglik_parts_compiled(s)
        prev = np.zeros(len(s))
        for c, z, image in self.history[:-1]:
            prev = prev + self._step_loglik(s, c, z, image)
        c, z, image = self.history[-1]
        return prev, self._step_loglik(s, c, z, image)

    def _move_compiled(self) -> bool:
        """Whether resample-move's likelihood of the readings runs on the compiled loop: asked for
        (``compiled=True``), no clutter, a belief over x and y alone, and every update at one image."""
        return (self.compiled and self.clutter is None and type(self)._exact_predict is ParticleFilter._exact_predict
                and all(im is self.history[0][2] for _, _, im in self.history))

    def _loglik_parts_compiled(self, s) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_loglik_parts` with one lookup of the states from every update's carriage position and
        the likelihoods summed by ``filter_kernels.history_loglik`` (in the same order)."""
        from electrolocation.estimator import filter_kernels
        image = self.history[0][2]
        n_h, n = len(self.history), len(s)
        carriages = np.array([c for c, _, _ in self.history], float).reshape(n_h, 2)
        rel = np.asarray(s, float)[None, :, :2] - carriages[:, None, :]
        ave, var = image.lookup(rel.reshape(-1, 2))
        sums, counts = np.zeros((n_h, 3)), np.zeros((n_h, 3), np.int64)
        rail = float(image.rail_v)
        for h, (_, z, _) in enumerate(self.history):
            s1, s2, _, nf, nh, nl = filter_kernels.reading_sums(z, rail, RAIL_TOL_V)
            sums[h, 0], sums[h, 1] = s1, s2
            counts[h] = nf, nh, nl
        prev, last = np.zeros(n), np.empty(n)
        filter_kernels.history_loglik(np.ascontiguousarray(ave, dtype=float).reshape(n_h, n),
                                      np.ascontiguousarray(var, dtype=float).reshape(n_h, n), sums, counts, rail,
                                      prev, last)
        return prev, last

    def _update_move(self, z, carriage_xy_m, image) -> bool:
        """The update of resample-move: the reading's likelihood brought in by tempering stages
        (each the largest power that keeps an effective sample of ``MOVE_ESS_FRAC`` M, then
        resampling and moves on the posterior at that power), the last stage's weights left for
        the loop. A reading no particle explains within ``MOVE_LOST_SIGMA`` sd means the cloud has
        lost the target: it starts again from the prior and tempers in every reading so far.
        Returns whether it fell back to uniform weights."""
        c = np.array(carriage_xy_m, float).reshape(2)
        if self.history:                                   # the last update is one of the earlier readings now
            self._prev_ll = self._prev_ll + self._last_ll
        self.history.append((c, np.array(z, float), image))
        ave, var = self._step_predict(self.state(), c, image)
        self._last_ll = self._loglik_of(z, ave, var, image)
        if self._lost(z, ave, var, image):
            self.n_restarts += 1
            return self._from_the_prior()
        return self._temper_in(everything=False)

    def _from_the_prior(self) -> bool:
        """Draw the cloud afresh from the prior and temper every reading so far in."""
        self.particles = self.prior.sample(self.rng, self.n)
        self._restart_extra()
        self.log_w = np.full(self.n, -np.log(self.n))
        self.log_evidence = 0.0
        self._prev_ll, self._last_ll = self._loglik_parts(self.state())
        return self._temper_in(everything=True)

    _KEPT = ("particles", "log_w", "_prev_ll", "_last_ll", "log_evidence", "n_fallback", "n_stages",
             "move_acceptance")

    def _kept(self) -> dict:
        """What :meth:`second_opinion` puts back if the fresh cloud loses (a subclass adds its own)."""
        return {k: getattr(self, k) for k in self._KEPT}

    def second_opinion(self) -> bool:
        """Before a stop: a second cloud drawn from the prior with every reading so far tempered in.
        A cloud that lost the target's mode early (resampling can empty a mode that later readings
        favour, and moves do not jump between modes) explains the readings far less well than one
        that has it: the second cloud replaces this one if its estimate of p(readings) is larger by
        a factor ``exp(MOVE_EVIDENCE_MARGIN)``. Returns whether it did. Resample-move only."""
        if self.jitter != "move" or not self.history:
            return False
        kept = self._kept()
        fallback = self._from_the_prior()
        if not fallback and self.log_evidence > kept["log_evidence"] + MOVE_EVIDENCE_MARGIN:
            self.n_second_opinions += 1
            return True
        for k, v in kept.items():
            setattr(self, k, v)
        return False

    def _lost(self, z, ave, var, image) -> bool:
        """Whether no particle, predicting ``ave``, ``var``, explains the readings ``z`` within
        ``MOVE_LOST_SIGMA`` sd (the least misfit of their mean, the readings at a rail left out)."""
        free = z[np.abs(z) < image.rail_v - RAIL_TOL_V]
        if not free.size or (self.clutter is not None and self.clutter.mode == "unknown"):
            return False                # a robust likelihood expects readings many sd off
        r = np.abs(free.mean() - ave) / np.sqrt(var / free.size)
        return bool(np.isfinite(r).any() and np.nanmin(r) > MOVE_LOST_SIGMA)

    def _restart_extra(self) -> None:
        """Draw afresh from the prior whatever a subclass's particles carry beside x and y."""

    def _temper_in(self, *, everything: bool) -> bool:
        """Bring in the last reading's likelihood (or, ``everything``, every reading's, from the
        prior) by tempering stages; returns whether it fell back to uniform weights."""
        done, stages = 0.0, 0
        while True:
            inc = self._prev_ll + self._last_ll if everything else self._last_ll
            rest = 1.0 - done
            delta = rest * self._beta(inc * rest, frac=MOVE_ESS_FRAC)
            if stages >= MOVE_MAX_STAGES:
                delta = rest
            lw = self.log_w + delta * inc
            total = _logsumexp(lw)
            if not np.isfinite(total):
                self.n_fallback += 1
                self.log_w = np.full(self.n, -np.log(self.n))
                self.log_evidence = -np.inf        # no particle explains the readings
                return True
            self.log_evidence += total             # log of this stage's share of p(readings)
            self.log_w = lw - total
            done += delta
            if done >= 1.0 - 1e-12:
                return False
            stages += 1
            self.n_stages += 1
            self._resample_move(power_prev=done if everything else 1.0, power_last=done)

    def _resample_move(self, weights=None, power_prev: float = 1.0, power_last: float = 1.0) -> None:
        """Resampling, then ``n_moves`` Metropolis-Hastings steps on the posterior of every reading
        (the readings before the last update's at ``power_prev``, the last's at ``power_last``): a
        Gaussian random walk scaled to the weighted cloud."""
        w = self.weights if weights is None else np.asarray(weights, float)
        s0 = self.state()
        mu = w @ s0
        d = s0 - mu
        cov = (d * w[:, None]).T @ d
        self._take(self._indices(w))
        self.log_w = np.full(self.n, -np.log(self.n))
        if not self.history:
            return
        s = self.state()
        dim = s.shape[1]
        lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
        root = vec * np.sqrt(np.maximum(lam, 0.0) * MOVE_SCALE_SQ / dim)   # proposal step = root @ eps
        lp = self.log_prior(s) + power_prev * self._prev_ll + power_last * self._last_ll
        accepted = 0
        for _ in range(self.n_moves):
            prop = s + self.rng.standard_normal(s.shape) @ root.T
            lp_prop = self.log_prior(prop)
            prev, last = np.full(len(s), -np.inf), np.full(len(s), -np.inf)
            ok = np.isfinite(lp_prop)
            if ok.any():
                prev[ok], last[ok] = self._loglik_parts(prop[ok])
            lp_prop = lp_prop + power_prev * prev + power_last * last
            take = (np.log(self.rng.random(len(s))) < lp_prop - lp) | (~np.isfinite(lp) & np.isfinite(lp_prop))
            s[take] = prop[take]
            lp[take] = lp_prop[take]
            self._prev_ll[take] = prev[take]
            self._last_ll[take] = last[take]
            accepted += int(take.sum())
        self.move_acceptance = accepted / float(self.n * self.n_moves)
        self._set_state(s)
