"""``calibrate``: known parameters recovered from recorded images within their stated uncertainty."""

from __future__ import annotations

import json
import subprocess
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from electrolocation.estimator.survey import record_image
from electrolocation.lab.calibration import ImageFit, calibrate, clipped_moments, dump_toml
from electrolocation.lab.cli import main
from electrolocation.models.scene import IMPERFECTION_KEYS, parse_scene
from electrolocation.models.scene import load_scene as _load_scene
from electrolocation.twin.images import load_image
from electrolocation.twin.model_backend import ModelBackend
from tests.helpers import CLI, run_cli

def load_scene(name):
    """The built-in scene with Eq. 1's field ([field] model = "dipole"). These tests are about the
    fit's machinery, on the model the calibration was written for; with the exact sphere series the
    large Delrin sphere's fit stops short of the optimum in a long gain-depth valley (at the point
    it stops, the likelihood's gain-depth curvature exceeds the geometric mean of the two diagonal
    ones: not positive definite), which docs/physics.md reports."""
    return _load_scene(name).with_field("dipole")


def dipole_file(tmp_path, name) -> str:
    path = tmp_path / f"{name}.toml"
    path.write_text(load_scene(name).to_toml(), encoding="utf-8")
    return str(path)


NO_IMPERFECTIONS = {k: 0 for k in IMPERFECTION_KEYS if k != "conductivity_temp_coeff_per_c"}


def truth_text(name: str, *, gain_factor: float, dx_mm: float, dy_mm: float, dz_mm: float, misalign_um: float) -> str:
    """A built-in scene as a rig differs from it: another gain, the target off, misaligned sensors."""
    raw = tomllib.loads(load_scene(name).to_toml())
    raw["amplifier"]["gain"] *= gain_factor
    x, y, z = raw["objects"][0]["position_mm"]
    raw["objects"][0]["position_mm"] = [x + dx_mm, y + dy_mm, z + dz_mm]
    raw["imperfections"] = {**NO_IMPERFECTIONS, "sensor_misalignment_um": misalign_um}
    raw["scene"]["name"] = name            # recorded under the name the user's scene has
    return dump_toml(raw)


def record(scene, seed=3, step_m=0.008):
    nominal = load_scene(scene.name)
    b = ModelBackend(scene, np.random.default_rng(seed), limits=nominal.survey_box, place_target=False)
    img = record_image(b, nominal, n_readings=10, step_m=step_m)
    return img


def test_the_clipped_normal_moments_equal_a_monte_carlo_of_the_clipping():
    rng = np.random.default_rng(0)
    for mu, sd in ((0.0, 1.0), (9.5, 1.0), (-10.5, 0.7), (12.0, 0.4), (3.0, 5.0)):
        x = np.clip(rng.normal(mu, sd, 400_000), -10, 10)
        m, v = clipped_moments(np.array(mu), np.array(sd), 10.0)
        assert float(m) == pytest.approx(x.mean(), abs=4 * x.std() / 600 + 1e-6)
        assert float(v) == pytest.approx(x.var(), rel=0.02, abs=1e-6)


@pytest.mark.parametrize("name,truth", [
    ("large-delrin-fresh", dict(gain_factor=1.22, dx_mm=2.1, dy_mm=-1.3, dz_mm=-1.5, misalign_um=8.0)),
    ("small-steel-fresh", dict(gain_factor=0.85, dx_mm=-1.2, dy_mm=0.8, dz_mm=1.0, misalign_um=-6.0)),
    ("large-steel-salt", dict(gain_factor=1.4, dx_mm=0.7, dy_mm=1.9, dz_mm=-2.0, misalign_um=12.0)),
])
def test_known_parameters_are_recovered_within_their_uncertainty(name, truth):
    true_scene = parse_scene(truth_text(name, **truth), source="truth")
    img = record(true_scene)
    cal = calibrate(load_scene(name), img)
    t = true_scene.objects[0].position_m
    want = {"amplifier.gain": true_scene.amplifier.gain, "amplifier.output_noise_mv": 400.0,
            "target.x_mm": t[0] * 1e3, "target.y_mm": t[1] * 1e3, "target.z_mm": t[2] * 1e3,
            "imperfections.sensor_misalignment_um": truth["misalign_um"]}
    for key, value in want.items():
        got = cal.params[key]
        assert got["sd"] is not None and got["sd"] > 0, (key, got)
        assert abs(got["value"] - value) <= 4 * got["sd"], (key, got, value)
    assert 0.8 < cal.residual < 1.25
    # the stated uncertainties are small enough to matter: mm-level placement, a few % of gain
    assert cal.params["target.x_mm"]["sd"] < 0.3 and cal.params["amplifier.gain"]["sd"] < 0.05 * want["amplifier.gain"]


