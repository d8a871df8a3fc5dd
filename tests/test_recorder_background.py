"""Recordings finished in the background: close() returns at once, the file is complete
after wait_for_recordings(), at the end of a table run, and at process exit."""

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.helpers import make_scene, sphere
from tests.rrd_read import read_rrd
from electrolocation.lab import recording as trec
from electrolocation.lab import rerun_scene as rs
from electrolocation.lab.recording import RerunRecorder, open_recording, trial_rrd_path, wait_for_recordings


def _log_three_steps(rec, scene):
    rec.scene(scene, None)
    for step in (1, 2, 3):
        rec.set_time(step, 0.1 * step)
        rec.reading(type("M", (), {"mean_v": 0.5 * step, "saturated": False})())
        rec.belief(np.full((7, 2), 0.01 * step), np.zeros(2), np.eye(2) * 1e-4, 0.01)


def test_close_returns_before_the_file_is_finished_and_wait_completes_it(tmp_path):
    scene = make_scene(sphere("target", x=5, y=5, material="delrin"))
    path = tmp_path / "bg.rrd"
    rec = RerunRecorder(open_recording(rrd=path, blueprint=rs.default_blueprint(scene)), scene=scene,
                        owns_stream=True, live=False, finish_in_background=True)
    _log_three_steps(rec, scene)
    with trec._RELEASER._work:              # the background thread cannot finish anything meanwhile
        rec.close()
        assert rec.rec in trec._LIVE_STREAMS, "close() finished the stream itself instead of handing it over"
    assert wait_for_recordings() == []
    assert rec.rec not in trec._LIVE_STREAMS
    r = read_rrd(path)
    assert sorted(r.steps(rs.VOLTS)) == [1, 2, 3]
    assert [len(row.values["Points2D:positions"]) for row in r.rows[rs.PARTICLES]] == [7, 7, 7]
    assert r.n_blueprints == 1 and "world/objects/target" in r.static


def test_close_with_wait_finishes_at_once(tmp_path):
    scene = make_scene(sphere("target", x=5, y=5, material="delrin"))
    path = tmp_path / "sync.rrd"
    rec = RerunRecorder(open_recording(rrd=path), scene=scene, owns_stream=True, live=False,
                        finish_in_background=True)
    _log_three_steps(rec, scene)
    with trec._RELEASER._work:              # no background help: close(wait=True) must do it all
        rec.close(wait=True)
        assert rec.rec not in trec._LIVE_STREAMS
        assert sorted(read_rrd(path).steps(rs.VOLTS)) == [1, 2, 3]


def test_wait_returns_with_the_file_complete_without_waiting_for_the_thread_sweep(tmp_path, monkeypatch):
    import threading

    from rerun import bindings
    sweeping, release = threading.Event(), threading.Event()

    def slow_sweep():                       # rerun's orphan sweep, held until released
        sweeping.set()
        release.wait(60)

    monkeypatch.setattr(bindings, "flush_and_cleanup_orphaned_recordings", slow_sweep)
    scene = make_scene(sphere("target", x=5, y=5, material="delrin"))
    path = tmp_path / "nosweep.rrd"
    rec = RerunRecorder(open_recording(rrd=path), scene=scene, owns_stream=True, live=False,
                        finish_in_background=True)
    _log_three_steps(rec, scene)
    errors, done = [], threading.Event()
    waiting = threading.Thread(target=lambda: errors.extend(wait_for_recordings() or ["none"]))
    waiter = threading.Thread(target=lambda: (trec.release_closed_recordings(wait=True), done.set()))
    try:
        rec.close()                         # asks for a sweep, which the background thread does
        assert sweeping.wait(10), "the sweep asked for was never done"
        waiting.start()                     # the sweep is under way (and holds rerun's lock)
        waiting.join(10)
        assert not waiting.is_alive(), "wait_for_recordings() waited for the thread sweep"
        assert errors == ["none"]
        assert sorted(read_rrd(path).steps(rs.VOLTS)) == [1, 2, 3]     # complete, footer and all
        waiter.start()
        assert not done.wait(0.3), "release_closed_recordings(wait=True) did not wait for the sweep"
    finally:
        release.set()
    waiter.join(10)
    assert done.is_set()


def test_a_failure_while_finishing_is_reported_once(capsys):
    def broken():
        raise RuntimeError("disk on fire")

    trec._RELEASER.submit(jobs=[broken])
    assert wait_for_recordings() == ["a recording could not be finished: disk on fire"]
    assert "disk on fire" in capsys.readouterr().err
    assert wait_for_recordings() == []


