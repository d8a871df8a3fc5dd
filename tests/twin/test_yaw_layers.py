"""The yaw layers of an elongated target (twin/identify_images.py), each check against a second
method: turning the carriage's tips about the target is turning the target (the scene rebuilt with
the object turned, its tensor rotated by the loader's own rotation); a half-turn reads the same
(the physics' symmetry, not the layers' basis); the dipole regime's reading is linear in cos 2 psi and
sin 2 psi (the polarisation tensor's rotation identity, in closed form), so three nodes hold every
yaw; the layers at a yaw between nodes against the twin of the scene at that yaw; and the filter
recovering the known yaw on the ideal twin. The boundary-element versions are slow-marked."""

from dataclasses import replace

import numpy as np
import pytest

from electrolocation.estimator.identity_yaw import wrap_half_turn, yaw_basis, yaw_coefficients
from electrolocation.models.loader import target_yaw_rad
from electrolocation.models.scene import load_scene
from electrolocation.twin.field import FieldModel
from electrolocation.twin.field_objects import polarisation_tensor
from electrolocation.twin.identify_images import (nested_yaw_layers, truth_properties, with_yaw_layers,
                                                  yaw_reference, yawed_signal_v)


def rz(psi):
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def capsule(shapes="dipole", name="unknown-capsule-steel-fresh"):
    return replace(load_scene(name).as_ideal(), field_shapes=shapes)


def turned(scene, yaw):
    """``scene`` with its target turned to ``yaw`` about the vertical through its centre."""
    t = scene.objects[0]
    rot = rz(yaw - target_yaw_rad(t)) @ t.rotation_matrix
    return replace(scene, objects=(replace(t, rotation=tuple(rot.ravel()), euler_deg=None), *scene.objects[1:]))


REL = np.random.default_rng(0).uniform(-0.05, 0.05, (300, 2))


def test_turning_the_tips_is_turning_the_target():
    sc = capsule()
    ref = FieldModel(yaw_reference(sc))
    assert abs(wrap_half_turn(target_yaw_rad(yaw_reference(sc).objects[0]))) < 1e-12
    for yaw in (0.3, 1.9, 2.9):
        want = FieldModel(turned(sc, yaw)).sensor_frame_signal_v(REL)
        got = yawed_signal_v(ref, REL, yaw)
        assert np.abs(got - want).max() <= 1e-9 * np.abs(want).max()


def test_a_half_turn_reads_the_same():
    sc = capsule()
    for yaw in (0.4, 1.2):
        a = FieldModel(turned(sc, yaw)).sensor_frame_signal_v(REL)
        b = FieldModel(turned(sc, yaw + np.pi)).sensor_frame_signal_v(REL)
        assert np.abs(a - b).max() <= 1e-12 * np.abs(a).max()
    # and a quarter-turn does not (the test can fail)
    c = FieldModel(turned(sc, 0.4 + np.pi / 2)).sensor_frame_signal_v(REL)
    assert np.abs(a - c).max() > 0.1 * np.abs(a).max()


def test_the_tensor_turns_as_cos_and_sin_of_twice_the_yaw():
    sc = capsule()
    w = sc.water_conductivity_s_per_m
    a0 = polarisation_tensor(yaw_reference(sc).objects[0], w)
    along, across = a0[0, 0], a0[1, 1]
    m, d = 0.5 * (along + across), 0.5 * (along - across)
    for yaw in (0.0, 0.7, 2.2):
        a = polarisation_tensor(turned(sc, yaw).objects[0], w)
        c2, s2 = np.cos(2 * yaw), np.sin(2 * yaw)
        want = np.array([[m + d * c2, d * s2, 0.0], [d * s2, m - d * c2, 0.0], [0.0, 0.0, a0[2, 2]]])
        assert np.allclose(a, want, rtol=0, atol=1e-12 * abs(along))


def test_three_nodes_hold_every_yaw_in_the_dipole_regime():
    # the reading is linear in the tensor, the tensor linear in (1, cos 2 psi, sin 2 psi)
    ref = FieldModel(yaw_reference(capsule()))
    nodes = np.stack([yawed_signal_v(ref, REL, k * np.pi / 3) for k in range(3)])
    coef = yaw_coefficients(nodes)
    for yaw in (0.25, 1.1, 2.6):
        got = yaw_basis(np.array([yaw]), 1)[:, 0] @ coef
        want = yawed_signal_v(ref, REL, yaw)
        assert np.abs(got - want).max() <= 1e-10 * np.abs(want).max()


def test_the_layers_between_nodes_are_the_twin(tmp_path, monkeypatch):
    monkeypatch.setenv("ELECTROLOCATION_CACHE", str(tmp_path))
    sc = capsule()
    yaw, cls = truth_properties(sc)
    assert cls == "conductor" and abs(np.degrees(yaw) - 42.44) < 1e-9
    lay = nested_yaw_layers(sc)
    assert list(tmp_path.glob("yaw-layers-*.npz"))          # kept, and read back the same
    again = nested_yaw_layers(sc)
    assert np.array_equal(again.coef, lay.coef)
    gain, rail = sc.amplifier.gain, sc.amplifier.rail_v
    twin = FieldModel(sc)
    noise = np.sqrt(lay.noise_var)
    for pts in (REL, np.random.default_rng(1).uniform(-0.09, 0.09, (300, 2))):   # on the grids and off them
        want = np.clip(gain * twin.sensor_frame_signal_v(pts), -rail, rail)
        got = lay.evaluate(pts, np.full(len(pts), yaw), 0)[0]
        err = np.abs(got - want) / noise
        # the bilinear 1.5 mm cells where the output leaves the rails: a few points up to ~3 sd
        assert np.median(err) < 0.05 and np.percentile(err, 99) < 1.0 and err.max() < 4.0, (np.median(err), err.max())


