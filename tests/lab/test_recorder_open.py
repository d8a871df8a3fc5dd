"""Opening recordings from CLI arguments, the null recorder, and the drawing helpers."""

import argparse
import math

import numpy as np
import pytest
from matplotlib.path import Path as PolyPath

from electrolocation.estimator import recorder as recorder_module
from electrolocation.estimator.backend import UsageError
from electrolocation.lab.args import add_recording_arguments
from tests.helpers import make_scene, sphere
from tests.rrd_read import read_rrd
from electrolocation.lab import recording as trec
from electrolocation.lab import rerun_scene as rs
from electrolocation.lab.recording import (NoRecording, RerunRecorder, covariance_ellipse, recorder_for_trial,
                           recorder_from_args, trial_rrd_path)


def _args(*argv):
    p = argparse.ArgumentParser()
    add_recording_arguments(p)
    return p.parse_args(list(argv))


@pytest.fixture
def scene():
    return make_scene(sphere("target", x=5, y=5, material="delrin"))


def test_no_recording_arguments_give_a_null_recorder(scene):
    er = recorder_module
    rec = recorder_from_args(_args(), app_id="electrolocation", scene=scene)
    assert isinstance(rec, er.NullRecorder) and isinstance(rec, er.Recorder)
    with rec:
        rec.belief(np.zeros((3, 2)), np.zeros(2), np.eye(2), 0.0)


def test_rrd_argument_writes_a_file(scene, tmp_path):
    out = tmp_path / "sub" / "run.rrd"
    rec = recorder_from_args(_args("--rrd", str(out)), app_id="electrolocation", scene=scene)
    assert isinstance(rec, RerunRecorder)
    rec.set_time(1, 0.5)
    rec.scene(scene, None)
    rec.close()
    rec.close()  # twice is harmless
    r = read_rrd(out)                           # complete once close() returned
    assert "world/objects/target" in r.static and r.n_blueprints == 1


def test_suffix_goes_into_the_file_name(scene, tmp_path):
    rec = recorder_from_args(_args("--rrd", str(tmp_path / "t1.rrd")), app_id="electrolocation", scene=scene,
                             suffix="large delrin/fresh")
    rec.close()
    assert (tmp_path / "t1-large_delrin_fresh.rrd").is_file()


