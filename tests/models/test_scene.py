import re

import numpy as np
import pytest

from tests.helpers import BASE, cylinder, make_scene, sphere
from electrolocation.models.scene import SceneError, builtin_scenes, load_scene, parse_scene

PAPER = ["small-steel-fresh", "small-delrin-fresh", "large-steel-fresh", "large-delrin-fresh",
         "small-steel-salt", "small-delrin-salt", "large-steel-salt", "large-delrin-salt"]


def test_builtin_scenes_load():
    names = set(builtin_scenes())
    assert set(PAPER) | {"global-six-cylinders"} <= names
    for n in names:
        s = load_scene(n)
        assert s.name == n


@pytest.mark.parametrize("name", PAPER)
def test_paper_conditions(name):
    s = load_scene(name)
    large = name.startswith("large")
    t = s.target
    assert t.radius_m * 2 == pytest.approx(0.0381 if large else 0.0127)
    # sphere top 3 mm below the electrode tips (paper Fig. 3 / V-C)
    assert -(t.position_m[2] + t.radius_m) - s.electrodes.depth_m == pytest.approx(0.003)
    n = len(s.image_grid.axis_m())
    assert n == (31 if large else 21)
    assert s.image_grid.step_m == pytest.approx(0.004)
    ws = 0.060 if large else 0.050
    st = 0.055 if large else 0.040
    assert (s.workspace.x_max_m, s.start_box.x_max_m) == pytest.approx((ws, st))
    assert s.water_conductivity_s_per_m == pytest.approx(0.016 if "fresh" in name else 5.6)


def test_six_cylinders():
    s = load_scene("global-six-cylinders")
    assert len(s.objects) == 6 and all(o.shape == "cylinder" for o in s.objects)
    assert len({o.radius_m for o in s.objects}) == 6
    assert len({o.conductivity_s_per_m for o in s.objects}) == 6
    assert all(abs(o.position_m[0]) <= 0.08 and abs(o.position_m[1]) <= 0.08 for o in s.objects)
    assert s.task == "map"


def _err(text):
    with pytest.raises(SceneError) as info:
        parse_scene(text, source="bad.toml")
    msg = str(info.value)
    assert msg.startswith("bad.toml:"), msg
    return msg


def good(**kw):
    return BASE.format(name="t", water=160, gain=kw.get("gain", 5e4), images="false", task="target", imperfect="false")


def test_unknown_key_named():
    msg = _err(good().replace("[image]", "[image]\ncolour = 3") + sphere(material="440C"))
    assert "image.colour" in msg and "unknown key" in msg


def test_wrong_type_named():
    msg = _err(good().replace("gain = 50000.0", 'gain = "high"') + sphere(material="440C"))
    assert "amplifier.gain" in msg and "number" in msg


@pytest.mark.parametrize("gain", [0, -3])
def test_gain_must_be_positive(gain):
    msg = _err(good(gain=gain) + sphere(material="440C"))
    assert "amplifier.gain" in msg and "> 0" in msg


def test_negative_size():
    msg = _err(good() + sphere(material="440C", d=-5))
    assert "diameter_mm" in msg and "> 0" in msg


def test_object_outside_tank():
    msg = _err(good() + cylinder(x=400, material="440C"))
    assert "outside the tank" in msg


def test_overlap():
    msg = _err(good() + sphere("a", material="440C") + sphere("b", x=5, material="delrin"))
    assert "overlaps" in msg and "'a'" in msg


def test_unknown_material_lists_known():
    msg = _err(good() + sphere(material="unobtainium"))
    assert "unknown material" in msg and "440C" in msg


def test_not_toml():
    assert "not valid TOML" in _err("[water\n")


def test_missing_required():
    msg = _err(good().replace("depth_mm = 160\n", "", 1) + sphere(material="440C"))
    assert "water.depth_mm" in msg and "missing" in msg


def test_missing_file_names_builtins():
    with pytest.raises(SceneError, match=re.escape("no-such.toml")):
        load_scene("no-such.toml")


def test_box_contains_and_clip():
    s = make_scene(sphere(material="440C"))
    assert bool(s.workspace.contains([0.06, -0.06]))
    assert not bool(s.workspace.contains([0.0601, 0]))
    np.testing.assert_allclose(s.workspace.clip([[1, -1]]), [[0.06, -0.06]])
