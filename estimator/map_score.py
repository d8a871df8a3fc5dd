"""Scoring a map against the truth (electrolocation.estimator.mapping): OSPA and matched
precision/recall."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment


def ospa(found_xy, truth_xy, *, cutoff: float, p: float = 1.0) -> float:
    """OSPA distance between two finite sets of points (same unit as ``cutoff``).

    With m <= n points: ((min over assignments of sum d_c^p + cutoff^p (n - m)) / n)^(1/p),
    d_c = min(d, cutoff); 0 for two empty sets.
    """
    x, y = np.reshape(found_xy, (-1, 2)), np.reshape(truth_xy, (-1, 2))
    if len(x) > len(y):
        x, y = y, x
    m, n = len(x), len(y)
    if n == 0:
        return 0.0
    if m == 0:
        return float(cutoff)
    d = np.minimum(np.linalg.norm(x[:, None, :] - y[None, :, :], axis=-1), cutoff) ** p
    rows, cols = linear_sum_assignment(d)
    return float(((d[rows, cols].sum() + cutoff ** p * (n - m)) / n) ** (1.0 / p))


def precision_recall(found_xy, truth_xy, *, threshold: float) -> dict:
    """Matched precision and recall: the one-to-one matching with most pairs within ``threshold``
    (then least total distance); {"matched", "precision", "recall", "mean_error", "pairs"}."""
    x, y = np.reshape(found_xy, (-1, 2)), np.reshape(truth_xy, (-1, 2))
    out = {"matched": 0, "precision": float("nan") if len(x) == 0 else 0.0,
           "recall": float("nan") if len(y) == 0 else 0.0, "mean_error": float("nan"), "pairs": []}
    if len(x) == 0 or len(y) == 0:
        return out
    d = np.linalg.norm(x[:, None, :] - y[None, :, :], axis=-1)
    big = 1e6 * (threshold + d.max() + 1.0)
    cost = np.where(d <= threshold, d, big)       # a pair beyond the threshold is worth less than any match
    rows, cols = linear_sum_assignment(cost)
    ok = d[rows, cols] <= threshold
    pairs = [(int(i), int(j), float(d[i, j])) for i, j in zip(rows[ok], cols[ok])]
    out.update(matched=len(pairs), precision=len(pairs) / len(x), recall=len(pairs) / len(y), pairs=pairs,
               mean_error=float(np.mean([e for _, _, e in pairs])) if pairs else float("nan"))
    return out
