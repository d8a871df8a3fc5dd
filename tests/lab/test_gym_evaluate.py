"""``electrolocate evaluate``, the policies, and the package without gymnasium."""

import importlib.util
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tests.helpers import cli

M = "200"



# ----------------------------------------------------------------- without gymnasium

def _without_gymnasium(tmp_path, code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter where ``import gymnasium`` fails."""
    stub = tmp_path / "stub" / "gymnasium"
    stub.mkdir(parents=True)
    (stub / "__init__.py").write_text("raise ImportError('gymnasium is hidden for this test')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path / "stub"), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env,
                          timeout=240, cwd=tmp_path)


def test_without_gymnasium_everything_else_runs_and_evaluate_says_what_is_missing(tmp_path):
    p = _without_gymnasium(tmp_path, """
        import sys
        try:
            import gymnasium
        except ImportError:
            pass
        else:
            sys.exit("the stub did not hide gymnasium")
        import electrolocation.lab.gym_policies            # the policies need no gymnasium
        from electrolocation.lab.cli import main
        assert main(["scenes"]) == 0
        assert main(["locate", "large-delrin-fresh", "--backend", "model", "--particles", "50", "--json"]) == 0
        print("EVALUATE", main(["evaluate", "random-walk", "--episodes", "1", "--out", "ev"]))
        try:
            import electrolocation.lab.gym_env
        except ImportError as exc:
            print("GYM_ENV", exc)
    """)
    assert p.returncode == 0, p.stderr
    assert "EVALUATE 2" in p.stdout, p.stdout
    assert "evaluate needs gymnasium" in p.stderr and "electrolocation[gym]" in p.stderr
    assert "GYM_ENV electrolocation.lab.gym_env needs gymnasium" in p.stdout


# ----------------------------------------------------------------- evaluate

needs_gym = pytest.mark.skipif(importlib.util.find_spec("gymnasium") is None, reason="needs gymnasium ([gym])")


def _locate_json(capsys, controller, seed, *more):
    code, out, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--image", "model",
                         "--controller", controller, "--seed", str(seed), "--particles", M, "--json", *more)
    assert code == 0, err
    return json.loads(out)


@needs_gym
def test_evaluate_writes_the_table_and_its_episodes_are_locates_runs(capsys, tmp_path, monkeypatch):
    mod = tmp_path / "my_policies.py"
    mod.write_text("import numpy as np\n\ndef stay(observation, env):\n    return np.zeros(2)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "ev"
    code, text, err = cli(capsys, "evaluate", "min-variance", "my_policies:stay", "--episodes", "2", "--seed", "5",
                          "--particles", M, "--out", str(out), "--no-progress")
    assert code == 0, err
    table = (out / "evaluate.md").read_text()
    assert "| min var |" in table and "| my_policies:stay |" in table and "Large P" in table
    eps = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [(e["controller"], e["seed"]) for e in eps] == \
        [("min-variance", s) for s in (5, 6)] + [("my_policies:stay", s) for s in (5, 6)]
    for e in eps[:2]:
        want = _locate_json(capsys, "min-variance", e["seed"])
        assert (e["steps"], e["success"]) == (want["steps"], want["success"])
        np.testing.assert_allclose(e["path_mm"], want["path_mm"], rtol=0, atol=1e-9)
    for e in eps[2:]:             # staying put: every reading where it started
        assert np.ptp(np.array(e["path_mm"]), axis=0).max() == 0
    csv = (out / "evaluate.csv").read_text().splitlines()
    assert csv[0].startswith("condition,controller") and len(csv) == 3


@needs_gym
def test_evaluate_with_gains_runs_info_gain_as_locate_gains_does(capsys, tmp_path):
    out = tmp_path / "ev"
    code, _, err = cli(capsys, "evaluate", "info-gain", "--set", "gain_factors=1,0.1", "--episodes", "1", "--seed", "2",
                       "--particles", M, "--out", str(out), "--no-progress")
    assert code == 0, err
    (e,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    want = _locate_json(capsys, "info-gain", 2, "--set", "gain_factors=1,0.1")
    assert (e["steps"], e["success"]) == (want["steps"], want["success"])
    np.testing.assert_allclose(e["path_mm"], want["path_mm"], rtol=0, atol=1e-9)
    assert e["crb_mm"] == pytest.approx(want["crb_mm"], rel=1e-9)
    np.testing.assert_allclose(e["truth_mm"], want["truth_mm"], rtol=0, atol=1e-9)


@needs_gym
def test_evaluate_refuses_a_move_only_policy_file_with_gains(capsys, tmp_path):
    from electrolocation.lab.gym_policies import N_FEATURES, LinearPolicy
    path = LinearPolicy(np.zeros((2, N_FEATURES))).save(tmp_path / "linear.npz")
    code, _, err = cli(capsys, "evaluate", str(path), "--set", "gain_factors=1,0.1", "--out", str(tmp_path / "ev"))
    assert code == 2 and "chooses a move only" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "ev").exists()


@needs_gym
def test_evaluate_gives_the_same_episodes_on_two_workers(capsys, tmp_path):
    runs = []
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}"
        code, _, err = cli(capsys, "evaluate", "random-walk", "--episodes", "4", "--particles", M,
                           "--workers", workers, "--out", str(out), "--no-progress")
        assert code == 0, err
        runs.append((out / "episodes.jsonl").read_text())
    assert runs[0] == runs[1]


@needs_gym
@pytest.mark.parametrize("argv,match", [
    (["nope:nothing"], "cannot import"),
    (["random-walk", "--env", "CartPole-v1"], "not an electrolocation environment"),
    (["random-walk", "--scene", "global-six-cylinders"], "map scene"),
    (["missing.npz"], "no such parameter file"),
    (["random-walk", "random-walk"], "share a name"),
    (["random-walk", "--episodes", "0"], "must be >= 1"),
])
def test_evaluate_refuses_bad_input_in_one_line(capsys, tmp_path, argv, match):
    code, _, err = cli(capsys, "evaluate", *argv, "--out", str(tmp_path / "ev"))
    assert code == 2 and match in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "ev").exists()


@needs_gym
def test_evaluate_keeps_an_earlier_evaluation_unless_told(capsys, tmp_path):
    out = tmp_path / "ev"
    out.mkdir()
    (out / "episodes.jsonl").write_text("kept\n")
    code, _, err = cli(capsys, "evaluate", "random-walk", "--out", str(out))
    assert code == 2 and "--overwrite" in err
    assert (out / "episodes.jsonl").read_text() == "kept\n"


# ----------------------------------------------------------------- parameter files

@needs_gym
def test_a_saved_policy_acts_the_same_when_loaded_and_evaluate_runs_it(capsys, tmp_path):
    from electrolocation.lab.gym_policies import N_FEATURES, LinearPolicy, MLPPolicy, load_policy
    rng = np.random.default_rng(0)
    obs = {"reading_v": np.array([2.5]), "carriage_mm": np.array([10.0, -5.0]), "mean_mm": np.array([0.0, 3.0]),
           "cov_mm2": np.array([400.0, 30.0, 200.0]), "histogram": rng.dirichlet(np.ones(64)).reshape(8, 8),
           "n_readings": np.array([3.0])}
    for pol in (LinearPolicy(rng.normal(size=(2, N_FEATURES))),
                MLPPolicy.from_flat(rng.normal(size=MLPPolicy.n_params(hidden=4)), hidden=4)):
        path = pol.save(tmp_path / f"{pol.kind}.npz")
        back = load_policy(str(path))
        np.testing.assert_array_equal(back(obs), pol(obs))
        assert np.all(np.abs(pol(obs)) <= 10)
    code, _, err = cli(capsys, "evaluate", str(tmp_path / "linear.npz"), "--episodes", "1", "--particles", M,
                       "--out", str(tmp_path / "ev"), "--no-progress")
    assert code == 0, err
    assert "| linear |" in (tmp_path / "ev" / "evaluate.md").read_text()


def test_a_file_that_is_not_a_policy_is_named(tmp_path):
    from electrolocation.estimator.backend import UsageError
    from electrolocation.lab.gym_policies import load_policy
    bad = tmp_path / "image.npz"
    np.savez(bad, x_mm=np.arange(3))
    with pytest.raises(UsageError, match="image.npz: not a policy parameter file"):
        load_policy(str(bad))


# ----------------------------------------------------------------- the CEM example

@needs_gym
@pytest.mark.parametrize("extra", [[], ["--off-grid-table-mm", "2", "--no-batched"], ["--off-grid-table-mm", "2"]])
def test_the_cem_example_runs_end_to_end_on_tiny_settings(tmp_path, extra):
    import importlib.util as iu
    from pathlib import Path

    from electrolocation.lab.gym_policies import LinearPolicy, load_policy
    path = Path(__file__).resolve().parents[2] / "examples" / "train_cem.py"
    spec = iu.spec_from_file_location("train_cem", path)
    mod = iu.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "cem"
    mod.main(["--out", str(out), "--workers", "1", "--iterations", "2", "--population", "3", "--elite", "1",
              "--episodes", "1", "--particles", "50", "--eval-episodes", "2", "--eval-particles", "50", *extra])
    for name in ("policy.npz", "learning_curve.png", "evaluate.md", "evaluate.csv", "episodes.jsonl", "training.json"):
        assert (out / name).stat().st_size > 0, name
    assert isinstance(load_policy(str(out / "policy.npz")), LinearPolicy)
    table = (out / "evaluate.md").read_text()
    assert all(f"| {c} |" in table for c in ("learned", "rnd wlk", "min var", "exp var"))
    def no_nan(c):
        raise AssertionError(f"not strict JSON: {c}")
    for line in (out / "episodes.jsonl").read_text().splitlines():
        json.loads(line, parse_constant=no_nan)
    curve = json.loads((out / "training.json").read_text(), parse_constant=no_nan)["curve"]
    assert [c["iteration"] for c in curve] == [0, 1] and all(c["best"] >= c["elite_mean"] for c in curve)
