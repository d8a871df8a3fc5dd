"""The Gymnasium environments (electrolocation.lab.gym_env): API, seeding, spaces, rewards, rendering,
and the baselines reproducing ``locate`` on the same seeds."""

import argparse
import functools
import warnings
from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from electrolocation.lab.gym_env import LOCALISE_ID, MAP_LOCALISE_ID, LocaliseEnv  # noqa: E402
from electrolocation.lab.gym_policies import BaselinePolicy, run_episode  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
M = 200           # none of these properties depends on M


def make(env_id=LOCALISE_ID, **kw):
    kw.setdefault("n_particles", M)
    return gym.make(env_id, **kw)


def quiet_check_env(env, **kw):
    from gymnasium.utils.env_checker import check_env
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, **kw)
    # the one warning we accept: the action space is the paper's move in mm, not [-1, 1]
    other = [str(w.message) for w in caught if "normalized space" not in str(w.message)]
    assert not other, other


# ----------------------------------------------------------------- the Gymnasium API

def test_check_env_passes_with_both_render_modes(tmp_path):
    env = make(rrd=str(tmp_path / "check.rrd"))
    quiet_check_env(env.unwrapped)
    assert list(tmp_path.glob("check-*.rrd")), "the rerun render mode wrote no recording"


def test_check_env_passes_for_the_map_with_the_reading_observation_and_steps_reward():
    env = make(MAP_LOCALISE_ID, observation="reading", reward="steps")
    quiet_check_env(env.unwrapped, skip_render_check=True)
    assert set(env.observation_space.spaces) == {"reading_v", "carriage_mm", "n_readings"}


def test_both_ids_are_registered_with_the_papers_limit():
    for env_id, scene in ((LOCALISE_ID, "large-delrin-fresh"), (MAP_LOCALISE_ID, "global-six-cylinders")):
        assert gym.spec(env_id).max_episode_steps == 35
        env = make(env_id)
        assert env.unwrapped.scene.name == scene
        env.close()


def test_the_module_colon_id_form_imports_the_module_itself():
    env = gym.make(f"electrolocation.lab.gym_env:{LOCALISE_ID}", n_particles=M)
    assert isinstance(env.unwrapped, LocaliseEnv)


def _vector_fns(n):
    # functools.partial of gymnasium.make pickles by reference: the spawned workers import the module
    return [functools.partial(gym.make, f"electrolocation.lab.gym_env:{LOCALISE_ID}", n_particles=M)
            for _ in range(n)]


@pytest.mark.parametrize("kind", ["sync", "async"])
def test_vector_envs_of_four_run_the_single_envs_episodes(kind):
    """Sub-env i of a vector env reset with seed s runs the episode of a single env reset with s + i."""
    from gymnasium.vector import AsyncVectorEnv, SyncVectorEnv
    vec = SyncVectorEnv(_vector_fns(4)) if kind == "sync" else AsyncVectorEnv(_vector_fns(4))
    try:
        rng = np.random.default_rng(5)
        actions = rng.uniform(-10, 10, (6, 4, 2))
        obs, _ = vec.reset(seed=11)
        got = [obs]
        for a in actions:
            obs, reward, term, trunc, info = vec.step(a)
            got.append(obs)
            assert reward.shape == (4,) and term.shape == (4,)
            assert info["steps"].shape == (4,)
    finally:
        vec.close()
    for i in range(4):
        env = make()
        o, _ = env.reset(seed=11 + i)
        want = [o]
        done = False
        for a in actions:
            if done:
                break
            o, _, te, tr, _ = env.step(a[i])
            want.append(o)
            done = te or tr
        for k, w in enumerate(want):
            for key in w:
                np.testing.assert_array_equal(got[k][key][i], w[key], err_msg=f"env {i}, step {k}, {key}")


# ----------------------------------------------------------------- seeding

def _rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, info)]
    for a in actions:
        obs, r, te, tr, info = env.step(a)
        out.append((obs, r, info))
        if te or tr:
            break
    return out


