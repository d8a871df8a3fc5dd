"""When to stop: the paper's spread rule, and a rule that also asks for one mode.

``trace`` (paper V-D): stop when sqrt(trace P) <= T (T = 10 mm in the paper).

``unimodal``: stop when sqrt(trace P) <= T **and** the weighted cloud is one mode. Aimed at the
confident wrong stops: a cloud split between the target and a second spot (the mirror of the
target about the carriage, where a sphere's image repeats itself, or any other pair of places the
readings so far cannot tell apart) can have a spread under T while its mean sits between the two,
or on the wrong one.

The test is a weighted two-cluster split along the cloud's principal axis (the direction in which
two modes inside a small spread must lie apart). Particles are projected on the axis of P's largest
eigenvalue and sorted; the split that maximises the between-cluster variance (weighted 1-D
2-means, solved exactly with cumulative sums, Otsu's criterion) gives two clusters with weights
w1, w2 and means m1, m2. Their separation in units of the pooled within-cluster sd,
``d = |m1 - m2| / sd_within``, is 2.65 for a Gaussian cloud and 3.46 for a uniform one, the
flattest one-mode cloud; two modes apart by more than a few of their own widths give large values.
The cloud counts as two modes when d > ``separation`` (4.0) with both clusters holding at least
``min_weight`` (5 %) of the belief.

Why a clustering rather than a mirror test about the carriage: the mirror symmetry of the image
(ave(-s) = ave(s)) holds for a sphere under a perfectly aligned sensor cross only; the map scene,
an ellipsoid, misaligned sensors or a tank wall break it, while the clustering looks at the belief
itself and catches every second mode, the mirror one included. It costs one sort of M values.
"""

from __future__ import annotations

import numpy as np

STOP_RULES = ("trace", "unimodal")
SEPARATION = 4.0
MIN_WEIGHT = 0.05


def split_along_principal_axis(particles_xy_m, weights) -> tuple[float, float]:
    """(d, minor weight) of the best two-cluster split of the weighted cloud (module docstring).
    d is 0 for a cloud with no spread or no admissible split."""
    p = np.asarray(particles_xy_m, float)
    w = np.asarray(weights, float)
    w = w / w.sum()
    mu = w @ p
    q = p - mu
    cov = (q * w[:, None]).T @ q
    lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
    if not lam[-1] > 0:
        return 0.0, 0.0
    x = q @ vec[:, -1]
    order = np.argsort(x, kind="stable")
    x, w = x[order], w[order]
    cw = np.cumsum(w)[:-1]
    cx = np.cumsum(w * x)[:-1]
    total_x = float(np.sum(w * x))
    var_total = float(np.sum(w * x ** 2) - total_x ** 2)
    ok = (cw >= MIN_WEIGHT) & (cw <= 1.0 - MIN_WEIGHT) & (x[1:] > x[:-1])
    if not ok.any() or not var_total > 0:
        return 0.0, 0.0
    w1, w2 = cw[ok], 1.0 - cw[ok]
    m1, m2 = cx[ok] / w1, (total_x - cx[ok]) / w2
    between = w1 * w2 * (m1 - m2) ** 2
    k = int(np.argmax(between))
    within = max(var_total - float(between[k]), 0.0)
    if within <= 0:
        return float("inf"), float(min(w1[k], w2[k]))
    return float(abs(m1[k] - m2[k]) / np.sqrt(within)), float(min(w1[k], w2[k]))


def is_unimodal(particles_xy_m, weights, *, separation: float = SEPARATION) -> bool:
    """True unless the weighted cloud splits into two modes (module docstring)."""
    d, _ = split_along_principal_axis(particles_xy_m, weights)
    return not d > separation


def should_stop(rule: str, spread_m: float, stop_m: float, particles_xy_m, weights) -> bool:
    """The stop decision of ``rule`` for a weighted cloud whose sqrt(trace P) is ``spread_m``."""
    if not spread_m <= stop_m:
        return False
    if rule == "trace":
        return True
    if rule == "unimodal":
        return is_unimodal(particles_xy_m, weights)
    raise ValueError(f"unknown stop rule {rule!r}; choose from {', '.join(STOP_RULES)}")
