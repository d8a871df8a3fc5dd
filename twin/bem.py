"""Boundary-element solve of the transmission (conductivity contrast) problem, any shape (issue 29).

The exact counterpart of Eq. 1 (:mod:`electrolocation.twin.field`) for objects that are not small
against their distance to the electrodes, that are not spheres, and that polarise each other.
Standalone: a scene's objects become :class:`BemBody` surfaces (:func:`body_from_object`), one
:class:`BemSolver` per scene geometry assembles and factorises once, and each reading is then a new
right-hand side (the emitters' incident field at that pose) and an evaluation at the sensors.
docs/bem.md has the validation, the convergence tables and the speed figures.

Formulation (the potential's own equation, a double layer). In water of conductivity s_w, an
object of conductivity s_t with closed surface Gamma (outward normal n) in the incident potential
phi (point emitters, phi = sum_s q_s / |r - r_s|, q = I / (4 pi s_w) in V m as ``FieldModel.k``):
s_w Laplace(u - phi) = -div((s - s_w) grad u), and integrating by parts over the object,

    dphi(r) = u(r) - phi(r) = -kappa D u (r),   D u (r) = int_Gamma u(y) dn_y G(r, y) dy,
    kappa = (s_t - s_w) / s_w,   G = 1 / (4 pi |r - y|) (+ its images).

On Gamma, with D's jump (the exterior limit is K u + u / 2), for nu = kappa u:

    nu + 2 lambda K nu = 2 lambda phi,     lambda = (s_t - s_w) / (s_t + s_w) in [-1, 1],
    dphi(r) = -D nu (r),

lambda per object (-1 an insulator, +1 a perfect conductor). K's kernel is the solid angle: for a
constant density on a flat triangle, int dn_y G = -Omega / (4 pi), exact (Van Oosterom and
Strackee), so the operator, the Gauss identity K 1 = -1/2 and every evaluation, however near the
surface, are exact for the polyhedron. A constant density on one object is (1 - lambda) times
itself under the operator and adds nothing outside it (D 1 = 0 there), so at lambda -> 1 (a
floating conductor) the matrix is nearly singular along it with no effect on dphi: a rank-one term
per object (the density's mean added to its rows) keeps it regular and moves the density only
along those constants.

Discretisation: flat triangles (spheres and ellipsoids scaled to the exact volume, columns'
polygons to the exact cross-section: the inscribed ones lack an O(h^2) share of the
polarisability), a constant density per panel (P0), collocation at the centroids, the incident
potential sampled there; a panel beyond ``FAR_RATIO`` panel sizes of the point by its centroid rule
(a point dipole A n). Solved by LU (scipy), factorised once per geometry: a direct solve has no
iteration to fail to converge; its residual is checked on a test right-hand side (BemError if it
is not small, e.g. degenerate panels).

Insulating planes. The water surface (z = 0) and the tank floor (z = -D) are Neumann boundaries:
with one plane G(r, y) = 1/|r - y| + 1/|r - y''| (y'' the mirror), exact; with two, the image
series of the reflections (``image_order`` reflections, z -> +-z + 2 D m), truncated. The images
enter as mirrored copies of every body in the operator and of every emitter in the incident field,
with the density carried over unchanged. A body may end on a plane (a column from floor to surface,
:func:`column_body`): its surface is then only the part in the water, open where it meets the plane.

Fixed geometry, many readings. The carriage moves in x, y at a fixed height with its four tips
rigidly offset, so a scene's reading is a function of the carriage's (x, y) alone:
:meth:`BemSolver.carriage_table` solves it on a pose grid (batched right-hand sides) and
:class:`CarriageTable` interpolates it (cubic convolution, 16 nodes a reading); its error is
measured against direct solves (docs/bem.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np
import scipy.linalg

from electrolocation.models.scene import mesh_ellipsoid

_FOUR_PI = 4.0 * math.pi
# Default reflections of the two-plane image series (surface and floor): 17 copies. The emitter
# pair is a 2-D dipole in the slab, so the series' tail falls only as 1/order^2: order 8 is 2.2e-4
# of the peak from order 16 for the 2,000-panel large sphere, 1.3e-5 for a column (docs/bem.md).
IMAGE_ORDER = 8
# An electrode nearer to a panel's centroid than this many times the panel's size (its longest
# edge) is refused (BemError: the mesh is too coarse there for 0.5 % of the peak), as is one inside
# an object. A constant density per panel cannot follow the charge an electrode that near induces:
# the 12.7 mm sphere 3 mm under the tips is within 0.51 % of the series' peak at a gap of 1.5 panel
# sizes, 0.33 % at 1.9, 0.92 % at 1.1 (docs/bem.md's convergence table).
MIN_CLEARANCE_RATIO = 1.5
# Beyond this many panel sizes a panel's solid angle is taken by its centroid rule (a point
# dipole A n): 4 changes the 2,000-panel sphere's readings by < 1e-4 of the peak against the exact
# angles everywhere, at a third of the cost (docs/bem.md).
FAR_RATIO = 8.0
# Residual of the factorised solve on a test right-hand side above which the solve is refused.
RESIDUAL_TOL = 1e-8


# numba's parallel loops hand out their outer iterations to threads; below this many (poses, or
# points for the inside test) one thread is quicker: waking the others took ~20 ms for one pose on
# the shared 2-core machine, against ~1 ms for the sums themselves.
PARALLEL_MIN = 16


def _run(kernel, outer: int, *args):
    """``kernel(*args)`` on numba's threads, or its serial twin when ``outer`` iterations are too few."""
    if outer >= PARALLEL_MIN:
        return kernel(*args)
    return _SERIAL[kernel](*args)


