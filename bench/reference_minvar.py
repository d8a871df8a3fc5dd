"""Reference: a straightforward numpy implementation of one min-variance decision (paper IV).

Written from the paper's text, independently of electrolocation.estimator.controllers: for
every voter particle and every option, simulate the expected observation,
reweight the cloud with the Gaussian likelihood (censored at the rails), take
the spatial variance (trace of the weighted covariance, np.cov) and vote.
The image is interpolated with scipy's RegularGridInterpolator.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import RegularGridInterpolator
from scipy.stats import norm


def reference_decision(image, particles, options, *, rail_v: float, tol_v: float = 1e-6):
    """Returns (chosen option index, (K,) votes). Uses the image's off-grid policy and floor."""
    rgi_a = RegularGridInterpolator((image.x_m, image.y_m), image.ave_v, bounds_error=False, fill_value=None)
    rgi_v = RegularGridInterpolator((image.x_m, image.y_m), image.var_v, bounds_error=False, fill_value=None)

    def lookup(rel):
        a, v = rgi_a(rel), rgi_v(rel)
        off = ~image.inside(rel)
        if image.off_grid == "baseline":
            a[off], v[off] = 0.0, image.baseline_var_v2
        else:
            a2, v2 = image.lookup(rel[off])
            a[off], v[off] = a2, v2
        return a, np.maximum(v, image.var_floor_v2)

    k_opts, m = len(options), len(particles)
    preds = [lookup(particles - c) for c in options]
    votes = np.zeros(k_opts, int)
    for j in range(m):
        best, best_cost = 0, np.inf
        for k in range(k_opts):
            ave, var = preds[k]
            sd = np.sqrt(var)
            z = ave[j]
            if z >= rail_v - tol_v:
                w = norm.sf(rail_v, ave, sd)
            elif z <= -rail_v + tol_v:
                w = norm.cdf(-rail_v, ave, sd)
            else:
                w = norm.pdf(z, ave, sd)
            cost = np.trace(np.cov(particles.T, aweights=w, bias=True))
            if cost < best_cost:
                best, best_cost = k, cost
        votes[best] += 1
    return int(np.argmax(votes)), votes
