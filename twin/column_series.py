"""The exact field of a vertical column spanning the water between the insulating surface and floor
(paper section VI-C), for the point emitters: the cosine series in depth and, term by term, the
modified-Bessel series of the transmission problem at the column's surface (``[field] columns =
"series"``, :class:`ColumnSeries`, a part of :class:`electrolocation.twin.field.FieldModel`).

Derivation
----------
The water is the slab -D <= z <= 0, conductivity sigma_w, with insulating (Neumann) planes at the
surface z = 0 and the floor z = -D. A current I enters at the emitter tip (rho_s, theta_s, z_s)
(cylindrical coordinates about the column's axis). The functions cos(k_n z), k_n = n pi / D,
n = 0, 1, ..., are the Neumann eigenfunctions of the slab (d/dz vanishes on both planes), with
int cos^2 = D for n = 0 and D / 2 for n >= 1. Expanding div(sigma grad phi) = -I delta(r - r_s)
in them gives, mode by mode, (grad_h^2 - k_n^2) phi_n = -(I / (sigma_w N_n)) cos(k_n z_s)
delta_2(r_h - r_s), whose free 2-D Green's functions are -ln(rho) / (2 pi) (n = 0) and
K_0(k_n rho) / (2 pi). So, without the column,

    phi_0 = I / (2 pi sigma_w D) [ -ln|r_h - r_s| + 2 sum_{n>=1} cos(k_n z) cos(k_n z_s) K_0(k_n |r_h - r_s|) ],

which is the image series of both planes (every image +I, at z_s + 2 j D and -z_s + 2 j D) summed
to convergence, up to a constant (Poisson's summation formula; tested against the image sum).

A column of radius a and conductivity sigma_t spanning the slab is invariant along z and meets both
planes at right angles, so the same cos(k_n z) separate the problem inside it too, and the two
transmission conditions at rho = a (phi continuous, sigma d phi / d rho continuous) hold mode by mode
and, by Graf's addition theorem, angular order by order:

    K_0(k |r_h - r_s|) = sum_m eps_m I_m(k rho) K_m(k rho_s) cos(m (theta - theta_s)),  rho < rho_s,
    eps_0 = 1, eps_m = 2.

Outside, order m of mode n gains R_m K_m(k rho) K_m(k rho_s); inside it is T_m I_m(k rho)
K_m(k rho_s). With x = k a and primes d/dx, the two conditions give

    R_m = (sigma_t - sigma_w) I_m'(x) I_m(x) / (sigma_w K_m'(x) I_m(x) - sigma_t K_m(x) I_m'(x)).

(Perfect insulator: R_m = -I_m' / K_m', d phi / d rho = 0; perfect conductor: R_m = -I_m / K_m,
phi = 0 at rho = a in every mode n >= 1, the column an equipotential; the n = 0 mode's constant is
its potential.) The n = 0 mode is the 2-D transmission problem of the Laplace equation:
-ln|r_h - r_s| = -ln rho_s + sum_{m>=1} (rho / rho_s)^m cos(m dtheta) / m, each order scattered
with R = -chi2, chi2 = (sigma_t - sigma_w) / (sigma_t + sigma_w), and the order m = 0 not at all
(a constant; the column carries no net current). That series sums in closed form: the line source's
image in the circle,

    phi_sc,0 = I / (2 pi sigma_w D) chi2 ln |1 - t e^{i dtheta}|,  t = a^2 / (rho_s rho),

whose first order in t, -chi2 t cos(dtheta), is the 2-D dipole chi2 a^2 E_h . r_h / rho^2 of the
line-dipole model (twin.field_columns) in the field E_h of the n = 0 mode (the depth-averaged field). The scattered potential at
the sensor (rho, theta, z) is therefore

    phi_sc = I / (2 pi sigma_w D) { chi2 ln|1 - t e^{i dtheta}|
             + 2 sum_{n>=1} cos(k_n z) cos(k_n z_s) sum_{m>=0} eps_m R_m(k_n a) K_m(k_n rho_s) K_m(k_n rho) cos(m dtheta) }.

It is symmetric in (source, sensor): reciprocity. The twin sums it for the emitters' +I and -I
(I = twin.field_sources.emitter_current_a: the 2 V drive through the water's spreading resistance
and each tip's interface impedance, so I / (2 pi sigma_w D) = 2 k / D with the FieldModel's
k = I / (4 pi sigma_w)) at both sensing tips; the reading is the difference, sensor a minus b.

Several columns (:class:`Interaction`). The columns polarise each other, and in the map it matters:
a conductor's n >= 1, m = 0 response (the charge that runs along it, the column an equipotential
across the emitters' depth-varying potential) reaches the next column as exp(-pi d / D), d / D ~ 0.4
there, and changes the readings by up to 60 % of their peak near the brass column (measured against
the joint BEM). Mode by mode the problem stays separable: column j's outgoing coefficients b_j (in
the basis K_m(k rho_j) / K_m(k a_j) e^{i m theta_j}, orders -M..M) are its reflections R'_m =
R_m K_m / I_m (k a_j) of the regular field about it (basis I_l(k rho_j) / I_l(k a_j) e^{i l theta_j}):
the emitters' (coefficients alpha_j, from Graf's theorem as above) and the other columns' outgoing
waves, translated by Graf's addition theorem

    K_m(k rho_i) e^{i m theta_i} = sum_l (-1)^l K_{m-l}(k d_ij) e^{i (m-l) beta_ij} I_l(k rho_j) e^{i l theta_j},

d_ij e^{i beta_ij} = c_j - c_i (rho_j < d_ij); for n = 0 the Laplace form, (a_i / rho_i)^|m| e^{i m
theta_i} = a_i^|m| (conj) (c_j - c_i + z_j)^-|m| expanded binomially (the constant dropped: it does
not scatter). So b = (1 - R T)^-1 R alpha, and the change from the single columns' b = R alpha is
W alpha with W_n = (1 - R T)^-1 R T R, one matrix a mode, built once per layout of the columns. The
interaction's modes fall as exp(-k_n g), g the least gap between two columns' surfaces, and its orders as
(a / (d - a))^m, so N = ln(1 / INTERACTION_TOL) D / (pi g) modes and M = ln(INTERACTION_TOL) /
ln(max a / (d - a)) orders (the map: 21 modes, 13 orders, W 162 x 162 a mode). Tested against the
joint BEM of two columns (within 0.5 % of the peak where single scattering is off by 60 %) and for
reciprocity. The line dipoles and the exact spheres take no interaction; a sphere and a column
do not interact here either.

Numerics
--------
R_m alone under- and overflows (I_m(x) ~ (x/2)^m / m!), so the series is summed in bounded factors:
S_m = R_m K_m(x)^2 (-> -chi2 / (2 m) for small x) and Lambda_m(rho) = K_m(k rho) / K_m(k a) (<= 1),
the term eps_m S_m Lambda_m(rho_s) Lambda_m(rho) cos(m dtheta). With u_m = I_{m+1} / I_m (backward
recurrence u_{m-1} = 1 / (2 m / x + u_m), started well above the orders used: Miller's algorithm)
and q_m = K_m / K_{m-1} (forward recurrence q_{m+1} = 1 / q_m + 2 m / x from K_1 / K_0 = k1e / k0e,
stable for K), I_m' / I_m = u_m + m / x, K_m' / K_m = m / x - q_{m+1} and the Wronskian gives
I_m K_m = 1 / (x (q_{m+1} + u_m)), so

    S_m = (beta - 1) g_I I_m K_m / (g_K - beta g_I),  beta = sigma_t / sigma_w, g_I = I_m'/I_m, g_K = K_m'/K_m,

finite for beta from 0 to 1e12 (aluminium in fresh water: 2e9). The column's table (S and q(k_n a)
for every n, m) is built once per scene; a reading takes K_0, K_1 at each tip's k_n rho
(scipy.special's k0e, k1e through their Cython entries, inside the compiled loop) and recurs in m.

Convergence. In m: for large m, S_m Lambda_m Lambda_m ~ -chi2 t^m / m, geometric in
t = a^2 / (rho_s rho) < 1 (at fixed n the terms decrease monotonically in m); the sum stops when a
term, times the geometric tail 1 / (1 - ratio of the last two terms), is below the mode's share of
the tolerance (a quarter of it over the most modes the n-series can take, below). In n:
K_m(k rho_s) K_m(k rho) / K_m(k a)^2 ~ exp(-k_n (rho_s + rho - 2 a)), so the n-series converges
geometrically with ratio r = exp(-pi (rho_s + rho - 2 a) / D), however the depths fall: the factor
cos(k_n z) cos(k_n z_s) does not decay, and with source and sensor at the same depth (the
electrodes all are) it is cos^2 >= 0, every term of one sign, the slowest case; the series then needs
about D ln(1 / tol) / (pi (rho_s + rho - 2 a)) terms (the map's 160 mm water, a relative 1e-12:
both tips 40 mm from a column's surface 17 modes and at most 11 orders, 20 mm 35 and 16, 5 mm 148
and 46, at the clearance CLEARANCE_M = 1 mm 782 and 207 (the map's aluminium column); the estimate
within 15 %, tests/twin/test_column_series.py). It stops when the bound on the rest of the terms
(2 B_n r / (1 - r), B_n the m-sum of absolute terms) is below the tolerance and k_n (rho_s + rho -
2 a) >= 1 (past the modes that do not yet decay). The loops are compiled (twin.column_kernels). The tolerance is absolute: ABS_TOL_NOISE of the scene's input noise
per (emitter, sensor, column) term, as the exact spheres' (twin.sphere). Tested against the brute-
force image sum of the slab at the column's surface (the boundary conditions), the limits, the 2-D
closed form, reciprocity and the joint BEM (tests/twin/test_column_series.py).

A tip nearer a column's surface than CLEARANCE_M is read as if at that distance (on the same
bearing): the electrodes cannot be there (the wires would cross the column), the series needs
~(D / clearance) terms there, and the map's image grid still reads every pose. The line dipoles
evaluate such poses as they are; the BEM gives them its line dipoles.
"""