class BemError(ValueError):
    """Bad input to the boundary-element solve (the message names the object and the problem)."""


# ---------------------------------------------------------------- compiled kernels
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


# ---------------------------------------------------------------- bodies
# A column's mesh: sides of its polygon, and the growth of its rings' height away from the
# electrodes' depth (square panels there). The induced charge spreads along the whole column (the
# slab confines the current), so the far rings matter: with a tip 4 mm from a 15.9 mm brass column
# the readings differ from a 24-sided, 1.1-growth mesh's by 0.8 % of the peak at (16, 1.1), 4 % at
# (16, 1.25), 1.5 % at (24, 1.25); 0.5 % at (16, 1.1) at the clearance rule's 6.6 mm (docs/bem.md).
COLUMN_SECTIONS = 16
COLUMN_GROWTH = 1.1
@dataclass(frozen=True)
class BemBody:
    """One object's surface: flat triangles (outward-oriented) and its conductivity.

    ``closure`` are extra faces (not panels) that close an open surface for the inside test: a
    column's end caps, which lie on the insulating planes and carry no current.
    """

    name: str
    vertices: np.ndarray                  # (V, 3) m
    faces: np.ndarray                     # (F, 3) vertex indices, counter-clockwise seen from outside
    conductivity_s_per_m: float
    closure: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))

    @property
    def open(self) -> bool:
        return len(self.closure) > 0

    def triangles(self) -> np.ndarray:
        return self.vertices[self.faces]

    def closed_triangles(self) -> np.ndarray:
        return self.vertices[np.concatenate([self.faces, self.closure])] if self.open else self.triangles()


def geodesic_sphere(frequency: int) -> tuple[np.ndarray, np.ndarray]:
    """A unit sphere of 20 f^2 near-equal triangles: each icosahedron face cut f ways (f = 10:
    2,000 panels), projected onto the sphere, scaled to the sphere's volume. (vertices, outward
    faces)."""
    import trimesh
    ico = trimesh.creation.icosahedron()
    f = int(frequency)
    verts, faces, index = [], [], {}

    def vid(p):
        p = p / np.linalg.norm(p)
        key = tuple(np.round(p, 9))
        if key not in index:
            index[key] = len(verts)
            verts.append(p)
        return index[key]

    for a, b, c in ico.vertices[ico.faces]:
        grid = {}
        for i in range(f + 1):
            for j in range(f + 1 - i):
                grid[i, j] = vid(a + (b - a) * i / f + (c - a) * j / f)
        for i in range(f):
            for j in range(f - i):
                faces.append((grid[i, j], grid[i + 1, j], grid[i, j + 1]))
                if i + j < f - 1:
                    faces.append((grid[i + 1, j], grid[i + 1, j + 1], grid[i, j + 1]))
    v, fc = np.array(verts), np.array(faces, dtype=np.int64)
    fc = _orient_outward(v, fc)
    # the inscribed polyhedron lacks a fraction ~ h^2 / (4 a^2) of the volume, which is (first
    # order) a polarisability error of that fraction: scale it out to the sphere's volume
    tri = v[fc]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    return v * (4.0 * math.pi / 3.0 / vol) ** (1.0 / 3.0), fc


def _orient_outward(v, f):
    """Faces of a closed star-shaped (about the centroid) surface turned to face outward."""
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", n, tri.mean(axis=1) - v.mean(axis=0)) < 0
    f = f.copy()
    f[flip] = f[flip][:, ::-1]
    return f


def _frequency(panels: int) -> int:
    return max(1, int(round(math.sqrt(panels / 20.0))))


def sphere_body(name, centre_m, radius_m, conductivity_s_per_m, *, panels: int = 2000) -> BemBody:
    """A sphere of about ``panels`` triangles (20 f^2, :func:`geodesic_sphere`)."""
    v, f = geodesic_sphere(_frequency(panels))
    return BemBody(name, v * radius_m + np.asarray(centre_m, float), f, float(conductivity_s_per_m))


