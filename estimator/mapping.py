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

FALSE_ALARM = 0.01          # probability of one spurious object per map under the noise model
RESOLUTION_CELL_M = 0.010   # independent candidate positions: one per 10 mm square (an image's core is 20-40 mm wide)
MODEL_ERROR = 0.07          # the dictionary's relative error against the exact field: the 90th percentile of the best atom's residual over off-grid spheres and capsules (bench/map_report.py --atom-error 40: median 0.017, max 0.12; docs/clutter.md)
REACH_M = 0.020             # sensing reach beyond the readings: the explored area is their bounding box grown by it
MERGE_M = 0.010             # atoms closer than this are one object (the smallest objects mapped are 12.7 mm across)
MAX_SD_M = 0.005            # an object whose position's sd exceeds this is not localised, so not reported (a third of 15 mm)
EDGE_M = 0.001              # an object fitted within this of the explored area's edge is not reported
PRIOR_AMPLITUDE = 3.0       # prior sd of a candidate's amplitude, in reference objects
TOP_ATOMS = 3               # atoms tried by a joint fit at each choice, the best by their one-object gain (+ each class's best)


class AtomImage:
    """An atom's reading [V] on an evenly spaced sensor-frame grid, read between the cells by cubic
    B-splines (scipy.ndimage.map_coordinates on prefiltered coefficients: smooth slopes for the least
    squares), 0 beyond the grid (where a reference object reads below the noise). The slopes are the
    bicubic interpolating spline's on the grid (scipy's RectBivariateSpline), interpolated alike."""

    def __init__(self, x_m, y_m, values):
        from scipy.interpolate import RectBivariateSpline
        from scipy.ndimage import spline_filter
        self.x_m, self.y_m = np.asarray(x_m, float), np.asarray(y_m, float)
        self.values = np.asarray(values, float)
        self._x0, self._dx = float(self.x_m[0]), float(self.x_m[1] - self.x_m[0])
        self._y0, self._dy = float(self.y_m[0]), float(self.y_m[1] - self.y_m[0])
        if not (np.allclose(np.diff(self.x_m), self._dx) and np.allclose(np.diff(self.y_m), self._dy)):
            raise ValueError("AtomImage: the grid must be evenly spaced")
        sp = RectBivariateSpline(self.x_m, self.y_m, self.values, kx=3, ky=3)
        grids = (self.values, sp(self.x_m, self.y_m, dx=1), sp(self.x_m, self.y_m, dy=1))
        self._coef = [spline_filter(g, order=3, mode="nearest") for g in grids]

    def _coords(self, rel_xy_m):
        rel = np.asarray(rel_xy_m, float)
        p = rel.reshape(-1, 2)
        ix = (p[:, 0] - self._x0) / self._dx
        iy = (p[:, 1] - self._y0) / self._dy
        ok = (ix >= 0) & (ix <= len(self.x_m) - 1) & (iy >= 0) & (iy <= len(self.y_m) - 1)
        return rel.shape[:-1], ok, ix[ok], iy[ok], len(p)

    def lookup(self, rel_xy_m):
        from scipy.ndimage import map_coordinates
        shape, ok, ix, iy, n = self._coords(rel_xy_m)
        out = np.zeros(n)
        if ok.any():
            out[ok] = map_coordinates(self._coef[0], np.vstack([ix, iy]), order=3, mode="nearest", prefilter=False)
        return (out.reshape(shape),)

    def gradient(self, rel_xy_m) -> np.ndarray:
        from scipy.ndimage import map_coordinates
        shape, ok, ix, iy, n = self._coords(rel_xy_m)
        out = np.zeros((n, 2))
        if ok.any():
            xy = np.vstack([ix, iy])
            for k in (0, 1):
                out[ok, k] = map_coordinates(self._coef[1 + k], xy, order=3, mode="nearest", prefilter=False)
        return out.reshape(shape + (2,))


