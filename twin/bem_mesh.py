"""The boundary-element surfaces (:mod:`electrolocation.twin.bem`): :class:`BemBody`, the meshes
of spheres, ellipsoids, capsules, cylinders, floor-to-surface columns and mesh files, a scene
object's surface (:func:`body_from_object`), and the input checks that refuse a bad mesh in one
line naming the object before any assembly (:func:`_check_body`, :func:`_check_overlaps`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from electrolocation.models.scene import mesh_ellipsoid
from electrolocation.twin.bem_kernels import _first_crossing, _run, _winding


class BemError(ValueError):
    """Bad input to the boundary-element solve (the message names the object and the problem)."""



# ---------------------------------------------------------------- bodies
# A column's mesh: sides of its polygon, and the growth of its rings' height away from the
# electrodes' depth (square panels there). The induced charge spreads along the whole column (the
# slab confines the current), so the far rings matter: with a tip 4 mm from a 15.9 mm brass column
# the readings differ from a 24-sided, 1.1-growth mesh's by 0.8 % of the peak at (16, 1.1), 4 % at
# (16, 1.25), 1.5 % at (24, 1.25). Against a 15,000-panel mesh (64 sides, 128 by the electrodes,
# growth 1.08) the default (16, 1.1) is 2.5 % off at 4 mm and 1.8 % at 6 mm, the clearance rule's
# 6.6 mm: the 24-sided reference was not converged (docs/bem.md's refined-column table).
COLUMN_SECTIONS = 16
COLUMN_GROWTH = 1.1
# A refined column (``column_body(fine_sections=...)``): the height about the electrodes' depth over
# which its panels keep the fine sides and stay square [m]. A tip at a gap g from the surface sees
# the charge it induces spread over a few g along the column; the clearance rule's gaps are 2-7 mm
# (docs/bem.md's refined-column table).
COLUMN_FINE_HALF_HEIGHT_M = 0.006
# The refined column (``column_mesh=REFINED_COLUMN``): 32 sides within COLUMN_FINE_HALF_HEIGHT_M of the
# electrodes' depth (panels of 2.2 mm on the 15.9 mm column, so the clearance rule refuses only 3.3
# mm from its surface, against 6.6 mm at 16 sides), 16 beyond, the rings growing by 1.05: 1,472
# panels for the 15.9 mm brass column, within 1.0 % of the peak of a 15,000-panel mesh at gaps of
# 1.5-4 mm, 0.7 % at 6 mm, 0.4 % at 14 mm (docs/bem.md's refined-column table; the default mesh
# 3.6 %, 2.5 %, 1.8 %, 1.1 % there; two such references differ by up to 0.3 %). The growth matters as much as the sides: the charge a tip induces
# spreads along the whole column (the slab confines the current).
REFINED_COLUMN = {"sections": 16, "fine_sections": 32, "growth": 1.05}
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


class Clearance:
    """The clearance rule of a set of bodies, without their solve: a point is refused inside a body
    or nearer a panel's centroid than ``clearance_ratio`` times the panel's size (its longest edge).
    What :meth:`BemSolver.check_clear` applies; usable before any assembly (e.g. to count a map's
    refused poses for a mesh)."""

    def __init__(self, bodies, clearance_ratio: float):
        tri = np.concatenate([b.triangles() for b in bodies])
        edges = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], axis=1)
        self.centroids, self.panel_size = tri.mean(axis=1), np.linalg.norm(edges, axis=2).max(axis=1)
        self.clearance_ratio = float(clearance_ratio)
        self._closed = [np.ascontiguousarray(b.closed_triangles()) for b in bodies]
        # each body's bounding box (a point outside it is outside the body: no winding sum)
        self._boxes = [(t.reshape(-1, 3).min(axis=0), t.reshape(-1, 3).max(axis=0)) for t in self._closed]
        self._tree = None

    def inside(self, points) -> np.ndarray:
        """(N,) index of the body each point lies in, -1 for the water."""
        pts = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
        out = np.full(len(pts), -1)
        for k, tri in enumerate(self._closed):
            lo, hi = self._boxes[k]
            cand = np.flatnonzero((out < 0) & ((pts >= lo) & (pts <= hi)).all(axis=1))
            if len(cand):
                w = _run(_winding, len(cand) // 4, np.ascontiguousarray(pts[cand]), tri)
                out[cand[w > 0.5]] = k
        return out

    def nearest(self, points):
        """(distance, panel) of each point's nearest panel centroid (a k-d tree built once)."""
        if self._tree is None:
            from scipy.spatial import cKDTree
            self._tree = cKDTree(self.centroids)
        return self._tree.query(np.asarray(points, float).reshape(-1, 3))

    def clear_mask(self, points) -> np.ndarray:
        """(N,) whether each point is accepted (in the water, far enough from every panel)."""
        pts = np.asarray(points, float).reshape(-1, 3)
        d, j = self.nearest(pts)
        return (self.inside(pts) < 0) & (d >= self.clearance_ratio * self.panel_size[j])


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


def column_rings(depth_m: float, radius_m: float, focus_z_m: float, sections: int, growth: float,
                 fine_sections: int, fine_half_height_m: float) -> list[tuple[float, int]]:
    """(height, sides) of a refined column's rings from -D to 0: ``fine_sections`` sides and square
    panels within ``fine_half_height_m`` of ``focus_z_m`` (the electrodes' depth), then the sides
    halving ring by ring (square panels) down to ``sections``, then the rings' height growing by
    ``growth`` a ring as in :func:`column_heights`."""
    width = 2 * math.pi * radius_m / fine_sections

    def side(length):
        out, pos, h, n = [(0.0, fine_sections)], 0.0, width, fine_sections
        while pos + h < length - 0.5 * h:
            pos += h
            if pos > fine_half_height_m:
                if n > sections:                   # coarsen at once: square panels of twice the side
                    n //= 2
                    h = 2 * math.pi * radius_m / n
                else:
                    h *= growth
            out.append((pos, n))
        return out + [(length, n)]

    down = [(focus_z_m - t, n) for t, n in side(depth_m + focus_z_m)][::-1]
    up = [(focus_z_m + t, n) for t, n in side(-focus_z_m)]
    return down + up[1:]


