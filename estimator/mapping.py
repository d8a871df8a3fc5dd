"""Mapping every object: an unknown number of objects found from readings (``electrolocate map``).

The model. To first order the reading is linear in the objects (electrolocation.twin.field): each
object adds its own image, and a sphere's image depends on its depth and, through a factor,
on its size and contrast (Eq. 1: chi a^3). A *dictionary* holds one image per depth level
(``Atoms``: a reference sphere's reading at sensor-frame offsets, from the physics layer), and
an object is (x, y, level, amplitude): its reading with the carriage at c is
amplitude x image_level(object - c). The sum is clipped at the rails.

Finding the objects (:func:`fit_map`) is greedy, like CLEAN in radio astronomy or matching
pursuit, inside the *explored area* (:func:`explored_box`: the readings' bounding box grown by the
sensing reach, REACH_M): on a grid of candidate positions at every level there, the candidate that
explains most of the residual (the largest drop in chi^2 with its best amplitude) is added, its
level chosen by the joint least-squares fit of all objects found so far (scipy.optimize.least_squares,
positions continuous and bounded to the explored area, the rails applied), and the search goes on
in the new residual. Chi^2 is under a noise model of the amplifier's noise plus the dictionary's
relative error (:func:`noise_variance`, MODEL_ERROR). The rule for an object: 2 log LR against the
best fit with one object fewer is at least the threshold of :func:`detection_threshold` (a
FALSE_ALARM chance per map that noise alone passes it, Bonferroni over the candidates). The forward
search stops below it (or at ``max_objects``), then the weakest object is removed while it is below
it, and each object's level is revisited. An object whose covariance, the inverse of the fit's
Fisher information, is singular, or whose sd exceeds MAX_SD_M, or that sits on the explored area's
edge, is not reported; atoms closer than MERGE_M are reported as one object.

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

DETECT_CHI2 = 25.0          # the former fixed threshold, (5 sigma)^2; now detection_threshold()
FALSE_ALARM = 0.01          # probability of one spurious object per map under the noise model
RESOLUTION_CELL_M = 0.010   # independent candidate positions: one per 10 mm square (an image's core is 20-40 mm wide)
MODEL_ERROR = 0.20          # the dictionary's relative error (depth between levels, near field, shape); docs/clutter.md
REACH_M = 0.020             # sensing reach beyond the readings: the explored area is their bounding box grown by it
MERGE_M = 0.010             # atoms closer than this are one object (the smallest objects mapped are 12.7 mm across)
MAX_SD_M = 0.005            # an object whose position's sd exceeds this is not localised, so not reported (a third of 15 mm)
EDGE_M = 0.001              # an object fitted within this of the explored area's edge is not reported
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
    kinds: tuple = ()            # per level: "sphere" (default) or "column" (a vertical cylinder through the water)

    def kind(self, level: int) -> str:
        return self.kinds[level] if self.kinds else "sphere"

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


def explored_box(carriage_xy_m, reach_m: float):
    """(x_min, x_max, y_min, y_max) [m]: the bounding box of the readings grown by ``reach_m``, the
    sensing reach. An object's position is bounded to it during the fit."""
    c = np.atleast_2d(np.asarray(carriage_xy_m, float))
    return (float(c[:, 0].min() - reach_m), float(c[:, 0].max() + reach_m),
            float(c[:, 1].min() - reach_m), float(c[:, 1].max() + reach_m))


def in_box(xy_m, box, tol_m: float = 0.0) -> np.ndarray:
    xy = np.atleast_2d(np.asarray(xy_m, float))
    return ((xy[:, 0] >= box[0] - tol_m) & (xy[:, 0] <= box[1] + tol_m)
            & (xy[:, 1] >= box[2] - tol_m) & (xy[:, 1] <= box[3] + tol_m))


def detection_threshold(box, n_levels: int, *, false_alarm: float = FALSE_ALARM,
                        cell_m: float = RESOLUTION_CELL_M) -> float:
    """The likelihood-ratio threshold for one more object (module docstring): under the noise model
    with no further object, 2 log LR for the best of M independent candidates (M = levels x the
    explored area's resolution cells) exceeds it with probability ``false_alarm`` (Bonferroni over
    the M candidates, each a chi^2 with 1 degree of freedom: its amplitude)."""
    from scipy.stats import chi2
    area = max(box[1] - box[0], cell_m) * max(box[3] - box[2], cell_m)
    m = max(1.0, n_levels * area / cell_m ** 2)
    return float(chi2.isf(false_alarm / m, df=1))


def noise_variance(readings_v, sigma_v: float, model_error: float) -> np.ndarray:
    """(N,) the variance of each reading about the dictionary's prediction: the amplifier's noise
    plus the dictionary's own relative error (``model_error`` times the reading), which is what an
    object between depth levels, or a shape not quite the atom's, leaves behind."""
    z = np.asarray(readings_v, float)
    return sigma_v ** 2 + (model_error * z) ** 2


