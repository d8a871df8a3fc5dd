"""Each imperfection of a real rig against an independent expectation (twin.realism)."""

from __future__ import annotations

from pathlib import Path

import math
from dataclasses import replace

import numpy as np
import pytest

from electrolocation.models.scene import Imperfections, load_scene, parse_scene
from electrolocation.twin.field import FieldModel, emitter_current_a
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.twin.realism import RigState
from tests.helpers import make_scene, sphere

OFF = {f: 0.0 for f in Imperfections._OFF_WHEN_ZERO}


def only(scene, **on):
    """``scene`` with every imperfection off but ``on`` (fields of Imperfections, SI)."""
    return replace(scene, imperfections=Imperfections(enabled=True, **{**OFF, **on}))


def far_target_scene(water=160, gain=5e4):
    # a sphere of the water's own conductivity is electrically invisible: the field alone
    return make_scene(sphere("target", x=0, y=0, z=-100, d=20, cond=water), water=water, gain=gain)


def test_with_every_magnitude_zero_a_scene_is_ideal_and_draws_nothing():
    scene = only(load_scene("large-delrin-fresh"))
    assert scene.ideal
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    RigState(scene, a)
    assert a.random() == b.random()           # no draw taken from the run's stream
    assert load_scene("large-delrin-fresh").as_ideal().ideal and not load_scene("large-delrin-fresh").ideal


def test_a_scene_file_sets_and_zeroes_imperfections_by_key(tmp_path):
    text = Path(load_scene("large-delrin-fresh").source).read_text(encoding="utf-8") + "\n[imperfections]\nsensor_misalignment_um = 12\nbacklash_mm = 0\n"
    s = parse_scene(text, source="x.toml")
    assert s.imperfections.sensor_misalignment_m == pytest.approx(12e-6) and s.imperfections.backlash_m == 0.0
    with pytest.raises(ValueError, match=r"imperfections.backlash_mm.*>= 0"):
        parse_scene(text.replace("backlash_mm = 0", "backlash_mm = -1"), source="x.toml")
    with pytest.raises(ValueError, match=r"imperfections.wobble.*unknown key"):
        parse_scene(text + "wobble = 1\n", source="x.toml")


@pytest.mark.parametrize("water,m_um", [(160, 5.0), (160, 20.0), (56000, 10.0)])
def test_misalignment_gives_the_baseline_the_geometry_predicts(water, m_um):
    """Off the bisector by +m/2 (sensor_a) and -m/2 (sensor_b) the emitters' potential differs
    between the sensors by m * dphi/dx, with dphi/dx = 2 k e / r^3 at a sensor (e the emitters'
    half spacing, r the emitter-sensor distance, k = I / (4 pi sigma)), to first order in m."""
    scene = only(far_target_scene(water=water), sensor_misalignment_m=m_um * 1e-6)
    el = scene.electrodes
    k = emitter_current_a(scene) / (4 * math.pi * scene.water_conductivity_s_per_m)
    e, s = el.emitter_spacing_m / 2, el.sensor_spacing_m / 2
    want = m_um * 1e-6 * 2 * k * e / math.hypot(e, s) ** 3
    got = RigState(scene, np.random.default_rng(0)).carriage_signal_v([0.01, -0.02])
    assert got == pytest.approx(want, rel=1e-4)


def test_the_fresh_water_baseline_of_the_defaults_is_below_the_noise():
    """The default misalignment is what nulling against the noise leaves (models.scene)."""
    scene = only(far_target_scene(), sensor_misalignment_m=Imperfections().sensor_misalignment_m)
    base = scene.amplifier.gain * RigState(scene, np.random.default_rng(0)).carriage_signal_v([0.0, 0.0])
    assert 0 < base < scene.amplifier.noise_v


@pytest.mark.parametrize("from_side", [-1.0, 1.0])
def test_backlash_leaves_the_carriage_half_of_it_behind_its_last_motion(from_side):
    scene = only(load_scene("large-steel-fresh"), backlash_m=0.2e-3)
    ideal = FieldModel(scene)
    b = ModelBackend(scene, np.random.default_rng(0), noise_free=True)
    target = np.array([0.025, 0.020])
    b.move_to(target + np.array([from_side * 0.01, from_side * 0.01]))
    b.move_to(target)                                  # arriving moving along -from_side in x and y
    got = b.measure(1).mean_v
    true_xy = target + from_side * 0.1e-3              # lagging: still on the side it came from
    assert got == pytest.approx(float(np.clip(scene.amplifier.gain * ideal.carriage_signal_v(true_xy[None])[0],
                                              -10, 10)), rel=1e-9)
    assert np.allclose(b.position(), target)           # the reported position is the commanded one


