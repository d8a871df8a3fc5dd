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
measured against direct solves (docs/bem.md). A reading off that pattern (a misaligned rig) is a
direct solve: :meth:`BemSolver.reduce` gives its low-rank form for emitters in the electrodes'
region (:class:`~electrolocation.twin.bem_response.ReducedResponse`, O(M r) instead of the LU's
O(M^2), within a stated tolerance of the full solve).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from electrolocation.twin.bem_kernels import (FAR_RATIO, PARALLEL_MIN, _assemble, _incident, _perturbation,  # noqa: F401
                                              _run, _winding)
from electrolocation.twin.bem_mesh import (COLUMN_FINE_HALF_HEIGHT_M, COLUMN_GROWTH, COLUMN_SECTIONS,  # noqa: F401
                                           REFINED_COLUMN, BemBody, BemError, Clearance, column_rings,
                                           _check_body, _check_overlaps, body_from_object, capsule_body,
                                           column_body, column_heights, cylinder_body, ellipsoid_body,
                                           geodesic_sphere, mesh_body, sphere_body)
from electrolocation.twin.bem_response import RESPONSE_RTOL, RESPONSE_SAMPLES, ReducedResponse  # noqa: F401
from electrolocation.twin.bem_table import CarriageTable  # noqa: F401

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
# Residual of the factorised solve on a test right-hand side above which the solve is refused.
RESIDUAL_TOL = 1e-8


def tip_offsets(scene) -> np.ndarray:
    """(4, 3) the carriage's tip offsets [m], rows emitter +, emitter -, sensor a, sensor b (the
    order of :meth:`BemSolver.carriage_table`)."""
    o = scene.electrodes.offsets_m()
    return np.array([o[k] for k in ("emitter_pos", "emitter_neg", "sensor_a", "sensor_b")])


def scene_bodies(scene, *, panels: int = 2000, column_mesh: dict | None = None) -> list:
    """Every object of a scene as its :class:`BemBody` (:func:`body_from_object`; columns from the
    floor to the surface, graded about the electrodes' depth, ``column_mesh`` their options)."""
    return [body_from_object(o, panels=panels, depth_m=scene.water_depth_m, focus_z_m=-scene.electrodes.depth_m,
                             column_mesh=column_mesh) for o in scene.objects]


def scene_solver(scene, *, panels: int = 2000, column_mesh: dict | None = None, **solver_options) -> "BemSolver":
    """The solver of a :class:`~electrolocation.models.scene.Scene`'s objects: each through
    :func:`body_from_object` (columns graded about the electrodes' depth), in the scene's water, with
    the surface and floor as insulating planes when ``[tank] boundary_images`` is on (here the image
    series to ``image_order``, not FieldModel's first mirrors; a scene with columns needs them on).
    ``column_mesh``: the columns' mesh options (:func:`column_body`; ``REFINED_COLUMN``)."""
    bodies = scene_bodies(scene, panels=panels, column_mesh=column_mesh)
    planes = (0.0, -scene.water_depth_m) if scene.boundary_images else ()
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
        self._clearance = Clearance(bodies, self.clearance_ratio)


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
        return self._clearance.inside(points)

    def _nearest_panel(self, pts):
        return self._clearance.nearest(pts)

    def clear_mask(self, points) -> np.ndarray:
        """(N,) whether each point lies in the water and ``clearance_ratio`` panel sizes or more from
        every panel's centroid (what :meth:`check_clear` accepts)."""
        return self._clearance.clear_mask(points)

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
        d, j = self._nearest_panel(pts)
        near = d < self.clearance_ratio * self.panel_size[j]
        if near.any():
            i = int(np.argmax(near))
            raise BemError(f"object {self.bodies[self.body_of_panel[j[i]]].name!r}: an electrode "
                           f"{d[i] * 1e3:.2f} mm from its surface is nearer than {self.clearance_ratio:g} of its panels "
                           f"({self.panel_size[j[i]] * 1e3:.2f} mm): the mesh is too coarse there")

    def reduce(self, lo_m, hi_m, **options) -> ReducedResponse:
        """The low-rank response for sources (emitters) in the box ``lo_m``..``hi_m`` (3,) [m]
        (:class:`~electrolocation.twin.bem_response.ReducedResponse`: a direct reading in O(M r)
        instead of the LU solve's O(M^2); ``rtol``, ``samples``, ``rng``)."""
        return ReducedResponse(self, lo_m, hi_m, **options)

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
        bad = ~self.clear_mask(tips.reshape(-1, 3)).reshape(len(xy), 4).all(axis=1)
        vals = np.full(len(xy), np.nan)
        good = np.flatnonzero(~bad)
        q = np.array([strength_v_m, -strength_v_m])
        for s in range(0, len(good), chunk):
            idx = good[s:s + chunk]
            dphi = self.perturbation(tips[idx, 2:4], tips[idx, 0:2], q, check=False)
            vals[idx] = dphi[:, 0] - dphi[:, 1]
        return CarriageTable(x, y, vals.reshape(len(x), len(y)))

