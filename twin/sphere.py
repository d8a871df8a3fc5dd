"""The exact field of a sphere in the emitters' field: the Legendre series whose first term is Eq. 1.

This is the readable numpy reference of the ``"exact"`` field model (``[field] model = "exact"``);
:func:`electrolocation.twin.field_kernels.spheres` sums the same terms in compiled loops for every
reading (tested against this module to 1e-12).

Free space. A point current source of strength k = I / (4 pi sigma_w) at s outside a sphere of
radius a and conductivity sigma_t centred at c; d = |s - c|, and an observation point at r with
rho = |r - c| (both outside). Expanding 1/|r - s| about c and matching, at rho = a, the potential
and the normal current sigma d phi / d rho of each Legendre order n (the textbook transmission
problem; e.g. Jackson, Classical Electrodynamics, sec. 3.3 and 4.4), the sphere adds outside

    dphi(r) = k sum_{n>=1} c_n (a / (d rho)) (a^2 / (d rho))^n P_n(cos gamma),
    c_n = n (sigma_w - sigma_t) / (n sigma_t + (n + 1) sigma_w),

gamma the angle between s - c and r - c. The n = 0 term is absent: it is the net current leaving
the sphere, zero because the sphere holds no source. Its n = 1 term, c_1 a^3 cos(gamma) / (d^2
rho^2) = chi a^3 E_f . (r - c) / |r - c|^3 with E_f = k (c - s) / d^3, is Eq. 1 exactly.

Truncation. With x = a^2 / (d rho) < 1 (both points outside the sphere) and |P_n| <= 1, the n-th
term is at most A x^n, A = k c* a / (d rho), c* = max_n |c_n| (<= 2 |c_1| for a plain sphere: the
ratio c_n / c_1 = n (sigma_t + 2 sigma_w) / (n sigma_t + (n + 1) sigma_w) lies in [1, 2)). The sum
stops at the first N with the tail bound A x^(N+1) / (1 - x) at most

    max(REL_TOL * A x, abs_tol),  REL_TOL = 1e-12,

per (source, observation) pair: 1e-12 of that pair's largest possible Eq. 1 term, or an absolute
floor in volts (``abs_tol``; the field model passes ABS_TOL_NOISE = 1e-6 of the scene's
input-referred noise, so a pair whose higher terms cannot reach a millionth of the noise costs one
term, Eq. 1: the near/far rule of the many-object scenes). The noise is ~1e-3 of an image's peak,
so 1e-6 would do for accuracy; 1e-12 is for smoothness: a pair's order changes where its tail
crosses the tolerance, a step in the reading of up to the tolerance, and the finite differences of
a calibration's curvature (lab.calibration) or of a slope check magnify such steps by 1/h or
1/h^2. At the built-in scenes' closest approach (sphere top 3 mm under a tip, x = 0.746 for the
38.1 mm sphere) that is about 100 terms; a pebble 0.1 m away (x ~ 1e-3) needs one. The series
is not summed past N_MAX = 2048 terms, enough for x <= X_MAX = 0.98 (a tip at least ~1 % of the
radius from the surface); the scene loader refuses an exact sphere closer to the electrodes' plane
(models.scene.series_min_gap_m), and the target's height layers stop there
(twin.images.height_range_m). The field model sizes each scene's table of c_n to the order its
spheres need 3 mm closer than placed (:func:`table_order`: a target placed by hand a little high);
closer still, the series is summed to the table's end, short of its tolerance.

The metal-water interface: see :func:`coefficients` (``surface_impedance``).
"""

from __future__ import annotations

import math

import numpy as np

from electrolocation.models.scene import SERIES_X_MAX, series_min_gap_m

REL_TOL = 1e-12          # per pair: the tail at most 1e-12 of that pair's Eq. 1 amplitude (module docstring)
ABS_TOL_NOISE = 1e-6     # per pair: or at most 1e-6 of the input-referred noise of one reading [fraction]
N_MAX = 2048             # the most terms summed: the tolerance holds for x = a^2 / (d rho) <= X_MAX
X_MAX = SERIES_X_MAX     # 0.98^1561 / 0.02 < 1e-12 = REL_TOL; the scene loader keeps the spheres within it
TABLE_MARGIN_M = 3e-3    # the table of c_n covers a sphere 3 mm closer to the electrodes than placed


