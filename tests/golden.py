"""The byte-for-byte check of refactors: a small recorded set of seeded runs (issue 31's rule).

Each run is a command line of ``electrolocate`` and the outputs it writes that must not change:
the trial rows (``trials.jsonl``, ``episodes.jsonl``, ``locate --json``) and the tables made of
them. A refactor keeps every byte; a change of behaviour re-records them once, in the commit that
says why::

    python tests/golden.py            # record every run into tests/data/golden/
    python tests/golden.py locate     # record one

``tests/project/test_golden.py`` replays them (the full Table I is marked slow).
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

DATA = Path(__file__).parent / "data" / "golden"
ALL_CONTROLLERS = "random-walk,min-variance,expected-variance,info-gain"


@dataclass(frozen=True)
class Run:
    name: str
    argv: tuple[str, ...]   # after `electrolocate`; OUT is replaced by the run's folder
    outputs: tuple[str, ...]  # files in OUT to compare; "-" is stdout
    slow: bool = False


RUNS = (
    Run("table1-two-conditions",
        ("table1", "--trials", "3", "--controllers", ALL_CONTROLLERS,
         "--conditions", "small-steel-fresh,large-delrin-salt", "--seed", "0", "--out", "OUT",
         "--no-progress"),
        ("trials.jsonl", "table1.md")),
    Run("table1",
        ("table1", "--trials", "3", "--controllers", ALL_CONTROLLERS, "--seed", "0",
         "--out", "OUT", "--no-progress"),
        ("trials.jsonl", "table1.md"), slow=True),
    Run("locate-precise",
        ("locate", "large-delrin-fresh", "--profile", "precise", "--seed", "3", "--json"),
        ("-",)),
    Run("sweep",
        ("sweep", str(DATA / "sweep.toml"), "--out", "OUT", "--no-progress"),
        ("trials.jsonl", "summary.md")),
    Run("evaluate",
        ("evaluate", "random-walk", "info-gain", "--episodes", "3", "--seed", "0",
         "--out", "OUT", "--no-progress"),
        ("episodes.jsonl", "evaluate.md")),
)


def replay(run: Run, out: Path) -> dict[str, str]:
    """Run ``run`` in a fresh interpreter with its outputs in ``out``: {output name: its text}."""
    argv = [str(out) if a == "OUT" else a for a in run.argv]
    proc = subprocess.run(
        [sys.executable, "-c", "import sys; from electrolocation.lab.cli import main; sys.exit(main())",
         *argv], capture_output=True, text=True, cwd=out, timeout=900)
    if proc.returncode != 0:
        raise RuntimeError(f"electrolocate {' '.join(argv)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    return {name: proc.stdout if name == "-" else (out / name).read_text() for name in run.outputs}


def recorded_path(run: Run, name: str) -> Path:
    return DATA / f"{run.name}.{'stdout' if name == '-' else name}"


def record(runs) -> None:
    import tempfile
    for run in runs:
        with tempfile.TemporaryDirectory() as tmp:
            for name, text in replay(run, Path(tmp)).items():
                recorded_path(run, name).write_text(text)
                print(f"recorded {recorded_path(run, name).relative_to(Path(__file__).parent.parent)}")


if __name__ == "__main__":
    wanted = sys.argv[1:]
    unknown = set(wanted) - {r.name for r in RUNS}
    if unknown:
        sys.exit(f"golden.py: no run named {', '.join(sorted(unknown))} (runs: {', '.join(r.name for r in RUNS)})")
    record([r for r in RUNS if not wanted or r.name in wanted])
