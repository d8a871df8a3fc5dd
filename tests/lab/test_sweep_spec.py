import pytest

from electrolocation.lab.sweep_spec import parse_sweep
from electrolocation.models.scene import SceneError, load_scene, models_dir

BASE = """
[sweep]
name = "s"
scene = "large-delrin-fresh"
controllers = ["random-walk", "min-variance"]
particles = [500, 2500]
trials = 3
"""


def test_example_sweep_parses():
    from electrolocation.lab.sweep_spec import load_sweep
    sw = load_sweep(models_dir() / "sweeps" / "gain-x-controller.toml")
    assert sw.scene.name == "large-delrin-fresh"
    assert [k for k, _ in sw.grid] == ["amplifier.gain"]
    assert len(sw.cells()) == 4 * 2 * 1


def test_grid_is_the_cartesian_product_and_applies_values():
    sw = parse_sweep(BASE + '[grid]\n"amplifier.gain" = [1e4, 2e4]\n"water.conductivity_us_per_cm" = [160, 500, 1000]\n')
    variants = sw.variants()
    assert len(variants) == 6
    seen = {(p[0][1], p[1][1]) for p, _ in variants}
    assert seen == {(g, w) for g in (1e4, 2e4) for w in (160.0, 500.0, 1000.0)}
    for params, scene in variants:
        d = dict(params)
        assert scene.amplifier.gain == d["amplifier.gain"]
        assert scene.water_conductivity_s_per_m == pytest.approx(d["water.conductivity_us_per_cm"] * 1e-4)
    assert len(sw.cells()) == 6 * 2 * 2


def test_target_diameter_keeps_the_top_gap():
    base = load_scene("large-delrin-fresh")
    sw = parse_sweep(BASE + '[grid]\n"target.diameter_mm" = [20, 50]\n')
    top0 = base.target.position_m[2] + base.target.radius_m
    for params, scene in sw.variants():
        t = scene.target
        assert 2 * t.radius_m == pytest.approx(dict(params)["target.diameter_mm"] * 1e-3)
        assert t.position_m[2] + t.radius_m == pytest.approx(top0)


@pytest.mark.parametrize("extra,needle", [
    ('[grid]\n"amplifier.colour" = [1]\n', "grid.amplifier.colour"),
    ('[grid]\n"amplifier.gain" = [-1]\n', "out of range"),
    ('[grid]\n"amplifier.gain" = []\n', "non-empty"),
])
def test_bad_grid_is_named(extra, needle):
    with pytest.raises(SceneError, match="sweep.toml") as info:
        parse_sweep(BASE + extra, source="sweep.toml")
    assert needle in str(info.value)


def test_bad_controller_is_named():
    with pytest.raises(SceneError, match="unknown controller 'greedy'"):
        parse_sweep(BASE.replace('"min-variance"]', '"greedy"]'), source="sweep.toml")


def test_diameter_of_a_mesh_target_is_refused():
    text = BASE.replace('scene = "large-delrin-fresh"', 'scene = "capsule-steel-fresh"')
    with pytest.raises(SceneError, match="only for a sphere or cylinder"):
        parse_sweep(text + '[grid]\n"target.diameter_mm" = [10, 60]\n', source="sweep.toml")


def test_repeated_grid_values_are_refused():
    with pytest.raises(SceneError, match="repeated"):
        parse_sweep(BASE + '[grid]\n"amplifier.gain" = [1e4, 1e4]\n', source="sweep.toml")


def test_close_grid_values_stay_apart():
    from electrolocation.lab.sweep import sweep_specs
    sw = parse_sweep(BASE.replace("particles = [500, 2500]", "particles = [500]")
                     + '[grid]\n"amplifier.gain" = [1234567, 1234568]\n')
    specs, _ = sweep_specs(sw, {0: None, 1: None})
    assert len(specs) == 2 * 2 * 3  # 2 gains x 2 controllers x 3 starts


def test_a_sweep_variants_saved_image_names_its_own_gain(tmp_path):
    """The image .npz of a sweep cell at gain 1e5 says 1e5 (it said the base scene's gain before)."""
    import dataclasses

    from electrolocation.lab.sweep import _variant_image
    from electrolocation.models.scene import parse_scene
    from electrolocation.twin.images import load_image
    sweep = parse_sweep('[sweep]\nscene = "small-delrin-fresh"\nimage = "model"\n'
                        '[grid]\n"amplifier.gain" = [2.5e4, 1e5]\n', source="<test>")
    assert load_scene("small-delrin-fresh").amplifier.gain not in (2.5e4, 1e5)
    for params, scene in sweep.variants():
        gain = dict(params)["amplifier.gain"]
        assert scene.amplifier.gain == gain
        _variant_image((scene, "model", "twin", (1, 2), 2)).save(tmp_path / "v.npz")
        saved = load_image(tmp_path / "v.npz")
        assert parse_scene(saved.scene_text).amplifier.gain == gain
        assert parse_scene(saved.scene_text) == dataclasses.replace(scene, source="<string>")