def coefficients(sigma_t: float, sigma_w: float, radius_m: float, n_max: int = N_MAX,
                 surface_impedance_ohm_m2: complex = 0.0) -> np.ndarray:
    """c_n for n = 0..n_max (c_0 = 0), complex if the interface impedance is.

    ``surface_impedance_ohm_m2`` Z_s: a metal's double layer, an impedance per unit area in series
    with the metal at its surface. The current density through the surface J = sigma_t E_n(inside)
    also drops J Z_s across the layer, so the potential jumps: phi_out - phi_in = Z_s J. For the
    n-th multipole inside, phi_in = B r^n P_n, J = -sigma_t n B a^(n-1) P_n at r = a, so the outside
    sees the potential B a^n (1 + sigma_t n Z_s / a) for the radial current sigma_t n B a^(n-1): the
    same as a plain sphere of conductivity

        sigma_n = sigma_t / (1 + n sigma_t Z_s / a)

    for that multipole (potential and current continuous). Z_s -> 0 gives sigma_t; Z_s -> inf gives
    0, the insulator. Each order sees its own effective conductivity, so c_n uses sigma_n.
    """
    n = np.arange(n_max + 1, dtype=float)
    zs = complex(surface_impedance_ohm_m2)
    if isinstance(sigma_t, complex) or isinstance(sigma_w, complex):   # an R-C object's complex conductivities
        st = sigma_t / (1.0 + n * sigma_t * zs / radius_m) if zs != 0 else np.full(n.shape, complex(sigma_t))
        return n * (sigma_w - st) / (n * st + (n + 1.0) * sigma_w)
    if math.isinf(sigma_t) and zs == 0:                  # a perfect conductor: c_n = -1
        return np.where(n > 0, -1.0, 0.0)
    if zs == 0:
        st = np.full(n.shape, float(sigma_t))
    elif not math.isfinite(abs(zs)):
        st = np.zeros(n.shape)
    else:
        st = sigma_t / (1.0 + n * sigma_t * zs / radius_m)
    c = n * (sigma_w - st) / (n * st + (n + 1.0) * sigma_w)
    return c if np.iscomplexobj(c) else c.astype(float)


def double_layer_impedance(c_dl_f_per_m2: float, r_ct_ohm_m2: float, freq_hz) -> np.ndarray:
    """Z_s [ohm m^2] of a double layer: R_ct in parallel with C_dl, at ``freq_hz``."""
    w = 2.0 * np.pi * np.asarray(freq_hz, float)
    return r_ct_ohm_m2 / (1.0 + 1j * w * r_ct_ohm_m2 * c_dl_f_per_m2)


SQUARE_HARMONICS = 199      # the drive's odd harmonics summed; the rest (2e-3 of the weight) taken at Z_s = 0
# An object's bulk capacitance (the R-C contrast, ``[[objects]] capacitance_nf``): the water's own permittivity
# enters its complex conductivity sigma_w + j w eps_w, as efish-physics-model's C_w does
# (objects/Worm_SmallSpherical.py). Water's relative permittivity: 80.1 at 20 C, 78.4 at 25 C, 87.9 at 0 C
# (CRC Handbook); salt lowers it a little (about 72-75 in sea water). At 1 kHz w eps_w / sigma_w is 3e-4
# in the paper's fresh water (160 uS/cm), so it matters only in the R-C contrast's high-frequency limit.
WATER_REL_PERMITTIVITY = 80.0
EPS0_F_PER_M = 8.8541878128e-12     # the vacuum permittivity (CODATA 2018)
DETECTORS = ("in-phase", "quadrature")
# An R-C object's harmonics: its contrast relaxes with tau = (eps_t + 2 eps_w) / (sigma_t + 2 sigma_w), which
# for a small tau is still moving past the 199th harmonic. Summed to the 1999th, the detected n = 1 term is
# within 2e-9 of the square wave's time-domain closed form for tau >= 20 us and within 1e-5 for tau = 0.3 us
# (tests/twin/test_rc_contrast.py); set-up cost ~10 ms a sphere.
RC_HARMONICS = 1999


