"""Assemble a scene's MuJoCo model with ``mujoco.MjSpec``: gantry + tank + objects.

The mechanism (``models/gantry.xml``) is the base spec, so its elements keep their
own names (joints ``x``/``y``, actuators ``x_motor``/``y_motor``, electrode sites
``emitter_pos``, ``emitter_neg``, ``sensor_a``, ``sensor_b``, sensors
``field_signal``/``field_output``). The tank (``models/tank.xml``) is attached
with the prefix ``tank/``. Each scene object becomes a static body named
``object/<name>`` (:func:`object_body_name`) at the object's centre (a vertical
cylinder's at mid-depth), with a geom of the same name: sphere, full-depth
cylinder, ellipsoid, or the mesh target's STL loaded with trimesh (a mesh asset
``object/<name>`` about its centre of mass). Every object but a cylinder stands on
a stand ``object/<name>/stand`` from the floor to its underside (visual only:
paper V-B, the stand's own signature was negligible). Lights and
cameras are added here, in the scene, not in the parts.

Objects of a group (a scene's ``[[clutter]]`` table, electrolocation.models.clutter) are built for
numbers: all the geoms of a group hang from one static body ``clutter/<group>`` (each geom still
named ``object/<name>``, its world position the object's centre), share two materials
(``clutter/<group>/conductor``, ``.../insulator``) and have no stands. One body per object costs
MuJoCo about 0.25 us per body at every step (10,000 bodies: 2.6 ms a step, a sense-move cycle
below real time) and MjSpec's add_body slows down quadratically once a child spec is attached;
a static body of 10,000 geoms costs nothing per step (sleeping is on) and builds in about a
second (bench/bench_twin.py). :func:`object_position_ids` says where each object's centre is
found in ``MjData``.

The electrode sites and pipettes are refitted to ``scene.electrodes`` (spacing,
depth, wire), and the water and glass to ``scene.tank_size_m`` and
``scene.water_depth_m``. Nothing collides (contacts are off in gantry.xml);
every geom is visual.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np

from electrolocation.models.scene import MATERIALS_S_PER_M, Scene, SceneObject, mesh_ellipsoid, models_dir
from electrolocation.twin.electronics import Electronics
from electrolocation.twin.field import FieldModel

ELECTRODE_SITES = ("emitter_pos", "emitter_neg", "sensor_a", "sensor_b")
CARRIAGE_SITE = "carriage_centre"
SLIDE_JOINTS = ("x", "y")
MOTORS = ("x_motor", "y_motor")
FIELD_SENSOR = "field_signal"
OUTPUT_SENSOR = "field_output"
OBJECT_PREFIX = "object/"
GROUP_PREFIX = "clutter/"       # the static body of a group of objects: clutter/<group>
TANK_PREFIX = "tank/"
STAND_RADIUS_M = 0.003          # 6 mm acrylic rod; our choice (paper V-B: "a small stand")

# Display colours by conductivity relative to the water: conductors grey, insulators white.
_CONDUCTOR_RGBA = (0.62, 0.64, 0.68, 1.0)
_INSULATOR_RGBA = (0.95, 0.93, 0.88, 1.0)
_STAND_RGBA = (0.85, 0.9, 0.95, 0.35)


def gantry_path() -> Path:
    return models_dir() / "gantry.xml"


def tank_path() -> Path:
    return models_dir() / "tank.xml"


def object_body_name(name: str) -> str:
    """The body (and geom) name of scene object ``name``."""
    return OBJECT_PREFIX + name


def _world_z(body: mujoco.MjsBody) -> float:
    """Height of a body's frame in the world, summing its parents' offsets (no rotations here)."""
    z = 0.0
    while body is not None and body.name != "world":
        if np.any(body.quat != np.array([1.0, 0.0, 0.0, 0.0])):
            raise ValueError(f"gantry.xml: body {body.name!r} is rotated; the refit assumes none")
        z += float(body.pos[2])
        body = body.parent
    return z


def _fit_electrodes(spec: mujoco.MjSpec, scene: Scene) -> None:
    el = scene.electrodes
    carriage = spec.body("carriage")
    if carriage is None:
        raise ValueError(f"{gantry_path()}: no body 'carriage'")
    zc = _world_z(carriage)
    offsets = el.offsets_m()
    spec.site(CARRIAGE_SITE).pos = [0.0, 0.0, -zc]
    for name in ELECTRODE_SITES:
        site = spec.site(name)
        if site is None:
            raise ValueError(f"{gantry_path()}: no site {name!r}")
        tip = offsets[name] - np.array([0.0, 0.0, zc])      # in the carriage frame
        site.pos = tip
        collar = tip + np.array([0.0, 0.0, el.exposed_length_m])
        spec.geom(f"pipette_{name}").fromto = [tip[0], tip[1], 0.0, *collar]
        wire = spec.geom(f"wire_{name}")
        wire.fromto = [*collar, *tip]
        wire.size = [el.wire_diameter_m / 2, 0.0, 0.0]


def _fit_tank(spec: mujoco.MjSpec, scene: Scene) -> None:
    """Water and glass to the scene's tank size and depth (glass thickness from tank.xml)."""
    hx, hy = scene.tank_size_m[0] / 2, scene.tank_size_m[1] / 2
    depth = scene.water_depth_m
    g = lambda n: spec.geom(TANK_PREFIX + n)  # noqa: E731
    floor = g("floor")
    t = 2.0 * float(floor.size[2])
    wall = g("wall_x_pos")
    top = float(wall.pos[2] + wall.size[2])              # wall top height stays as in tank.xml
    bottom = -depth - t
    hz, cz = (top - bottom) / 2, (top + bottom) / 2
    g("water").size = [hx, hy, depth / 2]
    g("water").pos = [0.0, 0.0, -depth / 2]
    floor.size = [hx + t, hy + t, t / 2]
    floor.pos = [0.0, 0.0, -depth - t / 2]
    for s in (1.0, -1.0):
        gx = g("wall_x_pos" if s > 0 else "wall_x_neg")
        gx.size, gx.pos = [t / 2, hy + t, hz], [s * (hx + t / 2), 0.0, cz]
        gy = g("wall_y_pos" if s > 0 else "wall_y_neg")
        gy.size, gy.pos = [hx, t / 2, hz], [0.0, s * (hy + t / 2), cz]


