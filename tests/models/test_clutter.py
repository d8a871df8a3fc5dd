"""Generated clutter ([[clutter]] tables): determinism, separation, errors naming the key,
the expanded scene, and overlap checks that scale."""

import re
import time

import numpy as np
import pytest

from tests.helpers import BASE, sphere
from electrolocation.models.clutter import MAX_OBJECTS, expand_scene_text, first_overlap, object_counts
from electrolocation.models.scene import SceneError, SceneObject, parse_scene

HEAD = BASE.format(name="t", water=160, gain=5e4, images="false", task="target", imperfect="false") + sphere(material="delrin", d=20)


def table(**kw) -> str:
    keys = dict(name='"stones"', count=30, seed=7, x_mm="[-100, 100]", y_mm="[-100, 100]",
                depth_mm="[60, 150]", diameter_mm="[5, 15]", shapes='["sphere", "ellipsoid", "cylinder"]',
                shape_weights="[3, 3, 1]", conductivity_us_per_cm="[1, 100]", min_separation_mm=2)
    keys.update(kw)
    return "\n[[clutter]]\n" + "\n".join(f"{k} = {v}" for k, v in keys.items() if v is not None) + "\n"


def scene(*tables):
    return parse_scene(HEAD + "".join(tables), source="c.toml")


def _gaps_mm(objects):
    """Smallest surface gap over every pair, by brute force (bounding spheres; cylinders horizontal)."""
    pos = np.array([o.position_m for o in objects]) * 1e3
    r = np.array([o.radius_m for o in objects]) * 1e3
    cyl = np.array([o.shape == "cylinder" for o in objects])
    d = pos[:, None, :] - pos[None, :, :]
    d[..., 2] = np.where(cyl[:, None] | cyl[None, :], 0.0, d[..., 2])
    gap = np.sqrt((d ** 2).sum(-1)) - r[:, None] - r[None, :]
    gap[np.diag_indices(len(objects))] = np.inf
    return gap


def test_same_seed_same_objects_and_another_seed_others():
    a, b, c = scene(table()), scene(table()), scene(table(seed=8))
    assert a.objects == b.objects
    assert [o.position_m for o in a.objects[1:]] != [o.position_m for o in c.objects[1:]]


def test_count_shapes_materials_and_region():
    s = scene(table(count=200, x_mm="[-150, 150]", y_mm="[-150, 150]"))
    gen = s.objects[1:]
    assert len(gen) == 200 and all(o.group == "stones" for o in gen) and s.objects[0].group is None
    assert object_counts(s) == {"explicit": 1, "stones": 200}
    assert {o.shape for o in gen} == {"sphere", "ellipsoid", "cylinder"}
    pos = np.array([o.position_m for o in gen]) * 1e3
    assert np.all(np.abs(pos[:, :2]) <= 150)
    for o in gen:
        d = 2 * o.radius_m * 1e3
        assert 5 - 1e-9 <= d <= 15 + 1e-9
        assert 1e-4 * (1 - 1e-6) <= o.conductivity_s_per_m <= 1e-2 * (1 + 1e-6)   # 1..100 uS/cm
        if o.shape == "cylinder":
            continue
        semi = np.asarray(o.semi_axes_m or (o.radius_m,) * 3)
        half_z = np.sqrt(np.sum((o.rotation_matrix[2] * semi) ** 2)) if o.shape == "ellipsoid" else o.radius_m
        top, bottom = -(o.position_m[2] + half_z) * 1e3, -(o.position_m[2] - half_z) * 1e3
        assert top >= 60 - 1e-6 and bottom <= 150 + 1e-6, (o.name, top, bottom)
        if o.shape == "ellipsoid":     # a proper rotation, largest semi-axis = half the diameter
            r = o.rotation_matrix
            assert np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.linalg.det(r) == pytest.approx(1.0)
            assert max(o.semi_axes_m) == pytest.approx(o.radius_m)
    # weights 3:3:1 over 200 draws: cylinders are the rare ones
    counts = {k: sum(o.shape == k for o in gen) for k in ("sphere", "ellipsoid", "cylinder")}
    assert counts["cylinder"] < counts["sphere"] and counts["cylinder"] < counts["ellipsoid"]


def test_minimum_separation_holds_against_every_object_brute_force():
    s = scene(table(count=150, min_separation_mm=4, x_mm="[-80, 80]", y_mm="[-80, 80]"),
              table(name='"shells"', count=60, seed=1, min_separation_mm=4, shapes='["sphere"]',
                    shape_weights=None, x_mm="[-80, 80]", y_mm="[-80, 80]"))
    gap = _gaps_mm(s.objects)
    assert gap.min() >= 4 - 1e-6                       # each table's rule holds among all objects
    assert len({o.name for o in s.objects}) == len(s.objects)


