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
actions (tests/lab/test_gym_vector.py), and those of the default numpy filter to rounding.

An episode that ends is reset by the next ``step`` (its action is ignored, its reward 0,
terminated and truncated False, as Gymnasium's own vector environments do in ``NEXT_STEP`` mode),
from the sub-environment's own generator, as ``LocaliseEnv.reset()`` without a seed. With
``autoreset_mode="disabled"`` (Gymnasium's ``DISABLED``) an episode that ended is not stepped again
(its observation stays its last, its reward 0, terminated and truncated False, its action ignored)
until ``reset`` resets it: every sub-environment, or those of ``options={"reset_mask": mask}``. A
batch of episodes of different lengths then costs their steps, not N times the longest.

Limits: the model backend, one gain, the ``"logdet"`` and ``"steps"`` rewards, no rendering, and
no ``crb_belief_mm`` (the single environment's ``belief_bound=False``); anything else is refused
when the environment is made. The infos hold ``error_mm``, ``spread_mm``, ``success``, ``stopped``,
``steps``, ``crb_mm`` (NaN where the single environment says None), ``reading_v``,
``episode_seed``, ``clipped``, ``clipped_action`` and ``clipped_workspace`` per sub-environment,
each with its ``_key`` mask (a sub-environment's own ``LocaliseEnv``
info is its reset's; its filter, ``belief`` and counters are kept live).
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

INFO_TYPES = {"error_mm": float, "spread_mm": float, "success": bool, "stopped": bool, "steps": np.int64,
              "crb_mm": float, "reading_v": float, "episode_seed": np.int64, "clipped": bool, "clipped_action": bool,
              "clipped_workspace": bool}


class BatchLocaliseEnv(gym.vector.VectorEnv):
    """N episodes of the localisation task in one batched step (module docstring).

    Args:
        num_envs: N.
        max_episode_steps: readings before truncation (Gymnasium's ``make_vec`` passes the id's 35);
            ``max_steps`` is the same (the single environment's name); the two must agree if both are given.
        The rest: :class:`LocaliseEnv`'s (``scene``, ``task``, ``image``, ``config``, ``n_particles``,
            ``observation``, ``reward``, ``paper_filter``, ``ideal``, ``image_seed``, ``off_grid_table_mm``).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 8, scene=None, *, task: str = "target", backend: str = "model", image="model",
                 config=None, n_particles: int | None = None, observation: str = "belief", reward="logdet", max_steps: int | None = None,
                 max_episode_steps: int | None = None, paper_filter: bool | None = None, ideal: bool = False,
                 image_seed: int = 0, gain_switching=False, render_mode: str | None = None,
                 autoreset_mode="next-step", off_grid_table_mm: float | None = None):
        n = int(num_envs)
        modes = {"next-step": AutoresetMode.NEXT_STEP, "disabled": AutoresetMode.DISABLED}
        mode = getattr(autoreset_mode, "value", autoreset_mode)
        if mode not in modes:
            raise ValueError(f"BatchLocaliseEnv: autoreset_mode must be 'next-step' or 'disabled', got {autoreset_mode!r}")
        self.metadata = {**self.metadata, "autoreset_mode": modes[mode]}
        self._disabled = mode == "disabled"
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
        kw = dict(task=task, backend="model", config=config, n_particles=n_particles, observation=observation, reward=reward,
                  paper_filter=paper_filter, ideal=ideal, image_seed=image_seed, belief_bound=False, compiled=True,
                  off_grid_table_mm=off_grid_table_mm)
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
        self._autoreset = np.zeros(n, bool)     # ended: reset by the next step (next-step), or skipped (disabled)
        self._prev_obs = None                   # the last observations returned (disabled mode, masked resets)
        self._logdet = np.zeros(n)              # each episode's ln det(P + floor) after its last step
        self._started = False
        box = first.prior
        self._box = np.array([box.x_min_m, box.x_max_m, box.y_min_m, box.y_max_m], float)
        self._hist_k = HIST_CELLS / (2 * HIST_HALF_WIDTH_MM * 1e-3)
        self._seed_sequence = None

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed=None, options: dict | None = None):
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is not None:
            mask = np.asarray(mask, bool).reshape(-1)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"BatchLocaliseEnv.reset: reset_mask must have {self.num_envs} entries, got {mask.shape}")
        options = options or None
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"BatchLocaliseEnv.reset: {len(seeds)} seeds for {self.num_envs} sub-environments")
        if mask is not None and not self._started:
            raise RuntimeError("BatchLocaliseEnv.reset: the first reset resets every sub-environment (no reset_mask)")
        which = np.ones(self.num_envs, bool) if mask is None else mask
        obs = {key: np.zeros((self.num_envs, *sp.shape), sp.dtype) for key, sp in
               self.single_observation_space.spaces.items()} if mask is None else \
            {key: v.copy() for key, v in self._prev_obs.items()}
        cols = {key: np.zeros(self.num_envs, dt) for key, dt in INFO_TYPES.items()}
        for i, s in enumerate(seeds):
            if which[i]:
                o, info = self._reset_one(i, s, options)
                for key in obs:
                    obs[key][i] = o[key]
                for key in INFO_TYPES:
                    cols[key][i] = np.nan if info[key] is None else info[key]
        infos = cols | {"_" + key: which.copy() for key in cols}
        self._autoreset[which] = False
        self._started = True
        self._prev_obs = {key: v.copy() for key, v in obs.items()}
        return obs, infos

    def _reset_one(self, i: int, seed, options=None):
        env = self.envs[i]
        o, info = env.reset(seed=seed, options=options)
        self.particles[i] = env._pf.particles
        self.log_w[i] = env._pf.log_w
        self._logdet[i] = info["logdet_p"]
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
        n, m, cfg = self.num_envs, self.config.n_particles, self.config
        a = np.asarray(actions, float)
        if a.shape != (n, 2) or not np.all(np.isfinite(a)):
            raise ValueError(f"BatchLocaliseEnv.step: actions must be ({n}, 2) finite moves in mm, got "
                             f"shape {np.shape(actions)}")
        rewards = np.zeros(n)
        term, trunc = np.zeros(n, bool), np.zeros(n, bool)
        reset_obs = {} if self._disabled else {int(i): self._reset_one(int(i), None)
                                                for i in np.flatnonzero(self._autoreset)}
        idx = np.flatnonzero(~self._autoreset)
        k = len(idx)
        envs = [self.envs[i] for i in idx]
        # the single environment's move, clip and workspace test (LocaliseEnv.step), for every episode at once
        move = np.clip(a[idx], -MAX_MOVE_MM, MAX_MOVE_MM)
        clipped_action = np.any(np.abs(a[idx] - move) > MOVE_TOL_MM, axis=1)
        target = np.array([e._here for e in envs]).reshape(k, 2) + move / 1000.0
        # each backend's own limits (LocaliseEnv.step's Box.clip), where the gantry may go
        lims = [e._backend.limits for e in envs]
        lo = np.array([[b.x_min_m, b.y_min_m] for b in lims]).reshape(k, 2)
        hi = np.array([[b.x_max_m, b.y_max_m] for b in lims]).reshape(k, 2)
        inside = np.clip(target, lo, hi)
        clipped_ws = np.any(np.abs(target - inside) > MOVE_TOL_MM * 1e-3, axis=1)
        here = np.empty((k, 2))
        sums, counts = np.zeros((k, 3)), np.zeros((k, 3), np.int64)
        u, noise = np.empty((k, m)), np.empty((k, m, 2))
        meas, n_used = [], np.zeros(k, np.int64)
        rail = float(self.image.rail_v)
        for j, env in enumerate(envs):
            if not (env._n_readings == 0 and np.array_equal(inside[j], env._here)):
                env._here = np.asarray(env._backend.move_to(inside[j]), float)
            env._path.append(env._here.copy())
            here[j] = env._here
            mz = env._backend.measure(cfg.n_readings)
            meas.append(mz)
            z = mz.readings_v
            s1, s2, mean, nf, nh, nl = filter_kernels.reading_sums(z, rail, RAIL_TOL_V)
            sums[j, 0], sums[j, 1], sums[j, 2] = s1, s2, mean
            counts[j, 0], counts[j, 1], counts[j, 2] = nf, nh, nl
            used = nf + nh + nl
            n_used[j] = used
            pf = env._pf
            pf.n_nan += len(z) - used
            # the draws of the single environment's step, numpy's in its order (drawn in compiled code)
            filter_kernels.draw_resampling(pf.rng, pf.resampler == "systematic", float(pf.jitter_m), u[j], noise[j])
        if k:
            pf0 = self.envs[0]._pf
            parts, log_w = np.ascontiguousarray(self.particles[idx]), np.ascontiguousarray(self.log_w[idx])
            ave, var, gsq = filter_kernels.lookup_sq(self.image, parts, here)    # gsq unused without smoothing
            hist = np.zeros((k, HIST_CELLS, HIST_CELLS))
            mom, flags, stats, _ = filter_kernels.step(
                ave, var, gsq, log_w, parts, np.ones(k, np.bool_), sums, counts,
                rail=rail, jitter_sq=pf0.jitter_m ** 2, smooth=pf0.smooth,
                temper_sigma=-1.0 if pf0.temper_sigma is None else float(pf0.temper_sigma),
                ess_min_frac=pf0.ess_min_frac, resample=True, u=u, noise=noise, box=self._box, carriages=here,
                hist_k=self._hist_k, hist=hist)
            self.particles[idx], self.log_w[idx] = parts, log_w
            est = mom[:, :2]
            cov = np.empty((k, 2, 2))
            cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 0], cov[:, 1, 1] = mom[:, 2], mom[:, 3], mom[:, 3], mom[:, 4]
            spread = np.sqrt(np.maximum(cov[:, 0, 0] + cov[:, 1, 1], 0.0))
            logdet = np.linalg.slogdet(cov * 1e6 + LOGDET_FLOOR_MM2 * np.eye(2))[1]
            truth_terms = self._truth_information(envs, here, n_used)
        cols = {key: np.zeros(n, dt) for key, dt in INFO_TYPES.items()}
        for j, env in enumerate(envs):
            i = idx[j]
            pf = env._pf
            self._bind(i)
            pf.n_tempered += int(flags[j, 1])
            pf.n_fallback += int(flags[j, 0])
            env._n_readings += 1
            env._reading_v = readings_mean(meas[j].readings_v)
            env._estimate, env._cov = est[j].copy(), cov[j].copy()
            stopped = bool(spread[j] <= cfg.stop_spread_m)
            truncated = not stopped and env._n_readings >= cfg.max_steps
            env._done = stopped or truncated
            env._j_truth = env._j_truth + truth_terms[j]
            env._crb_mm = _mm6(crb.bound_m(env._j_prior + env._j_truth))
            error, success = trial_outcome(env._estimate, env.truth_xy_m, stopped, cfg)
            after = float(logdet[j])
            if self.reward_kind == "logdet":
                rewards[i] = self._logdet[i] - after
            else:
                rewards[i] = -1.0 - (cfg.max_steps if (stopped and not success) else 0.0)
            self._logdet[i] = after
            term[i], trunc[i] = stopped, truncated
            for key, v in (("error_mm", error * 1e3), ("spread_mm", float(spread[j]) * 1e3), ("success", success),
                           ("stopped", stopped), ("steps", env._n_readings), ("reading_v", env._reading_v),
                           ("episode_seed", env.episode_seed), ("clipped", clipped_action[j] or clipped_ws[j]),
                           ("clipped_action", clipped_action[j]), ("clipped_workspace", clipped_ws[j])):
                cols[key][i] = v
            cols["crb_mm"][i] = np.nan if env._crb_mm is None else env._crb_mm
        for i, (_, info) in reset_obs.items():
            for key in INFO_TYPES:
                v = info[key]
                cols[key][i] = np.nan if v is None else v
        mask = np.ones(n, bool)
        if self._disabled:
            mask[self._autoreset] = False
        infos = dict(cols) | {"_" + key: mask.copy() for key in cols}
        obs = self._batch_obs(idx, envs, reset_obs, here if k else None, est if k else None,
                              cov if k else None, hist if k else None)
        if self._disabled:
            skipped = self._autoreset.copy()
            for key in obs:
                obs[key][skipped] = self._prev_obs[key][skipped]
            self._autoreset = skipped | term | trunc
        else:
            self._autoreset = term | trunc
        self._prev_obs = {key: v.copy() for key, v in obs.items()}
        return obs, rewards, term, trunc, infos

    def _truth_information(self, envs, here, n_used) -> np.ndarray:
        """(k, 2, 2) each reading's term of the information at the episode's truth: ``crb.information``'s
        numbers at one point (``crb._information_at``: the image's compiled one-point lookup on the grid,
        the off-grid policy's one-point form elsewhere), the points on the grid looked up together."""
        from electrolocation.estimator import kernels
        im = self.image
        k = len(envs)
        rel = np.array([e.truth_xy_m for e in envs]).reshape(k, 2) - here
        out = np.zeros((k, 2, 2))
        reg = im._regular
        vals = np.empty((4, k))
        if reg is not None and k:
            x0, dx, y0, dy = reg
            inside = np.empty(k, bool)
            kernels.bilinear(np.ascontiguousarray(rel), x0, dx, y0, dy, im._edges, im._stacked, vals, inside)
            vals[1] = np.where(vals[1] >= im.var_floor_v2, vals[1], im.var_floor_v2)   # max(var, floor), as the point form
        else:
            inside = np.zeros(k, bool)
        rail = float(im.rail_v)
        for j in range(k):
            if n_used[j] <= 0:
                continue
            if inside[j] and np.isfinite(rel[j]).all():
                ave, var, gx, gy = (float(v) for v in vals[:, j])
            else:
                ave, var, gx, gy = im.lookup_gradient_point(float(rel[j, 0]), float(rel[j, 1]))
            sd = float(np.sqrt(var))
            kappa = 1.0 if rail - abs(ave) >= crb._KAPPA_ONE_SD * sd else float(crb.censoring_factor(ave, sd, rail))
            kw = kappa / var * 1.0
            kgx = kw * gx
            nr = int(n_used[j])
            txx, txy, tyy = 0.0 + nr * (kgx * gx), 0.0 + nr * (kgx * gy), 0.0 + nr * (kw * gy * gy)
            out[j] = ((txx, txy), (txy, tyy))
        return out

    # ------------------------------------------------------------------ observations
    def _batch_obs(self, idx, envs, reset_obs, here, est, cov, hist) -> dict:
        """The observations of the stepped sub-environments (``LocaliseEnv._obs``'s, built from the batch's
        arrays) and of the ones just reset (their own)."""
        f32 = np.float32
        space = self.single_observation_space.spaces
        out = {key: np.zeros((self.num_envs, *sp.shape), sp.dtype) for key, sp in space.items()}
        if len(idx):
            vals = {"reading_v": np.array([[e._reading_v] for e in envs], f32),
                    "carriage_mm": (here * 1e3).astype(f32),
                    "n_readings": np.array([[e._n_readings] for e in envs], f32)}
            if self.observation == "belief":
                p = cov * 1e6
                vals |= {"mean_mm": (est * 1e3).astype(f32),
                         "cov_mm2": np.stack([p[:, 0, 0], p[:, 0, 1], p[:, 1, 1]], axis=1).astype(f32),
                         "histogram": hist.astype(f32)}
            for key, v in vals.items():
                out[key][idx] = np.minimum(np.maximum(v, space[key].low), space[key].high)
        for i, (o, _) in reset_obs.items():
            for key in out:
                out[key][i] = o[key]
        return out

    def close_extras(self, **kwargs) -> None:
        for env in self.envs:
            env.close()