@dataclass(frozen=True)
class Atom:
    """One reference object of the dictionary. ``images``: one image, or a capsule's three (M, C, S),
    whose reading at yaw y is M + cos(2y) C + sin(2y) S (electrolocation.twin.map_atoms). ``material``:
    "conductor" or "insulator" (a perfect contrast: the amplitude is >= 0, 1 the reference itself), or
    "" (either: the amplitude's sign says which, as for a column, whose image is linear in chi2 a^2)."""

    kind: str                          # "sphere", "capsule" or "column"
    material: str = ""
    diameter_m: float = float("nan")   # the reference's (a capsule's: its short axis)
    depth_m: float = float("nan")      # its centre below the surface (nan for a column)
    aspect: float = 1.0                # a capsule's length over diameter
    images: tuple = field(default=(), repr=False)

    @property
    def signed(self) -> bool:
        return self.material == ""

    @property
    def has_yaw(self) -> bool:
        return len(self.images) == 3


@dataclass(frozen=True)
class Atoms:
    """The dictionary: reference objects' images (:class:`Atom`), from the physics layer.

    ``entries[l]`` is atom ``l``; ``screen``: the atoms the forward search's grid of candidates is
    scored with (the others are tried where it finds a candidate). The older form, one image per
    depth level of a reference sphere (``depths_m``, ``images``, ``kinds``: "sphere" or "column",
    ``images[l].lookup(rel)[0]`` the reading [V] with the carriage at offset -rel), makes signed atoms
    of it; ``reference`` says what amplitude 1 is, ``strength_m3`` its chi a^3.
    """

    depths_m: tuple = ()
    images: tuple = field(default=(), repr=False)
    reference: str = ""
    strength_m3: float = 1.0
    kinds: tuple = ()
    entries: tuple = field(default=(), repr=False)
    screen: tuple = ()

    def __post_init__(self):
        if not self.entries:
            kinds = self.kinds or ("sphere",) * len(self.images)
            ents = tuple(Atom(kind=k, material="", depth_m=float(d), images=(im,))
                         for k, d, im in zip(kinds, self.depths_m, self.images))
            object.__setattr__(self, "entries", ents)
        object.__setattr__(self, "depths_m", tuple(e.depth_m for e in self.entries))
        object.__setattr__(self, "images", tuple(e.images[0] for e in self.entries))
        object.__setattr__(self, "kinds", tuple(e.kind for e in self.entries))
        if not self.screen:
            object.__setattr__(self, "screen", tuple(range(len(self.entries))))

    @classmethod
    def from_atoms(cls, entries, *, reference: str = "", screen=None) -> "Atoms":
        """``screen`` default: the smallest conductor sphere at each depth (signed in the search, so it
        finds insulators too) and every column; the other atoms are chosen where a candidate is found."""
        entries = tuple(entries)
        if screen is None:
            spheres = [e for e in entries if e.kind == "sphere"]
            d0 = min((e.diameter_m for e in spheres), default=None)
            screen = tuple(i for i, e in enumerate(entries)
                           if e.kind == "column" or (e.kind == "sphere" and e.diameter_m == d0
                                                     and e.material in ("conductor", "")))
            if not screen:
                screen = tuple(range(len(entries)))
        return cls(reference=reference, entries=entries, screen=tuple(screen))

    def __len__(self) -> int:
        return len(self.entries)

    def kind(self, level: int) -> str:
        return self.entries[level].kind

    def reading(self, level: int, rel_xy_m, yaw_rad: float = 0.0) -> np.ndarray:
        e = self.entries[level]
        r = e.images[0].lookup(rel_xy_m)[0]
        if e.has_yaw:
            r = r + np.cos(2 * yaw_rad) * e.images[1].lookup(rel_xy_m)[0] + np.sin(2 * yaw_rad) * e.images[2].lookup(rel_xy_m)[0]
        return r

    def yaw_slope(self, level: int, rel_xy_m, yaw_rad: float) -> np.ndarray:
        """d reading / d yaw [V/rad] (0 for an atom without a yaw)."""
        e = self.entries[level]
        if not e.has_yaw:
            return np.zeros(np.asarray(rel_xy_m).shape[:-1])
        return (-2 * np.sin(2 * yaw_rad) * e.images[1].lookup(rel_xy_m)[0]
                + 2 * np.cos(2 * yaw_rad) * e.images[2].lookup(rel_xy_m)[0])

    def gradient(self, level: int, rel_xy_m, h_m: float = 2e-4, yaw_rad: float = 0.0) -> np.ndarray:
        """(..., 2) d reading / d rel [V/m]: the spline's own slope, else central differences."""
        e = self.entries[level]
        rel = np.asarray(rel_xy_m, float)
        if all(hasattr(im, "gradient") for im in e.images):
            g = e.images[0].gradient(rel)
            if e.has_yaw:
                g = g + np.cos(2 * yaw_rad) * e.images[1].gradient(rel) + np.sin(2 * yaw_rad) * e.images[2].gradient(rel)
            return g
        gx = (self.reading(level, rel + [h_m, 0], yaw_rad) - self.reading(level, rel - [h_m, 0], yaw_rad)) / (2 * h_m)
        gy = (self.reading(level, rel + [0, h_m], yaw_rad) - self.reading(level, rel - [0, h_m], yaw_rad)) / (2 * h_m)
        return np.stack([gx, gy], axis=-1)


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

    def sd_m(self) -> float:
        """sqrt(trace P) of the position, the paper's spread statistic for one object."""
        return float(np.sqrt(max(np.trace(self.cov_m2), 0.0))) if np.all(np.isfinite(self.cov_m2)) else float("nan")


