"""The compiled loops of the boundary-element solve (:mod:`electrolocation.twin.bem`): the flat
panels' solid angles (Van Oosterom and Strackee), the collocation matrix, the emitters' incident
potential, the double layer at the sensors, the winding number (the inside test) and the
edge-face crossing test of the mesh checks. numba, cached on disk; each parallel loop has a
serial twin for a few outer iterations (:func:`_run`)."""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# Beyond this many panel sizes a panel's solid angle is taken by its centroid rule (a point
# dipole A n): 4 changes the 2,000-panel sphere's readings by < 1e-4 of the peak against the exact
# angles everywhere, at a third of the cost (docs/bem.md).
FAR_RATIO = 8.0


# numba's parallel loops hand out their outer iterations to threads; below this many (poses, or
# points for the inside test) one thread is quicker: waking the others took ~20 ms for one pose on
# the shared 2-core machine, against ~1 ms for the sums themselves.
PARALLEL_MIN = 16


def _run(kernel, outer: int, *args):
    """``kernel(*args)`` on numba's threads, or its serial twin when ``outer`` iterations are too few."""
    if outer >= PARALLEL_MIN:
        return kernel(*args)
    return _SERIAL[kernel](*args)



@nb.njit(cache=True, inline="always")
def _omega(x0, x1, x2, tri, j, s, c):
    """Signed solid angle of triangle j under the z map z -> s z + c, seen from (x0, x1, x2): positive
    from the side its ordered vertices turn counter-clockwise away from (Van Oosterom and Strackee)."""
    a0, a1, a2 = tri[j, 0, 0] - x0, tri[j, 0, 1] - x1, s * tri[j, 0, 2] + c - x2
    b0, b1, b2 = tri[j, 1, 0] - x0, tri[j, 1, 1] - x1, s * tri[j, 1, 2] + c - x2
    c0, c1, c2 = tri[j, 2, 0] - x0, tri[j, 2, 1] - x1, s * tri[j, 2, 2] + c - x2
    la = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    lb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    lc = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    det = a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)
    den = (la * lb * lc + (a0 * b0 + a1 * b1 + a2 * b2) * lc + (a0 * c0 + a1 * c1 + a2 * c2) * lb
           + (b0 * c0 + b1 * c1 + b2 * c2) * la)
    return 2.0 * math.atan2(det, den)


@nb.njit(cache=True, inline="always")
def _s_omega(x0, x1, x2, tri, cen, an, size, j, s, c):
    """s Omega of panel j's image (z -> s z + c) seen from x: the exact solid angle within FAR_RATIO
    panel sizes, beyond it the centroid rule A n' . (y - x) / |y - x|^3 (n' = the image's normal,
    (n_x, n_y, s n_z))."""
    d0, d1, d2 = cen[j, 0] - x0, cen[j, 1] - x1, s * cen[j, 2] + c - x2
    r2 = d0 * d0 + d1 * d1 + d2 * d2
    if r2 > (FAR_RATIO * size[j]) ** 2:
        return (d0 * an[j, 0] + d1 * an[j, 1] + s * d2 * an[j, 2]) / (r2 * math.sqrt(r2))
    return s * _omega(x0, x1, x2, tri, j, s, c)


@nb.njit(cache=True, parallel=True)
def _assemble(cen, lam, tri, an, size, images):
    """The collocation matrix I + 2 lam_i K (M, M): K[i, j] = int_{T_j and images} dn_y G(x_i, y) dy
    = -s Omega_j(x_i) / (4 pi) (an image's reflection reverses its vertices' turn: the sign s)."""
    m = cen.shape[0]
    a = np.zeros((m, m))
    for i in nb.prange(m):
        x0, x1, x2 = cen[i, 0], cen[i, 1], cen[i, 2]
        f = -2.0 * lam[i] / (4.0 * math.pi)
        for g in range(images.shape[0]):
            s, c = images[g, 0], images[g, 1]
            for j in range(m):
                if g == 0 and j == i:
                    continue                    # a point on the panel's own plane: Omega = 0
                a[i, j] += f * _s_omega(x0, x1, x2, tri, cen, an, size, j, s, c)
        a[i, i] += 1.0
    return a


@nb.njit(cache=True)
def _incident_pose(k, cen, src, q, images, out):
    """Pose k of :func:`_incident`."""
    for s in range(src.shape[1]):
        for g in range(images.shape[0]):
            sx, sy, sz = src[k, s, 0], src[k, s, 1], images[g, 0] * src[k, s, 2] + images[g, 1]
            for i in range(cen.shape[0]):
                out[i, k] += q[k, s] / math.sqrt((cen[i, 0] - sx) ** 2 + (cen[i, 1] - sy) ** 2 + (cen[i, 2] - sz) ** 2)


@nb.njit(cache=True, parallel=True)
def _incident(cen, src, q, images):
    """phi (M, N) at the centroids for N poses of point sources src (N, S, 3), strengths q (N, S),
    phi = q / |r - r_s| with the images of each source."""
    out = np.zeros((cen.shape[0], src.shape[0]))
    for k in nb.prange(src.shape[0]):
        _incident_pose(k, cen, src, q, images, out)
    return out


