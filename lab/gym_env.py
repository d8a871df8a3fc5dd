"""Gymnasium environments for learned active sensing on the paper's task (sections IV, V-D).

Importing this module registers two ids (Gymnasium 1.x has no plugin entry points, so the
import is the registration; ``gymnasium.make("electrolocation.lab.gym_env:electrolocation/Localise-v0")``
imports it for you):

* ``electrolocation/Localise-v0``: one target, like Table I (default scene ``large-delrin-fresh``);
* ``electrolocation/MapLocalise-v0``: the six-cylinder map, like Table II (``global-six-cylinders``).

Both have ``max_episode_steps = 35``, the paper's limit, and the batched environment
(``electrolocation.lab.gym_vector.BatchLocaliseEnv``) as their ``vector_entry_point``
(``gymnasium.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")``). An episode is the paper's trial, with
the project's own pieces: the particle filter, the 20 mm move square, the backends, the images,
and the stop and success rules of ``electrolocation.estimator.loop``. One environment step is
one paper step: move by the action, take a reading there, update the belief. The episode
terminates when sqrt(trace P) <= 10 mm (a success if the estimate is then within 15 mm of the
truth) and is truncated after the 35th reading. The first action moves the carriage from its
start before the first reading; a zero first action reads at the start, as ``locate`` does.

Spaces (docs/gym.md has the full table):

* action: ``Box(-10, 10, (2,), float64)``, the move in mm. Values outside are clipped to the
  box, and a move that would leave the workspace is clipped to it; ``info["clipped"]`` says so.
  With ``gain_switching``, a Dict: ``move`` (that Box) and ``gain``, ``Discrete(G)``, the index of
  the amplifier gain to read at (gain ``k`` is ``gain_factors[k]`` x the scene's; 0 is the
  scene's, where an episode starts). A change of gain calls ``backend.set_gain`` before the
  move (its settling is the backend's measuring time) and the reading is weighed with that
  gain's image, as ``electrolocation.estimator.loop.localise`` does with a GainImages.
* observation ``"belief"`` (default), a Dict: ``reading_v`` (1,), ``carriage_mm`` (2,),
  ``mean_mm`` (2,), ``cov_mm2`` (3,) = (p_xx, p_xy, p_yy), ``histogram`` (8, 8), the weight of the
  particles in 15 mm cells of a 120 mm square centred on the carriage ([x, y] index, x and y
  increasing), and ``n_readings`` (1,). ``"reading"``: only ``reading_v``, ``carriage_mm`` and
  ``n_readings``, for policies that keep their own memory. With ``gain_switching`` both add
  ``gain_index`` (1,), the gain the last reading was taken at.

Rewards (``reward=``): ``"logdet"`` (default), the drop of ln det(P + (0.1 mm)^2 I) over the step,
P in mm^2; ``"entropy"``, the drop of the Shannon entropy [nats] of the particle weights binned in
2 mm cells over the prior box; ``"steps"``, -1 per reading and a further -35 for a stop more than
15 mm from the truth (the return is then minus Table I's steps, failures counted as at least 35);
or a callable ``reward(before, after) -> float`` of the two info dicts.

``reset(seed=s)`` draws every stream as ``electrolocate locate --seed s`` does
(``electrolocation.lab.backends.streams``: image, backend noise, estimator; the start from the
estimator stream unless ``options={"start_mm": (x, y)}``), so the wrapped baselines
(``electrolocation.lab.gym_policies``) reproduce ``locate``'s trials. ``reset()`` without a seed
draws the next episode's seed from the environment's own generator.

The truth an episode is scored against is the target as the backend placed it for this
episode (``electrolocation.lab.backends.truth_of``: the scene's placement error, twin.realism),
as ``locate`` scores it; ``ideal=True`` runs the ideal twin (every imperfection off, the target
where the scene states it). ``info["crb_mm"]`` is the Cramer-Rao bound of the readings so far at
that truth (the loop's bookkeeping, ``electrolocation.estimator.crb``); the last step of an
episode adds ``crb_belief_mm``, the bound over the final belief, as in ``locate``'s record
(``belief_bound=False`` leaves it out: it costs more than the rest of a long episode).
"""