def rc_sphere(resistance_ohm: float, capacitance_f: float, radius_m: float) -> tuple[float, float]:
    """(sigma_t [S/m], eps_t [F/m]) of a sphere of radius a given as efish-physics-model's R and C:
    R = 2 / (pi a sigma_t), C = pi a eps_t / 2 (objects/Worm_SmallSpherical.py,
    initiate_electrical_properties), so that the dipole's contrast is (Y - Y_w) / (Y + 2 Y_w) with
    Y = 1 / R + j w C and the water's Y_w = 1 / R_w + j w C_w of the same form."""
    return 2.0 / (math.pi * radius_m * resistance_ohm), 2.0 * capacitance_f / (math.pi * radius_m)


def rc_contrast(sigma_t: float, eps_t: float, sigma_w: float, freq_hz, *,
                eps_w: float = WATER_REL_PERMITTIVITY * EPS0_F_PER_M) -> np.ndarray:
    """Eq. 1's complex contrast chi(w) = (s_t - s_w) / (s_t + 2 s_w), s = sigma + j w eps, of an object
    with a bulk capacitance (the R-C contrast) at ``freq_hz``."""
    w = 2.0 * np.pi * np.asarray(freq_hz, float)
    st, sw = sigma_t + 1j * w * eps_t, sigma_w + 1j * w * eps_w
    return (st - sw) / (st + 2.0 * sw)


def detected_coefficients(sigma_t: float, sigma_w: float, radius_m: float, c_dl_f_per_m2: float | None,
                          r_ct_ohm_m2: float | None, drive_hz: float, n_max: int = N_MAX, *,
                          permittivity_f_per_m: float | None = None, detector: str = "in-phase") -> np.ndarray:
    """The c_n the rig's synchronous detector sees for a sphere with a double layer (``c_dl_f_per_m2``,
    ``r_ct_ohm_m2``; None: none) and/or a bulk capacitance (``permittivity_f_per_m``, eps_t; None: a
    resistive sphere), driven by a square wave.

    The drive is a square wave (paper III-A), sum over odd k of (4 / (pi k)) sin(k w t); a response
    H_k at each harmonic is Re H_k sin(k w t) + Im H_k cos(k w t). The in-phase detector multiplies by
    the same square wave and averages (electrolocation.twin.electronics), so it reads
    sum_k 8 / (pi^2 k^2) Re H_k (weights summing to 1; a resistive H gives itself back). The quadrature
    detector (``detector = "quadrature"``) multiplies by the square wave a quarter period earlier,
    sign(cos w t) = sum over odd k of (4 / (pi k)) (-1)^((k-1)/2) cos(k w t), and reads
    sum_k 8 / (pi^2 k^2) (-1)^((k-1)/2) Im H_k: zero for a resistive object, positive where H leads
    (a capacitive object's contrast, which rises with the frequency, leads). Each order n's response is c_n at Z_s(k w) and sigma_t + j k w eps_t (the water
    sigma_w + j k w eps_w then: WATER_REL_PERMITTIVITY). The in-phase output's harmonics above
    SQUARE_HARMONICS (RC_HARMONICS for an R-C object; 2e-3 of the weight, 2e-4) are taken together at the next one (exact for a resistive
    object; a double layer's capacitance has all but shorted it there, an R-C object's contrast is
    within 1/(k w tau) of its high-frequency limit); the quadrature's, of alternating sign, are left
    out (the next term is 2e-5 of the weight)."""
    if detector not in DETECTORS:
        raise ValueError(f"detector {detector!r}: expected one of {list(DETECTORS)}")
    top = SQUARE_HARMONICS if permittivity_f_per_m is None else RC_HARMONICS
    k = np.arange(1, top + 1, 2, dtype=float)
    w = 8.0 / (np.pi ** 2 * k ** 2)
    eps_w = WATER_REL_PERMITTIVITY * EPS0_F_PER_M

    def at(harmonic: float) -> np.ndarray:
        f = harmonic * drive_hz
        zs = 0.0 if c_dl_f_per_m2 is None else complex(double_layer_impedance(c_dl_f_per_m2, r_ct_ohm_m2, f))
        if permittivity_f_per_m is None:
            return coefficients(sigma_t, sigma_w, radius_m, n_max, zs)
        om = 2.0 * math.pi * f
        return coefficients(complex(sigma_t, om * permittivity_f_per_m), complex(sigma_w, om * eps_w), radius_m,
                            n_max, zs)

    out = np.zeros(n_max + 1)
    if detector == "quadrature":
        for kk, wk in zip(k, w):
            out += wk * (1.0 if kk % 4 == 1 else -1.0) * np.imag(at(kk))
        return out
    for kk, wk in zip(k, w):
        out += wk * np.real(at(kk))
    return out + (1.0 - w.sum()) * np.real(at(top + 2))


