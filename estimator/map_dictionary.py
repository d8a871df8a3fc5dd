"""The map's dictionary (electrolocation.estimator.mapping): reference objects' images on a
sensor-frame grid (:class:`AtomImage`), one reference object (:class:`Atom`: a sphere, a capsule with
its three yaw images, a column) and the set of them (:class:`Atoms`), which the physics layer
(electrolocation.twin.map_atoms) computes and the fit reads."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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
