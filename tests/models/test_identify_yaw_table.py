"""[identify] yaw = true (models/loader.py, scene_data.Identify, scene_toml): the two unknown capsule
scenes load with their yaw kept, write back and read the same, and every wrong table is refused in
one line naming the file and the key."""

import numpy as np
import pytest

from electrolocation.models.loader import target_yaw_rad
from electrolocation.models.scene import Identify, SceneError, load_scene, parse_scene

CAPSULES = {"unknown-capsule-steel-fresh": (42.44, "440C"), "unknown-capsule-delrin-fresh": (77.24, "delrin")}


@pytest.mark.parametrize("name", CAPSULES)
def test_the_capsule_scenes_hold_an_unknown_yaw_at_the_3_mm_gap(name):
    sc = load_scene(name)
    yaw_deg, material = CAPSULES[name]
    t = sc.objects[0]
    assert sc.identify == Identify(yaw=True)
    assert t.shape == "mesh" and t.material == material and sc.field_shapes == "bem"
    assert abs(np.degrees(target_yaw_rad(t)) - yaw_deg) < 1e-9
    # aspect >= 2 (the capsule is 30 x 12 mm: its inertia-equivalent ellipsoid 2.64)
    semi = sorted(t.semi_axes_m)
    assert semi[2] / semi[0] >= 2
    # the top 3 mm under the tips: the centre 6 mm (the capsule's radius) further down
    assert abs(-sc.electrodes.depth_m - 0.003 - 0.006 - t.position_m[2]) < 1e-12
    assert sc.water_conductivity_s_per_m == pytest.approx(0.016)
    assert parse_scene(sc.to_toml(), sc.source) == sc


def test_the_yaw_of_a_long_axis_is_its_angle_on_the_half_turn():
    sc = load_scene("unknown-capsule-steel-fresh")
    text = sc.to_toml().replace("euler_deg = [0.0, 90.0, 42.44]", "euler_deg = [0.0, 90.0, 222.44]")
    assert "222.44" in text
    assert abs(np.degrees(target_yaw_rad(parse_scene(text, "x.toml").objects[0])) - 42.44) < 1e-9


def capsule_text():
    return load_scene("unknown-capsule-steel-fresh").to_toml()


@pytest.mark.parametrize("edit, key, says", [
    (lambda t: t.replace("yaw = true", "yaw = false"), "identify.yaw", "expected true"),
    (lambda t: t.replace("yaw = true", 'yaw = true\nclasses = ["conductor"]'), "identify.classes", "not with yaw = true"),
    (lambda t: t.replace("yaw = true", "yaw = true\ndiameter_mm = [10, 20]"), "identify.diameter_mm", "not with yaw"),
    (lambda t: t.replace("yaw = true", "yaw = 1"), "identify.yaw", "expected true or false"),
    (lambda t: t.replace("euler_deg = [0.0, 90.0, 42.44]", "euler_deg = [0.0, 80.0, 42.44]")
     .replace("position_mm = [0.0, 0.0, -59.0]", "position_mm = [0.0, 0.0, -70.0]"), "identify.yaw", "tilted 10"),
])
def test_a_bad_yaw_table_is_refused_naming_the_file(edit, key, says):
    with pytest.raises(SceneError) as exc:
        parse_scene(edit(capsule_text()), "bad.toml")
    assert str(exc.value).startswith(f"bad.toml: [{key}") and says in str(exc.value), str(exc.value)


def test_a_yaw_needs_an_elongated_target():
    text = load_scene("small-steel-fresh").to_toml() + "\n[identify]\nyaw = true\n"
    with pytest.raises(SceneError, match=r"bad.toml: \[identify.yaw\] the target is a sphere"):
        parse_scene(text, "bad.toml")
    ell = capsule_text().replace('shape = "mesh"', 'shape = "ellipsoid"')
    lines = [ln for ln in ell.splitlines() if not ln.startswith(("mesh =", "mesh_unit_mm"))]
    ell = "\n".join(lines).replace('shape = "ellipsoid"', 'shape = "ellipsoid"\nsemi_axes_mm = [9.8, 9.8, 10]').replace("-59.0]", "-75.0]")
    with pytest.raises(SceneError, match="no yaw to find"):
        parse_scene(ell, "bad.toml")
    assert parse_scene(ell.replace("[9.8, 9.8, 10]", "[6, 6, 15]"), "ok.toml").identify.yaw


def test_identify_without_yaw_is_as_before():
    with pytest.raises(ValueError, match="leave out classes"):
        Identify(("conductor",), None, yaw=True)
    assert Identify(("conductor",), (0.01, 0.02)).yaw is False
