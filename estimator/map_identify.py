"""Each found object's identity (electrolocation.estimator.mapping): its class, material, size,
depth and yaw with their sd, from the joint fits with its atom replaced by the alternatives."""

from __future__ import annotations

import numpy as np

from electrolocation.estimator.map_dictionary import Atoms
from electrolocation.estimator.map_model import (EXTRA_PARAMETER_CHI2, TOP_ATOMS, FoundObject, _solve, class_name,
                                                 neighbours, object_depth_m, object_size_m, predict,
                                                 rank_atoms)


def identify(objects, atoms: Atoms, c, z, sd, rail_v, box, *, top: int = TOP_ATOMS, only=None) -> list[FoundObject]:
    """Each object's class, size, depth and yaw with their sd: the joint fit with the object's atom
    replaced by each of the atoms :func:`rank_atoms` puts first at its position (the other objects
    refitted too), weighted by exp(-chi^2 / 2) (a capsule's yaw costs EXTRA_PARAMETER_CHI2, uniform
    prior over the atoms tried): P(class) is the weight of its atoms; the size's and depth's mean and
    sd are over the atoms, each with its Fisher sd (the size's from the amplitude's); the yaw's is the
    Fisher sd of the best capsule fit. ``objects`` is the whole model (every atom the fit kept);
    ``only``: the indices of those to identify (default all), the others staying in the model."""
    objects = list(objects)
    _, chi2_o, _ = _solve(objects, atoms, c, z, sd, rail_v, box)
    for k, o in enumerate(objects):
        if only is not None and k not in only:
            continue
        others = objects[:k] + objects[k + 1:]
        free = np.abs(z) < rail_v - 1e-6
        r = (z - predict(others, atoms, c, rail_v))[free]
        alts = {o.level: (o, None)}
        ranked = [(lv, amp, yaw) for lv, _, amp, yaw in rank_atoms(atoms, o.xy_m, c[free], r, 1.0 / sd[free] ** 2, top)]
        nb = neighbours(atoms, o.level)
        ranked += [(lv, o.amplitude, o.yaw_rad) for lv in nb if lv is not None]
        for lv, amp, yaw in ranked:
            if lv in alts:
                continue
            trial = list(objects)
            trial[k] = FoundObject(o.xy_m.copy(), lv, amp, depth_resolved=o.depth_resolved, yaw_rad=yaw)
            fit, chi2_lv, _ = _solve(trial, atoms, c, z, sd, rail_v, box)
            alts[lv] = (fit[k], chi2_lv)
        alts[o.level] = (o, chi2_o)
        rows = []
        for lv, (f, chi2_lv) in alts.items():
            e = atoms.entries[lv]
            pen = chi2_lv + (EXTRA_PARAMETER_CHI2 if e.has_yaw else 0.0)
            d = object_size_m(e, f.amplitude)
            rel_sd = f.amplitude_sd / abs(f.amplitude) if abs(f.amplitude) > 0 else np.inf
            d_sd = d * rel_sd / (2.0 if e.kind == "column" else 3.0)
            rows.append((pen, lv, f, d, d_sd))
        best = min(r_[0] for r_ in rows)
        w = np.array([np.exp(-0.5 * (r_[0] - best)) for r_ in rows])
        w /= w.sum()
        probs: dict = {}
        for wi, (_, lv, f, _, _) in zip(w, rows):
            key = "/".join(class_name(atoms.entries[lv], f.amplitude))
            probs[key] = probs.get(key, 0.0) + float(wi)
        chosen = class_name(atoms.entries[o.level], o.amplitude)
        same = [(wi, r_) for wi, r_ in zip(w, rows) if class_name(atoms.entries[r_[1]], r_[2].amplitude) == chosen]
        ws = np.array([s[0] for s in same])
        # all of the chosen class's weight underflowed (an alternative is far better): its atoms alike
        ws = ws / ws.sum() if ws.sum() > 0 else np.full(len(ws), 1.0 / len(ws))
        ds = np.array([s[1][3] for s in same])
        dsd = np.array([s[1][4] for s in same])
        d_mean = float(ws @ ds)
        d_var = float(ws @ (np.where(np.isfinite(dsd), dsd, 0.0) ** 2 + (ds - d_mean) ** 2))
        depths = np.array([object_depth_m(atoms, s[1][2]) for s in same])
        # the dictionary's depth steps: the truth is anywhere between the chosen atom's neighbours'
        # midpoints, uniformly (variance (half their span)^2 / 12), and the size moves with it
        up, down = (alts[lv][0] if lv is not None else o for lv in nb)
        eu, ed = (atoms.entries[f.level] for f in (up, down))
        half_span_depth = 0.5 * abs(eu.depth_m - ed.depth_m) if np.isfinite(eu.depth_m - ed.depth_m) else 0.0
        half_span_d = 0.5 * abs(object_size_m(eu, up.amplitude) - object_size_m(ed, down.amplitude))
        d_var += half_span_d ** 2 / 12.0
        if np.all(np.isfinite(depths)):
            dep_mean = float(ws @ depths)
            dep_sd = float(np.sqrt(ws @ (depths - dep_mean) ** 2 + half_span_depth ** 2 / 12.0))
        else:
            dep_mean, dep_sd = float("nan"), float("nan")
        e = atoms.entries[o.level]
        o.identity = {"class": chosen[0], "material": chosen[1], "p_class": float(probs["/".join(chosen)]),
                      "p": probs, "diameter_m": d_mean, "diameter_sd_m": float(np.sqrt(d_var)),
                      "depth_m": dep_mean, "depth_sd_m": dep_sd, "aspect": e.aspect if e.has_yaw else None,
                      "yaw_rad": o.yaw_rad if e.has_yaw else None, "yaw_sd_rad": o.yaw_sd_rad if e.has_yaw else None,
                      "atoms_tried": len(rows)}
        o.depth_resolved = bool(np.isfinite(dep_sd) and dep_sd < 0.003)
    return objects
