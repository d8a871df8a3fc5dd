"""The Table I scenes' amplifier gains against what the paper says of its Fig. 5 (VI-A, VI-B and the
Fig. 5 caption), on the exact field the scenes use. The expected values are the paper's statements,
not numbers printed by the code: one gain setting (148) for 5(a)-(d), (g), (h) and about ten times it
for 5(e)/(f); at it, a +10 V reading marks 'two relatively large white lobes' for the small steel
sphere (5(a)) and 'a much smaller region' for the small Delrin one (5(b)); 'most of the electric
images exhibit significant regions' at the rails; and 5(d), the large Delrin sphere in fresh water,
reads reliably 'within roughly 45 mm'. (bench/fig5_exact.py, docs/physics.md.)"""

import math

import numpy as np
import pytest

from electrolocation.models.scene import load_scene
from electrolocation.twin.field import FieldModel

SETTING_148 = ["small-steel-fresh", "small-delrin-fresh", "large-steel-fresh", "large-delrin-fresh",
               "large-steel-salt", "large-delrin-salt"]
SETTING_10X = ["small-steel-salt", "small-delrin-salt"]


def _image_signal(name, step_m=0.0005):
    scene = load_scene(name)
    assert scene.field_model == "exact"
    h = scene.image_grid.half_width_m
    ax = np.arange(-h, h + step_m / 2, step_m)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    return scene, FieldModel(scene).sensor_frame_signal_v(np.column_stack([gx.ravel(), gy.ravel()]))


def test_one_gain_for_the_setting_148_images_and_ten_times_it_for_5e_5f():
    gains = {n: load_scene(n).amplifier.gain for n in SETTING_148 + SETTING_10X}
    g148 = gains["large-delrin-fresh"]
    assert all(gains[n] == g148 for n in SETTING_148), gains
    assert all(gains[n] == pytest.approx(10 * g148) for n in SETTING_10X), gains


def test_5a_large_white_lobes_and_5b_a_much_smaller_plus_10_v_region():
    steel, s_steel = _image_signal("small-steel-fresh")
    _, s_delrin = _image_signal("small-delrin-fresh")
    g, rail = steel.amplifier.gain, steel.amplifier.rail_v
    white_steel = np.mean(g * s_steel >= rail)
    white_delrin = np.mean(g * s_delrin >= rail)
    assert white_delrin > 0                          # 5(b): a +10 V reading exists and localises
    assert white_delrin <= 0.5 * white_steel         # "a much smaller region": at most half
    assert white_steel >= 0.05                       # 5(a): "relatively large" lobes


def test_most_fig5_images_have_significant_regions_at_the_rails():
    at_rails = {}
    for n in SETTING_148 + SETTING_10X:
        scene, s = _image_signal(n, step_m=0.001)
        at_rails[n] = np.mean(np.abs(scene.amplifier.gain * s) >= scene.amplifier.rail_v)
    assert sum(v >= 0.05 for v in at_rails.values()) >= 5, at_rails


def test_5d_reads_reliably_within_roughly_45_mm():
    scene = load_scene("large-delrin-fresh")
    amp = scene.amplifier
    r = np.arange(0.001, 0.09, 0.0002)
    s = FieldModel(scene).sensor_frame_signal_v(np.column_stack([r, r]) / math.sqrt(2))
    reach_mm = r[np.nonzero(np.abs(amp.gain * s) > 3 * amp.noise_v)[0].max()] * 1e3
    assert 40.0 <= reach_mm <= 50.0, reach_mm
