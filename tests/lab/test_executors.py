import os
import signal

import pytest

from electrolocation.lab.executors import ExecutorSpec, Failure, run_keyed


def square(x):
    return x * x


def boom(x):
    if x == 3:
        raise ValueError("bad spec 3")
    return x


def die_once(arg):
    # kills its own worker process the first time it sees a marker file missing
    x, marker = arg
    if x == 2 and not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    return x * 10


def always_die(arg):
    x, _ = arg
    if x == 1:
        os.kill(os.getpid(), signal.SIGKILL)
    return x


def collect(fn, specs, spec, **kw):
    results, failures = {}, []
    run_keyed(fn, specs, executor_spec=spec, on_result=results.__setitem__, on_failure=failures.append, **kw)
    return results, failures


@pytest.mark.parametrize("spec", [ExecutorSpec(1), ExecutorSpec(2)])
def test_every_key_once(spec):
    results, failures = collect(square, {f"k{i}": i for i in range(7)}, spec)
    assert results == {f"k{i}": i * i for i in range(7)} and failures == []


def test_a_raising_trial_is_reported_not_dropped():
    results, failures = collect(boom, {f"k{i}": i for i in range(5)}, ExecutorSpec(1))
    assert set(results) == {"k0", "k1", "k2", "k4"}
    assert [f.key for f in failures] == ["k3"] and "bad spec 3" in failures[0].reason


def test_a_killed_worker_loses_nothing_and_is_retried(tmp_path):
    marker = str(tmp_path / "died")
    results, failures = collect(die_once, {f"k{i}": (i, marker) for i in range(5)}, ExecutorSpec(2))
    assert os.path.exists(marker)  # the worker really died once
    assert results == {f"k{i}": i * 10 for i in range(5)} and failures == []


def test_a_trial_that_always_kills_its_worker_is_reported_failed(tmp_path):
    results, failures = collect(always_die, {f"k{i}": (i, "") for i in range(3)}, ExecutorSpec(2), max_attempts=2)
    # the other trials, collateral victims of the broken pool, were not charged
    assert set(results) == {"k0", "k2"}
    assert len(failures) == 1 and isinstance(failures[0], Failure)
    assert failures[0].key == "k1" and "worker died" in failures[0].reason and failures[0].attempts == 2


@pytest.mark.parametrize("bad", ["http://x", "local:0", "local:two"])
def test_bad_scheduler_is_named(bad):
    with pytest.raises(ValueError, match="scheduler"):
        ExecutorSpec(1, bad)


def test_dask_local_cluster_same_results_and_survives_a_killed_worker(tmp_path):
    pytest.importorskip("distributed")
    marker = str(tmp_path / "died")
    results, failures = collect(die_once, {f"k{i}": (i, marker) for i in range(6)}, ExecutorSpec(1, "local:2"))
    assert os.path.exists(marker)
    assert results == {f"k{i}": i * 10 for i in range(6)} and failures == []


def interrupt(x):
    if x == 1:
        raise KeyboardInterrupt
    return x


def test_ctrl_c_in_a_trial_stops_the_run_and_keeps_what_finished():
    results, failures = {}, []
    with pytest.raises(KeyboardInterrupt):
        run_keyed(interrupt, {f"k{i}": i for i in range(4)}, executor_spec=ExecutorSpec(1),
                  on_result=results.__setitem__, on_failure=failures.append)
    assert results == {"k0": 0} and failures == []


def raise_cancelled(x):
    import concurrent.futures as cf
    if x == 1:
        raise cf.CancelledError("a trial that raises CancelledError itself")
    return x


@pytest.mark.parametrize("spec", [ExecutorSpec(1), ExecutorSpec(2)])
def test_a_trial_raising_a_worker_death_lookalike_is_reported_once(spec):
    results, failures = collect(raise_cancelled, {f"k{i}": i for i in range(3)}, spec)
    assert set(results) == {"k0", "k2"}
    assert [f.key for f in failures] == ["k1"] and "raised" in failures[0].reason
