"""The target's properties as dimensions of the filters' state: what it is, as well as where.

Beyond the paper (off unless a scene has an ``[identify]`` table). Today a filter takes the
target's size and material as known: its image is the image of that one object. With an
:class:`Identity`, each particle also carries the target's **diameter** (a continuous column,
``log_d``, its natural log in metres) and its **material class** (a discrete column, ``cls``, an
index into the classes the scene lists: conductor, insulator), and predicts the readings of the
object it stands for. It is built the way the target's height is (:mod:`electrolocation.estimator.height`):

* **Property layers** (:class:`PropertyLayers`, attached to an image as its ``property_layers``):
  the model image of the target at a grid of diameters for each class, blended linearly in log
  diameter between the two layers around each particle's diameter (:meth:`PropertyLayers.evaluate`).
  The physics layer builds them from the scene's field model
  (``electrolocation.twin.images.with_property_layers``): the exact sphere series separates a
  sphere's size from its contrast in the near field, where Eq. 1's point dipole (chi a^3) cannot.
* **Prior** (:meth:`Identity.draw`, :meth:`Identity.log_prior`): the classes equally likely, the
  diameter uniform in log diameter over the scene's range (scale-free: a 10 mm and a 40 mm sphere
  are a priori as likely as a 20 mm and an 80 mm one).
* **Prediction** (:meth:`Identity.evaluate`): the blend of the particle's class's two layers;
  with kernel smoothing also ``(d ave / d log_d)^2 h_u^2`` (:meth:`Identity.kernel_sq`).
* **Resampling** for the importance filters (:meth:`Identity.resample`): the properties go with
  their particles, then the log diameters get Liu and West's 1-D kernel within each class (toward
  that class's weighted mean, keeping its variance); the class is kept. Resample-move moves the log
  diameter with x and y in its random walk and proposes the other classes in a Metropolis-Hastings
  step of its own (:mod:`electrolocation.estimator.move`).
* **With the height** (``depth_sd_m > 0``): the layers also run over the target's height
  (``PropertyLayers.dz_m``, each candidate moved up by each of the height's layer offsets) and a
  particle blends the four layers around its (log d, dz) bilinearly; the height is the
  :class:`~electrolocation.estimator.height.Height` column beside the properties (``Belief.state``:
  x, y, dz, log d, class), its prior the held point's N(0, sd) (docs/estimator.md, "The height and
  the properties in one belief"). The bounds then take the 4 x 4 information of (x, y, log d, dz).
* The estimate, P and the trace stop rule stay over x and y; the loop's stop rule adds that the
  class is decided and the diameter known well enough (:func:`decided`), and the result reports
  the identity (:meth:`Identity.summary`).

An elongated target's **yaw** (``[identify] yaw = true``, its class, size and aspect known):
:mod:`electrolocation.estimator.identity_yaw`: ``YawLayers`` (the image at every yaw, the trigonometric interpolant in twice the yaw of the
unclipped output at equally spaced yaw nodes, built by the physics layer,
``electrolocation.twin.identify_images.with_yaw_layers``) and ``YawIdentity`` (the yaw in the
continuous column: a uniform prior over the half-turn, the circular kernel, mean and sd on the
doubled angle); its ``make_identity`` picks the one the image's layers are for.

The controllers predict every particle with its own properties (``Belief.lookup_relative``), so
info-gain's mutual information between the next reading and the particle is the information about
the joint state: position, size and class.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from electrolocation.estimator.crb import censoring_factor
from electrolocation.estimator.image import ElectricImage, ImageError

# the layers: log-diameter nodes at most this far apart (8 %: the blend's error on a reading that
# grows as d^3 is (3 * 0.08)^2 / 8 = 0.7 % between nodes, under one reading's noise near the target)
LAYER_MAX_STEP_LOG = 0.08


@dataclass(frozen=True, eq=False)
class PropertyLayers:
    """The target's image at several diameters for each material class: ``images[c][k]`` is class
    ``classes[c]`` at diameter ``exp(log_d[k])`` [m] (``log_d`` strictly increasing, the same for
    every class). ``contrasts[c]``: the class's contrast factor (sigma - sigma_w) / (sigma + 2 sigma_w),
    reported with the identity.

    With the target's height in the belief too (``dz_m``, the heights [m] of its layers, strictly
    increasing and holding 0, as :class:`~electrolocation.estimator.height.DepthLayers`'), each
    ``images[c][k]`` is a tuple of images, ``images[c][k][j]`` the candidate ``dz_m[j]`` higher
    than it is held (the scene's ``[identify] hold``): a 2-D grid over (log diameter, height) per
    class, blended bilinearly (:meth:`evaluate`)."""

    classes: tuple[str, ...]
    log_d: np.ndarray
    images: tuple
    contrasts: tuple[float, ...]
    dz_m: np.ndarray | None = None

    def __post_init__(self):
        u = np.asarray(self.log_d, float).ravel()
        object.__setattr__(self, "log_d", u)
        object.__setattr__(self, "classes", tuple(self.classes))
        object.__setattr__(self, "contrasts", tuple(float(c) for c in self.contrasts))
        if self.dz_m is None:
            object.__setattr__(self, "images", tuple(tuple(row) for row in self.images))
        else:
            dz = np.asarray(self.dz_m, float).ravel()
            if len(dz) < 2 or not (np.all(np.isfinite(dz)) and np.all(np.diff(dz) > 0)) or not np.any(dz == 0.0):
                raise ImageError(f"PropertyLayers.dz_m must hold >= 2 finite, strictly increasing heights and 0, got {dz}")
            object.__setattr__(self, "dz_m", dz)
            object.__setattr__(self, "images", tuple(tuple(tuple(col) for col in row) for row in self.images))
        if not self.classes or len(self.images) != len(self.classes) or len(self.contrasts) != len(self.classes):
            raise ImageError(f"PropertyLayers: one row of images and one contrast per class, got {len(self.classes)} "
                             f"class(es), {len(self.images)} row(s), {len(self.contrasts)} contrast(s)")
        if len(u) < 2 or not (np.all(np.isfinite(u)) and np.all(np.diff(u) > 0)):
            raise ImageError(f"PropertyLayers.log_d must hold >= 2 finite, strictly increasing values, got {u}")
        for row in self.images:
            if len(row) != len(u):
                raise ImageError("PropertyLayers: each class needs one ElectricImage per diameter")
            cells = row if self.dz_m is None else [im for col in row for im in col]
            if self.dz_m is not None and any(len(col) != len(self.dz_m) for col in row):
                raise ImageError("PropertyLayers: each class and diameter needs one ElectricImage per height")
            if not all(isinstance(im, ElectricImage) for im in cells):
                raise ImageError("PropertyLayers: each class needs one ElectricImage per diameter")
        if len({float(im.rail_v) for im in self.all_images()}) != 1:
            raise ImageError("PropertyLayers: the layers have different rails")

    def all_images(self):
        """Every layer's image, one after another."""
        for row in self.images:
            for cell in row:
                yield from ((cell,) if self.dz_m is None else cell)

    @property
    def range(self) -> tuple[float, float]:
        """(lowest, highest) log diameter [log m]."""
        return float(self.log_d[0]), float(self.log_d[-1])

    @property
    def has_height(self) -> bool:
        """Whether the layers also run over the target's height (``dz_m``)."""
        return self.dz_m is not None

    @property
    def height_range_m(self) -> tuple[float, float]:
        """(lowest, highest) height offset [m] of the layers (with a height axis)."""
        if self.dz_m is None:
            raise ImageError("these property layers have no height axis (built without the target's height)")
        return float(self.dz_m[0]), float(self.dz_m[-1])

    def evaluate(self, rel_xy_m, log_d, cls, *, dz=None, slope: bool = False):
        """ave, var (and with ``slope`` |grad ave|^2 and d ave / d log_d) at (..., M, 2) sensor-frame
        points for M targets of log diameters ``log_d`` (M,) (clipped to the range) and classes
        ``cls`` (M,) (indices), the same for every leading index: the linear blend of the class's two
        layers around the diameter. The points are grouped by (class, pair of layers), so each
        layer is looked up once per group. Layers with a height axis need the targets' heights
        ``dz`` (M,) [m] (clipped to theirs): the bilinear blend of the four layers around (log d,
        dz), and with ``slope`` also d ave / d dz (a fifth array)."""
        if self.dz_m is not None:
            if dz is None:
                raise ImageError("these property layers run over the target's height too: evaluate needs dz")
            return self._evaluate_2d(rel_xy_m, log_d, cls, dz, slope)
        if dz is not None:
            raise ImageError("these property layers have no height axis: evaluate takes no dz")
        rel = np.asarray(rel_xy_m, float)
        if rel.ndim == 1:
            rel = rel[None, :]
        shape = rel.shape[:-1]
        m = shape[-1]
        rel = rel.reshape(-1, m, 2)
        u = np.clip(np.broadcast_to(np.asarray(log_d, float), (m,)), *self.range)
        c = np.broadcast_to(np.asarray(cls, np.int64), (m,))
        n_k = len(self.log_d)
        k = np.clip(np.searchsorted(self.log_d, u, side="right") - 1, 0, n_k - 2)
        span = self.log_d[k + 1] - self.log_d[k]
        a = (u - self.log_d[k]) / span
        key = c * (n_k - 1) + k
        lead = len(rel)
        ave, var = np.empty((lead, m)), np.empty((lead, m))
        gsq, dave = (np.empty((lead, m)), np.empty((lead, m))) if slope else (None, None)
        for j in np.unique(key):
            ci, kj = divmod(int(j), n_k - 1)
            sel = np.flatnonzero(key == j)
            pts = rel[:, sel, :].reshape(-1, 2)
            aj = a[sel][None, :]
            lo, hi = self.images[ci][kj], self.images[ci][kj + 1]
            if slope:
                a0, v0, g0 = (x.reshape(lead, -1) for x in lo.lookup_gradient_sq(pts))
                a1, v1, g1 = (x.reshape(lead, -1) for x in hi.lookup_gradient_sq(pts))
                gsq[:, sel] = (1.0 - aj) * g0 + aj * g1
                dave[:, sel] = (a1 - a0) / span[sel][None, :]
            else:
                a0, v0 = (x.reshape(lead, -1) for x in lo.lookup(pts))
                a1, v1 = (x.reshape(lead, -1) for x in hi.lookup(pts))
            ave[:, sel] = (1.0 - aj) * a0 + aj * a1
            var[:, sel] = (1.0 - aj) * v0 + aj * v1
        out = [ave.reshape(shape), var.reshape(shape)]
        if slope:
            out += [gsq.reshape(shape), dave.reshape(shape)]
        return tuple(out)

    def _cells(self, u, z):
        """The (log d, dz) cell of each target: the lower nodes' indices and the fractions."""
        n_k, n_j = len(self.log_d), len(self.dz_m)
        k = np.clip(np.searchsorted(self.log_d, u, side="right") - 1, 0, n_k - 2)
        j = np.clip(np.searchsorted(self.dz_m, z, side="right") - 1, 0, n_j - 2)
        su, sz = self.log_d[k + 1] - self.log_d[k], self.dz_m[j + 1] - self.dz_m[j]
        return k, j, (u - self.log_d[k]) / su, (z - self.dz_m[j]) / sz, su, sz

    def _evaluate_2d(self, rel_xy_m, log_d, cls, dz, slope: bool):
        """:meth:`evaluate` on layers over (log d, dz): each target's four layers around it blended
        bilinearly (weights (1-a)(1-b), a(1-b), (1-a)b, ab). The points are grouped by layer image
        (each target is in four groups, one per corner), so each image is looked up once."""
        rel = np.asarray(rel_xy_m, float)
        if rel.ndim == 1:
            rel = rel[None, :]
        shape = rel.shape[:-1]
        m = shape[-1]
        rel = rel.reshape(-1, m, 2)
        u = np.clip(np.broadcast_to(np.asarray(log_d, float), (m,)), *self.range)
        z = np.clip(np.broadcast_to(np.asarray(dz, float), (m,)), *self.height_range_m)
        c = np.broadcast_to(np.asarray(cls, np.int64), (m,))
        k, j, a, b, su, sz = self._cells(u, z)
        n_k, n_j = len(self.log_d), len(self.dz_m)
        # the four corners: (dk, dj), the weight, and the signs of d/d log d and d/d dz
        corners = ((0, 0, (1.0 - a) * (1.0 - b), -(1.0 - b), -(1.0 - a)), (1, 0, a * (1.0 - b), 1.0 - b, -a),
                   (0, 1, (1.0 - a) * b, -b, 1.0 - a), (1, 1, a * b, b, a))
        pt = np.concatenate([np.arange(m)] * 4)
        img = np.concatenate([(c * n_k + k + dk) * n_j + j + dj for dk, dj, *_ in corners])
        wt = np.concatenate([w for _, _, w, _, _ in corners])
        su_w = np.concatenate([cu / su for _, _, _, cu, _ in corners]) if slope else None
        sz_w = np.concatenate([cz / sz for _, _, _, _, cz in corners]) if slope else None
        order = np.argsort(img, kind="stable")
        starts = np.flatnonzero(np.r_[True, np.diff(img[order]) != 0])
        ends = np.r_[starts[1:], len(order)]
        lead = len(rel)
        ave, var = np.zeros((lead, m)), np.zeros((lead, m))
        gsq, du, dzs = (np.zeros((lead, m)), np.zeros((lead, m)), np.zeros((lead, m))) if slope else (None,) * 3
        for s0, s1 in zip(starts, ends):
            rows = order[s0:s1]
            sel = pt[rows]                         # each target at most once per image
            ck, jj = divmod(int(img[rows[0]]), n_j)
            ci, kk = divmod(ck, n_k)
            im = self.images[ci][kk][jj]
            pts = rel[:, sel, :].reshape(-1, 2)
            w = wt[rows][None, :]
            if slope:
                a0, v0, g0 = (x.reshape(lead, -1) for x in im.lookup_gradient_sq(pts))
                gsq[:, sel] += w * g0
                du[:, sel] += su_w[rows][None, :] * a0
                dzs[:, sel] += sz_w[rows][None, :] * a0
            else:
                a0, v0 = (x.reshape(lead, -1) for x in im.lookup(pts))
            ave[:, sel] += w * a0
            var[:, sel] += w * v0
        out = [ave.reshape(shape), var.reshape(shape)]
        if slope:
            out += [gsq.reshape(shape), du.reshape(shape), dzs.reshape(shape)]
        return tuple(out)

    def value_and_gradient(self, rel_xy_m, log_d: float, cls: int, dz: float | None = None):
        """(ave, var, (d ave/dx, d ave/dy, d ave/d log_d)) at one sensor-frame point (2,) for one
        target: the x-y slope blended from the two layers' gradients, the log-diameter slope the
        central difference of the layers around it on an inner node, else the blend's own (the
        Cramer-Rao bound's slopes, :func:`information`). Layers with a height axis need the
        target's height ``dz`` [m], and the slope gains d ave / d dz, taken the same way."""
        if self.dz_m is not None:
            if dz is None:
                raise ImageError("these property layers run over the target's height too: value_and_gradient needs dz")
            return self._value_and_gradient_2d(rel_xy_m, log_d, cls, dz)
        rel = np.asarray(rel_xy_m, float).reshape(1, 2)
        u = float(np.clip(log_d, *self.range))
        nodes, row = self.log_d, self.images[int(cls)]
        on = np.flatnonzero(np.abs(nodes - u) <= 1e-12)
        if len(on) and 0 < on[0] < len(nodes) - 1:
            n = int(on[0])
            ave, var, gxy = (x[0] for x in row[n].lookup_gradient(rel))
            du = (row[n + 1].lookup(rel)[0][0] - row[n - 1].lookup(rel)[0][0]) / (nodes[n + 1] - nodes[n - 1])
            return float(ave), float(var), np.array([*gxy, du])
        k = int(np.clip(np.searchsorted(nodes, u, side="right") - 1, 0, len(nodes) - 2))
        span = float(nodes[k + 1] - nodes[k])
        a = (u - float(nodes[k])) / span
        a0, v0, g0 = row[k].lookup_gradient(rel)
        a1, v1, g1 = row[k + 1].lookup_gradient(rel)
        g = np.array([*((1 - a) * g0[0] + a * g1[0]), (a1[0] - a0[0]) / span])
        return float((1 - a) * a0[0] + a * a1[0]), float((1 - a) * v0[0] + a * v1[0]), g

    def _value_and_gradient_2d(self, rel_xy_m, log_d: float, cls: int, dz: float):
        """:meth:`value_and_gradient` on layers over (log d, dz): (ave, var, (d/dx, d/dy, d/d log_d,
        d/d dz)); each property's slope the central difference of the nodes around it where the
        target sits on an inner node of that axis, else the bilinear blend's own."""
        rel = np.asarray(rel_xy_m, float).reshape(1, 2)
        u = float(np.clip(log_d, *self.range))
        z = float(np.clip(dz, *self.height_range_m))
        row = self.images[int(cls)]

        def at(uu, zz):
            kk, jj, aa, bb, _, _ = self._cells(np.array([uu]), np.array([zz]))
            k, j, a, b = int(kk[0]), int(jj[0]), float(aa[0]), float(bb[0])
            out = [(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b]
            cells = (row[k][j], row[k + 1][j], row[k][j + 1], row[k + 1][j + 1])
            looked = [im.lookup_gradient(rel) for im in cells]
            ave = sum(w * r[0][0] for w, r in zip(out, looked))
            var = sum(w * r[1][0] for w, r in zip(out, looked))
            gxy = sum(w * r[2][0] for w, r in zip(out, looked))
            return float(ave), float(var), np.asarray(gxy, float)

        def slope(nodes, v, f):
            on = np.flatnonzero(np.abs(nodes - v) <= 1e-12)
            if len(on) and 0 < on[0] < len(nodes) - 1:
                n = int(on[0])
                return (f(nodes[n + 1]) - f(nodes[n - 1])) / (nodes[n + 1] - nodes[n - 1])
            k = int(np.clip(np.searchsorted(nodes, v, side="right") - 1, 0, len(nodes) - 2))
            return (f(nodes[k + 1]) - f(nodes[k])) / (nodes[k + 1] - nodes[k])

        ave, var, gxy = at(u, z)
        du = slope(self.log_d, u, lambda uu: at(float(uu), z)[0])
        dzs = slope(self.dz_m, z, lambda zz: at(u, float(zz))[0])
        return ave, var, np.array([*gxy, du, dzs])


def properties_of(image: ElectricImage) -> PropertyLayers:
    layers = getattr(image, "property_layers", None)
    if layers is None:
        raise ImageError("the target's properties in the belief need an image with property layers "
                         "(electrolocation.twin.images.with_property_layers builds them from the scene's [identify])")
    return layers


def layer_log_diameters(d_min_m: float, d_max_m: float, max_step: float = LAYER_MAX_STEP_LOG) -> np.ndarray:
    """The layers' log diameters [log m]: evenly spaced from ``d_min_m`` to ``d_max_m``, at most
    ``max_step`` apart (at least 2)."""
    lo, hi = float(np.log(d_min_m)), float(np.log(d_max_m))
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ValueError(f"layer_log_diameters: need 0 < d_min < d_max, got {d_min_m!r}, {d_max_m!r}")
    return np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / max_step - 1e-9)) + 1))