def test_reset_with_a_seed_reproduces_an_episode_exactly():
    actions = np.random.default_rng(0).uniform(-12, 12, (10, 2))
    a = _rollout(make(), 3, actions)
    env = make()
    _rollout(env, 99, actions)                  # another episode first: nothing carries over
    b = _rollout(env, 3, actions)
    assert len(a) == len(b)
    for (oa, ra, ia), (ob, rb, ib) in zip(a, b):
        assert ra == rb
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
        assert ia.keys() == ib.keys()
        for k in ia:
            np.testing.assert_array_equal(ia[k], ib[k])
    c = _rollout(make(), 4, actions)
    assert not np.array_equal(a[0][0]["carriage_mm"], c[0][0]["carriage_mm"])


def test_reset_without_a_seed_continues_from_the_environments_generator():
    env = make()
    env.reset(seed=1)
    first = env.reset()[0]["carriage_mm"]
    env.reset(seed=1)
    assert np.array_equal(env.reset()[0]["carriage_mm"], first)


def test_a_start_can_be_given_and_is_checked():
    from electrolocation.estimator.backend import WorkspaceError
    env = make()
    obs, _ = env.reset(seed=0, options={"start_mm": (12.5, -30.0)})
    np.testing.assert_allclose(obs["carriage_mm"], [12.5, -30.0], atol=1e-4)
    with pytest.raises(WorkspaceError, match="outside the workspace"):
        env.reset(seed=0, options={"start_mm": (80.0, 0.0)})
    with pytest.raises(ValueError, match="unknown option"):
        env.reset(seed=0, options={"start": (0, 0)})


# ----------------------------------------------------------------- the baselines are locate

def _locate(scene_name, controller, seed, start=None, gains=None, ideal=False):
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.lab.commands.localise import run_locate
    from electrolocation.models.scene import load_scene
    ns = argparse.Namespace(seed=seed, start=start, image="model", backend="model", rig=None, json=True, rrd=None,
                            spawn=False, connect=None)
    config = EstimatorConfig(controller=controller, n_particles=M, gain_factors=gains or (1.0,))
    scene = load_scene(scene_name)
    return run_locate(ns, scene.as_ideal() if ideal else scene, config)[1]


