"""What a rerun recording shows of the world: static 3-D geometry, the carriage,
the electrode tips, and the default viewer layout (blueprint).

Geometry comes from the MuJoCo model when the backend has one (the twin), and
from the scene description otherwise (the field-model backend, the rig). All
positions are in the tank frame, metres, z up (see electrolocation.models.scene).

Entity paths are part of the recording's public face (``docs/rerun.md``); they
are named once, here.
"""

from __future__ import annotations

import functools

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun.encodings as rre

from electrolocation.models.scene import Scene, mesh_ellipsoid

# ----------------------------------------------------------------- entity paths
WORLD = "world"
TANK = "world/tank"
OBJECTS = "world/objects"
CLUTTER = "world/clutter"          # a group's objects: world/clutter/<group>/<kind>, one batch each
CARRIAGE = "world/carriage"
GANTRY = "world/gantry"
ELECTRODES = "world/electrodes"
PARTICLES = "belief/particles"
ESTIMATE = "belief/estimate"
COVARIANCE = "belief/covariance"
SPREAD = "belief/spread_mm"
PATH = "robot/path"
OPTIONS = "robot/options"
CHOICE = "robot/choice"
WORKSPACE = "robot/workspace"
VOLTS = "sensor/volts"
SATURATED = "sensor/saturated"
EVENTS = "rig/events"              # what the rig said happened (an operator's feed hold), a TextLog per line
IMAGE_AVE = "image/ave"
IMAGE_VAR = "image/var"
TRUTH = "truth/target"
TRUTH_OBJECTS = "truth/objects"    # the map command: every true object, one batch
IDENTITY = "identity"              # a scene with [identify]: identity/p_class/<class>, identity/diameter_mm, ...
IDENTITY_OBJECT = "world/identity"  # the estimated object, a 3-D sphere of its class's colour
CLASS_RGBA = {"conductor": (230, 140, 30, 170), "insulator": (40, 190, 220, 170)}
FOUND = "found"                    # the map command: found/<k> each found object, found/<k>/ellipse

STEP = "step"            # timeline: sense-move step (sequence); 0 is the prior
SIM_TIME = "sim_time"    # timeline: backend clock since the run started (duration)

# Colours (RGBA 0-255). Emitters red and sensors green, as in the paper's Figs. 3 and 5.
EMITTER_RGBA = (220, 40, 40, 255)
SENSOR_RGBA = (40, 170, 60, 255)
WATER_RGBA = (90, 150, 215, 40)
CONDUCTOR_RGBA = (158, 163, 173, 255)
INSULATOR_RGBA = (242, 237, 224, 255)
BOARD_RGBA = (40, 110, 60, 255)
ELECTRODE_ORDER = ("emitter_pos", "emitter_neg", "sensor_a", "sensor_b")
ELECTRODE_RGBA = (EMITTER_RGBA, EMITTER_RGBA, SENSOR_RGBA, SENSOR_RGBA)

# Carriage drawing without a MuJoCo model: a 90 x 90 x 6 mm board 50 mm above the water.
_BOARD_HALF_M = (0.045, 0.045, 0.003)
_BOARD_Z_M = 0.050


def object_entity(name: str) -> str:
    return f"{OBJECTS}/{rr.escape_entity_path_part(name)}"


def group_entity(group: str, kind: str) -> str:
    """The batch of a group's objects of one kind (``spheres``, ``ellipsoids``, ``cylinders``)."""
    return f"{CLUTTER}/{rr.escape_entity_path_part(group)}/{kind}"


def _fill(alpha8: int):
    return rr.components.FillMode.Solid if alpha8 >= 250 else rr.components.FillMode.TransparentFillMajorWireframe


# ----------------------------------------------------------------- MuJoCo access

def mujoco_of(backend):
    """(model, data) of the backend's MuJoCo twin, or None if it has none.

    Looks for ``model``/``data`` on the backend itself or on its ``twin``/``sim``
    attribute, and accepts them only if they are mujoco objects (so a backend
    without MuJoCo never imports it).
    """
    for holder in (backend, getattr(backend, "twin", None), getattr(backend, "sim", None),
                   getattr(backend, "_twin", None)):
        if holder is None:
            continue
        m, d = getattr(holder, "model", None), getattr(holder, "data", None)
        if m is not None and d is not None and type(m).__module__.startswith("mujoco") \
                and type(d).__module__.startswith("mujoco"):
            return m, d
    return None


