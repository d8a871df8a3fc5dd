"""Live recording: rows reach the stream as each recorder call returns, and ``--connect``
delivers a whole localisation to a running rerun server (``rerun --serve-grpc``, the
headless proxy a viewer connects to), which saves what it received for the assertions."""

import contextlib
import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from tests.helpers import make_scene, sphere
from tests.rrd_read import read_blueprint, read_rrd
from tests.test_recorder_rrd import M, drive
from electrolocation.lab import rerun_scene as rs
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.lab.recording import RerunRecorder


def _drain(storage, tmp_path, name, recorder=None):
    """What a memory sink holds so far, read back as a recording (taken between two of the
    recorder's sends, never in the middle of one)."""
    path = tmp_path / name
    if recorder is None:
        path.write_bytes(storage.drain_as_bytes())
    else:
        with recorder._emit._lock:
            path.write_bytes(storage.drain_as_bytes())
    return read_rrd(path)


def test_a_live_recorder_delivers_rows_within_its_delay(tmp_path):
    """Rows reach the stream at most max_delay_s after they are logged: sent by the next
    call once due, or by the idle timer while the run waits (a gantry move)."""
    import gc

    from electrolocation.lab.recording import release_closed_recordings
    release_closed_recordings(wait=True)      # no housekeeping left by earlier tests runs into the timing
    gc.collect()                              # nor a full collection of the whole suite's heap
    gc.disable()
    try:
        _check_live_delivery(tmp_path)
    finally:
        gc.enable()


def _check_live_delivery(tmp_path):
    scene = make_scene(sphere("target", material="delrin"))
    stream = rr.RecordingStream("electrolocation")
    storage = stream.memory_recording()
    rec = RerunRecorder(stream, scene=scene, live=True)
    delay = rec._emit.max_delay_s
    assert 0 < delay <= 0.25
    backend = ModelBackend(scene, np.random.default_rng(0))
    rec.set_time(1, 0.25)
    meas = backend.measure(1)
    t_logged = time.monotonic()
    rec.reading(meas)
    while time.monotonic() - t_logged < 4 * delay and rec._emit._rows:   # nothing else is logged:
        time.sleep(0.005)                                                 # the timer must send it
    assert time.monotonic() - t_logged < delay + 0.08         # on time, not a poll period late
    got = _drain(storage, tmp_path, "a.rrd", rec)
    assert got.steps(rs.VOLTS).tolist() == [1]
    assert got.column(rs.VOLTS, "Scalars:scalars") == [[pytest.approx(float(meas.mean_v))]]
    assert got.rows[rs.VOLTS][0].sim_time_s == pytest.approx(0.25)
    # a busy run (a row every delay/10) gets its early rows out while it is still logging
    pts = np.random.default_rng(1).normal(size=(M, 2)) * 0.01
    t0 = time.monotonic()
    logged_at = {}
    step = 1
    while time.monotonic() - t0 < 5 * delay:
        step += 1
        rec.set_time(step, 0.25 * step)
        logged_at[step] = time.monotonic()
        rec.reading(meas)
        rec.belief(pts, pts.mean(0), np.cov(pts.T), 0.01)
        time.sleep(delay / 10)
    got = _drain(storage, tmp_path, "b.rrd", rec)
    now = time.monotonic()
    sent = got.steps(rs.VOLTS).tolist()
    assert sent and sent[0] == 2                          # step 1 was sent once, not again
    overdue = [k for k, t in logged_at.items() if now - t > 2 * delay]
    assert overdue and max(sent) >= max(overdue)          # nothing older than the delay is held back
    # a send may fall between a step's reading and its belief
    belief_steps = got.steps(rs.PARTICLES).tolist()
    assert belief_steps == sent[:len(belief_steps)] and len(sent) - len(belief_steps) <= 1
    assert [len(p) for p in got.column(rs.PARTICLES, "Points2D:positions")] == [M] * len(belief_steps)
    rec.close()
    assert not rec._emit._timer                          # the timer thread is gone
    rec.set_time(99, 9.9)
    rec.reading(meas)                                    # after close: sent at once
    assert _drain(storage, tmp_path, "c.rrd").steps(rs.VOLTS).tolist()[-1] == 99


def test_the_idle_timer_ends_and_starts_again(tmp_path):
    scene = make_scene(sphere("target", material="delrin"))
    stream = rr.RecordingStream("electrolocation")
    storage = stream.memory_recording()
    rec = RerunRecorder(stream, scene=scene, live=True)
    rec._emit._IDLE_EXIT_S = 0.2
    meas = ModelBackend(scene, np.random.default_rng(0)).measure(1)
    rec.set_time(1, 0.1)
    rec.reading(meas)
    deadline = time.monotonic() + 5
    while rec._emit._timer is not None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert rec._emit._timer is None                      # sent, then idle: the thread ended
    rec.set_time(2, 0.2)
    rec.reading(meas)
    assert rec._emit._timer is not None                  # a new row starts it again
    time.sleep(3 * rec._emit.max_delay_s)
    assert _drain(storage, tmp_path, "a.rrd", rec).steps(rs.VOLTS).tolist() == [1, 2]
    rec.close()