def _same_trial(ep, want):
    info = ep["info"]
    assert info["steps"] == want["steps"] and info["success"] == want["success"]
    assert info["stopped"] == want["stopped"]
    # the move goes through mm and back: the same positions to rounding (most runs bit for bit)
    np.testing.assert_allclose(ep["path_mm"], want["path_mm"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(info["estimate_mm"], want["estimate_mm"], rtol=0, atol=1e-6)
    assert info["error_mm"] == pytest.approx(want["error_mm"], abs=1e-6)
    assert info["spread_mm"] == pytest.approx(want["spread_mm"], abs=1e-6)
    # the bound from the loop's bookkeeping, at the placed target and over the final belief
    assert info["crb_mm"] == pytest.approx(want["crb_mm"], rel=1e-9)
    assert info["crb_belief_mm"] == pytest.approx(want["crb_belief_mm"], rel=1e-9)


@pytest.mark.parametrize("env_id,scene", [(LOCALISE_ID, "large-delrin-fresh"), (LOCALISE_ID, "small-steel-salt"),
                                          (MAP_LOCALISE_ID, "global-six-cylinders")])
@pytest.mark.parametrize("controller", ["random-walk", "min-variance", "expected-variance"])
def test_a_wrapped_baseline_gives_locates_trial_on_the_same_seed(env_id, scene, controller):
    env = make(env_id, scene=scene)
    for seed in (0, 1):
        want = _locate(scene, controller, seed)
        ep = run_episode(env, BaselinePolicy(controller), seed=seed)
        _same_trial(ep, want)
        np.testing.assert_allclose(env.unwrapped.truth_xy_m * 1e3, want["truth_mm"], rtol=0, atol=1e-12)


@pytest.mark.parametrize("scene", ["large-delrin-fresh", "small-steel-salt"])
def test_the_info_gain_baseline_gives_locates_trial_on_the_same_seed(scene):
    env = make(scene=scene)
    for seed in (0, 1):
        _same_trial(run_episode(env, BaselinePolicy("info-gain"), seed=seed), _locate(scene, "info-gain", seed))


def test_a_given_start_is_locates_start_option():
    env = make()
    want = _locate("large-delrin-fresh", "min-variance", 7, start=np.array([-0.031, 0.022]))
    ep = run_episode(env, BaselinePolicy("min-variance"), seed=7, options={"start_mm": (-31.0, 22.0)})
    assert ep["info"]["steps"] == want["steps"]
    np.testing.assert_allclose(ep["path_mm"], want["path_mm"], rtol=0, atol=1e-9)


# ----------------------------------------------------------------- spaces

def test_every_observation_is_in_the_space_and_every_key_is_documented():
    doc = (ROOT / "docs" / "gym.md").read_text()
    for observation in ("belief", "reading"):
        env = make(observation=observation)
        rng = np.random.default_rng(1)
        for seed in range(3):
            obs, info = env.reset(seed=seed)
            assert env.observation_space.contains(obs)
            done = False
            while not done:
                obs, r, te, tr, info = env.step(rng.uniform(-15, 15, 2))
                assert env.observation_space.contains(obs), {k: v for k, v in obs.items()}
                done = te or tr
        missing = [k for k in (*obs, *info) if f"`{k}`" not in doc]
        assert not missing, f"docs/gym.md does not describe {missing}"


def test_the_histogram_holds_the_weight_near_the_carriage():
    """Cells of 15 mm over +/-60 mm around the carriage: weight 1 in all if every particle is near."""
    from electrolocation.lab.gym_env import belief_histogram
    p = np.array([[0.001, 0.001], [-0.0149, 0.0], [0.0599, -0.0599], [0.0601, 0.0]])
    h = belief_histogram(p, np.full(4, 0.25), np.zeros(2))
    assert h.shape == (8, 8) and h.sum() == pytest.approx(0.75)       # the last one is outside
    assert h[4, 4] == 0.25 and h[3, 4] == 0.25 and h[7, 0] == 0.25     # [-15, 0) mm is cell 3
    shifted = belief_histogram(p + [0.03, 0.0], np.full(4, 0.25), np.array([0.03, 0.0]))
    np.testing.assert_array_equal(h, shifted)                          # it moves with the carriage


def test_a_move_outside_the_box_is_clipped_and_reported():
    env = make()
    env.reset(seed=0, options={"start_mm": (0.0, 0.0)})
    _, _, _, _, info = env.step(np.array([25.0, -3.0]))
    assert info["clipped"] and info["clipped_action"] and not info["clipped_workspace"]
    np.testing.assert_allclose(info["move_mm"], [10.0, -3.0], atol=1e-9)
    _, _, _, _, info = env.step(np.array([4.0, 4.0]))
    assert not info["clipped"]
    np.testing.assert_allclose(info["move_mm"], [4.0, 4.0], atol=1e-9)


def test_a_move_out_of_the_workspace_stops_at_its_edge_and_is_reported():
    env = make()
    obs, _ = env.reset(seed=0, options={"start_mm": (55.0, -58.0)})
    obs, _, _, _, info = env.step(np.array([9.0, -9.0]))
    assert info["clipped"] and info["clipped_workspace"] and not info["clipped_action"]
    np.testing.assert_allclose(obs["carriage_mm"], [60.0, -60.0], atol=1e-4)
    np.testing.assert_allclose(info["move_mm"], [5.0, -2.0], atol=1e-9)


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [1.0], [1.0, 2.0, 3.0]])
def test_a_malformed_action_is_refused(bad):
    env = make()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="two finite numbers"):
        env.step(np.array(bad))


# ----------------------------------------------------------------- rewards

def test_the_logdet_reward_is_the_drop_of_ln_det_p():
    env = make()
    obs, _ = env.reset(seed=2)

    def logdet(o):
        pxx, pxy, pyy = np.asarray(o["cov_mm2"], float)
        return np.log((pxx + 0.01) * (pyy + 0.01) - pxy ** 2)

    first, total, done = logdet(obs), 0.0, False
    rng = np.random.default_rng(0)
    while not done:
        before = logdet(obs)
        obs, r, te, tr, _ = env.step(rng.uniform(-10, 10, 2))
        # from the float32 observation: agrees to float32's precision
        assert r == pytest.approx(before - logdet(obs), abs=1e-3)
        total += r
        done = te or tr
    assert total == pytest.approx(first - logdet(obs), abs=1e-3)


