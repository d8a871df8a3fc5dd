"""The map's model and its fit (electrolocation.estimator.mapping): a found object, the readings
predicted from a set of objects (their images summed, clipped at the rails), the explored area, the
noise model and the likelihood-ratio threshold, and the joint least-squares fit of all objects
(:func:`_solve`) with the choice of atoms worth trying (:func:`rank_atoms`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from electrolocation.estimator.map_dictionary import Atom, Atoms

FALSE_ALARM = 0.01          # probability of one spurious object per map under the noise model
RESOLUTION_CELL_M = 0.010   # independent candidate positions: one per 10 mm square (an image's core is 20-40 mm wide)
MODEL_ERROR = 0.07          # the dictionary's relative error against the exact field: the 90th percentile of the best atom's residual over off-grid spheres and capsules (bench/map_report.py --atom-error 40: median 0.017, max 0.12; docs/clutter.md)
REACH_M = 0.020             # sensing reach beyond the readings: the explored area is their bounding box grown by it
MERGE_M = 0.010             # atoms closer than this are one object (the smallest objects mapped are 12.7 mm across)
MAX_SD_M = 0.005            # an object whose position's sd exceeds this is not localised, so not reported (a third of 15 mm)
EDGE_M = 0.001              # an object fitted within this of the explored area's edge is not reported
PRIOR_AMPLITUDE = 3.0       # prior sd of a candidate's amplitude, in reference objects
MODEL_ERROR_LENGTH_M = 0.040  # the dictionary's error is smooth over an image's core (20-40 mm wide): readings closer than this share some of it (the bandwidth of spatial_covariance's Bartlett kernel, twice the error's 20 mm correlation: the kernel falls linearly to 0 where the correlation has not)
TOP_ATOMS = 3               # atoms tried by a joint fit at each choice, the best by their one-object gain (+ each class's best)


@dataclass
class FoundObject:
    xy_m: np.ndarray
    level: int
    amplitude: float
    cov_m2: np.ndarray = field(default_factory=lambda: np.full((2, 2), np.nan))
    depth_resolved: bool = False
    yaw_rad: float = 0.0
    amplitude_sd: float = float("nan")
    yaw_sd_rad: float = float("nan")
    identity: dict | None = None       # :func:`identify`: class probabilities, size and depth with their sd
    fisher: dict | None = None         # with a spatial covariance (:func:`_solve`): the Fisher sd it replaced
    level2: int | None = None          # the depth neighbour of ``level`` the object lies towards (:func:`interpolate_depth`)
    depth_t: float = 0.0               # its image (1 - t) x level's + t x level2's: its depth between the two atoms'

    def sd_m(self) -> float:
        """sqrt(trace P) of the position, the paper's spread statistic for one object."""
        return float(np.sqrt(max(np.trace(self.cov_m2), 0.0))) if np.all(np.isfinite(self.cov_m2)) else float("nan")


def _copy(o: FoundObject, **kw) -> FoundObject:
    d = dict(xy_m=o.xy_m.copy(), level=o.level, amplitude=o.amplitude, depth_resolved=o.depth_resolved,
             yaw_rad=o.yaw_rad, level2=o.level2, depth_t=o.depth_t)
    d.update(kw)
    return FoundObject(**d)


def predict(objects, atoms: Atoms, carriage_xy_m, rail_v: float) -> np.ndarray:
    """(N,) readings [V] with the carriage at (N, 2) positions: the objects' images summed, clipped."""
    c = np.atleast_2d(np.asarray(carriage_xy_m, float))
    total = np.zeros(len(c))
    for o in objects:
        total += o.amplitude * object_reading(atoms, o, o.xy_m[None, :] - c, o.yaw_rad)
    return np.clip(total, -rail_v, rail_v)


def _mixed(atoms: Atoms, o: FoundObject, t: float, method: str, rel, yaw: float):
    f = getattr(atoms, method)
    out = f(o.level, rel, yaw_rad=yaw) if method != "reading" else f(o.level, rel, yaw)
    if o.level2 is None:
        return out
    other = f(o.level2, rel, yaw_rad=yaw) if method != "reading" else f(o.level2, rel, yaw)
    return (1.0 - t) * out + t * other


