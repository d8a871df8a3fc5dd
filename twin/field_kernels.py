"""Compiled loops for the field sums of :mod:`electrolocation.twin.field`.

Speed only: these are the terms of ``FieldModel.perturbation`` (the numpy form, which stays the
reference and the place the physics is written down), summed by loops that numba compiles to
machine code, one carriage pose at a time, with no temporaries. numpy's form builds (poses x
sensors x objects [x depth nodes]) arrays, so most of its time goes to memory and to the call
overhead of small arrays (a twin's single reading); these loops keep every term in registers.

* :func:`solids`: point dipoles (spheres, ellipsoids, the ellipsoids of meshes) in the emitters'
  field at their centres, with their first mirror images when the tank's surface and floor are on;
* :func:`columns`: vertical columns resolved in depth, by the same Gauss-Legendre nodes in
  theta = atan((z - z_r) / rho_0), dense around the sensors' depth.

Each loop over objects (or depth nodes) is written branch-free, with the number of mirror images a
compile-time constant (one compiled loop for free space, one with the surface and floor), so the
compiler vectorises it. Both add into ``out`` (poses x sensors). They release the GIL (``nogil``), so
``FieldModel.perturbation_fast`` runs blocks of poses on threads, and they are cached on disk
(``cache=True``: compiled once per install, a few seconds, then loaded). Tested against the numpy
form to rounding (tests/twin/test_field_kernels.py).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


def _kernels(n_img: int):
    """The two loops with ``n_img`` images of each source and dipole (1: free space; 3: the
    surface's and the floor's mirrors too), a constant the compiler unrolls."""
    mirror = n_img == 3

    @njit(nogil=True, cache=True, fastmath=True, error_model="numpy")
    def solids(points, ep, en, centres, tensors, k, depth, out):
        n, n_pts = points.shape[0], points.shape[1]
        nc, n_obj = centres.shape[0], centres.shape[2]
        px = np.empty(n_obj)
        py = np.empty(n_obj)
        pz = np.empty(n_obj)
        t = tensors
        for i in range(n):
            c = centres[0 if nc == 1 else i]
            cx, cy, cz = c[0], c[1], c[2]
            ax, ay, az = ep[i, 0], ep[i, 1], ep[i, 2]
            bx, by, bz = en[i, 0], en[i, 1], en[i, 2]
            # the dipole moments: the polarisation tensor times the emitters' field at each centre
            for o in range(n_obj):
                ux, uy, uz = cx[o] - ax, cy[o] - ay, cz[o] - az
                vx, vy, vz = cx[o] - bx, cy[o] - by, cz[o] - bz
                hu = ux * ux + uy * uy
                hv = vx * vx + vy * vy
                r2 = hu + uz * uz
                gu = 1.0 / (r2 * math.sqrt(r2))
                r2 = hv + vz * vz
                gv = 1.0 / (r2 * math.sqrt(r2))
                fz = uz * gu - vz * gv
                if mirror:
                    for zu, zv in ((cz[o] + az, cz[o] + bz), (cz[o] + 2.0 * depth + az, cz[o] + 2.0 * depth + bz)):
                        r2 = hu + zu * zu
                        g = 1.0 / (r2 * math.sqrt(r2))
                        gu += g
                        fz += zu * g
                        r2 = hv + zv * zv
                        g = 1.0 / (r2 * math.sqrt(r2))
                        gv += g
                        fz -= zv * g
                fx = k * (ux * gu - vx * gv)
                fy = k * (uy * gu - vy * gv)
                fz *= k
                px[o] = t[0, 0, o] * fx + t[0, 1, o] * fy + t[0, 2, o] * fz
                py[o] = t[1, 0, o] * fx + t[1, 1, o] * fy + t[1, 2, o] * fz
                pz[o] = t[2, 0, o] * fx + t[2, 1, o] * fy + t[2, 2, o] * fz
            # each sensor's potential: the dipoles' (and their mirrors') sum
            for j in range(n_pts):
                qx, qy, qz = points[i, j, 0], points[i, j, 1], points[i, j, 2]
                acc = 0.0
                for o in range(n_obj):
                    dx = qx - cx[o]
                    dy = qy - cy[o]
                    dz = qz - cz[o]
                    rho2 = dx * dx + dy * dy
                    hor = dx * px[o] + dy * py[o]
                    r2 = rho2 + dz * dz
                    acc += (hor + dz * pz[o]) / (r2 * math.sqrt(r2))
                    if mirror:
                        for dzm in (qz + cz[o], qz + 2.0 * depth + cz[o]):
                            r2 = rho2 + dzm * dzm
                            acc += (hor - dzm * pz[o]) / (r2 * math.sqrt(r2))
                out[i, j] += acc

    @njit(nogil=True, cache=True, fastmath=True, error_model="numpy")
    def columns(points, ep, en, centres, strength, radius, gl_x, gl_w, k, depth, out):
        n, n_pts = points.shape[0], points.shape[1]
        nc, n_col = centres.shape[0], centres.shape[1]
        n_q = gl_x.shape[0]
        zq = np.empty(2 * n_q)
        wq = np.empty(2 * n_q)
        qx = np.empty(2 * n_q)
        qy = np.empty(2 * n_q)
        for i in range(n):
            c = centres[0 if nc == 1 else i]
            ax, ay, az = ep[i, 0], ep[i, 1], ep[i, 2]
            bx, by, bz = en[i, 0], en[i, 1], en[i, 2]
            zr = 0.0
            for j in range(n_pts):
                zr += points[i, j, 2]
            zr /= n_pts
            for o in range(n_col):
                cx, cy = c[o, 0], c[o, 1]
                r0 = math.inf
                for j in range(n_pts):
                    r0 = min(r0, math.hypot(points[i, j, 0] - cx, points[i, j, 1] - cy))
                r0 = max(r0, radius[o])
                # the depth nodes: Gauss-Legendre in theta on each side of the sensors' depth
                for side in range(2):
                    lo = math.atan((-depth - zr) / r0) if side == 0 else 0.0
                    hi = 0.0 if side == 0 else math.atan(-zr / r0)
                    half = 0.5 * (hi - lo)
                    mid = 0.5 * (hi + lo)
                    for q in range(n_q):
                        t = math.tan(half * gl_x[q] + mid)
                        zq[side * n_q + q] = zr + r0 * t
                        wq[side * n_q + q] = gl_w[q] * half * r0 * (1.0 + t * t)   # 1 / cos^2
                # the line-dipole density at each node: the emitters' horizontal field on the axis
                ux, uy = cx - ax, cy - ay
                vx, vy = cx - bx, cy - by
                hu = ux * ux + uy * uy
                hv = vx * vx + vy * vy
                scale = k * strength[o]
                for q in range(2 * n_q):
                    z = zq[q]
                    dz = z - az
                    r2 = hu + dz * dz
                    gu = 1.0 / (r2 * math.sqrt(r2))
                    dz = z - bz
                    r2 = hv + dz * dz
                    gv = 1.0 / (r2 * math.sqrt(r2))
                    if mirror:
                        for dzu, dzv in ((z + az, z + bz), (z + 2.0 * depth + az, z + 2.0 * depth + bz)):
                            r2 = hu + dzu * dzu
                            gu += 1.0 / (r2 * math.sqrt(r2))
                            r2 = hv + dzv * dzv
                            gv += 1.0 / (r2 * math.sqrt(r2))
                    s = scale * wq[q]
                    qx[q] = s * (ux * gu - vx * gv)
                    qy[q] = s * (uy * gu - vy * gv)
                # each sensor's potential: the line (and its mirrors) summed over the nodes
                for j in range(n_pts):
                    dx = points[i, j, 0] - cx
                    dy = points[i, j, 1] - cy
                    pz = points[i, j, 2]
                    rho2 = dx * dx + dy * dy
                    acc = 0.0
                    for q in range(2 * n_q):
                        z = zq[q]
                        dz = pz - z
                        r2 = rho2 + dz * dz
                        g = 1.0 / (r2 * math.sqrt(r2))
                        if mirror:
                            for dzm in (pz + z, pz + 2.0 * depth + z):
                                r2 = rho2 + dzm * dzm
                                g += 1.0 / (r2 * math.sqrt(r2))
                        acc += (dx * qx[q] + dy * qy[q]) * g
                    out[i, j] += acc

    @njit(nogil=True, cache=True, fastmath=True, error_model="numpy")
    def solids_slope(points, ep, en, centres, tensors, k, depth, out, slope):
        """:func:`solids`, and in ``slope`` (n, P, 2) the derivative of each sensor's perturbation
        with respect to a horizontal translation of the whole carriage (emitters and sensors
        together; the objects stay): the same sums differentiated term by term."""
        n, n_pts = points.shape[0], points.shape[1]
        nc, n_obj = centres.shape[0], centres.shape[2]
        t = tensors
        for i in range(n):
            c = centres[0 if nc == 1 else i]
            ax, ay, az = ep[i, 0], ep[i, 1], ep[i, 2]
            bx, by, bz = en[i, 0], en[i, 1], en[i, 2]
            for o in range(n_obj):
                cx, cy, cz = c[0, o], c[1, o], c[2, o]
                # the emitters' field at the centre and its derivatives along the translation
                # (w = c - source moves by -delta): F = k sum_sources sign w / |w|^3 over the images
                f0 = f1 = f2 = 0.0
                fx0 = fx1 = fx2 = fy0 = fy1 = fy2 = 0.0
                for sx, sy, sz, sign in ((ax, ay, az, 1.0), (bx, by, bz, -1.0)):
                    wx, wy = cx - sx, cy - sy
                    h = wx * wx + wy * wy
                    for m in range(3 if mirror else 1):
                        wz = cz - sz if m == 0 else (cz + sz if m == 1 else cz + 2.0 * depth + sz)
                        r2 = h + wz * wz
                        g = sign / (r2 * math.sqrt(r2))
                        g3 = 3.0 * g / r2                   # d g / d delta_x = w_x g3
                        f0 += wx * g
                        f1 += wy * g
                        f2 += wz * g
                        fx0 += wx * wx * g3 - g
                        fx1 += wy * wx * g3
                        fx2 += wz * wx * g3
                        fy0 += wx * wy * g3
                        fy1 += wy * wy * g3 - g
                        fy2 += wz * wy * g3
                # the dipole moment p = T F and its derivatives
                p0 = k * (t[0, 0, o] * f0 + t[0, 1, o] * f1 + t[0, 2, o] * f2)
                p1 = k * (t[1, 0, o] * f0 + t[1, 1, o] * f1 + t[1, 2, o] * f2)
                p2 = k * (t[2, 0, o] * f0 + t[2, 1, o] * f1 + t[2, 2, o] * f2)
                px0 = k * (t[0, 0, o] * fx0 + t[0, 1, o] * fx1 + t[0, 2, o] * fx2)
                px1 = k * (t[1, 0, o] * fx0 + t[1, 1, o] * fx1 + t[1, 2, o] * fx2)
                px2 = k * (t[2, 0, o] * fx0 + t[2, 1, o] * fx1 + t[2, 2, o] * fx2)
                py0 = k * (t[0, 0, o] * fy0 + t[0, 1, o] * fy1 + t[0, 2, o] * fy2)
                py1 = k * (t[1, 0, o] * fy0 + t[1, 1, o] * fy1 + t[1, 2, o] * fy2)
                py2 = k * (t[2, 0, o] * fy0 + t[2, 1, o] * fy1 + t[2, 2, o] * fy2)
                for j in range(n_pts):
                    dx = points[i, j, 0] - cx
                    dy = points[i, j, 1] - cy
                    qz = points[i, j, 2]
                    rho2 = dx * dx + dy * dy
                    acc, gx, gy = 0.0, 0.0, 0.0
                    for m in range(3 if mirror else 1):
                        # the dipole and its mirrors: K = d . p~ / |d|^3, p~ = (px, py, +/-pz)
                        dz = qz - cz if m == 0 else (qz + cz if m == 1 else qz + 2.0 * depth + cz)
                        flip = 1.0 if m == 0 else -1.0
                        r2 = rho2 + dz * dz
                        inv3 = 1.0 / (r2 * math.sqrt(r2))
                        dzs = dz * flip
                        dp = dx * p0 + dy * p1 + dzs * p2
                        acc += dp * inv3
                        # d d_x / d delta_x = 1 (the sensor moves, the dipole does not)
                        gx += (p0 + dx * px0 + dy * px1 + dzs * px2) * inv3 - 3.0 * dp * dx * inv3 / r2
                        gy += (p1 + dx * py0 + dy * py1 + dzs * py2) * inv3 - 3.0 * dp * dy * inv3 / r2
                    out[i, j] += acc
                    slope[i, j, 0] += gx
                    slope[i, j, 1] += gy

    return solids, columns, solids_slope


_FREE = _kernels(1)
_MIRRORED = _kernels(3)


def solids(points, ep, en, centres, tensors, k, images, depth, out):
    """Add the dipole perturbation of solid objects to ``out`` (n, P).

    points (n, P, 3) sensor tips; ep, en (n, 3) emitter tips; centres (nc, 3, K), coordinates
    first so that each runs contiguously over the objects, with nc = 1 (the same for every pose)
    or n (per pose); tensors (3, 3, K) the polarisation tensors, likewise; k = I / (4 pi
    sigma_w); images: the surface and floor mirrors (z flipped, moment's z flipped); depth [m].
    """
    (_MIRRORED if images else _FREE)[0](points, ep, en, centres, tensors, k, depth, out)


def columns(points, ep, en, centres, strength, radius, gl_x, gl_w, k, images, depth, out):
    """Add the depth-resolved perturbation of vertical columns to ``out`` (n, P).

    centres (nc, Kc, 3) as in :func:`solids` (only x, y are used); strength (Kc,) the line-dipole
    density factor chi2 a^2 / 2; radius (Kc,) the columns' radii, the least scale of the nodes;
    gl_x, gl_w the Gauss-Legendre nodes and weights on [-1, 1] for each side of the sensor depth.
    """
    (_MIRRORED if images else _FREE)[1](points, ep, en, centres, strength, radius, gl_x, gl_w, k, depth, out)


def solids_slope(points, ep, en, centres, tensors, k, images, depth, out, slope):
    """:func:`solids` into ``out`` (n, P), and into ``slope`` (n, P, 2) the derivative of each
    sensor's perturbation with respect to a horizontal translation (x, y) of the carriage (its
    emitters and sensors together): the off-grid model's exact slope, for the Cramer-Rao bound.
    Arguments as :func:`solids`."""
    (_MIRRORED if images else _FREE)[2](points, ep, en, centres, tensors, k, depth, out, slope)


@njit(nogil=True, cache=True)
def carriage_poses(origin, sign, xy, offsets, points, ep, en):
    """The electrode tips of carriages at ``origin + sign * xy`` ((2,), +1 or -1, (n, 2)), at height 0,
    with ``offsets`` (4, 3) the tips' offsets from the carriage centre (rows: emitter +, emitter -,
    sensor a, sensor b): ``points`` (n, 2, 3) the sensors, ``ep``, ``en`` (n, 3) the emitters, as
    :func:`solids` and :func:`columns` take them. The same additions as numpy's
    ``carriage + offset``, in one pass: numpy's broadcast over the three coordinates runs an inner
    loop of three, at many times the cost of the sums themselves."""
    for i in range(xy.shape[0]):
        cx = origin[0] + sign * xy[i, 0]
        cy = origin[1] + sign * xy[i, 1]
        for c, v in ((0, cx), (1, cy), (2, 0.0)):
            ep[i, c] = v + offsets[0, c]
            en[i, c] = v + offsets[1, c]
            points[i, 0, c] = v + offsets[2, c]
            points[i, 1, c] = v + offsets[3, c]


@njit(nogil=True, cache=True, error_model="numpy")
def potential_difference(sa, sb, ep, en, k, images, depth):
    """The emitters' own potential at sensor a less at sensor b [V], each (3,): the terms of
    ``FieldModel.potential`` for one pose (the emitters and, with ``images``, their surface and
    floor mirrors), without numpy's small-array overhead."""
    out = 0.0
    for sensor, s_sign in ((sa, 1.0), (sb, -1.0)):
        for src, sign in ((ep, 1.0), (en, -1.0)):
            sz = src[2]
            h2 = (sensor[0] - src[0]) ** 2 + (sensor[1] - src[1]) ** 2
            out += s_sign * sign / math.sqrt(h2 + (sensor[2] - sz) ** 2)
            if images:
                out += s_sign * sign / math.sqrt(h2 + (sensor[2] + sz) ** 2)
                out += s_sign * sign / math.sqrt(h2 + (sensor[2] + 2.0 * depth + sz) ** 2)
    return k * out


