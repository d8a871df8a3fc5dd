"""``evaluate``: run policies on a Gymnasium environment and write Table I-style statistics.

Episode i of every policy uses seed ``--seed + i``, which draws the start and every stream as
``electrolocate locate --seed (S + i)`` does; a baseline (``min-variance``, ...) then gives that
``locate`` run's trial, and the policies are compared start by start, as in the paper's tables.
Needs gymnasium (the optional extra ``[gym]``); without it the command says so (exit 2).
"""

from __future__ import annotations

import sys
from pathlib import Path

from electrolocation.estimator.config import EstimatorConfig
from electrolocation.lab.args import int_at_least
from electrolocation.lab.outputs import json_text
from electrolocation.lab.profiles import add_config_arguments, settings_from_args
from electrolocation.lab.stats import RULE_OF_SETTINGS, counted, rule_in_force

ENV_DEFAULT = "electrolocation/Localise-v0"
POLICY_HELP = ("a baseline (random-walk, min-variance, expected-variance, info-gain), module:callable (a policy "
               "f(observation, env) -> move [mm], or a class making one), or a parameter file (.npz, "
               "e.g. from examples/train_cem.py); several are compared on the same episodes")


def add_commands(sub) -> None:
    p = sub.add_parser("evaluate", help="run policies on the Gymnasium environment; Table I-style statistics",
                       description="Run each POLICY for --episodes episodes of a Gymnasium environment (episode i "
                                   "with seed --seed + i, the streams of `locate --seed`) and write Table I-style "
                                   "statistics. " + RULE_OF_SETTINGS + " Needs gymnasium: pip install "
                                   "'electrolocation[gym]'.")
    p.add_argument("policies", nargs="+", metavar="POLICY", help=POLICY_HELP)
    p.add_argument("--env", default=ENV_DEFAULT, metavar="ID",
                   help=f"environment id (default {ENV_DEFAULT}; or electrolocation/MapLocalise-v0)")
    p.add_argument("--episodes", type=int_at_least(1), default=50, help="episodes per policy (default 50)")
    p.add_argument("--workers", type=int_at_least(1), default=1, help="local worker processes (default 1)")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="seed of episode 0 (default 0)")
    p.add_argument("--scene", metavar="SCENE", help="scene (default: the environment's, large-delrin-fresh or "
                                                    "global-six-cylinders)")
    p.add_argument("--backend", choices=("model", "twin"), default="model", help="(default: model)")
    p.add_argument("--image", default="model", metavar="model|record|FILE.npz",
                   help="electric image (default: model; record surveys it once with --backend, seed 0)")
    add_config_arguments(p, controller=False)
    p.add_argument("--ideal", action="store_true", help="the ideal twin: every imperfection of the scene off")
    p.add_argument("--out", default="evaluate-out", metavar="DIR",
                   help="output folder: evaluate.md, evaluate.csv, episodes.jsonl (default: evaluate-out)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier evaluation in DIR (without it, a "
                                                            "folder with episodes.jsonl is refused)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_evaluate)


def _gym():
    from electrolocation.estimator.backend import UsageError
    try:
        import gymnasium
        import electrolocation.lab.gym_env  # noqa: F401 - registers the ids
    except ImportError as exc:
        raise UsageError(f"evaluate needs gymnasium, which is not installed here ({exc}); "
                         f"pip install 'electrolocation[gym]'") from None
    return gymnasium


def check_evaluate(args):
    """Everything evaluate could refuse, before any episode: gymnasium, the id, the scene, the
    policies (loaded once here), the image file and the output folder. Returns (env kwargs, labels)."""
    from electrolocation.estimator.backend import UsageError
    _gym()                                # first: without gymnasium nothing below can be imported
    from electrolocation.lab.gym_env import ENV_IDS
    from electrolocation.lab.gym_policies import LinearPolicy, MLPPolicy, load_policy, policy_label
    from electrolocation.lab.outputs import check_output_dir
    if args.env not in ENV_IDS:
        raise UsageError(f"--env {args.env!r}: not an electrolocation environment; choose from {', '.join(ENV_IDS)}")
    config = settings_from_args(args).config
    kwargs = dict(backend=args.backend, image=args.image, n_particles=config.n_particles)
    if config.switching:
        kwargs["gain_switching"] = list(config.gain_factors)
    rest = {k: v for k, v in config.to_dict().items()
            if k not in ("controller", "n_particles", "gain_factors") and v != EstimatorConfig().to_dict()[k]}
    if rest:
        kwargs["config"] = rest
    if args.ideal:
        kwargs["ideal"] = True
    if args.scene:
        from electrolocation.models.scene import load_scene
        scene = load_scene(args.scene)
        task = "map" if args.env.endswith("MapLocalise-v0") else "target"
        if scene.task != task:
            raise UsageError(f"--scene {args.scene}: a {scene.task} scene, but {args.env} localises "
                             f"{'a map' if task == 'map' else 'one target'}")
        kwargs["scene"] = args.scene
    if args.image not in ("model", "record"):
        from electrolocation.lab.commands.localise import read_gain_images_for, read_image_for
        from electrolocation.models.scene import load_scene
        scene = load_scene(args.scene or _default_scene(args.env))
        scene = scene.as_ideal() if args.ideal else scene
        if "gain_switching" in kwargs:
            read_gain_images_for(args.image, scene, config.gain_factors)
        else:
            read_image_for(args.image, scene)
    labels = [policy_label(p) for p in args.policies]
    if len(set(labels)) != len(labels):
        raise UsageError(f"two policies share a name ({', '.join(labels)}); give each once")
    for spec in args.policies:
        policy = load_policy(spec)
        if "gain_switching" in kwargs and isinstance(policy, (LinearPolicy, MLPPolicy)):
            raise UsageError(f"gain_factors: the parameter file {spec!r} holds a policy that chooses a move only; "
                             f"with gain switching the action is {{'move': ..., 'gain': ...}}; run it with one gain")
    check_output_dir("--out", args.out, holds=("episodes.jsonl",), what="an evaluation", overwrite=args.overwrite)
    return kwargs, labels


def _default_scene(env_id: str) -> str:
    return "global-six-cylinders" if env_id.endswith("MapLocalise-v0") else "large-delrin-fresh"


_ENVS: dict = {}
_POLICIES: dict = {}


def episode_job(job) -> dict:
    """One episode (a picklable, module-level function of its job, for the executors)."""
    env_id, kwargs, spec, label, index, seed = job
    from electrolocation.lab.gym_policies import load_policy, run_episode
    key = (env_id, json_text(kwargs, sort_keys=True))
    env = _ENVS.get(key)
    if env is None:
        env = _ENVS[key] = _gym().make(env_id, **kwargs)
    policy = _POLICIES.get(spec) or _POLICIES.setdefault(spec, load_policy(spec))
    ep = run_episode(env, policy, seed=seed)
    info = ep["info"]
    return {"key": f"{label}/{index:04d}", "condition": env.unwrapped.scene.name, "controller": label,
            "start_index": index, "seed": seed, "success": bool(info["success"]),
            "stopped": bool(info["stopped"]), "error_mm": float(info["error_mm"]), "steps": int(info["steps"]),
            "spread_mm": float(info["spread_mm"]), "estimate_mm": [float(v) for v in info["estimate_mm"]],
            "crb_mm": info.get("crb_mm"), "crb_belief_mm": info.get("crb_belief_mm"),
            "truth_mm": [float(v) * 1e3 for v in env.unwrapped.truth_xy_m],
            "path_mm": ep["path_mm"].tolist(), "return": ep["return"], "policy": spec, "env": env_id}


def cmd_evaluate(args) -> int:
    from electrolocation.lab.executors import ExecutorSpec, run_keyed
    from electrolocation.lab.outputs import save_or_rescue
    from electrolocation.lab.stats import table_rows, to_csv, to_markdown
    kwargs, labels = check_evaluate(args)
    out = Path(args.out)
    jobs = {f"{label}/{i:04d}": (args.env, kwargs, spec, label, i, args.seed + i)
            for spec, label in zip(args.policies, labels) for i in range(args.episodes)}
    records, failures = {}, []
    bar = None
    if not args.no_progress and sys.stderr.isatty():
        from tqdm import tqdm
        bar = tqdm(total=len(jobs), desc="episodes", unit="episode")
    run_keyed(episode_job, jobs, executor_spec=ExecutorSpec(workers=args.workers),
              on_result=lambda key, rec: records.__setitem__(key, rec), on_failure=failures.append,
              on_progress=bar.update if bar else None)
    if bar:
        bar.close()
    recs = [records[k] for k in jobs if k in records]          # policy by policy, episode by episode
    rows = table_rows(recs, controllers=tuple(labels))
    scene = recs[0]["condition"] if recs else (args.scene or _default_scene(args.env))
    seeds = f"seed {args.seed}" if args.episodes == 1 else f"seeds {args.seed}..{args.seed + args.episodes - 1}"
    md = to_markdown(rows, title=f"{args.env} on {scene}: {counted(args.episodes, 'episode')} per policy ({seeds}), "
                                 f"backend {args.backend}, M = {kwargs['n_particles']}",
                     table="table2" if args.env.endswith("MapLocalise-v0") else "table1",
                     rule=rule_in_force(settings_from_args(args).config))
    if failures:
        md += f"\n{len(failures)} episode(s) could not be run and are not counted above: {failures[0].reason}\n"
    lines = "".join(json_text(r) + "\n" for r in recs)
    written = [save_or_rescue(lambda p: p.write_text(lines, encoding="utf-8"), out / "episodes.jsonl", "episodes.jsonl"),
               save_or_rescue(lambda p: p.write_text(md, encoding="utf-8"), out / "evaluate.md", "evaluate.md"),
               save_or_rescue(lambda p: p.write_text(to_csv(rows), encoding="utf-8"), out / "evaluate.csv",
                              "evaluate.csv")]
    print(md)
    for where, _ in written:
        print(f"wrote {where}")
    if failures:
        print(f"electrolocate evaluate: {len(failures)} episode(s) failed: {failures[0].key}: {failures[0].reason}",
              file=sys.stderr)
        return 1
    return 0 if all(ok for _, ok in written) else 1
