"""Field of the emitter pair and the perturbation of a scene's objects (paper section II).

SI units, vectorised over many carriage positions and many objects. The terms are written here
in numpy (``FieldModel.perturbation``, the reference); ``perturbation_fast``, which every reading
uses, sums the same terms by the compiled loops of :mod:`electrolocation.twin.field_kernels`.

The terms live by idea in four modules, each a part of :class:`FieldModel` here, and every name is
importable from this module:

- :mod:`electrolocation.twin.field_sources`: the emitters (the drive's current, the tips' spreading
  resistance and interface), the tank's first-order mirrors, the numpy reference sums;
- :mod:`electrolocation.twin.field_objects`: Eq. 1's contrasts, ellipsoids and meshes, the field
  models (``[field] model``), the near/far rule, reflections to convergence and the side walls;
- :mod:`electrolocation.twin.field_columns`: the depth-resolved vertical columns;
- :mod:`electrolocation.twin.column_series`: a column's exact series between the surface and floor
  (``[field] columns = "series"``);
- :mod:`electrolocation.twin.field_bem_objects`: the boundary-element objects' solvers and table.

The differential signal is dphi(sensor_a) - dphi(sensor_b): with no object
both sensors sit on the emitters' bisector and read the same potential.

The detector (``[amplifier] detector``). A reading is the synchronous detector's in-phase output, as
the rig's is: every resistive object's contrast is real, and a sphere with a double layer
(``interface = "double-layer"``) or a bulk capacitance (``capacitance_nf``, the R-C contrast) enters
with the c_n the in-phase output sees over the square wave's harmonics (twin.sphere.detected_coefficients).
``"quadrature"`` reads the 90-degree output instead: those spheres' quadrature c_n, every other object
zero (resistive), and none of the emitters' own potential (in phase). The exact-sphere tables are the
numbers the MuJoCo plugin reads, so it computes either channel as this module does.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from electrolocation.models.scene import Scene, SceneError
from electrolocation.twin import sphere
from electrolocation.twin.field_bem_objects import (BEM_CHUNK, BEM_MAX_PANELS, BEM_PANELS, BEM_SOLVERS,
                                                    BEM_TABLE_STEP_M, BEM_TABLE_VERSION, BemObjects, cache_dir)
from electrolocation.twin.column_series import ColumnSeries
from electrolocation.twin.field_columns import _GL_W, _GL_X, COLUMN_NODES, ColumnTerms
from electrolocation.twin.field_objects import (DIPOLE_REFLECTIONS, FAR_NOISE_FRACTION, MULTIPOLE_REFLECTIONS,
                                                OBJECT_MODELS, WALL_CELLS, contrast_cylinder, contrast_sphere,
                                                depolarisation_factors, far_sphere, field_metadata, is_bem_object,
                                                object_models, polarisation_tensor)
from electrolocation.twin.field_sources import (_FOUR_PI, EmitterField, _mirror_z, emitter_current_a,
                                                tip_resistance_ohm)

__all__ = [
    "BEM_CHUNK", "BEM_MAX_PANELS", "BEM_PANELS", "BEM_SOLVERS", "BEM_TABLE_STEP_M", "BEM_TABLE_VERSION", "CHUNK_POSES",
    "COLUMN_NODES", "DIPOLE_REFLECTIONS", "FAR_NOISE_FRACTION", "FIELD_THREADS", "MULTIPOLE_REFLECTIONS",
    "OBJECT_MODELS", "SPHERE_WORK", "THREAD_MIN_WORK", "WALL_CELLS", "FieldModel", "cache_dir", "contrast_cylinder",
    "contrast_sphere", "depolarisation_factors", "emitter_current_a", "far_sphere", "field_metadata",
    "is_bem_object", "object_models", "polarisation_tensor", "tip_resistance_ohm", "_FOUR_PI", "_GL_W", "_GL_X",
    "_mirror_z",
]

# perturbation_fast's threads: numba's loops release the GIL, so blocks of poses run side by side
FIELD_THREADS = max(1, min(2, os.cpu_count() or 1))
THREAD_MIN_WORK = 20_000                 # pose-object terms below which one thread is quicker
CHUNK_POSES = 50_000                     # poses per call of the compiled loops (memory: a few MB)
_POOL: tuple[int, int, ThreadPoolExecutor] | None = None       # (process id, threads, the pool)
SPHERE_WORK = 50                         # an exact sphere's cost in point-dipole terms (the thread rule)
SERIES_COLUMN_WORK = 500                 # a series column's, roughly (tens of modes x orders a pair)


def _thread_pool(threads: int) -> ThreadPoolExecutor:
    """The threads of :meth:`FieldModel.perturbation_fast`, started once per process (a pool per
    call cost more than a mid-sized batch's sums). A forked child (a worker process) starts its own:
    threads do not survive a fork."""
    global _POOL
    if _POOL is None or _POOL[0] != os.getpid() or _POOL[1] != threads:
        _POOL = (os.getpid(), threads, ThreadPoolExecutor(threads, thread_name_prefix="field"))
    return _POOL[2]


def _close_pool_before_fork() -> None:
    """Join the idle threads before a fork (Gymnasium's AsyncVectorEnv forks its workers): forking
    a process with threads alive is unsafe, and Python 3.12 warns about it. The next batch after
    the fork starts the pool again."""
    global _POOL
    if _POOL is not None and _POOL[0] == os.getpid():
        _POOL[2].shutdown(wait=True)
    _POOL = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(before=_close_pool_before_fork)


class FieldModel(EmitterField, ColumnTerms, ColumnSeries, BemObjects):
    """The field solver for one scene.

    Objects can be moved (``centres_m``) without rebuilding: the MuJoCo sensor
    passes the bodies' current positions.
    """

    def __init__(self, scene: Scene, *, bem_table: bool = True):
        """``bem_table``: build (or load from :func:`cache_dir`) the bem objects' carriage table at
        set-up; False reads them by direct solves only."""
        self.scene = scene
        self.sigma_w = scene.water_conductivity_s_per_m
        self.current_a = emitter_current_a(scene)
        self.k = self.current_a / (_FOUR_PI * self.sigma_w)  # phi = k (1/r+ - 1/r-)
        self.depth_m = scene.water_depth_m
        self.images = bool(scene.boundary_images)
        objs = scene.objects
        self.names = tuple(o.name for o in objs)
        self.centres_m = np.array([o.position_m for o in objs], dtype=float).reshape(-1, 3)
        self.radius_m = np.array([o.radius_m for o in objs], dtype=float)
        sig = np.array([o.conductivity_s_per_m for o in objs], dtype=float)
        is_column = np.array([o.shape == "cylinder" for o in objs], dtype=bool)
        # [field] model = "exact": spheres take the full series (electrolocation.twin.sphere); every
        # other object keeps its dipole model (object_models names each)
        self.model = scene.field_model
        # [amplifier] detector = "quadrature": the reading is the detector's quadrature output. Every
        # object but a sphere with a double layer or a bulk capacitance (the R-C contrast) is resistive,
        # its quadrature zero: such objects keep their places (and models in the metadata) at zero
        # strength, a bem object as a zero point dipole (no solve)
        self.detector = scene.amplifier.detector
        self.quadrature = self.detector == "quadrature"
        self.is_bem = np.array([is_bem_object(scene, o) and not self.quadrature for o in objs], dtype=bool)
        # the columns read by line dipoles (the bem columns' line dipoles are kept for the poses their
        # mesh cannot serve: BemObjects._bem_add)
        # [field] columns = "series": the columns' exact series (twin.column_series)
        series_cols = self.model == "exact" and getattr(scene, "field_columns", "dipole") == "series"
        self.is_series_column = is_column & ~self.is_bem & series_cols
        if self.is_series_column.any() and (not self.images or getattr(scene, "side_walls", False)):
            raise SceneError(f"{scene.source}: [field] columns = \"series\" needs [tank] boundary_images = true and "
                             f"no side_walls (the column between the insulating surface and floor)")
        self.is_cylinder = is_column & ~self.is_bem & ~self.is_series_column
        self.is_exact_sphere = np.array([self.model == "exact" and o.shape == "sphere" and not far_sphere(scene, o, self.k)
                                         for o in objs], dtype=bool) & ~self.is_bem
        # cylinders: dphi = s E_h.r_h/|r_h|^2 with s = chi2 a^2; solids: dphi = (A E).r/|r|^3
        self.strength = contrast_cylinder(sig, self.sigma_w) * self.radius_m**2
        self._bem_column = is_column & self.is_bem
        self.tensors = np.array([np.zeros((3, 3)) if o.shape == "cylinder" else polarisation_tensor(o, self.sigma_w)
                                 for o in objs]).reshape(-1, 3, 3)
        if self.quadrature:
            self.strength = np.zeros_like(self.strength)
            self.tensors = np.zeros_like(self.tensors)
        solid = ~self.is_cylinder & ~self.is_exact_sphere & ~self.is_bem        # the point dipoles
        self.is_dipole_solid = solid
        self._isotropic = bool(np.all([o.shape == "sphere" for o, s in zip(objs, solid) if s]))
        self._iso_strength = self.tensors[solid, 0, 0] if solid.any() else np.zeros(0)
        # the compiled loops' arguments (perturbation_fast)
        self._solid_tensors = np.ascontiguousarray(self.tensors[solid].transpose(1, 2, 0))   # (3, 3, K)
        self._column_strength = 0.5 * self.strength[self.is_cylinder]     # q = chi2 a^2 E_h / 2
        self._column_radius = np.ascontiguousarray(self.radius_m[self.is_cylinder])
        self._solid_centres = np.ascontiguousarray(self.centres_m[None, solid].transpose(0, 2, 1))   # (1, 3, K)
        self._column_centres = np.ascontiguousarray(self.centres_m[None, self.is_cylinder])
        self._series_centres = np.ascontiguousarray(self.centres_m[None, self.is_series_column])
        self._last_centres = None       # _prepared_centres: the last centres given, as the loops take them
        self._setup_exact_spheres(scene, objs)
        self._setup_series_columns(scene, objs)
        offs = scene.electrodes.offsets_m()
        self.offsets_m = offs
        # (4, 3) the tips' offsets in the order field_kernels.carriage_poses takes them
        self._tip_offsets = np.array([offs[k] for k in ("emitter_pos", "emitter_neg", "sensor_a", "sensor_b")])
        self.electrode_z_m = float(offs["sensor_a"][2])
        self._bem_solvers: dict = {}
        self._bem_reduced: dict = {}    # solver -> its direct poses so far, then its ReducedResponse
        self._bem_clear_at_setup = None  # the clearance rule of the set-up placement (BemObjects._bem_clearance)
        self._bem_table = None
        self.bem_panels = 0
        self.bem_table_source = None                      # "built" / "cache" (its path), for the record
        self.has_bem = bool(self.is_bem.any())
        bc = self._bem_column[self.is_bem] if self.has_bem else np.zeros(0, bool)
        self._bem_column_of_bem = bc                       # which bem objects are columns
        self._bem_column_strength = np.ascontiguousarray(0.5 * self.strength[self._bem_column])
        self._bem_column_radius = np.ascontiguousarray(self.radius_m[self._bem_column])
        if self.has_bem:
            self._bem_centres = self.centres_m[self.is_bem].copy()
            self._bem_at_setup = self._bem_bodies(self._bem_centres)   # refuse a bad mesh before any reading
            self.bem_panels = sum(len(b.faces) for b in self._bem_at_setup)
            if bem_table:
                self._bem_table = self._bem_table_setup()
            else:
                self._bem_solver(self._bem_centres)

    def _setup_exact_spheres(self, scene: Scene, objs) -> None:
        """The exact spheres' arguments of ``field_kernels.spheres``: each sphere's c_n table, the
        truncation's bound and tolerances, and the tank's reflection group (module docstring)."""
        ex = self.is_exact_sphere
        spheres = [o for o, e in zip(objs, ex) if e]
        z_e = -scene.electrodes.depth_m
        width = max([sphere.table_order(o.radius_m, abs(z_e - o.position_m[2]) - o.radius_m) for o in spheres],
                    default=1)
        coef = [self._sphere_coefficients(o, width) for o in spheres]
        self._sphere_coef = np.ascontiguousarray(np.array(coef, float).reshape(len(spheres), width + 1))
        self._sphere_cstar = np.array([sphere.c_star(c) for c in coef], float)
        self._sphere_radius = np.ascontiguousarray(self.radius_m[ex])
        self._sphere_centres = np.ascontiguousarray(self.centres_m[None, ex].transpose(0, 2, 1))   # (1, 3, Ks)
        self.dipole_reflections = DIPOLE_REFLECTIONS if self.images else 0
        self.multipole_reflections = MULTIPOLE_REFLECTIONS if self.images else 0
        eps, shift, _ = sphere.reflection_group(self.dipole_reflections, self.depth_m)
        self._group = (np.ascontiguousarray(eps), np.ascontiguousarray(shift))
        self._g1, self._g2 = len(eps), sphere.group_size(self.multipole_reflections)
        self._abs_tol = sphere.ABS_TOL_NOISE * scene.amplifier.input_noise_v
        # [tank] side_walls: the glass walls' images for Eq. 1's term of the exact spheres (module
        # docstring, "Side walls"); they need the surface and floor (each wall image is a line of them)
        self.side_walls = bool(getattr(scene, "side_walls", False))
        if self.side_walls and not (self.images and self.model == "exact"):
            raise SceneError(f"{scene.source}: [tank] side_walls needs boundary_images = true and [field] model = "
                             f"\"exact\" (the walls mirror the exact spheres' field, with its surface and floor images)")
        self._walls = sphere.wall_group(WALL_CELLS, scene.tank_size_m) if self.side_walls else None

    def _sphere_coefficients(self, o, width: int) -> np.ndarray:
        """The detected c_n (n = 0..width) of one exact sphere: the plain sphere's, or with a double
        layer (``[[objects]] interface``) or a bulk capacitance (``capacitance_nf``, the R-C contrast) what
        the synchronous detector's output sees (``[amplifier] detector``: in-phase, or quadrature, zero
        for a resistive sphere; sphere.detected_coefficients)."""
        reactive = o.double_layer_f_per_m2 is not None or o.permittivity_f_per_m is not None
        if not reactive:
            if self.quadrature:
                return np.zeros(width + 1)
            return sphere.coefficients(o.conductivity_s_per_m, self.sigma_w, o.radius_m, n_max=width)
        return sphere.detected_coefficients(o.conductivity_s_per_m, self.sigma_w, o.radius_m, o.double_layer_f_per_m2,
                                            o.charge_transfer_ohm_m2, self.scene.electrodes.drive_hz, n_max=width,
                                            permittivity_f_per_m=o.permittivity_f_per_m, detector=self.detector)

    def object_models(self) -> tuple[str, ...]:
        """The field model of each object, in the scene's order (what every run's metadata lists)."""
        return object_models(self.scene)

    def site_signal_v(self, emitter_pos, emitter_neg, sensor_a, sensor_b, centres_m=None):
        """Differential perturbation dphi(a) - dphi(b) [V] from electrode tip positions.

        All electrode arguments are (N, 3) (or (3,) for one pose). Returns (N,) or a float.
        """
        single = np.ndim(emitter_pos) == 1
        if single and np.ndim(sensor_a) == 1:
            return self.pose_signal_v(emitter_pos, emitter_neg, sensor_a, sensor_b, centres_m)
        ep, en, sa, sb = (np.atleast_2d(np.asarray(v, float)) for v in (emitter_pos, emitter_neg, sensor_a, sensor_b))
        pts = np.stack([sa, sb], axis=1)
        if centres_m is not None and np.ndim(centres_m) == 2 and single:
            centres_m = np.asarray(centres_m, float)
        dphi = self.perturbation_fast(pts, ep, en, centres_m, bem=False)
        sig = dphi[:, 0] - dphi[:, 1]
        if self.has_bem:
            sig = sig + self._bem_diff(pts, ep, en, centres_m)
        return float(sig[0]) if single else sig

    def pose_signal_v(self, emitter_pos, emitter_neg, sensor_a, sensor_b, centres_m=None) -> float:
        """:meth:`site_signal_v` for one pose (each tip (3,); ``centres_m`` (K, 3) or None): a twin's
        reading (:meth:`tips_signal_v`)."""
        tips = np.empty((4, 3))
        tips[0], tips[1], tips[2], tips[3] = emitter_pos, emitter_neg, sensor_a, sensor_b
        return self.tips_signal_v(tips, centres_m)

    def tips_signal_v(self, tips, centres_m=None) -> float:
        """:meth:`pose_signal_v` with the tips as one C-contiguous (4, 3) float array, rows emitter +,
        emitter -, sensor a, sensor b: the compiled loops called on views of it, without the batch's
        reshaping and thread hand-off. The same terms in the same order as
        :meth:`perturbation_fast` on one pose."""
        from electrolocation.twin import field_kernels
        pts, ep, en, out = tips[None, 2:4], tips[0:1], tips[1:2], np.zeros((1, 2))
        cs, cx, cc, cz = self._prepared_centres(centres_m)
        if cs.shape[2]:
            field_kernels.solids(pts, ep, en, cs, self._solid_tensors, self.k, self.images, self.depth_m, out)
        if cz.shape[1]:
            self._series_columns(pts, ep, en, cz, out)
        if cx.shape[2]:
            self._spheres(pts, ep, en, cx, out)
        if cc.shape[1]:
            field_kernels.columns(pts, ep, en, cc, self._column_strength, self._column_radius, _GL_X, _GL_W, self.k,
                                  self.images, self.depth_m, out)
        if self.has_bem:
            table = self._bem_table
            if table is not None and (centres_m is None or self._bem_same_centres(centres_m)):
                o = self._tip_offsets
                x, y, z = tips[0, 0] - o[0, 0], tips[0, 1] - o[0, 1], tips[0, 2] - o[0, 2]
                if abs(z) < 1e-12 and all(abs(tips[r, 0] - o[r, 0] - x) < 1e-12 and abs(tips[r, 1] - o[r, 1] - y) < 1e-12
                                          and abs(tips[r, 2] - o[r, 2] - z) < 1e-12 for r in (1, 2, 3)):
                    v = table.signal_point(x, y)
                    if v == v:                                   # not NaN: on the table
                        return float(out[0, 0] - out[0, 1] + v)
            return float(out[0, 0] - out[0, 1] + self._bem_diff(pts, ep, en, centres_m)[0])
        return float(out[0, 0] - out[0, 1])

    def tips_potential_difference_v(self, tips) -> float:
        """:meth:`potential_difference_v` for the (4, 3) tips of :meth:`tips_signal_v`."""
        from electrolocation.twin import field_kernels
        if self.quadrature:
            return 0.0
        return float(field_kernels.potential_difference(tips[2], tips[3], tips[0], tips[1], self.k, self.images,
                                                        self.depth_m))

    def potential_difference_v(self, sensor_a, sensor_b, emitter_pos, emitter_neg) -> float:
        """``potential(sensor_a) - potential(sensor_b)`` [V] for one pose (each (3,)), compiled. Zero
        under the quadrature detector: the water is resistive (its own displacement current, w eps_w /
        sigma_w ~ 3e-4 at 1 kHz in fresh water, is left out)."""
        from electrolocation.twin import field_kernels
        if self.quadrature:
            return 0.0
        return float(field_kernels.potential_difference(
            np.asarray(sensor_a, float), np.asarray(sensor_b, float), np.asarray(emitter_pos, float),
            np.asarray(emitter_neg, float), self.k, self.images, self.depth_m))

    def _prepared_centres(self, centres_m):
        """(solid centres (1 or N, 3, Ks), column centres (1 or N, Kc, 3)) as the compiled loops take
        them, for centres (K, 3) or (N, K, 3) or None (the scene's). The last (K, 3) set is kept:
        a twin passes the same centres at every reading."""
        if centres_m is None:
            return self._solid_centres, self._sphere_centres, self._column_centres, self._series_centres
        c = np.asarray(centres_m, float)
        last = self._last_centres
        # the same bytes are the same centres (a bit-level test: cheaper than np.array_equal's)
        if c.ndim == 2 and last is not None and last[0].shape == c.shape and last[0].tobytes() == c.tobytes():
            return last[1], last[2], last[3], last[4]
        c3 = c[None] if c.ndim == 2 else c              # (1 or N, K, 3)
        cs = np.ascontiguousarray(c3[:, self.is_dipole_solid].transpose(0, 2, 1))
        cx = np.ascontiguousarray(c3[:, self.is_exact_sphere].transpose(0, 2, 1))
        cc = np.ascontiguousarray(c3[:, self.is_cylinder])
        cz = np.ascontiguousarray(c3[:, self.is_series_column])
        if c.ndim == 2:
            self._last_centres = (c.copy(), cs, cx, cc, cz)
        return cs, cx, cc, cz

    def _spheres(self, pts, ep, en, centres, out, slope=None) -> None:
        """Add the exact spheres' series (``field_kernels.spheres``) at ``centres`` (1 or n, 3, Ks)."""
        from electrolocation.twin import field_kernels
        field_kernels.spheres(pts, ep, en, centres, self._sphere_radius, self._sphere_coef, self._sphere_cstar,
                              self.k, self._group[0], self._group[1], self._g1, self._g2, sphere.REL_TOL,
                              self._abs_tol, out, slope, walls=self._walls, depth=self.depth_m)

    def carriage_signal_v(self, carriage_xy_m, centres_m=None, *, chunk: int = CHUNK_POSES):
        """Differential perturbation [V] with the carriage centre at (N, 2) positions."""
        return self._carriage_signal(np.zeros(2), 1.0, carriage_xy_m, centres_m, chunk)

    def sensor_frame_signal_v(self, rel_xy_m):
        """Signal [V] with the truth (target, or map origin) at (N, 2) sensor-frame offsets.

        ``rel_xy_m`` is the target position minus the carriage centre, the
        coordinates of the paper's electric image ave(x_s, y_s) (section III-B).
        """
        return self._carriage_signal(np.asarray(self.scene.truth_xy_m, float), -1.0, rel_xy_m, None, CHUNK_POSES)

    def sensor_frame_slope_v(self, rel_xy_m):
        """(signal [V] (N,), its slope d signal / d rel [V/m] (N, 2)) with the truth at (N, 2)
        sensor-frame offsets: :meth:`sensor_frame_signal_v` and its exact derivative, differentiated
        term by term in the compiled loop (``field_kernels.solids_slope``). None for a scene with
        columns (their depth nodes move with the sensors) or boundary-element objects (the caller takes
        central differences)."""
        from electrolocation.twin import field_kernels
        if self.is_cylinder.any() or self.is_series_column.any() or self.is_bem.any():
            return None
        rel = np.atleast_2d(np.asarray(rel_xy_m, float))
        signal, slope = np.empty(len(rel)), np.empty((len(rel), 2))
        for s, pts, ep, en in self._pose_chunks(np.asarray(self.scene.truth_xy_m, float), -1.0, rel, CHUNK_POSES):
            out, d = np.zeros((len(pts), 2)), np.zeros((len(pts), 2, 2))
            if self._solid_centres.shape[2]:
                field_kernels.solids_slope(pts, ep, en, self._solid_centres, self._solid_tensors, self.k, self.images,
                                           self.depth_m, out, d)
            if self._sphere_centres.shape[2]:
                self._spheres(pts, ep, en, self._sphere_centres, out, d)
            signal[s:s + len(pts)] = out[:, 0] - out[:, 1]
            # the carriage is at truth - rel: d/d rel = -d/d carriage; one column at a time (numpy loops
            # over an (n, 2) difference of strided views two numbers at a time)
            for axis in (0, 1):
                np.subtract(d[:, 1, axis], d[:, 0, axis], out=slope[s:s + len(pts), axis])
        return signal, slope

    def sensor_frame_slope_point(self, x_m: float, y_m: float):
        """:meth:`sensor_frame_slope_v` at one sensor-frame point, in scalars: (signal [V], d signal /
        d x, d signal / d y [V/m]), the same compiled loops on one pose without the batch's chunking
        and reshaping (the Cramer-Rao bound at the truth, every step). None for a scene with columns or
        boundary-element objects."""
        from electrolocation.twin import field_kernels
        if self.is_cylinder.any() or self.is_series_column.any() or self.is_bem.any():
            return None
        pts, ep, en = np.empty((1, 2, 3)), np.empty((1, 3)), np.empty((1, 3))
        field_kernels.carriage_poses(np.asarray(self.scene.truth_xy_m, float), -1.0, np.array([[x_m, y_m]], float),
                                     self._tip_offsets, pts, ep, en)
        out, d = np.zeros((1, 2)), np.zeros((1, 2, 2))
        if self._solid_centres.shape[2]:
            field_kernels.solids_slope(pts, ep, en, self._solid_centres, self._solid_tensors, self.k, self.images,
                                       self.depth_m, out, d)
        if self._sphere_centres.shape[2]:
            self._spheres(pts, ep, en, self._sphere_centres, out, d)
        o, g = out.tolist()[0], d.tolist()[0]
        return o[0] - o[1], g[1][0] - g[0][0], g[1][1] - g[0][1]

    def _carriage_signal(self, origin, sign, xy_m, centres_m, chunk: int) -> np.ndarray:
        """The differential perturbation [V] with the carriage at ``origin + sign * xy_m`` ((N, 2)),
        by :meth:`perturbation_fast` over :meth:`_pose_chunks` (per-pose centres (N, K, 3) chunked
        with their poses)."""
        xy = np.atleast_2d(np.asarray(xy_m, float))
        out = np.empty(len(xy))
        for s, pts, ep, en in self._pose_chunks(origin, sign, xy, chunk):
            n = len(pts)
            centres = centres_m[s:s + n] if centres_m is not None and np.ndim(centres_m) == 3 else centres_m
            dphi = self.perturbation_fast(pts, ep, en, centres, bem=False)
            np.subtract(dphi[:, 0], dphi[:, 1], out=out[s:s + n])
            if self.has_bem:
                out[s:s + n] += self._bem_diff(pts, ep, en, centres)
        return out

    def _pose_chunks(self, origin, sign: float, xy, chunk: int):
        """Yield (start, sensor tips (n, 2, 3), emitter + (n, 3), emitter - (n, 3)) for the carriages
        at ``origin + sign * xy`` ((N, 2)), ``chunk`` poses at a time, the tips built by a compiled
        loop (``field_kernels.carriage_poses``: numpy's ``(N, 3) + (3,)`` broadcast cost more than
        the field's sums)."""
        from electrolocation.twin import field_kernels
        xy = np.ascontiguousarray(xy, dtype=float)
        for s in range(0, len(xy), chunk):
            part = xy[s:s + chunk]
            n = len(part)
            pts, ep, en = np.empty((n, 2, 3)), np.empty((n, 3)), np.empty((n, 3))
            field_kernels.carriage_poses(origin, float(sign), part, self._tip_offsets, pts, ep, en)
            yield s, pts, ep, en

    def perturbation_fast(self, points, emitter_pos, emitter_neg, centres_m=None, *, bem: bool = True):
        """:meth:`perturbation`, summed by the compiled loops of :mod:`.field_kernels`: the same
        terms (tests/twin/test_field_kernels.py) in memory that does not grow with the objects, on up
        to FIELD_THREADS threads over blocks of poses. Arguments and result as there; ``bem=False``
        leaves out the boundary-element objects (the differential readings add them from their
        carriage table, :meth:`_bem_diff`)."""
        from electrolocation.twin import field_kernels  # numba (half a second), imported when first read
        points = np.ascontiguousarray(points, dtype=float)
        ep = np.ascontiguousarray(emitter_pos, dtype=float).reshape(-1, 3)
        en = np.ascontiguousarray(emitter_neg, dtype=float).reshape(-1, 3)
        cs, cx, cc, cz = self._prepared_centres(centres_m)
        n = points.shape[0]
        parts = []
        if cs.shape[2]:
            parts.append((field_kernels.solids, cs, (self._solid_tensors,)))
        if cc.shape[1]:
            parts.append((field_kernels.columns, cc, (self._column_strength, self._column_radius, _GL_X, _GL_W)))
        out = np.zeros(points.shape[:2])

        def run(s, t):
            for kernel, centres, args in parts:
                kernel(points[s:t], ep[s:t], en[s:t], centres if len(centres) == 1 else centres[s:t], *args,
                       self.k, self.images, self.depth_m, out[s:t])
            if cx.shape[2]:
                self._spheres(points[s:t], ep[s:t], en[s:t], cx if len(cx) == 1 else cx[s:t], out[s:t])
            if cz.shape[1]:
                self._series_columns(points[s:t], ep[s:t], en[s:t], cz if len(cz) == 1 else cz[s:t], out[s:t])

        work = n * (cs.shape[2] + 2 * COLUMN_NODES * cc.shape[1] + SPHERE_WORK * cx.shape[2]
                    + SERIES_COLUMN_WORK * cz.shape[1])
        threads = FIELD_THREADS if work >= THREAD_MIN_WORK and n > 1 else 1
        if threads == 1:
            run(0, n)
        else:
            edges = np.linspace(0, n, threads + 1).astype(int)
            list(_thread_pool(threads).map(run, edges[:-1], edges[1:]))
        if bem and self.has_bem:              # numba's own threads, after the others' sums
            self._bem_add(points, ep, en, centres_m, out)
        return out
