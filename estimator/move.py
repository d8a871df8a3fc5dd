"""Resample-move: the particle filter whose cloud is the posterior of the readings themselves.

W. R. Gilks and C. Berzuini, "Following a moving target: Monte Carlo inference for dynamic Bayesian
models", 2001; N. Chopin, "A sequential particle filter method for static models", 2002.

The target does not move, so the exact posterior after k readings is the prior times the
likelihood of every reading taken, which the filter can evaluate at any point: it keeps each
update's carriage position, readings and image (``history``), and each particle's log-likelihood
of the readings before the last update (``_prev_ll``) and of the last's (``_last_ll``).

* The update is the plain censored Gaussian likelihood (the clutter's, with clutter;
  :func:`electrolocation.estimator.likelihood.reading_log_likelihood`), brought in by tempering
  stages: the largest power of it that keeps ``MOVE_ESS_FRAC`` (half) of M effective
  (:func:`~electrolocation.estimator.likelihood.largest_beta`), then resampling and moves at that
  power, until the power is 1. The kernel smoothing, the misfit tempering and the depletion guard
  of the importance filters play no part (this class has no such settings): the stages keep a
  cloud from collapsing onto the few particles that fit, without widening the belief.
* The moves: after resampling, each particle makes ``n_moves`` (3) Metropolis-Hastings steps on
  that posterior, a Gaussian random walk with covariance 2.38^2 / d times the weighted cloud's
  covariance over the whole state (d = 2, or 3 with the height: the heights move with x and y).
* A reading is taken at its word, and an outlier stays in the posterior (a robust likelihood, the
  clutter's ``unknown`` mode, is the way to doubt readings). A reading no particle explains within
  ``MOVE_LOST_SIGMA`` sd (:func:`~electrolocation.estimator.likelihood.least_misfit`; Gaussian
  likelihood only) starts the cloud again from the prior with every reading;
  :meth:`MoveFilter.second_opinion` does the same on request and keeps the fresh cloud if it
  explains the readings ``second_opinion_factor`` (100) times better (their estimates of
  p(readings), ``log_evidence``).
* The loop takes the estimate, P and the stop rule's cloud after the moves.

``compiled=True``: the likelihood of every reading at the proposals by one image lookup and the
compiled sum of :mod:`electrolocation.estimator.filter_kernels` (the numpy form's terms in its order),
where that is the filter's case (no clutter, x and y only, one image for every update).
"""

from __future__ import annotations

import numpy as np

from electrolocation.estimator.belief import Belief, UpdateInfo
from electrolocation.estimator.image import ElectricImage
from electrolocation.estimator.likelihood import (
    RAIL_TOL_V, largest_beta, least_misfit, logsumexp, reading_log_likelihood, weighted_cov,
)

# 2.38^2 / d, the random walk's optimal scale for a Gaussian target (Roberts, Gelman and Gilks 1997)
MOVE_SCALE_SQ = 2.38 ** 2
MOVE_ESS_FRAC = 0.5       # a tempering stage keeps at least half of M effective (the usual choice)
MOVE_MAX_STAGES = 30      # then the rest of the reading's likelihood is taken at once
MOVE_LOST_SIGMA = 5.0     # a reading no particle explains within this many sd: the cloud has lost the target
# a second cloud replaces the first if it explains the readings this many times better (the
# default of EstimatorConfig.second_opinion_factor, where its source and range are)
SECOND_OPINION_FACTOR = 100.0


def _filter_kernels():
    """The compiled likelihood of every reading (numba), imported when first needed (``compiled=True`` only)."""
    from electrolocation.estimator import filter_kernels
    return filter_kernels