def warm_up() -> None:
    """Load every compiled loop now (or compile it, the first time after an install: a few
    seconds), so that the first reading does not pay for it. A server that must answer within a
    timeout (``electrolocate virtual-rig``) calls this before it says it is ready."""
    pts = np.array([[[0.02, 0.0, -0.05], [-0.02, 0.0, -0.05]]])
    ep, en = np.array([[0.0, 0.02, -0.05]]), np.array([[0.0, -0.02, -0.05]])
    centres = np.array([[[0.03], [0.03], [-0.07]]])              # (1, 3, K): one solid
    axes = np.array([[[0.03, 0.03, 0.0]]])                       # (1, K, 3): one column
    gl_x, gl_w = np.polynomial.legendre.leggauss(2)
    out = np.zeros((1, 2))
    carriage_poses(np.zeros(2), 1.0, np.zeros((1, 2)), np.zeros((4, 3)), np.empty((1, 2, 3)), np.empty((1, 3)),
                   np.empty((1, 3)))
    for images in (False, True):
        potential_difference(pts[0, 0], pts[0, 1], ep[0], en[0], 1.0, images, 0.16)
        solids(pts, ep, en, centres, np.ones((3, 3, 1)), 1.0, images, 0.16, out)
        solids_slope(pts, ep, en, centres, np.ones((3, 3, 1)), 1.0, images, 0.16, out, np.zeros((1, 2, 2)))
        columns(pts, ep, en, axes, np.ones(1), np.full(1, 0.005), gl_x, gl_w, 1.0, images, 0.16, out)