def test_the_first_objects_do_not_depend_on_the_count():
    five, fifty = scene(table(count=5)), scene(table(count=50))
    assert fifty.objects[:6] == five.objects


def test_materials_with_weights():
    s = scene(table(count=300, conductivity_us_per_cm=None, materials='["440C", "delrin"]',
                    material_weights="[1, 0]", shapes='["sphere"]', shape_weights=None))
    assert {o.material for o in s.objects[1:]} == {"440C"}


@pytest.mark.parametrize("change,key,words", [
    (dict(count=MAX_OBJECTS + 1), "count", "maximum"),
    (dict(count=0), "count", ">= 1"),
    (dict(count=2.5), "count", "whole number"),
    (dict(seed=-1), "seed", ">= 0"),
    (dict(seed=None), "seed", "missing"),
    (dict(x_mm="[10, 10]"), "x_mm", "empty region"),
    (dict(y_mm="[50, -50]"), "y_mm", "min < max"),
    (dict(x_mm="[-400, 0]"), "x_mm", "outside the tank"),
    (dict(depth_mm="[40, 100]"), "depth_mm", "above the electrode tips"),
    (dict(depth_mm="[60, 170]"), "depth_mm", "below the floor"),
    (dict(depth_mm="[60, 65]"), "depth_mm", "thinner than the largest object"),
    (dict(diameter_mm="[0, 5]"), "diameter_mm", "> 0"),
    (dict(shapes='["cube"]'), "shapes", "unknown shape"),
    (dict(shape_weights="[1, 1]"), "shape_weights", "3 weights"),
    (dict(materials='["unobtainium"]', conductivity_us_per_cm=None), "materials", "unknown material"),
    (dict(materials='["glass"]'), None, "exactly one of"),
    (dict(min_separation_mm=-1), "min_separation_mm", ">= 0"),
    (dict(colour='"red"'), "colour", "unknown key"),
    (dict(count=5000, min_separation_mm=10, x_mm="[-20, 20]", y_mm="[-20, 20]"), "count", "cannot fit"),
    (dict(count=400, min_separation_mm=3, x_mm="[-60, 60]", y_mm="[-60, 60]", depth_mm="[60, 75]",
          diameter_mm="[5, 5]", shapes='["sphere"]', shape_weights=None), "count", "placed only"),
])
def test_a_bad_table_gets_one_line_naming_the_key(change, key, words):
    with pytest.raises(SceneError) as info:
        scene(table(**change))
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("c.toml: [clutter[0] (stones)"), msg
    if key:
        assert f"[clutter[0] (stones).{key}]" in msg, msg
    assert words in msg, msg


def test_tables_and_objects_cannot_share_names():
    with pytest.raises(SceneError, match=r"clutter\[1\] \(stones\)\.name"):
        scene(table(count=3), table(count=3, seed=2))


def test_the_expanded_scene_loads_to_the_same_objects():
    s = scene(table(count=80))
    text = expand_scene_text(s)
    assert "[[clutter]]" not in re.sub(r"#.*", "", text)
    again = parse_scene(text, source="expanded.toml")
    assert again.objects == s.objects                  # names, shapes, SI values, groups: exactly
    assert expand_scene_text(again).splitlines().count("[[objects]]") == 81     # nothing left to expand


def test_overlap_check_is_spatial_and_names_the_first_clash():
    objs = [SceneObject(name=f"o{i}", shape="sphere", position_m=(0.02 * i, 0.0, -0.1), radius_m=0.005,
                        conductivity_s_per_m=1.0) for i in range(5)]
    assert first_overlap(objs) is None
    objs.append(SceneObject(name="late", shape="cylinder", position_m=(0.041, 0.001, -0.08), radius_m=0.002,
                            conductivity_s_per_m=1.0))           # touches o2 only, horizontally
    assert first_overlap(objs) == (5, 2)
    # the loader's message for explicit objects is unchanged
    with pytest.raises(SceneError, match=r"objects\[1\] \(b\)\] overlaps object 'a'"):
        parse_scene(BASE.format(name="t", water=160, gain=5e4, images="false", task="target", imperfect="false")
                    + sphere(name="a", d=20, material="440C") + sphere(name="b", x=15, d=20, material="delrin"),
                    source="c.toml")


def test_ten_thousand_objects_load_quickly():
    t0 = time.perf_counter()
    s = parse_scene(HEAD + table(count=10_000, x_mm="[-300, 300]", y_mm="[-300, 300]", min_separation_mm=0.5,
                                 diameter_mm="[3, 8]", depth_mm="[60, 100]"), source="c.toml")
    elapsed = time.perf_counter() - t0
    assert len(s.objects) == 10_001
    assert first_overlap(s.objects) is None
    # not a speed assertion (bench/ measures that): a guard against an O(K^2) check creeping back,
    # which takes minutes here
    assert elapsed < 60
