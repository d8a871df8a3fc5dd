"""The scene's field model ([field] model / image_model): validated, "dipole" bit for bit the code
before the key existed, and named in the metadata of every image, run.json and --json."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from electrolocation.models.scene import SceneError, builtin_scenes, load_scene, parse_scene
from electrolocation.twin.field import FieldModel, field_metadata, object_models
from electrolocation.twin.images import model_image
from tests.helpers import cli

# Readings [V] of main before the field models existed (commit 8108629, every scene then read with
# Eq. 1 and first-order mirrors), with the carriage at XY, and the slope point (signal, d/dx, d/dy)
# at (13, -21) mm: "dipole" must give them bit for bit.
XY = np.array([[0.012, 0.02], [-0.031, 0.007], [0.045, -0.038]])
FROZEN = {
    "large-steel-fresh": ([0.0005366860941641508, -0.0001270689336037114, 3.872015468440719e-05],
                          [-0.000498395261505711, 0.007177394496742085, -0.03657332792915922]),
    "small-delrin-salt": ([-9.06144978694871e-05, 2.95307619616999e-05, -4.454815743625969e-07],
                          [7.972252717622057e-05, -0.006067081638416951, 0.005514068104660958]),
    "capsule-steel-fresh": ([0.001230354343571868, -0.0001655640816142364, -1.3619424676734572e-05],
                            [-0.0027607235615985846, 0.2026735739990359, -0.1578867548227647]),
    "global-six-cylinders": ([0.0019780718973107024, -0.0007494857023427583, -0.0034451900188587925], None),
    "clutter-20-large-delrin-fresh": ([-0.00022929897850405124, 4.597231414815348e-05, -7.148278200623823e-05],
                                      [0.0002110564154486878, -0.004110929282861872, 0.017102850596046236]),
}


def _with_field(text: str, body: str) -> str:
    return text.replace("[tank]", f"[field]\n{body}\n\n[tank]", 1) if "[field]" not in text else \
        text.split("[field]")[0] + f"[field]\n{body}\n" + text.split("[field]")[1].split("\n", 2)[2]


@pytest.mark.parametrize("name", sorted(FROZEN))
def test_dipole_is_the_old_code_bit_for_bit(name):
    sc = load_scene(name)
    if name == "clutter-20-large-delrin-fresh":
        # its tips went from 1 kOhm to 40 Ohm after the pin (a scene change, not the code's): the pin's
        # scene is that one at its old impedance
        sc = replace(sc, electrodes=replace(sc.electrodes, interface_impedance_ohm=1000.0))
    fm = FieldModel(replace(sc, field_model="dipole"))
    readings, slope = FROZEN[name]
    assert fm.carriage_signal_v(XY).tolist() == readings
    if slope is not None:
        assert list(fm.sensor_frame_slope_point(0.013, -0.021)) == slope


def test_dipole_free_space_is_eq1_written_from_the_paper():
    """A second, closed-form check of the dipole mode: chi a^3 E_f . r / r^3 at each sensor."""
    sc = replace(load_scene("large-delrin-fresh"), field_model="dipole", boundary_images=False)
    fm = FieldModel(sc)
    o, c, a = fm.offsets_m, np.array(sc.target.position_m), sc.target.radius_m
    chi = (sc.target.conductivity_s_per_m - fm.sigma_w) / (sc.target.conductivity_s_per_m + 2 * fm.sigma_w)
    for xy in XY:
        car = np.array([*xy, 0.0])
        e = sum(sign * fm.k * (c - (car + o[t])) / np.linalg.norm(c - (car + o[t])) ** 3
                for t, sign in (("emitter_pos", 1), ("emitter_neg", -1)))
        phi = [chi * a ** 3 * e @ (car + o[s] - c) / np.linalg.norm(car + o[s] - c) ** 3 for s in ("sensor_a", "sensor_b")]
        assert fm.carriage_signal_v(xy[None])[0] == pytest.approx(phi[0] - phi[1], rel=1e-12)


def test_a_file_that_does_not_say_is_dipole_and_a_bad_value_is_one_line():
    text = Path(load_scene("large-steel-fresh").source).read_text(encoding="utf-8")
    bare = "\n".join(line for line in text.splitlines() if not line.startswith(("[field]", "model =", "image_model =")))
    assert parse_scene(bare, source="old.toml").field_model == "dipole"
    with pytest.raises(SceneError) as exc:
        parse_scene(_with_field(bare, 'model = "multipole"'), source="bad.toml")
    assert str(exc.value) == "bad.toml: [field.model] expected one of ['dipole', 'exact'], got 'multipole'"
    with pytest.raises(SceneError, match=r"bad.toml: \[field.image_model\]"):
        parse_scene(_with_field(bare, 'image_model = "eq1"'), source="bad.toml")
    with pytest.raises(SceneError, match=r"bad.toml: \[field.solver\] unknown key"):
        parse_scene(_with_field(bare, 'solver = "bem"'), source="bad.toml")


def test_every_built_in_scene_says_exact():
    for name, path in builtin_scenes().items():
        assert load_scene(name).field_model == "exact", name
        assert "[field]" in Path(path).read_text(), name


def test_metadata_names_each_objects_model():
    sc = load_scene("clutter-20-large-delrin-fresh")
    meta = field_metadata(sc)
    assert meta["model"] == "exact" and meta["image_model"] == "exact"
    assert meta["target"] == "target: sphere-series"
    models = object_models(sc)
    assert sum(meta["objects"].values()) == len(sc.objects)
    assert meta["objects"].get("ellipsoid-dipole", 0) == sum(o.shape == "ellipsoid" for o in sc.objects)
    assert models.count("sphere-series") == sum(o.shape == "sphere" for o in sc.objects)
    assert field_metadata(replace(sc, field_model="dipole"))["objects"].get("sphere-series") is None
    assert "first-order" in field_metadata(load_scene("capsule-steel-fresh"))["reflections"]


def test_an_exact_twin_with_an_eq1_model_image(tmp_path):
    """[field] image_model = "dipole": the twin reads the exact series, the estimator's model image
    is Eq. 1's, and the image says so in its metadata (saved and read back)."""
    exact = load_scene("small-steel-fresh")
    text = _with_field(Path(exact.source).read_text(encoding="utf-8"), 'model = "exact"\nimage_model = "dipole"')
    mixed = parse_scene(text, source="mixed.toml")
    assert (mixed.field_model, mixed.image_model) == ("exact", "dipole")
    img = model_image(mixed)
    eq1 = model_image(exact.with_field("dipole"))
    assert np.array_equal(img.ave_v, eq1.ave_v)
    assert not np.array_equal(img.ave_v, model_image(exact).ave_v)
    twin = FieldModel(mixed).sensor_frame_signal_v(np.array([[0.01, 0.012]]))
    assert twin == FieldModel(exact).sensor_frame_signal_v(np.array([[0.01, 0.012]]))
    path = img.save(tmp_path / "img.npz")
    from electrolocation.twin.images import load_image
    meta = json.loads(load_image(path).meta_json)
    assert meta["field"]["model"] == "dipole" and meta["field"]["twin_model"] == "exact"
    # the off-grid model of the loaded image is Eq. 1's too (rebuilt from the image's scene text)
    back = load_image(path)
    assert back.off_grid_model(np.array([[0.0111, 0.0123]]))[0] == eq1.off_grid_model(np.array([[0.0111, 0.0123]]))[0]