def test_the_steps_reward_is_minus_the_steps_and_35_more_for_a_wrong_stop():
    seen = set()
    for seed in range(12):
        env = make(reward="steps", n_particles=100)
        ep = run_episode(env, BaselinePolicy("random-walk"), seed=seed)
        info = ep["info"]
        wrong = info["stopped"] and info["error_mm"] > 15
        assert info["success"] == (info["stopped"] and not wrong)
        assert ep["return"] == -info["steps"] - (35 if wrong else 0)
        seen.add("wrong" if wrong else "success" if info["success"] else "lost")
        if {"wrong", "success"} <= seen:
            break
    assert {"wrong", "success"} <= seen, seen


def test_the_entropy_reward_uses_2_mm_cells_over_the_prior():
    env = make(reward="entropy")
    _, info = env.reset(seed=0)
    u = env.unwrapped
    box = u.prior
    p = u._pf.particles * 1e3
    counts, _, _ = np.histogram2d(p[:, 0], p[:, 1], bins=[60, 60],
                                  range=[[box.x_min_m * 1e3, box.x_max_m * 1e3], [box.y_min_m * 1e3, box.y_max_m * 1e3]])
    q = counts[counts > 0] / counts.sum()
    assert info["entropy"] == pytest.approx(-(q * np.log(q)).sum(), rel=1e-9)
    _, r, _, _, after = env.step(np.zeros(2))
    assert r == pytest.approx(info["entropy"] - after["entropy"])


def test_a_callable_reward_gets_the_two_infos():
    env = make(reward=lambda before, after: after["steps"] * 10 + before["steps"])
    env.reset(seed=0)
    assert env.step(np.zeros(2))[1] == 10
    assert env.step(np.zeros(2))[1] == 21


def test_an_episode_ends_at_the_papers_stop_and_after_35_readings():
    env = make(n_particles=100)
    ep = run_episode(env, BaselinePolicy("min-variance"), seed=0)
    assert ep["info"]["stopped"] and ep["info"]["spread_mm"] <= 10
    # staying in the far corner teaches nothing: truncated at 35. With Eq. 1's field: on the exact
    # one the default scene's filter, fed 19 readings at one place, collapses onto a wrong patch
    # (a wrong stop, docs/physics.md), which is not what this test is about
    from electrolocation.models.scene import DEFAULT_SCENE, load_scene
    env = make(scene=load_scene(DEFAULT_SCENE).with_field("dipole"))
    env.reset(seed=0, options={"start_mm": (-60.0, -60.0)})
    n = 0
    while True:
        _, _, te, tr, info = env.step(np.zeros(2))
        n += 1
        if te or tr:
            break
    assert (n, te, tr, info["steps"], info["success"]) == (35, False, True, 35, False)


# ----------------------------------------------------------------- rendering

def test_rgb_array_is_the_top_view_with_the_particles():
    env = make(render_mode="rgb_array")
    env.reset(seed=0)
    a = env.render()
    assert a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3 and a.shape[0] > 100
    rgb = a.astype(int)
    blue = (rgb[..., 2] - rgb[..., 0] > 40) & (rgb[..., 2] > 150)      # the particles: half-transparent tab:blue
    assert blue.sum() > 100
    env.step(np.array([8.0, 8.0]))
    assert not np.array_equal(a, env.render())


def test_rerun_mode_writes_one_recording_per_episode(tmp_path):
    from tests.rrd_read import read_rrd
    env = make(render_mode="rerun", rrd=str(tmp_path / "ep.rrd"))
    ep = run_episode(env, BaselinePolicy("random-walk"), seed=4)
    env.close()
    rec = read_rrd(tmp_path / "ep-4.rrd")
    steps = ep["info"]["steps"]
    assert len(rec.rows["belief/particles"]) == steps + 1
    assert list(rec.steps("sensor/volts")) == list(range(1, steps + 1))
    assert "truth/target" in rec.static
    assert env.render() is None