class MoveFilter(Belief):
    """Resample-move (module docstring) over x, y (and the height with ``height``)."""

    jitter = "move"
    truncated_height_prior = True          # the moves' prior density is the truncated normal

    def __init__(self, image: ElectricImage, prior, rng: np.random.Generator, *, n_moves: int = 3,
                 second_opinion_factor: float = SECOND_OPINION_FACTOR, **kw):
        if int(n_moves) < 1:
            raise ValueError(f"MoveFilter: n_moves must be >= 1, got {n_moves!r}")
        if not (np.isfinite(second_opinion_factor) and second_opinion_factor >= 1):
            raise ValueError(f"MoveFilter: second_opinion_factor must be >= 1, got {second_opinion_factor!r}")
        super().__init__(image, prior, rng, **kw)
        self.n_moves = int(n_moves)
        # log of how many times better a second cloud must explain the readings to replace this one
        self.evidence_margin = float(np.log(second_opinion_factor))
        # every update's (carriage (2,), finite readings, image)
        self.history: list[tuple[np.ndarray, np.ndarray, ElectricImage]] = []
        self.move_acceptance = float("nan")              # the last resampling's acceptance rate
        # each particle's log-likelihood of the readings before the last update's, and of the last's
        self._prev_ll = np.zeros(self.n)
        self._last_ll = np.zeros(self.n)
        self.n_stages = 0                                # tempering stages (beyond one a reading)
        self.n_restarts = 0                              # starts again from the prior
        self.n_second_opinions = 0                       # second clouds that replaced the first (second_opinion)
        self.log_evidence = 0.0                          # the estimate of log p(every reading so far)

    # --- the state and its posterior -----------------------------------------------------------

    def set_state(self, s: np.ndarray) -> None:
        """Put the (M, d) states ``s`` in the cloud (the height's estimate: their mean)."""
        self.particles = np.ascontiguousarray(s[:, :2])
        if self.identity is not None:          # the last two columns (Belief.state)
            self.log_d = np.array(s[:, -2])
            self.cls = s[:, -1].astype(np.int64)
        if self.height is not None:
            self.depth = np.array(s[:, 2])
            self.depth_estimate_m = float(np.mean(self.depth))

    def take(self, idx: np.ndarray) -> None:
        """Keep the particles ``idx`` (resampling), with everything they carry."""
        self.particles = np.ascontiguousarray(self.particles[idx])
        self._prev_ll = self._prev_ll[idx]
        self._last_ll = self._last_ll[idx]
        if self.height is not None:
            self.depth = self.depth[idx]
        if self.identity is not None:
            self.log_d, self.cls = self.log_d[idx], self.cls[idx]

    def log_prior(self, s: np.ndarray) -> np.ndarray:
        """(M,) the prior's log-density of states ``s`` up to a constant: 0 in the box, -inf out;
        with the height, its Gaussian cut to the layers' range."""
        xy = np.where(self.prior.contains(s[:, :2], tol_m=0.0), 0.0, -np.inf)
        if self.identity is not None:
            if self.height is not None:
                xy = self.height.log_prior(s[:, 2], xy)
            return self.identity.log_prior(s[:, -2], s[:, -1].astype(np.int64), xy)
        return xy if self.height is None else self.height.log_prior(s[:, 2], xy)

    def step_predict(self, s, carriage_xy_m, image):
        """ave, var of states ``s`` for a reading with the carriage at ``carriage_xy_m``: the image's,
        with the clutter's reading added if there is clutter."""
        ave, var = self.exact_predict(s, carriage_xy_m, image)
        if self.clutter is not None:
            ave = self.clutter.predict_ave(ave, carriage_xy_m, image.rail_v)
        return ave, var

    def step_loglik(self, s, carriage_xy_m, z, image) -> np.ndarray:
        """(M,) the log-likelihood of one update's readings ``z`` at states ``s``."""
        ave, var = self.step_predict(s, carriage_xy_m, image)
        return reading_log_likelihood(z, ave, var, rail_v=image.rail_v, clutter=self.clutter)

    def loglik_parts(self, s) -> tuple[np.ndarray, np.ndarray]:
        """(M,) log-likelihoods at states ``s`` of every reading before the last update's, and of the last's."""
        if self.move_compiled():
            return self._loglik_parts_compiled(s)
        prev = np.zeros(len(s))
        for c, z, image in self.history[:-1]:
            prev = prev + self.step_loglik(s, c, z, image)
        c, z, image = self.history[-1]
        return prev, self.step_loglik(s, c, z, image)

    def move_compiled(self) -> bool:
        """Whether the likelihood of the readings runs on the compiled loop: asked for
        (``compiled=True``), no clutter, a belief over x and y alone, and every update at one image."""
        return (self.compiled and self.clutter is None and self.height is None and self.identity is None
                and all(im is self.history[0][2] for _, _, im in self.history))

    def _loglik_parts_compiled(self, s) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`loglik_parts` with one lookup of the states from every update's carriage position and
        the likelihoods summed by ``filter_kernels.history_loglik`` (in the same order)."""
        fk = _filter_kernels()
        image = self.history[0][2]
        n_h, n = len(self.history), len(s)
        carriages = np.array([c for c, _, _ in self.history], float).reshape(n_h, 2)
        rel = np.asarray(s, float)[None, :, :2] - carriages[:, None, :]
        ave, var = image.lookup(rel.reshape(-1, 2))
        sums, counts = np.zeros((n_h, 3)), np.zeros((n_h, 3), np.int64)
        rail = float(image.rail_v)
        for h, (_, z, _) in enumerate(self.history):
            s1, s2, _, nf, nh, nl = fk.reading_sums(z, rail, RAIL_TOL_V)
            sums[h, 0], sums[h, 1] = s1, s2
            counts[h] = nf, nh, nl
        prev, last = np.zeros(n), np.empty(n)
        fk.history_loglik(np.ascontiguousarray(ave, dtype=float).reshape(n_h, n),
                          np.ascontiguousarray(var, dtype=float).reshape(n_h, n), sums, counts, rail, prev, last)
        return prev, last

    # --- the update --------------------------------------------------------------------------

    def weigh(self, z, n_nan: int, n_cens: int, carriage_xy_m, image: ElectricImage) -> UpdateInfo:
        """The reading's likelihood brought in by tempering stages (each the largest power that keeps
        an effective sample of ``MOVE_ESS_FRAC`` M, then resampling and moves on the posterior at that
        power), the last stage's weights left for the loop. A reading no particle explains within
        ``MOVE_LOST_SIGMA`` sd means the cloud has lost the target: it starts again from the prior
        and tempers in every reading so far. The temper reported is 1: the reading's whole
        likelihood is in the belief at the end of its stages."""
        c = np.array(carriage_xy_m, float).reshape(2)
        if self.history:                                   # the last update is one of the earlier readings now
            self._prev_ll = self._prev_ll + self._last_ll
        self.history.append((c, np.array(z, float), image))
        ave, var = self.step_predict(self.state(), c, image)
        self._last_ll = reading_log_likelihood(z, ave, var, rail_v=image.rail_v, clutter=self.clutter)
        if self.lost(z, ave, var, image):
            self.n_restarts += 1
            fallback = self._from_the_prior()
        else:
            fallback = self._temper_in(everything=False)
        return UpdateInfo(int(z.size), n_nan, n_cens, fallback, self.ess(), float(np.max(self._last_ll)), 1.0)

    def lost(self, z, ave, var, image) -> bool:
        """Whether no particle, predicting ``ave``, ``var``, explains the readings ``z`` within
        ``MOVE_LOST_SIGMA`` sd (the least misfit of their mean, the readings at a rail left out)."""
        free = z[np.abs(z) < image.rail_v - RAIL_TOL_V]
        if not free.size or (self.clutter is not None and self.clutter.mode == "unknown"):
            return False                # a robust likelihood expects readings many sd off
        r_min = least_misfit(free, ave, var)
        return bool(np.isfinite(r_min) and r_min > MOVE_LOST_SIGMA)

    def _from_the_prior(self) -> bool:
        """Draw the cloud afresh from the prior and temper every reading so far in."""
        self.particles = self.prior.sample(self.rng, self.n)
        if self.height is not None:
            self.depth = self.height.draw(self.rng, self.n, truncated=self.truncated_height_prior)
        if self.identity is not None:
            self.log_d, self.cls = self.identity.draw(self.rng, self.n)
        self.equal_weights()
        self.log_evidence = 0.0
        self._prev_ll, self._last_ll = self.loglik_parts(self.state())
        return self._temper_in(everything=True)

    def _kept(self) -> dict:
        """What :meth:`second_opinion` puts back if the fresh cloud loses."""
        names = ["particles", "log_w", "_prev_ll", "_last_ll", "log_evidence", "n_fallback", "n_stages",
                 "move_acceptance"]
        if self.height is not None:
            names += ["depth", "depth_estimate_m"]
        if self.identity is not None:
            names += ["log_d", "cls"]
        return {k: getattr(self, k) for k in names}

    def second_opinion(self) -> bool:
        """Before a stop: a second cloud drawn from the prior with every reading so far tempered in.
        A cloud that lost the target's mode early (resampling can empty a mode that later readings
        favour, and moves do not jump between modes) explains the readings far less well than one
        that has it: the second cloud replaces this one if its estimate of p(readings) is larger by
        a factor ``second_opinion_factor`` (100). Returns whether it did."""
        if not self.history:
            return False
        kept = self._kept()
        fallback = self._from_the_prior()
        if not fallback and self.log_evidence > kept["log_evidence"] + self.evidence_margin:
            self.n_second_opinions += 1
            return True
        for k, v in kept.items():
            setattr(self, k, v)
        return False

    def _temper_in(self, *, everything: bool) -> bool:
        """Bring in the last reading's likelihood (or, ``everything``, every reading's, from the
        prior) by tempering stages; returns whether it fell back to uniform weights."""
        done, stages = 0.0, 0
        while True:
            inc = self._prev_ll + self._last_ll if everything else self._last_ll
            rest = 1.0 - done
            delta = rest * largest_beta(self.log_w, inc * rest, MOVE_ESS_FRAC * self.n)
            if stages >= MOVE_MAX_STAGES:
                delta = rest
            lw = self.log_w + delta * inc
            total = logsumexp(lw)
            if not np.isfinite(total):
                self.n_fallback += 1
                self.equal_weights()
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

    # --- the resampling and the moves ----------------------------------------------------------

    def resample(self, weights=None) -> None:
        """Resampling, then the moves on the posterior of every reading; leaves equal weights."""
        self._resample_move(weights)

    def _resample_move(self, weights=None, power_prev: float = 1.0, power_last: float = 1.0) -> None:
        """Resampling, then ``n_moves`` Metropolis-Hastings steps on the posterior of every reading
        (the readings before the last update's at ``power_prev``, the last's at ``power_last``): a
        Gaussian random walk scaled to the weighted cloud."""
        w = self.weights if weights is None else np.asarray(weights, float)
        if self.identity is not None:    # a yaw as offsets from its circular mean (a diameter as it is)
            self.log_d = self.identity.centred(self.log_d, w)
        cov = weighted_cov(self.state(), w)
        self.take(self.indices(w))
        self.equal_weights()
        if not self.history:
            return
        s = self.state()
        dim = s.shape[1]
        if self.identity is not None:      # the class column (the last) is discrete: no random walk (its own step below)
            cov[-1, :] = 0.0
            cov[:, -1] = 0.0
            dim -= 1
        lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
        root = vec * np.sqrt(np.maximum(lam, 0.0) * MOVE_SCALE_SQ / dim)   # proposal step = root @ eps
        lp = self.log_prior(s) + power_prev * self._prev_ll + power_last * self._last_ll
        accepted = 0
        for _ in range(self.n_moves):
            prop = s + self.rng.standard_normal(s.shape) @ root.T
            accepted += self._accept(s, lp, prop, power_prev, power_last)
        self.move_acceptance = accepted / float(self.n * self.n_moves)
        if self.identity is not None and self.identity.n_classes > 1:
            self._class_step(s, lp, power_prev, power_last)
        self.set_state(s)

    def _class_step(self, s, lp, power_prev: float, power_last: float) -> None:
        """One Metropolis-Hastings step on the class: each particle proposes one of the other
        classes, drawn uniformly (a symmetric proposal), with its position and diameter kept."""
        k = self.identity.n_classes
        cls = s[:, -1].astype(np.int64)
        prop = s.copy()
        prop[:, -1] = (cls + self.rng.integers(1, k, size=len(s))) % k
        self._accept(s, lp, prop, power_prev, power_last)

    def _accept(self, s, lp, prop, power_prev: float, power_last: float) -> int:
        """The Metropolis-Hastings test of a symmetric proposal ``prop`` against the particles ``s``
        (log target ``lp``, updated in place with ``s`` and the cached log-likelihoods); a proposal
        wins outright where the current state has no finite target. Returns how many moved."""
        lp_prop = self.log_prior(prop)
        prev, last = np.full(len(s), -np.inf), np.full(len(s), -np.inf)
        ok = np.isfinite(lp_prop)
        if ok.any():
            prev[ok], last[ok] = self.loglik_parts(prop[ok])
        lp_prop = lp_prop + power_prev * prev + power_last * last
        take = (np.log(self.rng.random(len(s))) < lp_prop - lp) | (~np.isfinite(lp) & np.isfinite(lp_prop))
        s[take] = prop[take]
        lp[take] = lp_prop[take]
        self._prev_ll[take] = prev[take]
        self._last_ll[take] = last[take]
        return int(take.sum())