def table_order(radius_m: float, gap_m: float) -> int:
    """The terms a sphere's table needs: the order of the rule at x = (a / (a + g))^2, g its gap
    to the electrodes' plane less TABLE_MARGIN_M (no less than the loader's least gap)."""
    g = max(gap_m - TABLE_MARGIN_M, series_min_gap_m(radius_m))
    x = (radius_m / (radius_m + g)) ** 2
    return int(min(N_MAX, max(2, np.ceil(np.log(REL_TOL * (1.0 - x)) / np.log(x)))))


def c_star(coef) -> float:
    """max_n |c_n|, the bound of the truncation rule."""
    return float(np.max(np.abs(np.asarray(coef)[1:])))


def perturbation(k: float, centre, radius_m: float, coef, sources, signs, points, *,
                 rel_tol: float = REL_TOL, abs_tol: float = 0.0, n_from: int = 1) -> np.ndarray:
    """The sphere's potential [V] at (P, 3) ``points`` for point sources of strength ``signs`` (S,)
    times k at (S, 3) ``sources``, summed over the sources: the series above, each (source, point)
    pair to its own truncation order. ``coef`` the (real) c_n table; ``n_from`` = 2 leaves out Eq. 1's
    term (the higher multipoles alone). Returns (P,)."""
    c = np.asarray(centre, float)
    coef = np.asarray(coef, float)
    u = np.asarray(sources, float)[:, None, :] - c                     # (S, 1, 3)
    v = np.asarray(points, float)[None, :, :] - c                      # (1, P, 3)
    d = np.linalg.norm(u, axis=-1)
    rho = np.linalg.norm(v, axis=-1)
    mu = np.clip((u * v).sum(-1) / (d * rho), -1.0, 1.0)               # cos gamma, (S, P)
    x = radius_m ** 2 / (d * rho)
    amp = k * c_star(coef) * radius_m / (d * rho)
    threshold = np.maximum(rel_tol * amp * x, abs_tol)
    total = np.zeros(mu.shape)
    active = np.ones(mu.shape, bool)                 # the pairs whose tail is still above the threshold
    p_prev, p_n = np.ones(mu.shape), mu.copy()        # P_0, P_1
    x_n = x.copy()
    for n in range(1, len(coef)):
        if n > 1:
            p_prev, p_n = p_n, ((2 * n - 1) * mu * p_n - (n - 1) * p_prev) / n
            x_n = x_n * x
        if n >= n_from:
            total += np.where(active, coef[n] * x_n * p_n, 0.0)
        active &= amp * x_n * x / (1.0 - x) > threshold              # the tail after term n
        if not active.any():
            break
    return k * (np.asarray(signs, float)[:, None] * (radius_m / (d * rho)) * total).sum(axis=0)


def series_order(x, coef, *, rel_tol: float = REL_TOL) -> np.ndarray:
    """The number of terms N the rule sums at ratio x (relative tolerance only): the least N >= 1
    with x^N / (1 - x) <= rel_tol (docs/physics.md's convergence table)."""
    x = np.asarray(x, float)
    n = np.ceil(np.log(rel_tol * (1.0 - x)) / np.log(x))
    return np.clip(n, 1, len(coef) - 1).astype(int)


# ------------------------------------------------------------------------------ the tank's mirrors