def test_reading_json_names_the_field(capsys):
    code, out, err = cli(capsys, "reading", "large-steel-fresh", "--at", "30,-22", "--noise-free", "--json", "--ideal")
    assert code == 0, err
    d = json.loads(out)
    assert d["field"]["model"] == "exact" and d["field"]["target"] == "target: sphere-series"


def test_a_recording_names_the_twins_field_and_an_old_run_folder_resumes(tmp_path):
    from electrolocation.lab.backends import survey
    from electrolocation.lab.experiments import TrialLog
    scene = load_scene("small-delrin-fresh").as_ideal()
    img = survey("model", scene, np.random.default_rng(0), n_readings=2)
    meta = json.loads(img.meta_json)
    assert meta["made_by"] == "recorded on the model backend" and meta["field"]["model"] == "exact"
    # a run folder written before run.json named the field resumes; a changed field is refused
    old = {"table": "table1", "scenes": {"x": "text"}}
    TrialLog(tmp_path, resume=False, manifest=old)._lock.close()
    TrialLog(tmp_path, resume=True, manifest={**old, "field": {"x": field_metadata(scene)}})._lock.close()
    assert json.loads((tmp_path / "run.json").read_text())["field"]["x"]["model"] == "exact"
    from electrolocation.estimator.backend import UsageError
    with pytest.raises(UsageError, match="field"):
        TrialLog(tmp_path, resume=True, manifest={**old, "field": {"x": field_metadata(scene.with_field("dipole"))}})
