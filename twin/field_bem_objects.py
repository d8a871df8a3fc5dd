"""The boundary-element objects of a scene ([field] shapes / spheres = "bem"): their surfaces, refined
to the solver's clearance rule and checked, the factorised solvers and the carriage table cached on
disk (:class:`BemObjects`, a part of :class:`electrolocation.twin.field.FieldModel`; the solve itself
is :mod:`electrolocation.twin.bem`)."""

from __future__ import annotations

import hashlib
import math
import os
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from electrolocation.models.scene import SceneError
from electrolocation.twin.field_columns import COLUMN_NODES

# The boundary-element objects ([field] shapes / spheres = "bem", docs/physics.md): each object's
# surface starts at BEM_PANELS panels (docs/bem.md: a sphere within 0.5 % of the series' peak at
# 2,000) and is refined, up to BEM_MAX_PANELS for all of them together, until no electrode on the
# electrodes' plane can come nearer a panel than bem.MIN_CLEARANCE_RATIO panel sizes (the solver's
# 0.5 % rule); beyond that the scene is refused. 8,000 panels is a 512 MB matrix and ~30 s of set-up
# on the 2-core machine.
BEM_PANELS = 2000
BEM_MAX_PANELS = 8000
# Columns ([field] columns = "bem"): each from the floor to the surface with the mesh refined by the
# electrodes (bem.REFINED_COLUMN: within ~1 % of a converged mesh's peak at its 3.3 mm clearance,
# docs/bem.md; the six Table II columns are 8,960 panels). Their carriage poses with a tip inside a
# column or nearer than the clearance rule cannot be served by the mesh (31 % of the six-column map's
# 2 mm grid, 16 % of it inside a column): there the columns are read by their line dipoles
# (twin.field_columns), the model they have without this key. A scene with bem columns may hold
# BEM_MAX_COLUMN_PANELS in all (a 10,000^2 matrix is 800 MB, its LU a copy of it).
BEM_COLUMN_MESH = None                  # None: bem.REFINED_COLUMN (kept a name for the tests' coarser mesh)
BEM_MAX_COLUMN_PANELS = 10000
BEM_SOLVERS = 4                         # solvers kept for moved objects (each a factorised matrix)
BEM_CHUNK = 256                         # poses per batched solve (the densities: M x 256 floats)
# The bem objects' carriage table (twin.bem.CarriageTable, built at set-up over the workspace and the
# image's survey box, CACHE_DIR on disk keyed by a hash of the geometry): 2 mm steps, within 3.7e-4 of
# the peak of direct solves, a median 1.2e-5 (docs/bem.md). A reading off the table (another carriage
# height, moved objects, tips out of their rigid pattern, outside the box) is a direct solve.
BEM_TABLE_STEP_M = 0.002
BEM_TABLE_VERSION = 1                   # part of the cache key: bump when the solve's numbers change
# Direct readings (off the table) through the solver's reduced response (twin.bem.BemSolver.reduce,
# docs/bem.md: within 1.3e-5 of the LU solve's peak, ~0.9 ms a reading against ~3 ms at 2,000 panels)
# for emitters in the box of the table's carriages plus the emitters' offsets, +-BEM_REDUCED_MARGIN_M
# (a misaligned rig's tips); emitters outside it take the full LU solve. The reduced form costs ~1.2 s
# to build at 2,000 panels (a minute at 5,000), the price of ~500 LU readings, so a solver builds it
# once it has served BEM_REDUCE_AFTER direct poses (the rent-or-buy rule: at most twice the better
# of the two costs); a run of a few off-table readings never pays for it.
BEM_REDUCE_AFTER = 512
BEM_REDUCED_MARGIN_M = 0.005