@njit(nogil=True, cache=True, fastmath=True, error_model="numpy")
def _spheres(points, ep, en, centres, radius, coef, cstar, k, eps, shift, g1, g2, rel_tol, abs_tol, walls, wall_scale,
             out, slope, want_slope):
    """The exact sphere series (electrolocation.twin.sphere.tank_perturbation, its dipole polarised
    again by its own images), and with ``want_slope``
    its derivative along a horizontal translation of the carriage, differentiated term by term."""
    n, n_pts = points.shape[0], points.shape[1]
    nc, n_obj = centres.shape[0], centres.shape[2]
    n_max = coef.shape[1] - 1
    for i in range(n):
        c = centres[0 if nc == 1 else i]
        ax, ay, az = ep[i, 0], ep[i, 1], ep[i, 2]
        bx, by, bz = en[i, 0], en[i, 1], en[i, 2]
        for o in range(n_obj):
            cx, cy, cz = c[0, o], c[1, o], c[2, o]
            a = radius[o]
            cs = cstar[o]
            # Eq. 1's term over every image: U = sum sign u / |u|^3 (u = source image - centre) and,
            # as the carriage moves by delta (u moves by +delta), its derivatives
            ux_ = uy_ = uz_ = 0.0
            uxx = uyx = uzx = uxy = uyy = uzy = 0.0
            for g in range(g1):
                for sx, sy, sz, sign in ((ax, ay, az, 1.0), (bx, by, bz, -1.0)):
                    wx, wy = sx - cx, sy - cy
                    wz = eps[g] * sz + shift[g] - cz
                    d2 = wx * wx + wy * wy + wz * wz
                    w = sign / (d2 * math.sqrt(d2))
                    ux_ += wx * w
                    uy_ += wy * w
                    uz_ += wz * w
                    if want_slope:
                        w3 = 3.0 * w / d2
                        uxx += w - wx * wx * w3
                        uyx -= wy * wx * w3
                        uzx -= wz * wx * w3
                        uxy -= wx * wy * w3
                        uyy += w - wy * wy * w3
                        uzy -= wz * wy * w3
            # the side walls' images, each a vertical line of surface and floor images: 2 t / (D |t|^2)
            # (twin.sphere.wall_lines), t = the image's horizontal offset from the centre
            for m in range(walls.shape[0]):
                exw, sxw, eyw, syw = walls[m, 0], walls[m, 1], walls[m, 2], walls[m, 3]
                for sx, sy, sign in ((ax, ay, 1.0), (bx, by, -1.0)):
                    tx = exw * sx + sxw - cx
                    ty = eyw * sy + syw - cy
                    r2 = tx * tx + ty * ty
                    q = sign * wall_scale / r2
                    ux_ += tx * q
                    uy_ += ty * q
                    if want_slope:
                        q2 = 2.0 * q / r2
                        uxx += exw * (q - tx * tx * q2)
                        uyx -= exw * tx * ty * q2
                        uxy -= eyw * tx * ty * q2
                        uyy += eyw * (q - ty * ty * q2)
            # the dipole polarised again by its own images (twin.sphere.dipole_factors): the field of
            # its images at the centre, G = diag(gh, gh, gz), over the same maps (the identity first)
            gh = gz = 0.0
            for g in range(1, g1):
                rz = abs(eps[g] * cz + shift[g] - cz)
                r3 = 1.0 / (rz * rz * rz)
                gh -= r3
                gz += 2.0 * eps[g] * r3
            a3c = coef[o, 1] * a * a * a
            fh = 1.0 / (1.0 + a3c * gh)
            fz = 1.0 / (1.0 + a3c * gz)
            ux_ *= fh
            uy_ *= fh
            uz_ *= fz
            uxx *= fh
            uyx *= fh
            uzx *= fz
            uxy *= fh
            uyy *= fh
            uzy *= fz
            pre = k * coef[o, 1] * a * a * a
            for j in range(n_pts):
                qx, qy, qz = points[i, j, 0], points[i, j, 1], points[i, j, 2]
                vx, vy = qx - cx, qy - cy
                acc, gx, gy = 0.0, 0.0, 0.0
                for h in range(g1):
                    vz = eps[h] * qz + shift[h] - cz
                    r2 = vx * vx + vy * vy + vz * vz
                    inv3 = 1.0 / (r2 * math.sqrt(r2))
                    dot = ux_ * vx + uy_ * vy + uz_ * vz
                    acc += dot * inv3
                    if want_slope:
                        gx += (uxx * vx + uyx * vy + uzx * vz + ux_) * inv3 - 3.0 * dot * vx * inv3 / r2
                        gy += (uxy * vx + uyy * vy + uzy * vz + uy_) * inv3 - 3.0 * dot * vy * inv3 / r2
                for m in range(walls.shape[0]):
                    exw, eyw = walls[m, 0], walls[m, 2]
                    tx = exw * qx + walls[m, 1] - cx
                    ty = eyw * qy + walls[m, 3] - cy
                    r2 = tx * tx + ty * ty
                    inv = wall_scale / r2
                    dot = ux_ * tx + uy_ * ty
                    acc += dot * inv
                    if want_slope:
                        gx += (uxx * tx + uyx * ty + exw * ux_ - 2.0 * dot * exw * tx / r2) * inv
                        gy += (uxy * tx + uyy * ty + eyw * uy_ - 2.0 * dot * eyw * ty / r2) * inv
                val, dvx, dvy = pre * acc, pre * gx, pre * gy
                # the higher multipoles, n >= 2, pair by pair, each to its own order
                for h in range(g2):
                    vz = eps[h] * qz + shift[h] - cz
                    rho2 = vx * vx + vy * vy + vz * vz
                    rho = math.sqrt(rho2)
                    for g in range(g2):
                        for sx, sy, sz, sign in ((ax, ay, az, 1.0), (bx, by, bz, -1.0)):
                            wx, wy = sx - cx, sy - cy
                            wz = eps[g] * sz + shift[g] - cz
                            d2 = wx * wx + wy * wy + wz * wz
                            dr = math.sqrt(d2) * rho
                            x = a * a / dr
                            f = a / dr
                            amp = k * cs * f
                            thr = max(rel_tol * amp * x, abs_tol)
                            tail = amp * x * x / (1.0 - x)
                            if tail <= thr:
                                continue
                            mu = (wx * vx + wy * vy + wz * vz) / dr
                            qlx = wx / d2 + vx / rho2          # d ln(d rho) / d delta
                            qly = wy / d2 + vy / rho2
                            mux = (wx + vx) / dr - mu * qlx     # d mu / d delta
                            muy = (wy + vy) / dr - mu * qly
                            p0, p1, dp0, dp1 = 1.0, mu, 0.0, 1.0
                            xn = x
                            s, sgx, sgy = 0.0, 0.0, 0.0
                            for m in range(2, n_max + 1):
                                pm = ((2 * m - 1) * mu * p1 - (m - 1) * p0) / m
                                dpm = dp0 + (2 * m - 1) * p1             # P'_m = P'_(m-2) + (2m - 1) P_(m-1)
                                xn *= x
                                t = coef[o, m] * xn
                                s += t * pm
                                if want_slope:
                                    sgx += t * (dpm * mux - (m + 1) * qlx * pm)
                                    sgy += t * (dpm * muy - (m + 1) * qly * pm)
                                p0, p1, dp0, dp1 = p1, pm, dp1, dpm
                                tail *= x
                                if tail <= thr:
                                    break
                            sc = sign * k * f
                            val += sc * s
                            dvx += sc * sgx
                            dvy += sc * sgy
                out[i, j] += val
                if want_slope:
                    slope[i, j, 0] += dvx
                    slope[i, j, 1] += dvy


