"""The batched environment (electrolocation.lab.gym_vector.BatchLocaliseEnv): N episodes in one step,
against N single environments on the same seeds and actions, and Gymnasium's vector API."""

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from electrolocation.lab.gym_env import LOCALISE_ID, MAP_LOCALISE_ID, LocaliseEnv  # noqa: E402
from electrolocation.lab.gym_vector import BatchLocaliseEnv  # noqa: E402

M = 300


def _run_singles(n, seed, actions, **kw):
    """N single environments reset with seed + i, stepped with ``actions`` (T, N, 2), each reset
    without a seed after it ends (a vector env's next-step autoreset): per step (obs, reward, term, trunc, info)."""
    envs = [LocaliseEnv(n_particles=M, belief_bound=False, **kw) for _ in range(n)]
    first = [e.reset(seed=seed + i) for i, e in enumerate(envs)]
    done = [False] * n
    steps = []
    for a in actions:
        row = []
        for i, e in enumerate(envs):
            if done[i]:
                o, info = e.reset()
                row.append((o, 0.0, False, False, info))
                done[i] = False
            else:
                o, r, te, tr, info = e.step(a[i])
                row.append((o, r, te, tr, info))
                done[i] = te or tr
        steps.append(row)
    return first, steps


def _actions(n, t, seed=3):
    return np.random.default_rng(seed).uniform(-12, 12, (t, n, 2))     # some beyond the box: clipped


@pytest.mark.parametrize("task", ["target", "map"])
def test_the_batch_is_n_compiled_single_envs_bit_for_bit(task):
    """Sub-env i of the batch, reset with seed s, gives the compiled single env's episode on seed s + i:
    observations, rewards, terminations, truncations and infos to the bit, through autoresets."""
    n, t = 3, 45
    actions = _actions(n, t)
    venv = BatchLocaliseEnv(n, task=task, n_particles=M)
    obs, infos = venv.reset(seed=40)
    first, steps = _run_singles(n, 40, actions, task=task, compiled=True)
    for i in range(n):
        for key, v in first[i][0].items():
            np.testing.assert_array_equal(obs[key][i], v)
    ended, clipped = 0, []
    for k, a in enumerate(actions):
        obs, rew, term, trunc, infos = venv.step(a)
        for i in range(n):
            o, r, te, tr, info = steps[k][i]
            for key, v in o.items():
                np.testing.assert_array_equal(obs[key][i], v, err_msg=f"step {k}, env {i}, {key}")
            assert (rew[i], term[i], trunc[i]) == (r, te, tr)
            for key in ("error_mm", "spread_mm", "steps", "success", "stopped", "episode_seed", "reading_v",
                        "clipped", "clipped_action", "clipped_workspace"):
                assert infos[key][i] == info[key] and infos["_" + key][i], (k, i, key)
            want = np.nan if info["crb_mm"] is None else info["crb_mm"]
            np.testing.assert_array_equal(infos["crb_mm"][i], want)
            ended += int(te or tr)
            clipped += [(info["clipped_action"], info["clipped_workspace"])]
    assert ended >= 2                    # the run went through episodes' ends and autoresets
    assert (True, False) in clipped and (False, False) in clipped     # the clip infos were seen both ways


def test_the_batch_is_the_numpy_env_to_rounding():
    """Against the default single environment (the numpy filter): the same stops and steps, the
    observations to float32 rounding, the rewards to 1e-9."""
    n, t = 2, 12
    actions = _actions(n, t, seed=8)
    venv = BatchLocaliseEnv(n, n_particles=M)
    venv.reset(seed=70)
    _, steps = _run_singles(n, 70, actions)
    for k, a in enumerate(actions):
        obs, rew, term, trunc, _ = venv.step(a)
        for i in range(n):
            o, r, te, tr, _ = steps[k][i]
            assert (term[i], trunc[i]) == (te, tr)
            assert rew[i] == pytest.approx(r, rel=1e-9, abs=1e-9)
            for key, v in o.items():
                np.testing.assert_allclose(obs[key][i], v, rtol=1e-6, atol=1e-6, err_msg=f"step {k}, env {i}, {key}")


def test_with_autoreset_disabled_an_ended_episode_waits_for_its_reset():
    """autoreset_mode="disabled": each sub-env runs its single env's episode once, then stands still
    (no step, reward 0) until reset with a mask resets it alone, from its own generator."""
    n, t = 3, 40
    actions = _actions(n, t, seed=11)
    venv = BatchLocaliseEnv(n, n_particles=M, reward="steps", autoreset_mode="disabled")
    venv.reset(seed=90)
    singles = [LocaliseEnv(n_particles=M, belief_bound=False, compiled=True, reward="steps") for _ in range(n)]
    for i, e in enumerate(singles):
        e.reset(seed=90 + i)
    done = [False] * n
    for a in actions:
        obs, rew, term, trunc, info = venv.step(a)
        for i, e in enumerate(singles):
            if done[i]:
                assert (rew[i], term[i], trunc[i], info["_steps"][i]) == (0.0, False, False, False)
                assert venv.envs[i]._n_readings == last[i]
                continue
            o, r, te, tr, _ = e.step(a[i])
            assert (rew[i], term[i], trunc[i]) == (r, te, tr)
            for key, v in o.items():
                np.testing.assert_array_equal(obs[key][i], v)
            done[i] = te or tr
        last = [env._n_readings for env in venv.envs]
    assert all(done)
    mask = np.array([True, False, False])
    obs, info = venv.reset(options={"reset_mask": mask})
    o, _ = singles[0].reset()
    for key, v in o.items():
        np.testing.assert_array_equal(obs[key][0], v)
    assert list(info["_steps"]) == [True, False, False]
    _, rew, *_ = venv.step(np.zeros((n, 2)))
    assert rew[0] == -1.0 and rew[1] == rew[2] == 0.0


