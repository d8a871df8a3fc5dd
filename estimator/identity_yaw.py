"""An elongated target's yaw in the belief (``[identify] yaw = true``): :class:`YawLayers`, the
image at every yaw (the trigonometric interpolant in twice the yaw of the image at a few yaw nodes,
built by ``electrolocation.twin.identify_images.with_yaw_layers``), and :class:`YawIdentity`, the
yaw as a state column (period a half-turn; mean and sd on the doubled angle). :func:`make_identity`
picks the identity an image's layers are for. The diameter and class are
:mod:`electrolocation.estimator.identity`, whose :class:`~electrolocation.estimator.identity.Identity`
this extends.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from electrolocation.estimator.identity import Identity, properties_of
from electrolocation.estimator.image import ElectricImage, ImageError


def wrap_half_turn(a):
    """Angles [rad] wrapped to [-pi/2, pi/2): the yaw's offsets (its period is a half-turn)."""
    return np.mod(np.asarray(a, float) + 0.5 * np.pi, np.pi) - 0.5 * np.pi


def circular_moments(yaw, w) -> tuple[float, float]:
    """(mean in [0, pi), variance [rad^2]) of yaws of period pi with weights ``w``, on the doubled
    angle: R = |sum w e^(2 i yaw)| / sum w, the mean half the resultant's angle, the sd
    sqrt(-2 ln R) / 2 (the wrapped normal's, which a tight cloud's plain sd tends to). NaN without
    weight."""
    w = np.asarray(w, float)
    s = float(w.sum())
    if not s > 0:
        return float("nan"), float("nan")
    z = np.sum(w * np.exp(2j * np.asarray(yaw, float))) / s
    r = float(min(abs(z), 1.0))
    mu = float(np.mod(0.5 * np.angle(z), np.pi))
    var = float("inf") if r <= 0 else 0.25 * (-2.0 * np.log(r))
    return mu, var


def yaw_basis(yaw, n_harmonics: int, *, derivative: bool = False) -> np.ndarray:
    """(2 H + 1, M) the trigonometric basis in the doubled angle at yaws (M,): 1, cos 2 psi,
    sin 2 psi, ..., cos 2 H psi, sin 2 H psi (with ``derivative`` its d/d psi)."""
    u = np.asarray(yaw, float).ravel()
    h = np.arange(1, n_harmonics + 1)[:, None] * 2.0
    c, s = np.cos(h * u[None, :]), np.sin(h * u[None, :])
    out = np.empty((2 * n_harmonics + 1, len(u)))
    if derivative:
        out[0] = 0.0
        out[1::2], out[2::2] = -h * s, h * c
    else:
        out[0] = 1.0
        out[1::2], out[2::2] = c, s
    return out


