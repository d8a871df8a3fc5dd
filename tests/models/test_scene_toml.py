"""A scene written back to TOML (Scene.to_toml) and one setting changed (Scene.replace).

The round trip ``parse_scene(scene.to_toml()) == scene`` is checked for every built-in scene and
for synthetic scenes with every option of the file set (every table, every key, every object
shape, both interface kinds, clutter of both kinds). The independent reference for
``Scene.replace`` is the loader itself: the scene file edited by hand and read again.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest

from electrolocation.models.schema import LISTS, SETTINGS
from electrolocation.models.scene import (IMPERFECTION_KEYS, SceneError, builtin_scenes, load_scene, models_dir,
                                          parse_scene)

HEAD = """
[scene]
name = "every-option"
description = "a \\"quoted\\" description, with a backslash \\\\ in it"
task = "{task}"

[water]
conductivity_us_per_cm = 163.7
depth_mm = 171.3

[field]
model = "exact"
image_model = "dipole"
shapes = "bem"
spheres = "bem"

[tank]
size_mm = [701.5, 688.25]
boundary_images = true

[electrodes]
emitter_spacing_mm = 49.3
sensor_spacing_mm = 52.7
depth_mm = 47.1
wire_diameter_mm = 0.41
exposed_length_mm = 2.3
interface_impedance_ohm = 37.5
drive_v_rms = 1.7
drive_hz = 1234.5

[amplifier]
gain = 61234.5
input_noise_uv = 0.33
output_noise_mv = 401.7
rail_v = 9.5
lowpass_tau_ms = 11.3

[imperfections]
enabled = true
{imperfections}

[workspace]
x_mm = [-61.3, 59.7]
y_mm = [-58.1, 62.9]

[start]
x_mm = [-41.1, 39.3]
y_mm = [-37.7, 43.3]

[image]
half_width_mm = 41.5
step_mm = 3.7
"""

OBJECTS = """
[[objects]]
name = "target"
shape = "sphere"
material = "440C"
diameter_mm = 12.71
position_mm = [1.3, -2.7, -62.37]
interface = "double-layer"
double_layer_uf_per_cm2 = 27.3
charge_transfer_ohm_cm2 = 91234.5

[[objects]]
name = "plain"
shape = "sphere"
conductivity_us_per_cm = 0.37
diameter_mm = 9.9
position_mm = [120.1, 80.3, -101.7]
group = "hand-placed"

[[objects]]
name = "column"
shape = "cylinder"
material = "pvc"
diameter_mm = 21.3
position_mm = [-150.7, 140.3]

[[objects]]
name = "egg"
shape = "ellipsoid"
material = "aluminium"
semi_axes_mm = [12.3, 7.1, 5.9]
euler_deg = [13.7, -41.3, 122.9]
position_mm = [150.3, -120.7, -110.1]

[[objects]]
name = "capsule"
shape = "mesh"
mesh = "assets/capsule_30x12mm.stl"
mesh_unit_mm = 1.1
euler_deg = [0, 90, 33.3]
conductivity_us_per_cm = 1234567.8
position_mm = [-120.3, -130.9, -100.3]
"""

CLUTTER = """
[[clutter]]
name = "stones"
count = 25
seed = 7
x_mm = [-300, -200]
y_mm = [200, 300]
depth_mm = [130, 165]
diameter_mm = [4, 9]
shapes = ["sphere", "ellipsoid", "cylinder"]
shape_weights = [2, 3, 1]
aspect = [0.4, 0.8]
materials = ["glass", "graphite"]
material_weights = [3, 1]
min_separation_mm = 1.5