def test_spawn_without_a_display_says_so_once_and_records_nothing(scene, monkeypatch, capsys):
    monkeypatch.setattr(trec.sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(trec, "_NO_VIEWER_NOTED", False)
    rec = recorder_from_args(_args("--spawn"), app_id="electrolocation", scene=scene)
    assert isinstance(rec, NoRecording)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--spawn" in err[0] and "display" in err[0]


def test_spawn_without_a_display_still_writes_the_file(scene, monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(trec.sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "both.rrd"
    rec = recorder_from_args(_args("--spawn", "--rrd", str(out)), app_id="electrolocation", scene=scene)
    assert isinstance(rec, RerunRecorder)
    rec.close()
    assert out.is_file()


def test_a_bad_connect_url_is_one_line_naming_it(scene):
    with pytest.raises(UsageError) as exc:
        recorder_from_args(_args("--connect", "localhost:9876"), app_id="electrolocation", scene=scene)
    msg = str(exc.value)
    assert "--connect" in msg and "localhost:9876" in msg and "rerun+http://" in msg and "\n" not in msg


def test_trial_recordings_have_their_own_files(scene, tmp_path):
    rec = recorder_for_trial(tmp_path, "large-delrin-fresh", "minvar", 7, scene=scene)
    rec.set_time(0, 0.0)
    rec.truth(np.array([0.001, 0.002]))
    rec.close()
    p = trial_rrd_path(tmp_path, "large-delrin-fresh", "minvar", 7)
    assert p.name == "large-delrin-fresh-minvar-007.rrd" and p.is_file()
    np.testing.assert_allclose(read_rrd(p).static[rs.TRUTH]["Points2D:positions"][0], [0.001, 0.002])


def test_rerun_recorder_refuses_a_non_stream():
    with pytest.raises(TypeError, match="RecordingStream"):
        RerunRecorder(object())


# ------------------------------------------------------------------ drawing

def test_covariance_ellipse_axes_closed_form():
    sx, sy = 0.004, 0.001
    out = covariance_ellipse([0.01, -0.02], np.diag([sx**2, sy**2]))
    k = math.sqrt(-2 * math.log(0.05))       # 2.4477 sigma: the 95 % contour of a 2-D Gaussian
    np.testing.assert_allclose(out[0], out[-1])
    np.testing.assert_allclose(out[:, 0].max() - 0.01, k * sx, rtol=1e-3)
    np.testing.assert_allclose(out[:, 1].max() + 0.02, k * sy, rtol=1e-3)


def test_covariance_ellipse_holds_95_percent_of_samples():
    rng = np.random.default_rng(5)
    cov = np.array([[9.0, 4.0], [4.0, 3.0]]) * 1e-6
    c = np.array([0.02, 0.03])
    pts = rng.multivariate_normal(c, cov, 40_000)
    inside = PolyPath(covariance_ellipse(c, cov)).contains_points(pts).mean()
    assert inside == pytest.approx(0.95, abs=0.006)   # 64-gon inscribed: a hair under 95 %


def test_covariance_ellipse_refuses_nan():
    assert covariance_ellipse([0, 0], np.full((2, 2), np.nan)) is None


def test_mesh_target_is_drawn_where_its_ellipsoid_is():
    trimesh = pytest.importorskip("trimesh")
    from electrolocation.models.scene import load_scene
    scene = load_scene("capsule-steel-fresh")
    obj = scene.objects[0]
    arch = rs._object_archetype(obj, scene.water_depth_m, rs.CONDUCTOR_RGBA)
    verts = np.asarray(arch.vertex_positions.as_arrow_array().to_pylist(), float)
    faces = np.asarray(arch.triangle_indices.as_arrow_array().to_pylist(), int)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    # the placed mesh's centre of mass is the object position, and its inertia is that of the
    # scene's ellipsoid (semi-axes a, b, c along the rotation's columns): for a solid ellipsoid
    # of volume V, I = V/5 diag(b^2 + c^2, a^2 + c^2, a^2 + b^2) in its own axes.
    np.testing.assert_allclose(mesh.center_mass, obj.position_m, atol=2e-5)
    a, b, c = obj.semi_axes_m
    r = obj.rotation_matrix
    expected = r @ np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) @ r.T * mesh.volume / 5
    np.testing.assert_allclose(mesh.moment_inertia, expected, atol=1e-3 * np.abs(expected).max())


def test_recorder_from_args_takes_the_scene_positionally(scene, tmp_path):
    out = tmp_path / "pos.rrd"
    rec = recorder_from_args(_args("--rrd", str(out)), scene)
    rec.scene(scene, None)
    rec.close()
    assert "world/objects/target" in read_rrd(out).static


def test_recorder_without_a_twin_never_imports_mujoco():
    """Recording a field-model run (or a rig run) must not pull in MuJoCo."""
    import subprocess
    import sys
    code = ("import sys, numpy as np; from electrolocation.lab.recording import RerunRecorder, open_recording; "
            "from electrolocation.twin.model_backend import ModelBackend; from tests.helpers import make_scene, sphere; "
            "s = make_scene(sphere('t', material='delrin')); b = ModelBackend(s, np.random.default_rng(0)); "
            "r = RerunRecorder(open_recording(rrd=sys.argv[1]), owns_stream=True); r.scene(s, b); "
            "r.carriage(b.position(), b); r.close(); sys.exit(1 if 'mujoco' in sys.modules else 0)")
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        p = subprocess.run([sys.executable, "-c", code, f"{d}/x.rrd"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr


def test_a_forgotten_close_still_completes_the_file(tmp_path):
    """Batched rows reach the file at interpreter exit even if nobody calls close()."""
    import subprocess
    import sys
    out = tmp_path / "forgot.rrd"
    code = ("import sys, numpy as np, argparse; from electrolocation.lab.recording import recorder_from_args; "
            "r = recorder_from_args(argparse.Namespace(rrd=sys.argv[1], spawn=False, connect=None)); "
            "[(r.set_time(k, 0.1 * k), r.belief(np.zeros((5, 2)), np.zeros(2), np.eye(2) * 1e-6, 0.001)) "
            "for k in range(3)]")
    p = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert sorted(read_rrd(out).steps(rs.PARTICLES)) == [0, 1, 2]


def test_both_recorders_satisfy_the_estimators_protocol(scene, tmp_path):
    er = recorder_module
    rec = RerunRecorder(trec.open_recording(rrd=tmp_path / "p.rrd"), owns_stream=True)
    assert isinstance(rec, er.Recorder) and isinstance(NoRecording(), er.Recorder)
    rec.close()


def _threads() -> int:
    from pathlib import Path
    return len(list(Path("/proc/self/task").iterdir()))


def test_closed_recordings_free_their_stream_threads(scene, tmp_path):
    """rerun-sdk 0.41 keeps two threads of every closed stream until an orphan sweep; the
    recorder runs one when it closes its stream. (The blueprint stream each recording makes,
    two threads more, is not freed: rerun's public API gives no handle to it; docs/rerun.md.)"""
    import gc
    from pathlib import Path

    if not Path("/proc/self/task").is_dir():
        pytest.skip("counts the process's threads through /proc/self/task (Linux only)")
    recorder_for_trial(tmp_path, "warm", "up", 0, scene=scene).close()
    gc.collect()
    before = _threads()
    for i in range(10):
        recorder_for_trial(tmp_path, "cond", "ctl", i, scene=scene).close()
    gc.collect()
    grown = _threads() - before
    assert grown <= 2 * 10 + 2, f"{grown} threads more after 10 recordings: the closed streams' were not freed"
    assert len(list(tmp_path.glob("cond-ctl-*.rrd"))) == 10


def test_freeing_recordings_keeps_a_global_rr_init_recording(scene, tmp_path):
    """rerun's orphan sweep would drop a global recording set by rr.init() that only rerun
    holds; ours must leave a user's own logging alone."""
    import rerun as rr

    mine = tmp_path / "mine.rrd"
    rr.init("someone-else")
    try:
        rr.save(str(mine))
        rr.log("user/before", rr.Points2D([[0.0, 0.0]]))
        recorder_for_trial(tmp_path, "cond", "ctl", 0, scene=scene).close()
        assert rr.get_global_data_recording() is not None
        rr.log("user/after", rr.Points2D([[1.0, 1.0]]))
        rr.get_global_data_recording().disconnect()
    finally:
        rr.set_global_data_recording(None)
    assert {"user/before", "user/after"} <= read_rrd(mine).entities()


def test_an_open_recorder_holds_the_sweep_back(scene, tmp_path, monkeypatch):
    """While a recorder is open (its viewer may be slow or unreachable: the sweep flushes
    every stream and would block on it), closing another one does not sweep."""
    from rerun import bindings

    calls = []
    monkeypatch.setattr(bindings, "flush_and_cleanup_orphaned_recordings", lambda: calls.append(1))
    open_one = recorder_for_trial(tmp_path, "cond", "ctl", 1, scene=scene)
    recorder_for_trial(tmp_path, "cond", "ctl", 2, scene=scene).close()
    assert calls == []
    open_one.close()
    assert calls == [1]


@pytest.mark.parametrize("where", ["a directory", "under a file"])
def test_an_unwritable_rrd_path_is_one_clear_error_naming_it(scene, tmp_path, where):
    if where == "a directory":
        bad = tmp_path / "adir.rrd"
        bad.mkdir()
    else:
        (tmp_path / "plain").write_text("not a folder")
        bad = tmp_path / "plain" / "run.rrd"
    with pytest.raises(UsageError) as err:
        recorder_from_args(_args("--rrd", str(bad)), scene)
    message = str(err.value)
    assert str(bad) in message and message.startswith("--rrd ") and "\n" not in message
    assert ("is a folder, expected a file name" if where == "a directory" else "is a file, not a folder") in message