def _copy(o: FoundObject, **kw) -> FoundObject:
    d = dict(xy_m=o.xy_m.copy(), level=o.level, amplitude=o.amplitude, depth_resolved=o.depth_resolved,
             yaw_rad=o.yaw_rad)
    d.update(kw)
    return FoundObject(**d)


def predict(objects, atoms: Atoms, carriage_xy_m, rail_v: float) -> np.ndarray:
    """(N,) readings [V] with the carriage at (N, 2) positions: the objects' images summed, clipped."""
    c = np.atleast_2d(np.asarray(carriage_xy_m, float))
    total = np.zeros(len(c))
    for o in objects:
        total += o.amplitude * atoms.reading(o.level, o.xy_m[None, :] - c, o.yaw_rad)
    return np.clip(total, -rail_v, rail_v)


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


def _solve(objects, atoms, c, z, sd, rail_v, box, nfev_per_parameter: int = 50):
    """All objects' positions, amplitudes (and a capsule's yaw) together, by least squares on the
    clipped sum, the positions bounded to ``box``, a perfect-contrast atom's amplitude to >= 0.
    Returns (objects, chi^2, covariance of the parameters or None)."""
    if not objects:
        r = (np.clip(np.zeros(len(z)), -rail_v, rail_v) - z) / sd
        return [], float(r @ r), None
    blocks, k = [], 0
    lo, hi, x0, scale = [], [], [], []
    for o in objects:
        e = atoms.entries[o.level]
        n = 4 if e.has_yaw else 3
        blocks.append((k, n))
        k += n
        amp0 = o.amplitude if e.signed else max(o.amplitude, 1e-3)
        lo += [box[0], box[2], -np.inf if e.signed else 0.0] + ([-np.inf] if e.has_yaw else [])
        hi += [box[1], box[3], np.inf] + ([np.inf] if e.has_yaw else [])
        x0 += [o.xy_m[0], o.xy_m[1], amp0] + ([o.yaw_rad] if e.has_yaw else [])
        scale += [0.005, 0.005, max(abs(amp0), 0.1)] + ([0.3] if e.has_yaw else [])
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
        for o, (i, n) in zip(objects, blocks):
            rel = x[i:i + 2][None, :] - c
            yaw = x[i + 3] if n == 4 else 0.0
            out.append((rel, yaw, atoms.reading(o.level, rel, yaw)))
        last.clear()
        last[key] = out
        return out

    def resid(x):
        total = sum(x[i + 2] * r for (i, _), (_, _, r) in zip(blocks, parts(x)))
        return (np.clip(total, -rail_v, rail_v) - z) / sd

    def jacobian(x):
        ps = parts(x)
        total = sum(x[i + 2] * r for (i, _), (_, _, r) in zip(blocks, ps))
        inside = (np.abs(total) < rail_v)[:, None] / sd[:, None]     # the rails flatten the sum
        cols = []
        for o, (i, n), (rel, yaw, r) in zip(objects, blocks, ps):
            g = atoms.gradient(o.level, rel, yaw_rad=yaw)              # d reading / d object position
            cols += [x[i + 2] * g[:, 0:1], x[i + 2] * g[:, 1:2], r[:, None]]
            if n == 4:
                cols.append(x[i + 2] * atoms.yaw_slope(o.level, rel, yaw)[:, None])
        return np.hstack(cols) * inside

    sol = least_squares(resid, x0, jac=jacobian, bounds=(lo, hi), method="trf",
                        x_scale=np.array(scale), max_nfev=nfev_per_parameter * len(x0))
    info = sol.jac.T @ sol.jac                                      # the Fisher information (Gauss-Newton)
    cov = None
    if np.all(np.isfinite(info)):
        # the pseudo-inverse: a direction the readings do not constrain gets variance 0, which
        # _valid() refuses (an object in it is not reported), and leaves the others' marginals
        cov = np.linalg.pinv(info, rcond=1e-12)
    out = []
    for o, (i, n) in zip(objects, blocks):
        p = np.full((2, 2), np.nan) if cov is None else cov[i:i + 2, i:i + 2].copy()
        amp_sd = float("nan") if cov is None else float(np.sqrt(max(cov[i + 2, i + 2], 0.0)))
        yaw = float(sol.x[i + 3]) if n == 4 else 0.0
        yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2                  # a capsule's yaw is modulo 180 degrees
        yaw_sd = float(np.sqrt(max(cov[i + 3, i + 3], 0.0))) if (n == 4 and cov is not None) else float("nan")
        out.append(FoundObject(sol.x[i:i + 2].copy(), o.level, float(sol.x[i + 2]), p, o.depth_resolved,
                               yaw, amp_sd, yaw_sd))
    return out, float(2 * sol.cost), cov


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