def object_reading(atoms: Atoms, o: FoundObject, rel_xy_m, yaw_rad: float, t: float | None = None) -> np.ndarray:
    """The reading of one object of amplitude 1 at offsets ``rel_xy_m``: its atom's image, or, for an
    object between two depths of the dictionary (``level2``), the images of the two atoms around
    it interpolated linearly in depth, (1 - t) x level's + t x level2's (:func:`interpolate_depth`)."""
    return _mixed(atoms, o, o.depth_t if t is None else t, "reading", rel_xy_m, yaw_rad)


def object_gradient(atoms: Atoms, o: FoundObject, rel_xy_m, yaw_rad: float) -> np.ndarray:
    """(..., 2) d :func:`object_reading` / d rel [V/m]."""
    return _mixed(atoms, o, o.depth_t, "gradient", rel_xy_m, yaw_rad)


def object_depth_m(atoms: Atoms, o: FoundObject) -> float:
    """The object's centre below the surface [m]: its atom's depth, or between the two atoms' (nan for a column)."""
    d = atoms.entries[o.level].depth_m
    if o.level2 is None:
        return float(d)
    return float((1.0 - o.depth_t) * d + o.depth_t * atoms.entries[o.level2].depth_m)


def candidate_grid(box, step_m: float, margin_m: float) -> np.ndarray:
    """(G, 2) candidate object positions on a square grid over ``box`` grown by ``margin_m``."""
    xs = np.arange(box.x_min_m - margin_m, box.x_max_m + margin_m + 1e-9, step_m)
    ys = np.arange(box.y_min_m - margin_m, box.y_max_m + margin_m + 1e-9, step_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.column_stack([gx.ravel(), gy.ravel()])


def design(atoms: Atoms, grid_xy_m, carriage_xy_m) -> np.ndarray:
    """(S, N, G) reading of each screening atom (``atoms.screen``) at each grid point, for each carriage position."""
    c = np.atleast_2d(np.asarray(carriage_xy_m, float))
    rel = grid_xy_m[None, :, :] - c[:, None, :]
    return np.stack([atoms.reading(level, rel) for level in atoms.screen])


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
    with no further object, 2 log LR for the best of M independent candidates (M = atoms x the
    explored area's resolution cells) exceeds it with probability ``false_alarm`` (Bonferroni over
    the M candidates, each a chi^2 with 1 degree of freedom: its amplitude)."""
    from scipy.stats import chi2
    area = max(box[1] - box[0], cell_m) * max(box[3] - box[2], cell_m)
    m = max(1.0, n_levels * area / cell_m ** 2)
    return float(chi2.isf(false_alarm / m, df=1))


def noise_variance(readings_v, sigma_v: float, model_error: float) -> np.ndarray:
    """(N,) the variance of each reading about the dictionary's prediction: the amplifier's noise
    plus the dictionary's own relative error (``model_error`` times the reading), which is what an
    object between the atoms' sizes and depths, or a shape not quite the atom's, leaves behind."""
    z = np.asarray(readings_v, float)
    return sigma_v ** 2 + (model_error * z) ** 2


def _solve(objects, atoms, c, z, sd, rail_v, box, nfev_per_parameter: int = 50, spatial_m: float | None = None):
    """All objects' positions, amplitudes (and a capsule's yaw) together, by least squares on the
    clipped sum, the positions bounded to ``box``, a perfect-contrast atom's amplitude to >= 0.
    Returns (objects, chi^2, covariance of the parameters or None). ``spatial_m``: each object's sd
    also from the residuals' spatial covariance over that length (:func:`spatial_covariance`),
    the larger of it and the Fisher sd reported."""
    if not objects:
        r = (np.clip(np.zeros(len(z)), -rail_v, rail_v) - z) / sd
        return [], float(r @ r), None
    blocks, k = [], 0
    lo, hi, x0, scale = [], [], [], []
    for o in objects:
        e = atoms.entries[o.level]
        mix = o.level2 is not None
        # parameters: x, y, amplitude, [depth t between level and level2], [yaw]
        ti = 3 if mix else None
        yi = (4 if mix else 3) if e.has_yaw else None
        n = 3 + mix + e.has_yaw
        blocks.append((k, n, ti, yi))
        k += n
        amp0 = o.amplitude if e.signed else max(o.amplitude, 1e-3)
        lo += [box[0], box[2], -np.inf if e.signed else 0.0] + ([0.0] if mix else []) + ([-np.inf] if e.has_yaw else [])
        hi += [box[1], box[3], np.inf] + ([1.0] if mix else []) + ([np.inf] if e.has_yaw else [])
        x0 += [o.xy_m[0], o.xy_m[1], amp0] + ([o.depth_t] if mix else []) + ([o.yaw_rad] if e.has_yaw else [])
        scale += [0.005, 0.005, max(abs(amp0), 0.1)] + ([0.3] if mix else []) + ([0.3] if e.has_yaw else [])
    lo, hi, x0 = np.array(lo), np.array(hi), np.array(x0)
    eps = 1e-6
    x0 = np.minimum(np.maximum(x0, lo + eps), hi - eps)

    last = {}

    def parts(x):
        # the residual and the Jacobian are asked at the same x in turn: the readings are computed once
        key = x.tobytes()
        if key in last:
            return last[key]
        out = []
        for o, (i, n, ti, yi) in zip(objects, blocks):
            rel = x[i:i + 2][None, :] - c
            yaw = x[i + yi] if yi is not None else 0.0
            t = x[i + ti] if ti is not None else 0.0
            out.append((rel, yaw, t, object_reading(atoms, o, rel, yaw, t)))
        last.clear()
        last[key] = out
        return out

    def resid(x):
        total = sum(x[b[0] + 2] * p[-1] for b, p in zip(blocks, parts(x)))
        return (np.clip(total, -rail_v, rail_v) - z) / sd

    def jacobian(x):
        ps = parts(x)
        total = sum(x[b[0] + 2] * p[-1] for b, p in zip(blocks, ps))
        inside = (np.abs(total) < rail_v)[:, None] / sd[:, None]     # the rails flatten the sum
        cols = []
        for o, (i, n, ti, yi), (rel, yaw, t, r) in zip(objects, blocks, ps):
            g = _mixed(atoms, o, t, "gradient", rel, yaw)               # d reading / d object position
            cols += [x[i + 2] * g[:, 0:1], x[i + 2] * g[:, 1:2], r[:, None]]
            if ti is not None:
                cols.append(x[i + 2] * (atoms.reading(o.level2, rel, yaw) - atoms.reading(o.level, rel, yaw))[:, None])
            if yi is not None:
                cols.append(x[i + 2] * _mixed(atoms, o, t, "yaw_slope", rel, yaw)[:, None])
        return np.hstack(cols) * inside

    sol = least_squares(resid, x0, jac=jacobian, bounds=(lo, hi), method="trf",
                        x_scale=np.array(scale), max_nfev=nfev_per_parameter * len(x0))
    info = sol.jac.T @ sol.jac                                      # the Fisher information (Gauss-Newton)
    cov = None
    if np.all(np.isfinite(info)):
        # the pseudo-inverse: a direction the readings do not constrain gets variance 0, which
        # _valid() refuses (an object in it is not reported), and leaves the others' marginals
        cov = np.linalg.pinv(info, rcond=1e-12)
    robust = None if (cov is None or spatial_m is None) else spatial_covariance(sol.jac, sol.fun, c, cov, spatial_m)
    out = []
    for o, (i, n, ti, yi) in zip(objects, blocks):
        p = np.full((2, 2), np.nan) if cov is None else cov[i:i + 2, i:i + 2].copy()
        amp_sd = float("nan") if cov is None else float(np.sqrt(max(cov[i + 2, i + 2], 0.0)))
        yaw = float(sol.x[i + yi]) if yi is not None else 0.0
        yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2                  # a capsule's yaw is modulo 180 degrees
        yaw_sd = float(np.sqrt(max(cov[i + yi, i + yi], 0.0))) if (yi is not None and cov is not None) else float("nan")
        fisher = None
        if robust is not None:
            # the larger of the two: the position's ellipse keeps the Fisher shape, scaled up where the
            # spatial estimate is larger; the amplitude's and yaw's variances each the larger
            fisher = {"cov_m2": p.copy(), "amplitude_sd": amp_sd, "yaw_sd_rad": yaw_sd}
            tr_f, tr_r = np.trace(p), np.trace(robust[i:i + 2, i:i + 2])
            if tr_f > 0 and tr_r > tr_f:
                p = p * (tr_r / tr_f)
            amp_sd = float(np.sqrt(max(cov[i + 2, i + 2], robust[i + 2, i + 2], 0.0)))
            if yi is not None:
                yaw_sd = float(np.sqrt(max(cov[i + yi, i + yi], robust[i + yi, i + yi], 0.0)))
        out.append(FoundObject(sol.x[i:i + 2].copy(), o.level, float(sol.x[i + 2]), p, o.depth_resolved,
                               yaw, amp_sd, yaw_sd, fisher=fisher, level2=o.level2,
                               depth_t=float(sol.x[i + ti]) if ti is not None else 0.0))
    return out, float(2 * sol.cost), cov


def spatial_covariance(jac, resid, c, cov, length_m: float) -> np.ndarray:
    """The parameters' covariance from the residuals, allowing them to be correlated between readings
    closer than ``length_m`` (Conley 1999's spatial HAC estimator, a sandwich): cov J^T (K o r r^T) J cov,
    J and r the whitened Jacobian and residuals at the fit, cov the inverse Fisher information,
    K_nm = (1 - |dx| / L)+ (1 - |dy| / L)+ the product Bartlett kernel of the carriage positions
    (positive semi-definite), scaled by N / (N - P) for the parameters fitted. Why: the noise model
    treats the dictionary's error (MODEL_ERROR) as independent between readings, but an object off the
    atoms' grid leaves the same error on every reading of its image's core, which does not average
    out over them; and a residual larger than the noise model says (an object not quite the atom's)
    widens it too. With the noise model right and no correlation it is the Fisher covariance on
    average (K = I: the heteroscedasticity-robust sandwich)."""
    c = np.atleast_2d(np.asarray(c, float))
    n, p = jac.shape
    k = (np.clip(1.0 - np.abs(c[:, None, 0] - c[None, :, 0]) / length_m, 0.0, None)
         * np.clip(1.0 - np.abs(c[:, None, 1] - c[None, :, 1]) / length_m, 0.0, None))
    jr = jac * resid[:, None]
    meat = jr.T @ k @ jr * (n / max(n - p, 1))
    return cov @ meat @ cov


def _refine(objects, atoms, c, z, sigma_v, rail_v, box=None, sd=None) -> list[FoundObject]:
    """All objects' positions and amplitudes together (see :func:`_solve`)."""
    c = np.atleast_2d(np.asarray(c, float))
    sd = np.full(len(z), sigma_v) if sd is None else sd
    box = (-np.inf, np.inf, -np.inf, np.inf) if box is None else box
    return _solve(objects, atoms, c, np.asarray(z, float), sd, rail_v, box)[0]


def rank_atoms(atoms: Atoms, xy_m, c, residual_v, weight, top: int = TOP_ATOMS,
               allowed=None) -> list[tuple[int, float, float, float]]:
    """The atoms most worth a joint fit for one more object at ``xy_m``: (level, gain, amplitude, yaw)
    by each atom's one-object drop in chi^2 on ``residual_v`` (weights ``weight``, 1 / variance),
    its amplitude (and a capsule's yaw) by linear least squares; a perfect-contrast atom whose best
    amplitude is negative is out. The ``top`` best, and the best of each (kind, material) not among them."""
    rel = np.asarray(xy_m, float)[None, :] - c
    scored = []
    for lv, e in enumerate(atoms.entries):
        if allowed is not None and not allowed[lv]:
            continue
        cols = [im.lookup(rel)[0] for im in e.images]
        yaw = 0.0
        if e.has_yaw:
            # the yaw of the unconstrained three-image fit, that turned by 90 degrees, and every 30 degrees
            x = np.column_stack(cols)
            m = x.T @ (weight[:, None] * x) + 1e-30 * np.eye(3)
            beta = np.linalg.lstsq(m, x.T @ (weight * residual_v), rcond=None)[0]
            y0 = 0.5 * float(np.arctan2(beta[2], beta[1]))
            yaws = [y0, y0 + np.pi / 2] + list(np.radians(np.arange(-90.0, 90.0, 30.0)))
        else:
            yaws = [0.0]
        best = None
        for yaw in yaws:
            col = cols[0] + (np.cos(2 * yaw) * cols[1] + np.sin(2 * yaw) * cols[2] if e.has_yaw else 0.0)
            den = float(col @ (weight * col)) + 1e-30
            num = float(col @ (weight * residual_v))
            amp = num / den
            if not e.signed and amp <= 0:
                continue
            if best is None or num * num / den > best[1]:
                best = (lv, num * num / den, amp, float((yaw + np.pi / 2) % np.pi - np.pi / 2))
        if best is not None:
            scored.append(best)
    scored.sort(key=lambda s: -s[1])
    out = scored[:top]
    have = {(atoms.entries[s[0]].kind, atoms.entries[s[0]].material) for s in out}
    for s in scored[top:]:
        key = (atoms.entries[s[0]].kind, atoms.entries[s[0]].material)
        if key not in have:
            have.add(key)
            out.append(s)
    return out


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


def object_size_m(atom: Atom, amplitude: float) -> float:
    """The diameter [m] of an object that reads ``amplitude`` times the atom, taken as the atom's
    contrast (a perfect conductor or insulator; a column's sign says which): a sphere or capsule
    scales as its volume (Eq. 1: chi a^3; the atom's shape is the reference's), a column as
    chi2 a^2. A weaker contrast reads as a smaller object: size and contrast are one number once
    the object is far enough for its image to be the dipole's."""
    a = abs(float(amplitude))
    return atom.diameter_m * (np.sqrt(a) if atom.kind == "column" else np.cbrt(a))


def class_name(atom: Atom, amplitude: float) -> tuple[str, str]:
    """(class, material) of an object fitted with ``atom``."""
    material = atom.material or ("conductor" if amplitude > 0 else "insulator")
    return atom.kind, material


def neighbours(atoms: Atoms, level: int) -> tuple[int | None, int | None]:
    """The atoms of the same kind, material, size and aspect just above and just below ``level``
    in depth (None where there is none)."""
    e = atoms.entries[level]
    fam = [(a.depth_m, i) for i, a in enumerate(atoms.entries)
           if (a.kind, a.material, a.diameter_m, a.aspect) == (e.kind, e.material, e.diameter_m, e.aspect)
           or (i == level)]
    fam = sorted(f for f in fam if np.isfinite(f[0]) or f[1] == level)
    idx = [i for _, i in fam].index(level)
    above = fam[idx - 1][1] if idx > 0 else None
    below = fam[idx + 1][1] if idx + 1 < len(fam) else None
    return above, below


EXTRA_PARAMETER_CHI2 = 2.0      # the penalty of a capsule's yaw in the class weights (Akaike: 2 per parameter)


def interpolate_depth(objects, k, atoms: Atoms, c, z, sd, rail_v, box, chi2):
    """Object ``k``'s depth made continuous between the dictionary's steps: its image becomes
    (1 - t) x its atom's + t x the neighbour's in depth (:func:`neighbours`) on the side the residual
    points to (where it grows with t), t in [0, 1] fitted with the rest (:func:`_solve`). A sphere's
    image changes smoothly with its depth, so between two depths 1.15x apart the interpolated image
    is the object's own to second order, where the nearer atom alone leaves its first-order error:
    a 38.1 mm sphere 1 mm between two atoms' depths leaves a systematic residual on its image's
    shoulders (40-60 mm out, 1-5 sigma readings the relative model error hardly covers) that a small
    object at the explored area's edge would otherwise take up. No penalty: the depth is a parameter of
    the object already, only no longer on a grid. Returns (objects, chi^2), the fit with the
    interpolation where it lowers chi^2, else the objects as given; ``level`` is kept the nearer atom."""
    o = objects[k]
    e = atoms.entries[o.level]
    if e.signed or o.level2 is not None:
        return objects, chi2
    nbs = [lv for lv in neighbours(atoms, o.level) if lv is not None]
    if not nbs:
        return objects, chi2
    pred = predict(objects, atoms, c, rail_v)
    free = np.abs(pred) < rail_v - 1e-6
    rel = o.xy_m[None, :] - c[free]
    here = atoms.reading(o.level, rel, o.yaw_rad)
    w_r = ((z - pred) / sd ** 2)[free]
    slope = [float(w_r @ (o.amplitude * (atoms.reading(lv, rel, o.yaw_rad) - here))) for lv in nbs]
    j = int(np.argmax(slope))
    if slope[j] <= 0:
        return objects, chi2
    trial = list(objects)
    trial[k] = _copy(o, level2=nbs[j], depth_t=0.25)
    fit, chi2_new, _ = _solve(trial, atoms, c, z, sd, rail_v, box)
    if not chi2_new < chi2 - 1e-9:
        return objects, chi2
    f = fit[k]
    if f.depth_t > 0.5:                 # nearer the neighbour: that is its atom
        f.level, f.level2, f.depth_t = f.level2, f.level, 1.0 - f.depth_t
    return fit, chi2_new
