import json

import numpy as np
import pytest

from electrolocation.twin.field import FieldModel
from electrolocation.models.scene import load_scene
from tests.helpers import cli, run_cli


def test_scenes_lists_builtins():
    out = run_cli("scenes", check=True).stdout.splitlines()
    assert any(line.startswith("large-delrin-fresh") for line in out)
    assert len(out) >= 9


def test_reading_json_noise_free_matches_field_model():
    p = run_cli("reading", "large-steel-fresh", "--at", "30,-22", "--noise-free", "--json", "--ideal", check=True)
    d = json.loads(p.stdout)
    s = load_scene("large-steel-fresh")
    sig = FieldModel(s).carriage_signal_v(np.array([[0.030, -0.022]]))[0]
    assert d["volts"] == pytest.approx(np.clip(s.amplifier.gain * sig, -10, 10))
    assert d["saturated"] is (abs(d["volts"]) >= 10)


# The readings and refusals below run the same command line in this process (tests.helpers.cli):
# the exit status and streams a child would give, without an interpreter's start-up each.

def _reading_json(capsys, *argv):
    code, out, err = cli(capsys, "reading", *argv)
    assert code == 0, err
    return json.loads(out)


def test_reading_on_symmetry_axis_is_zero(capsys):
    d = _reading_json(capsys, "large-steel-fresh", "--at", "0,33", "--noise-free", "--json", "--ideal")
    assert d["volts"] == pytest.approx(0.0, abs=1e-9)


def test_reading_saturates_near_metal(capsys):
    d = _reading_json(capsys, "large-steel-fresh", "--at", "10,15", "--noise-free", "--json")
    assert d["saturated"] is True and abs(d["volts"]) == 10.0


def test_reading_bad_position_is_clear(capsys):
    code, _, err = cli(capsys, "reading", "large-steel-fresh", "--at", "1000,0")
    assert code == 2 and "outside the tank" in err
    code, _, err = cli(capsys, "reading", "large-steel-fresh", "--at", "abc")
    assert code == 2 and "X_MM,Y_MM" in err


def test_bad_scene_file_is_one_clear_line(capsys, tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[water]\nconductivity_us_per_cm = -3\ndepth_mm = 160\n")
    code, _, err = cli(capsys, "reading", str(f), "--at", "0,0")
    assert code == 2
    assert "broken.toml" in err and "Traceback" not in err


def test_image_npz_round_trip(tmp_path):
    out, png = tmp_path / "img.npz", tmp_path / "img.png"
    run_cli("image", "small-steel-fresh", "--out", str(out), "--step-mm", "8", "--readings", "4",
            "--backend", "model", "--png", str(png), check=True)
    z = np.load(out)
    assert set(z.files) >= {"x_mm", "y_mm", "ave_v", "var_v", "scene"}
    assert z["x_mm"].ndim == 1 and z["ave_v"].shape == (len(z["x_mm"]), len(z["y_mm"]))
    np.testing.assert_allclose(z["x_mm"], np.arange(-40, 41, 8))
    assert "small-steel-fresh" in str(z["scene"])
    # the image is antisymmetric under x -> -x (a reflection swaps the lobes' signs)
    ave = z["ave_v"]
    assert np.corrcoef(ave.ravel(), -ave[::-1, :].ravel())[0, 1] > 0.9
    assert png.stat().st_size > 10_000


def test_view_without_display_says_so_in_one_line(monkeypatch):
    import os
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p = run_cli("view", "large-steel-fresh", env=env)
    assert p.returncode == 1
    assert p.stderr.strip().count("\n") == 0 and "no display" in p.stderr and "--png" in p.stderr