def test_process_exit_completes_a_recording_closed_in_the_background(tmp_path):
    path = tmp_path / "exit.rrd"
    code = ("import sys, numpy as np, argparse, rerun as rr; from tests.helpers import make_scene, sphere; "
            "from electrolocation.lab.recording import recorder_from_args; "
            "rr.unregister_shutdown(); "     # rerun's own exit handler would finish the file too: test ours

            "s = make_scene(sphere('target', x=5, y=5, material='delrin')); "
            "r = recorder_from_args(argparse.Namespace(rrd=sys.argv[1], spawn=False, connect=None), s); "
            "assert r.finish_in_background; r.scene(s, None); "
            "[(r.set_time(k, 0.1 * k), r.belief(np.zeros((5, 2)), np.zeros(2), np.eye(2), 0.0)) for k in (1, 2)]; "
            "r.close()")                     # and exit at once, without waiting
    p = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    r = read_rrd(path)
    assert sorted(r.steps(rs.PARTICLES)) == [1, 2] and "world/objects/target" in r.static


def test_many_recordings_finished_in_the_background_back_to_back_neither_hang_nor_go_missing(tmp_path):
    """rerun-sdk 0.41 deadlocked when a stream was opened while the background thread swept
    (after 1-37 recordings); electrolocation.lab.recording._RERUN_LOCK keeps the two apart."""
    code = ("import sys, faulthandler, numpy as np; faulthandler.dump_traceback_later(100, exit=True); "
            "from tests.helpers import make_scene, sphere; from electrolocation.lab import recording as trec, rerun_scene as rs; "
            "s = make_scene(sphere('target', x=5, y=5, material='delrin')); bp = rs.default_blueprint(s)\n"
            "for i in range(200):\n"
            "    r = trec.RerunRecorder(trec.open_recording(rrd=f'{sys.argv[1]}/r{i:03d}.rrd', blueprint=bp), "
            "scene=s, owns_stream=True, live=False, finish_in_background=True)\n"
            "    r.scene(s, None); r.set_time(1, 0.1); r.belief(np.full((5, 2), i), np.zeros(2), np.eye(2), 0.0)\n"
            "    r.close()\n"
            "assert trec.wait_for_recordings() == []\n")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=150)
    assert p.returncode == 0, p.stderr[-2000:]
    files = sorted(tmp_path.glob("r*.rrd"))
    assert len(files) == 200
    for i in (0, 99, 199):
        rows = read_rrd(files[i]).rows[rs.PARTICLES]
        assert len(rows) == 1 and rows[0].values["Points2D:positions"][0] == [i, i]


def test_a_table_run_in_this_process_leaves_every_trial_file_complete(tmp_path, monkeypatch):
    from electrolocation.lab.experiments import run_table
    out, rrd_dir = tmp_path / "t", tmp_path / "rrd"
    waited = []

    def wait():
        waited.append(len(list(rrd_dir.glob("*.rrd"))))
        return wait_for_recordings()

    monkeypatch.setattr(trec, "wait_for_recordings", wait)
    run_table(["small-steel-fresh"], out, trials=2, backend="model", progress=False, n_particles=300,
              workers=1, rrd_dir=rrd_dir)
    # once before the trials (what an earlier run left is not this run's), once after them all
    assert waited == [0, 4], "run_table did not wait for the trials' recordings once they were all closed"
    trials = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert len(trials) == 4
    for t in trials:             # read at once: run_table must have waited for the background finishing
        r = read_rrd(trial_rrd_path(rrd_dir, "small-steel-fresh", t["controller"], t["start_index"]))
        assert sorted(r.steps(rs.VOLTS)) == list(range(1, t["steps"] + 1))
        logged = [row.values["Scalars:scalars"][0] for row in sorted(r.rows[rs.VOLTS], key=lambda row: row.step)]
        np.testing.assert_allclose(logged, [np.mean(v) for v in t["readings_v"]], rtol=1e-12)


def test_a_command_that_fails_after_opening_its_recording_still_completes_it(tmp_path):
    from electrolocation.lab.cli import main
    path = tmp_path / "early.rrd"
    with pytest.raises(SystemExit, match="--backend rig needs --rig"):
        main(["locate", "large-delrin-fresh", "--backend", "rig", "--image", "model", "--rrd", str(path)])
    assert not list(trec._LIVE_STREAMS), "the command left its recording open"
    r = read_rrd(path)                                       # complete: it has its footer
    assert r.n_blueprints == 1 and rs.VOLTS in r.static       # the blueprint and the styles, no rows


def test_a_table_run_neither_counts_nor_loses_an_earlier_recordings_failure(tmp_path, capsys):
    from electrolocation.lab.experiments import run_table

    def broken():
        raise RuntimeError("an earlier recording's disk on fire")

    trec._RELEASER.submit(jobs=[broken])           # a failure before the table run, not yet collected
    res = run_table(["small-steel-fresh"], tmp_path / "t", trials=1, backend="model", progress=False,
                    n_particles=300, controllers=("min-variance",))
    assert res["recording_errors"] == [] and len(res["trials"]) == 1
    assert wait_for_recordings() == ["a recording could not be finished: an earlier recording's disk on fire"]
    assert wait_for_recordings() == []