def test_lead_error_and_wobble_move_the_carriage_by_the_screws_error():
    lead, wobble = 100e-6 / 0.3, 20e-6
    scene = only(load_scene("large-steel-fresh"), lead_error_per_m=lead, screw_wobble_m=wobble)
    rig = RigState(scene, np.random.default_rng(0))
    xy = np.array([0.030, -0.018])
    want = lead * xy + wobble * np.sin(2 * np.pi * xy / 0.008 + np.array([0.0, np.pi / 2]))
    np.testing.assert_allclose(rig.carriage_error_m(xy), want, rtol=1e-12)


def test_placement_spreads_the_trials_targets_by_its_sd_and_an_image_survey_places_nothing():
    scene = only(load_scene("large-delrin-fresh"), placement_sd_m=2e-3, placement_depth_sd_m=1e-3)
    draws = np.array([RigState(scene, np.random.default_rng(s)).placement_m for s in range(400)])
    assert np.std(draws[:, 0]) == pytest.approx(2e-3, rel=0.12) and np.std(draws[:, 2]) == pytest.approx(1e-3, rel=0.12)
    assert abs(np.mean(draws[:, 1])) < 3 * 2e-3 / math.sqrt(400)
    survey = ModelBackend(scene, np.random.default_rng(1), place_target=False)
    np.testing.assert_array_equal(survey.truth_xy_m, scene.truth_xy_m)
    trial = ModelBackend(scene, np.random.default_rng(1))
    placed = trial.rig.scene.objects[0].position_m
    np.testing.assert_allclose(trial.truth_xy_m, placed[:2])
    assert not np.allclose(placed, scene.objects[0].position_m)


def test_temperature_and_baseline_are_random_walks_with_their_diffusion():
    """var(T(t) - T(0)) = D^2 t for a random walk, whatever the steps it is taken in."""
    d_t, d_b = 0.02 / math.sqrt(60), 1e-6 / math.sqrt(60)
    scene = only(load_scene("large-delrin-fresh"), temperature_drift_c_per_sqrt_s=d_t,
                 baseline_drift_v_per_sqrt_s=d_b)
    dts, dbs = [], []
    for s in range(400):
        rig = RigState(scene, np.random.default_rng(s))
        t0, b0 = rig.temperature_c, rig.baseline_v
        for dt in (0.3, 1.2, 0.07, 58.43):                 # 60 s in uneven steps
            rig.advance(dt)
        dts.append(rig.temperature_c - t0)
        dbs.append(rig.baseline_v - b0)
    assert np.var(dts) == pytest.approx(d_t ** 2 * 60, rel=0.15)
    assert np.var(dbs) == pytest.approx(d_b ** 2 * 60, rel=0.15)


def test_warmer_marine_water_reads_less_by_the_interface_share_of_the_drive():
    """In marine water the current is V / (R_w + 2 Z_i) with sigma R_w fixed by the geometry, so the
    field, I / sigma, changes with the conductivity as d ln(I/sigma) / d ln(sigma) = -2 Z_i / (R_w + 2 Z_i);
    an insulator's contrast stays -1/2. One degC warmer: sigma up by alpha, the reading down by
    alpha * 2 Z_i / (R_w + 2 Z_i)."""
    scene = only(load_scene("large-delrin-salt"), conductivity_temp_coeff_per_c=0.02,
                 temperature_drift_c_per_sqrt_s=1e-12)    # on, but the test sets the temperature itself
    rig = RigState(scene, np.random.default_rng(0))
    xy = [0.02, 0.025]
    cold = rig.carriage_signal_v(xy)
    rig.temperature_c += 1.0
    warm = rig.carriage_signal_v(xy)
    el = scene.electrodes
    r_w = el.drive_v_rms / emitter_current_a(scene) - 2 * el.interface_impedance_ohm
    share = 2 * el.interface_impedance_ohm / (r_w + 2 * el.interface_impedance_ohm)
    assert warm / cold - 1 == pytest.approx(-0.02 * share, rel=0.03)


def test_readings_taken_while_the_motors_settle_are_noisier():
    """Interference: sd = coupling x motor current, decaying with the settling current."""
    from electrolocation.twin.realism import SETTLE_CURRENT_A
    c = 50e-6
    scene = only(far_target_scene(), motor_interference_v_per_a=c)
    gain, base = scene.amplifier.gain, scene.amplifier.noise_v
    early, late = [], []
    for s in range(300):
        b = ModelBackend(scene, np.random.default_rng(s))
        b.move_to([0.01, 0.0])
        early.append(b.measure(1).mean_v)              # 70 ms after the move: I = I0 exp(-0.07 / 0.1)
        b.measure(40)
        late.append(b.measure(1).mean_v)               # 3 s on: no current left
    want = math.hypot(base, gain * c * SETTLE_CURRENT_A * math.exp(-0.7))
    assert np.std(early) == pytest.approx(want, rel=0.12)
    assert np.std(late) == pytest.approx(base, rel=0.12)