def ellipsoid_body(name, centre_m, semi_axes_m, rotation, conductivity_s_per_m, *, panels: int = 2000) -> BemBody:
    """An ellipsoid: the geodesic sphere scaled by the semi-axes, then rotated (body to tank)."""
    v, f = geodesic_sphere(_frequency(panels))
    r = np.asarray(rotation, float).reshape(3, 3)
    v = (v * np.asarray(semi_axes_m, float)) @ r.T + np.asarray(centre_m, float)
    return BemBody(name, v, f, float(conductivity_s_per_m))


def _refine(v, f, max_edge_m):
    import trimesh.remesh
    if max_edge_m is None:
        return v, f
    v, f = trimesh.remesh.subdivide_to_size(v, f, max_edge=max_edge_m)
    return np.asarray(v, float), np.asarray(f, dtype=np.int64)


def capsule_body(name, centre_m, length_m, radius_m, rotation, conductivity_s_per_m, *,
                 max_edge_m: float | None = None, count: int = 24) -> BemBody:
    """A capsule of overall ``length_m`` along the body z axis (trimesh's primitive, ``count``
    segments around), refined to ``max_edge_m``, rotated (body to tank) and centred."""
    import trimesh
    m = trimesh.creation.capsule(height=length_m - 2 * radius_m, radius=radius_m, count=[count, count])
    v, f = _refine(np.asarray(m.vertices, float), np.asarray(m.faces, dtype=np.int64), max_edge_m)
    r = np.asarray(rotation, float).reshape(3, 3)
    return BemBody(name, v @ r.T + np.asarray(centre_m, float), f, float(conductivity_s_per_m))


def cylinder_body(name, centre_m, length_m, radius_m, rotation, conductivity_s_per_m, *,
                  sections: int = 24, max_edge_m: float | None = None) -> BemBody:
    """A closed finite cylinder along the body z axis: rings of near-square panels on its side,
    fans on its ends."""
    step = 2 * math.pi * radius_m / sections
    rings = max(1, int(math.ceil(length_m / step)))
    zs = np.linspace(-length_m / 2, length_m / 2, rings + 1)
    v, f = _tube(radius_m, zs, sections)
    nv = len(v)
    v = np.vstack([v, [[0, 0, zs[0]], [0, 0, zs[-1]]]])
    caps = []
    for k in range(sections):
        k2 = (k + 1) % sections
        caps.append((nv, k2, k))                                        # bottom, facing -z
        caps.append((nv + 1, rings * sections + k, rings * sections + k2))   # top, facing +z
    f = np.vstack([f, np.array(caps, dtype=np.int64)])
    v, f = _refine(v, f, max_edge_m)
    r = np.asarray(rotation, float).reshape(3, 3)
    return BemBody(name, v @ r.T + np.asarray(centre_m, float), f, float(conductivity_s_per_m))


def _tube(radius, zs, sections):
    """The side of a vertical cylinder: vertices on rings at heights zs, outward faces. The
    polygon's corners lie a little outside the circle, so that its area is the circle's (an inscribed
    polygon lacks ~ (2 pi / n)^2 / 6 of it, a like error in the polarisability)."""
    th = 2 * math.pi * np.arange(sections) / sections
    radius = radius * math.sqrt(2 * math.pi / (sections * math.sin(2 * math.pi / sections)))
    v = np.array([(radius * math.cos(t), radius * math.sin(t), z) for z in zs for t in th])
    f = []
    for r in range(len(zs) - 1):
        for k in range(sections):
            a, b = r * sections + k, r * sections + (k + 1) % sections
            f.append((a, b, b + sections))
            f.append((a, b + sections, a + sections))
    return v, np.array(f, dtype=np.int64)


def column_heights(depth_m: float, step_m: float, focus_z_m: float | None = None, growth: float = 1.25) -> np.ndarray:
    """Ring heights from -D to 0: ``step_m`` at ``focus_z_m`` (the electrodes' depth), growing by
    ``growth`` a ring away from it (uniform without a focus)."""
    if focus_z_m is None:
        n = max(1, int(math.ceil(depth_m / step_m)))
        return np.linspace(-depth_m, 0.0, n + 1)

    def side(length):
        out, pos, h = [0.0], 0.0, step_m
        while pos + h < length - 0.5 * h:
            pos += h
            out.append(pos)
            h *= growth
        return np.array(out + [length])

    up = focus_z_m + side(-focus_z_m)
    down = focus_z_m - side(depth_m + focus_z_m)
    return np.unique(np.concatenate([down, up]))


