"""The estimator's one configuration (estimator.config), its profiles (models/profiles) and its
command line (--profile, --config, --set, the shortcuts)."""

from __future__ import annotations

import json

import pytest

from electrolocation.estimator.config import KEYS, ConfigError, EstimatorConfig
from electrolocation.lab.profiles import load_profile
from tests.helpers import cli


def test_the_defaults_are_the_papers_protocol():
    """Paper IV and V-D: M = 2500, one reading a step, a 1 mm jitter, stop at sqrt(trace P) <= 10 mm,
    35 steps, a failure beyond 15 mm; the paper profile writes the same out."""
    c = EstimatorConfig()
    assert (c.n_particles, c.n_readings, c.jitter_mm, c.stop_spread_mm, c.max_steps, c.fail_error_mm) == \
        (2500, 1, 1.0, 10.0, 35, 15.0)
    assert (c.stop_rule, c.jitter, c.gain_factors, c.controller) == ("trace", "fixed", (1.0,), "min-variance")
    paper, compare, _ = load_profile("paper")
    assert paper == c and compare == ("random-walk", "min-variance")


def test_the_precise_profile_is_the_measured_configuration():
    """docs/estimator.md's: info-gain with gains 1 and 0.1, resample-move, the unimodal stop at 0.35 mm,
    the image refined to 1 mm and the height in the belief at 1 mm; everything else the paper's."""
    p, compare, _ = load_profile("precise")
    assert compare == ("info-gain",)
    assert p.differences(EstimatorConfig()) == ["controller", "stop_rule", "stop_spread_mm", "jitter", "gain_factors",
                                                "depth_sd_mm", "image_step_mm"]
    assert (p.controller, p.stop_rule, p.stop_spread_mm, p.jitter, p.gain_factors, p.depth_sd_mm, p.image_step_mm) == \
        ("info-gain", "unimodal", 0.35, "move", (1.0, 0.1), 1.0, 1.0)


def test_a_dict_round_trips_and_strings_are_parsed():
    c = EstimatorConfig.from_dict({"n_particles": "300", "stop_spread_mm": "2.5", "gain_factors": "0.1,1",
                                   "paper_filter": "true"})
    assert (c.n_particles, c.stop_spread_mm, c.gain_factors, c.paper_filter) == (300, 2.5, (1.0, 0.1), True)
    assert EstimatorConfig.from_dict(c.to_dict()) == c
    assert json.loads(json.dumps(c.to_dict())) == c.to_dict()        # run.json holds it as written
    assert c.stop_spread_m == 2.5e-3 and c.jitter_m == 1e-3


@pytest.mark.parametrize("values,needle", [
    ({"n_particle": 10}, "no estimator setting 'n_particle'"),
    ({"n_particles": 5}, "n_particles must be >= 10"),
    ({"n_particles": 2.5}, "n_particles must be a whole number"),
    ({"stop_spread_mm": 0}, "stop_spread_mm must be a finite number > 0"),
    ({"jitter": "wide"}, "jitter must be one of fixed, adaptive, move"),
    ({"gain_factors": [0.5]}, "must include 1"),
    ({"gain_factors": [1, 0.5, 0.5]}, "repeated"),
    ({"paper_filter": "maybe"}, "paper_filter must be true or false"),
    ({"clutter": "known", "gain_factors": [1, 0.1]}, "do not combine"),
    ({"clutter": "ignore", "depth_sd_mm": 1}, "do not combine"),
    ({"clutter": "unknown", "image_step_mm": 1}, "do not combine"),
])
def test_a_bad_setting_is_named(values, needle):
    with pytest.raises(ConfigError, match="run.toml") as info:
        EstimatorConfig.from_dict(values, source="run.toml")
    assert needle in str(info.value)


def test_every_key_is_a_set_option_and_in_the_docs():
    from pathlib import Path
    doc = (Path(__file__).resolve().parents[2] / "docs" / "estimator.md").read_text(encoding="utf-8")
    assert [k for k in KEYS if f"`{k}`" not in doc] == []


