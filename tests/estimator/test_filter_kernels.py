"""The compiled filter step (estimator.filter_kernels, ParticleFilter(compiled=True)) against the numpy
filter, its reference: the update to 1e-12 on mixed inputs, the resampling to the index for the same
draws, and seeded trials that take the same steps on both paths in the same run."""

import numpy as np
import pytest
from scipy.special import log_ndtr as scipy_log_ndtr

from electrolocation.estimator import filter_kernels
from electrolocation.estimator.importance import PaperFilter
from electrolocation.estimator.move import MoveFilter
from electrolocation.estimator.particles import ParticleFilter
from tests.estimator.test_particles import BOX, _numpy_update, _ramp_image


def test_log_ndtr_is_scipys():
    x = np.concatenate([np.linspace(-60, 40, 4001), [-20.0, -20.000001, -19.999999, 0.0, -0.0, 5.0, 1e-300, -1e3,
                                                    1e3, 38.5, -38.5]])
    got = np.array([filter_kernels.log_ndtr(v) for v in x])
    want = scipy_log_ndtr(x)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-300)
    assert filter_kernels.log_ndtr(-np.inf) == -np.inf and filter_kernels.log_ndtr(np.inf) == 0.0
    assert np.isnan(filter_kernels.log_ndtr(np.nan))


def _close_log_w(got, want):
    """Log-weights equal to 1e-12 where finite, and -inf at the same places."""
    fin = np.isfinite(want)
    np.testing.assert_array_equal(np.isfinite(got), fin)
    np.testing.assert_allclose(got[fin], want[fin], rtol=1e-12, atol=1e-12)


CASES = ["plain", "three readings", "tempered", "depleting", "rail", "low rail", "nan", "off the grid", "model image",
         "uniform weights"]


@pytest.mark.parametrize("case", CASES)
def test_the_compiled_update_is_the_numpy_update_to_1e_12(case):
    """The numpy form of tests/estimator/test_particles.py (kernel smoothing, misfit tempering, censored
    readings at both rails, NaN readings, the depletion guard, off-grid particles on the baseline policy
    and on the field model) against the compiled update, on uneven weights."""
    if case == "model image":
        from electrolocation.models.scene import load_scene
        from electrolocation.twin.images import model_image
        im = model_image(load_scene("large-steel-fresh"))
    else:
        im = _ramp_image()
    pf = ParticleFilter(im, BOX, np.random.default_rng(21), n_particles=1500, compiled=True)
    if case != "uniform weights":
        pf.log_w = np.log(np.random.default_rng(22).dirichlet(np.ones(pf.n)))
    readings = {"plain": [1.7], "three readings": [1.7, 2.1, 0.9], "tempered": [9.9], "depleting": [1.234] * 400,
                "rail": [10.0, 3.0], "low rail": [-10.0, -10.0], "nan": [np.nan, 2.0], "off the grid": [0.5],
                "model image": [1.1], "uniform weights": [-2.5]}[case]
    carriage = np.array([0.1, -0.02]) if case in ("off the grid", "model image") else np.array([0.004, -0.0])
    if case == "tempered":
        pf.particles[:, 0] = np.linspace(-0.01, 0.0, pf.n)
    ref_lw, ref_temper, ref_mx = _numpy_update(pf, readings, carriage)
    info = pf.update(readings, carriage)
    assert pf.is_compiled()
    _close_log_w(pf.log_w, ref_lw)
    assert info.temper == pytest.approx(ref_temper, rel=1e-12)
    assert info.max_loglik == pytest.approx(ref_mx, rel=1e-12, abs=1e-12)
    assert info.ess == pytest.approx(1.0 / np.sum(np.exp(ref_lw) ** 2), rel=1e-11)
    if case == "depleting":
        assert info.temper > 1 and info.ess == pytest.approx(0.02 * pf.n, rel=0.02)      # the guard acted
    w, mean, cov = pf.moments()
    wr = np.exp(ref_lw)
    d = pf.particles - wr @ pf.particles
    np.testing.assert_allclose(w, wr, rtol=1e-11, atol=1e-300)
    np.testing.assert_allclose(mean, wr @ pf.particles, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(cov, (d * wr[:, None]).T @ d, rtol=1e-11, atol=1e-18)


def test_the_paper_filter_and_a_lost_cloud_match_too():
    """No smoothing, tempering or guard (the paper's update), and a reading every particle calls
    impossible (every weight underflows: the uniform fallback) on both paths."""
    im = _ramp_image(sd=0.001)
    for readings in ([1.234], [9.0]):
        ref = ParticleFilter(im, BOX, np.random.default_rng(3), n_particles=800, smooth=False, temper_sigma=None,
                             ess_min_frac=0.0)
        com = ParticleFilter(im, BOX, np.random.default_rng(3), n_particles=800, smooth=False, temper_sigma=None,
                             ess_min_frac=0.0, compiled=True)
        if readings == [9.0]:
            for pf in (ref, com):
                pf.particles[:, 0] = -0.05          # predicting -10 V, 19,000 sd from the reading
        a, b = ref.update(readings, np.zeros(2)), com.update(readings, np.zeros(2))
        assert (a.uniform_fallback, a.temper) == (b.uniform_fallback, b.temper)
        _close_log_w(com.log_w, ref.log_w)
        assert ref.n_fallback == com.n_fallback


@pytest.mark.parametrize("resampler", ["multinomial", "systematic"])
@pytest.mark.parametrize("weights", ["dirichlet", "one", "zeros and ties"])
def test_the_compiled_resampling_takes_the_numpy_indices_for_the_same_draws(resampler, weights):
    """The same generator draws give the same resampled particles, bit for bit: the cumulative weight
    is numpy's (a sequential sum), the search is searchsorted's count."""
    m = 997
    w = {"dirichlet": np.random.default_rng(1).dirichlet(np.ones(m) * 0.3),
         "one": np.eye(m)[417],
         "zeros and ties": np.repeat([0.0, 2.0, 0.0, 1.0], [300, 200, 297, 200])}[weights]
    w = w / w.sum()
    out = []
    for compiled in (False, True):
        pf = ParticleFilter(_ramp_image(), BOX, np.random.default_rng(5), n_particles=m, resampler=resampler,
                            compiled=compiled)
        with np.errstate(divide="ignore"):
            pf.log_w = np.log(w)
        pf.resample(w)
        out.append((pf.particles, pf.log_w, pf.rng.random()))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])
    assert out[0][2] == out[1][2]                   # the same draws were taken


