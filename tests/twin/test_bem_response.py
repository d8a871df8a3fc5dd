"""The boundary-element solve's low-rank response (twin.bem_response) against the full LU solve.

The second method is the solver's own factorised solve of the same equations (exact for the
discretisation): the reduced form may differ from it only by the part of the incident field outside
its basis, which the stated tolerance (1e-4 of the peak reading, docs/bem.md) bounds at random poses.
"""

import numpy as np
import pytest

from electrolocation.twin import bem

SW = 0.016                      # fresh water, 160 uS/cm (paper V-B)
STEEL, DELRIN = 1.0 / 60e-8, 1e-13
A = 0.0127                      # 25.4 mm sphere
DEPTH = 0.16                    # the tank's water depth (paper V-A), the floor's plane
# the carriage's tips (emitter +, emitter -, sensor a, sensor b), 51 mm apart, 50 mm deep
OFFSETS = np.array([[0.0255, 0, -0.05], [-0.0255, 0, -0.05], [0, 0.0255, -0.05], [0, -0.0255, -0.05]])
LO, HI = np.array([-0.09, -0.09, -0.052]), np.array([0.09, 0.09, -0.048])


@pytest.fixture(scope="module")
def solver():
    # the sphere's top 3 mm under the tips (the paper's gap), with the surface and the floor
    body = bem.sphere_body("s", (0.004, -0.003, -0.053 - A), A, STEEL, panels=720)
    return bem.BemSolver([body], SW, planes=(0.0, -DEPTH), clearance_ratio=1.0)


def random_tips(solver, rng, n=200, jitter=0.001):
    """Carriage poses over +-60 mm with every tip moved by up to ``jitter`` (a misaligned rig), in
    the water and clear of the mesh."""
    xy = rng.uniform(-0.06, 0.06, (n, 2))
    tips = OFFSETS[None] + np.c_[xy, np.zeros(n)][:, None] + rng.uniform(-jitter, jitter, (n, 4, 3))
    return tips[solver.clear_mask(tips.reshape(-1, 3)).reshape(n, 4).all(axis=1)]


def reading(model, tips, check=False):
    d = model.perturbation(tips[:, 2:4], tips[:, 0:2], np.array([1.0, -1.0]), check=check)
    return d[:, 0] - d[:, 1]


def test_reduced_response_matches_the_full_solve_at_random_poses(solver):
    red = solver.reduce(LO, HI)
    assert 0 < red.rank < solver.panels
    tips = random_tips(solver, np.random.default_rng(5))
    assert len(tips) > 150
    full = reading(solver, tips)
    peak = np.abs(full).max()
    batch = reading(red, tips)
    assert np.abs(batch - full).max() < 1e-4 * peak
    one = np.array([reading(red, t[None], check=True)[0] for t in tips[:20]])   # the serial one-pose path
    np.testing.assert_allclose(one, batch[:20], rtol=0, atol=1e-6 * peak)


def test_a_coarse_tolerance_keeps_fewer_directions_and_errs_more(solver):
    tips = random_tips(solver, np.random.default_rng(6))
    full = reading(solver, tips)
    peak = np.abs(full).max()
    fine, coarse = solver.reduce(LO, HI), solver.reduce(LO, HI, rtol=1e-2)
    assert coarse.rank < fine.rank
    e_fine, e_coarse = (np.abs(reading(r, tips) - full).max() / peak for r in (fine, coarse))
    assert e_coarse > 1e-3 > 1e-4 > e_fine


def test_sources_outside_the_region_take_the_full_solve(solver):
    red = solver.reduce(LO, HI)
    tips = random_tips(solver, np.random.default_rng(7), n=40)
    tips[::2, 0, 2] = -0.06                     # emitter + 10 mm below the region's box
    assert (red.contains(tips[:, 0:2]) == (np.arange(len(tips)) % 2 == 1)).all()
    np.testing.assert_allclose(reading(red, tips)[::2], reading(solver, tips)[::2], rtol=1e-12, atol=0)


def test_an_insulator_too(solver):
    body = bem.sphere_body("d", (0.0, 0.0, -0.053 - A), A, DELRIN, panels=720)
    s = bem.BemSolver([body], SW, planes=(0.0, -DEPTH), clearance_ratio=1.0)
    tips = random_tips(s, np.random.default_rng(8), n=100)
    full = reading(s, tips)
    assert np.abs(reading(s.reduce(LO, HI), tips) - full).max() < 1e-4 * np.abs(full).max()


def test_a_bad_region_is_refused(solver):
    with pytest.raises(bem.BemError, match="region"):
        solver.reduce(HI, LO)
    with pytest.raises(bem.BemError, match="rtol"):
        solver.reduce(LO, HI, rtol=2.0)