_NO_WALLS = np.zeros((0, 4))


def spheres(points, ep, en, centres, radius, coef, cstar, k, eps, shift, g1, g2, rel_tol, abs_tol, out, slope=None,
            walls=None, depth=1.0):
    """Add the exact sphere series (electrolocation.twin.sphere) to ``out`` (n, P), and with ``slope``
    (n, P, 2) its derivative along a horizontal translation of the carriage, as :func:`solids_slope`.

    centres (nc, 3, K) as :func:`solids`; radius (K,); coef (K, N + 1) the real c_n table of each
    sphere; cstar (K,) max_n |c_n|; eps, shift the reflection group's maps z -> eps z + shift, sorted
    by their number of reflections (electrolocation.twin.sphere.reflection_group); g1 how many of
    them carry Eq. 1's term, g2 (<= g1) how many the higher multipoles; rel_tol, abs_tol the
    series' truncation rule; walls (M, 4) the side walls' images (twin.sphere.wall_group) or None,
    depth [m] the water's (their lines' spacing)."""
    want = slope is not None
    w = _NO_WALLS if walls is None else np.ascontiguousarray(walls, dtype=float)
    _spheres(points, ep, en, centres, radius, coef, cstar, k, eps, shift, int(g1), int(g2), float(rel_tol),
             float(abs_tol), w, 2.0 / float(depth), out, slope if want else np.zeros((1, 1, 2)), want)