def test_rerun_mode_without_a_sink_keeps_the_last_episode_in_memory(tmp_path):
    """With neither rrd nor connect the episode is recorded in memory: its bytes are the same
    recording as the file sink's of the same episode (the rows of every entity, the steps), and a
    plain gymnasium.make passes check_env's render check for both modes."""
    from tests.rrd_read import read_rrd
    env = make(render_mode="rerun")
    with pytest.raises(RuntimeError, match="no finished episode"):
        env.unwrapped.recording_bytes()
    ep = run_episode(env, BaselinePolicy("random-walk"), seed=4)
    (tmp_path / "mem.rrd").write_bytes(env.unwrapped.recording_bytes())
    env.close()
    filed = make(render_mode="rerun", rrd=str(tmp_path / "ep.rrd"))
    run_episode(filed, BaselinePolicy("random-walk"), seed=4)
    filed.close()
    mem, ref = read_rrd(tmp_path / "mem.rrd", complete=False), read_rrd(tmp_path / "ep-4.rrd")
    steps = ep["info"]["steps"]
    assert list(mem.steps("sensor/volts")) == list(range(1, steps + 1))
    assert sorted(mem.entities()) == sorted(ref.entities())
    assert {k: len(v) for k, v in mem.rows.items()} == {k: len(v) for k, v in ref.rows.items()}
    with pytest.raises(RuntimeError, match="no finished episode"):
        make().unwrapped.recording_bytes()
    quiet_check_env(make().unwrapped)


# ----------------------------------------------------------------- backends and images

def test_on_the_twin_a_step_moves_the_carriage_by_the_action():
    env = make(backend="twin")
    obs, _ = env.reset(seed=0, options={"start_mm": (-20.0, 10.0)})
    obs, _, _, _, info = env.step(np.array([5.0, -3.0]))
    # the PID settles within 0.1 mm of the target (TwinBackend.settle_tol_m); info says where it got to
    np.testing.assert_allclose(obs["carriage_mm"], [-15.0, 7.0], atol=0.1)
    np.testing.assert_allclose(info["move_mm"], obs["carriage_mm"] - [-20.0, 10.0], atol=1e-4)
    env.close()


def test_an_image_file_must_fit_the_scene(tmp_path):
    from electrolocation.estimator.image import ImageError
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    path = model_image(load_scene("large-delrin-fresh")).save(tmp_path / "img.npz")
    assert make(image=str(path)).unwrapped.image.ave_v.shape == (31, 31)
    with pytest.raises(ImageError, match="image=.*another setup than scene 'small-steel-fresh'"):
        make(image=str(path), scene="small-steel-fresh")


# ----------------------------------------------------------------- arguments and the accuracy hooks

@pytest.mark.parametrize("kw,match", [(dict(backend="rig"), "backend"), (dict(observation="all"), "observation"),
                                      (dict(reward="speed"), "reward"), (dict(scene="global-six-cylinders"), "map"),
                                      (dict(task="map", scene="large-delrin-fresh"), "target"),
                                      (dict(n_particles=1), "n_particles")])
def test_bad_arguments_are_named(kw, match):
    with pytest.raises(ValueError, match=match):
        LocaliseEnv(**kw)


# ----------------------------------------------------------------- truth, the ideal twin, the bound

def test_the_episode_is_scored_against_the_target_as_placed():
    from electrolocation.models.scene import load_scene
    stated = np.asarray(load_scene("large-delrin-fresh").truth_xy_m, float)
    env = make()
    placed = []
    for seed in (0, 1):
        env.reset(seed=seed)
        truth = env.unwrapped.truth_xy_m.copy()
        placed.append(truth)
        _, _, _, _, info = env.step(np.zeros(2))
        assert info["error_mm"] == pytest.approx(np.linalg.norm(info["estimate_mm"] - truth * 1e3), abs=1e-9)
        assert info["error_mm"] != pytest.approx(np.linalg.norm(info["estimate_mm"] - stated * 1e3), abs=1e-6)
    # the scene's placement error puts the target off where it is stated, differently per episode
    assert not np.allclose(placed[0], stated, atol=1e-6) and not np.allclose(placed[0], placed[1], atol=1e-6)


def test_ideal_puts_the_target_where_the_scene_states_it_and_is_locate_ideal():
    from electrolocation.models.scene import load_scene
    env = make(ideal=True)
    ep = run_episode(env, BaselinePolicy("min-variance"), seed=3)
    np.testing.assert_array_equal(env.unwrapped.truth_xy_m, load_scene("large-delrin-fresh").truth_xy_m)
    _same_trial(ep, _locate("large-delrin-fresh", "min-variance", 3, ideal=True))


