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

from tests.helpers import make_scene, run_cli, sphere
from tests.rrd_read import read_blueprint, read_rrd
from tests.lab.test_recorder_rrd import M, drive
from electrolocation.lab import rerun_scene as rs
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.lab.recording import RerunRecorder


def _drain(storage, tmp_path, name):
    """What a memory sink holds so far, read back as a recording."""
    path = tmp_path / name
    path.write_bytes(storage.drain_as_bytes())
    return read_rrd(path)


def test_a_live_recorder_sends_each_row_as_it_is_logged(tmp_path):
    """A viewer watching sees each row once the recorder call that logged it returns: no row
    waits for the next one, nor for the end of the run."""
    scene = make_scene(sphere("target", material="delrin"))
    stream = rr.RecordingStream("electrolocation")
    storage = stream.memory_recording()
    rec = RerunRecorder(stream, scene=scene, live=True)
    meas = ModelBackend(scene, np.random.default_rng(0)).measure(1)
    rec.set_time(1, 0.25)
    rec.reading(meas)
    stream.flush()
    got = _drain(storage, tmp_path, "a.rrd")
    assert got.steps(rs.VOLTS).tolist() == [1]
    assert got.column(rs.VOLTS, "Scalars:scalars") == [[pytest.approx(float(meas.mean_v))]]
    assert got.rows[rs.VOLTS][0].sim_time_s == pytest.approx(0.25)
    pts = np.random.default_rng(1).normal(size=(M, 2)) * 0.01
    rec.set_time(2, 0.5)
    rec.belief(pts, pts.mean(0), np.cov(pts.T), 0.01)
    stream.flush()
    got = _drain(storage, tmp_path, "b.rrd")
    assert got.steps(rs.PARTICLES).tolist() == [2] and not got.rows[rs.VOLTS]    # step 1 sent once, not again
    assert [len(p) for p in got.column(rs.PARTICLES, "Points2D:positions")] == [M]
    rec.close()


def test_a_batched_recorder_keeps_rows_until_close(tmp_path):
    """The counterpart: with live=False nothing reaches the stream before close."""
    scene = make_scene(sphere("target", material="delrin"))
    stream = rr.RecordingStream("electrolocation")
    storage = stream.memory_recording()
    rec = RerunRecorder(stream, scene=scene, live=False)
    drive(rec, scene, np.random.default_rng(2), n_steps=3)
    stream.flush()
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
        out = run_cli("locate", "large-delrin-fresh", "--backend", "model", "--start", "30,-25", "--json",
                      "--particles", "500", "--connect", url)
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


@pytest.mark.slow
def test_a_viewer_that_cannot_be_reached_is_reported_and_the_trials_and_files_kept(tmp_path):
    """table1 --connect to a port nobody listens on: the trials run and are counted, the
    recording file is complete, and the failure is returned (so that the command says it and
    exits 1), not lost."""
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.lab.experiments import run_table
    res = run_table(("large-delrin-fresh",), tmp_path / "t", trials=1, backend="model", progress=False,
                    configs=[EstimatorConfig(controller="min-variance", n_particles=300)],
                    rrd_connect=f"rerun+http://127.0.0.1:{_free_port()}/proxy")
    assert len(res["trials"]) == 1 and not res["failures"]
    assert len(res["recording_errors"]) == 1, res["recording_errors"]
    assert "the viewer did not get the whole recording" in res["recording_errors"][0]
    assert len(read_rrd(tmp_path / "t" / "recordings" / "large-delrin-fresh.rrd").steps(rs.PARTICLES)) >= 2


@pytest.mark.slow
def test_closing_a_recording_whose_viewer_cannot_be_reached_raises_what_went_wrong():
    from electrolocation.lab.recording import RecordingError, open_recording
    stream = open_recording(connect=f"rerun+http://127.0.0.1:{_free_port()}/proxy")
    rec = RerunRecorder(stream, owns_stream=True, live=True)
    rec.set_time(1, 0.1)
    rec.reading(ModelBackend(make_scene(sphere("t", material="delrin")), np.random.default_rng(0)).measure(1))
    with pytest.raises(RecordingError, match="the viewer did not get the whole recording"):
        rec.close(timeout_s=1.0)


@pytest.mark.slow
def test_a_worker_trial_keeps_its_result_when_its_viewer_cannot_be_reached(tmp_path):
    """A trial whose recording is finished in the trial (worker processes do) reports the
    failure in its record instead of failing."""
    from electrolocation.lab.executors import ExecutorSpec
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.lab.experiments import run_table
    res = run_table(("large-delrin-fresh",), tmp_path / "t", trials=1, backend="model", progress=False,
                    configs=[EstimatorConfig(controller="min-variance", n_particles=300)], executor_spec=ExecutorSpec(inline=False),
                    rrd_connect=f"rerun+http://127.0.0.1:{_free_port()}/proxy")
    assert len(res["trials"]) == 1 and not res["failures"]
    assert len(res["recording_errors"]) == 1 and "viewer did not get" in res["recording_errors"][0]
    assert "recording_error" not in res["trials"][0]