[[clutter]]
count = 12
seed = 3
x_mm = [200, 300]
y_mm = [-300, -200]
depth_mm = [120, 160]
diameter_mm = [5, 5]
conductivity_us_per_cm = [0.1, 50]
"""

# every [imperfections] key off its default (odd values: none has a short exact file number by accident)
IMPERFECTIONS = "\n".join(f"{k} = {0.37 + 0.11 * i!r}" for i, k in enumerate(IMPERFECTION_KEYS))


def synthetic(task: str = "target", *, clutter: bool = True, exact: bool = True) -> str:
    text = HEAD.format(task=task, imperfections=IMPERFECTIONS) + OBJECTS + (CLUTTER if clutter else "")
    if not exact:          # the dipole model: shapes / spheres / the double layer are the exact model's
        text = text.replace('model = "exact"\nimage_model = "dipole"\nshapes = "bem"\nspheres = "bem"',
                            'model = "dipole"\nimage_model = "exact"')
        text = text.replace('interface = "double-layer"\ndouble_layer_uf_per_cm2 = 27.3\n'
                            'charge_transfer_ohm_cm2 = 91234.5\n', "")
    return text


def assert_round_trip(scene):
    text = scene.to_toml()
    again = parse_scene(text, source=scene.source)
    differs = [f.name for f in dataclasses.fields(scene) if getattr(again, f.name) != getattr(scene, f.name)]
    assert again == scene, f"{scene.name}: {differs} differ after the round trip"
    assert again.to_toml() == text                 # and the writer is a function of the scene
    return text


@pytest.mark.parametrize("name", sorted(builtin_scenes()))
def test_every_builtin_scene_round_trips_exactly(name):
    scene = load_scene(name)
    text = assert_round_trip(scene)
    assert "[[objects]]" in text and "#" not in text.split("\n", 1)[1]      # comments are not kept


@pytest.mark.parametrize("task,clutter,exact", [("target", True, True), ("map", True, False),
                                                ("target", False, False)])
def test_a_scene_with_every_option_round_trips_exactly(task, clutter, exact):
    scene = parse_scene(synthetic(task, clutter=clutter, exact=exact), source="every-option.toml")
    assert {o.shape for o in scene.objects} >= {"sphere", "cylinder", "ellipsoid", "mesh"}
    if clutter:
        assert len(scene.objects) == 5 + 25 + 12 and len(scene.clutter) == 2
    if exact:
        assert scene.objects[0].double_layer_f_per_m2 is not None and scene.field_shapes == "bem"
    assert all(getattr(scene.imperfections, f) != getattr(type(scene.imperfections)(), f)
               for f, _ in IMPERFECTION_KEYS.values())
    text = assert_round_trip(scene)
    raw = tomllib.loads(text)
    # every table the file had is written, and only the scene file's keys
    assert set(raw) == set(tomllib.loads(synthetic(task, clutter=clutter, exact=exact)))
    capsule = next(o for o in raw["objects"] if o["name"] == "capsule")
    assert capsule["mesh"] == "assets/capsule_30x12mm.stl"        # the asset's path, relative to models/


def test_the_written_numbers_are_the_files_where_the_file_gave_them():
    """The shortest decimal that reads back exactly: for a file's own numbers, the file's numbers."""
    raw = tomllib.loads(parse_scene(synthetic(), source="x.toml").to_toml())
    assert raw["water"] == {"conductivity_us_per_cm": 163.7, "depth_mm": 171.3}
    assert raw["amplifier"]["input_noise_uv"] == 0.33 and raw["image"]["step_mm"] == 3.7
    target = raw["objects"][0]
    assert target["diameter_mm"] == 12.71 and target["position_mm"] == [1.3, -2.7, -62.37]
    assert target["double_layer_uf_per_cm2"] == 27.3
    assert raw["clutter"][1]["name"] == "clutter1" and raw["clutter"][1]["shapes"] == ["sphere"]


def test_an_image_written_before_with_its_source_text_still_loads(tmp_path):
    """An .npz whose metadata is a scene file's own text (comments and all) loads, with its model."""
    from electrolocation.twin.images import load_image, model_image
    scene = load_scene("small-steel-fresh")
    old = dataclasses.replace(model_image(scene), scene_text=Path(scene.source).read_text(encoding="utf-8"))
    old.save(tmp_path / "old.npz")
    back = load_image(tmp_path / "old.npz", off_grid="model")
    assert "# " in back.scene_text and parse_scene(back.scene_text) == dataclasses.replace(scene, source="<string>")
    assert np.allclose(back.lookup(np.array([[0.05, 0.05]]))[0], model_image(scene).lookup(np.array([[0.05, 0.05]]))[0])


# --------------------------------------------------------------------------- Scene.replace

def _file_with(name: str, table: str, key: str, value) -> str:
    """The built-in file with ``table.key`` set by hand: the independent reference."""
    from electrolocation.models.scene_toml import toml_value
    lines, out, inside, done = Path(load_scene(name).source).read_text(encoding="utf-8").splitlines(), [], False, False
    for line in lines:
        head = line.split("#")[0].strip()
        if head.startswith("["):
            if inside and not done:
                out.append(f"{key} = {toml_value(value)}")
                done = True
            inside = head == f"[{table}]"
        if inside and head.split("=")[0].strip() == key:
            line, done = f"{key} = {toml_value(value)}", True
        out.append(line)
    if not done:
        out += ([] if any(line.split("#")[0].strip() == f"[{table}]" for line in lines) else [f"[{table}]"]) + \
               [f"{key} = {toml_value(value)}"]
    return "\n".join(out) + "\n"


