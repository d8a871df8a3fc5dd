"""Policies for the Gymnasium environments (``electrolocation.lab.gym_env``).

A policy is a callable ``policy(observation, env) -> action``: the move in mm, (2,). ``env`` is
the environment (wrapped or not; ``env.unwrapped.belief`` is the documented accessor of the
belief). ``electrolocate evaluate`` takes a policy as

* a baseline name, ``random-walk``, ``min-variance``, ``expected-variance`` or ``info-gain`` (any
  controller of ``electrolocation.estimator.controllers``): :class:`BaselinePolicy`;
* ``module:callable``: a policy callable, or a class whose no-argument instance is one;
* a parameter file (``.npz``) written by :meth:`LinearPolicy.save` / :meth:`MLPPolicy.save`
  (``examples/train_cem.py`` writes one).

This module does not import gymnasium: it needs only the observation dict and the accessor.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import numpy as np

from electrolocation.estimator.backend import UsageError
from electrolocation.estimator.controllers import CONTROLLERS, make_controller
from electrolocation.estimator.loop import choose_move
from electrolocation.lab.outputs import json_text

FEATURES_VERSION = "belief-v1"
SCALE_MM = 60.0                    # half the workspace of the Table I scenes: features of order 1


class BaselinePolicy:
    """One of the project's controllers as a policy on the environment's belief.

    Before the first reading it stays (``locate`` reads at its start first); afterwards it draws
    the 16 options from the episode's estimator stream and lets the controller choose, exactly as
    ``electrolocation.estimator.loop.localise`` does, so on the same seed it gives ``locate``'s trial.
    On an environment with gain switching the options are the 16 moves at every gain, and the
    action is ``{"move": ..., "gain": ...}`` (``locate --gains``).
    It needs the environment itself (``SyncVectorEnv``'s ``envs[i]``, not an ``AsyncVectorEnv``).
    """

    def __init__(self, controller: str = "min-variance", *, method: str = "fast"):
        self.name = controller
        self.controller = make_controller(controller, method=method)

    def __call__(self, observation, env) -> np.ndarray:
        b = env.unwrapped.belief
        if b.n_readings == 0:
            move, gain = np.zeros(2), b.gain_index
        else:
            options, decision, gain = choose_move(b.pf, b.carriage_xy_m, b.limits, self.controller, b.rng, b.images)
            move = (options[decision.index] - b.carriage_xy_m) * 1e3
        return move if b.images is None else {"move": move, "gain": int(gain)}


def belief_features(obs: dict) -> np.ndarray:
    """(F,) features of a ``"belief"`` observation, each of order 1: the belief mean relative to
    the carriage, its standard deviations and correlation, the reading and its size against the
    rail (10 V), the square root of 64 x the 8 x 8 histogram (uniform: 1), the readings so far / 35, and 1."""
    c = np.asarray(obs["carriage_mm"], float)
    d = (np.asarray(obs["mean_mm"], float) - c) / SCALE_MM
    pxx, pxy, pyy = np.asarray(obs["cov_mm2"], float)
    sx, sy = np.sqrt(max(pxx, 0.0)), np.sqrt(max(pyy, 0.0))
    rho = pxy / (sx * sy) if sx * sy > 0 else 0.0
    z = float(np.asarray(obs["reading_v"]).ravel()[0]) / 10.0
    h = np.asarray(obs["histogram"], float).ravel()
    hist = np.sqrt(np.maximum(h, 0.0) * h.size)                  # uniform: 1; all in one cell: 8
    n = float(np.asarray(obs["n_readings"]).ravel()[0]) / 35.0
    return np.concatenate([d, [sx / SCALE_MM, sy / SCALE_MM, rho, z, abs(z)], hist, [n, 1.0]])


N_FEATURES = 2 + 5 + 64 + 2


class LinearPolicy:
    """``action = 10 mm * tanh(W @ features)``, W (2, F): a linear policy on :func:`belief_features`."""

    kind = "linear"

    def __init__(self, weights, *, meta: dict | None = None):
        w = np.asarray(weights, float)
        if w.shape != (2, N_FEATURES):
            raise ValueError(f"LinearPolicy: weights must have shape (2, {N_FEATURES}), got {w.shape}")
        self.weights, self.meta, self.name = w, dict(meta or {}), "linear"

    @classmethod
    def n_params(cls, **_) -> int:
        return 2 * N_FEATURES

    @classmethod
    def from_flat(cls, theta, **kw) -> "LinearPolicy":
        return cls(np.asarray(theta, float).reshape(2, N_FEATURES))

    def __call__(self, observation, env=None) -> np.ndarray:
        return 10.0 * np.tanh(self.weights @ belief_features(observation))

    def params(self) -> dict:
        return {"weights": self.weights}

    def save(self, path) -> Path:
        return _save(self, path)


class MLPPolicy:
    """``action = 10 mm * tanh(W2 @ tanh(W1 @ features))``: one hidden layer of ``hidden`` units."""

    kind = "mlp"

    def __init__(self, w1, w2, *, meta: dict | None = None):
        w1, w2 = np.asarray(w1, float), np.asarray(w2, float)
        if w1.ndim != 2 or w1.shape[1] != N_FEATURES or w2.shape != (2, w1.shape[0] + 1):
            raise ValueError(f"MLPPolicy: need w1 (H, {N_FEATURES}) and w2 (2, H + 1), got {w1.shape}, {w2.shape}")
        self.w1, self.w2, self.meta, self.name = w1, w2, dict(meta or {}), "mlp"

    @classmethod
    def n_params(cls, *, hidden: int = 8) -> int:
        return hidden * N_FEATURES + 2 * (hidden + 1)

    @classmethod
    def from_flat(cls, theta, *, hidden: int = 8) -> "MLPPolicy":
        theta = np.asarray(theta, float)
        k = hidden * N_FEATURES
        return cls(theta[:k].reshape(hidden, N_FEATURES), theta[k:].reshape(2, hidden + 1))

    def __call__(self, observation, env=None) -> np.ndarray:
        h = np.tanh(self.w1 @ belief_features(observation))
        return 10.0 * np.tanh(self.w2 @ np.append(h, 1.0))

    def params(self) -> dict:
        return {"w1": self.w1, "w2": self.w2}

    def save(self, path) -> Path:
        return _save(self, path)


def _save(policy, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, kind=np.array(policy.kind), features=np.array(FEATURES_VERSION),
             meta=np.array(json_text(policy.meta)), **policy.params())
    return path


def load_params(path) -> LinearPolicy | MLPPolicy:
    """A policy from a parameter file written by ``save``; UsageError naming the file otherwise."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            kind, feats = str(z["kind"]), str(z["features"])
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
            arrays = {k: z[k] for k in z.files if k not in ("kind", "features", "meta")}
    except (OSError, ValueError, KeyError) as exc:
        raise UsageError(f"{path}: not a policy parameter file ({type(exc).__name__}: {exc})") from None
    if feats != FEATURES_VERSION:
        raise UsageError(f"{path}: made for features {feats!r}, this version computes {FEATURES_VERSION!r}")
    try:
        if kind == "linear":
            return LinearPolicy(arrays["weights"], meta=meta)
        if kind == "mlp":
            return MLPPolicy(arrays["w1"], arrays["w2"], meta=meta)
    except (KeyError, ValueError) as exc:
        raise UsageError(f"{path}: a {kind} policy file with bad parameters ({exc})") from None
    raise UsageError(f"{path}: unknown policy kind {kind!r} (expected linear or mlp)")


def load_policy(spec: str):
    """The policy ``spec`` names (module docstring); UsageError if it names none."""
    if spec in CONTROLLERS:
        return BaselinePolicy(spec)
    p = Path(spec)
    if p.suffix == ".npz" or p.exists():
        if not p.exists():
            raise UsageError(f"policy {spec!r}: no such parameter file")
        return load_params(p)
    mod, sep, attr = spec.partition(":")
    if not sep or not mod or not attr:
        raise UsageError(f"policy {spec!r}: expected a baseline ({', '.join(CONTROLLERS)}), "
                         f"module:callable, or a parameter file (.npz)")
    try:
        obj = importlib.import_module(mod)
    except ImportError as exc:
        raise UsageError(f"policy {spec!r}: cannot import {mod!r} ({exc})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise UsageError(f"policy {spec!r}: {mod!r} has no {attr!r}")
        obj = getattr(obj, part)
    if isinstance(obj, type):
        obj = obj()
    if not callable(obj):
        raise UsageError(f"policy {spec!r}: {attr!r} is not callable")
    return obj


def policy_label(spec: str) -> str:
    """How a policy is named in the tables: a baseline by its name, a file by its stem."""
    if spec in CONTROLLERS:
        return spec
    p = Path(spec)
    return p.stem if (p.suffix == ".npz" or p.exists()) else spec


def run_episode(env, policy, *, seed: int | None = None, options: dict | None = None) -> dict:
    """One episode of ``policy`` on ``env``: the last info, the return and the path [mm]."""
    obs, info = env.reset(seed=seed, options=options)
    total, done = 0.0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy(obs, env))
        total += float(reward)
        done = terminated or truncated
    return {"info": info, "return": total, "path_mm": env.unwrapped.path_m * 1e3}
