"""The estimator's commands, run as a user would (a child process, the model backend); the checks of
bad input run the same command line in this process (``tests.helpers.cli``: the exit status and
stderr the child would give, without its interpreter's start-up)."""

import json

import pytest

from tests.helpers import cli, run_cli


def test_locate_json_and_png(capsys, tmp_path):
    png = tmp_path / "seq.png"
    r = run_cli("locate", "large-steel-fresh", "--controller", "min-variance", "--backend", "model",
                "--seed", "3", "--start", "30,-20", "--json", "--png", str(png))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in ("steps", "error_mm", "success", "estimate_mm", "path_mm", "readings_v", "move_time_s",
                "measure_time_s", "controller", "scene", "seed", "start_mm"):
        assert key in out
    assert out["path_mm"][0] == [30.0, -20.0]
    assert len(out["readings_v"]) == out["steps"] == len(out["path_mm"])
    assert png.stat().st_size > 10_000
    code, again, err = cli(capsys, "locate", "large-steel-fresh", "--controller", "min-variance", "--backend", "model",
                           "--seed", "3", "--start", "30,-20", "--json")      # the same run in this process
    assert code == 0, err
    assert json.loads(again) == out


def test_locate_unknown_scene_and_missing_backend_say_so():
    r = run_cli("locate", "no-such-scene", "--backend", "model")
    assert r.returncode == 2 and "no-such-scene" in r.stderr
    r = run_cli("locate", "--help")
    assert "--rrd" in r.stdout and "--controller" in r.stdout


def test_table_writes_files_and_resumes(capsys, tmp_path):
    out = tmp_path / "t"
    args = ("table1", "--backend", "model", "--trials", "2", "--particles", "400", "--workers", "1",
            "--conditions", "small-steel-fresh", "--out", str(out), "--no-progress")
    r = run_cli(*args)
    assert r.returncode == 0, r.stderr
    lines = (out / "trials.jsonl").read_text().splitlines()
    assert len(lines) == 4
    recs = [json.loads(line) for line in lines]
    assert {t["controller"] for t in recs} == {"random-walk", "min-variance"}
    # the same two starts for both controllers
    by = {}
    for t in recs:
        by.setdefault(t["start_index"], set()).add(tuple(t["start_mm"]))
    assert all(len(v) == 1 for v in by.values())
    for name in ("table1.md", "table1.csv", "images.png", "summary.png", "images/small-steel-fresh.npz"):
        assert (out / name).exists(), name
    assert "Small S" in (out / "table1.md").read_text()
    code, _, err = cli(capsys, *args, "--resume")         # resumed in this process
    assert code == 0, err
    assert (out / "trials.jsonl").read_text().splitlines() == lines     # nothing re-run


@pytest.mark.slow
def test_demo_runs(tmp_path):
    r = run_cli("demo", "--backend", "model", "--out", str(tmp_path / "d"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "d" / "localisation.png").exists() and (tmp_path / "d" / "image.png").exists()


@pytest.mark.slow
def test_a_condition_draws_the_same_trials_alone_or_with_others(tmp_path):
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.lab.experiments import run_table
    kw = dict(trials=2, backend="model", progress=False,
              configs=[EstimatorConfig(controller=c, n_particles=300) for c in ("random-walk", "min-variance")])
    both = run_table(("small-steel-fresh", "large-delrin-fresh"), tmp_path / "both", **kw)["trials"]
    alone = run_table(("large-delrin-fresh",), tmp_path / "alone", **kw)["trials"]
    pick = {t["key"]: (t["start_mm"], t["steps"], t["estimate_mm"]) for t in both
            if t["condition"] == "large-delrin-fresh"}
    assert pick == {t["key"]: (t["start_mm"], t["steps"], t["estimate_mm"]) for t in alone}


@pytest.mark.parametrize("argv,needle,code", [
    (["locate", "large-delrin-fresh", "--image", "nothere.npz"], "no such electric image", 2),
    (["locate", "large-delrin-fresh", "--start", "500,0", "--backend", "model"],
     "--start 500,0: the carriage start is outside the workspace", 2),
    (["locate", "large-delrin-fresh", "--start", "500,0", "--image", "record", "--backend", "model"],
     "--start 500,0", 2),                  # refused before the image is surveyed
    (["locate", "large-delrin-fresh", "--particles", "0", "--backend", "model"], "--particles: must be >= 10", 2),
    (["locate", "large-delrin-fresh", "--backend", "model", "--rrd", "."], "--rrd '.': is a folder", 2),
    (["table1", "--conditions", "large-delrn-fresh", "--backend", "model"], "large-delrn-fresh", 2),
    (["table1", "--trials", "0", "--backend", "model"], "--trials: must be >= 1", 2),
])
def test_bad_input_gives_one_line_not_a_traceback(capsys, tmp_path, argv, needle, code):
    # in this process: an exception would fail the test where the child process printed a traceback
    got, _, err = cli(capsys, *argv, *(["--out", str(tmp_path / "o")] if argv[0] == "table1" else []))
    assert got == code, err
    assert needle in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_a_start_outside_the_rigs_workspace_is_refused_before_anything_connects(capsys, tmp_path):
    # the rig's [workspace] (tank x in [-60, 0] mm here) is narrower than the scene's: a start in
    # the scene's but not the rig's is refused at once, naming the file, before any survey or port
    from pathlib import Path
    example = Path(__file__).resolve().parents[2] / "hardware" / "rig.example.toml"
    rig = tmp_path / "narrow.toml"
    rig.write_text(example.read_text().replace("x_mm = [-270.0, -150.0]", "x_mm = [-270.0, -210.0]"))
    code, _, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "rig", "--rig", str(rig), "--start", "30,0",
                       "--image", "record")
    assert code == 2, err
    assert "--start 30,0" in err and str(rig) in err and "[workspace]" in err, err


def test_two_runs_cannot_share_an_output_folder(tmp_path):
    from electrolocation.estimator.backend import UsageError
    from electrolocation.lab.experiments import TrialLog
    first = TrialLog(tmp_path, resume=False)
    with pytest.raises(UsageError, match="in use by another run"):
        TrialLog(tmp_path, resume=True)
    del first


@pytest.mark.slow
def test_table_resume_with_another_seed_is_refused_and_fewer_starts_reported(tmp_path):
    from electrolocation.estimator.backend import UsageError
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.lab.experiments import run_table
    kw = dict(backend="model", progress=False,
              configs=[EstimatorConfig(controller=c, n_particles=200) for c in ("random-walk", "min-variance")])
    run_table(("large-delrin-fresh",), tmp_path, trials=2, seed=0, **kw)
    with pytest.raises(UsageError, match="seed"):
        run_table(("large-delrin-fresh",), tmp_path, trials=2, seed=5, resume=True, **kw)
    fewer = run_table(("large-delrin-fresh",), tmp_path, trials=1, seed=0, resume=True, **kw)
    assert len(fewer["trials"]) == 2 and all(t["start_index"] == 0 for t in fewer["trials"])
