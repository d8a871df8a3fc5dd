"""Twin runs in native batches (electrolocation.twin.batch): an image survey stepped by mujoco.rollout
and read through the field plugin in threads is the pose-by-pose survey bit for bit; threads do not
change it; without the plugin the survey keeps the pose-by-pose path."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from electrolocation.estimator.survey import record_image
from electrolocation.lab.backends import build_backend
from electrolocation.lab.trial import condition_scene
from electrolocation.twin import batch, plugin
from electrolocation.twin.backend import TwinBackend

ROOT = Path(__file__).resolve().parents[2]
STEP_M = 0.008          # a coarser grid than the scenes' (11 x 11 points for the small targets): the same path kind
needs_plugin = pytest.mark.skipif(not plugin.available(), reason=f"plugin not built: {plugin.unavailable_reason()}")


def _survey_backend(scene, seed):
    rng = np.random.default_rng(seed)
    return build_backend("twin", scene, rng, limits=scene.survey_box, place_target=False), rng


def _after(b, rng):
    """What a survey leaves behind: the backend's clocks, counters, carriage and its generator's next draw."""
    return (b.clock_s, b.move_time_s, b.measure_time_s, b.n_moves, b.n_readings, tuple(b.position()),
            tuple(b.twin.data.act), b.rig.baseline_v, b.rig.temperature_c, float(rng.random()))


@needs_plugin
@pytest.mark.parametrize("condition", ["small-steel-salt", "large-delrin-fresh"])
def test_batched_survey_is_the_pose_by_pose_survey_bit_for_bit(condition):
    """The scenes' imperfections on (drifting water and baseline, motor interference, backlash): every
    draw of the run's generator and every reading where the pose-by-pose survey has it."""
    scene = condition_scene(condition, False)
    assert scene.imperfections.active
    out = {}
    for batched in (False, True):
        b, rng = _survey_backend(scene, 11)
        assert b.twin.sensor_path == "plugin"
        img = record_image(b, scene, n_readings=5, rng=rng, step_m=STEP_M, batched=batched)
        out[batched] = (img, _after(b, rng), b.twin.sense())
        b.close()
    (ref, ref_after, ref_sense), (got, got_after, got_sense) = out[False], out[True]
    assert np.isfinite(ref.ave_v).all() and np.isfinite(ref.var_v).all()
    assert np.array_equal(ref.ave_v, got.ave_v) and np.array_equal(ref.var_v, got.var_v)
    assert ref_after == got_after
    assert ref_sense == got_sense             # the plugin's state (baseline, water, last move) left as sense() left it
    assert np.ptp(ref.ave_v) > 10 * np.sqrt(np.median(ref.var_v))   # an image, not noise


@needs_plugin
def test_measure_poses_matches_move_and_measure_noise_free():
    scene = condition_scene("large-steel-fresh", False)
    poses = np.array([[0.01, -0.02], [0.014, -0.02], [-0.03, 0.01], [-0.03, 0.01]])   # the last one: no move
    runs = []
    for batched in (False, True):
        b = TwinBackend(scene, np.random.default_rng(3), noise_free=True, limits=scene.survey_box)
        if batched:
            ms = b.measure_poses(poses, 3)
        else:
            ms = []
            for p in poses:
                b.move_to(p)
                ms.append(b.measure(3))
        left = (b.twin.data.qpos.copy(), b.twin.data.qvel.copy(), b.twin.data.act.copy(),
                b.twin.data.qacc_warmstart.copy(), b.twin.data.ctrl.copy())
        b.move_to([0.02, 0.03])        # and on pose by pose from where the batch left the twin
        ms.append(b.measure(3))
        runs.append((ms, b.clock_s, b.n_moves, left))
        b.close()
    (ref, c0, n0, left0), (got, c1, n1, left1) = runs
    assert (c0, n0) == (c1, n1)
    assert all(np.array_equal(a, g) for a, g in zip(left0, left1))       # the warm start included
    for a, g in zip(ref, got):
        assert np.array_equal(a.readings_v, g.readings_v) and np.array_equal(a.position_m, g.position_m)
        assert (a.mean_v, a.var_v, a.saturated, a.duration_s) == (g.mean_v, g.var_v, g.saturated, g.duration_s)


@needs_plugin
def test_two_threads_give_the_one_threads_images_and_the_single_surveys():
    """Two paths side by side (different scenes, different generators) on one and on two native
    threads, and each alone pose by pose: the same images."""
    scenes = [condition_scene(c, False) for c in ("small-delrin-fresh", "large-steel-salt")]
    results = {}
    for nthread in (1, 2):
        made = [_survey_backend(s, 20 + k) for k, s in enumerate(scenes)]
        results[nthread] = batch.survey_images([b for b, _ in made], scenes, n_readings=4, step_m=2 * STEP_M,
                                               nthread=nthread)
        for b, _ in made:
            b.close()
    alone = []
    for k, s in enumerate(scenes):
        b, rng = _survey_backend(s, 20 + k)
        alone.append(record_image(b, s, n_readings=4, rng=rng, step_m=2 * STEP_M, batched=False))
        b.close()
    for one, two, ref in zip(results[1], results[2], alone):
        for img in (one, two):
            assert np.array_equal(img.ave_v, ref.ave_v) and np.array_equal(img.var_v, ref.var_v)
    assert not np.array_equal(alone[0].ave_v, alone[1].ave_v)