@pytest.mark.parametrize("key,value", [("amplifier.gain", 1e5), ("amplifier.input_noise_uv", 0.7),
                                       ("water.conductivity_us_per_cm", 500), ("electrodes.depth_mm", 45.5),
                                       ("imperfections.backlash_mm", 0.12), ("imperfections.enabled", False),
                                       ("field.model", "dipole"), ("image.step_mm", 2),
                                       ("workspace.x_mm", [-58, 57.5]), ("tank.size_mm", [700, 720]),
                                       ("scene.description", "changed")])
def test_replace_is_the_file_edited_by_hand(key, value):
    scene = load_scene("large-delrin-fresh")
    table, name = key.split(".")
    want = parse_scene(_file_with("large-delrin-fresh", table, name, value), source=scene.source)
    got = scene.replace(key, value)
    assert got == want
    assert_round_trip(got)


def test_replace_names_a_bad_key_or_value():
    scene = load_scene("small-steel-fresh")
    with pytest.raises(SceneError, match=r"\[amplifier\.gian\] not a setting"):
        scene.replace("amplifier.gian", 1e5)
    with pytest.raises(SceneError, match=r"\[amplifier\.gain\] .*must be > 0"):
        scene.replace("amplifier.gain", -1.0)
    with pytest.raises(SceneError, match=r"\[amplifier\.gain\] expected a finite number"):
        scene.replace("amplifier.gain", "high")
    with pytest.raises(SceneError, match=r"\[workspace\.x_mm\] expected a list of 2 numbers"):
        scene.replace("workspace.x_mm", 5)
    with pytest.raises(SceneError, match=r"\[field\.model\] .*expected one of"):
        scene.replace("field.model", "multipole")
    assert {*SETTINGS, *LISTS} >= {f"imperfections.{k}" for k in IMPERFECTION_KEYS}


def test_with_amplifier_is_replace_of_the_gain():
    scene = load_scene("small-steel-fresh")
    assert scene.with_amplifier(gain=1e5) == scene.replace("amplifier.gain", 1e5)


def test_objects_changed_without_their_clutter_tables_are_refused_by_the_writer():
    scene = load_scene("clutter-20-large-delrin-fresh")
    with pytest.raises(ValueError, match="clutter"):
        dataclasses.replace(scene, objects=scene.objects[:3]).to_toml()
    alone = dataclasses.replace(scene, objects=scene.objects[:3], clutter=())
    assert_round_trip(alone)


def test_models_dir_holds_the_mesh_asset():
    assert (models_dir() / "assets" / "capsule_30x12mm.stl").is_file()


# --------------------------------------------------------------------------- the house

ROOT = Path(__file__).resolve().parents[2]
LAZY = ("scipy", "trimesh")        # the documented lazy loads: heavy, and needed by few scenes' loads


def test_models_and_twin_images_import_at_the_top_and_stay_short():
    import ast
    bad = []
    for path in [*sorted((ROOT / "models").rglob("*.py")), ROOT / "twin" / "images.py"]:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(fn):
                    if isinstance(node, ast.Import | ast.ImportFrom):
                        names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                        if not all(n.split(".")[0] in LAZY for n in names):
                            bad.append(f"{path.relative_to(ROOT)}:{node.lineno}")
        n_lines = len(path.read_text(encoding="utf-8").splitlines())
        if n_lines > 500:
            bad.append(f"{path.relative_to(ROOT)}: {n_lines} lines")
    assert bad == []


def test_replace_of_the_field_model_is_the_loaders():
    """The exact model's keys (shapes, spheres) go with it, as the loader has them."""
    dipole = parse_scene(synthetic(clutter=False, exact=False), source="x.toml")
    exact = dipole.replace("field.model", "exact")
    assert exact.image_field_model is None          # image_model = model: not said, as the loader has it
    bem = exact.replace("field.shapes", "bem")
    assert bem.field_shapes == "bem"
    back = bem.replace("field.model", "dipole")
    assert (back.field_model, back.field_shapes, back.field_spheres) == ("dipole", "dipole", "series")
    for s in (exact, bem, back):
        assert_round_trip(s)
    with pytest.raises(SceneError, match=r"\[field\.shapes\] .*needs model"):
        back.replace("field.shapes", "bem")
    with pytest.raises(SceneError, match=r"\[field\.model\] an object has a double layer"):
        parse_scene(synthetic(), source="x.toml").replace("field.model", "dipole")