@pytest.mark.parametrize("bits", [np.random.PCG64, np.random.MT19937, np.random.Philox, np.random.SFC64])
@pytest.mark.parametrize("resampler", ["multinomial", "systematic"])
@pytest.mark.parametrize("jitter_m", [1e-3, 0.0])
def test_the_compiled_draws_are_numpys_from_the_same_generator(bits, resampler, jitter_m):
    """draw_resampling draws from the Generator inside compiled code: the numbers of the numpy form's
    Belief.uniforms and PaperFilter.jitter_draws on a twin generator, bit for bit, and the generator
    left in the same state (its next draws are the same)."""
    m = 1001
    ref = PaperFilter(_ramp_image(), BOX, np.random.Generator(bits(11)), n_particles=m, resampler=resampler,
                      jitter_m=jitter_m)
    rng = np.random.Generator(bits(11))
    BOX.sample(rng, m)                               # the filter's prior draw, on the twin
    u_ref, noise_ref = ref.uniforms(), ref.jitter_draws()
    u, noise = np.empty(m), np.full((m, 2), np.nan)
    filter_kernels.draw_resampling(rng, resampler == "systematic", jitter_m, u, noise)
    np.testing.assert_array_equal(u, u_ref)
    np.testing.assert_array_equal(noise, noise_ref)
    for draw in ("normal", "random", "integers"):     # the same state: the next draws of every kind agree
        args = (0, 2 ** 40, 7) if draw == "integers" else (7,)
        np.testing.assert_array_equal(getattr(rng, draw)(*args), getattr(ref.rng, draw)(*args))


@pytest.mark.parametrize("kind", ["table", "baseline", "model", "uneven"])
def test_the_compiled_lookup_is_the_images_lookup_bit_for_bit(kind):
    """filter_kernels.lookup_sq (one pass over every episode's particles) against the image's own
    lookup_gradient_sq of each episode's relative positions: on the grid, off it (the baseline, the
    table), beyond the table (the model), at NaN; the cases it does not cover go to the image itself."""
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    im = model_image(load_scene("large-delrin-fresh"))
    im = {"table": im.with_off_grid_table((-0.09, 0.09, -0.09, 0.09), 2e-3), "baseline": im.with_policy(off_grid="baseline"),
          "model": im, "uneven": im.with_policy(off_grid="baseline")}[kind]
    if kind == "uneven":
        from dataclasses import replace
        x = im.x_m.copy()
        x[1:-1] += np.linspace(-1e-4, 1e-4, len(x) - 2)
        im = replace(im, x_m=x)
    rng = np.random.default_rng(2)
    particles = rng.uniform(-0.06, 0.06, (3, 400, 2))
    particles[0, 5] = (np.nan, 0.0)
    carriages = np.array([[0.0, 0.0], [0.055, -0.05], [-0.06, 0.06]])      # the last sees points beyond the table
    got = filter_kernels.lookup_sq(im, particles, carriages)
    for e in range(3):
        want = im.lookup_gradient_sq(particles[e] - carriages[e])
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g[e], w)


@pytest.fixture
def compiled_calls(monkeypatch):
    """How often each compiled path ran (the paper filter's update, resample-move's likelihood of the
    readings): a trial given compiled=True that ran the numpy filter throughout would otherwise agree
    with it trivially."""
    calls = {"update": 0, "move": 0}
    for cls, name, key in ((PaperFilter, "_update_compiled", "update"), (MoveFilter, "_loglik_parts_compiled", "move")):
        original = getattr(cls, name)

        def counted(self, *a, _original=original, _key=key, **kw):
            calls[_key] += 1
            return _original(self, *a, **kw)
        monkeypatch.setattr(cls, name, counted)
    return calls