def identify(objects, atoms: Atoms, c, z, sd, rail_v, box, *, top: int = TOP_ATOMS) -> list[FoundObject]:
    """Each object's class, size, depth and yaw with their sd: the joint fit with the object's atom
    replaced by each of the atoms :func:`rank_atoms` puts first at its position (the other objects
    refitted too), weighted by exp(-chi^2 / 2) (a capsule's yaw costs EXTRA_PARAMETER_CHI2, uniform
    prior over the atoms tried): P(class) is the weight of its atoms; the size's and depth's mean and
    sd are over the atoms, each with its Fisher sd (the size's from the amplitude's); the yaw's is the
    Fisher sd of the best capsule fit."""
    objects = list(objects)
    _, chi2_o, _ = _solve(objects, atoms, c, z, sd, rail_v, box)
    for k, o in enumerate(objects):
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
        ws = ws / ws.sum()
        ds = np.array([s[1][3] for s in same])
        dsd = np.array([s[1][4] for s in same])
        d_mean = float(ws @ ds)
        d_var = float(ws @ (np.where(np.isfinite(dsd), dsd, 0.0) ** 2 + (ds - d_mean) ** 2))
        depths = np.array([atoms.entries[s[1][1]].depth_m for s in same])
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


def fit_map(carriage_xy_m, readings_v, atoms: Atoms, grid_xy_m, *, sigma_v: float, rail_v: float,
            max_objects: int = 10, detect_chi2: float | None = None, design_matrix=None,
            refine_each: bool = True, reach_m: float = REACH_M, model_error: float = MODEL_ERROR,
            false_alarm: float = FALSE_ALARM, notes: list | None = None,
            identify_objects: bool = True) -> list[FoundObject]:
    """The objects that explain the readings (module docstring), strongest first.

    carriage_xy_m: (N, 2) where each reading was taken; readings_v: (N,) [V]. ``refine_each``
    False refines once, after the greedy search, and skips the pruning (quicker, for the
    explorer's interim maps). ``detect_chi2``: the threshold on 2 log LR for one more object
    (default :func:`detection_threshold` at ``false_alarm``). ``design_matrix``: (S, N, G) of the
    screening atoms (:func:`design`). ``notes``: if a list, each object the fit found but does not
    report is appended to it as (xy_m, reason).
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
    # exactly: reported once, at the strongest atom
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
    if identify_objects and out:
        out = identify(out, atoms, c, z, sd, rail_v, box)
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
        j = o.amplitude * atoms.gradient(o.level, o.xy_m[None, :] - opts, yaw_rad=o.yaw_rad)     # (K, 2)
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
