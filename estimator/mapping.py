"""Mapping every object: an unknown number of objects found from readings (``electrolocate map``).

The model. To first order the reading is linear in the objects (electrolocation.twin.field): each
object adds its own image, and a sphere's image depends on its depth and, through a factor,
on its size and contrast (Eq. 1: chi a^3). A *dictionary* holds one image per depth level
(``Atoms``: a reference sphere's reading at sensor-frame offsets, from the physics layer), and
an object is (x, y, level, amplitude): its reading with the carriage at c is
amplitude x image_level(object - c). The sum is clipped at the rails.

Finding the objects (:func:`fit_map`) is greedy, like CLEAN in radio astronomy or matching
pursuit: on a grid of candidate positions at every level, the candidate that explains most of
the residual (the largest drop in chi^2 with its best amplitude) is added, all objects found so
far are refined together by least squares (scipy.optimize.least_squares, positions continuous,
with the rails), and the search goes on in the new residual. It stops when the best candidate
lowers chi^2 by less than ``detect_chi2`` (25: a 5-sigma detection), or at ``max_objects``. Each
object's position uncertainty is the Laplace approximation sigma^2 (J^T J)^-1 at the optimum.

Exploring (:func:`information_gain`): each step, the candidate move whose reading is expected to
tell most: the mutual information between the reading and (a) the amplitude of every candidate
object, each with the posterior variance left by the readings so far (a linear-Gaussian model,
atoms taken one at a time), which draws the carriage to unexplored ground, plus (b) the
position of every object already found (log det of the Fisher-information update), which brings
it back to pin them down. The baseline is a raster over the workspace.

Scoring against the truth (:func:`ospa`, :func:`precision_recall`): OSPA (Schuhmacher, Vo and Vo,
2008) and precision/recall of an optimal one-to-one matching at a distance threshold.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment, least_squares

DETECT_CHI2 = 25.0          # chi^2 drop for a detection: (5 sigma)^2
PRIOR_AMPLITUDE = 3.0       # prior sd of a candidate's amplitude, in reference spheres


@dataclass(frozen=True)
class Atoms:
    """The dictionary: one image per depth level of a reference object.

    ``images[l].lookup(rel)`` is the reading [V] (gain applied, no rails) of the reference object
    at depth ``depths_m[l]`` with the carriage at offset -rel; ``reference`` says what amplitude 1
    is (e.g. "12.7 mm perfect conductor"), ``strength_m3`` its chi a^3.
    """

    depths_m: tuple
    images: tuple = field(repr=False)
    reference: str = ""
    strength_m3: float = 1.0

    def reading(self, level: int, rel_xy_m) -> np.ndarray:
        return self.images[level].lookup(rel_xy_m)[0]

    def gradient(self, level: int, rel_xy_m, h_m: float = 2e-4) -> np.ndarray:
        """(..., 2) d reading / d rel [V/m] by central differences."""
        rel = np.asarray(rel_xy_m, float)
        gx = (self.reading(level, rel + [h_m, 0]) - self.reading(level, rel - [h_m, 0])) / (2 * h_m)
        gy = (self.reading(level, rel + [0, h_m]) - self.reading(level, rel - [0, h_m])) / (2 * h_m)
        return np.stack([gx, gy], axis=-1)


@dataclass
class FoundObject:
    xy_m: np.ndarray
    level: int
    amplitude: float
    cov_m2: np.ndarray = field(default_factory=lambda: np.full((2, 2), np.nan))
    depth_resolved: bool = False

    def sd_m(self) -> float:
        """sqrt(trace P) of the position, the paper's spread statistic for one object."""
        return float(np.sqrt(max(np.trace(self.cov_m2), 0.0))) if np.all(np.isfinite(self.cov_m2)) else float("nan")


def predict(objects, atoms: Atoms, carriage_xy_m, rail_v: float) -> np.ndarray:
    """(N,) readings [V] with the carriage at (N, 2) positions: the objects' images summed, clipped."""
    c = np.atleast_2d(np.asarray(carriage_xy_m, float))
    total = np.zeros(len(c))
    for o in objects:
        total += o.amplitude * atoms.reading(o.level, o.xy_m[None, :] - c)
    return np.clip(total, -rail_v, rail_v)


