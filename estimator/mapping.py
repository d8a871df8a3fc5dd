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
in the new residual. Once an object's atom is chosen its depth is made continuous between the
dictionary's steps (:func:`interpolate_depth`: its image interpolated between its atom's and the
neighbour's in depth). Chi^2 is under a noise model of the amplifier's noise plus the dictionary's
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

The code, by idea (every public name is importable from here): the dictionary
(``estimator.map_dictionary``: AtomImage, Atom, Atoms), the model and its joint fit
(``estimator.map_model``: FoundObject, predict, the explored area, the noise model, the threshold,
_solve, rank_atoms), the identity of a found object (``estimator.map_identify``), the explorer's
information and the raster (``estimator.map_explore``), the scores (``estimator.map_score``), and
the search with its model selection, :func:`fit_map`, here.
"""

from __future__ import annotations

import numpy as np

from electrolocation.estimator.map_dictionary import Atom, AtomImage, Atoms  # noqa: F401
from electrolocation.estimator.map_explore import amplitude_variances, information_gain, raster_path  # noqa: F401
from electrolocation.estimator.map_identify import identify  # noqa: F401
from electrolocation.estimator.map_model import (  # noqa: F401
    EDGE_M, EXTRA_PARAMETER_CHI2, FALSE_ALARM, MAX_SD_M, MERGE_M, MODEL_ERROR, MODEL_ERROR_LENGTH_M, PRIOR_AMPLITUDE, REACH_M,
    RESOLUTION_CELL_M, TOP_ATOMS, FoundObject, _copy, _refine, _solve, _valid, candidate_grid, class_name, design,
    detection_threshold, explored_box, in_box, interpolate_depth, neighbours, noise_variance, object_depth_m,
    object_gradient, object_reading, object_size_m, predict, rank_atoms, spatial_covariance)
from electrolocation.estimator.map_score import ospa, precision_recall  # noqa: F401


def fit_map(carriage_xy_m, readings_v, atoms: Atoms, grid_xy_m, *, sigma_v: float, rail_v: float,
            max_objects: int = 10, detect_chi2: float | None = None, design_matrix=None,
            refine_each: bool = True, reach_m: float = REACH_M, model_error: float = MODEL_ERROR,
            false_alarm: float = FALSE_ALARM, notes: list | None = None,
            identify_objects: bool = True, depth_between_atoms: bool = True,
            spatial_m: float | None = MODEL_ERROR_LENGTH_M) -> list[FoundObject]:
    """The objects that explain the readings (module docstring), strongest first.

    carriage_xy_m: (N, 2) where each reading was taken; readings_v: (N,) [V]. ``refine_each``
    False refines once, after the greedy search, and skips the pruning (quicker, for the
    explorer's interim maps). ``detect_chi2``: the threshold on 2 log LR for one more object
    (default :func:`detection_threshold` at ``false_alarm``). ``design_matrix``: (S, N, G) of the
    screening atoms (:func:`design`). ``notes``: if a list, each object the fit found but does not
    report is appended to it as (xy_m, reason). ``depth_between_atoms``: each sphere's or capsule's
    depth continuous between the dictionary's steps (:func:`interpolate_depth`) once its atom is chosen.
    ``spatial_m``: the reported sd the larger of the Fisher sd and the residuals' spatial covariance
    over that length (:func:`spatial_covariance`; None: the Fisher sd).
    """
    c = np.atleast_2d(np.asarray(carriage_xy_m, float))
    z = np.asarray(readings_v, float)
    box = explored_box(c, reach_m)
    inside = in_box(grid_xy_m, box)
    grid = grid_xy_m[inside]
    a = design(atoms, grid, c) if design_matrix is None else design_matrix[:, :, inside]      # (S, N, G)
    sd = np.sqrt(noise_variance(z, sigma_v, model_error))
    thr = detection_threshold(box, len(atoms.screen), false_alarm=false_alarm) if detect_chi2 is None \
        else float(detect_chi2)

    # the forward search adds spheres and columns only: a capsule's yaw and anisotropy fit a piece of
    # two objects' images as well, and a greedy step taken on that is not undone; a capsule replaces
    # an object where the revisits find it better
    no_yaw = np.array([not e.has_yaw for e in atoms.entries])

    def choose(objects, k, xy, free, current=None, allowed=None):
        """The best joint fit with object ``k`` (appended if k == len(objects)) at ``xy``, its atom
        among :func:`rank_atoms`'s (of the ``allowed`` atoms); ``current``: (fit, chi^2) to beat."""
        others = objects[:k] + objects[k + 1:]
        r = (z - predict(others, atoms, c, rail_v))[free]
        best = current
        # a capsule's yaw is one parameter more: it must lower chi^2 by EXTRA_PARAMETER_CHI2 more
        pen = lambda lv: EXTRA_PARAMETER_CHI2 if atoms.entries[lv].has_yaw else 0.0      # noqa: E731
        best_pen = None if current is None else current[1] + pen(objects[k].level)
        cands = [(lv, amp, yaw) for lv, _, amp, yaw in rank_atoms(atoms, xy, c[free], r, 1.0 / sd[free] ** 2,
                                                                allowed=allowed)]
        if k < len(objects):         # and the atoms one depth step above and below: a walk in depth
            o = objects[k]
            cands += [(lv, o.amplitude, o.yaw_rad) for lv in neighbours(atoms, o.level)
                      if lv is not None and lv not in [c_[0] for c_ in cands]]
        for lv, amp, yaw in cands:
            trial = list(objects)
            new = FoundObject(np.asarray(xy, float).copy(), lv, amp, yaw_rad=yaw)
            if k == len(objects):
                trial.append(new)
            else:
                if lv == objects[k].level:
                    continue
                trial[k] = new
            fit, chi2_lv, _ = _solve(trial, atoms, c, z, sd, rail_v, box)
            if best is None or chi2_lv + pen(lv) < best_pen - 1e-9:
                best, best_pen = (fit, chi2_lv), chi2_lv + pen(lv)
        if best is not None and depth_between_atoms:
            best = interpolate_depth(best[0], k, atoms, c, z, sd, rail_v, box, best[1])
        return best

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
            if not refine_each:
                objects.append(FoundObject(grid[g].copy(), int(atoms.screen[level]), float(num[level, g] / den[level, g])))
                continue
            # the atom by the joint fit of all readings (the rails' too), among those the residual favours
            got = choose(objects, len(objects), grid[g], free, allowed=no_yaw)
            if got is None:
                break
            objects = got[0]
        # an interim map (refine_each False) is for the explorer: a few iterations do
        objects, chi2, _ = _solve(objects, atoms, c, z, sd, rail_v, box, 50 if refine_each else 5)
        if not refine_each:
            return objects, chi2, []
        dropped = []
        for _ in range(4):
            objects, chi2 = prune(objects, chi2, dropped)
            # each object's atom once more, given the others (a choice made early can be bettered);
            # pruned and revisited again if any changed
            before = [o.level for o in objects]
            for k in range(len(objects)):
                objects, chi2 = choose(objects, k, objects[k].xy_m, free, (objects, chi2))
            if [o.level for o in objects] == before:
                break
        return objects, chi2, dropped

    def prune(objects, chi2, dropped):
        """Model selection, backwards: each object must lower chi^2 by the threshold against the best
        fit with it left out (the likelihood ratio against one object fewer); the weakest goes first."""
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
        return objects, chi2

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
    # exactly: reported once, at the strongest atom, the one whose image explains most of the readings
    # (its sum of (reading / sd)^2; amplitudes are in different atoms' units)
    strength = [float(np.sum((o.amplitude * object_reading(atoms, o, o.xy_m[None, :] - c, o.yaw_rad) / sd) ** 2))
                for o in objects]
    objects = [objects[i] for i in np.argsort(strength, kind="stable")[::-1]]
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
    if out and spatial_m:
        # the reported sd: the Fisher sd or, where larger, the residuals' spatial covariance
        robust = _solve(objects, atoms, c, z, sd, rail_v, box, 5, spatial_m=spatial_m)[0]
        for i, o in enumerate(objects):
            if any(o is p for p in out):
                o.cov_m2, o.amplitude_sd, o.yaw_sd_rad, o.fisher = (robust[i].cov_m2, robust[i].amplitude_sd,
                                                                   robust[i].yaw_sd_rad, robust[i].fisher)
    if identify_objects and out:
        # identified within the whole model: an atom merged into a stronger one still explains its part
        keep = [i for i, o in enumerate(objects) if any(o is p for p in out)]
        ided = identify(objects, atoms, c, z, sd, rail_v, box, only=set(keep))
        out = [ided[i] for i in keep]
    return out