def test_the_bound_starts_at_the_priors_and_never_rises():
    env = make()
    _, info = env.reset(seed=2)
    pr = env.unwrapped.prior
    wx, wy = pr.x_max_m - pr.x_min_m, pr.y_max_m - pr.y_min_m
    # no reading yet: the bound of the uniform prior box's covariance, sqrt((wx^2 + wy^2) / 12)
    assert info["crb_mm"] == pytest.approx(np.sqrt((wx ** 2 + wy ** 2) / 12) * 1e3, abs=1e-6)   # to its rounding
    assert "crb_belief_mm" not in info
    bounds, policy, done = [info["crb_mm"]], BaselinePolicy("min-variance"), False
    while not done:
        _, _, term, trunc, info = env.step(policy(None, env))
        bounds.append(info["crb_mm"])
        done = term or trunc
    # each reading adds a positive semi-definite information term: the bound cannot rise
    assert all(b1 <= b0 * (1 + 1e-12) for b0, b1 in zip(bounds, bounds[1:]))
    assert bounds[-1] < bounds[0] and info["crb_belief_mm"] > 0



def test_the_carried_bound_is_the_bound_recomputed_over_every_reading_so_far():
    # the environment carries the information at the truth from step to step; recomputed from
    # scratch over the path (one reading per place, the environment's image) it is the same number
    from electrolocation.estimator import crb
    env = make()
    u = env.unwrapped
    env.reset(seed=4)
    policy, done, n = BaselinePolicy("min-variance"), False, 0
    while not done:
        _, _, term, trunc, info = env.step(policy(None, env))
        steps = [crb.Step(u.image, xy, 1) for xy in u.path_m]
        assert info["crb_mm"] == round(crb.bound_at(steps, u.prior, u.truth_xy_m) * 1e3, 6)
        done, n = term or trunc, n + 1
    assert n >= 3


def test_without_the_belief_bound_an_episode_is_the_same_but_for_that_key():
    infos = []
    for belief_bound in (True, False):
        env = make(belief_bound=belief_bound)
        infos.append(run_episode(env, BaselinePolicy("min-variance"), seed=5)["info"])
    with_it, without = infos
    assert with_it.pop("crb_belief_mm") > 0 and "crb_belief_mm" not in without
    assert with_it.keys() == without.keys()
    for k in with_it:
        np.testing.assert_array_equal(with_it[k], without[k], err_msg=k)

# ----------------------------------------------------------------- gain switching

def test_gain_switching_adds_a_gain_choice_and_passes_check_env():
    env = make(gain_switching=True)
    space = env.unwrapped.action_space
    assert isinstance(space, gym.spaces.Dict) and space["gain"] == gym.spaces.Discrete(2)
    assert space["move"] == gym.spaces.Box(-10, 10, (2,), np.float64)
    assert env.unwrapped.images.gains == pytest.approx([env.unwrapped.scene.amplifier.gain,
                                                        0.1 * env.unwrapped.scene.amplifier.gain])
    quiet_check_env(env.unwrapped, skip_render_check=True)
    assert "gain_index" in env.unwrapped.observation_space.spaces
    assert LocaliseEnv(n_particles=M).action_space == gym.spaces.Box(-10, 10, (2,), np.float64)


def test_a_gain_change_sets_the_backends_gain_and_weighs_the_reading_with_its_image():
    env = make(gain_switching=(1.0, 0.1)).unwrapped
    env.reset(seed=4, options={"start_mm": (-20.0, 10.0)})
    g0 = env.scene.amplifier.gain
    assert env._backend.electronics.amp.gain == g0
    _, _, _, _, info = env.step({"move": np.zeros(2), "gain": 0})
    assert info["gain_index"] == 0 and env._taken[-1].image is env.images.images[0]
    t0 = env._backend.measure_time_s
    _, _, _, _, info = env.step({"move": np.zeros(2), "gain": 1})
    assert env._backend.electronics.amp.gain == pytest.approx(0.1 * g0) and info["gain"] == pytest.approx(0.1 * g0)
    assert info["gain_index"] == 1
    switched = env._backend.measure_time_s - t0
    # the filter weighed this reading, and the bound counts it, with the low gain's image
    assert env._taken[-1].image is env.images.images[1]
    assert env.images.images[1] is not env.images.images[0]
    # the switch costs the electronics' settling on the measuring clock, 1 ms + 7 low-pass time
    # constants (twin.electronics); staying at the gain costs only the reading
    from electrolocation.twin.electronics import GAIN_SWITCH_S
    t1 = env._backend.measure_time_s
    env.step({"move": np.zeros(2), "gain": 1})
    stayed = env._backend.measure_time_s - t1
    assert switched - stayed == pytest.approx(GAIN_SWITCH_S + 7 * env.scene.amplifier.lowpass_tau_s, rel=1e-9)