def candidate_grid(box, step_m: float, margin_m: float) -> np.ndarray:
    """(G, 2) candidate object positions on a square grid over ``box`` grown by ``margin_m``."""
    xs = np.arange(box.x_min_m - margin_m, box.x_max_m + margin_m + 1e-9, step_m)
    ys = np.arange(box.y_min_m - margin_m, box.y_max_m + margin_m + 1e-9, step_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.column_stack([gx.ravel(), gy.ravel()])


def design(atoms: Atoms, grid_xy_m, carriage_xy_m) -> np.ndarray:
    """(L, N, G) reading of a reference object at each level and grid point, for each carriage position."""
    c = np.atleast_2d(np.asarray(carriage_xy_m, float))
    rel = grid_xy_m[None, :, :] - c[:, None, :]
    return np.stack([atoms.reading(level, rel) for level in range(len(atoms.depths_m))])


def _refine(objects, atoms, c, z, sigma_v, rail_v) -> list[FoundObject]:
    """All objects' positions and amplitudes together, by least squares on the clipped sum."""
    if not objects:
        return objects
    x0 = np.concatenate([[*o.xy_m, o.amplitude] for o in objects])

    def parts(x):
        rel = [x[3 * i:3 * i + 2][None, :] - c for i in range(len(objects))]
        return rel, [atoms.reading(o.level, r) for o, r in zip(objects, rel)]

    def resid(x):
        _, reads = parts(x)
        total = sum(x[3 * i + 2] * r for i, r in enumerate(reads))
        return (np.clip(total, -rail_v, rail_v) - z) / sigma_v

    def jacobian(x):
        rel, reads = parts(x)
        total = sum(x[3 * i + 2] * r for i, r in enumerate(reads))
        inside = (np.abs(total) < rail_v)[:, None] / sigma_v      # the rails flatten the sum
        cols = []
        for i, o in enumerate(objects):
            g = atoms.gradient(o.level, rel[i])                     # d reading / d object position
            cols += [x[3 * i + 2] * g[:, 0:1], x[3 * i + 2] * g[:, 1:2], reads[i][:, None]]
        return np.hstack(cols) * inside

    sol = least_squares(resid, x0, jac=jacobian, x_scale=np.tile([0.005, 0.005, 1.0], len(objects)),
                        max_nfev=50 * len(x0))
    jac = sol.jac
    try:
        cov = np.linalg.pinv(jac.T @ jac)
    except np.linalg.LinAlgError:
        cov = np.full((len(x0), len(x0)), np.nan)
    out = []
    for i, o in enumerate(objects):
        out.append(FoundObject(sol.x[3 * i:3 * i + 2].copy(), o.level, float(sol.x[3 * i + 2]),
                               cov[3 * i:3 * i + 2, 3 * i:3 * i + 2].copy(), o.depth_resolved))
    return out


def fit_map(carriage_xy_m, readings_v, atoms: Atoms, grid_xy_m, *, sigma_v: float, rail_v: float,
            max_objects: int = 10, detect_chi2: float = DETECT_CHI2, design_matrix=None,
            refine_each: bool = True) -> list[FoundObject]:
    """The objects that explain the readings (module docstring), strongest first.

    carriage_xy_m: (N, 2) where each reading was taken; readings_v: (N,) [V]. ``refine_each``
    False refines once, after the greedy search (quicker, for the explorer's interim maps).
    """
    c = np.atleast_2d(np.asarray(carriage_xy_m, float))
    z = np.asarray(readings_v, float)
    a = design(atoms, grid_xy_m, c) if design_matrix is None else design_matrix      # (L, N, G)
    free = np.abs(z) < rail_v - 1e-6              # amplitudes from the readings inside the rails
    objects: list[FoundObject] = []
    for _ in range(max_objects):
        r = (z - predict(objects, atoms, c, rail_v))[free]
        af = a[:, free, :]
        num = np.einsum("lng,n->lg", af, r)
        den = np.einsum("lng,lng->lg", af, af) + 1e-30
        gain = num * num / den / sigma_v ** 2       # chi^2 drop with the best amplitude
        # candidates on top of an object already found explain nothing new
        for o in objects:
            gain[:, np.linalg.norm(grid_xy_m - o.xy_m, axis=1) < 0.006] = 0.0
        level, g = np.unravel_index(int(np.argmax(gain)), gain.shape)
        if gain[level, g] < detect_chi2:
            break
        others = np.delete(gain[:, g], level)
        resolved = bool(len(others) == 0 or gain[level, g] - others.max() >= 4.0)   # 2 sigma between levels
        objects.append(FoundObject(grid_xy_m[g].copy(), int(level), float(num[level, g] / den[level, g]),
                                   depth_resolved=resolved))
        if refine_each:
            objects = _refine(objects, atoms, c, z, sigma_v, rail_v)
    return objects if refine_each else _refine(objects, atoms, c, z, sigma_v, rail_v)


def amplitude_variances(a_levels, sigma_v: float, prior_sd: float = PRIOR_AMPLITUDE) -> np.ndarray:
    """(L, G) posterior variance of each candidate's amplitude, taken alone, given design rows (L, N, G)."""
    return 1.0 / (1.0 / prior_sd ** 2 + np.einsum("lng,lng->lg", a_levels, a_levels) / sigma_v ** 2)


def information_gain(options_xy_m, atoms: Atoms, grid_xy_m, variances, found, *, sigma_v: float) -> np.ndarray:
    """(K,) expected information [nats] of one reading at each option (module docstring)."""
    opts = np.atleast_2d(np.asarray(options_xy_m, float))
    a = design(atoms, grid_xy_m, opts)                                  # (L, K, G)
    explore = 0.5 * np.log1p(variances[:, None, :] * a * a / sigma_v ** 2).sum(axis=(0, 2))
    pin = np.zeros(len(opts))
    for o in found:
        if not np.all(np.isfinite(o.cov_m2)):
            continue
        j = o.amplitude * atoms.gradient(o.level, o.xy_m[None, :] - opts)     # (K, 2)
        # log det(I + P j j^T / s^2) = log(1 + j^T P j / s^2)
        pin += 0.5 * np.log1p(np.einsum("ki,ij,kj->k", j, o.cov_m2, j) / sigma_v ** 2)
    return explore + pin


def raster_path(box, spacing_m: float) -> np.ndarray:
    """(N, 2) a boustrophedon over ``box`` with rows and columns ``spacing_m`` apart."""
    nx = int(np.floor((box.x_max_m - box.x_min_m) / spacing_m + 1e-9)) + 1
    ny = int(np.floor((box.y_max_m - box.y_min_m) / spacing_m + 1e-9)) + 1
    xs = box.x_min_m + (box.x_max_m - box.x_min_m - (nx - 1) * spacing_m) / 2 + np.arange(nx) * spacing_m
    ys = box.y_min_m + (box.y_max_m - box.y_min_m - (ny - 1) * spacing_m) / 2 + np.arange(ny) * spacing_m
    rows = [np.column_stack([xs if i % 2 == 0 else xs[::-1], np.full(nx, y)]) for i, y in enumerate(ys)]
    return np.vstack(rows)


# ------------------------------------------------------------------------------------ scoring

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
