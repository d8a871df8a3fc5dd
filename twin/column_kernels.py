"""Compiled loops of :mod:`electrolocation.twin.column_series` (numba, loaded when a scene with
``[field] columns = "series"`` is first read): one column's series for each (emitter, sensor) pair
(:func:`series`) and the columns' interaction for a few poses (:func:`interaction_poses`). The
physics and the numbers' sources are in that module's docstring."""

from __future__ import annotations

import ctypes
import math

import numpy as np
from numba import njit
from numba.extending import get_cython_function_address

_DBL = ctypes.CFUNCTYPE(ctypes.c_double, ctypes.c_double)
_k0e = _DBL(get_cython_function_address("scipy.special.cython_special", "k0e"))
_k1e = _DBL(get_cython_function_address("scipy.special.cython_special", "k1e"))


# not cached on disk: numba cannot cache a function that calls through ctypes (scipy's k0e, k1e); it
# compiles in ~2 s, once per process, when a scene with series columns is first read
@njit(nogil=True, error_model="numpy")
def _pair(rs, ts, zs, rp, tp, zp, a, chi2, s, q, k0a, depth, tol):
    """The bracket of the module docstring's phi_sc for one source (rho_s, theta_s, z_s) and one
    sensor (rho_p, theta_p, z_p) about one column (radius a, table s, q, k0a), to ``tol`` absolute
    (in the bracket's units). Returns (value, converged, modes n summed, the most orders m in a mode)."""
    dth = tp - ts
    c1 = math.cos(dth)
    t = a * a / (rs * rp)
    total = 0.5 * chi2 * math.log(1.0 - 2.0 * t * c1 + t * t)
    n_tab, m_tab = s.shape[0] - 1, s.shape[1] - 1
    r_n = math.exp(-math.pi * (rs + rp - 2.0 * a) / depth)
    tail_n = 2.0 * r_n / (1.0 - r_n)
    # each mode's order sum stops within its share of a quarter of the tolerance: the modes summed
    # are at most ~ln(1e16) / (pi gap / D) (module docstring)
    tol_m = 0.25 * tol / max(1.0, 36.8 * depth / (math.pi * (rs + rp - 2.0 * a)))
    ok = True
    m_most = 0
    for n in range(1, n_tab + 1):
        kn = n * math.pi / depth
        xs, xp = kn * rs, kn * rp
        cz = math.cos(kn * zs) * math.cos(kn * zp)
        # Lambda_0 = K_0(k rho) / K_0(k a), the scaled functions' ratio times exp(-k (rho - a))
        la_s = _k0e(xs) / k0a[n] * math.exp(-(xs - kn * a))
        la_p = _k0e(xp) / k0a[n] * math.exp(-(xp - kn * a))
        qs = _k1e(xs) / _k0e(xs)
        qp = _k1e(xp) / _k0e(xp)
        cm_prev, cm = c1, 1.0          # cos(-dth), cos(0)
        acc = s[n, 0] * la_s * la_p
        bound = abs(acc)
        last = abs(acc)
        m_done = False
        for m in range(1, m_tab + 1):
            if m > 1:
                qs = 1.0 / qs + 2.0 * (m - 1) / xs
                qp = 1.0 / qp + 2.0 * (m - 1) / xp
            la_s *= qs / q[n, m]
            la_p *= qp / q[n, m]
            cm_prev, cm = cm, 2.0 * c1 * cm - cm_prev
            term = 2.0 * s[n, m] * la_s * la_p
            acc += term * cm
            mag = abs(term)
            bound += mag
            if mag == 0.0 or (m > 1 and mag < last and mag / (1.0 - mag / last) < tol_m):
                m_done = True
                break
            last = mag
        if not m_done:
            ok = False
        m_most = max(m_most, m)
        total += 2.0 * cz * acc
        # the rest of the modes bounded by the geometric tail once the modes decay as exp(-k_n gap)
        if bound * tail_n < 0.5 * tol and kn * (rs + rp - 2.0 * a) >= 1.0:
            return total, ok, n, m_most
    return total, False, n_tab, m_most


