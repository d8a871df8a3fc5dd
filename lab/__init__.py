"""The lab: experiments (trials, Table I / II, sweeps, executors, statistics, figures), the rerun
recording, and the ``electrolocate`` command line. It may import every other layer; none imports it."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("electrolocation")
except PackageNotFoundError:  # pragma: no cover - run from a tree that was never installed
    __version__ = "unknown"