def weighted_moments(x: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    s = float(w.sum())
    if not s > 0:
        return float("nan"), float("nan")
    mu = float(w @ x) / s
    return mu, float(w @ (x - mu) ** 2) / s


class Identity:
    """The diameter and class as state columns: the prior (classes equally likely, log diameter
    uniform over the layers' range), the prediction from an image's layers, the resampling kernel
    and the summary (module docstring). Holds no particles: the filter keeps them (``log_d``, ``cls``)."""

    def __init__(self, image: ElectricImage):
        layers = properties_of(image)
        self.classes = layers.classes
        self.contrasts = layers.contrasts
        self.range = layers.range
        self.has_height = layers.has_height

    @property
    def n_classes(self) -> int:
        return len(self.classes)

    def centred(self, u, w):
        """The continuous column as the random walk should see it (the log diameters as they are)."""
        return u

    def recorded(self, u):
        """The continuous column in the recording's units: the diameters [m]."""
        return np.exp(u)

    def draw(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(n,) log diameters and (n,) classes from the prior (the log diameters drawn first)."""
        u = rng.uniform(*self.range, n)
        return u, rng.integers(self.n_classes, size=n)

    def log_prior(self, log_d: np.ndarray, cls: np.ndarray, xy_log_prior: np.ndarray) -> np.ndarray:
        """(M,) the log prior of states with these properties and x-y log prior ``xy_log_prior``:
        unchanged within the range (the prior is flat in log diameter and over the classes), -inf out."""
        lo, hi = self.range
        ok = (log_d >= lo) & (log_d <= hi) & (cls >= 0) & (cls < self.n_classes)
        return np.where(ok, xy_log_prior, -np.inf)

    @staticmethod
    def evaluate(image: ElectricImage, rel_xy_m, log_d, cls, *, dz=None, slope: bool = False):
        """``image``'s property layers at sensor-frame points for targets of these properties (and
        heights ``dz``, layers with a height axis) (:meth:`PropertyLayers.evaluate`)."""
        if dz is None:
            return properties_of(image).evaluate(rel_xy_m, log_d, cls, slope=slope)
        return properties_of(image).evaluate(rel_xy_m, log_d, cls, dz=dz, slope=slope)

    def kernel_sq(self, log_d: np.ndarray, cls: np.ndarray, w: np.ndarray) -> float:
        """h_u^2 [log^2]: Silverman's 1-D bandwidth times the log diameters' weighted variance
        within each class, averaged over the classes by their weight."""
        return float(len(log_d)) ** (-2.0 / 5.0) * self._within_var(log_d, cls, w)

    def _within_var(self, log_d, cls, w) -> float:
        total = 0.0
        for c in range(self.n_classes):
            sel = cls == c
            wc = w[sel]
            if wc.sum() > 0:
                total += float(wc.sum()) * weighted_moments(log_d[sel], wc)[1]
        return total / max(float(w.sum()), 1e-300)

    def class_moments(self, log_d, cls, w) -> list[tuple[float, float]]:
        """Each class's (weighted mean, weighted variance) of the log diameters (NaN for a class
        with no weight)."""
        return [weighted_moments(log_d[cls == c], w[cls == c]) for c in range(self.n_classes)]

    def resample(self, rng: np.random.Generator, log_d: np.ndarray, cls: np.ndarray, moments) -> np.ndarray:
        """Liu and West's 1-D kernel on the resampled log diameters (their particles' indices taken
        already), within each class toward its mean ``moments[c]`` (from before the resampling),
        keeping its variance; the normals drawn for every particle at once."""
        n = len(log_d)
        h_sq = float(n) ** (-2.0 / 5.0)
        eps = rng.standard_normal(n)
        out = np.array(log_d, float)
        for c, (mu, var) in enumerate(moments):
            sel = cls == c
            if not sel.any() or not np.isfinite(mu):
                continue
            out[sel] = mu + np.sqrt(1.0 - h_sq) * (log_d[sel] - mu) + np.sqrt(h_sq * max(var, 0.0)) * eps[sel]
        return np.clip(out, *self.range)

    def summary(self, log_d, cls, weights) -> dict:
        """The identity of a weighted cloud: every class's probability, the most probable class,
        and within it the diameter's weighted mean and sd [m]."""
        w = np.asarray(weights, float)
        w = w / w.sum()
        p = np.array([float(w[cls == c].sum()) for c in range(self.n_classes)])
        best = int(np.argmax(p))
        sel = cls == best
        d = np.exp(np.asarray(log_d, float)[sel])
        mu, var = weighted_moments(d, w[sel])
        return {"class": self.classes[best], "p_class": float(p[best]),
                "p_classes": {name: float(v) for name, v in zip(self.classes, p)},
                "diameter_m": mu, "diameter_sd_m": float(np.sqrt(max(var, 0.0))),
                "contrast": self.contrasts[best]}