@njit(nogil=True, error_model="numpy")
def series(points, ep, en, centres, radius, chi2, s_tab, q_tab, k0a_tab, k, depth, clearance, abs_tol, out):
    """Add the columns' exact series at ``points`` (N, P, 3) for the emitters ep, en (N, 3) into
    ``out`` (N, P): ``centres`` (1 or N, Kc, 3), per column its radius, chi2 and table (s_tab
    (Kc, N + 1, M + 1), q_tab (Kc, N + 1, M + 2), k0a_tab (Kc, N + 1)); ``k`` = I / (4 pi sigma_w).
    Returns the number of (emitter, sensor, column) terms that did not meet ``abs_tol`` (0)."""
    n_pose, n_pts = points.shape[0], points.shape[1]
    nc, n_col = centres.shape[0], centres.shape[1]
    pref = 2.0 * k / depth                 # I / (2 pi sigma_w D)
    tol = abs_tol / pref
    bad = 0
    for i in range(n_pose):
        c = centres[0 if nc == 1 else i]
        for j in range(n_col):
            a = radius[j]
            cx, cy = c[j, 0], c[j, 1]
            rmin = a + clearance
            for e in range(2):
                src = ep[i] if e == 0 else en[i]
                sign = 1.0 if e == 0 else -1.0
                rs = math.hypot(src[0] - cx, src[1] - cy)
                ts = math.atan2(src[1] - cy, src[0] - cx)
                rs = max(rs, rmin)
                for p in range(n_pts):
                    rp = math.hypot(points[i, p, 0] - cx, points[i, p, 1] - cy)
                    tp = math.atan2(points[i, p, 1] - cy, points[i, p, 0] - cx)
                    rp = max(rp, rmin)
                    v, ok, _, _ = _pair(rs, ts, src[2], rp, tp, points[i, p, 2], a, chi2[j], s_tab[j], q_tab[j],
                                  k0a_tab[j], depth, tol)
                    if not ok:
                        bad += 1
                    out[i, p] += sign * pref * v
    return bad


@njit(nogil=True, fastmath=True, error_model="numpy")
def scaled_k_orders(x, m_max, kk):
    """``kk[m]`` = K_m(x) e^x for m = 0..m_max: scipy's k0e and k1e, then the upward recurrence
    K_{m+1} = K_{m-1} + (2 m / x) K_m (stable upward for K; the numpy form is column_series')."""
    kk[0] = _k0e(x)
    if m_max > 0:
        kk[1] = _k1e(x)
    for m in range(1, m_max):
        kk[m + 1] = kk[m - 1] + (2.0 * m / x) * kk[m]


@njit(nogil=True, fastmath=True, error_model="numpy")
def interaction_poses(points, ep, en, cxy, radii, w, ive_a, kve_a, alpha0, mq, depth, clearance, out):
    """:meth:`Interaction.correction` as a compiled loop over poses (a twin's reading: no numpy call
    per mode), the same terms: add the bracket's change into ``out`` (N, P)."""
    n_pose, n_pts = points.shape[0], points.shape[1]
    nc, q = cxy.shape[0], mq.shape[0]
    m_max = (q - 1) // 2
    n_modes = w.shape[0] - 1
    ns = 2 + n_pts
    rho = np.empty((ns, nc))
    zz = np.empty(ns)
    ph = np.empty((ns, nc, q), np.complex128)
    kk = np.empty(m_max + 1)
    alpha = np.empty(nc * q, np.complex128)
    dbv = np.empty(nc * q, np.complex128)
    for i in range(n_pose):
        for t in range(ns):
            if t == 0:
                px, py, pz = ep[i, 0], ep[i, 1], ep[i, 2]
            elif t == 1:
                px, py, pz = en[i, 0], en[i, 1], en[i, 2]
            else:
                px, py, pz = points[i, t - 2, 0], points[i, t - 2, 1], points[i, t - 2, 2]
            zz[t] = pz
            for j in range(nc):
                dx, dy = px - cxy[j, 0], py - cxy[j, 1]
                rho[t, j] = max(math.hypot(dx, dy), radii[j] + clearance)
                th = math.atan2(dy, dx)
                sgn = -1.0 if t < 2 else 1.0               # sources e^{-i m th}, sensors e^{+i m th}
                for k in range(q):
                    ph[t, j, k] = complex(math.cos(sgn * mq[k] * th), math.sin(sgn * mq[k] * th))
        for n in range(n_modes + 1):
            kn = n * math.pi / depth
            for k in range(nc * q):
                alpha[k] = 0.0
            for t in range(2):
                sign = 1.0 if t == 0 else -1.0
                cz = 1.0 if n == 0 else math.cos(kn * zz[t])
                for j in range(nc):
                    a = radii[j]
                    r = rho[t, j]
                    if n > 0:
                        scaled_k_orders(kn * r, m_max, kk)
                        damp = math.exp(-kn * (r - a))
                    for k in range(q):
                        am = abs(mq[k])
                        if n == 0:
                            v = alpha0[k] * (a / r) ** am
                        else:
                            v = cz * kk[am] * ive_a[n, j, k] * damp
                        alpha[j * q + k] += sign * v * ph[t, j, k]
            wn = w[n]
            for row in range(nc * q):
                acc_c = 0.0j
                for c in range(nc * q):
                    acc_c += wn[row, c] * alpha[c]
                dbv[row] = acc_c
            for p in range(n_pts):
                t = 2 + p
                cz = 1.0 if n == 0 else 2.0 * math.cos(kn * zz[t])
                acc = 0.0
                for j in range(nc):
                    a = radii[j]
                    r = rho[t, j]
                    if n > 0:
                        scaled_k_orders(kn * r, m_max, kk)
                        damp = math.exp(-kn * (r - a))
                    for k in range(q):
                        am = abs(mq[k])
                        if n == 0:
                            g = (a / r) ** am
                        else:
                            g = cz * kk[am] / kve_a[n, j, k] * damp
                        acc += (g * ph[t, j, k] * dbv[j * q + k]).real
                out[i, p] += acc
