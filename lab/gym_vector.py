"""A batched Gymnasium environment: N episodes of ``electrolocation/Localise-v0`` stepped together.

``BatchLocaliseEnv(num_envs=N, ...)`` is a ``gymnasium.vector.VectorEnv`` (Gymnasium 1.x, autoreset
``NEXT_STEP``) whose every sub-environment is a :class:`electrolocation.lab.gym_env.LocaliseEnv` on
the compiled filter (``compiled=True``). A step moves and reads every sub-environment's backend,
looks up every particle of every episode in the image in one call, and runs every episode's filter
step (update, moments, histogram, resampling) in one compiled pass
(:func:`electrolocation.estimator.filter_kernels.step`). It is registered as
``electrolocation/Localise-v0``'s ``vector_entry_point``::

    envs = gymnasium.make_vec("electrolocation.lab.gym_env:electrolocation/Localise-v0", num_envs=64,
                              vectorization_mode="vector_entry_point", n_particles=500)

What an episode is, is the single environment's, on the same seeds: ``reset(seed=s)`` gives
sub-environment ``i`` the seed ``s + i`` (a list gives each its own), each draws its streams as
``LocaliseEnv.reset`` does (the reset is the sub-environment's own), and a step's random draws come
from each episode's estimator stream in the single environment's order. So sub-environment ``i``
gives the observations, rewards and infos of ``LocaliseEnv(compiled=True)`` on the same seed and
actions (tests/test_gym_vector.py), and those of the default numpy filter to rounding.

An episode that ends is reset by the next ``step`` (its action is ignored, its reward 0,
terminated and truncated False, as Gymnasium's own vector environments do in ``NEXT_STEP`` mode),
from the sub-environment's own generator, as ``LocaliseEnv.reset()`` without a seed.

Limits: the model backend, one gain, the ``"logdet"`` and ``"steps"`` rewards, no rendering, and
no ``crb_belief_mm`` (the single environment's ``belief_bound=False``); anything else is refused
when the environment is made. The infos hold ``error_mm``, ``spread_mm``, ``success``, ``stopped``,
``steps``, ``crb_mm`` (NaN where the single environment says None), ``reading_v`` and
``episode_seed`` per sub-environment, each with its ``_key`` mask.
"""

from __future__ import annotations

import numpy as np

import gymnasium as gym
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from electrolocation.estimator import crb
from electrolocation.estimator.backend import readings_mean
from electrolocation.estimator.loop import trial_outcome
from electrolocation.estimator.particles import RAIL_TOL_V
from electrolocation.lab.gym_env import (HIST_CELLS, HIST_HALF_WIDTH_MM, LOGDET_FLOOR_MM2, MAX_MOVE_MM, MOVE_TOL_MM,
                                         LocaliseEnv, _mm6)

INFO_KEYS = ("error_mm", "spread_mm", "success", "stopped", "steps", "crb_mm", "reading_v", "episode_seed")