@needs_plugin
def test_readings_in_a_rollout_on_one_and_two_threads_are_the_twins():
    """One path whose readings go through one-step rollouts in native threads (read_in_rollout):
    one thread, two threads and the pose-by-pose measure, the same readings."""
    scene = condition_scene("global-six-cylinders", False)
    poses = [[0.0, 0.0], [0.01, 0.0], [0.01, 0.012], [-0.02, 0.004]]
    got = []
    for nthread in (1, 2, None):
        b = TwinBackend(scene, np.random.default_rng(8), limits=scene.survey_box)
        if nthread is None:
            ms = []
            for p in poses:
                b.move_to(p)
                ms.append(b.measure(4))
        else:
            ms = batch.run_poses([b], [poses], 4, nthread=nthread, read_in_rollout=True)[0]
        got.append(np.concatenate([m.readings_v for m in ms]))
        b.close()
    assert np.array_equal(got[0], got[1]) and np.array_equal(got[0], got[2])
    assert np.ptp(got[0]) > 0


@needs_plugin
def test_a_rollout_goes_on_exactly_only_with_its_warm_start():
    """Why each pose's rollouts continue from the last one's MjData: split at step 180 of the first
    survey move of small-steel-salt, the second half with the warm start the first left is the one
    rollout's to the bit; with the cleared warm start a rollout starts from, it is not."""
    scene = condition_scene("small-steel-salt", False)
    b = TwinBackend(scene, np.random.default_rng(11), limits=scene.survey_box, place_target=False)
    m = batch._physics_model(b)
    spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    x0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(b.twin.model, b.twin.data, x0, int(mujoco.mjtState.mjSTATE_TIME) | int(mujoco.mjtState.mjSTATE_PHYSICS))
    b.twin.command(scene.truth_xy_m + [0.04, 0.04])
    ctrl = b.twin.data.ctrl.copy()[None, None]
    b.close()
    d = mujoco.MjData(m)
    with mujoco.rollout.Rollout(nthread=0) as r:
        whole, _ = r.rollout(m, d, x0[None], ctrl, nstep=360)
        first, _ = r.rollout(m, d, x0[None], ctrl, nstep=180)
        ws = d.qacc_warmstart.copy()
        warm, _ = r.rollout(m, d, first[:, -1], ctrl, nstep=180, initial_warmstart=ws[None])
        cold, _ = r.rollout(m, d, first[:, -1], ctrl, nstep=180)
    assert np.array_equal(warm[0, -1], whole[0, -1])
    assert not np.array_equal(cold[0, -1], whole[0, -1])


@needs_plugin
def test_rollout_of_the_physics_copy_steps_as_the_twin():
    """The carriage's rollout (the twin's model without its sensors) against the twin's own mj_step."""
    scene = condition_scene("small-steel-fresh", False)
    b = TwinBackend(scene, np.random.default_rng(0), limits=scene.survey_box)
    twin = b.twin
    m = batch._physics_model(b)
    spec = int(mujoco.mjtState.mjSTATE_TIME) | int(mujoco.mjtState.mjSTATE_PHYSICS)
    x0 = np.empty(mujoco.mj_stateSize(twin.model, spec))
    mujoco.mj_getState(twin.model, twin.data, x0, spec)
    twin.command(twin.position() + [0.006, -0.004])
    with mujoco.rollout.Rollout(nthread=0) as r:
        st, _ = r.rollout(m, mujoco.MjData(m), x0[None], twin.data.ctrl.copy()[None, None], nstep=300)
    twin.step(300)
    x1 = np.empty_like(x0)
    mujoco.mj_getState(twin.model, twin.data, x1, spec)
    b.close()
    assert np.array_equal(st[0, -1], x1)
    assert abs(x1[1] - x0[1]) > 1e-3           # it moved


def test_a_twin_on_the_callback_keeps_the_pose_by_pose_survey():
    """The plugin hidden (as when it was not built): the twin reads through the Python callback,
    measure_poses declines, and record_image(batched=True) records the image pose by pose."""
    code = (
        "import numpy as np\n"
        "from electrolocation.lab.trial import condition_scene\n"
        "from electrolocation.lab.backends import build_backend\n"
        "from electrolocation.estimator.survey import record_image\n"
        "from electrolocation.twin import batch\n"
        "s = condition_scene('large-steel-fresh', False)\n"
        "imgs = []\n"
        "for batched in (True, False):\n"
        "    rng = np.random.default_rng(5)\n"
        "    b = build_backend('twin', s, rng, limits=s.survey_box, place_target=False)\n"
        "    assert b.twin.sensor_path == 'callback'\n"
        "    assert b.measure_poses([b.position()], 2) is None\n"
        "    assert 'callback' in batch.available(b)[1]\n"
        f"    imgs.append(record_image(b, s, n_readings=3, rng=rng, step_m={3 * STEP_M}, batched=batched))\n"
        "    b.close()\n"
        "assert np.isfinite(imgs[0].ave_v).all()\n"
        "assert np.array_equal(imgs[0].ave_v, imgs[1].ave_v) and np.array_equal(imgs[0].var_v, imgs[1].var_v)\n"
        "print('ok')\n")
    env = dict(os.environ, ELECTROLOCATION_NO_PLUGIN="1")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_run_poses_refuses_what_it_cannot_batch():
    scene = condition_scene("large-steel-fresh", False)
    b = TwinBackend(scene, np.random.default_rng(0))
    try:
        with pytest.raises(ValueError, match="backends but"):
            batch.run_poses([b], [], 2)
        b.twin.sensors_every_step = True
        with pytest.raises(ValueError, match="every step"):
            batch.run_poses([b], [[b.position()]], 2)
    finally:
        b.twin.sensors_every_step = False
        b.close()