def reflection_group(order: int, depth_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The images of the insulating surface (z = 0) and floor (z = -D): the maps z -> eps z + 2 m D
    (x, y kept) that an even or odd number of reflections makes, with at most ``order`` reflections,
    sorted by that number (the identity first, then the surface's and the floor's first mirrors, ...).
    Returns (eps (G,), shift [m] (G,), reflections (G,)). eps = -1, m = 0 is the surface; eps = -1,
    m = -1 the floor; eps = +1, m = -1 the floor's image of the surface's image; and so on."""
    rows = []
    for m in range(-order, order + 1):
        for eps in (1, -1):
            refl = 2 * abs(m) if eps == 1 else (2 * m + 1 if m >= 0 else -2 * m - 1)
            if refl <= order:
                rows.append((refl, -eps, abs(m), eps, 2.0 * m * depth_m))
    rows.sort()
    eps = np.array([r[3] for r in rows], float)
    shift = np.array([r[4] for r in rows], float)
    refl = np.array([r[0] for r in rows], int)
    return eps, shift, refl


def group_size(order: int) -> int:
    """How many maps :func:`reflection_group` has with at most ``order`` reflections (2 order + 1)."""
    return 2 * order + 1


def _apply(group, pts):
    eps, shift = group[0], group[1]
    p = np.asarray(pts, float)
    out = np.broadcast_to(p, (len(eps),) + p.shape).copy()
    out[..., 2] = eps.reshape((-1,) + (1,) * (p.ndim - 1)) * p[..., 2] + shift.reshape((-1,) + (1,) * (p.ndim - 1))
    return out


def wall_group(cells: int, size_m) -> np.ndarray:
    """The images of the tank's four insulating side walls (x = +-W_x / 2, y = +-W_y / 2, the tank
    centred on the origin), whole cells of the image lattice: in x the maps x -> x + 2 k W_x and
    x -> (2 k + 1) W_x - x for |k| <= ``cells`` (a cell's pair has no net horizontal dipole, so the
    lattice sum converges absolutely), likewise in y, every combination but the identity.
    Returns (M, 4): rows (eps_x, shift_x, eps_y, shift_y), x -> eps_x x + shift_x."""
    def one(w):
        return [(1.0, 2.0 * k * w) for k in range(-cells, cells + 1)] + \
               [(-1.0, (2.0 * k + 1.0) * w) for k in range(-cells, cells + 1)]
    rows = [(ex, sx, ey, sy) for ex, sx in one(float(size_m[0])) for ey, sy in one(float(size_m[1]))
            if not (ex == 1.0 and sx == 0.0 and ey == 1.0 and sy == 0.0)]
    return np.array(rows, float).reshape(-1, 4)


def wall_lines(walls, points, centre, depth_m: float) -> np.ndarray:
    """sum over the wall images w of (2 / D) t / |t|^2, t = w(point)_h - c_h (horizontal), for (P, 3)
    ``points``: each wall image of a point carries the whole vertical line of its surface and floor
    images, and an infinite line of point sources spaced 2 D (each parity; D the water depth) is, at
    a horizontal distance R, (2 / (2 D)) t / |t|^2 per parity to within ~exp(-pi R / D) (Poisson's
    sum; R >= ~0.6 m in the built-in tank: 1e-5 of the walls' term). Returns (P, 3), z = 0."""
    w = np.asarray(walls, float)
    p = np.asarray(points, float)
    c = np.asarray(centre, float)
    tx = w[:, None, 0] * p[None, :, 0] + w[:, None, 1] - c[0]
    ty = w[:, None, 2] * p[None, :, 1] + w[:, None, 3] - c[1]
    r2 = tx * tx + ty * ty
    out = np.zeros(p.shape)
    out[:, 0] = (2.0 / depth_m) * (tx / r2).sum(0)
    out[:, 1] = (2.0 / depth_m) * (ty / r2).sum(0)
    return out


def image_coupling(group, centre_z_m: float) -> np.ndarray:
    """(g_h, g_z) [1/m^3]: the field at the sphere's centre of its own dipole's images, per unit
    dipole, for the maps of ``group`` (:func:`reflection_group`; the identity, its first map, left
    out). Every image of the centre lies on the vertical through it, a distance R = |eps z + 2 m D
    - z| away, and the image of p is (p_x, p_y, eps p_z); a dipole q a distance R along z gives
    (3 (q . z) z - q) / R^3 at the centre, so the field is diagonal: g_h = -sum 1 / R^3 for each
    horizontal component and g_z = +2 sum eps / R^3 for the vertical one. One insulating plane a
    depth h away (eps = -1, R = 2 h): g_h = -1 / (2 h)^3, g_z = -2 / (2 h)^3, both against p."""
    eps, shift = np.asarray(group[0], float)[1:], np.asarray(group[1], float)[1:]
    r3 = np.abs(eps * centre_z_m + shift - centre_z_m) ** 3
    return np.array([-(1.0 / r3).sum(), (2.0 * eps / r3).sum()])


def dipole_factors(c1: float, radius_m: float, coupling) -> np.ndarray:
    """(f_h, f_z): the sphere's dipole polarised again by its own images, p = chi a^3 (E0 + G p)
    with chi = -c_1 and G = diag(g_h, g_h, g_z) (:func:`image_coupling`), solved:
    p_i = chi a^3 E0_i f_i, f_i = 1 / (1 + c_1 a^3 g_i). Free space (G = 0): exactly 1."""
    g = np.asarray(coupling, float)
    return 1.0 / (1.0 + c1 * radius_m ** 3 * g)


def tank_perturbation(k: float, centre, radius_m: float, coef, emitters, points, *, dipole_order: int,
                      multipole_order: int, depth_m: float, rel_tol: float = REL_TOL,
                      abs_tol: float = 0.0, self_consistent: bool = True, walls=None) -> np.ndarray:
    """The sphere's potential [V] at (P, 3) ``points`` for the emitter pair ``emitters`` ((2, 3): +k,
    -k) between the insulating surface and floor: every source image and every image of the
    sphere's response (its field mirrored, z -> eps z + 2 m D), to two orders.

    The emitters' field with all its images polarises the sphere; the sphere's field, mirrored in
    the surface and floor over and over, is what satisfies the no-current condition on both planes.
    With ``self_consistent`` the sphere's dipole is polarised again by its own dipole's images
    (:func:`dipole_factors`, the images of the dipole to ``dipole_order`` reflections): the dipole
    moment changes by -2 chi (a / 2h)^3 (vertical) and -chi (a / 2h)^3 (horizontal) near one plane
    a depth h away. Neglected: the higher multipoles' part of that interaction (the sphere's
    multipoles' images polarising it, and its dipole's images' gradient polarising its multipoles),
    smaller than the dipole's part by a factor of order a^2 / (2 h d), d the distance from the
    centre to the nearest electrode (~0.1 for a 38.1 mm sphere 3 mm under the tips; docs/physics.md).

    * Eq. 1's term, n = 1, factorises: the dipole chi a^3 E(c), E from the emitters' images to
      ``dipole_order`` reflections, seen at the points' images to ``dipole_order`` reflections.
      Its tail falls like 1/order^2.
    * The higher multipoles, n >= 2: every (source image, point image) pair with each to
      ``multipole_order`` reflections, by :func:`perturbation` (n_from = 2). Their tail falls faster.
    * ``walls`` (:func:`wall_group`): the side walls' images, Eq. 1's term only, each with its whole
      vertical line of surface and floor images (:func:`wall_lines`), for the emitters' field at the
      centre and for the dipole seen at the points. The multipoles' wall images are left out: at
      ~0.6 m they are a fraction x = a^2 / (d rho) ~ 0.02 of the walls' dipole term.
    """
    c = np.asarray(centre, float)
    pts = np.asarray(points, float)
    g1 = reflection_group(dipole_order, depth_m)
    g2 = reflection_group(multipole_order, depth_m)
    em = np.asarray(emitters, float)
    src = _apply(g1, em)                                                     # (G1, 2, 3)
    w = c - src
    e_f = k * (np.array([1.0, -1.0])[None, :, None] * w / np.linalg.norm(w, axis=-1, keepdims=True) ** 3).sum((0, 1))
    if walls is not None and len(walls):
        e_f = e_f - k * (wall_lines(walls, em[:1], c, depth_m)[0] - wall_lines(walls, em[1:], c, depth_m)[0])
    if self_consistent:
        f_h, f_z = dipole_factors(coef[1], radius_m, image_coupling(g1, c[2]))
        e_f = e_f * np.array([f_h, f_h, f_z])
    obs = _apply(g1, pts) - c                                                 # (G1, P, 3)
    out = -coef[1] * radius_m ** 3 * ((obs @ e_f) / np.linalg.norm(obs, axis=-1) ** 3).sum(0)    # chi = -c_1
    if walls is not None and len(walls):
        out = out - coef[1] * radius_m ** 3 * (wall_lines(walls, pts, c, depth_m) @ e_f)
    s2 = _apply(g2, em).reshape(-1, 3)
    signs = np.tile([1.0, -1.0], len(g2[0]))
    for image in _apply(g2, pts):                                             # (P, 3) each
        out = out + perturbation(k, c, radius_m, coef, s2, signs, image, rel_tol=rel_tol, abs_tol=abs_tol,
                                 n_from=2)
    return out