def column_body(name, xy_m, radius_m, depth_m, conductivity_s_per_m, *, sections: int = COLUMN_SECTIONS,
                focus_z_m: float | None = None, growth: float = COLUMN_GROWTH) -> BemBody:
    """A vertical column from the floor (z = -D) to the surface (z = 0): its side only, open at the
    two insulating planes (use it with ``planes=(0, -D)``); rings graded about ``focus_z_m``."""
    step = 2 * math.pi * radius_m / sections
    zs = column_heights(depth_m, step, focus_z_m, growth)
    v, f = _tube(radius_m, zs, sections)
    nv, top = len(v), (len(zs) - 1) * sections
    v = np.vstack([v, [[0, 0, -depth_m], [0, 0, 0.0]]])
    caps = [c for k in range(sections) for c in ((nv, (k + 1) % sections, k), (nv + 1, top + k, top + (k + 1) % sections))]
    v[:, :2] += np.asarray(xy_m, float)[:2]
    return BemBody(name, v, f, float(conductivity_s_per_m), closure=np.array(caps, dtype=np.int64))


def mesh_body(name, path, scale_m, position_m, rotation, conductivity_s_per_m, *, max_edge_m: float | None = None) -> BemBody:
    """A mesh file (trimesh) as it is: scaled to metres, its centre of mass moved to the origin,
    rotated (mesh frame to tank) and placed at ``position_m``; optionally refined to ``max_edge_m``."""
    import trimesh
    m = trimesh.load(path, force="mesh")
    m.apply_scale(scale_m)
    v = np.asarray(m.vertices, float) - np.asarray(m.center_mass, float)
    v, f = _refine(v, np.asarray(m.faces, dtype=np.int64), max_edge_m)
    r = np.asarray(rotation, float).reshape(3, 3)
    return BemBody(name, v @ r.T + np.asarray(position_m, float), f, float(conductivity_s_per_m))


def body_from_object(obj, *, panels: int = 2000, depth_m: float | None = None,
                     focus_z_m: float | None = None) -> BemBody:
    """A :class:`~electrolocation.models.scene.SceneObject` as a surface.

    sphere: :func:`sphere_body` of ``panels``; ellipsoid: :func:`ellipsoid_body` (semi-axes along the
    object's rotation); mesh: the file as it is (:func:`mesh_body`), refined until it has about
    ``panels`` panels, in the pose the scene gives it (the loader's rotation is the scene's Euler
    rotation times the inertia axes, which are undone here); cylinder: :func:`column_body` from the
    floor to the surface (``depth_m`` needed), rings graded about ``focus_z_m`` (the electrodes'
    depth, if given), for a solver with ``planes=(0, -depth_m)``.
    """
    st = obj.conductivity_s_per_m
    if obj.shape == "sphere":
        return sphere_body(obj.name, obj.position_m, obj.radius_m, st, panels=panels)
    if obj.shape == "ellipsoid":
        return ellipsoid_body(obj.name, obj.position_m, obj.semi_axes_m, obj.rotation_matrix, st, panels=panels)
    if obj.shape == "cylinder":
        if depth_m is None:
            raise BemError(f"object {obj.name!r}: a column needs the water depth (depth_m)")
        return column_body(obj.name, obj.position_m[:2], obj.radius_m, depth_m, st, focus_z_m=focus_z_m)
    if obj.shape == "mesh":
        import trimesh
        _, body_rot = mesh_ellipsoid(obj.mesh_file, scale_m=obj.mesh_scale)
        rot = obj.rotation_matrix @ body_rot.T
        m = trimesh.load(obj.mesh_file, force="mesh")
        m.apply_scale(obj.mesh_scale)
        v, f = np.asarray(m.vertices, float), np.asarray(m.faces, dtype=np.int64)
        edge = float(m.edges_unique_length.max())
        while len(f) < panels:          # split the longest edges until there are enough panels
            edge *= 0.85
            v, f = _refine(v, f, edge)
        return mesh_body(obj.name, obj.mesh_file, obj.mesh_scale, obj.position_m, rot, st,
                         max_edge_m=edge if len(f) > len(m.faces) else None)
    raise BemError(f"object {obj.name!r}: no boundary-element surface for shape {obj.shape!r}")


def tip_offsets(scene) -> np.ndarray:
    """(4, 3) the carriage's tip offsets [m], rows emitter +, emitter -, sensor a, sensor b (the
    order of :meth:`BemSolver.carriage_table`)."""
    o = scene.electrodes.offsets_m()
    return np.array([o[k] for k in ("emitter_pos", "emitter_neg", "sensor_a", "sensor_b")])