@nb.njit(cache=True)
def _incident_serial(cen, src, q, images):
    out = np.zeros((cen.shape[0], src.shape[0]))
    for k in range(src.shape[0]):
        _incident_pose(k, cen, src, q, images, out)
    return out


@nb.njit(cache=True)
def _perturbation_pose(k, pts, nu, tri, cen, an, size, images, out):
    """Pose k of :func:`_perturbation`."""
    for a in range(pts.shape[1]):
        x0, x1, x2 = pts[k, a, 0], pts[k, a, 1], pts[k, a, 2]
        tot = 0.0
        for g in range(images.shape[0]):
            s, c = images[g, 0], images[g, 1]
            for j in range(tri.shape[0]):
                tot += nu[j, k] * _s_omega(x0, x1, x2, tri, cen, an, size, j, s, c)
        out[k, a] = tot / (4.0 * math.pi)


@nb.njit(cache=True, parallel=True)
def _perturbation(pts, nu, tri, cen, an, size, images):
    """dphi = -D nu (N, P) at points pts (N, P, 3) for pose k's density nu[:, k] (M, N):
    sum_j nu_j s Omega_j(x) / (4 pi), exact for a constant density on a flat panel."""
    out = np.zeros((pts.shape[0], pts.shape[1]))
    for k in nb.prange(pts.shape[0]):
        _perturbation_pose(k, pts, nu, tri, cen, an, size, images, out)
    return out


@nb.njit(cache=True)
def _perturbation_serial(pts, nu, tri, cen, an, size, images):
    out = np.zeros((pts.shape[0], pts.shape[1]))
    for k in range(pts.shape[0]):
        _perturbation_pose(k, pts, nu, tri, cen, an, size, images, out)
    return out


@nb.njit(cache=True)
def _winding_point(k, pts, tri, out):
    tot = 0.0
    for j in range(tri.shape[0]):
        tot += _omega(pts[k, 0], pts[k, 1], pts[k, 2], tri, j, 1.0, 0.0)
    out[k] = tot / (4.0 * math.pi)


@nb.njit(cache=True, parallel=True)
def _winding(pts, tri):
    """Winding number of closed outward surfaces about each point (N,): 1 inside, 0 outside."""
    out = np.zeros(pts.shape[0])
    for k in nb.prange(pts.shape[0]):
        _winding_point(k, pts, tri, out)
    return out


@nb.njit(cache=True)
def _winding_serial(pts, tri):
    out = np.zeros(pts.shape[0])
    for k in range(pts.shape[0]):
        _winding_point(k, pts, tri, out)
    return out


@nb.njit(cache=True)
def _seg_hits_tri(p, q, a, b, c):
    """Whether the segment p-q crosses the triangle a-b-c in its interior (signed volumes)."""
    def vol(u, v, w, z):
        return ((v[0] - u[0]) * ((w[1] - u[1]) * (z[2] - u[2]) - (w[2] - u[2]) * (z[1] - u[1]))
                - (v[1] - u[1]) * ((w[0] - u[0]) * (z[2] - u[2]) - (w[2] - u[2]) * (z[0] - u[0]))
                + (v[2] - u[2]) * ((w[0] - u[0]) * (z[1] - u[1]) - (w[1] - u[1]) * (z[0] - u[0])))
    s1, s2 = vol(p, a, b, c), vol(q, a, b, c)
    if s1 * s2 >= 0.0:
        return False
    t1, t2, t3 = vol(p, q, a, b), vol(p, q, b, c), vol(p, q, c, a)
    return (t1 > 0 and t2 > 0 and t3 > 0) or (t1 < 0 and t2 < 0 and t3 < 0)


@nb.njit(cache=True)
def _first_crossing(tv, tf, sv, sf, same):
    """The first (edge face, crossed face) where an edge of mesh t crosses a face of mesh s that
    shares no vertex with it (same: one mesh, so shared vertices are the same indices); (-1, -1)."""
    lo = np.empty((sf.shape[0], 3))
    hi = np.empty((sf.shape[0], 3))
    for j in range(sf.shape[0]):
        for d in range(3):
            v = np.array([sv[sf[j, 0], d], sv[sf[j, 1], d], sv[sf[j, 2], d]])
            lo[j, d], hi[j, d] = v.min(), v.max()
    for i in range(tf.shape[0]):
        for e in range(3):
            ia, ib = tf[i, e], tf[i, (e + 1) % 3]
            p, q = tv[ia], tv[ib]
            for j in range(sf.shape[0]):
                if same and (sf[j, 0] == ia or sf[j, 1] == ia or sf[j, 2] == ia
                             or sf[j, 0] == ib or sf[j, 1] == ib or sf[j, 2] == ib):
                    continue
                out = False
                for d in range(3):
                    if max(p[d], q[d]) < lo[j, d] or min(p[d], q[d]) > hi[j, d]:
                        out = True
                        break
                if out:
                    continue
                if _seg_hits_tri(p, q, sv[sf[j, 0]], sv[sf[j, 1]], sv[sf[j, 2]]):
                    return i, j
    return -1, -1


_SERIAL = {_incident: _incident_serial, _perturbation: _perturbation_serial, _winding: _winding_serial}