def test_another_gain_scales_the_layers(tmp_path, monkeypatch):
    monkeypatch.setenv("ELECTROLOCATION_CACHE", str(tmp_path))
    from electrolocation.twin.images import model_gain_images, scene_at_gain
    sc = capsule()
    g0 = sc.amplifier.gain
    imgs = with_yaw_layers(model_gain_images(sc, (g0, 0.1 * g0)), scene=sc)
    lo = imgs.images[1].property_layers
    direct = nested_yaw_layers(scene_at_gain(sc, 0.1 * g0))
    pts = np.random.default_rng(2).uniform(-0.09, 0.09, (200, 2))
    u = np.random.default_rng(3).uniform(0, np.pi, 200)
    assert np.allclose(lo.unclipped(pts, u), direct.unclipped(pts, u), rtol=1e-9, atol=1e-12)
    assert lo.noise_var == pytest.approx(direct.noise_var)


def test_the_filter_recovers_a_known_yaw_on_the_ideal_twin(tmp_path, monkeypatch):
    monkeypatch.setenv("ELECTROLOCATION_CACHE", str(tmp_path))
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.lab.trial import run_trial
    from electrolocation.twin.images import model_image
    sc = capsule()
    yaw, _ = truth_properties(sc)
    cfg = EstimatorConfig(controller="info-gain", jitter="move", stop_rule="unimodal", stop_spread_mm=0.35,
                          n_particles=1500, image_step_mm=1.0)
    image = model_image(sc)
    errs = []
    for seed in range(3):
        res = run_trial(sc, image, cfg, None, seed, "model").result
        ident = res.meta["identity"]
        assert ident["known"] == ["class", "diameter", "aspect"] and ident["aspect"] > 2
        errs.append(abs(float(wrap_half_turn(np.radians(ident["yaw_deg"]) - yaw))))
        assert res.error_m < 0.002
    assert np.degrees(np.median(errs)) < 5.0, np.degrees(errs)


@pytest.mark.slow
def test_a_half_turn_reads_the_same_in_the_boundary_element_solve():
    sc = capsule("bem")
    pts = REL[:60]
    a = FieldModel(turned(sc, 0.5), bem_table=False).sensor_frame_signal_v(pts)
    b = FieldModel(turned(sc, 0.5 + np.pi), bem_table=False).sensor_frame_signal_v(pts)
    assert np.abs(a - b).max() <= 1e-4 * np.abs(a).max()


@pytest.mark.slow
def test_the_boundary_element_layers_between_nodes_are_the_twin():
    # the layers from the user's cache if built before (keyed by everything they depend on), else
    # built here (minutes)
    sc = capsule("bem")
    yaw, _ = truth_properties(sc)
    lay = nested_yaw_layers(sc)
    twin = FieldModel(sc)
    gain, rail = sc.amplifier.gain, sc.amplifier.rail_v
    pts = REL[:400]
    want = np.clip(gain * twin.sensor_frame_signal_v(pts), -rail, rail)
    err = np.abs(lay.evaluate(pts, np.full(len(pts), yaw), 0)[0] - want) / np.sqrt(lay.noise_var)
    assert np.median(err) < 0.05 and np.percentile(err, 99) < 1.0 and err.max() < 4.0, (np.median(err), err.max())


def test_locate_finds_the_yaw_through_the_command_line(tmp_path):
    # the capsule scene on its ellipsoid's dipole (fast layers), the ideal model backend: --json's
    # identity has the yaw, the picture draws it, the recording holds it at every step
    import json

    from tests.helpers import run_cli
    path = tmp_path / "capsule.toml"
    path.write_text(capsule().to_toml())
    import os
    env_cache = {**os.environ, "ELECTROLOCATION_CACHE": str(tmp_path / "cache")}
    r = run_cli("locate", str(path), "--backend", "model", "--ideal", "--json", "--seed", "1",
                "--controller", "info-gain", "--set", "jitter=move", "--set", "stop_spread_mm=0.5",
                "--particles", "1500", "--png", str(tmp_path / "seq.png"), "--rrd", str(tmp_path / "run.rrd"),
                env=env_cache)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    ident = out["identity"]
    assert ident["known"] == ["class", "diameter", "aspect"] and ident["class"] == "conductor"
    assert abs((ident["yaw_deg"] - 42.44 + 90) % 180 - 90) < 5, ident
    assert 0 < ident["yaw_sd_deg"] < 5 and out["crb_yaw_deg"] > 0
    assert (tmp_path / "seq.png").stat().st_size > 10_000
    from electrolocation.lab.rrd import read_rrd
    rec = read_rrd(tmp_path / "run.rrd")
    for entity in ("identity/yaw_deg", "identity/yaw_sd_deg", "identity/yaw_marginal", "world/identity"):
        assert list(rec.steps(entity)) == list(range(1, out["steps"] + 1)), entity