from __future__ import annotations

import math

import numpy as np

from electrolocation.models.scene import SceneError

# A tip within this distance of a column's surface [m] is read at it (module docstring): 1 mm,
# about three of the tip wire's 0.38 mm diameters; a real carriage keeps far more (the wires reach
# 50 mm down and would hit the column)
CLEARANCE_M = 1e-3
# per (emitter, sensor, column) term: the series' tail at most this fraction of the scene's input-
# referred noise (0.3 uV in the map: 3e-13 V), as the exact spheres' twin.sphere.ABS_TOL_NOISE
ABS_TOL_NOISE = 1e-6
# the table's reach: mode n up to N where exp(-k_N 2 CLEARANCE) < TABLE_TAIL, order m up to M where
# (a / (a + CLEARANCE))^(2 M) < TABLE_TAIL (both tips at the clearance: the slowest pair)
TABLE_TAIL = 1e-14

def contrast_2d(sigma_t, sigma_w):
    """chi2 = (sigma_t - sigma_w) / (sigma_t + sigma_w), the n = 0 mode's reflection (-chi2)."""
    return (np.asarray(sigma_t, float) - sigma_w) / (np.asarray(sigma_t, float) + sigma_w)


def table_size(radius_m: float, depth_m: float) -> tuple[int, int]:
    """(N, M): the highest mode n and order m the column's table holds (TABLE_TAIL)."""
    n = int(math.ceil(-math.log(TABLE_TAIL) * depth_m / (math.pi * 2.0 * CLEARANCE_M))) + 2
    t = (radius_m / (radius_m + CLEARANCE_M)) ** 2
    m = int(math.ceil(math.log(TABLE_TAIL) / math.log(t))) + 2
    return n, m


