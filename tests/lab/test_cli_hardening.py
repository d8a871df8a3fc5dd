"""The command line as a new user meets it: coordinates typed with a space, outputs that cannot
be written, hardware options checked before any port, exit codes, output folders that hold
trials, images made for another setup, and what success means."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import cli, no_work, rig_check  # noqa: F401 (a fixture)

ROOT = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------- coordinates with a space

@pytest.mark.parametrize("at", ["-30,10", "30,-10", "-30,-10", "-2.5e1,1.5"])
def test_reading_takes_negative_coordinates_after_a_space(capsys, at):
    code, out, err = cli(capsys, "reading", "large-delrin-fresh", "--at", at, "--json", "--noise-free")
    assert code == 0, err
    assert json.loads(out)["at_mm"] == pytest.approx([float(v) for v in at.split(",")])


@pytest.mark.parametrize("start", ["-20,15", "20,-15", "-20,-15"])
def test_locate_takes_a_negative_start_after_a_space(capsys, start):
    code, out, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--start", start,
                         "--particles", "300", "--json")
    assert code == 0, err
    assert json.loads(out)["start_mm"] == pytest.approx([float(v) for v in start.split(",")])


def test_rig_check_goes_to_a_negative_position_after_a_space(capsys, tmp_path):
    code, out, err = rig_check(capsys, tmp_path, "--goto", "-30,10", "--measure", "2")
    assert code == 0, err
    reached = re.search(r"reached tank \((\S+), (\S+)\) mm", out)
    assert reached and [float(v) for v in reached.groups()] == pytest.approx([-30.0, 10.0], abs=0.01)


# ----------------------------------------------------------------- outputs checked first

def _under_a_file(tmp_path, *parts) -> str:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    return str(blocker.joinpath(*parts))


@pytest.mark.parametrize("argv,option", [
    (["image", "large-delrin-fresh", "--backend", "model", "--out", "/proc/x.npz"], "--out"),
    (["image", "large-delrin-fresh", "--backend", "model", "--out", "{blocked}/x.npz"], "--out"),
    (["image", "large-delrin-fresh", "--backend", "model", "--out", "{tmp}/i.npz", "--png", "{blocked}/x.png"],
     "--png"),
    (["locate", "large-delrin-fresh", "--backend", "model", "--png", "{blocked}/sub/x.png"], "--png"),
    (["locate", "large-delrin-fresh", "--backend", "model", "--png", "/proc/nowhere/x.png"], "--png"),
    (["demo", "--backend", "model", "--out", "{blocked}/demo"], "--out"),
    (["table1", "--backend", "model", "--trials", "1", "--out", "{blocked}/t"], "--out"),
    (["table2", "--backend", "model", "--trials", "1", "--out", "{blocked}/t"], "--out"),
    (["table1", "--backend", "model", "--trials", "1", "--out", "{tmp}/t", "--rrd-dir", "{blocked}/r"], "--rrd-dir"),
    (["sweep", str(ROOT / "models" / "sweeps" / "gain-x-controller.toml"), "--out", "{blocked}/s"], "--out"),
    (["locate", "large-delrin-fresh", "--backend", "model", "--rrd", "{blocked}/x.rrd"], "--rrd"),
])
def test_an_output_that_cannot_be_written_stops_the_command_before_any_work(capsys, tmp_path, no_work, argv,
                                                                            option):
    argv = [a.replace("{blocked}", _under_a_file(tmp_path)).replace("{tmp}", str(tmp_path)) for a in argv]
    code, _, err = cli(capsys, *argv)
    bad = argv[argv.index(option) + 1]
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and option in lines[0] and bad in lines[0] and "Traceback" not in err


def test_virtual_rig_checks_its_config_path_before_serving(capsys, tmp_path):
    code, out, err = cli(capsys, "virtual-rig", "small-delrin-fresh", "--backend", "model",
                         "--write-config", _under_a_file(tmp_path, "rig.toml"))
    assert code == 2 and "--write-config" in err and "serving" not in out


def test_a_survey_whose_file_cannot_be_written_at_the_end_is_saved_elsewhere(capsys, tmp_path, monkeypatch):
    """The folder is fine when the command starts and gone when the survey ends (a full or
    removed disk): the finished image goes to a temporary file whose path is printed."""
    import shutil

    import electrolocation.estimator.survey as survey
    from electrolocation.estimator.image import ElectricImage
    folder = tmp_path / "out"
    folder.mkdir()
    real = survey.record_image

    def survey_then_lose_the_folder(*a, **k):
        img = real(*a, **k)
        shutil.rmtree(folder)
        folder.write_text("the folder is a file now")
        return img

    monkeypatch.setattr(survey, "record_image", survey_then_lose_the_folder)
    code, out, err = cli(capsys, "image", "small-delrin-fresh", "--backend", "model", "--step-mm", "20",
                         "--readings", "2", "--out", str(folder / "image.npz"), "--no-progress")
    assert code == 1
    saved = re.search(r"saved in (\S+\.npz)", err)
    assert saved, err
    img = ElectricImage.load(saved.group(1))
    assert img.ave_v.shape == (5, 5) and f"wrote {saved.group(1)}" in out      # 80 mm at 20 mm


def test_view_png_into_a_bad_path_names_the_path_not_opengl(capsys, tmp_path):
    bad = _under_a_file(tmp_path, "view.png")
    code, _, err = cli(capsys, "view", "small-delrin-fresh", "--png", bad)
    assert code == 2 and bad in err and "--png" in err and "OpenGL" not in err


# ----------------------------------------------------------------- rig-check before the hardware

@pytest.mark.parametrize("extra,needle", [(["--goto", "abc"], "--goto"), (["--goto", "5"], "--goto"),
                                          (["--measure", "-3"], "--measure"), (["--measure", "0"], "--measure"),
                                          (["--goto", "500,0"], "outside the workspace")])
def test_rig_check_refuses_bad_values_before_opening_a_port(capsys, tmp_path, extra, needle):
    """The config names ports that do not exist: opening one would fail with exit 1 naming the
    port; a bad value must be refused first, with exit 2."""
    example = (ROOT / "hardware" / "rig.example.toml").read_text()
    cfg = tmp_path / "rig.toml"
    cfg.write_text(re.sub(r'port = "[^"]*"', 'port = "/dev/electrolocate-no-such-port"', example))
    code, _, err = cli(capsys, "rig-check", str(cfg), *extra)
    assert code == 2, err
    assert needle in err and "no-such-port" not in err


# ----------------------------------------------------------------- exit codes

@pytest.mark.parametrize("argv", [
    ["locate", "large-delrin-fresh", "--backend", "rig"],
    ["image", "large-delrin-fresh", "--backend", "rig", "--out", "{tmp}/x.npz"],
    ["demo", "--backend", "rig", "--out", "{tmp}/d"],
    ["table1", "--backend", "rig", "--out", "{tmp}/t", "--trials", "1"],
])
def test_backend_rig_without_rig_is_a_usage_error_everywhere(capsys, tmp_path, argv):
    code, _, err = cli(capsys, *[a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert code == 2 and "--backend rig needs --rig" in err


def test_a_failed_run_exits_1(capsys, tmp_path):
    """The config is fine, the device is not there: the run fails (1), naming the port."""
    example = (ROOT / "hardware" / "rig.example.toml").read_text()
    cfg = tmp_path / "rig.toml"
    cfg.write_text(re.sub(r'port = "[^"]*"', 'port = "/dev/electrolocate-no-such-port"', example))
    code, _, err = cli(capsys, "rig-check", str(cfg))
    assert code == 1 and "no-such-port" in err


def test_exit_codes_are_in_the_readme():
    readme = " ".join((ROOT / "README.md").read_text().split())
    para = readme[readme.index("**Exit status**"):][:900]
    assert all(s in para for s in ("`0` success", "`1` a run that failed", "`2` a usage or input error"))


# ----------------------------------------------------------------- folders with trials

@pytest.mark.parametrize("table", ["table1", "table2"])
def test_a_table_into_a_folder_with_trials_is_refused_without_resume_or_overwrite(capsys, tmp_path, table):
    out = tmp_path / "t"
    out.mkdir()
    kept = '{"key": "x/000/min-variance", "condition": "x"}\n'
    (out / "trials.jsonl").write_text(kept)
    code, _, err = cli(capsys, table, "--backend", "model", "--trials", "1", "--out", str(out))
    assert code == 2 and "--resume" in err and "--overwrite" in err
    assert (out / "trials.jsonl").read_text() == kept


@pytest.mark.slow
def test_overwrite_replaces_the_trials(capsys, tmp_path):
    out = tmp_path / "t"
    out.mkdir()
    (out / "trials.jsonl").write_text('{"key": "old/000/min-variance", "condition": "old"}\n')
    code, _, err = cli(capsys, "table1", "--backend", "model", "--trials", "1", "--out", str(out), "--overwrite",
                       "--conditions", "small-steel-fresh", "--controllers", "min-variance", "--particles", "200",
                       "--no-progress")
    assert code == 0, err
    keys = [json.loads(line)["key"] for line in (out / "trials.jsonl").read_text().splitlines()]
    assert keys == ["small-steel-fresh/000/min-variance"]


def test_a_sweep_into_a_folder_with_trials_is_refused(capsys, tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "trials.jsonl").write_text('{"key": "k"}\n')
    code, _, err = cli(capsys, "sweep", str(ROOT / "models" / "sweeps" / "gain-x-controller.toml"), "--out", str(out))
    assert code == 2 and "--overwrite" in err


# ----------------------------------------------------------------- images for another setup

def _saved_image(tmp_path, scene_name, name="img.npz", **kw):
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    return str(model_image(load_scene(scene_name), **kw).save(tmp_path / name))


@pytest.mark.parametrize("image_scene,why", [("global-six-cylinders", "map image"),
                                             ("large-steel-fresh", "conductivity"),
                                             ("small-delrin-fresh", "radius")])
def test_an_image_made_for_another_setup_is_an_error(capsys, tmp_path, image_scene, why):
    img = _saved_image(tmp_path, image_scene)
    code, _, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--image", img)
    assert code == 2 and "another setup" in err and img in err
    assert (why == "map image" and "a map image" in err) or why in err


def test_an_image_of_the_same_setup_with_another_noise_draw_is_only_a_warning(capsys, tmp_path):
    img = _saved_image(tmp_path, "large-delrin-fresh", n_readings=3, rng=np.random.default_rng(7),
                       off_grid="baseline")
    code, out, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--image", img,
                         "--particles", "300", "--json")
    assert code == 0, err
    assert json.loads(out)["steps"] >= 1


def test_a_renamed_scene_with_the_same_setup_is_a_warning(capsys, tmp_path):
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    text = Path(load_scene("large-delrin-fresh").source).read_text(encoding="utf-8").replace('name = "large-delrin-fresh"', 'name = "my-copy"')
    copy = tmp_path / "copy.toml"
    copy.write_text(text)
    img = str(model_image(load_scene("large-delrin-fresh")).save(tmp_path / "i.npz"))
    code, _, err = cli(capsys, "locate", str(copy), "--backend", "model", "--image", img, "--particles", "300",
                       "--json")
    assert code == 0 and "warning" in err and "'large-delrin-fresh'" in err


# ----------------------------------------------------------------- what success means

RULE = ("35 steps", "15 mm")


@pytest.mark.parametrize("command", ["locate", "table1", "table2", "demo"])
def test_help_says_what_success_means(capsys, command):
    code, out, _ = cli(capsys, command, "--help")
    flat = " ".join(out.split())
    assert code == 0 and all(r in flat for r in RULE), flat


def test_table_footers_say_what_success_means_and_table2_has_its_own_legend():
    from electrolocation.lab.stats import table_rows, to_markdown
    trials = [dict(condition=c, start_index=0, controller=k, success=True, error_mm=1.0, steps=5)
              for c in ("global-six-cylinders",) for k in ("random-walk", "min-variance")]
    t2 = to_markdown(table_rows(trials), table="table2")
    assert all(r in t2 for r in RULE) and "Water" not in t2 and "six-cylinder map" in t2
    assert "Delrin" not in t2                      # not Table I's legend
    t1 = to_markdown(table_rows([{**t, "condition": "large-delrin-fresh"} for t in trials]))
    assert all(r in t1 for r in RULE) and "| Water |" in t1 and "Delrin" in t1


def test_the_readme_says_what_success_means():
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert all(r in readme for r in RULE)


# ----------------------------------------------------------------- README and --help agree

def _commands_and_options():
    from electrolocation.lab.cli import build_parser
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, p in sub.choices.items():
        opts = {s for a in p._actions for s in a.option_strings if s.startswith("--") and s != "--help"}
        yield name, opts


def test_every_option_that_help_shows_is_in_the_readmes_command_table():
    readme = (ROOT / "README.md").read_text()
    table = readme[readme.index("## Command line"):]
    table = table[:table.index("\n## ", 5)]
    rows = {}
    notes = " ".join(line for line in table.splitlines() if not line.startswith("|"))
    for line in table.splitlines():
        m = re.match(r"\|\s*`electrolocate ([\w-]+)", line)
        if m:
            rows.setdefault(m.group(1), "")
            rows[m.group(1)] += line
    missing = []
    for name, opts in _commands_and_options():
        row = rows.get(name)
        if row is None:
            missing.append(f"{name}: no row")
            continue
        if "the same options" in row:
            row += rows["table1"]

        def said(o, text):
            return re.search(re.escape(o) + r"(?![\w-])", text) is not None
        missing += [f"{name} {o}" for o in sorted(opts)
                    if not (said(o, row) or (said(o, notes) and f"`{name}`" in notes))]
    assert not missing, missing


def test_the_readme_does_not_say_nothing_is_recorded_when_table1_records_by_default():
    readme = " ".join((ROOT / "README.md").read_text().split())
    m = re.search(r"[^.]*nothing is recorded[^.]*\.", readme)
    assert m is None or "table1" in m.group(0) or "recordings/" in m.group(0), m and m.group(0)


# ----------------------------------------------------------------- JSON times

def test_times_in_json_are_rounded_to_the_microsecond(capsys):
    code, out, _ = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--particles", "300", "--json")
    res = json.loads(out)
    for key in ("move_time_s", "measure_time_s"):
        assert res[key] == round(res[key], 6) and len(repr(res[key]).split(".")[-1]) <= 6, res[key]


# ----------------------------------------------------------------- the installed namespace

def test_scenes_runs_from_a_folder_with_its_own_models_twin_and_estimator(tmp_path):
    (tmp_path / "models.py").write_text("raise ImportError('the user\\'s own models.py was imported')\n")
    (tmp_path / "twin.py").write_text("raise ImportError('the user\\'s own twin.py was imported')\n")
    (tmp_path / "estimator").mkdir()
    (tmp_path / "estimator" / "__init__.py").write_text("raise ImportError('the user\\'s estimator/')\n")
    exe = Path(sys.executable).with_name("electrolocate")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "electrolocation.lab.cli"]
    for argv in ([*cmd, "scenes"], [sys.executable, "-c", "import sys; from electrolocation.lab.cli import main; "
                                                          "sys.exit(main(['scenes']))"]):
        p = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        assert "large-delrin-fresh" in p.stdout and "global-six-cylinders" in p.stdout


def test_version(capsys):
    from importlib.metadata import version
    code, out, _ = cli(capsys, "--version")
    assert code == 0 and out.strip() == f"electrolocate {version('electrolocation')}"


def test_the_readmes_python_example_runs_as_written(tmp_path):
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("### From Python"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    from tests.rrd_read import read_rrd
    rrds = list(tmp_path.glob("*.rrd"))
    assert rrds and read_rrd(rrds[0]).rows, "the example wrote no recording"