# Over 500 lines: one environment, its spaces, rewards and rendering; the module docstring is the
# spaces' and rewards' reference (docs/gym.md), and the batched form is gym_vector.py.

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as exc:  # gymnasium is the optional extra [gym]
    raise ImportError("electrolocation.lab.gym_env needs gymnasium: pip install 'electrolocation[gym]'") from exc
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from electrolocation.estimator import crb
from electrolocation.estimator.backend import WorkspaceError, readings_mean
from electrolocation.estimator.config import ConfigError, EstimatorConfig
from electrolocation.estimator.image import GainImages, tabulate_off_grid
from electrolocation.estimator.image_scene import check_image_for_scene
from electrolocation.estimator.loop import as_gain_images, new_filter, sense_update, stop_reached, switch_gain, trial_outcome
from electrolocation.lab.backends import build_backend, streams, truth_of
from electrolocation.lab.commands.localise import load_image_for, read_gain_images_for
from electrolocation.lab.figures_loc import draw_belief, top_view_extent_mm
from electrolocation.lab.recording import (RerunRecorder, finish_memory_recording, open_memory_recording,
                                           open_recording)
from electrolocation.lab.rerun_scene import default_blueprint
from electrolocation.models.scene import Scene, load_scene
from electrolocation.twin.images import load_image

LOCALISE_ID = "electrolocation/Localise-v0"
MAP_LOCALISE_ID = "electrolocation/MapLocalise-v0"
ENV_IDS = (LOCALISE_ID, MAP_LOCALISE_ID)
MAX_MOVE_MM = 10.0              # paper IV: options inside a 20 mm square around the carriage
OBSERVATIONS = ("belief", "reading")
REWARDS = ("logdet", "entropy", "steps")
BACKENDS = ("model", "twin")
HIST_CELLS = 8                  # histogram of the belief around the carriage: 8 x 8 cells ...
HIST_HALF_WIDTH_MM = 60.0       # ... of 15 mm over +/-60 mm (the large sphere reads from ~45 mm, VI-B)
ENTROPY_CELL_MM = 2.0           # cells of the "entropy" reward (twice the 1 mm jitter)
LOGDET_FLOOR_MM2 = 0.01         # (0.1 mm)^2 added to P's diagonal: a collapsed cloud stays finite
MOVE_TOL_MM = 1e-9              # rounding, not clipping: an option's move is 10 mm at most
_DEFAULT_SCENE = {"target": "large-delrin-fresh", "map": "global-six-cylinders"}


@dataclass(frozen=True)
class Belief:
    """:attr:`LocaliseEnv.belief`: what a policy acting on the belief may use."""

    pf: object                      # the live ParticleFilter: read it, do not change it
    carriage_xy_m: np.ndarray       # (2,) where the carriage is [m]
    limits: object                  # the workspace Box
    rng: np.random.Generator        # the episode's estimator stream
    n_readings: int                 # readings so far (0 before the first step)
    images: object = None           # the GainImages with gain switching, else None
    gain_index: int = 0             # the gain the backend is at (an index into images.gains)


PRECISE_GAINS = (1.0, 0.1)       # gain_switching=True: the precise profile's (models/profiles/precise.toml)


def env_config(config=None, *, gain_switching=None, **settings) -> EstimatorConfig:
    """The environment's EstimatorConfig: ``config`` (an EstimatorConfig or a dict of its keys;
    default the paper's) with the settings given (None: the config's) and ``gain_switching`` as
    ``gain_factors``: False, one gain; True, the precise profile's (1, 0.1); or the factors (1
    first). The settings an episode does not apply (a refined image, the height, clutter) are
    refused. ValueError naming the setting."""
    try:
        base = config if isinstance(config, EstimatorConfig) else EstimatorConfig.from_dict(dict(config or {}))
        given = {k: v for k, v in settings.items() if v is not None}
        if gain_switching is True:
            given["gain_factors"] = PRECISE_GAINS
        elif gain_switching not in (None, False):
            factors = EstimatorConfig(gain_factors=gain_switching).gain_factors
            if len(factors) < 2:
                raise ConfigError(f"gain_switching needs at least two gain factors, got {gain_switching!r}")
            given["gain_factors"] = factors
        elif gain_switching is False:
            given["gain_factors"] = (1.0,)
        cfg = EstimatorConfig.from_dict(given, base=base)
    except (ConfigError, TypeError) as exc:
        what = ("gain_switching must be True/False or gain factors including 1: "
                if gain_switching not in (None, False, True) else "")
        raise ValueError(f"LocaliseEnv: {what}{exc}") from None
    off = [k for k in ("image_step_mm", "depth_sd_mm") if getattr(cfg, k) > 0] + (["clutter"] if cfg.clutter != "none" else [])
    if off:
        raise ValueError(f"LocaliseEnv: {', '.join(off)} not applied by the environment yet; leave them at the paper's")
    return cfg