def scene_solver(scene, *, panels: int = 2000, **solver_options) -> "BemSolver":
    """The solver of a :class:`~electrolocation.models.scene.Scene`'s objects: each through
    :func:`body_from_object` (columns graded about the electrodes' depth), in the scene's water, with
    the surface and floor as insulating planes when ``[tank] boundary_images`` is on (here the image
    series to ``image_order``, not FieldModel's first mirrors; a scene with columns needs them on)."""
    depth = scene.water_depth_m
    bodies = [body_from_object(o, panels=panels, depth_m=depth, focus_z_m=-scene.electrodes.depth_m)
              for o in scene.objects]
    planes = (0.0, -depth) if scene.boundary_images else ()
    return BemSolver(bodies, scene.water_conductivity_s_per_m, planes=planes, **solver_options)


# ---------------------------------------------------------------- images
def image_maps(planes, order: int = IMAGE_ORDER) -> np.ndarray:
    """The z maps z -> s z + c ((G, 2) rows (s, c), the identity first) of the reflections in the
    horizontal insulating planes ``planes`` (0, 1 or 2 heights), up to ``order`` reflections."""
    planes = [float(p) for p in planes]
    maps, frontier = [(1.0, 0.0)], [(1.0, 0.0)]
    for _ in range(order if len(planes) > 1 else min(order, 1)):
        nxt = []
        for s, c in frontier:
            for p in planes:
                m = (-s, 2 * p - c)                        # reflect after the map: z -> 2p - (s z + c)
                if all(abs(m[0] - a) > 0 or abs(m[1] - b) > 1e-12 for a, b in maps):
                    maps.append(m)
                    nxt.append(m)
        frontier = nxt
    return np.array(maps, float)