@pytest.mark.parametrize("extra,needle", [
    (["--set", "bogus=1"], "--set bogus=1: no estimator setting 'bogus'"),
    (["--set", "n_particles"], "expected KEY=VALUE"),
    (["--set", "clutter=known", "--profile", "precise"], "do not combine"),
    (["--config", "missing.toml"], "missing.toml"),
])
def test_bad_settings_on_the_command_line_exit_2_in_one_line(capsys, tmp_path, extra, needle):
    code, out, err = cli(capsys, "table1", "--backend", "model", "--out", str(tmp_path / "o"), *extra)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and needle in lines[0], err
    assert not (tmp_path / "o").exists()


def test_a_config_file_and_set_override_the_profile_in_order(capsys, tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text('stop_spread_mm = 4.0\njitter = "adaptive"\nn_particles = 400\n', encoding="utf-8")
    base = ["locate", "small-steel-fresh", "--backend", "model", "--json", "--seed", "1"]
    code, out, err = cli(capsys, *base, "--config", str(path), "--set", "stop_spread_mm=6", "--particles", "300")
    assert code == 0, err
    rec = json.loads(out)
    assert (rec["stop_mm"], rec["jitter"], rec["controller"]) == (6.0, "adaptive", "min-variance")
    # the same run, given as --set alone, is the same trial
    code, out2, err = cli(capsys, *base, "--set", "jitter=adaptive", "--set", "stop_spread_mm=6",
                          "--set", "n_particles=300")
    assert code == 0 and json.loads(out2)["path_mm"] == rec["path_mm"]


def test_resume_with_another_config_is_refused_naming_the_key(capsys, tmp_path):
    base = ["table1", "--backend", "model", "--conditions", "small-steel-fresh", "--trials", "1",
            "--particles", "200", "--controller", "random-walk", "--no-progress", "--out", str(tmp_path / "o")]
    code, _, err = cli(capsys, *base)
    assert code == 0, err
    run = json.loads((tmp_path / "o" / "run.json").read_text())
    assert run["estimator"]["n_particles"] == 200 and "controller" not in run["estimator"]
    code, _, err = cli(capsys, *base, "--resume", "--set", "stop_spread_mm=5")
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "estimator.stop_spread_mm: 10.0 -> 5.0" in lines[0], err
    code, _, err = cli(capsys, *base, "--resume")          # the same config carries on
    assert code == 0, err


def test_locate_help_speaks_of_each_profiles_stop_rule(capsys):
    code, out, _ = cli(capsys, "locate", "--help")
    text = " ".join(out.split())
    assert "sqrt(trace P) <= 0.35 mm and the cloud is one mode" in text
    assert "sqrt(trace P) <= 10 mm" in text



def test_n_moves_reaches_the_filter_and_only_resample_move_uses_it(capsys):
    """``n_moves``: the resample-move steps per resampling. The default (3) is the filter's own, so
    ``--set n_moves=3`` is the run without it, step for step; one move a resampling is another run;
    with the paper's fixed jitter nothing moves, so n_moves changes nothing."""
    import numpy as np

    from electrolocation.estimator.loop import new_filter
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    scene = load_scene("small-steel-fresh")
    pf = new_filter(model_image(scene), scene.prior_box, np.random.default_rng(0),
                    EstimatorConfig(jitter="move", n_moves=5, n_particles=100))
    assert pf.n_moves == 5
    base = ["locate", "small-steel-fresh", "--backend", "model", "--json", "--seed", "2", "--particles", "400"]

    def run(*extra):
        code, out, err = cli(capsys, *base, *extra)
        assert code == 0, err
        return json.loads(out)["path_mm"]
    move = run("--set", "jitter=move")
    assert run("--set", "jitter=move", "--set", "n_moves=3") == move
    assert run("--set", "jitter=move", "--set", "n_moves=1") != move
    assert run("--set", "n_moves=1") == run()
