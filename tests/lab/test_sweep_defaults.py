"""A sweep file that leaves out particles and method takes the estimator's defaults (the paper's
M = 2500, section IV, and the fast evaluation), from EstimatorConfig rather than its own copy."""

from dataclasses import replace

import electrolocation.lab.sweep_spec as sweep_spec
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.lab.sweep_spec import parse_sweep

BARE = """
[sweep]
name = "s"
scene = "large-delrin-fresh"
controllers = ["random-walk"]
trials = 1
"""


def test_the_defaults_are_the_papers():
    sw = parse_sweep(BARE)
    assert sw.particles == (2500,) and sw.method == "fast"
    assert all(c.n_particles == 2500 for c in sw.cells())


def test_the_defaults_follow_the_config(monkeypatch):
    monkeypatch.setattr(sweep_spec, "_PAPER", replace(EstimatorConfig(), n_particles=300, method="exact"))
    sw = parse_sweep(BARE)
    assert sw.particles == (300,) and sw.method == "exact"