# ---------------------------------------------------------------- the solver
class BemSolver:
    """The transmission problem of a fixed set of bodies in water, assembled and factorised once.

    Args:
        bodies: the objects' surfaces (:class:`BemBody`), solved together (they polarise each other).
        sigma_w: the water's conductivity [S/m].
        planes: heights [m] of horizontal insulating planes: () free space, (0,) the water surface,
            (0, -D) the surface and the floor (image series of ``image_order`` reflections).
        image_order: reflections kept with two planes (``IMAGE_ORDER``).
        clearance_ratio: electrodes nearer a panel than this many panel sizes are refused
            (``MIN_CLEARANCE_RATIO``, the 0.5 % rule; lower it to accept a coarser mesh's error).

    Raises :class:`BemError` (one line naming the object) before any assembly for a surface that is
    not closed, self-intersects, crosses another body, or pierces a plane.
    """

    def __init__(self, bodies, sigma_w: float, *, planes=(), image_order: int = IMAGE_ORDER,
                 clearance_ratio: float = MIN_CLEARANCE_RATIO):
        bodies = list(bodies)
        if not bodies:
            raise BemError("no bodies to solve")
        if not (math.isfinite(sigma_w) and sigma_w > 0):
            raise BemError(f"water conductivity must be > 0, got {sigma_w!r}")
        self.bodies, self.sigma_w, self.planes = bodies, float(sigma_w), tuple(float(p) for p in planes)
        self.clearance_ratio = float(clearance_ratio)
        if len(self.planes) > 2:
            raise BemError(f"at most two planes (surface and floor), got {self.planes}")
        for b in bodies:
            _check_body(b, self.planes)
        _check_overlaps(bodies)
        self.images = image_maps(self.planes, image_order)
        tri = np.concatenate([b.triangles() for b in bodies])
        self.body_of_panel = np.concatenate([np.full(len(b.faces), k) for k, b in enumerate(bodies)])
        self._tri = np.ascontiguousarray(tri)
        cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.areas = 0.5 * np.linalg.norm(cr, axis=1)
        self.normals = cr / (2 * self.areas[:, None])
        self.centroids = tri.mean(axis=1)
        edges = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], axis=1)
        self.panel_size = np.linalg.norm(edges, axis=2).max(axis=1)
        sig = np.array([b.conductivity_s_per_m for b in bodies])
        lam_body = (sig - self.sigma_w) / (sig + self.sigma_w)
        self.lam = lam_body[self.body_of_panel]
        self._an = np.ascontiguousarray(self.normals * self.areas[:, None])
        a = _assemble(self.centroids, self.lam, self._tri, self._an, self.panel_size, self.images)
        # the constant density on a body is (1 - lam) times itself under the operator and adds nothing
        # outside it (D 1 = 0 there): a rank-one term per body keeps the matrix regular as lam -> 1 and
        # changes the density only by such constants (module docstring)
        for k in range(len(bodies)):
            sel = np.flatnonzero(self.body_of_panel == k)
            a[np.ix_(sel, sel)] += self.areas[sel][None, :] / self.areas[sel].sum()
        self.matrix = a
        self._lu = scipy.linalg.lu_factor(a, check_finite=True)
        rng = np.random.default_rng(0)
        rhs = rng.standard_normal(len(a))
        res = np.linalg.norm(a @ scipy.linalg.lu_solve(self._lu, rhs) - rhs) / np.linalg.norm(rhs)
        if not res < RESIDUAL_TOL:
            raise BemError(f"bodies {[b.name for b in bodies]}: the factorised solve does not converge "
                           f"(relative residual {res:.1e} > {RESIDUAL_TOL:.0e}): degenerate panels?")
        self._closed = [np.ascontiguousarray(b.closed_triangles()) for b in bodies]


    @property
    def panels(self) -> int:
        return len(self.areas)

    # -- the three steps of a reading
    def incident(self, sources, strengths) -> np.ndarray:
        """phi (M, N) [V] at the panels' centroids for N poses of point sources (N, S, 3) [m] of
        strengths (S,) or (N, S) [V m] (phi = q / |r - r_s|, with the sources' images)."""
        src = np.ascontiguousarray(sources, dtype=float)
        q = np.ascontiguousarray(np.broadcast_to(np.asarray(strengths, float), src.shape[:2]))
        return _run(_incident, len(src), self.centroids, src, q, self.images)

    def density(self, phi) -> np.ndarray:
        """The double-layer density nu (M, K) for the incident potential at the centroids (M, K)."""
        rhs = 2.0 * self.lam[:, None] * np.asarray(phi, float).reshape(self.panels, -1)
        return scipy.linalg.lu_solve(self._lu, rhs)

    def potential(self, points, nu) -> np.ndarray:
        """dphi (N, P) [V] at points (N, P, 3) from pose k's density nu[:, k] (M, N)."""
        pts = np.ascontiguousarray(points, dtype=float)
        return _run(_perturbation, len(pts), pts, np.ascontiguousarray(nu, dtype=float), self._tri, self.centroids,
                    self._an, self.panel_size, self.images)

    def perturbation(self, points, sources, strengths, *, check: bool = True) -> np.ndarray:
        """The objects' perturbation dphi (N, P) [V] at points (N, P, 3) [m] for N poses of point
        sources (N, S, 3) of strengths (S,) or (N, S) [V m, I / (4 pi sigma_w)]: one batched solve.
        ``check`` first refuses any point or source inside an object or too near its panels."""
        points, sources = np.asarray(points, float), np.asarray(sources, float)
        if check:
            self.check_clear(np.concatenate([points.reshape(-1, 3), sources.reshape(-1, 3)]))
        return self.potential(points, self.density(self.incident(sources, strengths)))

    def dipole_moment(self, nu) -> np.ndarray:
        """(3, K) the far-field dipole p = -(1 / 4 pi) int nu n dy of every body together (free
        space), in FieldModel's units: dphi -> p . r / |r|^3."""
        return -(self.normals * self.areas[:, None]).T @ np.asarray(nu).reshape(self.panels, -1) / _FOUR_PI

    # -- checks
    def inside(self, points) -> np.ndarray:
        """(N,) index of the body each point lies in, -1 for the water."""
        pts = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
        out = np.full(len(pts), -1)
        for k, tri in enumerate(self._closed):
            w = _run(_winding, len(pts) // 4, pts, tri)
            out[(out < 0) & (w > 0.5)] = k
        return out

    def check_clear(self, points) -> None:
        """:class:`BemError` naming the object if a point (an electrode) lies inside one, or nearer its
        panels' centroids than ``clearance_ratio`` times their size (the mesh is too coarse there
        for 0.5 % of the peak)."""
        pts = np.asarray(points, float).reshape(-1, 3)
        ins = self.inside(pts)
        if (ins >= 0).any():
            i = int(np.argmax(ins >= 0))
            raise BemError(f"object {self.bodies[ins[i]].name!r}: an electrode at {np.round(pts[i] * 1e3, 2).tolist()} mm "
                           "lies inside it")
        from scipy.spatial import cKDTree
        d, j = cKDTree(self.centroids).query(pts)
        near = d < self.clearance_ratio * self.panel_size[j]
        if near.any():
            i = int(np.argmax(near))
            raise BemError(f"object {self.bodies[self.body_of_panel[j[i]]].name!r}: an electrode "
                           f"{d[i] * 1e3:.2f} mm from its surface is nearer than {self.clearance_ratio:g} of its panels "
                           f"({self.panel_size[j[i]] * 1e3:.2f} mm): the mesh is too coarse there")

    # -- fixed carriage, many readings
    def carriage_table(self, tip_offsets_m, strength_v_m: float, x_m, y_m, *, chunk: int = 512) -> "CarriageTable":
        """The differential reading dphi(sensor a) - dphi(sensor b) [V] solved on the carriage-pose
        grid x_m (nx,) by y_m (ny,) (uniform steps), tips at the carriage plus ``tip_offsets_m``
        (4, 3) rows emitter +, emitter -, sensor a, sensor b, the emitters +-``strength_v_m``.
        Poses with a tip inside an object or too near it are NaN (and so are readings
        interpolated from them)."""
        x, y = np.asarray(x_m, float), np.asarray(y_m, float)
        gx, gy = np.meshgrid(x, y, indexing="ij")
        xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
        tips = np.asarray(tip_offsets_m, float)[None] + np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)[:, None]
        bad = self.inside(tips.reshape(-1, 3)).reshape(len(xy), 4).max(axis=1) >= 0
        from scipy.spatial import cKDTree
        d, j = cKDTree(self.centroids).query(tips.reshape(-1, 3))
        bad |= (d < self.clearance_ratio * self.panel_size[j]).reshape(len(xy), 4).any(axis=1)
        vals = np.full(len(xy), np.nan)
        good = np.flatnonzero(~bad)
        q = np.array([strength_v_m, -strength_v_m])
        for s in range(0, len(good), chunk):
            idx = good[s:s + chunk]
            dphi = self.perturbation(tips[idx, 2:4], tips[idx, 0:2], q, check=False)
            vals[idx] = dphi[:, 0] - dphi[:, 1]
        return CarriageTable(x, y, vals.reshape(len(x), len(y)))


