"""Run many independent trials through a standard ``concurrent.futures`` executor.

One interface, three places to run:

* ``workers=1``: in this process, one trial after another (no spawn cost);
* ``workers=N``: a local ``ProcessPoolExecutor`` of N processes;
* ``scheduler="local:N"``: a Dask ``LocalCluster`` of N single-threaded worker
  processes; ``scheduler="tcp://HOST:PORT"``: an existing Dask cluster. Both
  through ``distributed.Client.get_executor``, so the same code path serves.

:func:`run_keyed` streams results back as they finish (the caller writes each
one at once, so nothing finished is lost), resubmits the trials that were in
flight when a worker process died, a bounded number of times, and reports
a trial that keeps failing (or raises) as failed rather than dropping it.

A trial function must be a pure, picklable, module-level function of its spec.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import multiprocessing as mp
import os
import traceback
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

_ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _one_blas_thread_for_children() -> Iterator[None]:
    """One BLAS thread per worker process, as Dask's nanny sets for its workers.

    N workers with N BLAS threads each oversubscribe N cores. A spawned worker
    imports the parent's main module (and so numpy) before any initializer runs,
    so the setting must already be in the environment it inherits: set it here,
    in the parent, while the pool starts its workers, and put it back after.
    """
    saved = {v: os.environ.get(v) for v in _ONE_THREAD}
    for v in _ONE_THREAD:
        os.environ[v] = "1"
    try:
        yield
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


class ExecutorError(RuntimeError):
    """Trials cannot run where asked (e.g. the Dask scheduler cannot be reached)."""


class InlineExecutor(cf.Executor):
    """Runs each submission at once in the calling process (``--workers 1``)."""

    def submit(self, fn, /, *args, **kwargs):
        fut: cf.Future = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except Exception as exc:  # handed to the caller through the future; Ctrl-C stops the run
            fut.set_exception(exc)
        return fut


@dataclass(frozen=True)
class ExecutorSpec:
    """Where trials run: ``workers`` local processes, or a Dask ``scheduler``."""

    workers: int = 1
    scheduler: str | None = None
    inline: bool = True   # workers == 1 runs in this process; False forces a pool (of one)

    def __post_init__(self):
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.scheduler is not None:
            s = self.scheduler
            if not (s.startswith("tcp://") or s.startswith("local:")):
                raise ValueError(f"--scheduler must be tcp://HOST:PORT or local:N, got {s!r}")
            if s.startswith("local:"):
                try:
                    n = int(s.split(":", 1)[1])
                except ValueError:
                    n = 0
                if n < 1:
                    raise ValueError(f"--scheduler local:N needs N >= 1, got {s!r}")

    @property
    def kind(self) -> str:
        if self.scheduler is None:
            return "inline" if (self.workers == 1 and self.inline) else "processes"
        return "dask"

    @property
    def n_workers(self) -> int:
        if self.scheduler and self.scheduler.startswith("local:"):
            return int(self.scheduler.split(":", 1)[1])
        return self.workers


@contextlib.contextmanager
def open_executor(spec: ExecutorSpec) -> Iterator[cf.Executor]:
    """An executor for ``spec``, shut down (and its cluster closed) on exit."""
    if spec.scheduler is None:
        if spec.kind == "inline":
            yield InlineExecutor()
            return
        # spawn: a clean interpreter per worker (no inherited MuJoCo callbacks or threads)
        ex = cf.ProcessPoolExecutor(max_workers=spec.workers, mp_context=mp.get_context("spawn"))
        try:
            with _one_blas_thread_for_children():
                # workers are spawned on demand: start them all now, inside the setting
                for f in [ex.submit(int) for _ in range(spec.workers)]:
                    f.result()
            yield ex
        finally:
            ex.shutdown(wait=True, cancel_futures=True)
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - dask is a declared dependency
        raise RuntimeError("--scheduler needs dask[distributed]: pip install 'dask[distributed]'") from exc
    cluster = None
    if spec.scheduler.startswith("local:"):
        cluster = LocalCluster(n_workers=spec.n_workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)
    else:
        try:
            client = Client(spec.scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise ExecutorError(f"cannot reach the Dask scheduler at {spec.scheduler}: {exc}") from None
    try:
        # pure=False: a resubmitted trial runs again rather than reusing a failed key
        yield client.get_executor(pure=False)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


@dataclass(frozen=True)
class Failure:
    """A trial that did not produce a result: why, and after how many attempts."""

    key: str
    reason: str
    attempts: int


def _worker_died(exc: BaseException, kind: str) -> bool:
    """Did the trial fail because its worker went away (rather than by raising)?"""
    if kind == "processes":
        return isinstance(exc, BrokenProcessPool)
    if kind == "dask":
        return isinstance(exc, cf.CancelledError) or type(exc).__name__ in ("KilledWorker", "CommClosedError")
    return False


def run_keyed(fn: Callable, specs: Mapping[str, object], *, executor_spec: ExecutorSpec,
              on_result: Callable[[str, object], None], on_failure: Callable[[Failure], None],
              max_attempts: int = 3, on_progress: Callable[[], None] | None = None) -> None:
    """Run ``fn(spec)`` for every item of ``specs``; report each as it finishes.

    ``on_result(key, result)`` is called in this process, in completion order.
    A trial whose worker died is resubmitted (on a fresh pool, for local
    processes) up to ``max_attempts`` in all; a trial that raised, or died every
    time, is passed to ``on_failure``. Every key ends in exactly one of the two.
    """
    pending = dict(specs)
    attempts = {k: 0 for k in pending}
    run_spec = executor_spec
    while pending:
        isolated = run_spec.kind == "processes" and run_spec.workers == 1
        culprit_charged = False
        with open_executor(run_spec) as ex:
            broken = False

            def settle(fut, key):
                nonlocal broken
                try:
                    result = fut.result()
                except (Exception, cf.CancelledError) as exc:  # Ctrl-C and SystemExit go on up
                    if _worker_died(exc, run_spec.kind):  # stays pending: resubmitted on a fresh executor
                        broken = broken or isinstance(exc, BrokenProcessPool)
                        return
                    pending.pop(key)
                    tb = "".join(traceback.format_exception_only(type(exc), exc)).strip()
                    on_failure(Failure(key, f"trial raised: {tb}", attempts[key]))
                else:
                    pending.pop(key)
                    on_result(key, result)
                if on_progress:
                    on_progress()

            order = list(pending)
            if run_spec.kind == "inline":
                for key in order:  # one at a time: each result is reported before the next starts
                    attempts[key] += 1
                    settle(ex.submit(fn, pending[key]), key)
            else:
                futures = {}
                for key in order:
                    attempts[key] += 1
                    futures[ex.submit(fn, pending[key])] = key
                for fut in cf.as_completed(futures):
                    settle(fut, futures[fut])
            if isolated and broken:
                # one worker runs trials in submission order: the first unfinished one killed it
                culprit = next(k for k in order if k in pending)
                for k in pending:
                    if k != culprit:
                        attempts[k] -= 1
                culprit_charged = True
        for key in [k for k in pending if attempts[k] >= max_attempts]:
            if (run_spec.kind == "processes" and not (isolated and culprit_charged)
                    and attempts[key] <= max_attempts):
                continue  # a shared pool broke: not proven guilty yet, retry in isolation (once)
            pending.pop(key)
            on_failure(Failure(key, "worker died", attempts[key]))
            if on_progress:
                on_progress()
        if pending and run_spec.kind == "processes" and not isolated:
            # after a pool broke, run the rest one at a time so a culprit can be told apart
            run_spec = ExecutorSpec(workers=1, inline=False)