def cache_dir():
    """Where the bem tables are kept: $ELECTROLOCATION_CACHE, else $XDG_CACHE_HOME/electrolocation,
    else ~/.cache/electrolocation."""
    if os.environ.get("ELECTROLOCATION_CACHE"):
        return Path(os.environ["ELECTROLOCATION_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "electrolocation"


class BemObjects:
    """The bem objects' solvers, carriage table and sums, read from the FieldModel's attributes
    (``scene``, ``is_bem``, ``sigma_w``, ``k``, ``images``, ``depth_m``, the tips' offsets)."""

    def _bem_solver(self, centres):
        """The :class:`~electrolocation.twin.bem.BemSolver` of the bem objects at ``centres`` (Kb, 3),
        assembled and factorised once per placement (BEM_SOLVERS kept). Each body is refined from
        BEM_PANELS until an electrode on the electrodes' plane stays MIN_CLEARANCE_RATIO panel sizes
        from every panel (the solver's 0.5 % rule), BEM_MAX_PANELS in all. Raises SceneError (one line
        naming the scene file, the object and, for a mesh, its file) for a bad mesh or a scene the
        rule cannot meet."""
        from electrolocation.twin import bem
        key = np.round(np.asarray(centres, float), 9).tobytes()
        got = self._bem_solvers.get(key)
        if got is not None:
            return got
        same = np.array_equal(np.asarray(centres, float), self._bem_centres)
        bodies = self._bem_at_setup if same else self._bem_bodies(centres)
        planes = (0.0, -self.depth_m) if self.images else ()
        try:
            solver = bem.BemSolver(bodies, self.sigma_w, planes=planes)
        except bem.BemError as exc:
            raise SceneError(f"{self.scene.source}: [field] boundary-element model: {exc}") from None
        if len(self._bem_solvers) >= BEM_SOLVERS:
            self._bem_reduced.pop(self._bem_solvers.pop(next(iter(self._bem_solvers))), None)
        self._bem_solvers[key] = solver
        return solver

    def _bem_emitter_box(self):
        """(lo, hi) (3,) [m]: the box the emitters take over the table's carriages (the workspace, the
        survey box, the off-grid model's reach), +-BEM_REDUCED_MARGIN_M, on the electrodes' plane."""
        lo, hi = self._bem_carriage_box()
        em = self._tip_offsets[:2]
        m = BEM_REDUCED_MARGIN_M
        return (np.r_[lo + em[:, :2].min(axis=0) - m, em[:, 2].min() - m],
                np.r_[hi + em[:, :2].max(axis=0) + m, em[:, 2].max() + m])

    def _bem_reader(self, solver, poses: int):
        """The solver, or its reduced response once it has served BEM_REDUCE_AFTER direct poses
        (built then, over :meth:`_bem_emitter_box`); both take ``perturbation(points, sources, q)``
        (the reduced one solves emitters outside its box by the full LU)."""
        got = self._bem_reduced.get(solver)
        if isinstance(got, int) or got is None:
            n = (got or 0) + poses
            if n < BEM_REDUCE_AFTER:
                self._bem_reduced[solver] = n
                return solver
            got = self._bem_reduced[solver] = solver.reduce(*self._bem_emitter_box())
        return got

    def _bem_bodies(self, centres):
        """The bem objects' surfaces at ``centres`` (Kb, 3), refined to the clearance rule and checked
        (closed, outward, not self-intersecting, not crossing each other or the planes) as
        :class:`~electrolocation.twin.bem.BemSolver` checks them, without its assembly; SceneError
        as :meth:`_bem_solver`."""
        from electrolocation.twin import bem
        objs = [replace(o, position_m=tuple(float(v) for v in c))
                for o, c in zip([o for o, b in zip(self.scene.objects, self.is_bem) if b], centres)]
        z_e = self.electrode_z_m
        bodies = []
        names = [o.name for o in objs]
        named = f"{names[:4]}" + (f" and {len(names) - 4} more" if len(names) > 4 else "")
        columns = [o for o in objs if o.shape == "cylinder"]
        solids = [o for o in objs if o.shape != "cylinder"]
        try:
            if columns and solids:
                raise bem.BemError(f'objects {[o.name for o in columns][:2]} and {[o.name for o in solids][:2]}: '
                                   'columns = "bem" with other boundary-element objects is not supported (the poses '
                                   'beside a column fall back to its line dipoles, which the joint solve cannot split); '
                                   'use shapes / spheres = "dipole" / "series" here')
            if columns and not self.images:
                raise bem.BemError(f'columns = "bem" needs [tank] boundary_images = true (a column ends on the surface '
                                   'and the floor, insulating planes of the solve)')
            if len(solids) * BEM_PANELS > BEM_MAX_PANELS:
                raise bem.BemError(f"objects {named}: {len(objs)} boundary-element objects of at least {BEM_PANELS} "
                                   f"panels each, more than {BEM_MAX_PANELS} together; use the dipole model for some")
            for o in columns:
                bodies.append(bem.body_from_object(o, depth_m=self.depth_m, focus_z_m=z_e,
                                                   column_mesh=BEM_COLUMN_MESH or bem.REFINED_COLUMN))
            for o in solids:
                panels = BEM_PANELS
                while True:
                    b = bem.body_from_object(o, panels=panels)
                    tri = b.triangles()
                    edges = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], axis=1)
                    size = np.linalg.norm(edges, axis=2).max(axis=1)
                    gap = z_e - tri.mean(axis=1)[:, 2]          # no tip on the plane comes nearer a centroid
                    need = float((bem.MIN_CLEARANCE_RATIO * size / np.maximum(gap, 1e-12)).max())
                    if need <= 1.0:
                        break
                    more = int(math.ceil(len(tri) * need * need * 1.1))
                    if more > BEM_MAX_PANELS or panels >= BEM_MAX_PANELS:
                        raise bem.BemError(
                            f"object {o.name!r}: its top is {(z_e - tri[:, :, 2].max()) * 1e3:.2f} mm under the electrode "
                            f"tips, too near for its {len(tri)}-panel surface (the 0.5 % rule needs "
                            f"{bem.MIN_CLEARANCE_RATIO:g} panel sizes, about {more} panels, more than {BEM_MAX_PANELS}); "
                            "move it down or use the dipole model")
                    panels = more
                bodies.append(b)
            total = sum(len(b.faces) for b in bodies)
            if total > (BEM_MAX_COLUMN_PANELS if columns else BEM_MAX_PANELS):
                raise bem.BemError(f"objects {named}: {total} boundary-element panels together, more than "
                                   f"{BEM_MAX_COLUMN_PANELS if columns else BEM_MAX_PANELS} (a {total}^2 matrix); "
                                   "use the dipole model for some")
            planes = (0.0, -self.depth_m) if self.images else ()
            for b in bodies:
                bem._check_body(b, planes)
            bem._check_overlaps(bodies)
        except (bem.BemError, ValueError, OSError) as exc:
            msg = str(exc)
            for o in objs:
                if o.mesh_file and repr(o.name) in msg:
                    msg = f"{msg} (mesh file {o.mesh_file})"
                    break
            raise SceneError(f"{self.scene.source}: [field] boundary-element model: {msg}") from None
        return bodies

    def _bem_carriage_box(self):
        """(lo, hi) (2,) [m]: the carriages the readings ask for (the workspace, the survey box, and
        the estimator's off-grid model at every particle - carriage offset, truth - (particle -
        carriage)), on the table's BEM_TABLE_STEP_M grid with two steps' margin."""
        sc = self.scene
        ws, pr, t = sc.workspace, sc.prior_box, np.asarray(sc.truth_xy_m, float)
        lo = np.minimum.reduce([[ws.x_min_m, ws.y_min_m], [sc.survey_box.x_min_m, sc.survey_box.y_min_m],
                                t - [pr.x_max_m, pr.y_max_m] + [ws.x_min_m, ws.y_min_m]])
        hi = np.maximum.reduce([[ws.x_max_m, ws.y_max_m], [sc.survey_box.x_max_m, sc.survey_box.y_max_m],
                                t - [pr.x_min_m, pr.y_min_m] + [ws.x_max_m, ws.y_max_m]])
        h = BEM_TABLE_STEP_M
        return np.floor(lo / h) * h - 2 * h, np.ceil(hi / h) * h + 2 * h

    def _bem_table_setup(self):
        """The bem objects' :class:`~electrolocation.twin.bem.CarriageTable` over the workspace, the
        survey box and the estimator's off-grid model's reach (BEM_TABLE_STEP_M), loaded from :func:`cache_dir` if a table of this very geometry
        (bodies, conductivities, planes, images, tips, drive, grid: a SHA-256 of them) was built
        before, else built (batched solves) and saved there."""
        from electrolocation.twin import bem
        bodies = self._bem_at_setup
        lo, hi = self._bem_carriage_box()
        h = BEM_TABLE_STEP_M
        x = lo[0] + h * np.arange(int(round((hi[0] - lo[0]) / h)) + 1)
        y = lo[1] + h * np.arange(int(round((hi[1] - lo[1]) / h)) + 1)
        digest = hashlib.sha256()
        planes = (0.0, -self.depth_m) if self.images else ()
        for part in (np.concatenate([b.triangles().ravel() for b in bodies]), [b.conductivity_s_per_m for b in bodies],
                     bem.image_maps(planes), self._tip_offsets, x, y,
                     np.array([self.k, self.sigma_w, bem.FAR_RATIO, BEM_TABLE_VERSION], float)):
            digest.update(np.ascontiguousarray(part, dtype=float).tobytes())
        path = cache_dir() / f"bem-table-{digest.hexdigest()[:32]}.npz"
        try:
            with np.load(path) as z:
                values = z["values_v"]
            if values.shape == (len(x), len(y)):
                self.bem_table_source = f"cache ({path})"
                return bem.CarriageTable(x, y, values)
        except (OSError, ValueError, KeyError):
            pass
        table = self._bem_solver(self._bem_centres).carriage_table(self._tip_offsets, self.k, x, y)
        self.bem_table_source = f"built ({len(x)} x {len(y)} poses)"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
            np.savez(tmp, values_v=table.values_v)
            os.replace(tmp, path)
            self.bem_table_source += f", saved to {path}"
        except OSError as exc:
            warnings.warn(f"the boundary-element carriage table could not be cached in {path.parent}: {exc}")
        return table

    def _bem_same_centres(self, centres) -> bool:
        """Whether (K, 3) centres put the bem objects where they were set up (the table's geometry)."""
        return np.ndim(centres) == 2 and np.array_equal(np.asarray(centres, float)[self.is_bem], self._bem_centres)

    def _bem_diff(self, pts, ep, en, centres) -> np.ndarray:
        """The bem objects' differential reading dphi(a) - dphi(b) (n,) at sensors ``pts`` (n, 2, 3)
        for emitters ``ep``, ``en`` (n, 3): from the carriage table where the tips are the carriage's
        rigid pattern at its height and the objects where they were set up, else direct solves."""
        n = len(pts)
        out = np.full(n, np.nan)
        table = self._bem_table
        if table is not None and (centres is None or self._bem_same_centres(centres)):
            xy = ep - self._tip_offsets[0]
            rigid = ((np.abs(xy[:, 2]) < 1e-12) & (np.abs(en - self._tip_offsets[1] - xy).max(axis=1) < 1e-12)
                     & (np.abs(pts[:, 0] - self._tip_offsets[2] - xy).max(axis=1) < 1e-12)
                     & (np.abs(pts[:, 1] - self._tip_offsets[3] - xy).max(axis=1) < 1e-12))
            if rigid.any():
                out[rigid] = table.signal_v(xy[rigid, :2])
        todo = np.flatnonzero(np.isnan(out))
        if len(todo):
            d = np.zeros((len(todo), 2))
            c = centres if centres is None or np.ndim(centres) == 2 else np.asarray(centres)[todo]
            self._bem_add(pts[todo], ep[todo], en[todo], c, d)
            out[todo] = d[:, 0] - d[:, 1]
        return out

    def _bem_add(self, pts, ep, en, centres, out) -> None:
        """Add the bem objects' perturbation at sensor points ``pts`` (n, P, 3) for emitters ``ep``,
        ``en`` (n, 3) into ``out`` (n, P): one joint solve of all of them. ``centres`` are all the
        objects' centres (K, 3), (n, K, 3) or None (the scene's). Moved objects: a common horizontal
        move is the tips moved the other way (the planes are horizontal); any other gets its own
        solver (:meth:`_bem_solver`)."""
        n = len(pts)
        if centres is None:
            groups = [(slice(0, n), np.zeros(3), self._bem_centres)]
        else:
            c = np.asarray(centres, float)
            c = c[None] if c.ndim == 2 else c
            groups = []
            for i in range(len(c)) if len(c) > 1 else [None]:
                cb = (c[0] if i is None else c[i])[self.is_bem]
                d = cb - self._bem_centres
                sl = slice(0, n) if i is None else slice(i, i + 1)
                if np.all(np.abs(d - d[0]) < 1e-12) and abs(d[0, 2]) < 1e-12:
                    groups.append((sl, d[0], self._bem_centres))
                else:
                    groups.append((sl, np.zeros(3), cb))
        q = np.array([self.k, -self.k])
        for sl, shift, cb in groups:
            p, src = pts[sl] - shift, np.stack([ep[sl], en[sl]], axis=1) - shift
            o = out[sl]
            if self._bem_column_of_bem.any():
                # poses the columns' mesh cannot serve (a tip inside a column or nearer than the
                # clearance rule): the columns' line dipoles there (BEM_COLUMN_MESH's comment); the
                # rule without a solve, so that such poses alone assemble nothing
                ok = self._bem_clearance(cb).clear_mask(
                    np.concatenate([p, src], axis=1).reshape(-1, 3)).reshape(len(p), -1).all(axis=1)
                bad = np.flatnonzero(~ok)
                if len(bad):
                    self._bem_line_dipoles(p[bad], src[bad, 0], src[bad, 1], cb, o, bad)
                keep = np.flatnonzero(ok)
                if len(keep) == 0:
                    continue
                if len(keep) < len(p):
                    p, src = p[keep], src[keep]
            else:
                keep = None
            reader = self._bem_reader(self._bem_solver(cb), len(p))
            for s in range(0, len(p), BEM_CHUNK):
                d = reader.perturbation(p[s:s + BEM_CHUNK], src[s:s + BEM_CHUNK], q, check=False)
                if keep is None or len(keep) == len(o):
                    o[s:s + BEM_CHUNK] += d
                else:
                    o[keep[s:s + BEM_CHUNK]] += d

    def _bem_clearance(self, cb):
        """The solver's clearance rule (:class:`~electrolocation.twin.bem.Clearance`) for the bem objects
        at ``cb`` (Kb, 3), without assembling a solver for the set-up's placement."""
        from electrolocation.twin import bem
        if np.array_equal(np.asarray(cb, float), self._bem_centres):
            if self._bem_clear_at_setup is None:
                self._bem_clear_at_setup = bem.Clearance(self._bem_at_setup, bem.MIN_CLEARANCE_RATIO)
            return self._bem_clear_at_setup
        return self._bem_solver(cb)._clearance

    def _bem_line_dipoles(self, pts, ep, en, cb, out, rows) -> None:
        """Add the bem columns' line dipoles (twin.field_columns, the model without ``[field] columns
        = "bem"``) at ``pts`` (n, P, 3) into ``out[rows]``, the columns at ``cb`` (Kb, 3)."""
        from electrolocation.twin import field_kernels
        gl_x, gl_w = np.polynomial.legendre.leggauss(COLUMN_NODES)       # the line dipoles' own quadrature
        cc = np.ascontiguousarray(np.asarray(cb, float)[self._bem_column_of_bem][None])
        d = np.zeros((len(pts), pts.shape[1]))
        field_kernels.columns(np.ascontiguousarray(pts), np.ascontiguousarray(ep), np.ascontiguousarray(en), cc,
                              self._bem_column_strength, self._bem_column_radius, gl_x, gl_w, self.k,
                              self.images, self.depth_m, d)
        out[rows] += d