def test_make_vec_gives_the_batch_and_its_spaces_hold_what_it_returns():
    for env_id in (LOCALISE_ID, MAP_LOCALISE_ID):
        venv = gym.make_vec(f"electrolocation.lab.gym_env:{env_id}", num_envs=4, vectorization_mode="vector_entry_point",
                            n_particles=M)
        try:
            assert isinstance(venv.unwrapped, BatchLocaliseEnv) and venv.num_envs == 4
            assert venv.unwrapped.config.max_steps == 35
            obs, _ = venv.reset(seed=1)
            assert venv.observation_space.contains(obs)
            venv.action_space.seed(2)
            for _ in range(10):
                obs, rew, term, trunc, _ = venv.step(venv.action_space.sample())
                assert venv.observation_space.contains(obs)
                assert rew.shape == term.shape == trunc.shape == (4,)
        finally:
            venv.close()


def test_gymnasiums_vector_wrappers_accept_it():
    """RecordEpisodeStatistics checks the autoreset mode and counts the episodes' returns and lengths;
    the lengths are the single environment's steps."""
    from gymnasium.wrappers.vector import RecordEpisodeStatistics
    venv = RecordEpisodeStatistics(BatchLocaliseEnv(2, n_particles=M, reward="steps"))
    venv.reset(seed=5)
    rng = np.random.default_rng(0)
    seen = []
    for _ in range(40):
        _, _, term, trunc, info = venv.step(rng.uniform(-10, 10, (2, 2)))
        if "episode" in info:
            for i in np.flatnonzero(info["_episode"]):
                seen.append((int(info["episode"]["l"][i]), float(info["episode"]["r"][i])))
    assert seen
    for length, ret in seen:
        assert 1 <= length <= 35 and ret <= -length


@pytest.mark.parametrize("kw,msg", [({"backend": "twin"}, "model backend"), ({"reward": "entropy"}, "reward"),
                                    ({"gain_switching": True}, "gain switching"), ({"num_envs": 0}, "num_envs"),
                                    ({"render_mode": "rgb_array"}, "render")])
def test_what_it_does_not_batch_is_refused_in_one_line(kw, msg):
    kw = {"num_envs": 2, **kw}
    with pytest.raises(ValueError, match=msg):
        BatchLocaliseEnv(n_particles=M, **kw)


def test_the_sub_envs_belief_stays_live():
    """The sub-environments' filters hold the batch's particles, so their belief accessor (the
    baselines' view) is the batch's cloud."""
    venv = BatchLocaliseEnv(2, n_particles=M)
    venv.reset(seed=0)
    venv.step(np.zeros((2, 2)))
    for i in range(2):
        b = venv.envs[i].belief
        assert np.shares_memory(b.pf.particles, venv.particles) and b.n_readings == 1


def test_gymnasiums_env_checker_passes_for_the_compiled_sub_env():
    """Gymnasium 1.x has no checker for a vector environment; its check_env runs on the sub-environment
    the batch is made of (the single environment on the compiled filter)."""
    from tests.lab.test_gym_env import quiet_check_env
    quiet_check_env(gym.make(f"electrolocation.lab.gym_env:{LOCALISE_ID}", n_particles=M, compiled=True).unwrapped)


def test_each_info_mask_is_its_own_array():
    """A wrapper that edits one key's mask (Gymnasium's own vector envs give each key its own) leaves
    the others alone."""
    venv = BatchLocaliseEnv(2, n_particles=M)
    venv.reset(seed=0)
    _, _, _, _, infos = venv.step(np.zeros((2, 2)))
    infos["_steps"][0] = False
    assert infos["_error_mm"][0] and infos["_crb_mm"][0]


def test_a_move_stops_at_its_backends_limits():
    """The batch clips each move to that sub-environment's backend limits (where its gantry may go),
    as LocaliseEnv.step does, not to a box of its own."""
    from electrolocation.models.scene import Box
    venv = BatchLocaliseEnv(2, n_particles=M)
    venv.reset(seed=0)
    x, y = venv.envs[0]._here
    venv.envs[0]._backend._limits = Box(x - 0.002, x + 0.002, y - 0.002, y + 0.002)
    obs, _, _, _, infos = venv.step(np.full((2, 2), 10.0))
    np.testing.assert_allclose(obs["carriage_mm"][0], [(x + 0.002) * 1e3, (y + 0.002) * 1e3], atol=1e-3)
    assert infos["clipped_workspace"][0] and not infos["clipped_action"][0]