def yaw_coefficients(node_values: np.ndarray) -> np.ndarray:
    """(2 H + 1, ...) the trigonometric interpolant's coefficients (:func:`yaw_basis`) of values at
    N = 2 H + 1 equally spaced yaws psi_k = k pi / N ((N, ...)): exact for every reading whose yaw
    dependence has no harmonic above H in 2 psi (the discrete Fourier transform over the nodes)."""
    v = np.asarray(node_values, float)
    n = v.shape[0]
    if n % 2 != 1 or n < 3:
        raise ImageError(f"yaw_coefficients: an odd number (>= 3) of yaw nodes, got {n}")
    psi = np.arange(n) * np.pi / n
    basis = yaw_basis(psi, (n - 1) // 2)                  # (N, N): orthogonal rows on the nodes
    norm = np.where(np.arange(n) == 0, 1.0 / n, 2.0 / n)
    return np.tensordot(basis * norm[:, None], v, axes=(1, 0))


@dataclass(frozen=True, eq=False)
class YawLayers:
    """An elongated target's image at every yaw: the trigonometric interpolant in the doubled yaw
    (period pi) of its unclipped output (gain times the signal [V]) on a grid, from N equally spaced
    yaw nodes (:func:`yaw_coefficients`), read by bilinear interpolation in x and y and clipped at
    the rails; off the grid ``off_grid_model(rel (M, 2), yaw (M,))`` gives the unclipped output.
    ``coef`` (2 H + 1, nx, ny) [V]; ``noise_var`` [V^2] every reading's; ``cls`` the target's
    (known) material class, ``contrast`` its factor, ``diameter_m`` and ``aspect`` its known size
    (reported with the identity). Takes the place of :class:`PropertyLayers` (an image's
    ``property_layers``) for ``[identify] yaw = true``: the continuous column is the yaw [rad]."""

    x_m: np.ndarray
    y_m: np.ndarray
    coef: np.ndarray
    noise_var: float
    rail_v: float
    cls: str
    contrast: float
    diameter_m: float
    aspect: float
    off_grid_model: object = None
    kind: str = "yaw"
    # the layers are of the one height the scene holds the target at: the yaw beside the height is
    # not built yet (lab.commands.localise.check_identify refuses depth_sd_mm > 0 with yaw = true)
    has_height = False

    def __post_init__(self):
        x, y, c = (np.asarray(v, float) for v in (self.x_m, self.y_m, self.coef))
        object.__setattr__(self, "x_m", x)
        object.__setattr__(self, "y_m", y)
        object.__setattr__(self, "coef", np.ascontiguousarray(c))
        if c.ndim != 3 or c.shape[0] % 2 != 1 or c.shape[1:] != (len(x), len(y)):
            raise ImageError(f"YawLayers: coef must be (2 H + 1, {len(x)}, {len(y)}), got {c.shape}")
        if len(x) < 2 or len(y) < 2 or np.any(np.diff(x) <= 0) or np.any(np.diff(y) <= 0):
            raise ImageError("YawLayers: the grid's axes must be increasing, at least 2 points each")
        if not (np.isfinite(self.noise_var) and self.noise_var > 0):
            raise ImageError(f"YawLayers: noise_var must be > 0, got {self.noise_var!r}")

    @property
    def classes(self) -> tuple[str, ...]:
        return (self.cls,)

    @property
    def contrasts(self) -> tuple[float, ...]:
        return (self.contrast,)

    @property
    def range(self) -> tuple[float, float]:
        """The yaw's period [rad]: [0, pi)."""
        return 0.0, float(np.pi)

    @property
    def n_harmonics(self) -> int:
        return (self.coef.shape[0] - 1) // 2

    def _bilinear(self, pts):
        """(inside (N,), i, j, fx, fy) of (N, 2) points on the grid (clamped indices)."""
        x, y = self.x_m, self.y_m
        inside = (pts[:, 0] >= x[0]) & (pts[:, 0] <= x[-1]) & (pts[:, 1] >= y[0]) & (pts[:, 1] <= y[-1])
        i = np.clip(np.searchsorted(x, pts[:, 0], side="right") - 1, 0, len(x) - 2)
        j = np.clip(np.searchsorted(y, pts[:, 1], side="right") - 1, 0, len(y) - 2)
        dx, dy = x[i + 1] - x[i], y[j + 1] - y[j]
        fx = np.clip((pts[:, 0] - x[i]) / dx, 0.0, 1.0)
        fy = np.clip((pts[:, 1] - y[j]) / dy, 0.0, 1.0)
        return inside, i, j, fx, fy, dx, dy

    def unclipped(self, pts, yaw, *, slope: bool = False):
        """The unclipped output [V] at (N, 2) sensor-frame points for yaws (N,) (and with ``slope``
        d/dx, d/dy [V/m], d/d yaw [V/rad])."""
        pts = np.asarray(pts, float).reshape(-1, 2)
        yaw = np.broadcast_to(np.asarray(yaw, float), (len(pts),))
        inside, i, j, fx, fy, dx, dy = self._bilinear(pts)
        b = yaw_basis(yaw, self.n_harmonics)                                 # (K, N)
        c = self.coef
        c00, c10, c01, c11 = c[:, i, j], c[:, i + 1, j], c[:, i, j + 1], c[:, i + 1, j + 1]
        v00, v10, v01, v11 = ((cc * b).sum(axis=0) for cc in (c00, c10, c01, c11))
        val = (1 - fx) * (1 - fy) * v00 + fx * (1 - fy) * v10 + (1 - fx) * fy * v01 + fx * fy * v11
        if slope:
            gx = ((1 - fy) * (v10 - v00) + fy * (v11 - v01)) / dx
            gy = ((1 - fx) * (v01 - v00) + fx * (v11 - v10)) / dy
            db = yaw_basis(yaw, self.n_harmonics, derivative=True)
            cb = (1 - fx) * (1 - fy) * c00 + fx * (1 - fy) * c10 + (1 - fx) * fy * c01 + fx * fy * c11
            gu = (cb * db).sum(axis=0)
        out = ~inside
        if out.any():
            if self.off_grid_model is None:
                raise ImageError("YawLayers: a point off the grid and no off_grid_model")
            val[out] = self.off_grid_model(pts[out], yaw[out])
            if slope:                      # the off-grid model's slopes by central differences (0.1 mm, 1e-3 rad)
                h, hu = 1e-4, 1e-3
                po, uo = pts[out], yaw[out]
                f = self.off_grid_model
                gx[out] = (f(po + [h, 0.0], uo) - f(po - [h, 0.0], uo)) / (2 * h)
                gy[out] = (f(po + [0.0, h], uo) - f(po - [0.0, h], uo)) / (2 * h)
                gu[out] = (f(po, uo + hu) - f(po, uo - hu)) / (2 * hu)
        if slope:
            return val, gx, gy, gu
        return val

    def scaled(self, factor: float, noise_var: float) -> "YawLayers":
        """These layers at another gain: the unclipped output ``factor`` times (it is linear in the
        gain), every reading's noise variance ``noise_var``, the off-grid model scaled too."""
        off = self.off_grid_model
        if isinstance(off, YawLayers):
            off = off.scaled(factor, noise_var)
        elif off is not None:
            off = ScaledModel(off, float(factor))
        return replace(self, coef=self.coef * float(factor), noise_var=float(noise_var), off_grid_model=off)

    def __call__(self, rel_xy_m, yaw):
        """:meth:`unclipped`: a YawLayers is the off-grid model of a finer one on a smaller grid."""
        return self.unclipped(rel_xy_m, yaw)

    def evaluate(self, rel_xy_m, yaw, cls, *, slope: bool = False):
        """ave, var (and with ``slope`` |grad ave|^2 and d ave / d yaw) at (..., M, 2) sensor-frame
        points for M targets of yaws ``yaw`` (M,) [rad] (``cls`` the one class, ignored), the same
        for every leading index, as :meth:`PropertyLayers.evaluate`: the rails clip the output,
        where its slopes are 0."""
        rel = np.asarray(rel_xy_m, float)
        if rel.ndim == 1:
            rel = rel[None, :]
        shape = rel.shape[:-1]
        m = shape[-1]
        u = np.broadcast_to(np.asarray(yaw, float), (m,))
        pts = rel.reshape(-1, 2)
        uu = np.broadcast_to(u, (pts.shape[0] // m, m)).ravel()
        rail = float(self.rail_v)
        var = np.full(shape, float(self.noise_var))
        if not slope:
            val = self.unclipped(pts, uu)
            return np.clip(val, -rail, rail).reshape(shape), var
        val, gx, gy, gu = self.unclipped(pts, uu, slope=True)
        flat = ~(np.abs(val) < rail)
        gx[flat] = gy[flat] = gu[flat] = 0.0
        return (np.clip(val, -rail, rail).reshape(shape), var, (gx * gx + gy * gy).reshape(shape),
                gu.reshape(shape))

    def value_and_gradient(self, rel_xy_m, yaw: float, cls: int = 0):
        """(ave, var, (d ave/dx, d ave/dy, d ave/d yaw)) at one sensor-frame point (2,) for one
        target of yaw ``yaw`` [rad] (the Cramer-Rao bound's slopes, :func:`information`)."""
        rel = np.asarray(rel_xy_m, float).reshape(1, 2)
        val, gx, gy, gu = self.unclipped(rel, np.array([float(yaw)]), slope=True)
        rail = float(self.rail_v)
        g = np.array([gx[0], gy[0], gu[0]]) if abs(val[0]) < rail else np.zeros(3)
        return float(np.clip(val[0], -rail, rail)), float(self.noise_var), g


class ScaledModel:
    """An off-grid model (points, yaws) -> unclipped output times ``factor`` (another gain's)."""

    def __init__(self, model, factor: float):
        self.model, self.factor = model, float(factor)

    def __call__(self, rel_xy_m, yaw):
        return self.factor * np.asarray(self.model(rel_xy_m, yaw), float)


class YawIdentity(Identity):
    """The yaw [rad] of an elongated target of known class and size as the belief's continuous
    column (the filters keep it where a diameter's log goes, ``log_d``; the class column is the one
    class): the prior uniform over [0, pi), the prediction from :class:`YawLayers`, a circular
    kernel (Liu and West's, on the offsets from the circular mean, wrapped to a half-turn) and the
    circular summary (mean and sd on the doubled angle)."""

    def __init__(self, image: ElectricImage):
        layers = properties_of(image)
        if not isinstance(layers, YawLayers):
            raise ImageError("YawIdentity needs an image whose property_layers are YawLayers")
        self.layers = layers
        self.classes = layers.classes
        self.contrasts = layers.contrasts
        self.range = layers.range
        self.has_height = False

    def draw(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        return rng.uniform(0.0, np.pi, n), np.zeros(n, np.int64)

    def log_prior(self, log_d, cls, xy_log_prior):
        """Flat in yaw (any real yaw is a yaw: its period is a half-turn); -inf for another class."""
        return np.where(cls == 0, xy_log_prior, -np.inf)

    def centred(self, u, w):
        """The yaws as offsets from their circular mean, wrapped to a half-turn around it (the
        resample-move's random walk scales to their spread, not to the period's)."""
        mu, _ = circular_moments(u, w)
        return u if not np.isfinite(mu) else mu + wrap_half_turn(np.asarray(u, float) - mu)

    def recorded(self, u):
        return np.mod(np.asarray(u, float), np.pi)

    def _within_var(self, log_d, cls, w) -> float:
        var = circular_moments(log_d, w)[1]
        return var if np.isfinite(var) else np.pi ** 2 / 12.0

    def class_moments(self, log_d, cls, w):
        return [circular_moments(log_d, w)]

    def resample(self, rng, log_d, cls, moments):
        n = len(log_d)
        h_sq = float(n) ** (-2.0 / 5.0)
        eps = rng.standard_normal(n)
        mu, var = moments[0]
        if not np.isfinite(mu):
            return np.mod(log_d, np.pi)
        var = min(var, np.pi ** 2 / 12.0)          # at most the uniform's
        d = wrap_half_turn(np.asarray(log_d, float) - mu)
        return np.mod(mu + np.sqrt(1.0 - h_sq) * d + np.sqrt(h_sq * max(var, 0.0)) * eps, np.pi)

    def summary(self, log_d, cls, weights) -> dict:
        mu, var = circular_moments(log_d, weights)
        lay = self.layers
        return {"class": lay.cls, "p_class": 1.0, "p_classes": {lay.cls: 1.0},
                "diameter_m": lay.diameter_m, "diameter_sd_m": 0.0, "contrast": lay.contrast,
                "aspect": lay.aspect, "yaw_rad": mu, "yaw_sd_rad": float(np.sqrt(var)) if np.isfinite(var) else float("inf"),
                "known": ["class", "diameter", "aspect"]}


def make_identity(image: ElectricImage) -> Identity:
    """The identity the image's property layers are for: the diameter and class
    (:class:`PropertyLayers`), or an elongated target's yaw (:class:`YawLayers`)."""
    return YawIdentity(image) if isinstance(properties_of(image), YawLayers) else Identity(image)