@pytest.mark.parametrize("controller", ["info-gain", "random-walk"])
def test_a_baseline_with_gain_switching_gives_locate_gains_trial(controller):
    env = make(gain_switching=(1.0, 0.1))
    for seed in (0, 5):
        want = _locate("large-delrin-fresh", controller, seed, gains=(1.0, 0.1))
        policy, obs, gains, done = BaselinePolicy(controller), env.reset(seed=seed)[0], [], False
        while not done:
            obs, _, term, trunc, info = env.step(policy(obs, env))
            gains.append(info["gain"])
            done = term or trunc
        _same_trial({"info": info, "path_mm": env.unwrapped.path_m * 1e3}, want)
        assert gains == pytest.approx(want["gains"], rel=1e-12)
        if controller == "random-walk":                   # it picks the gain at random: both are used
            assert len(set(gains)) == 2


def test_gain_switching_refuses_a_bare_move_and_bad_gains():
    env = make(gain_switching=True)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="dict with 'move'"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="gain must be an index"):
        env.step({"move": np.zeros(2), "gain": 2})
    with pytest.raises(ValueError, match="gain_switching"):
        LocaliseEnv(gain_switching=(0.5, 0.1))           # no 1: the scene's gain, where a run starts


def test_the_docs_describe_the_wired_hooks():
    doc = (ROOT / "docs" / "gym.md").read_text()
    assert "until the accuracy work" not in doc and "NotImplementedError" not in doc
    for word in ("crb_mm", "gain_switching", "truth_of", "ideal", "info-gain"):
        assert word in doc, word


def test_the_off_grid_table_covers_the_reach_and_moves_only_the_far_particles_likelihood_a_little():
    """off_grid_table_mm: the image's off-grid model tabulated once over every particle of the prior seen
    from every carriage position; the draws, the readings and the on-grid predictions are the plain
    environment's to the bit, the far ones within 0.2 % of the noise sd, the first estimate to 0.05 mm."""
    from electrolocation.estimator.image import OffGridTable
    env, plain = LocaliseEnv(n_particles=M, off_grid_table_mm=1.0), LocaliseEnv(n_particles=M)
    table = env.image.off_grid_model
    pr, ws = env.prior, env.workspace
    assert isinstance(table, OffGridTable)
    assert table.covers(pr.x_min_m - ws.x_max_m, pr.x_max_m - ws.x_min_m, pr.y_min_m - ws.y_max_m, pr.y_max_m - ws.y_min_m)
    env.reset(seed=5)
    plain.reset(seed=5)
    np.testing.assert_array_equal(env._pf.particles, plain._pf.particles)
    rel = env._pf.particles - env._here
    inside = env.image.inside(rel)
    assert 0 < inside.sum() < M
    (a, v), (b, w) = env.image.lookup(rel), plain.image.lookup(rel)
    np.testing.assert_array_equal(a[inside], b[inside])
    sd = np.sqrt(w[~inside])
    assert np.all(np.abs(a[~inside] - b[~inside]) < 2e-3 * sd)
    np.testing.assert_allclose(v, w, rtol=1e-12)
    o1, *_, i1 = env.step(np.array([4.0, -3.0]))
    o2, *_, i2 = plain.step(np.array([4.0, -3.0]))
    assert i1["reading_v"] == i2["reading_v"]
    assert np.abs(o1["mean_mm"] - o2["mean_mm"]).max() < 0.05


def test_a_trial_tabulates_its_image_with_off_grid_table_mm():
    """run_trial (locate, the tables) applies the setting to the trial's image; 0 leaves the model."""
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.estimator.image import OffGridTable
    from electrolocation.lab.trial import trial_image
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    scene = load_scene("large-delrin-fresh")
    im = model_image(scene)
    assert trial_image(scene, im, EstimatorConfig()) is im
    got = trial_image(scene, im, EstimatorConfig(off_grid_table_mm=2.0))
    assert isinstance(got.off_grid_model, OffGridTable) and got.off_grid_model.model is im.off_grid_model