def test_a_batched_recorder_keeps_rows_until_close(tmp_path):
    """The counterpart: with live=False nothing timed reaches the stream before flush."""
    scene = make_scene(sphere("target", material="delrin"))
    stream = rr.RecordingStream("electrolocation")
    storage = stream.memory_recording()
    rec = RerunRecorder(stream, scene=scene, live=False)
    drive(rec, scene, np.random.default_rng(2), n_steps=3)
    assert not _drain(storage, tmp_path, "a.rrd").rows
    rec.close()
    assert sorted(_drain(storage, tmp_path, "b.rrd").steps(rs.VOLTS)) == [1, 2, 3]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def rerun_server(save_path):
    """A headless rerun gRPC server on a free port that saves what it receives."""
    import rerun_cli     # rerun-sdk's own package holding the rerun binary, whatever PATH says

    exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
    if not exe.exists():
        exe = shutil.which("rerun")
    if exe is None:
        pytest.fail("rerun-sdk's rerun executable was not found")
    port = _free_port()
    proc = subprocess.Popen([exe, "--serve-grpc", "--port", str(port), "--save", str(save_path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:           # wait until it listens
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if proc.poll() is not None:
                pytest.fail(f"rerun --serve-grpc exited with {proc.returncode}")
            time.sleep(0.1)
        else:
            pytest.fail("rerun --serve-grpc did not listen within 30 s")
        yield f"rerun+http://127.0.0.1:{port}/proxy"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.filterwarnings("ignore:RRD file has no footer")   # a server's --save writes none
def test_connect_streams_a_whole_localisation_to_a_running_server(tmp_path):
    saved = tmp_path / "server.rrd"
    with rerun_server(saved) as url:
        out = subprocess.run([sys.executable, "-m", "electrolocation.lab.cli", "locate", "large-delrin-fresh",
                              "--backend", "model", "--start", "30,-25", "--json", "--particles", "500",
                              "--connect", url], capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        res = json.loads(out.stdout)
        deadline = time.monotonic() + 20           # the server writes what it has received
        while time.monotonic() < deadline:
            try:
                r = read_rrd(saved, complete=False)
                if len(r.rows.get(rs.VOLTS, [])) >= res["steps"]:
                    break
            except Exception:  # noqa: BLE001 - a file still being written reads as corrupt
                pass
            time.sleep(0.2)
    r = read_rrd(saved, complete=False)
    assert sorted(r.steps(rs.VOLTS)) == list(range(1, res["steps"] + 1))
    volts = [v[0] for v in r.column(rs.VOLTS, "Scalars:scalars")]
    np.testing.assert_allclose(volts, [np.mean(v) for v in res["readings_v"]], rtol=1e-12)
    assert [len(p) for p in r.column(rs.PARTICLES, "Points2D:positions")] == [500] * (res["steps"] + 1)
    assert "world/objects/target" in r.static
    assert len(read_blueprint(saved, complete=False)) > 10          # the default layout came along


def test_a_viewer_that_cannot_be_reached_is_reported_and_the_trials_and_files_kept(tmp_path, capsys):
    """table1 --connect to a port nobody listens on: the trials run and are counted, the
    recording file is complete, and the failure is returned (so that the command exits 1)
    and said on stderr, not lost."""
    from electrolocation.lab.experiments import run_table
    res = run_table(("large-delrin-fresh",), tmp_path / "t", trials=1, backend="model", progress=False,
                    n_particles=300, controllers=("min-variance",),
                    rrd_connect=f"rerun+http://127.0.0.1:{_free_port()}/proxy")
    assert len(res["trials"]) == 1 and not res["failures"]
    assert len(res["recording_errors"]) == 1, res["recording_errors"]
    assert "the viewer did not get the whole recording" in res["recording_errors"][0]
    assert "the viewer did not get the whole recording" in capsys.readouterr().err
    assert len(read_rrd(tmp_path / "t" / "recordings" / "large-delrin-fresh.rrd").steps(rs.PARTICLES)) >= 2


def test_a_recording_finished_at_once_raises_what_went_wrong():
    from electrolocation.lab.recording import _RELEASER, RecordingError

    def disk_full():
        raise OSError(28, "No space left on device")

    with pytest.raises(RecordingError, match="a recording could not be finished: .*No space left"):
        _RELEASER.finish_now(disk_full)


@pytest.mark.slow
def test_a_worker_trial_keeps_its_result_when_its_viewer_cannot_be_reached(tmp_path):
    """A trial whose recording is finished in the trial (worker processes do) reports the
    failure in its record instead of failing."""
    from electrolocation.lab.executors import ExecutorSpec
    from electrolocation.lab.experiments import run_table
    res = run_table(("large-delrin-fresh",), tmp_path / "t", trials=1, backend="model", progress=False,
                    n_particles=300, controllers=("min-variance",), executor_spec=ExecutorSpec(inline=False),
                    rrd_connect=f"rerun+http://127.0.0.1:{_free_port()}/proxy")
    assert len(res["trials"]) == 1 and not res["failures"]
    assert len(res["recording_errors"]) == 1 and "viewer did not get" in res["recording_errors"][0]
    assert "recording_error" not in res["trials"][0]