def electrode_tips_m(xy_m, backend, scene: Scene | None) -> np.ndarray:
    """(4, 3) electrode tips in ELECTRODE_ORDER [m]: the twin's sites when it has them,
    else the carriage position plus the scene's electrode offsets."""
    for holder in (backend, getattr(backend, "twin", None), getattr(backend, "_twin", None)):
        f = getattr(holder, "electrode_positions_m", None) if holder is not None else None
        if callable(f):
            tips = f()
            return np.array([tips[n] for n in ELECTRODE_ORDER], dtype=float)
    if scene is None:
        raise ValueError("electrode_tips_m: the backend has no electrode sites and no scene was given")
    off = scene.electrodes.offsets_m()
    base = np.array([xy_m[0], xy_m[1], 0.0])
    return np.array([base + off[n] for n in ELECTRODE_ORDER])


class _Geoms:
    """The MuJoCo model's geoms as rerun archetypes, split into static ones (welded to
    the world) and moving ones (drawn in their body's frame, which is logged as a
    Transform3D each time the carriage moves)."""

    def __init__(self, model, data):
        import mujoco

        self.mujoco, self.m = mujoco, model
        # a scratch MjData for the drawing's kinematics: the twin's own data is never disturbed
        self.d, self._site_ids, self.body_entity = self._setup(model)
        # static bodies holding a group's objects (electrolocation.twin.mjcf: clutter/<group>)
        self.group_of_body = {}
        for b in range(model.nbody):
            bname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or ""
            if bname.startswith("clutter/") and int(model.body_weldid[b]) == 0:
                self.group_of_body[b] = bname[len("clutter/"):]
        self.d.qpos[:] = data.qpos
        mujoco.mj_kinematics(model, self.d)

    def _setup(self, m) -> tuple:
        mujoco = self.mujoco
        site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "carriage_centre")
        carriage_body = int(m.site_bodyid[site]) if site >= 0 else \
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "carriage")
        sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in ELECTRODE_ORDER]
        body_entity: dict[int, str] = {}
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            if int(m.body_weldid[b]) != 0 and b not in body_entity:
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body_{b}"
                body_entity[b] = CARRIAGE if b == carriage_body else \
                    f"{GANTRY}/{rr.escape_entity_path_part(name)}"
        return mujoco.MjData(m), (np.array(sites) if min(sites) >= 0 else None), body_entity

    def _name(self, g: int) -> str:
        return self.mujoco.mj_id2name(self.m, self.mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom_{g}"

    _KINDS = {"mjGEOM_SPHERE": "spheres", "mjGEOM_ELLIPSOID": "ellipsoids", "mjGEOM_BOX": "boxes",
              "mjGEOM_CYLINDER": "cylinders", "mjGEOM_CAPSULE": "capsules", "mjGEOM_MESH": "mesh"}

    def _entity(self, g: int, name: str, kind: str) -> str:
        """Scene objects get one entity each (``world/objects/<name>``, a sphere's stand
        ``world/objects/<name>/stand``); the tank, the gantry and each moving body get one
        entity per kind of shape (``world/tank/boxes``), its instances labelled with the
        geom names (drawn see-through if any of them is). Meshes are always their own entity."""
        b = int(self.m.geom_bodyid[g])
        if b in self.group_of_body:
            return group_entity(self.group_of_body[b], kind)
        parts = [rr.escape_entity_path_part(p) for p in name.split("/") if p]
        if b not in self.body_entity and parts[0] == "object" and len(parts) > 1:
            return "/".join([OBJECTS, *parts[1:]])
        if b in self.body_entity:
            base = self.body_entity[b]
        elif parts[0] == "tank":
            base, parts = TANK, parts[1:] or parts
        else:
            base = GANTRY
        if kind == "mesh":
            return f"{base}/{'_'.join(parts)}"
        return f"{base}/{kind}"

    def log_static(self, rec) -> list[str]:
        """Log every geom once (static); returns the entity paths."""
        logs = self._static_logs()
        for path, arch in logs:
            rec.log(path, arch, static=True)
        return [path for path, _ in logs]

    def _static_logs(self) -> list:
        mj, m, d = self.mujoco, self.m, self.d
        G = mj.mjtGeom
        kinds = {int(getattr(G, k)): v for k, v in self._KINDS.items()}
        rgba = np.where((m.geom_matid >= 0)[:, None], m.mat_rgba[np.maximum(m.geom_matid, 0)], m.geom_rgba)
        rgba8 = np.round(np.clip(rgba, 0.0, 1.0) * 255).astype(np.uint8)
        moving = np.array([int(b) in self.body_entity for b in m.geom_bodyid], dtype=bool)
        # in a moving body's frame its own pose; in the world the world pose (one conversion for all)
        pos = np.where(moving[:, None], m.geom_pos, d.geom_xpos).astype(float)
        from scipy.spatial.transform import Rotation
        xyzw_world = Rotation.from_matrix(np.asarray(d.geom_xmat, float).reshape(-1, 3, 3)).as_quat()
        xyzw = np.where(moving[:, None], np.asarray(m.geom_quat, float)[:, [1, 2, 3, 0]], xyzw_world)
        groups: dict[tuple[str, str], list[int]] = {}
        names = []
        for g in range(m.ngeom):
            kind = kinds.get(int(m.geom_type[g]))
            names.append(self._name(g))
            if kind is None:
                continue  # planes, height fields, SDFs: nothing a tank scene uses
            groups.setdefault((self._entity(g, names[g], kind), kind), []).append(g)
        out = []
        for (path, kind), idx in groups.items():
            idx = np.array(idx)
            labels = [names[g] for g in idx]
            if path.startswith(CLUTTER + "/"):    # a group's instances by their scene names
                labels = [n[len("object/"):] if n.startswith("object/") else n for n in labels]
            out.append((path, self._archetype(kind, idx, labels, pos[idx], xyzw[idx],
                                              np.asarray(m.geom_size[idx], float), rgba8[idx])))
        return out

    def _archetype(self, kind: str, idx, names, pos, xyzw, size, rgba):
        mj, m = self.mujoco, self.m
        fill = _fill(int(rgba[:, 3].min()))
        common = dict(colors=rgba, labels=names, fill_mode=fill)
        if kind == "spheres":
            return rr.Ellipsoids3D(half_sizes=size[:, [0, 0, 0]], centers=pos, **common)
        if kind == "ellipsoids":
            return rr.Ellipsoids3D(half_sizes=size, centers=pos, quaternions=xyzw, **common)
        if kind == "boxes":
            return rr.Boxes3D(half_sizes=size, centers=pos, quaternions=xyzw, **common)
        if kind == "cylinders":
            return rr.Cylinders3D(lengths=2 * size[:, 1], radii=size[:, 0], centers=pos, quaternions=xyzw, **common)
        rots = np.empty((len(idx), 9))
        for i, q in enumerate(xyzw[:, [3, 0, 1, 2]]):
            mj.mju_quat2Mat(rots[i], q)
        rots = rots.reshape(-1, 3, 3)
        if kind == "capsules":
            # rerun's capsule starts at its translation and runs along +z; MuJoCo's is centred.
            start = pos - rots[:, :, 2] * size[:, 1:2]
            return rr.Capsules3D(lengths=2 * size[:, 1], radii=size[:, 0], translations=start, quaternions=xyzw,
                                 **common)
        (g,), (rot,) = idx, rots   # a mesh entity holds one geom
        mid = int(m.geom_dataid[g])
        va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
        fa, fn = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
        verts = np.asarray(m.mesh_vert[va:va + vn], float) @ rot.T + pos[0]
        return rr.Mesh3D(vertex_positions=verts.astype(np.float32),
                         triangle_indices=np.asarray(m.mesh_face[fa:fa + fn], np.uint32),
                         albedo_factor=tuple(int(v) for v in rgba[0]))

    def update(self, data) -> None:
        """Forward kinematics of the twin's current joint positions, on the scratch data
        (the twin's own ``xpos`` dates from the start of its last step)."""
        self.d.qpos[:] = data.qpos
        self.mujoco.mj_kinematics(self.m, self.d)

    def tips_m(self) -> np.ndarray | None:
        """(4, 3) electrode sites in ELECTRODE_ORDER after :meth:`update`, or None if the model has none."""
        if self._site_ids is None:
            return None
        return np.array(self.d.site_xpos[self._site_ids], float)

    def log_bodies(self, emit) -> None:
        """Transform3D of every moving body (the carriage and the gantry slides), after :meth:`update`."""
        for b, path in self.body_entity.items():
            q = self.d.xquat[b]
            emit(path, rr.Transform3D, translation=np.array(self.d.xpos[b], float).reshape(1, 3),
                 quaternion=np.array([[q[1], q[2], q[3], q[0]]], float))


# ----------------------------------------------------------------- scene description

def _quat_xyzw(rotation_matrix) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(np.asarray(rotation_matrix, float)).as_quat()


def _object_archetype(obj, depth_m: float, rgba):
    """One scene object as drawn from its description (shapes of electrolocation.models.scene.SHAPES)."""
    x, y, z = obj.position_m
    fill = _fill(rgba[3])
    if obj.shape == "sphere":
        return rr.Ellipsoids3D(half_sizes=[[obj.radius_m] * 3], centers=[[x, y, z]], colors=[rgba], fill_mode=fill)
    if obj.shape == "cylinder":  # vertical, through the water column
        return rr.Cylinders3D(lengths=[depth_m], radii=[obj.radius_m], centers=[[x, y, -depth_m / 2]],
                              colors=[rgba], fill_mode=fill)
    if obj.shape == "ellipsoid" or (obj.shape == "mesh" and not obj.mesh_file):
        return rr.Ellipsoids3D(half_sizes=[obj.semi_axes_m], centers=[[x, y, z]],
                               quaternions=[rr.Quaternion(xyzw=_quat_xyzw(obj.rotation_matrix))],
                               colors=[rgba], fill_mode=fill)
    if obj.shape == "mesh":
        # The scene keeps rotation = R_place @ R_principal (electrolocation.models.scene.mesh_ellipsoid); undo the
        # principal-axes part to place the mesh itself, centre of mass at position_m.
        import trimesh

        mesh = trimesh.load(obj.mesh_file, force="mesh")
        mesh.apply_scale(obj.mesh_scale)
        _, principal = mesh_ellipsoid(obj.mesh_file, scale_m=obj.mesh_scale)
        place = obj.rotation_matrix @ principal.T
        verts = (np.asarray(mesh.vertices) - mesh.center_mass) @ place.T + np.array([x, y, z])
        return rr.Mesh3D(vertex_positions=verts.astype(np.float32),
                         triangle_indices=np.asarray(mesh.faces, np.uint32), albedo_factor=rgba)
    raise ValueError(f"object {obj.name!r}: no drawing for shape {obj.shape!r}")


_GROUP_KINDS = {"sphere": "spheres", "ellipsoid": "ellipsoids", "cylinder": "cylinders"}


def _group_archetype(kind: str, objs, depth_m: float, sigma_w: float):
    """A group's objects of one kind as one batch of instances, labelled with their names."""
    centres = np.array([o.position_m for o in objs], float)
    rgba = np.array([CONDUCTOR_RGBA if o.conductivity_s_per_m > sigma_w else INSULATOR_RGBA for o in objs],
                    np.uint8)
    common = dict(colors=rgba, labels=[o.name for o in objs], fill_mode=_fill(255))
    if kind == "spheres":
        r = np.array([o.radius_m for o in objs])
        return rr.Ellipsoids3D(half_sizes=np.repeat(r[:, None], 3, axis=1), centers=centres, **common)
    if kind == "ellipsoids":
        from scipy.spatial.transform import Rotation
        rot = np.array([o.rotation_matrix for o in objs])
        return rr.Ellipsoids3D(half_sizes=np.array([o.semi_axes_m for o in objs]), centers=centres,
                               quaternions=Rotation.from_matrix(rot).as_quat(), **common)
    centres[:, 2] = -depth_m / 2        # vertical cylinders through the water column
    return rr.Cylinders3D(lengths=np.full(len(objs), depth_m), radii=np.array([o.radius_m for o in objs]),
                          centers=centres, **common)


def _description_logs(scene: Scene) -> tuple:
    """The static world drawn from the scene description: ((path, archetype), ...)."""
    depth = scene.water_depth_m
    tx, ty = scene.tank_size_m
    logs = [(f"{TANK}/boxes",        # the same path as the twin's tank geoms
             rr.Boxes3D(half_sizes=[[tx / 2, ty / 2, depth / 2]], centers=[[0.0, 0.0, -depth / 2]],
                        colors=[WATER_RGBA], labels=["water"], fill_mode=_fill(WATER_RGBA[3])))]
    grouped: dict[tuple[str, str], list] = {}
    for obj in scene.objects:
        conductor = obj.conductivity_s_per_m > scene.water_conductivity_s_per_m
        if obj.group is not None and obj.shape in _GROUP_KINDS:
            grouped.setdefault((obj.group, _GROUP_KINDS[obj.shape]), []).append(obj)
            continue
        logs.append((object_entity(obj.name),
                     _object_archetype(obj, depth, CONDUCTOR_RGBA if conductor else INSULATOR_RGBA)))
    for (group, kind), objs in grouped.items():
        logs.append((group_entity(group, kind), _group_archetype(kind, objs, depth, scene.water_conductivity_s_per_m)))
    logs.append((f"{CARRIAGE}/boxes", rr.Boxes3D(half_sizes=[_BOARD_HALF_M], centers=[[0.0, 0.0, _BOARD_Z_M]],
                                                 colors=[BOARD_RGBA], labels=["breadboard"])))
    return tuple(logs)


def log_scene(rec, scene: Scene, backend=None):
    """Log the static world once. Returns (geometry, logged entity paths); ``geometry`` is
    the MuJoCo geom set (for :func:`log_carriage`) or None when drawn from the scene."""
    ws = scene.workspace
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(WORKSPACE, rr.Boxes2D(mins=[[ws.x_min_m, ws.y_min_m]], sizes=[[ws.x_max_m - ws.x_min_m,
                                                                            ws.y_max_m - ws.y_min_m]],
                                  colors=[(150, 150, 150, 255)], radii=[-1.0]), static=True)
    md = mujoco_of(backend)
    if md is None:
        logs = _description_logs(scene)
        for path, arch in logs:
            rec.log(path, arch, static=True)
        return None, [path for path, _ in logs]
    geoms = _Geoms(*md)
    return geoms, geoms.log_static(rec)


def log_carriage(emit, xy_m, backend, scene: Scene | None, geometry) -> None:
    """The carriage pose and the electrode tips, at the current time.

    ``emit(entity, archetype, **fields)`` logs one row (electrolocation.lab.recording's emitter): each
    field is that row's batch, e.g. ``positions=(4, 3)``.
    """
    md = mujoco_of(backend) if geometry is not None else None
    tips = None
    if md is not None:
        geometry.update(md[1])
        geometry.log_bodies(emit)
        tips = geometry.tips_m()
    else:
        emit(CARRIAGE, rr.Transform3D, translation=np.array([[float(xy_m[0]), float(xy_m[1]), 0.0]]))
    if tips is None:
        tips = electrode_tips_m(xy_m, backend, scene)
    # colours, radii and labels of the tips are logged once, static (electrolocation.lab.recording)
    emit(ELECTRODES, rr.Points3D, positions=tips)


# ----------------------------------------------------------------- blueprint

@functools.lru_cache(maxsize=16)
def default_blueprint(scene: Scene | None = None) -> rrb.Blueprint:
    """3-D tank view, top view of belief and path, time series, and the electric image."""
    bounds = None
    if scene is not None:
        ws, pad = scene.workspace, 0.02
        bounds = rrb.VisualBounds2D(x_range=[ws.x_min_m - pad, ws.x_max_m + pad],
                                    y_range=[ws.y_min_m - pad, ws.y_max_m + pad])
    # The image is indexed [x, y]: x across, y up (rows drawn top-down, hence the inversion).
    image_slice = rrb.TensorSliceSelection(width=0, height=rre.TensorDimensionSelection(1, invert=True))
    top = rrb.Spatial2DView(name="Belief and path (top view)", origin="/",
                            contents=[f"+ /{p}" for p in (PARTICLES, ESTIMATE, COVARIANCE, PATH, OPTIONS,
                                                          CHOICE, WORKSPACE, TRUTH)],
                            visual_bounds=bounds)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="Tank", origin=WORLD),
                rrb.TimeSeriesView(name="Readings [V]", origin="sensor"),
                rrb.TimeSeriesView(name="Spread sqrt(trace P) [mm]", origin=SPREAD),
                row_shares=[3, 1, 1]),
            rrb.Vertical(
                top,
                rrb.Horizontal(
                    rrb.TensorView(name="Electric image ave", origin=IMAGE_AVE, slice_selection=image_slice,
                                   scalar_mapping=rrb.TensorScalarMapping(colormap="Grayscale")),
                    rrb.TensorView(name="Electric image var", origin=IMAGE_VAR, slice_selection=image_slice,
                                   scalar_mapping=rrb.TensorScalarMapping(colormap="Viridis"))),
                row_shares=[3, 2]),
            column_shares=[1, 1]),
        collapse_panels=False)


def log_image(rec, image) -> None:
    """The electric image the filter uses, as two static tensors indexed [x_s, y_s]."""
    ave = np.asarray(image.ave_v, np.float32)
    var = np.asarray(image.var_v, np.float32)
    a = float(np.nanmax(np.abs(ave))) if np.any(np.isfinite(ave)) else 0.0
    v = float(np.nanmax(var)) if np.any(np.isfinite(var)) else 0.0
    names = ["x_s", "y_s"]
    rec.log(IMAGE_AVE, rr.Tensor(ave, dim_names=names, value_range=(-(a or 1.0), a or 1.0)), static=True)
    rec.log(IMAGE_VAR, rr.Tensor(var, dim_names=names, value_range=(0.0, v or 1.0)), static=True)