@nb.njit(cache=True)
def _keys_weights(t, w):
    t2, t3 = t * t, t * t * t
    w[0] = -0.5 * t3 + t2 - 0.5 * t
    w[1] = 1.5 * t3 - 2.5 * t2 + 1
    w[2] = -1.5 * t3 + 2 * t2 + 0.5 * t
    w[3] = 0.5 * t3 - 0.5 * t2


@nb.njit(cache=True)
def _table_point(values, padded, x0, y0, hx, hy, x, y):
    """:meth:`CarriageTable.signal_v` at one carriage position, the same sums in the same order."""
    nx, ny = values.shape
    fx, fy = (x - x0) / hx, (y - y0) / hy
    if not (fx >= 0 and fx <= nx - 1 and fy >= 0 and fy <= ny - 1):
        return math.nan
    ix, iy = min(max(int(math.floor(fx)), 0), nx - 2), min(max(int(math.floor(fy)), 0), ny - 2)
    tx, ty = fx - ix, fy - iy
    wx, wy = np.empty(4), np.empty(4)
    _keys_weights(tx, wx)
    _keys_weights(ty, wy)
    out = 0.0
    for a in range(4):
        for b in range(4):
            out += wx[a] * wy[b] * padded[ix + a, iy + b]
    if math.isnan(out):
        out = ((1 - tx) * (1 - ty) * values[ix, iy] + tx * (1 - ty) * values[ix + 1, iy]
               + (1 - tx) * ty * values[ix, iy + 1] + tx * ty * values[ix + 1, iy + 1])
    return out


@dataclass
class CarriageTable:
    """A reading tabulated on a uniform carriage-pose grid, read by cubic convolution (Keys,
    a = -1/2: third order, 16 nodes a reading; the edge rows extrapolated linearly)."""

    x_m: np.ndarray
    y_m: np.ndarray
    values_v: np.ndarray        # (nx, ny)

    def __post_init__(self):
        v = self.values_v
        # one extra node on each side, linearly extrapolated, so every stencil has its 4 x 4 nodes
        v = np.vstack([2 * v[:1] - v[1:2], v, 2 * v[-1:] - v[-2:-1]])
        self._padded = np.hstack([2 * v[:, :1] - v[:, 1:2], v, 2 * v[:, -1:] - v[:, -2:-1]])
        self._hx, self._hy = self.x_m[1] - self.x_m[0], self.y_m[1] - self.y_m[0]

    @staticmethod
    def _weights(t):
        t2, t3 = t * t, t * t * t
        return np.stack([-0.5 * t3 + t2 - 0.5 * t, 1.5 * t3 - 2.5 * t2 + 1, -1.5 * t3 + 2 * t2 + 0.5 * t,
                         0.5 * t3 - 0.5 * t2], axis=-1)

    def signal_point(self, x_m: float, y_m: float) -> float:
        """:meth:`signal_v` at one carriage position, compiled (no array set-up): NaN outside the grid."""
        return _table_point(self.values_v, self._padded, float(self.x_m[0]), float(self.y_m[0]), float(self._hx),
                            float(self._hy), float(x_m), float(y_m))

    def signal_v(self, xy_m) -> np.ndarray:
        """Readings [V] at carriage positions (N, 2); NaN outside the grid. A reading whose 4 x 4
        stencil touches a NaN node (a pose too near an object) falls back to the bilinear form of its
        cell's corners (second order), NaN only if one of those is NaN."""
        xy = np.atleast_2d(np.asarray(xy_m, float))
        fx = (xy[:, 0] - self.x_m[0]) / self._hx
        fy = (xy[:, 1] - self.y_m[0]) / self._hy
        nx, ny = len(self.x_m), len(self.y_m)
        ok = (fx >= 0) & (fx <= nx - 1) & (fy >= 0) & (fy <= ny - 1)
        ix = np.clip(np.floor(fx).astype(int), 0, nx - 2)
        iy = np.clip(np.floor(fy).astype(int), 0, ny - 2)
        tx, ty = fx - ix, fy - iy
        wx, wy = self._weights(tx), self._weights(ty)
        out = np.zeros(len(xy))
        p = self._padded
        for a in range(4):
            row = p[ix + a]                                  # padded index ix + a is node ix + a - 1
            for b in range(4):
                out += wx[:, a] * wy[:, b] * row[np.arange(len(xy)), iy + b]
        bad = np.isnan(out)
        if bad.any():
            v, i, j, u, w = self.values_v, ix[bad], iy[bad], tx[bad], ty[bad]
            out[bad] = ((1 - u) * (1 - w) * v[i, j] + u * (1 - w) * v[i + 1, j] + (1 - u) * w * v[i, j + 1]
                        + u * w * v[i + 1, j + 1])
        out[~ok] = np.nan
        return out