def column_table(radius_m: float, sigma_t: float, sigma_w: float, depth_m: float, n_max: int | None = None,
                 m_max: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The column's table: (S (N + 1, M + 1), q (N + 1, M + 2), k0e (N + 1,)) at x_n = k_n a, row
    n = 0 unused (the closed form): S[n, m] = R_m(x_n) K_m(x_n)^2, q[n, m] = K_m / K_{m-1} (x_n)
    for m >= 1, k0e[n] = K_0(x_n) e^{x_n} (module docstring)."""
    from scipy.special import k0e, k1e
    n_def, m_def = table_size(radius_m, depth_m)
    n_max = n_def if n_max is None else n_max
    m_max = m_def if m_max is None else m_max
    n = np.arange(n_max + 1)
    x = np.maximum(n, 1) * math.pi / depth_m * radius_m          # row 0 a placeholder (x_1)
    # q_m, m = 1 .. M + 1 (forward; K dominant)
    q = np.zeros((n_max + 1, m_max + 2))
    q[:, 1] = k1e(x) / k0e(x)
    for m in range(1, m_max + 1):
        q[:, m + 1] = 1.0 / q[:, m] + 2.0 * m / x
    # u_m = I_{m+1} / I_m, m = 0 .. M (backward from well above, Miller)
    start = m_max + 40 + int(2 * x.max() + 0.5 * math.sqrt(x.max()) * 10)
    u = np.zeros_like(x)
    us = np.zeros((n_max + 1, m_max + 1))
    for m in range(start, 0, -1):
        u = 1.0 / (2.0 * m / x + u)                            # u_{m-1}
        if m - 1 <= m_max:
            us[:, m - 1] = u
    mm = np.arange(m_max + 1)[None, :]
    g_i = us + mm / x[:, None]
    g_k = mm / x[:, None] - q[:, 1:m_max + 2]
    ik = 1.0 / (x[:, None] * (q[:, 1:m_max + 2] + us))
    beta = sigma_t / sigma_w
    if math.isinf(beta):
        s = -ik
    else:
        s = (beta - 1.0) * g_i * ik / (g_k - beta * g_i)
    s[0] = 0.0
    q[0] = 0.0
    return np.ascontiguousarray(s), np.ascontiguousarray(q), np.ascontiguousarray(k0e(x))


_INTERACTIONS: dict = {}       # the layouts' Interaction, per process (ColumnSeries._series_interaction)
_TABLES: dict = {}             # the columns' tables, per process (ColumnSeries._setup_series_columns)


class ColumnSeries:
    """The columns read by their exact series (``[field] columns = "series"``): their tables and the
    compiled sum, read from the FieldModel's attributes (``is_series_column``, ``radius_m``,
    ``sigma_w``, ``depth_m``, ``k``)."""

    def _setup_series_columns(self, scene, objs) -> None:
        sel = self.is_series_column
        cols = [o for o, e in zip(objs, sel) if e]
        self._series_radius = np.ascontiguousarray(self.radius_m[sel])
        self._series_chi2 = np.ascontiguousarray(contrast_2d([o.conductivity_s_per_m for o in cols], self.sigma_w)
                                                 if cols else np.zeros(0))
        if self.quadrature:                    # a column is resistive: no quadrature output
            self._series_chi2 = np.zeros_like(self._series_chi2)
        n_max = max([table_size(o.radius_m, self.depth_m)[0] for o in cols], default=1)
        m_max = max([table_size(o.radius_m, self.depth_m)[1] for o in cols], default=1)
        s, q, k0 = np.zeros((len(cols), n_max + 1, m_max + 1)), np.zeros((len(cols), n_max + 1, m_max + 2)), \
            np.ones((len(cols), n_max + 1))
        for j, o in enumerate(cols):
            key = (o.radius_m, o.conductivity_s_per_m, self.sigma_w, self.depth_m, n_max, m_max)
            if key not in _TABLES:
                if len(_TABLES) > 32:
                    _TABLES.clear()
                _TABLES[key] = column_table(*key)
            s_j, q[j], k0[j] = _TABLES[key]
            if not self.quadrature:
                s[j] = s_j
        self._series_s, self._series_q, self._series_k0 = s, q, k0
        self._series_tol = ABS_TOL_NOISE * scene.amplifier.input_noise_v
        self._series_sigma = np.array([o.conductivity_s_per_m for o in cols], float)
        if len(cols) > 1 and not self.quadrature:          # the interaction at set-up: a bad layout refused first
            try:
                self._series_interaction(self._series_centres[0])
            except ValueError as exc:
                raise SceneError(f"{scene.source}: [field] columns = \"series\": {exc}") from None

    def _series_columns(self, pts, ep, en, centres, out) -> None:
        """Add the series columns at ``centres`` (1 or n, Kc, 3) into ``out`` (n, P): each column's
        series, then (two or more columns) their interaction (:class:`Interaction`)."""
        from electrolocation.twin import column_kernels     # numba, loaded when first read
        bad = column_kernels.series(pts, ep, en, centres, self._series_radius, self._series_chi2, self._series_s, self._series_q,
                     self._series_k0, self.k, self.depth_m, CLEARANCE_M, self._series_tol, out)
        if bad:
            raise RuntimeError(f"column series: {bad} terms short of their tolerance (the table's reach)")
        if centres.shape[1] < 2 or self.quadrature:
            return
        pref = 2.0 * self.k / self.depth_m
        if len(centres) == 1:
            groups = [(slice(None), centres[0])]
        else:                                   # per-pose centres: one interaction per distinct layout
            flat = np.ascontiguousarray(centres[:, :, :2]).reshape(len(centres), -1)
            _, first, inv = np.unique(flat, axis=0, return_index=True, return_inverse=True)
            groups = [(np.flatnonzero(inv.ravel() == g), centres[f]) for g, f in enumerate(first)]
        for idx, cen in groups:
            inter = self._series_interaction(cen)
            p, a, b = pts[idx], ep[idx], en[idx]
            for s0 in range(0, len(p), INTERACTION_CHUNK):
                sl = slice(s0, s0 + INTERACTION_CHUNK)
                corr = inter.correction_compiled(p[sl], a[sl], b[sl]) if len(p[sl]) < 32 else \
                    inter.correction(p[sl], a[sl], b[sl])
                if isinstance(idx, slice):
                    out[sl] += pref * corr
                else:
                    out[idx[sl]] += pref * corr

    def _series_interaction(self, centres) -> "Interaction":
        """The :class:`Interaction` of the series columns at ``centres`` (Kc, 3), built once per layout
        (a twin passes the same centres every reading; a trial's placement moves them)."""
        key = (np.ascontiguousarray(centres[:, :2]).tobytes(), self._series_radius.tobytes(),
               self._series_sigma.tobytes(), float(self.sigma_w), float(self.depth_m), INTERACTION_TOL)
        if key not in _INTERACTIONS:          # per process: a table's trials build a FieldModel each
            if len(_INTERACTIONS) > 8:
                _INTERACTIONS.clear()
            _INTERACTIONS[key] = Interaction(centres[:, :2], self._series_radius, self._series_sigma, self.sigma_w,
                                             self.depth_m,
                                             names=[n for n, e in zip(self.names, self.is_series_column) if e])
        return _INTERACTIONS[key]


# Columns polarise each other (module docstring, "Several columns"): the modes and orders of the
# interaction, from the tolerance of its terms relative to the single columns' (INTERACTION_TOL).
# 1e-7 of the map's 3.6 mV peak is 0.4 nV, a thousandth of the 0.3 uV input noise (1e-10 took 30
# modes and 18 orders in the map, 3.2 times the work, for changes below 1e-7 of the peak)
INTERACTION_TOL = 1e-7
INTERACTION_MAX_ORDER = 40
# two columns nearer than this (surface to surface) are refused: the interaction would take more than
# ln(1e10) D / (pi g) ~ 120 modes of (Kc (2 M + 1))^2 complex matrices (160 mm of water)
INTERACTION_MIN_GAP_M = 0.01
INTERACTION_CHUNK = 4000               # poses a block (memory: (poses, 2, Kc, 2 M + 1) complex arrays)


class Interaction:
    """The columns' mutual polarisation, mode by mode (module docstring, "Several columns"): for each
    mode n up to ``n_modes`` the matrix W_n = (1 - R T)^-1 R T R that turns the regular coefficients
    of the emitters' field about every column into the change of the columns' outgoing coefficients
    that the other columns cause (R the columns' reflections, T the translations between them, both
    in bases normalised at each column's surface)."""

    def __init__(self, centres_xy, radii, sigmas, sigma_w: float, depth_m: float, names=None):
        from scipy.special import comb, ive, kve
        c = np.asarray(centres_xy, float).reshape(-1, 2)
        a = np.asarray(radii, float)
        beta = np.asarray(sigmas, float) / sigma_w
        self.centres, self.radii, self.depth = c, a, depth_m
        nc = len(a)
        dz = c[:, None, :] - c[None, :, :]
        d = np.hypot(dz[..., 0], dz[..., 1])
        off = ~np.eye(nc, dtype=bool)
        gaps = d - a[:, None] - a[None, :]
        gap = gaps[off].min()
        self.n_modes = int(math.ceil(math.log(1 / INTERACTION_TOL) * depth_m / (math.pi * max(gap, 1e-300))))
        if gap < INTERACTION_MIN_GAP_M:
            i, j = np.argwhere(off & (gaps == gap))[0]
            ni, nj = (names[i], names[j]) if names is not None else (i, j)
            raise ValueError(f"columns {ni!r} and {nj!r} are {gap * 1e3:.3g} mm apart (surface to surface), nearer than the "
                             f"series' interaction serves ({INTERACTION_MIN_GAP_M * 1e3:.3g} mm: {self.n_modes} modes)")
        ratio = max(float(max(a[i], a[j]) / (d[i, j] - max(a[i], a[j]))) for i in range(nc) for j in range(nc) if i != j)
        self.m_max = INTERACTION_MAX_ORDER if ratio >= 0.5 else \
            min(INTERACTION_MAX_ORDER, int(math.ceil(math.log(INTERACTION_TOL) / math.log(ratio))))
        mq = np.arange(-self.m_max, self.m_max + 1)
        q = len(mq)
        chi2 = contrast_2d(sigmas, sigma_w)
        self.W = np.zeros((self.n_modes + 1, nc * q, nc * q), complex)
        for n in range(self.n_modes + 1):
            r = np.zeros((nc, q), complex)
            t = np.zeros((nc * q, nc * q), complex)
            if n == 0:
                r[:] = np.where(mq == 0, 0.0, -chi2[:, None])
            else:
                k = n * math.pi / depth_m
                am = np.abs(mq)
                x = k * a[:, None]
                ii, kk = ive(am, x), kve(am, x)
                di = (ive(am - 1, x) + ive(am + 1, x)) / 2
                dk = -(kve(am - 1, x) + kve(am + 1, x)) / 2
                b = beta[:, None]
                with np.errstate(invalid="ignore"):
                    rs = np.where(np.isinf(b), -ii / kk, (b - 1) * di * ii / (dk * ii - b * kk * di))   # R e^{-2x}
                r[:] = rs * kk / ii
            for j in range(nc):
                for i in range(nc):
                    if i == j:
                        continue
                    u = complex(c[j, 0] - c[i, 0], c[j, 1] - c[i, 1])
                    blk = np.zeros((q, q), complex)        # [l, m]: regular order l at j from outgoing m at i
                    if n == 0:
                        for mi, m in enumerate(mq):
                            if m == 0:
                                continue
                            for lp in range(1, self.m_max + 1):
                                v = a[i] ** abs(m) * a[j] ** lp * (-1) ** lp * comb(abs(m) + lp - 1, lp)
                                if m > 0:
                                    blk[-lp + self.m_max, mi] = v * np.conj(u) ** (-m - lp)
                                else:
                                    blk[lp + self.m_max, mi] = v * u ** (-abs(m) - lp)
                    else:
                        k = n * math.pi / depth_m
                        du, ang = abs(u), np.angle(u)
                        ll, mm = np.meshgrid(mq, mq, indexing="ij")
                        blk = ((-1.0) ** np.abs(ll) * kve(np.abs(mm - ll), k * du) * np.exp(1j * (mm - ll) * ang)
                               * ive(np.abs(ll), k * a[j]) / kve(np.abs(mm), k * a[i])
                               * math.exp(-k * (du - a[i] - a[j])))
                    t[j * q:(j + 1) * q, i * q:(i + 1) * q] = blk
            rd = r.reshape(-1)
            rt = rd[:, None] * t
            self.W[n] = np.linalg.solve(np.eye(nc * q) - rt, rt * rd[None, :])
        self.orders = mq
        # the columns' own factors of the incident and outgoing bases (module docstring)
        am = np.abs(mq)
        kn = np.arange(self.n_modes + 1)[:, None, None] * math.pi / depth_m
        self._ive_a = ive(am, kn * a[None, :, None])                             # (N + 1, Kc, Q)
        self._kve_a = kve(am, kn * a[None, :, None])
        self._alpha0 = np.where(am == 0, 0.0, 1.0 / (2 * np.maximum(am, 1)))

    def correction_compiled(self, points, ep, en, clearance: float = CLEARANCE_M) -> np.ndarray:
        """:meth:`correction` by the compiled loop (a few poses: a twin's reading)."""
        from electrolocation.twin import column_kernels     # numba, loaded when first read
        out = np.zeros(np.shape(points)[:2])
        column_kernels.interaction_poses(np.ascontiguousarray(points, dtype=float), np.ascontiguousarray(ep, dtype=float),
                           np.ascontiguousarray(en, dtype=float), np.ascontiguousarray(self.centres),
                           np.ascontiguousarray(self.radii), self.W, np.ascontiguousarray(self._ive_a),
                           np.ascontiguousarray(self._kve_a), np.ascontiguousarray(self._alpha0, dtype=float),
                           np.ascontiguousarray(self.orders), self.depth, clearance, out)
        return out

    def correction(self, points, ep, en, clearance: float = CLEARANCE_M) -> np.ndarray:
        """(N, P) the bracket's change by the columns' interaction (module docstring), for the sensors
        ``points`` (N, P, 3) and the emitters ep, en (N, 3) (+1, -1)."""
        from scipy.special import k0e, k1e
        c, a, depth, mq = self.centres, self.radii, self.depth, self.orders
        am = np.abs(mq)
        n_pose, n_pts = points.shape[:2]
        srcs = np.stack([ep, en], axis=1)                                       # (N, 2, 3)

        def polar(p):                                                          # (N, S, 3) -> (N, S, Kc)
            dx = p[..., None, 0] - c[:, 0]
            dy = p[..., None, 1] - c[:, 1]
            return np.maximum(np.hypot(dx, dy), a + clearance), np.arctan2(dy, dx)

        def k_orders(x):
            """K_m(x) e^x, m = 0 .. M, by the forward recurrence (stable for K): (..., M + 1)."""
            ks = np.empty(x.shape + (self.m_max + 1,))
            ks[..., 0] = k0e(x)
            if self.m_max:
                ks[..., 1] = k1e(x)
            for m in range(1, self.m_max):
                ks[..., m + 1] = ks[..., m - 1] + (2.0 * m / x) * ks[..., m]
            return ks[..., am]

        rs, ts = polar(srcs)
        rp, tp = polar(points)
        phase_s = np.exp(-1j * mq * ts[..., None])
        phase_s[:, 1] *= -1.0                                                   # the - emitter
        phase_p = np.exp(1j * mq * tp[..., None])
        out = np.zeros((n_pose, n_pts))
        for n in range(self.n_modes + 1):
            if n == 0:
                alpha = self._alpha0 * (a[:, None] / rs[..., None]) ** am
                gam = (a[:, None] / rp[..., None]) ** am
            else:
                k = n * math.pi / depth
                alpha = (np.cos(k * srcs[..., 2])[..., None, None] * k_orders(k * rs) * self._ive_a[n]
                         * np.exp(-k * (rs - a))[..., None])
                gam = (2 * np.cos(k * points[..., 2])[..., None, None] * k_orders(k * rp) / self._kve_a[n]
                       * np.exp(-k * (rp - a))[..., None])
            alpha = (alpha * phase_s).sum(axis=1).reshape(n_pose, -1)            # (N, Kc Q)
            # a few poses: einsum (BLAS's threads cost milliseconds a call on a busy machine); a batch: BLAS
            db = np.einsum("nq,pq->np", alpha, self.W[n]) if n_pose < 32 else alpha @ self.W[n].T
            out += np.einsum("npq,nq->np", (gam * phase_p).reshape(n_pose, n_pts, -1), db).real
        return out