class LocaliseEnv(gym.Env):
    """The sense-move loop as a Gymnasium environment (module docstring).

    Args:
        scene: a built-in scene name, a scene file, or a Scene; default by ``task``.
        task: ``"target"`` (Localise-v0) or ``"map"`` (MapLocalise-v0); the scene must be one.
        backend: ``"model"`` (field model, no dynamics) or ``"twin"`` (MuJoCo).
        image: ``"model"`` (the field solver's), ``"record"`` (surveyed once with the backend
            when the environment is made, seed ``image_seed``), or an image file for the scene
            (with gain switching: one file per gain, comma-separated, or a GainImages).
        config: an EstimatorConfig, or a dict of its keys (default: the paper's); the settings
            below, where given, override it (:func:`env_config`).
        gain_switching: False (one gain), True (the precise profile's gains, 1 and 0.1 x the
            scene's), or the gain factors (1 first); the action then chooses the gain too.
            Default: the config's ``gain_factors``.
        ideal: the ideal twin (``Scene.as_ideal``: every imperfection of the scene off).
        belief_bound: add ``crb_belief_mm`` to the last step's info (default). Its cost is one
            Fisher information per reading averaged over all M particles, the off-grid model's at
            the particles off the image grid: more than the rest of a long episode's steps together.
            False leaves it out, for a training loop that does not read it; nothing else changes.
        off_grid_table_mm: > 0, a model image's off-grid model tabulated at this step once, when the
            environment is made (``EstimatorConfig.off_grid_table_mm``; about 0.25 s at 1 mm for a sphere
            scene), and read bilinearly: speed, the likelihood of far particles to ~1e-3 of the noise sd.
            Default: the config's (0: the model at every point, as ``locate``).
        compiled: the filter's step by the compiled loops (``electrolocation.estimator.filter_kernels``:
            the same draws and decisions, the numbers to rounding); False (default) is the numpy form,
            the reference ``locate`` runs.
        n_particles: M. observation, reward: see the module docstring.
        max_steps: readings before truncation (the paper's 35).
        render_mode: ``"rgb_array"`` (the Fig. 6 top view) or ``"rerun"`` (each episode streamed
            to ``rrd`` = FILE, written as FILE-<seed>.rrd, and/or a viewer at ``connect``; with
            neither, kept in memory: :meth:`recording_bytes` gives the last episode's).
    """

    metadata = {"render_modes": ["rgb_array", "rerun"], "render_fps": 2}

    def __init__(self, scene=None, *, task: str = "target", backend: str = "model", image="model",
                 config=None, n_particles: int | None = None, gain_switching=None, observation: str = "belief",
                 reward="logdet", max_steps: int | None = None, paper_filter: bool | None = None,
                 ideal: bool = False, image_seed: int = 0, render_mode: str | None = None, rrd=None,
                 connect: str | None = None, belief_bound: bool = True, compiled: bool | None = None,
                 off_grid_table_mm: float | None = None):
        self.config = env_config(config, gain_switching=gain_switching, n_particles=n_particles,
                                 max_steps=max_steps, paper_filter=paper_filter, compiled=compiled,
                                 off_grid_table_mm=off_grid_table_mm)
        self.gain_factors = self.config.gain_factors
        for name, value, allowed in (("task", task, ("target", "map")), ("backend", backend, BACKENDS),
                                     ("observation", observation, OBSERVATIONS),
                                     ("render_mode", render_mode, (None, *self.metadata["render_modes"]))):
            if value not in allowed:
                raise ValueError(f"LocaliseEnv: {name} must be one of {allowed}, got {value!r}")
        if not (callable(reward) or reward in REWARDS):
            raise ValueError(f"LocaliseEnv: reward must be one of {REWARDS} or a callable, got {reward!r}")
        self.scene = scene if isinstance(scene, Scene) else load_scene(scene or _DEFAULT_SCENE[task])
        if ideal:
            self.scene = self.scene.as_ideal()
        if self.scene.task != task:
            raise ValueError(f"LocaliseEnv: scene {self.scene.name!r} is a {self.scene.task} scene, this "
                             f"environment localises a {'single target' if task == 'target' else 'map'}")
        self.backend_name, self.observation, self.reward = backend, observation, reward
        self.render_mode, self.rrd, self.connect = render_mode, rrd, connect
        self.belief_bound = bool(belief_bound)
        self.workspace, self.prior = self.scene.workspace, self.scene.prior_box
        self.images = tabulate_off_grid(as_gain_images(self._image(image, int(image_seed))), self.prior,
                                        self.workspace, self.config.off_grid_table_mm * 1e-3)
        self.switching = len(self.images) > 1
        self.image = self.images.images[0]                 # the scene's gain, where an episode starts
        self.truth_xy_m = np.asarray(self.scene.truth_xy_m, float)   # until reset places the target
        move_space = spaces.Box(-MAX_MOVE_MM, MAX_MOVE_MM, (2,), np.float64)
        self.action_space = (spaces.Dict({"move": move_space, "gain": spaces.Discrete(len(self.images))})
                             if self.switching else move_space)
        self.observation_space = self._observation_space()
        self._backend = self._pf = self._rng = self._recorder = None
        self._memory = self._last_rrd = None      # render_mode="rerun" in memory: (stream, MemoryRecording), bytes
        self._frame_grid = None

    # ------------------------------------------------------------------ set-up
    def _image(self, spec, image_seed: int):

        spec = str(spec) if isinstance(spec, Path) else spec
        if spec in ("model", "record"):
            return load_image_for(spec, self.scene, self.backend_name, streams(image_seed)[0], quiet=True,
                                  gains=self.gain_factors)
        if isinstance(spec, GainImages):
            want = tuple(self.scene.amplifier.gain * f for f in self.gain_factors)
            if len(spec) != len(want) or not np.allclose(spec.gains, want, rtol=1e-9, atol=0):
                raise ValueError(f"LocaliseEnv: the GainImages given are at gains {spec.gains}, the environment's "
                                 f"gain factors {self.gain_factors} make {want}")
            return spec
        if len(self.gain_factors) > 1:
            if not isinstance(spec, str):
                raise ValueError("LocaliseEnv: with gain_switching, image must be 'model', 'record', image files "
                                 "(one per gain, comma-separated) or a GainImages")
            return read_gain_images_for(spec, self.scene, self.gain_factors)
        if isinstance(spec, str):
            image, source = load_image(spec), f"LocaliseEnv image={spec!r}"
        else:
            image, source = spec, "LocaliseEnv: the image given"    # an ElectricImage
        for warning in check_image_for_scene(image, self.scene, source=source):
            warnings.warn(f"{source}: {warning}", stacklevel=3)
        return image

    def _observation_space(self) -> spaces.Dict:
        ws, pr, rail = self.workspace, self.prior, float(self.image.rail_v)

        def box(low, high, shape):
            return spaces.Box(np.broadcast_to(np.asarray(low, np.float32), shape),
                              np.broadcast_to(np.asarray(high, np.float32), shape), shape, np.float32)

        out = {"reading_v": box(-rail, rail, (1,)),
               "carriage_mm": box(np.array([ws.x_min_m, ws.y_min_m]) * 1e3, np.array([ws.x_max_m, ws.y_max_m]) * 1e3,
                                  (2,)),
               "n_readings": box(0, self.config.max_steps, (1,))}
        if self.switching:
            out["gain_index"] = box(0, len(self.images) - 1, (1,))
        if self.observation == "belief":
            # a distribution on [a, b] has variance <= (b - a)^2 / 4, and |p_xy| <= sqrt(p_xx p_yy)
            vx, vy = ((pr.x_max_m - pr.x_min_m) * 1e3) ** 2 / 4, ((pr.y_max_m - pr.y_min_m) * 1e3) ** 2 / 4
            vxy = np.sqrt(vx * vy)
            out |= {"mean_mm": box(np.array([pr.x_min_m, pr.y_min_m]) * 1e3, np.array([pr.x_max_m, pr.y_max_m]) * 1e3,
                                   (2,)),
                    "cov_mm2": box([0.0, -vxy, 0.0], [vx, vxy, vy], (3,)),
                    "histogram": box(0.0, 1.0, (HIST_CELLS, HIST_CELLS))}
        return spaces.Dict(out)

    # ------------------------------------------------------------------ the accessor
    @property
    def belief(self):
        """What a policy acting on the belief may use (the wrapped baselines do): the live
        ParticleFilter ``pf`` (read it; do not change it), the carriage ``carriage_xy_m`` [m],
        the workspace ``limits``, ``n_readings`` so far, and ``rng``, the episode's estimator
        stream (drawing from it, as ``locate``'s controllers do, changes what the filter draws
        next, exactly as in ``locate``)."""
        if self._pf is None:
            raise RuntimeError("LocaliseEnv.belief: call reset() first")
        return Belief(pf=self._pf, carriage_xy_m=self._here.copy(), limits=self._backend.limits, rng=self._rng,
                      n_readings=self._n_readings, images=self.images if self.switching else None,
                      gain_index=self._gain_i)

    @property
    def path_m(self) -> np.ndarray:
        """(n, 2) carriage positions where readings were taken this episode [m]."""
        return np.array(self._path).reshape(-1, 2)

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:                       # the next episode, from the environment's own generator
            seed = int(self.np_random.integers(2 ** 63 - 1))
        options = dict(options or {})
        start_mm = options.pop("start_mm", None)
        if options:
            raise ValueError(f"LocaliseEnv.reset: unknown option(s) {sorted(options)}; the one option is start_mm")
        self._close_episode()
        _, backend_rng, rng = streams(seed)
        if start_mm is None:
            start = self.scene.start_box.sample(rng, 1)[0]     # as locate draws it
        else:
            start = np.asarray(start_mm, float).reshape(2) * 1e-3
            if not bool(self.workspace.contains(start)):
                raise WorkspaceError(f"LocaliseEnv.reset: start_mm {tuple(start_mm)} is outside the workspace")
        self.episode_seed, self._rng = seed, rng
        self._backend = build_backend(self.backend_name, self.scene, backend_rng, start_xy_m=start)
        self._backend.move_to(start)
        self.truth_xy_m = truth_of(self._backend, self.scene)        # the target as placed for this episode
        self._pf = new_filter(self.images, self.prior, rng, self.config)
        self._gain_i = 0
        if self.switching:                                           # as localise starts: the first gain
            self._backend.set_gain(self.images.gains[0])
        self._here = np.asarray(self._backend.position(), float)
        self._path, self._n_readings, self._done = [], 0, False
        self._reading_v = 0.0
        self._estimate, self._cov = self._pf.mean(), self._pf.cov()
        self._weighted = (self._pf.particles, self._pf.weights)
        self._taken, self._j_prior, self._j_truth = [], crb.prior_information(self.prior), np.zeros((2, 2))
        self._bounds(None, final=False)
        self._info = self._make_info(stopped=False, saturated=False, clip=(False, False), move_mm=np.zeros(2))
        if self.render_mode == "rerun":
            self._open_recording()
        return self._obs(), dict(self._info)

    def step(self, action):
        if self._pf is None:
            raise RuntimeError("LocaliseEnv.step: call reset() first")
        if self._done:
            raise RuntimeError("LocaliseEnv.step: the episode is over; call reset()")
        gain = self._gain_i
        if self.switching:
            if not (isinstance(action, dict) and set(action) == {"move", "gain"}):
                raise ValueError(f"LocaliseEnv.step: with gain_switching the action is a dict with 'move' (mm, (2,)) "
                                 f"and 'gain' (an index < {len(self.images)}), got {action!r}")
            g = np.asarray(action["gain"]).reshape(-1)
            if g.shape != (1,) or not float(g[0]).is_integer() or not 0 <= int(g[0]) < len(self.images):
                raise ValueError(f"LocaliseEnv.step: the action's gain must be an index 0..{len(self.images) - 1}, "
                                 f"got {action['gain']!r}")
            gain, action = int(g[0]), action["move"]
        a = np.asarray(action, float).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"LocaliseEnv.step: the action must be two finite numbers (a move in mm), got {action!r}")
        move = np.clip(a, -MAX_MOVE_MM, MAX_MOVE_MM)
        clipped_action = bool(np.any(np.abs(a - move) > MOVE_TOL_MM))
        target = self._here + move / 1000.0      # mm -> m; x * 1000 / 1000 round-trips more often than * 1e-3
        inside = self._backend.limits.clip(target)
        clipped_ws = bool(np.any(np.abs(target - inside) > MOVE_TOL_MM * 1e-3))
        before, was = self._info, self._here.copy()
        self._gain_i = switch_gain(self._backend, self.images, self._gain_i, gain)   # before the move, as localise
        if not (self._n_readings == 0 and np.array_equal(inside, self._here)):   # a zero first move is no move
            self._here = np.asarray(self._backend.move_to(inside), float)
        self._path.append(self._here.copy())
        sensed = sense_update(self._backend, self._pf, self._here, self.config,
                              image=self.images.images[self._gain_i] if self.switching else None)
        self._n_readings += 1
        self._reading_v = readings_mean(np.asarray(sensed.measurement.readings_v, float).ravel())
        self._estimate, self._cov = sensed.estimate_m, sensed.cov_m2
        self._weighted = (sensed.particles_m, sensed.weights)
        stopped = stop_reached(sensed.spread_m, self.config, sensed.particles_m, sensed.weights)
        truncated = not stopped and self._n_readings >= self.config.max_steps
        self._done = stopped or truncated
        self._bounds(sensed.bound_step, final=self._done)
        self._info = self._make_info(stopped=stopped, saturated=bool(sensed.measurement.saturated),
                                     clip=(clipped_action, clipped_ws), move_mm=(self._here - was) * 1e3,
                                     final=self._done)
        reward = self._reward(before, self._info)
        if self._recorder is not None:
            self._record_step(sensed)
            if self._done:
                self._close_recording()
        return self._obs(), reward, bool(stopped), bool(truncated), dict(self._info)

    # ------------------------------------------------------------------ observation, info, reward
    def _obs(self) -> dict:
        f32 = np.float32
        obs = {"reading_v": np.array([self._reading_v], f32), "carriage_mm": (self._here * 1e3).astype(f32),
               "n_readings": np.array([self._n_readings], f32)}
        if self.switching:
            obs["gain_index"] = np.array([self._gain_i], f32)
        if self.observation == "belief":
            p = self._cov * 1e6
            obs |= {"mean_mm": (self._estimate * 1e3).astype(f32),
                    "cov_mm2": np.array([p[0, 0], p[0, 1], p[1, 1]], f32),
                    "histogram": belief_histogram(*self._weighted, self._here).astype(f32)}
        space = self.observation_space.spaces
        # rounding only: np.clip's numbers by two ufuncs (np.clip's wrapper costs more on such small arrays)
        return {k: np.minimum(np.maximum(v, space[k].low), space[k].high) for k, v in obs.items()}

    def _make_info(self, *, stopped: bool, saturated: bool, clip, move_mm, final: bool = False) -> dict:
        spread = float(np.sqrt(max(np.trace(self._cov), 0.0)))
        error, success = trial_outcome(self._estimate, self.truth_xy_m, stopped, self.config)
        p = self._cov * 1e6 + LOGDET_FLOOR_MM2 * np.eye(2)
        info = {"error_mm": error * 1e3, "spread_mm": spread * 1e3, "success": success, "stopped": bool(stopped),
                "saturated": saturated, "clipped": bool(clip[0] or clip[1]), "clipped_action": bool(clip[0]),
                "clipped_workspace": bool(clip[1]), "move_mm": np.asarray(move_mm, float).copy(),
                "steps": self._n_readings, "estimate_mm": self._estimate * 1e3, "reading_v": self._reading_v,
                "logdet_p": float(np.linalg.slogdet(p)[1]), "episode_seed": self.episode_seed}
        if self.reward == "entropy":
            info["entropy"] = grid_entropy(*self._weighted, self.prior)
        info["crb_mm"] = self._crb_mm
        if final and self.belief_bound:
            info["crb_belief_mm"] = self._crb_belief_mm
        if self.switching:
            info["gain_index"] = int(self._gain_i)
            info["gain"] = float(self.images.gains[self._gain_i])
        return info

    def _bounds(self, step, *, final: bool) -> None:
        """The Cramer-Rao bookkeeping after a reading (``step``, the loop's ``Sensed.bound_step``;
        None at reset): ``crb_mm`` at the truth, and at the episode's end ``crb_belief_mm`` over the
        final belief. The information at the truth is a sum over the readings, so it is carried
        from step to step and only the new reading's term is computed: the same additions in the
        same order as ``crb.bound_at`` over all the steps, hence the same number."""
        if step is not None:
            self._taken.append(step)
            self._j_truth = self._j_truth + crb.information([step], self.truth_xy_m)
        self._crb_mm = _mm6(crb.bound_m(self._j_prior + self._j_truth))
        self._crb_belief_mm = (_mm6(crb.bound_over_belief(self._taken, self.prior, *self._weighted))
                               if final and self.belief_bound else None)

    def _reward(self, before: dict, after: dict) -> float:
        if callable(self.reward):
            return float(self.reward(before, after))
        if self.reward == "logdet":
            return before["logdet_p"] - after["logdet_p"]
        if self.reward == "entropy":
            return before["entropy"] - after["entropy"]
        wrong_stop = after["stopped"] and not after["success"]
        return -1.0 - (self.config.max_steps if wrong_stop else 0.0)

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode == "rgb_array":
            return self._frame()
        return None                            # "rerun" streams as the episode runs

    def recording_bytes(self) -> bytes:
        """The last finished episode's recording as ``.rrd`` bytes, for ``render_mode="rerun"``
        without ``rrd`` or ``connect``: it is kept in memory, one episode at a time, until the next
        episode ends (write the bytes to a file to open it in the viewer). An episode is finished
        when it terminates or is truncated, or at the next ``reset`` or ``close``."""
        if self._last_rrd is None:
            raise RuntimeError("LocaliseEnv.recording_bytes: no finished episode recorded in memory (it takes "
                               "render_mode='rerun' with neither rrd nor connect, and an episode that ended)")
        return self._last_rrd

    def _frame(self) -> np.ndarray:

        if self._pf is None:
            raise RuntimeError("LocaliseEnv.render: call reset() first")
        fig = Figure(figsize=(4.8, 4.8), dpi=100, layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        ext = top_view_extent_mm(self.scene)
        if self._frame_grid is None:
            self._frame_grid = (np.linspace(ext[0], ext[1], 121) * 1e-3, np.linspace(ext[2], ext[3], 121) * 1e-3)
        info = self._info
        draw_belief(ax, self.image, self.scene, self._here, self._pf.particles, self.path_m,
                    truth_xy_m=self.truth_xy_m, estimate_m=self._estimate if self._n_readings else None,
                    title=f"{self.scene.name}: {info['steps']} reading(s), spread {info['spread_mm']:.1f} mm",
                    ext=ext, grid_m=self._frame_grid)
        ax.set_xlabel("x [mm], tank frame", fontsize=7)
        ax.set_ylabel("y [mm], tank frame", fontsize=7)
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    def _open_recording(self) -> None:
        rrd = None
        if self.rrd:
            p = Path(self.rrd)
            rrd = p.with_name(f"{p.stem}-{self.episode_seed}{p.suffix or '.rrd'}")
        name = f"{self.scene.name} episode {self.episode_seed}"
        if rrd or self.connect:
            stream = open_recording(rrd=rrd, connect=self.connect, blueprint=default_blueprint(self.scene), name=name)
        else:                        # nowhere to write: the episode is kept in memory (recording_bytes)
            self._memory = open_memory_recording(name=name, blueprint=default_blueprint(self.scene))
            stream = self._memory[0]
        # a memory stream is closed by finish_memory_recording (_close_recording), not the recorder
        rec = RerunRecorder(stream, scene=self.scene, owns_stream=self._memory is None,
                            live=bool(self.connect))
        self._recorder, self._clock0 = rec, self._backend.clock_s
        rec.set_time(0, 0.0)
        rec.scene(self.scene, self._backend)
        rec.image(self.image)
        if getattr(self._backend, "simulated", True):
            rec.truth(self.truth_xy_m)
        rec.carriage(self._here, self._backend)
        rec.belief(self._pf.particles, self._estimate, self._cov, self._info["spread_mm"] * 1e-3)

    def _record_step(self, sensed) -> None:
        rec, step, clock = self._recorder, self._n_readings, self._backend.clock_s - self._clock0
        rec.set_time(step, clock)
        rec.carriage(self._here, self._backend)
        rec.path(self.path_m)
        rec.reading(sensed.measurement)
        rec.belief(self._pf.particles, sensed.estimate_m, sensed.cov_m2, sensed.spread_m)

    def _close_recording(self) -> None:
        rec, self._recorder = self._recorder, None
        if rec is not None:
            rec.close()
        if self._memory is not None:
            memory, self._memory = self._memory, None
            self._last_rrd = finish_memory_recording(*memory)

    # ------------------------------------------------------------------ end
    def _close_episode(self) -> None:
        self._close_recording()
        if self._backend is not None:
            backend, self._backend = self._backend, None
            backend.close()

    def close(self) -> None:
        self._close_episode()
        self._pf = None
        super().close()


def _mm6(v) -> float | None:
    """A bound [m] in mm, rounded as ``locate``'s record rounds it (to 1e-6 mm); None if infinite."""
    return round(float(v) * 1e3, 6) if np.isfinite(v) else None


def belief_histogram(particles_m, weights, carriage_xy_m, *, cells: int = HIST_CELLS,
                     half_width_mm: float = HIST_HALF_WIDTH_MM) -> np.ndarray:
    """(cells, cells) weight of the particles (M, 2) [m] in the square of +/- ``half_width_mm``
    centred on the carriage, [x, y] index; particles outside it count nowhere."""
    from electrolocation.estimator import kernels    # numba: the filter has loaded it already
    p, c = np.ascontiguousarray(particles_m, dtype=float), np.asarray(carriage_xy_m, float)
    k = cells / (2 * half_width_mm * 1e-3)
    out = np.zeros((cells, cells))
    # cell (floor((p - c) * k + cells / 2)) of each particle in the square, weights added in order
    kernels.square_histogram(p, np.ascontiguousarray(weights, dtype=float), float(c[0]), float(c[1]), float(k),
                             int(cells), out)
    return out


def grid_entropy(particles_m, weights, box, *, cell_mm: float = ENTROPY_CELL_MM) -> float:
    """Shannon entropy [nats] of the weights binned in ``cell_mm`` cells over ``box``."""
    cell = cell_mm * 1e-3
    nx = int(np.ceil((box.x_max_m - box.x_min_m) / cell))
    ny = int(np.ceil((box.y_max_m - box.y_min_m) / cell))
    p = np.asarray(particles_m)
    ix = np.clip(((p[:, 0] - box.x_min_m) / cell).astype(np.intp), 0, nx - 1)
    iy = np.clip(((p[:, 1] - box.y_min_m) / cell).astype(np.intp), 0, ny - 1)
    mass = np.bincount(ix * ny + iy, weights=np.asarray(weights), minlength=nx * ny)
    mass = mass[mass > 0] / mass.sum()
    return float(-(mass * np.log(mass)).sum())


for _id, _task in ((LOCALISE_ID, "target"), (MAP_LOCALISE_ID, "map")):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="electrolocation.lab.gym_env:LocaliseEnv",
                     vector_entry_point="electrolocation.lab.gym_vector:BatchLocaliseEnv",
                     max_episode_steps=EstimatorConfig.max_steps, kwargs={"task": _task})