def _graded_tube(rings):
    """The side of a vertical cylinder whose rings (height, sides) may halve or double their sides
    from one to the next (a band of three triangles per coarse side bridges them), outward faces;
    each ring's polygon scaled to the circle's area as in :func:`_tube` (unit radius)."""
    v, starts = [], []
    for z, n in rings:
        starts.append(len(v))
        rad = math.sqrt(2 * math.pi / (n * math.sin(2 * math.pi / n)))
        v += [(rad * math.cos(2 * math.pi * k / n), rad * math.sin(2 * math.pi * k / n), z) for k in range(n)]
    f = []
    for i in range(len(rings) - 1):
        (_, n0), (_, n1) = rings[i], rings[i + 1]
        lo = lambda k: starts[i] + k % n0          # noqa: E731
        up = lambda k: starts[i + 1] + k % n1      # noqa: E731
        if n1 == n0:
            for k in range(n0):
                f += [(lo(k), lo(k + 1), up(k + 1)), (lo(k), up(k + 1), up(k))]
        elif n1 == 2 * n0:
            for k in range(n0):
                f += [(lo(k), lo(k + 1), up(2 * k + 1)), (lo(k), up(2 * k + 1), up(2 * k)),
                      (lo(k + 1), up(2 * k + 2), up(2 * k + 1))]
        elif n0 == 2 * n1:
            for k in range(n1):
                f += [(lo(2 * k), lo(2 * k + 1), up(k)), (lo(2 * k + 1), up(k + 1), up(k)),
                      (lo(2 * k + 1), lo(2 * k + 2), up(k + 1))]
        else:
            raise ValueError(f"rings of {n0} and {n1} sides cannot be joined")
    return np.array(v), np.array(f, dtype=np.int64), starts


def column_body(name, xy_m, radius_m, depth_m, conductivity_s_per_m, *, sections: int = COLUMN_SECTIONS,
                focus_z_m: float | None = None, growth: float = COLUMN_GROWTH, fine_sections: int | None = None,
                fine_half_height_m: float = COLUMN_FINE_HALF_HEIGHT_M) -> BemBody:
    """A vertical column from the floor (z = -D) to the surface (z = 0): its side only, open at the
    two insulating planes (use it with ``planes=(0, -D)``); rings graded about ``focus_z_m``.
    ``fine_sections`` (a power-of-two multiple of ``sections``, with a focus): that many sides and
    square panels within ``fine_half_height_m`` of the focus, coarsening away from it
    (:func:`column_rings`), so that electrodes can come nearer under the clearance rule."""
    if fine_sections is not None and fine_sections != sections:
        ratio = fine_sections // sections
        if focus_z_m is None or fine_sections % sections or ratio & (ratio - 1):
            raise BemError(f"object {name!r}: fine_sections must be sections times a power of two, with a focus "
                           f"(got {fine_sections}, {sections}, focus {focus_z_m})")
        rings = column_rings(depth_m, radius_m, focus_z_m, sections, growth, fine_sections, fine_half_height_m)
        v, f, starts = _graded_tube(rings)
        v[:, :2] *= radius_m
        nv, top, nb, nt = len(v), starts[-1], rings[0][1], rings[-1][1]
        v = np.vstack([v, [[0, 0, -depth_m], [0, 0, 0.0]]])
        caps = [(nv, (k + 1) % nb, k) for k in range(nb)] + [(nv + 1, top + k, top + (k + 1) % nt) for k in range(nt)]
        v[:, :2] += np.asarray(xy_m, float)[:2]
        return BemBody(name, v, f, float(conductivity_s_per_m), closure=np.array(caps, dtype=np.int64))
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


def body_from_object(obj, *, panels: int = 2000, depth_m: float | None = None, focus_z_m: float | None = None,
                     column_mesh: dict | None = None) -> BemBody:
    """A :class:`~electrolocation.models.scene.SceneObject` as a surface.

    sphere: :func:`sphere_body` of ``panels``; ellipsoid: :func:`ellipsoid_body` (semi-axes along the
    object's rotation); mesh: the file as it is (:func:`mesh_body`), refined until it has about
    ``panels`` panels, in the pose the scene gives it (the loader's rotation is the scene's Euler
    rotation times the inertia axes, which are undone here); cylinder: :func:`column_body` from the
    floor to the surface (``depth_m`` needed), rings graded about ``focus_z_m`` (the electrodes'
    depth, if given), for a solver with ``planes=(0, -depth_m)``; ``column_mesh`` its options
    (:func:`column_body`'s ``sections``, ``growth``, ``fine_sections``, ``fine_half_height_m``; e.g.
    ``REFINED_COLUMN``).
    """
    st = obj.conductivity_s_per_m
    if obj.shape == "sphere":
        return sphere_body(obj.name, obj.position_m, obj.radius_m, st, panels=panels)
    if obj.shape == "ellipsoid":
        return ellipsoid_body(obj.name, obj.position_m, obj.semi_axes_m, obj.rotation_matrix, st, panels=panels)
    if obj.shape == "cylinder":
        if depth_m is None:
            raise BemError(f"object {obj.name!r}: a column needs the water depth (depth_m)")
        return column_body(obj.name, obj.position_m[:2], obj.radius_m, depth_m, st, focus_z_m=focus_z_m,
                           **(column_mesh or {}))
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