# ---------------------------------------------------------------- input checks
def _check_body(b: BemBody, planes) -> None:
    import trimesh
    v, f = np.asarray(b.vertices, float), np.asarray(b.faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise BemError(f"object {b.name!r}: vertices must be (V, 3) and faces (F, 3), got {v.shape}, {f.shape}")
    if not np.isfinite(v).all():
        raise BemError(f"object {b.name!r}: non-finite vertex coordinates")
    if not (math.isfinite(b.conductivity_s_per_m) and b.conductivity_s_per_m >= 0):
        raise BemError(f"object {b.name!r}: conductivity must be >= 0, got {b.conductivity_s_per_m!r}")
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if area.min() <= 1e-12 * area.max():
        raise BemError(f"object {b.name!r}: face {int(area.argmin())} is degenerate (zero area)")
    closed = trimesh.Trimesh(v, np.concatenate([f, b.closure]) if b.open else f, process=False)
    if not closed.is_watertight:
        raise BemError(f"object {b.name!r}: the mesh is not watertight (open edges or unshared edges)")
    if not closed.is_winding_consistent or closed.volume <= 0:
        raise BemError(f"object {b.name!r}: the mesh's faces are not consistently oriented outward")
    i, j = _first_crossing(v, f, v, f, True)
    if i >= 0:
        raise BemError(f"object {b.name!r}: the mesh self-intersects (an edge of face {i} crosses face {j})")
    zmin, zmax = v[:, 2].min(), v[:, 2].max()
    tol = 1e-9
    if planes:
        top, bottom = max(planes), (min(planes) if len(planes) > 1 else -math.inf)
        if zmax > top + tol or zmin < bottom - tol:
            raise BemError(f"object {b.name!r}: it pierces an insulating plane (z from {zmin * 1e3:.1f} to "
                           f"{zmax * 1e3:.1f} mm, planes at {[round(p * 1e3, 1) for p in planes]} mm)")
    if b.open:
        ends = v[np.unique(b.closure)][:, 2]
        on = [any(abs(z - p) < tol for p in planes) for z in ends]
        if not all(on):
            raise BemError(f"object {b.name!r}: an open surface must end on the insulating planes "
                           f"(planes at {[round(p * 1e3, 1) for p in planes]} mm)")


def _check_overlaps(bodies) -> None:
    for a in range(len(bodies)):
        for c in range(a + 1, len(bodies)):
            ba, bc = bodies[a], bodies[c]
            lo_a, hi_a = ba.vertices.min(0), ba.vertices.max(0)
            lo_c, hi_c = bc.vertices.min(0), bc.vertices.max(0)
            if (hi_a < lo_c).any() or (hi_c < lo_a).any():
                continue
            i, _ = _first_crossing(ba.vertices, ba.faces, bc.vertices, bc.faces, False)
            j, _ = _first_crossing(bc.vertices, bc.faces, ba.vertices, ba.faces, False)
            inside = (_winding(np.ascontiguousarray(ba.vertices[:1]), np.ascontiguousarray(bc.closed_triangles()))[0] > 0.5
                      or _winding(np.ascontiguousarray(bc.vertices[:1]), np.ascontiguousarray(ba.closed_triangles()))[0] > 0.5)
            if i >= 0 or j >= 0 or inside:
                raise BemError(f"object {ba.name!r} overlaps object {bc.name!r}")