def _solve(objects, atoms, c, z, sd, rail_v, box):
    """All objects' positions and amplitudes together, by least squares on the clipped sum, the
    positions bounded to ``box``. Returns (objects, chi^2, covariance of the parameters or None)."""
    if not objects:
        r = (np.clip(np.zeros(len(z)), -rail_v, rail_v) - z) / sd
        return [], float(r @ r), None
    lo = np.tile([box[0], box[2], -np.inf], len(objects))
    hi = np.tile([box[1], box[3], np.inf], len(objects))
    eps = 1e-6
    x0 = np.concatenate([[*o.xy_m, o.amplitude] for o in objects])
    x0 = np.clip(x0, lo + eps, hi - eps)

    def parts(x):
        rel = [x[3 * i:3 * i + 2][None, :] - c for i in range(len(objects))]
        return rel, [atoms.reading(o.level, r) for o, r in zip(objects, rel)]

    def resid(x):
        _, reads = parts(x)
        total = sum(x[3 * i + 2] * r for i, r in enumerate(reads))
        return (np.clip(total, -rail_v, rail_v) - z) / sd

    def jacobian(x):
        rel, reads = parts(x)
        total = sum(x[3 * i + 2] * r for i, r in enumerate(reads))
        inside = (np.abs(total) < rail_v)[:, None] / sd[:, None]     # the rails flatten the sum
        cols = []
        for i, o in enumerate(objects):
            g = atoms.gradient(o.level, rel[i])                     # d reading / d object position
            cols += [x[3 * i + 2] * g[:, 0:1], x[3 * i + 2] * g[:, 1:2], reads[i][:, None]]
        return np.hstack(cols) * inside

    sol = least_squares(resid, x0, jac=jacobian, bounds=(lo, hi), method="trf",
                        x_scale=np.tile([0.005, 0.005, 1.0], len(objects)), max_nfev=50 * len(x0))
    info = sol.jac.T @ sol.jac                                      # the Fisher information (Gauss-Newton)
    cov = None
    if np.all(np.isfinite(info)):
        # the pseudo-inverse: a direction the readings do not constrain gets variance 0, which
        # _valid() refuses (an object in it is not reported), and leaves the others' marginals
        cov = np.linalg.pinv(info, rcond=1e-12)
    out = []
    for i, o in enumerate(objects):
        p = np.full((2, 2), np.nan) if cov is None else cov[3 * i:3 * i + 2, 3 * i:3 * i + 2].copy()
        out.append(FoundObject(sol.x[3 * i:3 * i + 2].copy(), o.level, float(sol.x[3 * i + 2]), p,
                               o.depth_resolved))
    return out, float(2 * sol.cost), cov


def _refine(objects, atoms, c, z, sigma_v, rail_v, box=None, sd=None) -> list[FoundObject]:
    """All objects' positions and amplitudes together (see :func:`_solve`)."""
    c = np.atleast_2d(np.asarray(c, float))
    sd = np.full(len(z), sigma_v) if sd is None else sd
    box = (-np.inf, np.inf, -np.inf, np.inf) if box is None else box
    return _solve(objects, atoms, c, np.asarray(z, float), sd, rail_v, box)[0]


def _valid(o: FoundObject, box, edge_m: float) -> str | None:
    """Why ``o`` cannot be reported, or None."""
    if not np.all(np.isfinite(o.cov_m2)):
        return "its position is not constrained by the readings (singular Fisher information)"
    ev = np.linalg.eigvalsh(o.cov_m2)
    if ev.min() <= 1e-12:          # an sd below 1 um: a direction the readings do not constrain
        return "its position's covariance is not positive definite"
    if not in_box(o.xy_m, (box[0] + edge_m, box[1] - edge_m, box[2] + edge_m, box[3] - edge_m))[0]:
        return "the fit puts it on the edge of the explored area (the evidence points beyond the readings)"
    return None