class BatchLocaliseEnv(gym.vector.VectorEnv):
    """N episodes of the localisation task in one batched step (module docstring).

    Args:
        num_envs: N.
        max_episode_steps: readings before truncation (Gymnasium's ``make_vec`` passes the id's 35);
            ``max_steps`` is the same (the single environment's name); the two must agree if both are given.
        The rest: :class:`LocaliseEnv`'s (``scene``, ``task``, ``image``, ``n_particles``,
            ``observation``, ``reward``, ``paper_filter``, ``ideal``, ``image_seed``).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 8, scene=None, *, task: str = "target", backend: str = "model", image="model",
                 n_particles: int = 2500, observation: str = "belief", reward="logdet", max_steps: int | None = None,
                 max_episode_steps: int | None = None, paper_filter: bool = False, ideal: bool = False,
                 image_seed: int = 0, gain_switching=False, render_mode: str | None = None):
        n = int(num_envs)
        if n < 1:
            raise ValueError(f"BatchLocaliseEnv: num_envs must be >= 1, got {num_envs!r}")
        if backend != "model":
            raise ValueError(f"BatchLocaliseEnv: the batched environment runs the model backend only, got {backend!r}")
        if reward not in ("logdet", "steps"):
            raise ValueError(f"BatchLocaliseEnv: reward must be 'logdet' or 'steps', got {reward!r}")
        if gain_switching not in (False, None):
            raise ValueError("BatchLocaliseEnv: gain switching is not batched; use LocaliseEnv")
        if render_mode is not None:
            raise ValueError(f"BatchLocaliseEnv: no render modes, got {render_mode!r}")
        if max_steps is not None and max_episode_steps is not None and int(max_steps) != int(max_episode_steps):
            raise ValueError(f"BatchLocaliseEnv: max_steps {max_steps} and max_episode_steps {max_episode_steps} differ")
        steps = max_steps if max_steps is not None else max_episode_steps
        kw = dict(task=task, backend="model", n_particles=n_particles, observation=observation, reward=reward,
                  paper_filter=paper_filter, ideal=ideal, image_seed=image_seed, belief_bound=False, compiled=True)
        if steps is not None:
            kw["max_steps"] = int(steps)
        first = LocaliseEnv(scene, image=image, **kw)
        # every sub-environment shares the first one's scene and image (built once)
        self.envs = [first] + [LocaliseEnv(first.scene, image=first.images.images[0], **kw) for _ in range(n - 1)]
        self.num_envs = n
        self.scene, self.image, self.config = first.scene, first.image, first.config
        self.observation, self.reward_kind = observation, reward
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        self.render_mode = None
        m = self.config.n_particles
        self.particles = np.zeros((n, m, 2))
        self.log_w = np.full((n, m), -np.log(m))
        self._autoreset = np.zeros(n, bool)
        self._started = False
        box = first.prior
        self._box = np.array([box.x_min_m, box.x_max_m, box.y_min_m, box.y_max_m], float)
        self._hist_k = HIST_CELLS / (2 * HIST_HALF_WIDTH_MM * 1e-3)
        self._seed_sequence = None

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed=None, options: dict | None = None):
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"BatchLocaliseEnv.reset: {len(seeds)} seeds for {self.num_envs} sub-environments")
        obs, infos = [], {}
        for i, s in enumerate(seeds):
            o, info = self._reset_one(i, s, options)
            obs.append(o)
            infos = self._add_info(infos, {k: info[k] for k in INFO_KEYS if k in info} | _none_as_nan(info), i)
        self._autoreset[:] = False
        self._started = True
        return self._stack(obs), infos

    def _reset_one(self, i: int, seed, options=None):
        env = self.envs[i]
        o, info = env.reset(seed=seed, options=options)
        self.particles[i] = env._pf.particles
        self.log_w[i] = env._pf.log_w
        self._bind(i)
        return o, info

    def _bind(self, i: int) -> None:
        """The sub-environment's filter holds views of the batch's rows (its ``belief`` stays live)."""
        pf = self.envs[i]._pf
        pf.particles, pf.log_w = self.particles[i], self.log_w[i]

    # ------------------------------------------------------------------ step
    def step(self, actions):
        if not self._started:
            raise RuntimeError("BatchLocaliseEnv.step: call reset() first")
        from electrolocation.estimator import filter_kernels
        a = np.asarray(actions, float).reshape(self.num_envs, -1)
        if a.shape[1] != 2 or not np.all(np.isfinite(a)):
            raise ValueError(f"BatchLocaliseEnv.step: actions must be ({self.num_envs}, 2) finite moves in mm, "
                             f"got shape {np.shape(actions)}")
        n, m, cfg = self.num_envs, self.config.n_particles, self.config
        rewards = np.zeros(n)
        term, trunc = np.zeros(n, bool), np.zeros(n, bool)
        stepping = ~self._autoreset
        reset_obs = {}
        for i in np.flatnonzero(self._autoreset):
            reset_obs[i] = self._reset_one(i, None)
        idx = np.flatnonzero(stepping)
        k = len(idx)
        here = np.empty((k, 2))
        sums, counts = np.zeros((k, 3)), np.zeros((k, 3), np.int64)
        u, noise = np.empty((k, m)), np.empty((k, m, 2))
        before, moved, clips, meas, n_used = [], [], [], [], []
        rail = float(self.image.rail_v)
        for j, i in enumerate(idx):
            env = self.envs[i]
            move = np.clip(a[i], -MAX_MOVE_MM, MAX_MOVE_MM)
            clipped_action = bool(np.any(np.abs(a[i] - move) > MOVE_TOL_MM))
            target = env._here + move / 1000.0
            inside = env._backend.limits.clip(target)
            clipped_ws = bool(np.any(np.abs(target - inside) > MOVE_TOL_MM * 1e-3))
            before.append(env._info)
            was = env._here.copy()
            if not (env._n_readings == 0 and np.array_equal(inside, env._here)):
                env._here = np.asarray(env._backend.move_to(inside), float)
            env._path.append(env._here.copy())
            here[j] = env._here
            mz = env._backend.measure(cfg.n_readings)
            meas.append(mz)
            z = np.atleast_1d(np.asarray(mz.readings_v, float)).ravel()
            finite = z[np.isfinite(z)]
            env._pf.n_nan += int(z.size - finite.size)
            s1, s2, mean, nf, nh, nl = filter_kernels.reading_sums(finite, rail, RAIL_TOL_V)
            sums[j] = s1, s2, mean
            counts[j] = nf, nh, nl
            n_used.append(int(finite.size))
            pf = env._pf
            u[j] = pf._uniforms()                 # the draws of the single environment's step, in its order
            noise[j] = pf._jitter_draws()
            moved.append(was)
            clips.append((clipped_action, clipped_ws))
        if k:
            rel = self.particles[idx] - here[:, None, :]
            smooth = self.envs[0]._pf.smooth
            if smooth:
                ave, var, gsq = self.image.lookup_gradient_sq(rel.reshape(-1, 2))
            else:
                (ave, var), gsq = self.image.lookup(rel.reshape(-1, 2)), np.zeros(k * m)
            parts, log_w = np.ascontiguousarray(self.particles[idx]), np.ascontiguousarray(self.log_w[idx])
            hist = np.zeros((k, HIST_CELLS, HIST_CELLS))
            pf0 = self.envs[0]._pf
            mom, flags, stats, _ = filter_kernels.step(
                np.ascontiguousarray(ave, dtype=float).reshape(k, m), np.array(var, dtype=float).reshape(k, m),
                np.ascontiguousarray(gsq, dtype=float).reshape(k, m), log_w, parts, np.ones(k, np.bool_), sums, counts,
                rail=rail, jitter_sq=pf0.jitter_m ** 2, smooth=smooth,
                temper_sigma=-1.0 if pf0.temper_sigma is None else float(pf0.temper_sigma),
                ess_min_frac=pf0.ess_min_frac, resample=True, u=u, noise=noise, box=self._box, carriages=here,
                hist_k=self._hist_k, hist=hist)
            self.particles[idx], self.log_w[idx] = parts, log_w
            est = mom[:, :2]
            cov = np.empty((k, 2, 2))
            cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 0], cov[:, 1, 1] = mom[:, 2], mom[:, 3], mom[:, 3], mom[:, 4]
            spread = np.sqrt(np.maximum(cov[:, 0, 0] + cov[:, 1, 1], 0.0))
            logdet = np.linalg.slogdet(cov * 1e6 + LOGDET_FLOOR_MM2 * np.eye(2))[1]
        obs_rows = {}
        infos: dict = {}
        for j, i in enumerate(idx):
            env = self.envs[i]
            pf = env._pf
            self._bind(i)
            pf.n_tempered += int(flags[j, 1])
            pf.n_fallback += int(flags[j, 0])
            env._n_readings += 1
            env._reading_v = readings_mean(np.asarray(meas[j].readings_v, float).ravel())
            env._estimate, env._cov = est[j].copy(), cov[j].copy()
            stopped = bool(spread[j] <= cfg.stop_spread_m)
            truncated = not stopped and env._n_readings >= cfg.max_steps
            env._done = stopped or truncated
            step = crb.Step(env.image, here[j].copy(), n_used[j])
            env._taken.append(step)
            env._j_truth = env._j_truth + crb.information([step], env.truth_xy_m)
            env._crb_mm = _mm6(crb.bound_m(env._j_prior + env._j_truth))
            error, success = trial_outcome(env._estimate, env.truth_xy_m, stopped, cfg)
            info = {"error_mm": error * 1e3, "spread_mm": float(spread[j]) * 1e3, "success": success,
                    "stopped": stopped, "steps": env._n_readings, "crb_mm": env._crb_mm,
                    "reading_v": env._reading_v, "episode_seed": env.episode_seed}
            after_logdet = float(logdet[j])
            # the single environment's info, for its belief accessor and its next step's reward
            env._info = {**info, "logdet_p": after_logdet, "saturated": bool(meas[j].saturated),
                         "clipped": bool(clips[j][0] or clips[j][1]), "clipped_action": clips[j][0],
                         "clipped_workspace": clips[j][1], "move_mm": (env._here - moved[j]) * 1e3,
                         "estimate_mm": env._estimate * 1e3}
            if self.reward_kind == "logdet":
                rewards[i] = before[j]["logdet_p"] - after_logdet
            else:
                rewards[i] = -1.0 - (cfg.max_steps if (stopped and not success) else 0.0)
            term[i], trunc[i] = stopped, truncated
            obs_rows[i] = (j, env)
            infos = self._add_info(infos, _none_as_nan(info), i)
        for i, (o, info) in reset_obs.items():
            infos = self._add_info(infos, _none_as_nan({k_: info[k_] for k_ in INFO_KEYS if k_ in info}), i)
        obs = self._batch_obs(obs_rows, reset_obs, here if k else None, est if k else None,
                              cov if k else None, hist if k else None)
        self._autoreset = term | trunc
        return obs, rewards, term, trunc, infos

    # ------------------------------------------------------------------ observations
    def _stack(self, obs_list) -> dict:
        return {key: np.stack([o[key] for o in obs_list]) for key in self.single_observation_space.spaces}

    def _batch_obs(self, rows, reset_obs, here, est, cov, hist) -> dict:
        """The observations of the stepped sub-environments (``LocaliseEnv._obs``'s, built from the batch's
        arrays) and of the ones just reset (their own)."""
        f32 = np.float32
        space = self.single_observation_space.spaces
        out = {key: np.zeros((self.num_envs, *sp.shape), sp.dtype) for key, sp in space.items()}
        if rows:
            ii = np.fromiter(rows, int, len(rows))
            jj = np.array([rows[i][0] for i in ii])
            vals = {"reading_v": np.array([[rows[i][1]._reading_v] for i in ii], f32),
                    "carriage_mm": (here[jj] * 1e3).astype(f32),
                    "n_readings": np.array([[rows[i][1]._n_readings] for i in ii], f32)}
            if self.observation == "belief":
                p = cov[jj] * 1e6
                vals |= {"mean_mm": (est[jj] * 1e3).astype(f32),
                         "cov_mm2": np.stack([p[:, 0, 0], p[:, 0, 1], p[:, 1, 1]], axis=1).astype(f32),
                         "histogram": hist[jj].astype(f32)}
            for key, v in vals.items():
                out[key][ii] = np.minimum(np.maximum(v, space[key].low), space[key].high)
        for i, (o, _) in reset_obs.items():
            for key in out:
                out[key][i] = o[key]
        return out

    def close_extras(self, **kwargs) -> None:
        for env in self.envs:
            env.close()


def _none_as_nan(info: dict) -> dict:
    """The info's ``crb_mm`` as a float (NaN for an infinite bound, which the single environment says as None)."""
    out = dict(info)
    if "crb_mm" in out:
        out["crb_mm"] = float("nan") if out["crb_mm"] is None else float(out["crb_mm"])
    return {k: out[k] for k in INFO_KEYS if k in out}
