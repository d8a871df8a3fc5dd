"""What a new user hit (issue 32): negative seeds, damaged images, silent overwrites, options
that were ignored, output that was not JSON, and messages that misled."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import cli, no_work, rig_check  # noqa: F401 (a fixture)

ROOT = Path(__file__).resolve().parents[2]


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ----------------------------------------------------------------- 2. a negative seed

@pytest.mark.parametrize("argv", [
    ["reading", "large-delrin-fresh", "--at", "0,0"],
    ["locate", "large-delrin-fresh", "--backend", "model"],
    ["demo", "--backend", "model", "--out", "{tmp}/d"],
    ["image", "large-delrin-fresh", "--backend", "model", "--out", "{tmp}/i.npz"],
    ["map", "global-six-cylinders"],
    ["virtual-rig", "small-delrin-fresh", "--backend", "model"],
    ["table1", "--backend", "model", "--trials", "1", "--out", "{tmp}/t"],
    ["table2", "--backend", "model", "--trials", "1", "--out", "{tmp}/t"],
    ["evaluate", "min-variance", "--out", "{tmp}/e"],
])
def test_a_negative_seed_is_refused_in_one_line_before_any_work(capsys, tmp_path, no_work, argv):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code, out, err = cli(capsys, *argv, "--seed", "-1")
    line = _one_line(err)
    assert code == 2 and "--seed" in line and ">= 0" in line and "-1" in line
    assert list(tmp_path.iterdir()) == []          # no run.json, failed.jsonl or image left behind


# ----------------------------------------------------------------- 3. a damaged image

def _damaged_images(tmp_path) -> dict[str, str]:
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    good = model_image(load_scene("large-delrin-fresh")).save(tmp_path / "good.npz")
    data = Path(good).read_bytes()
    corrupt = bytearray(data)
    i = len(corrupt) // 3
    corrupt[i:i + 64] = bytes(64)                   # inside a member: the zip's CRC no longer matches
    files = {"truncated": data[:len(data) // 2], "corrupted": bytes(corrupt), "empty": b""}
    out = {}
    for name, blob in files.items():
        (tmp_path / f"{name}.npz").write_bytes(blob)
        out[name] = str(tmp_path / f"{name}.npz")
    return out


@pytest.mark.parametrize("damage", ["truncated", "corrupted", "empty"])
@pytest.mark.parametrize("argv", [
    ["locate", "large-delrin-fresh", "--backend", "model", "--image"],
    ["demo", "--backend", "model", "--out", "{tmp}/d", "--image"],
    ["calibrate", "large-delrin-fresh", "--image"],
])
def test_a_damaged_image_is_refused_in_one_line(capsys, tmp_path, no_work, damage, argv):
    path = _damaged_images(tmp_path)[damage]
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code, _, err = cli(capsys, *argv, path)
    line = _one_line(err)
    assert code == 2 and path in line and "damaged" in line
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("key", ["ave_v", "x_mm"])
def test_an_image_with_text_for_numbers_is_refused_in_one_line(capsys, tmp_path, no_work, key):
    """An npz whose arrays are text (a hand-made file) is named, not a TypeError traceback."""
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    good = model_image(load_scene("large-delrin-fresh")).save(tmp_path / "good.npz")
    data = dict(np.load(good))
    data[key] = data[key].astype(str)
    bad = tmp_path / "text.npz"
    np.savez(bad, **data)
    code, _, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--image", str(bad))
    line = _one_line(err)
    assert code == 2 and str(bad) in line and key in line and "not numbers" in line


# ----------------------------------------------------------------- 12. strict JSON everywhere

def _refuse_constant(name):
    raise ValueError(f"not JSON: {name}")


def strict(text: str):
    """``json.loads`` that refuses NaN, Infinity and -Infinity (Python's json accepts them)."""
    return json.loads(text, parse_constant=_refuse_constant)


def _walk(obj):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _walk(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _walk(v)
    else:
        yield obj


def test_the_strict_parser_refuses_what_python_writes_for_nan():
    for bad in ('{"a": NaN}', '[Infinity]', '[-Infinity]'):
        with pytest.raises(ValueError):
            strict(bad)
    assert strict('{"a": null}') == {"a": None}


def test_json_text_writes_non_finite_numbers_as_null():
    from electrolocation.lab.outputs import json_text
    obj = {"nan": math.nan, "inf": np.float64("inf"), "ninf": -math.inf, "ok": np.float32(1.5), "n": np.int64(3),
           "arr": np.array([1.0, np.nan]), "nested": [{"x": (np.nan, 2)}], "flag": np.bool_(True)}
    back = strict(json_text(obj))
    assert back == {"nan": None, "inf": None, "ninf": None, "ok": 1.5, "n": 3, "arr": [1.0, None],
                    "nested": [{"x": [None, 2]}], "flag": True}


def test_nothing_in_lab_writes_json_but_through_json_text():
    """One function turns non-finite floats into null; every writer goes through it (the commands'
    and the examples' a user runs; bench/ keeps its own files)."""
    offenders = [f"{p.relative_to(ROOT)}:{i}"
                 for p in sorted([*(ROOT / "lab").rglob("*.py"), *(ROOT / "examples").rglob("*.py")])
                 for i, line in enumerate(p.read_text().splitlines(), 1)
                 if re.search(r"\bjson\.dumps?\(", line) and p.name != "outputs.py"]
    assert not offenders, offenders


@pytest.mark.parametrize("argv", [
    ["reading", "large-delrin-fresh", "--at", "-30,10"],
    ["locate", "large-delrin-fresh", "--backend", "model", "--particles", "300"],
    ["map", "global-six-cylinders", "--steps", "10"],          # few readings: nothing matched, no mean error
])
def test_every_json_option_prints_strict_json(capsys, argv):
    code, out, err = cli(capsys, *argv, "--json")
    assert code in (0, 1), err
    strict(out)


def test_map_json_says_null_for_a_mean_error_of_no_matched_object():
    """A map that matched nothing has no mean error: null in its JSON (it was NaN). The score of
    an empty map, written as map --json writes it."""
    import numpy as np

    from electrolocation.lab.mapping import score
    from electrolocation.lab.outputs import json_text
    s = strict(json_text({"score": score(np.empty((0, 2)), np.array([[10.0, -20.0], [30.0, 5.0]]))}))["score"]
    assert s["matched"] == 0 and s["mean_error_mm"] is None and s["precision"] is None and s["recall"] == 0.0


def test_calibrate_json_is_strict(capsys, tmp_path):
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    img = model_image(load_scene("large-delrin-fresh")).save(tmp_path / "i.npz")
    code, out, err = cli(capsys, "calibrate", "large-delrin-fresh", "--image", str(img), "--json")
    assert code == 0, err
    assert "params" in strict(out)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """``demo --backend model --image model`` once for the tests that read it: (exit status, stdout,
    stderr, its --out folder)."""
    folder = tmp_path_factory.mktemp("demo") / "d"
    return (*cli(None, "demo", "--backend", "model", "--image", "model", "--out", str(folder)), folder)


def test_demo_result_json_is_strict(demo_run):
    code, _, err, folder = demo_run
    assert code in (0, 1), err
    strict((folder / "result.json").read_text())


def test_a_tables_run_json_and_trials_are_strict(capsys, tmp_path):
    code, _, err = cli(capsys, "table1", "--backend", "model", "--trials", "1", "--out", str(tmp_path / "t"),
                       "--conditions", "small-steel-fresh", "--controllers", "min-variance", "--particles", "200",
                       "--no-progress")
    assert code == 0, err
    strict((tmp_path / "t" / "run.json").read_text())
    for line in (tmp_path / "t" / "trials.jsonl").read_text().splitlines():
        strict(line)


def test_a_trial_log_writes_nan_as_null(tmp_path):
    """A trial whose truth is unknown (a rig) has no error: its record says null, and reads back."""
    from electrolocation.lab.experiments import TrialLog
    log = TrialLog(tmp_path, resume=False, manifest={"x": math.nan})
    with log:
        log.write("a/000/min-variance", {"key": "a/000/min-variance", "error_mm": math.nan, "spread_mm": math.inf})
    log.release()
    rec = strict((tmp_path / "trials.jsonl").read_text().splitlines()[0])
    assert rec["error_mm"] is None and rec["spread_mm"] is None
    strict((tmp_path / "run.json").read_text())


def test_evaluate_episodes_are_strict(capsys, tmp_path):
    pytest.importorskip("gymnasium")
    code, _, err = cli(capsys, "evaluate", "min-variance", "--episodes", "1", "--particles", "200",
                       "--out", str(tmp_path / "e"), "--no-progress")
    assert code == 0, err
    for line in (tmp_path / "e" / "episodes.jsonl").read_text().splitlines():
        strict(line)


# ----------------------------------------------------------------- 6. no silent overwrites

def test_image_over_an_existing_file_is_refused_without_overwrite(capsys, tmp_path, no_work):
    kept = tmp_path / "i.npz"
    kept.write_bytes(b"a four-minute survey")
    code, _, err = cli(capsys, "image", "small-steel-fresh", "--backend", "model", "--out", str(kept))
    line = _one_line(err)
    assert code == 2 and "--overwrite" in line and str(kept) in line
    assert kept.read_bytes() == b"a four-minute survey"


def test_image_overwrite_replaces_the_file(capsys, tmp_path):
    from electrolocation.estimator.image import ElectricImage
    out = tmp_path / "i.npz"
    out.write_bytes(b"old")
    code, _, err = cli(capsys, "image", "small-steel-fresh", "--backend", "model", "--out", str(out), "--step-mm",
                       "20", "--readings", "2", "--no-progress", "--overwrite")
    assert code == 0, err
    assert ElectricImage.load(out).ave_v.shape == (5, 5)


@pytest.mark.parametrize("name", ["result.json", "image.png", "localisation.png"])
def test_a_second_demo_into_the_same_folder_is_refused_without_overwrite(capsys, tmp_path, no_work, name):
    out = tmp_path / "d"
    out.mkdir()
    (out / name).write_text("the first demo's")
    code, _, err = cli(capsys, "demo", "--backend", "model", "--out", str(out))
    line = _one_line(err)
    assert code == 2 and "--overwrite" in line and str(out) in line
    assert (out / name).read_text() == "the first demo's"


def test_demo_overwrite_replaces_the_first_demo(capsys, tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / "result.json").write_text("{}")
    code, _, err = cli(capsys, "demo", "--backend", "model", "--image", "model", "--out", str(out), "--overwrite")
    assert code in (0, 1), err
    assert "steps" in strict((out / "result.json").read_text())


def test_evaluate_still_refuses_a_folder_with_an_evaluation(capsys, tmp_path, no_work):
    pytest.importorskip("gymnasium")
    (tmp_path / "episodes.jsonl").write_text("{}\n")
    code, _, err = cli(capsys, "evaluate", "min-variance", "--out", str(tmp_path))
    assert code == 2 and "--overwrite" in _one_line(err) and "evaluation" in err


# ----------------------------------------------------------------- 4. image --out names the file written

@pytest.mark.parametrize("name", ["x.txt", "x", "x.npz.bak"])
def test_image_out_without_npz_is_refused_before_the_survey(capsys, tmp_path, no_work, name):
    code, _, err = cli(capsys, "image", "small-steel-fresh", "--backend", "model", "--out", str(tmp_path / name))
    line = _one_line(err)
    assert code == 2 and ".npz" in line and name in line
    assert list(tmp_path.iterdir()) == []


def test_image_says_the_file_it_wrote(capsys, tmp_path):
    out = tmp_path / "x.npz"
    code, stdout, err = cli(capsys, "image", "small-steel-fresh", "--backend", "model", "--out", str(out),
                            "--step-mm", "20", "--readings", "2", "--no-progress")
    assert code == 0, err
    assert f"wrote {out} " in stdout and out.exists() and [p.name for p in tmp_path.iterdir()] == ["x.npz"]


# ----------------------------------------------------------------- 9. a FAILURE's exit status

def test_a_localisation_failure_is_a_result_exit_0_with_success_false(capsys):
    """It cannot stop (a 0.01 mm stop threshold): FAILURE after 35 steps, which the run reports,
    not a run that failed."""
    code, out, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--particles", "200",
                         "--set", "stop_spread_mm=0.01", "--json")
    res = strict(out)
    assert code == 0, err
    assert res["success"] is False and res["steps"] == 35


def test_the_readme_and_help_say_which_exit_code_a_script_tests(capsys):
    readme = " ".join((ROOT / "README.md").read_text().split())
    para = readme[readme.index("**Exit status**"):][:1600]
    assert "a trial could not be run" in para
    assert "FAILURE" in para and '`"success"`' in para and "exit `0`" in para
    for argv in ([ "--help"], ["locate", "--help"], ["demo", "--help"]):
        code, out, _ = cli(capsys, *argv)
        flat = " ".join(out.split())
        assert code == 0 and "FAILURE" in flat and '"success"' in flat and "0" in flat, argv


# ----------------------------------------------------------------- 5. --rig without --backend rig

@pytest.mark.parametrize("argv", [
    ["locate", "large-delrin-fresh"],
    ["locate", "large-delrin-fresh", "--backend", "model"],
    ["demo", "--out", "{tmp}/d"],
    ["image", "large-delrin-fresh", "--out", "{tmp}/i.npz"],
    ["map", "global-six-cylinders"],
    ["table1", "--trials", "1", "--out", "{tmp}/t"],
])
def test_rig_without_backend_rig_is_refused_not_ignored(capsys, tmp_path, no_work, argv):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    rig = str(ROOT / "hardware" / "rig.example.toml")
    code, _, err = cli(capsys, *argv, "--rig", rig)
    line = _one_line(err)
    assert code == 2 and "--rig" in line and "--backend rig" in line
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------- 7. --resume with other controllers

def _table_args(out, controllers, *extra):
    return ["table1", "--backend", "model", "--trials", "1", "--conditions", "small-steel-fresh", "--controllers",
            controllers, "--particles", "200", "--out", str(out), "--no-progress", *extra]


def test_a_resume_with_another_controller_keeps_the_earlier_rows(capsys, tmp_path):
    out = tmp_path / "t"
    code, _, err = cli(capsys, *_table_args(out, "random-walk,min-variance"))
    assert code == 0, err
    code, _, err = cli(capsys, *_table_args(out, "info-gain", "--resume"))
    assert code == 0, err
    assert "random-walk, min-variance" in err and "note" in err
    rows = [line.split(",") for line in (out / "table1.csv").read_text().splitlines()[1:]]
    assert [r[1] for r in rows] == ["random-walk", "min-variance", "info-gain"]
    assert all(r[2] == "1" for r in rows)                      # one trial each, none dropped
    trials = [strict(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert len({tuple(t["start_mm"]) for t in trials}) == 1     # one start, shared by the three
    md = (out / "table1.md").read_text()
    assert all(f"| {name} |" in md for name in ("rnd wlk", "min var", "info gain"))


# ----------------------------------------------------------------- 8. the README's Python scores as the CLI does

def test_the_readmes_python_example_scores_against_the_target_as_placed(tmp_path, monkeypatch):
    """The CLI scores against the backend's truth (lab.backends.truth_of: the target as the run's
    imperfections placed it); the README's snippet must too, or its error is another number."""
    readme = (ROOT / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", readme[readme.index("### From Python"):], re.S).group(1)
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    from electrolocation.lab.backends import truth_of
    backend, scene, result = ns["backend"], ns["scene"], ns["result"]
    placed = truth_of(backend, scene)
    assert np.linalg.norm(placed - scene.truth_xy_m) > 1e-4        # the placement moved it: the two differ
    assert result.error_m == pytest.approx(np.linalg.norm(result.estimate_m - placed), abs=1e-12)


# ----------------------------------------------------------------- 11. a scene of the other table's task

@pytest.mark.parametrize("table,cond,task", [("table1", "global-six-cylinders", "map"),
                                             ("table2", "large-delrin-fresh", "target"),
                                             ("table2", "global-six-cylinders,small-steel-fresh", "target")])
def test_a_table_refuses_a_scene_of_the_other_task(capsys, tmp_path, no_work, table, cond, task):
    code, _, err = cli(capsys, table, "--backend", "model", "--trials", "1", "--conditions", cond,
                       "--out", str(tmp_path / "t"))
    line = _one_line(err)
    assert code == 2 and f"a {task} scene" in line and table in line
    assert not (tmp_path / "t").exists()            # no run.json, no images/


# ----------------------------------------------------------------- 10. the grid step, 14. the survey said first

def test_a_step_that_divides_the_width_is_used_as_asked(capsys, tmp_path):
    from electrolocation.estimator.image import ElectricImage
    out = tmp_path / "i.npz"
    code, stdout, err = cli(capsys, "image", "small-steel-fresh", "--backend", "model", "--step-mm", "16",
                            "--readings", "2", "--out", str(out), "--no-progress")
    assert code == 0, err
    img = ElectricImage.load(out)
    assert np.diff(img.x_m) == pytest.approx(0.016) and "note" not in err    # 80 mm / 16 mm = 5 steps
    assert "16 mm apart" in stdout


def test_a_step_that_does_not_divide_the_width_is_said_in_one_line(capsys, tmp_path):
    """small-steel-fresh's grid is +/-40 mm: 12 mm does not divide 80 mm; 7 steps of 80/7 mm do."""
    from electrolocation.estimator.image import ElectricImage
    from electrolocation.models.scene import load_scene
    width_mm = 2 * load_scene("small-steel-fresh").image_grid.half_width_m * 1e3
    used = width_mm / round(width_mm / 12)
    out = tmp_path / "i.npz"
    code, stdout, err = cli(capsys, "image", "small-steel-fresh", "--backend", "model", "--step-mm", "12",
                            "--readings", "2", "--out", str(out), "--no-progress")
    assert code == 0, err
    notes = [line for line in err.splitlines() if "does not divide" in line]
    assert len(notes) == 1 and "--step-mm 12" in notes[0] and f"{used:.4g} mm apart" in notes[0]
    assert np.diff(ElectricImage.load(out).x_m) * 1e3 == pytest.approx(used)
    assert f"{used:.4g} mm apart" in stdout


def test_image_help_gives_the_limits(capsys):
    code, out, _ = cli(capsys, "image", "--help")
    flat = " ".join(out.split())
    assert code == 0
    readings = flat[flat.rindex("--readings"):][:200]
    assert "at least 2" in readings
    step = flat[flat.rindex("--step-mm"):][:300]
    assert "> 0" in step and "at most the grid's width" in step


def test_a_survey_says_its_size_and_time_before_it_starts(capsys, tmp_path, monkeypatch):
    """0.5 mm over large-delrin-fresh's +/-60 mm: 241 x 241 = 58,081 points, each 10 readings of one
    measurement window (7 low-pass time constants); said before the first point is visited."""
    import electrolocation.estimator.survey as survey
    from electrolocation.models.scene import load_scene

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(survey, "record_image", interrupted)
    scene = load_scene("large-delrin-fresh")
    n = (round(2 * scene.image_grid.half_width_m / 0.5e-3) + 1) ** 2
    hours = n * 10 * 7 * scene.amplifier.lowpass_tau_s / 3600
    code, _, err = cli(capsys, "image", "large-delrin-fresh", "--backend", "model", "--step-mm", "0.5",
                       "--out", str(tmp_path / "i.npz"))
    assert code == 130
    first = err.splitlines()[0]
    assert n == 58081 and "58,081 points" in first and "10 readings" in first
    assert f"{hours:.1f} h" in first and "simulated here" in first
    assert "interrupted" in err.splitlines()[-1]


# ----------------------------------------------------------------- 13. what an option expects

@pytest.mark.parametrize("argv,option,expects", [
    (["reading", "large-delrin-fresh", "--at", "-30,10,5"], "--at", "X_MM,Y_MM"),
    (["locate", "large-delrin-fresh", "--backend", "model", "--start", "-20"], "--start", "X_MM,Y_MM"),
    (["map", "global-six-cylinders", "--start", "-20,1,2"], "--start", "X_MM,Y_MM"),
    (["view", "large-delrin-fresh", "--png", "{tmp}/v.png", "--size", "-5x5"], "--size", "16..1920 x 16..1080"),
    (["image", "large-delrin-fresh", "--out", "{tmp}/i.npz", "--step-mm", "-4x"], "--step-mm", "a number"),
])
def test_a_malformed_negative_value_gets_the_options_own_message(capsys, tmp_path, no_work, argv, option, expects):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code, _, err = cli(capsys, *argv)
    line = _one_line(err)
    assert code == 2 and option in line and expects in line and "expected one argument" not in line


# ----------------------------------------------------------------- 18. wording and messages

def test_counted_says_one_start_and_two_starts():
    from electrolocation.lab.stats import counted
    assert [counted(n, "start") for n in (0, 1, 2)] == ["0 starts", "1 start", "2 starts"]


def test_a_one_start_table_says_1_start(capsys, tmp_path):
    code, out, err = cli(capsys, *_table_args(tmp_path / "t", "min-variance"))
    assert code == 0, err
    title = (tmp_path / "t" / "table1.md").read_text().splitlines()[0]
    assert "1 start per condition" in title and "1 starts" not in title


def test_rig_check_says_no_minus_zero(capsys, tmp_path):
    code, out, err = rig_check(capsys, tmp_path, "--goto", "0,0", "--measure", "1")
    assert code == 0, err
    assert "reached tank (0.000, 0.000) mm" in out and "-0.000" not in out
    assert "1 reading:" in out


def test_mm3_rounds_a_tiny_negative_to_zero():
    from electrolocation.lab.commands.rig import _mm3
    assert _mm3(-0.0004, -1e-12) == "(0.000, 0.000)" and _mm3(-0.0006, 12.3456) == "(-0.001, 12.346)"


def test_the_imperfections_draw_is_not_called_rig_on_the_model_backend(capsys):
    code, out, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--particles", "300", "--json")
    res = strict(out)
    assert code == 0, err
    assert "rig" not in res and set(res["imperfections"]) >= {"placement_mm", "temperature_c", "baseline_uv"}


def test_the_demo_line_gives_the_cramer_rao_bound_as_locate_does(demo_run):
    code, out, err, folder = demo_run
    assert code in (0, 1), err
    res = strict((folder / "result.json").read_text())
    assert f"Cramer-Rao bound {res['crb_mm']:.2f} mm" in out.splitlines()[0]


@pytest.mark.parametrize("argv", [
    ["table1", "--backend", "model", "--trials", "1"],
    ["sweep", str(ROOT / "models" / "sweeps" / "gain-x-controller.toml")],
])
@pytest.mark.parametrize("made", [False, True])
def test_resume_into_a_folder_without_a_run_is_refused(capsys, tmp_path, no_work, argv, made):
    out = tmp_path / "typo"
    if made:
        out.mkdir()
    code, _, err = cli(capsys, *argv, "--out", str(out), "--resume")
    line = _one_line(err)
    assert code == 2 and "--resume" in line and str(out) in line
    assert out.exists() == made and (not made or list(out.iterdir()) == [])


@pytest.mark.parametrize("command", ["table1", "sweep"])
def test_ctrl_c_in_a_run_suggests_resume(capsys, tmp_path, monkeypatch, command):
    import electrolocation.lab.executors as executors
    import electrolocation.lab.experiments as experiments
    import electrolocation.lab.sweep as sweep

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(executors, "run_keyed", interrupted)
    monkeypatch.setattr(experiments, "run_keyed", interrupted)
    monkeypatch.setattr(sweep, "run_keyed", interrupted)
    argv = (["table1", "--backend", "model", "--trials", "1"] if command == "table1"
            else ["sweep", str(ROOT / "models" / "sweeps" / "gain-x-controller.toml")])
    code, _, err = cli(capsys, *argv, "--out", str(tmp_path / "t"), "--no-progress")
    assert code == 130
    last = err.strip().splitlines()[-1]
    assert "interrupted" in last and "--resume" in last and str(tmp_path / "t") in last


def test_ctrl_c_elsewhere_does_not_suggest_resume(capsys, monkeypatch):
    import electrolocation.lab.trial as trial

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(trial, "localise", interrupted)      # where run_trial looks it up
    code, _, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model")
    assert code == 130 and "interrupted" in err and "--resume" not in err


# ----------------------------------------------------------------- 16. the sweep speaks as the other commands do

SWEEP = """
[sweep]
scene = "large-delrin-fresh"
controllers = {controllers}
{extra}
trials = 1
image = "model"
"""


def _locate_controllers():
    """The names --controller takes (the config's, which every command checks against)."""
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.estimator.controllers import CONTROLLERS
    return tuple(c for c in CONTROLLERS if EstimatorConfig(controller=c).controller == c)


def test_the_sweep_takes_the_controllers_every_other_command_takes():
    from electrolocation.lab.sweep_spec import parse_sweep
    ctrls = list(_locate_controllers())
    assert "info-gain" in ctrls
    sweep = parse_sweep(SWEEP.format(controllers=json.dumps(ctrls), extra=""))
    assert list(sweep.controllers) == ctrls and sweep.method == "fast"


def test_the_sweeps_method_goes_to_every_trial_and_the_old_name_is_explained():
    from electrolocation.lab.sweep import sweep_specs
    from electrolocation.lab.sweep_spec import parse_sweep
    from electrolocation.models.scene import SceneError
    sweep = parse_sweep(SWEEP.format(controllers='["min-variance", "info-gain"]', extra='method = "exact"'))
    specs, _ = sweep_specs(sweep, {0: None})
    assert {(s.controller, s.config.method) for s in specs.values()} == {("min-variance", "exact"),
                                                                         ("info-gain", "exact")}
    with pytest.raises(SceneError, match='method = "exact"'):
        parse_sweep(SWEEP.format(controllers='["min-variance-exact"]', extra=""))
    with pytest.raises(SceneError, match="sweep.method"):
        parse_sweep(SWEEP.format(controllers='["min-variance"]', extra='method = "slow"'))


def test_the_readme_lists_every_sweep_grid_key():
    from electrolocation.models.scene import IMPERFECTION_KEYS
    readme = " ".join((ROOT / "README.md").read_text().split())
    section = readme[readme.index("A sweep file is a grid"):readme.index("## Learned policies")]
    missing = [k for k in IMPERFECTION_KEYS if f"imperfections.{k}" not in section and f"`.{k}`" not in section]
    assert not missing and "`imperfections.<key>`" in section
    assert all(c in section for c in _locate_controllers())


# ----------------------------------------------------------------- 17. the clutter scene's electrodes

def test_the_clutter_scenes_target_setup_is_table_ones():
    """clutter-20-large-delrin-fresh is Table I's large Delrin sphere with stones around it: the
    same electrodes (40 ohm tips) and so the same emitter current."""
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.field import emitter_current_a
    clutter, table1 = load_scene("clutter-20-large-delrin-fresh"), load_scene("large-delrin-fresh")
    assert clutter.electrodes.interface_impedance_ohm == 40.0
    assert clutter.electrodes == table1.electrodes and clutter.amplifier == table1.amplifier
    assert emitter_current_a(clutter) == emitter_current_a(table1)


# ----------------------------------------------------------------- 19. reading a recording back

def test_the_readmes_rrd_example_reads_back_what_locate_recorded(capsys, tmp_path, monkeypatch):
    """The README's example, run on a recording of `locate --rrd`: its steps, readings and final
    spread are the ones `locate --json` reports for the same run."""
    monkeypatch.chdir(tmp_path)
    code, out, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--particles", "300",
                         "--rrd", "run.rrd", "--json")
    assert code == 0, err
    res = strict(out)
    readme = (ROOT / "README.md").read_text()
    code_text = re.search(r"```python\n(.*?)```", readme[readme.index("### Reading a recording back"):], re.S).group(1)
    ns: dict = {}
    exec(compile(code_text, "README.md", "exec"), ns)
    printed = capsys.readouterr().out
    assert list(ns["steps"]) == list(range(res["steps"] + 1))          # the prior, then one update a step
    assert ns["volts"] == pytest.approx([v for r in res["readings_v"] for v in r])
    assert ns["spread"][-1] == pytest.approx(res["spread_mm"])
    assert f"{res['steps']} readings" in printed


def test_an_unfinished_recording_is_refused(tmp_path):
    from electrolocation.lab.rrd import IncompleteRecording, read_rrd
    src = tmp_path / "whole.rrd"
    import rerun as rr
    rec = rr.RecordingStream("electrolocation-test")
    rec.save(str(src))
    rec.log("x", rr.Scalars([1.0]))
    rec.flush()
    data = src.read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(IncompleteRecording, match="not finished"):
        read_rrd(cut)


def test_a_missing_file_or_another_kind_of_file_is_not_called_an_unfinished_recording(tmp_path):
    from electrolocation.lab.rrd import IncompleteRecording, NotARecording, read_rrd
    with pytest.raises(FileNotFoundError, match="no such recording"):
        read_rrd(tmp_path / "none.rrd")
    other = tmp_path / "image.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(NotARecording, match="not a rerun recording") as caught:
        read_rrd(other)
    assert not isinstance(caught.value, IncompleteRecording)