def decided(summary: dict | None, p_class: float, diameter_frac: float, yaw_sd_rad: float = float("inf")) -> bool:
    """Whether an identity (:meth:`Identity.summary`) is settled: its class at least ``p_class``
    probable and its diameter's sd at most ``diameter_frac`` of the diameter, and for a yaw
    (:meth:`YawIdentity.summary`) its circular sd at most ``yaw_sd_rad``. No identity: True."""
    if summary is None:
        return True
    if "yaw_rad" in summary and not summary["yaw_sd_rad"] <= yaw_sd_rad:
        return False
    return bool(summary["p_class"] >= p_class and summary["diameter_sd_m"] <= diameter_frac * summary["diameter_m"])


def identity_json(summary: dict | None) -> dict | None:
    """The result's ``identity`` (mm, degrees; null where not estimated: a sphere has no aspect or
    yaw; for a yaw, ``known`` names what was given, not estimated)."""
    if summary is None:
        return None
    out = {"class": summary["class"], "p_class": round(summary["p_class"], 6),
           "p_classes": {k: round(v, 6) for k, v in summary["p_classes"].items()},
           "diameter_mm": round(summary["diameter_m"] * 1e3, 4),
           "diameter_sd_mm": round(summary["diameter_sd_m"] * 1e3, 4),
           "contrast": round(summary["contrast"], 6), "aspect": None, "yaw_deg": None, "yaw_sd_deg": None}
    if "yaw_rad" in summary:           # an elongated target's yaw (YawIdentity): its class, size and aspect known
        def deg(v):
            return round(float(np.degrees(v)), 4) if np.isfinite(v) else None
        out.update(aspect=round(float(summary["aspect"]), 4), yaw_deg=deg(summary["yaw_rad"]),
                   yaw_sd_deg=deg(summary["yaw_sd_rad"]), known=list(summary["known"]))
    return out