def _check_slides(spec: mujoco.MjSpec, scene: Scene) -> None:
    """The slides must reach the scene's workspace and survey box."""
    need = [scene.workspace, scene.survey_box]
    for axis, jname in enumerate(SLIDE_JOINTS):
        lo, hi = spec.joint(jname).range
        for box in need:
            blo = box.x_min_m if axis == 0 else box.y_min_m
            bhi = box.x_max_m if axis == 0 else box.y_max_m
            if blo < lo - 1e-9 or bhi > hi + 1e-9:
                raise ValueError(
                    f"{scene.source}: scene {scene.name!r} needs the {jname} slide over "
                    f"[{blo*1e3:g}, {bhi*1e3:g}] mm but gantry.xml travels [{lo*1e3:g}, {hi*1e3:g}] mm")


def _mesh_vertices_principal(obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
    """A mesh target's STL, loaded with trimesh, in its principal frame [m]: (vertices, faces).

    The scene keeps the inertia-equivalent ellipsoid (``electrolocation.models.scene.mesh_ellipsoid``):
    ``rotation`` maps its principal axes to the tank frame and ``position_m`` is the
    centre of mass, so the vertices are re-expressed about the centre of mass along
    the same principal axes.
    """
    import trimesh


    mesh = trimesh.load(obj.mesh_file, force="mesh")
    mesh.apply_scale(obj.mesh_scale)
    _, axes = mesh_ellipsoid(obj.mesh_file, scale_m=obj.mesh_scale)
    verts = (np.asarray(mesh.vertices, float) - np.asarray(mesh.center_mass, float)) @ axes
    return verts, np.asarray(mesh.faces, dtype=np.int32)


def _add_stand(body: mujoco.MjsBody, spec: mujoco.MjSpec, name: str, bottom_rel_m: float,
               floor_rel_m: float) -> None:
    """A vertical stand from the floor up to the object's underside (body-relative heights)."""
    if floor_rel_m < bottom_rel_m:
        body.add_geom(name=name + "/stand", default=spec.find_default("object"),
                      type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[STAND_RADIUS_M, 0.0, 0.0],
                      fromto=[0.0, 0.0, floor_rel_m, 0.0, 0.0, bottom_rel_m], rgba=list(_STAND_RGBA))


def _add_grouped(spec: mujoco.MjSpec, scene: Scene, obj: SceneObject, bodies: dict) -> None:
    """A grouped object: a geom on its group's static body, shared materials, no stand."""
    body = bodies.get(obj.group)
    if body is None:
        body = bodies[obj.group] = spec.worldbody.add_body(name=GROUP_PREFIX + obj.group)
        for kind, rgba in (("conductor", _CONDUCTOR_RGBA), ("insulator", _INSULATOR_RGBA)):
            mat = spec.add_material(name=f"{GROUP_PREFIX}{obj.group}/{kind}", rgba=rgba)
            if kind == "conductor":
                mat.specular, mat.shininess = 0.8, 0.8
    kind = "conductor" if obj.conductivity_s_per_m > scene.water_conductivity_s_per_m else "insulator"
    common = dict(name=object_body_name(obj.name), default=spec.find_default("object"),
                  material=f"{GROUP_PREFIX}{obj.group}/{kind}")
    x, y, z = obj.position_m
    if obj.shape == "cylinder":
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[obj.radius_m, scene.water_depth_m / 2, 0.0],
                      pos=[x, y, -scene.water_depth_m / 2], **common)
    elif obj.shape == "sphere":
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[obj.radius_m, 0.0, 0.0], pos=[x, y, z], **common)
    elif obj.shape == "ellipsoid":
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, obj.rotation_matrix.ravel())
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=list(obj.semi_axes_m), pos=[x, y, z], quat=quat,
                      **common)
    else:
        raise ValueError(f"object {obj.name!r}: a {obj.shape} cannot be in a group (group {obj.group!r})")