def test_the_twin_reads_through_the_same_imperfections():
    """The MuJoCo twin's field sensor and the field-model backend see one rig: the same draw of
    placement, misalignment and baseline gives the same noise-free reading at the twin's position."""
    from electrolocation.twin.backend import TwinBackend
    scene = only(load_scene("large-steel-fresh"), sensor_misalignment_m=10e-6, placement_sd_m=2e-3,
                 baseline_offset_sd_v=1e-6, backlash_m=0.1e-3)
    tw = TwinBackend(scene, np.random.default_rng(4), noise_free=True)
    try:
        tw.move_to([0.03, 0.02])
        m = tw.measure(1)
        rig = RigState(scene, np.random.default_rng(4))         # the same draws
        rig.moved([0, 0], [0.03, 0.02])
        want = float(np.clip(scene.amplifier.gain * rig.carriage_signal_v(m.position_m), -10, 10))
        assert m.mean_v == pytest.approx(want, rel=1e-6)
        np.testing.assert_allclose(tw.truth_xy_m, rig.truth_xy_m)
    finally:
        tw.close()


@pytest.mark.parametrize("scene_name", ["large-steel-fresh", "global-six-cylinders"])
def test_the_twin_sensors_one_pose_path_is_true_tips_then_sites_signal_bit_for_bit(scene_name):
    """RigState.pose_signal_v (the twin's field sensor, in scalars and views of one (4, 3) array)
    gives the numbers of the general path it shortcuts: true_tips, then sites_signal_v through the
    batch field sums (two poses, so that perturbation_fast runs), for every last-move direction."""
    scene = only(load_scene(scene_name), sensor_misalignment_m=40e-6, backlash_m=0.2e-3,
                 lead_error_per_m=1e-3, screw_wobble_m=20e-6, baseline_offset_sd_v=2e-6)
    rig = RigState(scene, np.random.default_rng(3))
    offs = scene.electrodes.offsets_m()
    centres = np.array([o.position_m for o in rig.scene.objects])
    for k, (x, y) in enumerate([(0.0312, -0.0207), (-0.047, 0.0113), (0.0021, 0.0555)]):
        rig.moved([0.0, 0.0], [x * (-1) ** k, y * (-1) ** (k // 2)])     # a new backlash side each time
        c = np.array([x, y, 0.0])
        sites = np.array([c + offs[n] for n in ("emitter_pos", "emitter_neg", "sensor_a", "sensor_b")])
        tips = rig.true_tips(*sites, [x, y])
        batch = rig.field.site_signal_v(*(np.stack([t, t]) for t in tips), centres)   # (2,) through the batch
        want = float(batch[0]) + (rig.field.potential_difference_v(tips[2], tips[3], tips[0], tips[1])
                                  + rig.baseline_v)
        assert want != 0.0
        assert rig.pose_signal_v(sites, x, y, centres) == want


def test_the_scalar_output_is_the_electronics_clip():
    from electrolocation.twin.electronics import Electronics
    e = Electronics(load_scene("large-steel-fresh").amplifier)
    for s in (0.0, -0.0, 1.234e-5, -3e-4, 1.0, -1.0, float("inf"), -float("inf")):
        assert e.output_scalar_v(s) == float(e.output_v(s))
    assert math.isnan(e.output_scalar_v(float("nan"))) and np.isnan(e.output_v(float("nan")))
    assert e.output_scalar_v(1.0) == e.amp.rail_v and e.output_scalar_v(-1.0) == -e.amp.rail_v


def test_the_interference_sum_is_numpys_sum_of_the_currents_magnitudes():
    rig = RigState(only(load_scene("large-steel-fresh"), motor_interference_v_per_a=2e-6), np.random.default_rng(0))
    c = rig.imperfections.motor_interference_v_per_a
    rng = np.random.default_rng(2)
    for current in (0.07, -0.03, np.array([0.0123, -0.0456]), rng.normal(0, 0.1, 2), np.array([-0.0, 0.0]),
                    np.array([1e-300, -3e-310])):
        assert rig.interference_sd_v(current) == c * float(np.sum(np.abs(current)))