def information(steps, truth_xy_m, log_d: float, cls: int, log_d_range: tuple[float, float], *,
                depth_sd_m: float | None = None, dz_m: float = 0.0) -> np.ndarray:
    """(3, 3) information about (x, y, log_d) of the readings taken (``crb.Step``, every image with
    property layers) at the truth (2,) of log diameter ``log_d`` and class ``cls`` (known), plus the
    log diameter's prior: the uniform range's variance as a Gaussian's (12 / W^2, as the x-y box's).
    With the target's height in the belief too (``depth_sd_m``, layers with a height axis): (4, 4)
    about (x, y, log_d, dz) at height ``dz_m``, plus the height's Gaussian prior 1 / depth_sd^2.
    The x-y prior is the caller's (:func:`electrolocation.estimator.crb.bound_with_properties`)."""
    lo, hi = log_d_range
    n = 3 if depth_sd_m is None else 4
    j = np.zeros((n, n))
    j[2, 2] = 12.0 / (hi - lo) ** 2
    if depth_sd_m is not None:
        sd = float(depth_sd_m)
        if not (np.isfinite(sd) and sd > 0):
            raise ValueError(f"information: depth_sd_m must be > 0, got {depth_sd_m!r}")
        j[3, 3] = 1.0 / sd ** 2
    t = np.asarray(truth_xy_m, float).reshape(2)
    for st in steps:
        if st.n_readings <= 0:
            continue
        rel = t - np.asarray(st.carriage_xy_m, float).reshape(2)
        layers = properties_of(st.image)
        if depth_sd_m is None:
            ave, var, g = layers.value_and_gradient(rel, log_d, cls)
        else:
            ave, var, g = layers.value_and_gradient(rel, log_d, cls, dz=dz_m)
        kappa = float(censoring_factor(ave, np.sqrt(var), float(st.image.rail_v)))
        j += st.n_readings * kappa / var * np.outer(g, g)
    return j


# --- the yaw of an elongated target ----------------------------------------------------------------