def test_the_command_writes_a_scene_that_records_the_input_image(tmp_path, capsys):
    true_scene = parse_scene(truth_text("large-delrin-fresh", gain_factor=1.3, dx_mm=1.5, dy_mm=2.0, dz_mm=1.0,
                                        misalign_um=5.0), source="truth")
    path = record(true_scene).save(tmp_path / "rig.npz")
    out = tmp_path / "cal.toml"
    code = main(["calibrate", dipole_file(tmp_path, "large-delrin-fresh"), "--image", str(path), "--out", str(out),
                 "--json"])
    res = json.loads(capsys.readouterr().out)
    assert code == 0 and set(res) == {"params", "residual", "warnings"}
    assert {"amplifier.gain", "target.x_mm"} <= set(res["params"]) and set(res["params"]["target.x_mm"]) == {"value", "sd"}
    fitted = parse_scene(out.read_text(), source=str(out))           # it loads
    image = load_image(path)
    # and it explains the input image down to its noise, where the nominal scene does not (the
    # carriage positions are the recording's: the nominal truth less the grid)
    nominal = load_scene("large-delrin-fresh")
    grid = ImageFit(nominal, image, ())
    assert grid.residual(fitted) < 1.3
    assert grid.residual(nominal) > 3.0


def test_bad_free_keys_and_an_image_of_another_setup_are_usage_errors(tmp_path, capsys):
    img = record(load_scene("large-delrin-fresh").as_ideal()).save(tmp_path / "i.npz")
    assert main(["calibrate", "large-delrin-fresh", "--image", str(img), "--free", "amplifier.gian"]) == 2
    assert "--free" in capsys.readouterr().err
    assert main(["calibrate", "global-six-cylinders", "--image", str(img)]) == 2
    assert "another setup" in capsys.readouterr().err or "map" in capsys.readouterr().err


@pytest.mark.slow
def test_calibrate_through_the_virtual_rig(tmp_path):
    """Record on the rig (a virtual one serving a rig that differs from the scene), then fit."""
    truth = tmp_path / "truth.toml"
    truth.write_text(truth_text("large-delrin-fresh", gain_factor=0.8, dx_mm=-1.5, dy_mm=1.0, dz_mm=0.5,
                                misalign_um=10.0))
    cfg = tmp_path / "rig.toml"
    rig = subprocess.Popen([*CLI, "virtual-rig", str(truth), "--backend", "model", "--write-config", str(cfg)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not cfg.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert cfg.exists(), rig.stderr.read() if rig.poll() is not None else "virtual-rig did not start"
        rec = run_cli("image", "large-delrin-fresh", "--backend", "rig", "--rig", str(cfg), "--out",
                      str(tmp_path / "rig.npz"), "--step-mm", "8", "--no-progress")
        assert rec.returncode == 0, rec.stderr
    finally:
        rig.terminate()
        rig.wait(20)
    fit = run_cli("calibrate", "large-delrin-fresh", "--image", str(tmp_path / "rig.npz"), "--json")
    assert fit.returncode == 0, fit.stderr
    p = json.loads(fit.stdout)["params"]
    true_gain = load_scene("large-delrin-fresh").amplifier.gain * 0.8
    for key, value in (("amplifier.gain", true_gain), ("target.x_mm", -1.5), ("target.y_mm", 1.0),
                       ("imperfections.sensor_misalignment_um", 10.0)):
        assert abs(p[key]["value"] - value) <= 4 * p[key]["sd"], (key, p[key], value)