def object_position_ids(model: mujoco.MjModel, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Where each scene object's centre is in MjData: (ids (K,), is_geom (K,) bool).

    An ungrouped object's centre is its body's ``xpos[id]``; a grouped one's its geom's
    ``geom_xpos[id]``. An id of -1 means the model lacks the object.
    """
    is_geom = np.array([o.group is not None for o in scene.objects], dtype=bool)
    kinds = (mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM)
    ids = np.array([mujoco.mj_name2id(model, kinds[int(g)], object_body_name(o.name))
                    for o, g in zip(scene.objects, is_geom)], dtype=int)
    return ids, is_geom


def object_centres(data: mujoco.MjData, ids: np.ndarray, is_geom: np.ndarray) -> np.ndarray:
    """(K, 3) object centres [m] in ``data`` (see :func:`object_position_ids`)."""
    if not is_geom.any():
        return data.xpos[ids]
    if is_geom.all():
        return data.geom_xpos[ids]
    out = np.empty((len(ids), 3))
    out[~is_geom] = data.xpos[ids[~is_geom]]
    out[is_geom] = data.geom_xpos[ids[is_geom]]
    return out


def _add_object(spec: mujoco.MjSpec, scene: Scene, obj: SceneObject) -> None:
    name = object_body_name(obj.name)
    conductor = obj.conductivity_s_per_m > scene.water_conductivity_s_per_m
    mat = spec.add_material(name=name, rgba=_CONDUCTOR_RGBA if conductor else _INSULATOR_RGBA)
    if conductor:
        mat.specular, mat.shininess = 0.8, 0.8
    x, y, z = obj.position_m
    depth = scene.water_depth_m
    dflt = spec.find_default("object")
    if obj.shape == "cylinder":
        body = spec.worldbody.add_body(name=name, pos=[x, y, -depth / 2])
        body.add_geom(name=name, default=dflt, type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      size=[obj.radius_m, depth / 2, 0.0], material=name)
        return
    rot = obj.rotation_matrix
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.ravel())
    body = spec.worldbody.add_body(name=name, pos=[x, y, z])
    if obj.shape == "sphere":
        body.add_geom(name=name, default=dflt, type=mujoco.mjtGeom.mjGEOM_SPHERE,
                      size=[obj.radius_m, 0.0, 0.0], material=name)
        bottom = -obj.radius_m
    elif obj.shape == "ellipsoid":
        body.add_geom(name=name, default=dflt, type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, quat=quat,
                      size=list(obj.semi_axes_m), material=name)
        bottom = -float(np.sqrt(np.sum((rot[2] * np.asarray(obj.semi_axes_m)) ** 2)))
    elif obj.shape == "mesh":
        verts, faces = _mesh_vertices_principal(obj)
        spec.add_mesh(name=name, uservert=verts.ravel().tolist(), userface=faces.ravel().tolist())
        body.add_geom(name=name, default=dflt, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name,
                      quat=quat, material=name)
        bottom = float(np.min((verts @ rot.T)[:, 2]))
    else:  # pragma: no cover - SceneObject checks its shape
        raise ValueError(f"object {obj.name!r}: cannot build shape {obj.shape!r}")
    _add_stand(body, spec, name, bottom, -depth - z)


def _add_scene_dressing(spec: mujoco.MjSpec, scene: Scene) -> None:
    spec.visual.global_.offwidth = 1920
    spec.visual.global_.offheight = 1080
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.worldbody.add_light(name="key_light", pos=[0.4, -0.6, 1.4], dir=[-0.25, 0.4, -1.0],
                             castshadow=False)
    spec.worldbody.add_light(name="fill_light", pos=[-0.6, 0.5, 1.2], dir=[0.4, -0.3, -1.0],
                             castshadow=False, diffuse=[0.4, 0.4, 0.4])
    spec.worldbody.add_camera(name="overview", pos=[0.0, -1.05, 0.75], xyaxes=[1, 0, 0, 0, 0.58, 0.81])
    spec.worldbody.add_camera(name="closeup", pos=[0.28, -0.42, 0.30],
                              xyaxes=[0.8321, 0.5547, 0.0, -0.3221, 0.4831, 0.8142])
    cx, cy, z = top_camera_pose(scene)
    spec.worldbody.add_camera(name="top", pos=[cx, cy, z], xyaxes=[1, 0, 0, 0, 1, 0])


TOP_FOVY_DEG = 45.0          # MuJoCo's default camera field of view (vertical)


def top_camera_pose(scene: Scene) -> tuple[float, float, float]:
    """Where the "top" camera looks straight down from: over the workspace's centre, high enough
    that its field of view holds the workspace, the carriage's reach (its 45 mm breadboard) and
    every object, with a margin, and no more: the whole 750 mm tank makes a 12 mm cylinder a
    dot of a few pixels. At most the whole tank."""
    ws = scene.workspace
    cx, cy = (ws.x_min_m + ws.x_max_m) / 2, (ws.y_min_m + ws.y_max_m) / 2
    reach = 0.045 + 0.02
    half = max(ws.x_max_m - cx, ws.y_max_m - cy) + reach
    for o in scene.objects:
        x, y = o.position_m[0] - cx, o.position_m[1] - cy
        half = max(half, abs(x) + o.radius_m + 0.02, abs(y) + o.radius_m + 0.02)
    half = min(half, max(scene.tank_size_m) / 2 + 0.05)
    # the field of view's half-height at the water surface, plus the objects' depth below it
    return float(cx), float(cy), float(half / np.tan(np.radians(TOP_FOVY_DEG / 2)))


def build_spec(scene: Scene, *, sensor_plugin: bool = False, field=None, electronics=None,
               rig=None) -> mujoco.MjSpec:
    """The scene's MjSpec: gantry (unprefixed), tank (``tank/``), objects (``object/<name>``).

    ``sensor_plugin``: the field sensors ``field_signal``/``field_output`` are the engine plugin's
    (:mod:`electrolocation.twin.plugin`, which must be loaded), configured inside the model from
    ``field`` (a FieldModel), ``electronics`` (default: the scene's) and ``rig`` (a RigState, whose
    imperfections the sensor then reads with); otherwise they are user
    sensors that :mod:`electrolocation.twin.sim`'s Python callback fills."""
    spec = mujoco.MjSpec.from_file(str(gantry_path()))
    spec.modelname = f"electrolocation_{scene.name}"
    _check_slides(spec, scene)
    _fit_electrodes(spec, scene)
    obj_default = spec.add_default("object", spec.default)
    obj_default.geom.contype = 0
    obj_default.geom.conaffinity = 0
    obj_default.geom.density = 0
    obj_default.geom.group = 1
    # the objects go in before the tank is attached: after an attach, each add_body takes longer
    # the more bodies there are (4,000 bodies: 0.6 s instead of 0.06 s; mujoco 4.1)
    groups: dict = {}
    for obj in scene.objects:
        if obj.group is None:
            _add_object(spec, scene, obj)
        else:
            _add_grouped(spec, scene, obj, groups)
    tank = mujoco.MjSpec.from_file(str(tank_path()))
    spec.attach(tank, prefix=TANK_PREFIX, frame=spec.worldbody.add_frame(name="tank_mount"))
    _fit_tank(spec, scene)
    _add_scene_dressing(spec, scene)
    if sensor_plugin:
        from electrolocation.twin import plugin

        plugin.configure_spec(spec, scene, field if field is not None else FieldModel(scene),
                              electronics if electronics is not None else
                              Electronics(scene.amplifier, scene.electrodes.drive_hz),
                              signal_sensor=FIELD_SENSOR, output_sensor=OUTPUT_SENSOR, rig=rig)
    return spec


def compile_spec(spec: mujoco.MjSpec) -> mujoco.MjModel:
    """``spec.compile()`` with any Python sensor callback lifted meanwhile.

    The compiler runs a forward pass on a model that has no Python object yet; a
    Python sensor callback (electrolocation.twin.sim's dispatcher) cannot be called on it and the
    compile fails with "Python exception raised".
    """
    callback = mujoco.get_mjcb_sensor()
    mujoco.set_mjcb_sensor(None)
    try:
        return spec.compile()
    finally:
        mujoco.set_mjcb_sensor(callback)


def build_model(scene: Scene, **spec_options) -> mujoco.MjModel:
    """Compile the scene (``spec_options`` as :func:`build_spec`'s). Raises ValueError naming the
    scene if MuJoCo refuses it."""
    spec = build_spec(scene, **spec_options)
    try:
        return compile_spec(spec)
    except ValueError as exc:
        raise ValueError(f"{scene.source}: scene {scene.name!r} does not compile: {exc}") from None


def crowded_scene(base: Scene, n_objects: int = 200, *, pitch_m: float = 0.022) -> Scene:
    """``base`` with ``n_objects`` small objects on a square lattice (for benchmarks).

    Alternating 6 mm steel spheres (centres 10 mm under the electrode tips) and 8 mm
    Delrin vertical cylinders, ``pitch_m`` apart, centred on the tank; the lattice
    must fit within the tank with the object radii.
    """

    n_side = math.ceil(math.sqrt(n_objects))
    half = (n_side - 1) * pitch_m / 2
    if half + 0.01 > min(base.tank_size_m) / 2:
        raise ValueError(f"crowded_scene: {n_objects} objects at {pitch_m*1e3:g} mm do not fit the tank")
    z_sphere = -base.electrodes.depth_m - 0.010
    objs = []
    for i in range(n_objects):
        ix, iy = divmod(i, n_side)
        x, y = -half + ix * pitch_m, -half + iy * pitch_m
        if i % 2 == 0:
            objs.append(SceneObject(name=f"sphere_{i:03d}", shape="sphere", position_m=(x, y, z_sphere),
                                    radius_m=0.003, conductivity_s_per_m=MATERIALS_S_PER_M["440C"],
                                    material="440C"))
        else:
            objs.append(SceneObject(name=f"cylinder_{i:03d}", shape="cylinder",
                                    position_m=(x, y, -base.water_depth_m / 2), radius_m=0.004,
                                    conductivity_s_per_m=MATERIALS_S_PER_M["delrin"], material="delrin"))
    return replace(base, name=f"{base.name}-crowded-{n_objects}", objects=tuple(objs),
                   description=f"{n_objects} generated objects on a {pitch_m*1e3:g} mm lattice (benchmark)",
                   clutter=(), source=f"crowded_scene({base.name!r}, {n_objects})")
