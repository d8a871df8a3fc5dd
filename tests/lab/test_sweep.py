"""Sweeps: identical per-trial results on any executor, resume, and a worker killed mid-run."""

import json
import subprocess
import sys
import time

import psutil
import pytest

from electrolocation.lab.executors import ExecutorSpec
from electrolocation.lab.sweep import run_sweep
from electrolocation.lab.sweep_spec import parse_sweep

TINY = """
[sweep]
name = "tiny"
scene = "large-delrin-fresh"
controllers = ["random-walk", "min-variance"]
particles = [400]
trials = {trials}
seeds = [3]
backend = "model"
image = "model"
[grid]
"amplifier.gain" = [2.5e4, 1e5]
"""


def per_trial(res):
    return {t["key"]: (t["steps"], t["estimate_mm"], t["error_mm"], t["path_mm"]) for t in res["trials"]}


@pytest.mark.slow
def test_same_results_on_one_two_workers_and_a_local_cluster(tmp_path):
    sweep = parse_sweep(TINY.format(trials=2))
    runs = {}
    for name, spec in (("w1", ExecutorSpec(1)), ("w2", ExecutorSpec(2)), ("dask", ExecutorSpec(1, "local:2"))):
        runs[name] = per_trial(run_sweep(sweep, tmp_path / name, executor_spec=spec, progress=False))
    assert len(runs["w1"]) == 2 * 2 * 2
    assert runs["w1"] == runs["w2"] == runs["dask"]


def test_summary_and_resume(tmp_path):
    sweep = parse_sweep(TINY.format(trials=2))
    res = run_sweep(sweep, tmp_path, progress=False)
    rows = res["rows"]
    assert len(rows) == 4 and all(r["trials"] == 2 for r in rows)
    for r in rows:  # the summary is a function of the per-trial lines
        mine = [t for t in res["trials"] if t["controller"] == r["controller"]
                and t["params"]["amplifier.gain"] == r["amplifier.gain"]]
        assert r["success_rate"] == sum(t["success"] for t in mine) / len(mine)
    lines = (tmp_path / "trials.jsonl").read_text().splitlines()
    (tmp_path / "trials.jsonl").write_text("\n".join(lines[:3]) + "\n")  # as if stopped after 3 trials
    again = run_sweep(sweep, tmp_path, resume=True, progress=False)
    assert per_trial(again) == per_trial(res)
    keys = [json.loads(x)["key"] for x in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert len(keys) == len(set(keys)) == 8


@pytest.mark.slow
def test_a_worker_killed_mid_sweep_loses_nothing(tmp_path):
    f = tmp_path / "sweep.toml"
    f.write_text(TINY.format(trials=6).replace("particles = [400]", "particles = [2500]"))
    out = tmp_path / "out"
    cli = subprocess.Popen([sys.executable, "-m", "electrolocation.lab.cli", "sweep", str(f), "--out", str(out),
                            "--workers", "2", "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    jsonl = out / "trials.jsonl"
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and cli.poll() is None:
        if jsonl.exists() and jsonl.read_text().count("\n") >= 1:
            workers = [p for p in psutil.Process(cli.pid).children(recursive=True)
                       if "spawn_main" in " ".join(p.cmdline())]
            if workers:
                before = jsonl.read_text().splitlines()
                workers[0].kill()
                killed = before
        time.sleep(0.02)
    stdout, stderr = cli.communicate(timeout=300)
    if killed is None:
        pytest.skip("the sweep finished before a worker could be killed")
    assert cli.returncode == 0, stderr
    after = jsonl.read_text().splitlines()
    assert after[:len(killed)] == killed                       # nothing finished was lost
    keys = [json.loads(x)["key"] for x in after]
    failed = (out / "failed.jsonl").read_text().splitlines() if (out / "failed.jsonl").exists() else []
    assert len(set(keys)) == len(keys)
    assert len(keys) + len(failed) == 2 * 2 * 6                # every trial finished or reported failed


def test_resume_with_other_settings_is_refused(tmp_path):
    from electrolocation.estimator.backend import UsageError
    sweep = parse_sweep(TINY.format(trials=1))
    run_sweep(sweep, tmp_path, progress=False)
    other = parse_sweep(TINY.format(trials=1).replace("seeds = [3]", "seeds = [4]"))
    with pytest.raises(UsageError, match="other settings"):
        run_sweep(other, tmp_path, resume=True, progress=False)


def test_an_estimator_setting_is_a_grid_key_and_its_variants_share_starts_and_seeds(tmp_path):
    """``"estimator.stop_spread_mm"`` varies the config, not the scene: one image per scene variant,
    and the two thresholds run the same starts with the same seeds. A trial that stops at 10 mm
    with a spread s <= 5 mm would stop at the same step at 5 mm (the trace rule is a threshold on
    the same spread), so where the 10 mm run's final spread is under 5 mm both rows are equal."""
    text = TINY.format(trials=2).replace('controllers = ["random-walk", "min-variance"]', 'controllers = ["min-variance"]')
    text = text.replace('"amplifier.gain" = [2.5e4, 1e5]', '"estimator.stop_spread_mm" = [10.0, 5.0]')
    sweep = parse_sweep(text + '[estimator]\njitter = "fixed"\n')
    res = run_sweep(sweep, tmp_path, progress=False)
    assert len(list((tmp_path / "images").glob("*.npz"))) == 1
    by = {}
    for t in res["trials"]:
        by.setdefault(t["start_index"], {})[t["params"]["estimator.stop_spread_mm"]] = t
    for runs in by.values():
        wide, narrow = runs[10.0], runs[5.0]
        assert (wide["stop_mm"], narrow["stop_mm"]) == (10.0, 5.0)
        assert wide["seed"] == narrow["seed"] and wide["start_mm"] == narrow["start_mm"]
        assert narrow["steps"] >= wide["steps"]
        if wide["spread_mm"] <= 5.0:
            assert narrow["path_mm"] == wide["path_mm"]
    assert {r["estimator.stop_spread_mm"] for r in res["rows"]} == {10.0, 5.0}


def test_a_bad_estimator_grid_key_is_named():
    from electrolocation.models.scene import SceneError
    with pytest.raises(SceneError, match="grid.estimator.n_particle"):
        parse_sweep(TINY.format(trials=1) + '"estimator.n_particle" = [1]\n', source="s.toml")
    with pytest.raises(SceneError, match="stop_spread_mm must be a finite number > 0"):
        parse_sweep(TINY.format(trials=1) + '"estimator.stop_spread_mm" = [0]\n', source="s.toml")
