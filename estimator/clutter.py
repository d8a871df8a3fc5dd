"""A target among clutter: what the particle filter does with objects other than the target.

Three modes (``electrolocate locate --clutter``; docs/clutter.md measures them):

* ``known``: the clutter's map is given, the target's position is not. The field is linear in
  the objects to first order (electrolocation.twin.field), so the reading with the carriage at c
  and the target at p is the clutter's reading b(c) plus the target's, and the amplifier clips
  the sum: ave = clip(b(c) + G s_target(p - c)). b(c) is one number per carriage position,
  computed once per position along the path (and for each candidate move) by the physics layer
  and handed in as ``background``; the target's part comes from its electric image, made
  without the rails (``linear`` model image), per particle.
* ``unknown``: nobody knows where the stones are. The image of the target alone predicts the
  readings, and the likelihood is a Student-t of ``nu`` degrees of freedom with the image's
  scale instead of a Gaussian (:func:`log_likelihood_t`): a reading that a stone pushed several
  noise widths away costs a particle log(1 + r^2/nu) rather than r^2/2, so one stone does not
  wipe out the particles near the truth, while the target's large, consistent readings still
  decide. Why this and not a background term estimated from the readings: docs/clutter.md.
* ``ignore``: the image of the target alone and the paper's Gaussian, as if the tank were clear.

The estimator never computes a field: ``background`` is a callable from the physics layer
(electrolocation.twin.images.ClutterBackground).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.special import gammaln, stdtr

from electrolocation.estimator.likelihood import RAIL_TOL_V, log_likelihood

CLUTTER_MODES = ("known", "unknown", "ignore")
STUDENT_NU = 4.0        # docs/clutter.md: fitted to clutter residuals, 3-6 over 5-50 stones; 4 for all


@dataclass(frozen=True)
class ClutterModel:
    """How the filter treats objects other than the target (module docstring).

    ``background``: (n, 2) carriage positions [m] -> (n,) output [V] of the known clutter
    alone, before the rails (mode ``known`` only). ``nu``: the Student-t's degrees of freedom
    (mode ``unknown``).
    """

    mode: str = "ignore"
    background: Callable | None = field(default=None, compare=False, repr=False)
    nu: float = STUDENT_NU

    def __post_init__(self):
        if self.mode not in CLUTTER_MODES:
            raise ValueError(f"ClutterModel.mode must be one of {CLUTTER_MODES}, got {self.mode!r}")
        if (self.mode == "known") != (self.background is not None):
            raise ValueError("ClutterModel: mode 'known' needs a background, and only it takes one")
        if not (np.isfinite(self.nu) and self.nu > 0):
            raise ValueError(f"ClutterModel.nu must be > 0, got {self.nu!r}")

    def predict_ave(self, target_ave_v, carriage_xy_m, rail_v: float) -> np.ndarray:
        """The readings' mean: the target's part (..., M) plus the clutter's at the carriage
        positions ((2,) for one, (K, 2) for K candidate moves: one per row), clipped at the rails."""
        ave = np.asarray(target_ave_v, float)
        if self.background is None:
            return ave
        c = np.asarray(carriage_xy_m, float)
        b = np.asarray(self.background(c.reshape(-1, 2)), float).reshape(c.shape[:-1])
        return np.clip(ave + b[..., None], -rail_v, rail_v)

    def log_likelihood(self, z_v, ave_v, var_v, *, rail_v: float) -> np.ndarray:
        """Log-likelihood per particle: Student-t for ``unknown``, else the filter's Gaussian."""
        if self.mode == "unknown":
            return log_likelihood_t(z_v, ave_v, var_v, rail_v=rail_v, nu=self.nu)
        return log_likelihood(z_v, ave_v, var_v, rail_v=rail_v)


def log_likelihood_t(z_v, ave_v, var_v, *, rail_v: float, nu: float = STUDENT_NU) -> np.ndarray:
    """Sum over readings of log t_nu((z - ave) / sd) / sd, sd = sqrt(var); censored at the rails
    like the Gaussian (a reading at +rail: log P(t > (rail - ave) / sd)).

    Args:
        z_v: (R,) readings [V], no NaN.
        ave_v, var_v: (...) predicted mean [V] and scale^2 [V^2] per particle.
    Returns:
        (...) log-likelihoods.
    """
    z = np.atleast_1d(np.asarray(z_v, float))
    ave = np.asarray(ave_v, float)
    sd = np.sqrt(np.asarray(var_v, float))
    out = np.zeros(np.broadcast(ave, sd).shape)
    hi = z >= rail_v - RAIL_TOL_V
    lo = z <= -rail_v + RAIL_TOL_V
    const = gammaln((nu + 1) / 2) - gammaln(nu / 2) - 0.5 * np.log(nu * np.pi)
    for zr in z[~(hi | lo)]:
        t = (zr - ave) / sd
        out += const - np.log(sd) - 0.5 * (nu + 1) * np.log1p(t * t / nu)
    if hi.any():
        out += hi.sum() * np.log(np.maximum(stdtr(nu, (ave - rail_v) / sd), 1e-300))
    if lo.any():
        out += lo.sum() * np.log(np.maximum(stdtr(nu, (-rail_v - ave) / sd), 1e-300))
    return out