def _trial(controller, seed, compiled, scene_name="large-delrin-fresh"):
    from electrolocation.estimator.controllers import make_controller
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.estimator.loop import localise
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    from electrolocation.twin.model_backend import ModelBackend
    scene = load_scene(scene_name)
    rng = np.random.default_rng(seed)
    b = ModelBackend(scene, np.random.default_rng(1000 + seed), start_xy_m=scene.start_box.sample(rng, 1)[0])
    return localise(b, model_image(scene), scene.prior_box, make_controller(controller), rng,
                    config=EstimatorConfig(compiled=compiled), truth_xy_m=b.truth_xy_m)


@pytest.mark.parametrize("controller", ["random-walk", "min-variance"])
def test_seeded_trials_take_the_same_steps_on_both_paths(controller, compiled_calls):
    """The compiled filter in a whole trial, against the numpy filter in the same run: the same
    readings, path and stop, the estimate and spread to rounding."""
    for seed in range(3):
        a = _trial(controller, seed, False)
        assert compiled_calls["update"] == 0
        b = _trial(controller, seed, True)
        assert compiled_calls["update"] == b.steps          # every update of the second trial was compiled
        compiled_calls["update"] = 0
        assert (a.steps, a.stopped, a.success) == (b.steps, b.stopped, b.success)
        np.testing.assert_array_equal(a.path_m, b.path_m)
        assert [list(r) for r in a.readings_v] == [list(r) for r in b.readings_v]
        np.testing.assert_allclose(b.estimate_m, a.estimate_m, rtol=0, atol=1e-13)
        assert b.spread_m == pytest.approx(a.spread_m, rel=1e-10)
        assert b.meta["crb_mm"] == a.meta["crb_mm"]


def test_compiled_is_used_only_where_it_is_the_filter():
    """Adaptive jitter, resample-move and clutter keep the numpy form (the compiled loops are the
    fixed-jitter filter's)."""
    im = _ramp_image()
    assert ParticleFilter(im, BOX, np.random.default_rng(0), compiled=True).is_compiled()
    for kw in ({"jitter": "adaptive"}, {"jitter": "move"}):
        assert not ParticleFilter(im, BOX, np.random.default_rng(0), compiled=True, **kw).is_compiled()


def test_resample_moves_on_the_compiled_likelihood_are_the_numpy_moves():
    """Resample-move with compiled=True: the likelihood of every reading at the proposals by one lookup
    and a compiled sum (the numpy form's terms in its order). Three updates from the same seed: the
    same tempering stages, acceptances and moved particles to rounding, the evidence to 1e-12."""
    im = _ramp_image(sd=0.05)
    out = []
    for compiled in (False, True):
        pf = ParticleFilter(im, BOX, np.random.default_rng(12), n_particles=600, jitter="move", compiled=compiled)
        for z, c in (([1.5], (0.0, 0.0)), ([10.0], (-0.02, 0.01)), ([0.7, 0.9], (0.003, -0.004))):
            pf.update(z, np.array(c))
            pf.resample()
        assert pf.move_compiled() == compiled
        out.append(pf)
    a, b = out
    assert (a.n_stages, a.n_restarts) == (b.n_stages, b.n_restarts) and a.n_stages > 0
    assert a.move_acceptance == b.move_acceptance
    np.testing.assert_allclose(b.particles, a.particles, rtol=0, atol=1e-13)     # metres: 1e-12 of the box
    assert b.log_evidence == pytest.approx(a.log_evidence, rel=1e-12)
    np.testing.assert_allclose(b._prev_ll, a._prev_ll, rtol=1e-12)
    np.testing.assert_allclose(b._last_ll, a._last_ll, rtol=1e-12)


def test_a_precise_trial_takes_the_same_steps_on_both_paths(compiled_calls):
    """The precise profile's filter (resample-move, the unimodal stop) in a seeded trial on a model
    image: the compiled likelihood of the moves against the numpy one, in the same run."""
    from electrolocation.estimator.controllers import make_controller
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.estimator.loop import localise
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    from electrolocation.twin.model_backend import ModelBackend
    scene = load_scene("small-steel-fresh")
    image = model_image(scene)
    res, moves = [], []
    for compiled in (False, True):
        rng = np.random.default_rng(4)
        b = ModelBackend(scene, np.random.default_rng(44), start_xy_m=scene.start_box.sample(rng, 1)[0])
        cfg = EstimatorConfig(jitter="move", stop_rule="unimodal", stop_spread_mm=0.35, n_particles=1000,
                         compiled=compiled)
        res.append(localise(b, image, scene.prior_box, make_controller("info-gain"), rng, config=cfg,
                            truth_xy_m=b.truth_xy_m))
        moves.append(compiled_calls["move"])
    assert moves[0] == 0 and moves[1] > 0                 # the second trial's moves ran the compiled likelihood
    a, b = res
    assert (a.steps, a.stopped) == (b.steps, b.stopped)
    np.testing.assert_array_equal(a.path_m, b.path_m)
    np.testing.assert_allclose(b.estimate_m, a.estimate_m, rtol=0, atol=1e-12)