def fit_map(carriage_xy_m, readings_v, atoms: Atoms, grid_xy_m, *, sigma_v: float, rail_v: float,
            max_objects: int = 10, detect_chi2: float | None = None, design_matrix=None,
            refine_each: bool = True, reach_m: float = REACH_M, model_error: float = MODEL_ERROR,
            false_alarm: float = FALSE_ALARM, notes: list | None = None) -> list[FoundObject]:
    """The objects that explain the readings (module docstring), strongest first.

    carriage_xy_m: (N, 2) where each reading was taken; readings_v: (N,) [V]. ``refine_each``
    False refines once, after the greedy search, and skips the pruning (quicker, for the
    explorer's interim maps). ``detect_chi2``: the threshold on 2 log LR for one more object
    (default :func:`detection_threshold` at ``false_alarm``). ``notes``: if a list, each object
    the fit found but does not report is appended to it as (xy_m, reason).
    """
    c = np.atleast_2d(np.asarray(carriage_xy_m, float))
    z = np.asarray(readings_v, float)
    box = explored_box(c, reach_m)
    inside = in_box(grid_xy_m, box)
    grid = grid_xy_m[inside]
    a = design(atoms, grid, c) if design_matrix is None else design_matrix[:, :, inside]      # (L, N, G)
    sd = np.sqrt(noise_variance(z, sigma_v, model_error))
    thr = detection_threshold(box, len(atoms.depths_m), false_alarm=false_alarm) if detect_chi2 is None \
        else float(detect_chi2)

    def search(free):
        w = (1.0 / sd ** 2)[free]
        objects: list[FoundObject] = []
        for _ in range(max_objects):
            r = (z - predict(objects, atoms, c, rail_v))[free]
            af = a[:, free, :]
            num = np.einsum("lng,n->lg", af, w * r)
            den = np.einsum("lng,lng,n->lg", af, af, w) + 1e-30
            gain = num * num / den                     # drop in chi^2 (2 log LR) with the best amplitude
            # candidates on top of an object already found explain nothing new
            for o in objects:
                gain[:, np.linalg.norm(grid - o.xy_m, axis=1) < 0.006] = 0.0
            if gain.size == 0:
                break
            level, g = np.unravel_index(int(np.argmax(gain)), gain.shape)
            if gain[level, g] < thr:
                break
            others = np.delete(gain[:, g], level)
            resolved = bool(len(others) == 0 or gain[level, g] - others.max() >= 4.0)   # 2 sigma between levels
            if not refine_each:
                objects.append(FoundObject(grid[g].copy(), int(level), float(num[level, g] / den[level, g]),
                                           depth_resolved=resolved))
                continue
            # the level by the joint fit of all readings (the rails' too), not by the greedy gain alone
            best = None
            for lv in range(a.shape[0]):
                trial = objects + [FoundObject(grid[g].copy(), lv, float(num[lv, g] / den[lv, g]), depth_resolved=resolved)]
                fit, chi2_lv, _ = _solve(trial, atoms, c, z, sd, rail_v, box)
                if best is None or chi2_lv < best[1]:
                    best = (fit, chi2_lv)
            objects = best[0]
        objects, chi2, _ = _solve(objects, atoms, c, z, sd, rail_v, box)
        if not refine_each:
            return objects, chi2, []
        # model selection, backwards: each object must lower chi^2 by the threshold against the best
        # fit with it left out (the likelihood ratio against one object fewer); the weakest goes first
        dropped = []
        while objects:
            drops = []
            fits = []
            for k in range(len(objects)):
                rest, chi2_k, _ = _solve(objects[:k] + objects[k + 1:], atoms, c, z, sd, rail_v, box)
                drops.append(chi2_k - chi2)
                fits.append((rest, chi2_k))
            k = int(np.argmin(drops))
            reason = None if drops[k] >= thr else f"2 log LR {drops[k]:.1f} against one object fewer, below {thr:.1f}"
            if reason is None:
                bad = [(i, _valid(o, box, EDGE_M)) for i, o in enumerate(objects)]
                bad = [(i, why) for i, why in bad if why]
                if not bad:
                    break
                k, reason = bad[0]
                fits[k] = _solve(objects[:k] + objects[k + 1:], atoms, c, z, sd, rail_v, box)[:2]
            dropped.append((objects[k].xy_m.copy(), reason))
            objects, chi2 = fits[k]
        # each object's level once more, given the others (a greedy choice made early can be bettered)
        for k in range(len(objects)):
            for lv in range(len(atoms.depths_m)):
                if lv == objects[k].level:
                    continue
                trial = list(objects)
                trial[k] = FoundObject(objects[k].xy_m.copy(), lv, objects[k].amplitude, depth_resolved=objects[k].depth_resolved)
                fit, chi2_lv, _ = _solve(trial, atoms, c, z, sd, rail_v, box)
                if chi2_lv < chi2 - 1e-9:
                    objects, chi2 = fit, chi2_lv
        return objects, chi2, dropped

    # the forward search's candidates scored on the readings inside the rails, and on all readings
    # (a reading at a rail still says which sign and at least how much): the model of the better
    # penalised likelihood, chi^2 + threshold x objects (the rule the pruning applies), is kept
    runs = [search(np.abs(z) < rail_v - 1e-6)]
    if refine_each and np.any(np.abs(z) >= rail_v - 1e-6):
        runs.append(search(np.ones(len(z), bool)))
    objects, chi2, dropped = min(runs, key=lambda r: r[1] + thr * len(r[0]))
    if not refine_each:
        return objects
    if notes is not None:
        notes.extend(dropped)
    # atoms closer than MERGE_M are one object seen through a dictionary that cannot express it
    # exactly (between depth levels, or in the near field): reported once, at the strongest atom
    objects = sorted(objects, key=lambda o: -abs(o.amplitude))
    out: list[FoundObject] = []
    for o in objects:
        near = [p for p in out if np.linalg.norm(p.xy_m - o.xy_m) < MERGE_M]
        if near:
            near[0].depth_resolved = False
            if notes is not None:
                notes.append((o.xy_m.copy(), f"within {MERGE_M * 1e3:.0f} mm of a stronger atom: part of the same object"))
            continue
        if o.sd_m() > MAX_SD_M:
            if notes is not None:
                notes.append((o.xy_m.copy(), f"its position's sd {o.sd_m() * 1e3:.1f} mm exceeds {MAX_SD_M * 1e3:.0f} mm"))
            continue
        out.append(o)
    return out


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
