"""Refactors keep behaviour: seeded runs reproduce their recorded rows byte for byte (tests/golden.py)."""

import pytest

from tests.golden import RUNS, recorded_path, replay


@pytest.mark.parametrize("run", [pytest.param(r, id=r.name, marks=[pytest.mark.slow] if r.slow else [])
                                 for r in RUNS])
def test_seeded_runs_reproduce_their_recorded_rows(run, tmp_path):
    got = replay(run, tmp_path)
    for name, text in got.items():
        want = recorded_path(run, name).read_text()
        assert text.splitlines() == want.splitlines(), (
            f"{run.name}: {name} differs from {recorded_path(run, name).name}; a change of behaviour "
            "re-records it once (python tests/golden.py NAME) in a commit that says why")
