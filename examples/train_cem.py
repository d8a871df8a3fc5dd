"""Train a small policy with the cross-entropy method, then compare it with the paper's controllers.

    python examples/train_cem.py [--out cem-out] [--workers 2] [--iterations 8] ...

The policy is ``electrolocation.lab.gym_policies.LinearPolicy`` (146 numbers: a move of
10 mm x tanh(W @ features) from the belief summary; ``--hidden H`` for a one-hidden-layer MLP).
The cross-entropy method (Rubinstein 1999): each iteration draws ``--population`` parameter
vectors from a diagonal Gaussian, runs each for ``--episodes`` episodes of
``electrolocation/Localise-v0`` (the same seeds for every candidate of an iteration: common
random numbers), keeps the best ``--elite`` and refits the Gaussian to them (plus a small extra
noise, so it does not collapse early). The objective is the environment's ``"steps"`` reward:
minus the readings taken, and 35 more for a stop more than 15 mm from the truth, so a better
score is a shorter localisation that does not stop in the wrong place; an episode that runs to
35 readings scores -35.

Training runs at ``--particles`` (500: the policy reads a summary of the belief, which changes
little with M, and it is cheaper); the evaluation is at the paper's M = 2,500, on seeds 0..199
(training uses seeds from 10,000 on, so the two never meet), against random walk, min-variance
and expected-variance on the same episodes, and writes the Table I-style statistics. Files in
``--out``: ``policy.npz`` (``electrolocate evaluate OUT/policy.npz`` runs it again),
``learning_curve.png``, ``evaluate.md``, ``evaluate.csv``, ``episodes.jsonl``, ``training.json``.

Training steps every candidate's episodes of an iteration together in the batched environment
(``electrolocation.lab.gym_vector.BatchLocaliseEnv``, autoreset disabled: each episode runs once), in
this process (``--workers`` serves the evaluation); its episodes are the single environment's on the same seeds, on the compiled
filter (the numpy filter's to rounding, so the same returns). ``--no-batched`` scores each candidate
on single environments of the numpy filter instead, the reference. ``--off-grid-table-mm 1`` tabulates
the image's off-grid model (``off_grid_table_mm``) for the training and the evaluation: faster, and
the numbers move by the table's interpolation.

Seeded by ``--seed`` (the CEM's own draws) and the episode seeds; with ``--workers 1`` and with
2 the same numbers come out. No deep-learning dependency: numpy only.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ENV_ID = "electrolocation.lab.gym_env:electrolocation/Localise-v0"
SCENE = "large-delrin-fresh"
BASELINES = ("random-walk", "min-variance", "expected-variance")
TRAIN_SEED0 = 10_000

_ENVS: dict = {}


def policy_from(theta, hidden: int):
    from electrolocation.lab.gym_policies import LinearPolicy, MLPPolicy
    return MLPPolicy.from_flat(theta, hidden=hidden) if hidden else LinearPolicy.from_flat(theta)


def score_job(job) -> list[float]:
    """The "steps" returns of one candidate on its episodes (a picklable job for the executors)."""
    theta, hidden, seeds, particles, table = job
    import gymnasium as gym

    from electrolocation.lab.gym_policies import run_episode
    env = _ENVS.get((particles, table))
    if env is None:
        # the score is the "steps" return: the last step's bound over the belief is not read, so not computed
        env = _ENVS[(particles, table)] = gym.make(ENV_ID, scene=SCENE, n_particles=particles, reward="steps",
                                                   belief_bound=False, off_grid_table_mm=table)
    policy = policy_from(np.asarray(theta), hidden)
    return [run_episode(env, policy, seed=int(s))["return"] for s in seeds]


def score_batch_job(job) -> dict:
    """The "steps" returns of several candidates on their episodes, stepped together in one batched
    environment (autoreset disabled: each episode runs once). ``job``: ({key: theta}, hidden, seeds,
    particles, off_grid_table_mm); returns {key: [return per seed]}."""
    thetas, hidden, seeds, particles, table = job
    from electrolocation.lab.gym_vector import BatchLocaliseEnv
    keys = list(thetas)
    n = len(keys) * len(seeds)
    env = _ENVS.get(("batch", particles, n, table))
    if env is None:
        env = _ENVS[("batch", particles, n, table)] = BatchLocaliseEnv(
            n, scene=SCENE, n_particles=particles, reward="steps", autoreset_mode="disabled", off_grid_table_mm=table)
    policies = [policy_from(np.asarray(thetas[k]), hidden) for k in keys]
    owner = np.repeat(np.arange(len(keys)), len(seeds))          # sub-env i: candidate owner[i], seed i % E
    obs, _ = env.reset(seed=[int(s) for _ in keys for s in seeds])
    returns, done = np.zeros(n), np.zeros(n, bool)
    while not done.all():
        actions = np.zeros((n, 2))
        for i in np.flatnonzero(~done):
            o = {key: v[i] for key, v in obs.items()}
            actions[i] = policies[owner[i]](o)
        obs, reward, term, trunc, _ = env.step(actions)
        returns += np.where(done, 0.0, reward)
        done |= term | trunc
    per = returns.reshape(len(keys), len(seeds))
    return {k: [float(v) for v in per[c]] for c, k in enumerate(keys)}


def run_batched(jobs: dict) -> dict:
    """:func:`run_jobs`'s answer, every candidate's episodes in one batch (:func:`score_batch_job`), in
    this process: a worker pool started each iteration would cost more than the batch."""
    keys = list(jobs)
    _, hidden, seeds, particles, table = jobs[keys[0]]
    return score_batch_job(({k: jobs[k][0] for k in keys}, hidden, seeds, particles, table))


def run_jobs(jobs: dict, workers: int) -> dict:
    from electrolocation.lab.executors import ExecutorSpec, run_keyed
    out, failures = {}, []
    run_keyed(score_job, jobs, executor_spec=ExecutorSpec(workers=workers), on_result=out.__setitem__,
              on_failure=failures.append)
    if failures:
        raise RuntimeError(f"{len(failures)} candidate(s) failed: {failures[0].key}: {failures[0].reason}")
    return out


def train(a) -> tuple[np.ndarray, list[dict]]:
    from electrolocation.lab.gym_policies import LinearPolicy, MLPPolicy
    n = MLPPolicy.n_params(hidden=a.hidden) if a.hidden else LinearPolicy.n_params()
    rng = np.random.default_rng(a.seed)
    mean, std = np.zeros(n), np.full(n, a.init_std)
    curve = []
    for it in range(a.iterations):
        t0 = time.perf_counter()
        seeds = TRAIN_SEED0 + it * a.episodes + np.arange(a.episodes)
        thetas = mean + std * rng.standard_normal((a.population, n))
        job = (a.hidden, seeds, a.particles, a.off_grid_table_mm)
        jobs = {f"{it}/{k:03d}": (thetas[k], *job) for k in range(a.population)}
        jobs[f"{it}/mean"] = (mean.copy(), *job)      # the current mean, for the curve
        res = run_batched(jobs) if a.batched else run_jobs(jobs, a.workers)
        scores = np.array([np.mean(res[f"{it}/{k:03d}"]) for k in range(a.population)])
        elite = np.argsort(-scores, kind="stable")[:a.elite]
        extra = a.extra_std * max(0.0, 1.0 - it / max(1, a.iterations - 1))
        mean = thetas[elite].mean(axis=0)
        std = np.sqrt(thetas[elite].var(axis=0) + extra ** 2)
        curve.append({"iteration": it, "population_mean": float(scores.mean()), "elite_mean": float(scores[elite].mean()),
                      "best": float(scores.max()), "mean_policy": float(np.mean(res[f"{it}/mean"])),
                      "std_mean": float(std.mean()), "seconds": time.perf_counter() - t0})
        c = curve[-1]
        print(f"iteration {it:2d}: population {c['population_mean']:7.2f}, elite {c['elite_mean']:7.2f}, "
              f"best {c['best']:7.2f}, mean policy before the update {c['mean_policy']:7.2f} "
              f"({c['seconds']:.0f} s)", flush=True)
    return mean, curve


def steps_objective(record: dict) -> float:
    """The "steps" return of an evaluated episode, from its record."""
    wrong = record["stopped"] and not record["success"]
    return -record["steps"] - (35 if wrong else 0)


def plot_curve(curve, evaluation: dict, path: Path, title: str, *, episodes: int, particles: int) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    it = [c["iteration"] for c in curve]
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110, layout="constrained")
    ax.plot(it, [c["population_mean"] for c in curve], "-", color="0.6", label="population mean")
    ax.plot(it, [c["elite_mean"] for c in curve], "-", color="tab:green", label="elite mean")
    ax.plot(it, [c["mean_policy"] for c in curve], "o-", color="tab:blue", ms=3,
            label="CEM mean (before the iteration's update)")
    colors = {"random-walk": "tab:orange", "min-variance": "tab:red", "expected-variance": "tab:purple",
              "learned": "tab:blue"}
    for name, value in evaluation.items():
        ax.axhline(value, ls="--" if name != "learned" else ":", lw=1, color=colors.get(name, "k"),
                   label=f"{name}: {value:.1f} (evaluation, {episodes} episodes, M = {particles:,})")
    ax.set_xlabel("CEM iteration")
    ax.set_ylabel("mean return: -(readings) - 35 per wrong stop")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.savefig(path)
    plt.close(fig)


def evaluate(policy_path: Path, a) -> tuple[list[dict], str]:
    from electrolocation.lab.commands.evaluate import episode_job
    from electrolocation.lab.executors import ExecutorSpec, run_keyed
    from electrolocation.lab.stats import table_rows, to_csv, to_markdown
    specs = [(str(policy_path), "learned"), *[(b, b) for b in BASELINES]]
    kwargs = dict(scene=SCENE, backend="model", image="model", n_particles=a.eval_particles)
    if a.off_grid_table_mm > 0:
        kwargs["off_grid_table_mm"] = a.off_grid_table_mm
    jobs = {f"{label}/{i:04d}": ("electrolocation/Localise-v0", kwargs, spec, label, i, i)
            for spec, label in specs for i in range(a.eval_episodes)}
    records, failures = {}, []
    run_keyed(episode_job, jobs, executor_spec=ExecutorSpec(workers=a.workers), on_result=records.__setitem__,
              on_failure=failures.append)
    if failures:
        raise RuntimeError(f"{len(failures)} evaluation episode(s) failed: {failures[0].reason}")
    recs = [records[k] for k in jobs]
    rows = table_rows(recs, controllers=tuple(label for _, label in specs))
    md = to_markdown(rows, title=f"{SCENE}: the CEM policy against the paper's controllers, {a.eval_episodes} "
                                 f"episodes each (seeds 0..{a.eval_episodes - 1}), model backend, M = "
                                 f"{a.eval_particles}")
    (a.out / "evaluate.csv").write_text(to_csv(rows), encoding="utf-8")
    return recs, md


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("cem-out"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="the CEM's own draws")
    ap.add_argument("--iterations", type=int, default=8)
    ap.add_argument("--population", type=int, default=16)
    ap.add_argument("--elite", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=5, help="episodes per candidate per iteration")
    ap.add_argument("--particles", type=int, default=500, help="M while training")
    ap.add_argument("--init-std", type=float, default=0.5)
    ap.add_argument("--extra-std", type=float, default=0.1, help="noise added to the refit, falling to 0")
    ap.add_argument("--hidden", type=int, default=0, help="hidden units (0: the linear policy)")
    ap.add_argument("--eval-episodes", type=int, default=200)
    ap.add_argument("--eval-particles", type=int, default=2500)
    ap.add_argument("--batched", action=argparse.BooleanOptionalAction, default=True,
                    help="train on the batched environment (default) or on single numpy-filter envs (--no-batched)")
    ap.add_argument("--off-grid-table-mm", type=float, default=0.0,
                    help="> 0: the image's off-grid model tabulated at this step, training and evaluation "
                         "(off_grid_table_mm: speed, the likelihood of far particles to ~1e-3 of the noise sd); "
                         "0: the model at every point, this page's numbers")
    a = ap.parse_args(argv)
    if not (a.off_grid_table_mm >= 0):
        ap.error(f"--off-grid-table-mm must be >= 0, got {a.off_grid_table_mm}")
    if not (1 <= a.elite <= a.population):
        ap.error(f"--elite must be in 1..--population, got {a.elite}")
    from electrolocation.lab.outputs import check_output_dir
    check_output_dir("--out", a.out)
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    theta, curve = train(a)
    t_train = time.perf_counter() - t0
    policy = policy_from(theta, a.hidden)
    policy.meta = {"trained_by": "examples/train_cem.py", "scene": SCENE, "objective": "steps reward",
                   **{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()}}
    path = policy.save(a.out / "policy.npz")
    print(f"trained in {t_train:.0f} s; evaluating {a.eval_episodes} episodes x {1 + len(BASELINES)} policies "
          f"at M = {a.eval_particles} ...", flush=True)
    t1 = time.perf_counter()
    recs, md = evaluate(path, a)
    t_eval = time.perf_counter() - t1
    from electrolocation.lab.outputs import json_text     # strict JSON: a NaN (an unknown bound) as null
    (a.out / "episodes.jsonl").write_text("".join(json_text(r) + "\n" for r in recs), encoding="utf-8")
    (a.out / "evaluate.md").write_text(md, encoding="utf-8")
    objective = {label: float(np.mean([steps_objective(r) for r in recs if r["controller"] == label]))
                 for label in ("learned", *BASELINES)}
    plot_curve(curve, objective, a.out / "learning_curve.png",
               f"CEM, linear policy, {SCENE}: {a.population} candidates x {a.episodes} episodes, M = {a.particles}"
               if not a.hidden else f"CEM, MLP ({a.hidden} hidden), {SCENE}", episodes=a.eval_episodes,
               particles=a.eval_particles)
    (a.out / "training.json").write_text(json_text({"curve": curve, "evaluation_objective": objective,
                                                     "train_s": t_train, "evaluate_s": t_eval,
                                                     "settings": policy.meta}, indent=1), encoding="utf-8")
    print(md)
    print("mean return (-(readings) - 35 per wrong stop):",
          ", ".join(f"{k} {v:.2f}" for k, v in objective.items()))
    print(f"training {t_train:.0f} s, evaluation {t_eval:.0f} s, total {time.perf_counter() - t0:.0f} s; "
          f"wrote {a.out}/policy.npz, learning_curve.png, evaluate.md, evaluate.csv, episodes.jsonl, training.json")


if __name__ == "__main__":
    main()
