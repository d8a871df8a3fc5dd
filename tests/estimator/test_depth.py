"""The target's height in the belief (estimator.depth, twin.images.with_depth_layers)."""

from dataclasses import replace

import numpy as np
import pytest

from electrolocation.estimator.depth import DepthFilter, DepthLayers, layer_offsets_m, layers_of
from electrolocation.estimator.importance import PaperFilter
from electrolocation.estimator.image import ImageError
from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.loop import new_filter
from electrolocation.models.scene import Box

from tests.helpers import make_scene, sphere, synthetic_image

AXIS = np.linspace(-0.06, 0.06, 61)            # 2 mm grid
GX, GY = np.meshgrid(AXIS, AXIS, indexing="ij")
BUMP = 3.0 * np.exp(-(GX ** 2 + GY ** 2) / (2 * 0.015 ** 2))
SCALE_PER_M = 300.0                             # the bump grows by 30 % per mm of height
NOISE_V = 0.05


def bump_at(rel_xy_m, dz_m):
    """The synthetic image's closed form: (1 + 300 dz) times a Gaussian bump."""
    r = np.asarray(rel_xy_m, float)
    return (1.0 + SCALE_PER_M * dz_m) * 3.0 * np.exp(-(r[..., 0] ** 2 + r[..., 1] ** 2) / (2 * 0.015 ** 2))


def bump_image(dz_m=0.0, layers=None):
    return synthetic_image((1.0 + SCALE_PER_M * dz_m) * BUMP, AXIS, sd_v=NOISE_V, rail_v=10.0, depth_layers=layers)


def layered(sd_m=1e-3):
    dz = layer_offsets_m(sd_m)
    return bump_image(layers=DepthLayers(dz, tuple(bump_image(d) for d in dz)))


def test_layer_offsets_span_three_sd_in_sd_steps_of_at_most_a_millimetre():
    assert np.allclose(layer_offsets_m(1e-3), np.arange(-3, 4) * 1e-3)
    assert np.allclose(layer_offsets_m(0.5e-3), np.arange(-3, 4) * 0.5e-3)
    assert np.allclose(layer_offsets_m(2e-3), np.arange(-6, 7) * 1e-3)
    # cut where the target would leave the water or touch the electrodes; the cut is a layer
    assert np.allclose(layer_offsets_m(2e-3, -4.5e-3, 2.5e-3), [-4.5e-3, -4e-3, -3e-3, -2e-3, -1e-3, 0, 1e-3, 2e-3, 2.5e-3])
    assert np.allclose(layer_offsets_m(1e-3, -np.inf, 0.0), np.arange(-3, 1) * 1e-3)
    with pytest.raises(ValueError, match="must be a finite number > 0"):
        layer_offsets_m(0.0)
    with pytest.raises(ValueError, match="hold 0"):
        layer_offsets_m(1e-3, 1e-3, 2e-3)


def test_layers_are_validated():
    im = bump_image()
    with pytest.raises(ImageError, match="hold 0"):
        DepthLayers([1e-3, 2e-3], (im, im))
    with pytest.raises(ImageError, match="one image per height"):
        DepthLayers([0.0, 1e-3], (im,))
    with pytest.raises(ImageError, match="strictly increasing"):
        DepthLayers([0.0, 0.0], (im, im))


def test_blend_is_linear_in_height_between_the_layers():
    """Layers of an image linear in dz: the blend at any height is the closed form's value on
    the grid nodes, and its height slope is the closed form's."""
    im = layered()
    layers = layers_of(im)
    nodes = np.column_stack([GX.ravel(), GY.ravel()])[::37]                 # grid nodes
    dz = np.random.default_rng(0).uniform(-3.5e-3, 3.5e-3, len(nodes))     # beyond the range too
    ave, var, gsq, dave = layers.evaluate(nodes, dz, slope=True)
    clipped = np.clip(dz, -3e-3, 3e-3)
    assert np.allclose(ave, bump_at(nodes, clipped), atol=1e-12)
    assert np.allclose(var, NOISE_V ** 2)
    assert np.allclose(dave, SCALE_PER_M * bump_at(nodes, 0.0), atol=1e-9)
    # the x-y slope's square blends the layers' (a height's own scale squared lies above it)
    g0 = im.gradient_sq(nodes)
    lo = np.floor(clipped / 1e-3 + 1e-9)
    lo = np.clip(lo, -3, 2)
    a = clipped / 1e-3 - lo
    expect = ((1 - a) * (1 + 0.3 * lo) ** 2 + a * (1 + 0.3 * (lo + 1)) ** 2) * g0
    assert np.allclose(gsq, expect, rtol=1e-9, atol=1e-9)


def test_blend_at_the_recorded_height_is_the_image_itself():
    im = layered()
    rel = np.random.default_rng(1).uniform(-0.08, 0.08, (3, 50, 2))        # on and off the grid
    ave, var = layers_of(im).evaluate(rel, np.zeros(50))
    a0, v0 = im.lookup(rel)
    assert np.array_equal(ave, a0) and np.array_equal(var, v0)


def test_controllers_see_each_particle_at_its_height():
    """lookup_relative over (K, M, 2) options: each particle's column is the blend at its height."""
    pf = DepthFilter(layered(), Box(-0.03, 0.03, -0.03, 0.03), np.random.default_rng(2), depth_sd_m=1e-3,
                     n_particles=200)
    opts = np.array([[0.0, 0.0], [0.01, -0.005], [-0.02, 0.01]])
    rel = pf.particles[None, :, :] - opts[:, None, :]
    ave, var = pf.lookup_relative(pf.image, rel)
    for k in range(3):
        a1, _ = layers_of(pf.image).evaluate(rel[k], pf.depth)
        assert np.array_equal(ave[k], a1)
    nodes_like = bump_at(rel, np.clip(pf.depth, -3e-3, 3e-3)[None, :])
    assert np.max(np.abs(ave - nodes_like)) < 0.02             # bilinear on a 2 mm grid


def test_resampling_keeps_the_heights_mean_and_variance():
    """Liu and West's kernel: equal weights, the heights' mean and variance survive resampling."""
    pf = DepthFilter(layered(2e-3), Box(-0.03, 0.03, -0.03, 0.03), np.random.default_rng(3),
                     depth_sd_m=2e-3, n_particles=20000, jitter="adaptive")
    mu0, var0 = pf.depth_moments()
    before = pf.particles.copy()
    pf.resample()
    mu1, var1 = pf.depth_moments()
    assert abs(mu1 - mu0) < 4 * np.sqrt(var0 / pf.n)
    assert abs(var1 / var0 - 1) < 0.05
    assert not np.array_equal(before, pf.particles)



@pytest.mark.parametrize("jitter", ["fixed", "adaptive"])
def test_the_heights_go_with_their_particles(jitter):
    """Heights tied to x before resampling (dz = 0.05 x) stay tied after it: each particle keeps
    its own parent's height, up to the kernels' small shrink and jitter (shuffled: no tie)."""
    pf = DepthFilter(layered(2e-3), Box(-0.03, 0.03, -0.03, 0.03), np.random.default_rng(10),
                     depth_sd_m=2e-3, n_particles=5000, jitter=jitter, jitter_m=1e-4)
    pf.depth = 0.05 * pf.particles[:, 0]
    w = np.exp(-((pf.particles[:, 0] - 0.01) / 0.01) ** 2)
    pf.resample(w / w.sum())
    assert np.corrcoef(pf.particles[:, 0], pf.depth)[0, 1] > 0.95


def test_resampling_many_times_does_not_inflate_the_heights():
    """Without the kernel's shrink every resampling would add h^2 = 1.9 % to the heights'
    variance (1.46x after 20); with it the variance stays, up to the resampling's own noise."""
    pf = DepthFilter(layered(2e-3), Box(-0.03, 0.03, -0.03, 0.03), np.random.default_rng(7),
                     depth_sd_m=2e-3, n_particles=20000)
    _, var0 = pf.depth_moments()
    for _ in range(20):
        pf.resample()
    assert abs(pf.depth_moments()[1] / var0 - 1) < 0.15


def test_the_height_kernel_widens_the_prediction_by_the_closed_form():
    """var with heights spread minus var with the same heights' spread... the kernel term alone:
    (d ave / d dz)^2 h_z^2 with d ave / d dz = 300 bump (the synthetic's closed form) and
    h_z^2 = M^(-2/5) var(dz)."""
    pf = DepthFilter(layered(), Box(-0.03, 0.03, -0.03, 0.03), np.random.default_rng(8), depth_sd_m=1e-3,
                     n_particles=400)
    c = np.array([0.004, -0.002])
    with_kernel = pf.predict(c)[1]
    ave, var, gsq, _ = layers_of(pf.image).evaluate(pf.particles - c, pf.depth, slope=True)
    without = var + gsq * pf.bandwidth_m() ** 2
    h_sq = 400 ** (-0.4) * np.var(pf.depth)
    expect = (SCALE_PER_M * bump_at(pf.particles - c, 0.0)) ** 2 * h_sq
    assert np.allclose(with_kernel - without, expect, rtol=0.05, atol=1e-3 * expect.max())   # bilinear, 2 mm grid
    assert np.max(with_kernel - without) > 1e-4


def test_the_height_estimate_is_the_weighted_mean_before_resampling():
    pf = DepthFilter(layered(), Box(-0.03, 0.03, -0.03, 0.03), np.random.default_rng(9), depth_sd_m=1e-3,
                     n_particles=500)
    pf.update([bump_at(np.array([0.002, 0.0]), 1e-3)], np.zeros(2))
    w = pf.weights
    expect = float(w @ pf.depth)
    assert abs(expect - float(np.mean(pf.depth))) > 1e-5              # the weights matter here
    pf.resample(w)
    assert pf.depth_estimate_m == pytest.approx(expect, rel=1e-12)


def test_the_filter_finds_the_height_and_the_position():
    """Readings from the closed form with the target 1.5 mm high: the belief's height goes there."""
    truth, dz_true = np.array([0.005, -0.003]), 1.5e-3
    rng = np.random.default_rng(4)
    pf = DepthFilter(layered(), Box(-0.03, 0.03, -0.03, 0.03), np.random.default_rng(5), depth_sd_m=1e-3,
                     jitter="adaptive")
    carriages = [np.array([x, y]) for x in (-0.02, -0.01, 0.0, 0.01, 0.02) for y in (-0.015, 0.0, 0.015)]
    for _ in range(3):
        for c in carriages:
            z = bump_at(truth - c, dz_true) + rng.normal(0.0, NOISE_V)
            pf.update([z], c)
            pf.resample()
    assert abs(pf.depth_estimate_m - dz_true) < 0.3e-3
    assert np.linalg.norm(pf.mean() - truth) < 0.5e-3


def test_loop_refuses_the_height_without_layers_and_bad_settings():
    rng = np.random.default_rng(6)
    box = Box(-0.03, 0.03, -0.03, 0.03)
    with pytest.raises(ImageError, match="depth layers"):
        new_filter(bump_image(), box, rng, EstimatorConfig(depth_sd_mm=1))
    with pytest.raises(ValueError, match="depth_sd_m"):
        EstimatorConfig(depth_sd_mm=-1)
    pf = new_filter(layered(), box, rng, EstimatorConfig(depth_sd_mm=1))
    assert isinstance(pf, PaperFilter) and pf.height is not None and pf.state().shape == (pf.n, 3)
    plain = new_filter(layered(), box, rng, EstimatorConfig())
    assert isinstance(plain, PaperFilter) and plain.height is None and plain.state().shape == (plain.n, 2)


def test_model_layers_match_the_moved_scenes_model_image():
    """A model image's layer at dz is the model image of the scene with the target dz higher
    (where neither saturates), computed the second way: directly from the moved scene."""
    from electrolocation.twin.images import model_image, with_depth_layers
    from electrolocation.twin.realism import placed
    scene = make_scene(sphere(z=-64.0, d=20.0, material="304"), gain=2e5)
    im = with_depth_layers(model_image(scene), 1e-3)
    layers = layers_of(im)
    assert np.allclose(layers.dz_m, np.arange(-3, 4) * 1e-3)
    rail = scene.amplifier.rail_v
    assert 0.05 < np.mean(np.abs(im.ave_v) >= rail) < 0.5          # a saturated lobe, and the rest
    for k, d in enumerate(layers.dz_m):
        direct = model_image(placed(scene, (0.0, 0.0, d)))
        # every cell, the saturated ones too (a lower target leaves the rail)
        assert np.allclose(layers.images[k].ave_v, direct.ave_v, rtol=1e-9, atol=1e-12)
        # off the grid, the moved scene's model
        far = np.array([[0.09, 0.0]])
        assert np.allclose(layers.images[k].lookup(far)[0], direct.lookup(far)[0], rtol=1e-9, atol=1e-15)
    # higher is closer to the sensors: a larger image
    assert np.abs(layers.images[-1].ave_v).sum() > np.abs(layers.images[0].ave_v).sum()


def test_layers_stop_where_the_target_would_touch_the_electrodes():
    """Table I's targets sit 3 mm under the tips: at a 2 mm sd the highest layer is +3 mm with Eq. 1,
    and 1 % of the radius less with the exact series (the gap its tolerance needs, 0.19 mm)."""
    from dataclasses import replace

    from electrolocation.models.scene import load_scene, series_min_gap_m
    from electrolocation.twin.images import height_range_m, model_image, with_depth_layers
    exact = load_scene("large-delrin-fresh")
    gap = series_min_gap_m(exact.target.radius_m)
    assert gap == pytest.approx(exact.target.radius_m * 0.0102, rel=0.01)
    for scene, top in ((exact.with_field("dipole"), 3e-3), (exact, 3e-3 - gap)):
        lo, hi = height_range_m(scene)
        assert hi == pytest.approx(top, abs=1e-6) and lo < -0.05
        dz = layers_of(with_depth_layers(model_image(scene), 2e-3)).dz_m
        assert dz[-1] == pytest.approx(top, abs=1e-6) and dz[0] == pytest.approx(-6e-3)
        assert np.allclose(np.diff(dz[:-1]), 1e-3, atol=1e-9)


def test_layers_refuse_a_column_target():
    from electrolocation.twin.images import model_image, with_depth_layers
    from tests.helpers import cylinder
    scene = make_scene(cylinder(d=20.0, material="304"), gain=2e4)
    with pytest.raises(ValueError, match="vertical cylinder"):
        with_depth_layers(model_image(scene), 1e-3)


def _steps(image, carriages):
    from electrolocation.estimator import crb
    return [crb.Step(image, np.asarray(c, float), 1) for c in carriages]


def test_bound_with_the_height_is_the_known_heights_when_the_image_ignores_it():
    """Layers that do not change with height: the 3 x 3 information is block diagonal, and the
    x-y bound is crb.bound_at's to rounding."""
    from electrolocation.estimator import crb
    from electrolocation.estimator.depth import bound_with_height, information_with_height
    flat = bump_image(layers=DepthLayers(layer_offsets_m(1e-3), tuple(bump_image() for _ in range(7))))
    steps = _steps(flat, [(-0.01, 0.0), (0.0, 0.012), (0.008, -0.004), (0.02, 0.02)])
    box = Box(-0.03, 0.03, -0.03, 0.03)
    truth = np.array([0.004, 0.001])
    j = information_with_height(steps, truth, 1e-3)
    assert np.allclose(j[2, :2], 0.0) and j[2, 2] == pytest.approx(1e6)
    assert bound_with_height(steps, box, truth, 1e-3) == pytest.approx(crb.bound_at(steps, box, truth), rel=1e-9)


def test_bound_with_the_height_is_never_below_the_known_heights_and_tends_to_it():
    """An unknown nuisance cannot lower the bound; as its prior sd shrinks the bound goes back to
    the known height's (the layers are linear in dz, so the slopes do not depend on the sd)."""
    from electrolocation.estimator import crb
    from electrolocation.estimator.depth import bound_with_height
    im = layered()
    steps = _steps(im, [(-0.01, 0.0), (0.0, 0.012), (0.008, -0.004), (0.02, 0.02), (-0.015, -0.01)])
    box = Box(-0.03, 0.03, -0.03, 0.03)
    truth = np.array([0.004, 0.001])
    known = crb.bound_at(steps, box, truth)
    wide = bound_with_height(steps, box, truth, 1e-3)
    assert wide > 1.01 * known                     # the scale trades against position a little here
    assert bound_with_height(steps, box, truth, 1e-7) == pytest.approx(known, rel=1e-3)
    # the 3 x 3 inverse by hand, from the closed form's slopes
    g = []
    for c in np.array([st.carriage_xy_m for st in steps]):
        r = truth - c
        f = bump_at(r, 0.0)
        g.append([-r[0] / 0.015 ** 2 * f, -r[1] / 0.015 ** 2 * f, SCALE_PER_M * f])
    g = np.array(g)
    j = g.T @ g / NOISE_V ** 2 + np.diag([12 / 0.06 ** 2, 12 / 0.06 ** 2, 1e6])
    inv = np.linalg.inv(j)
    assert wide == pytest.approx(np.sqrt(inv[0, 0] + inv[1, 1]), rel=0.03)   # bilinear slopes, 2 mm grid


def test_the_bound_uses_the_central_height_slope_on_a_layer():
    """Layers quadratic in dz, (1 + c dz + q dz^2) bump: at dz = 0 the height slope is c bump
    exactly by the central difference; the blend's one-sided chord would give (c + q sd) bump."""
    from electrolocation.estimator.depth import information_with_height
    c, q = 300.0, 4e4
    dz = layer_offsets_m(1e-3)
    ims = tuple(synthetic_image((1 + c * d + q * d * d) * BUMP, AXIS, sd_v=NOISE_V, rail_v=10.0) for d in dz)
    im = replace(ims[3], depth_layers=DepthLayers(dz, ims))
    truth, car = np.array([0.004, 0.0]), np.array([0.0, 0.0])
    j = information_with_height(_steps(im, [car]), truth, 1e-3)
    f = bump_at(truth - car, 0.0)
    assert j[2, 2] - 1e6 == pytest.approx((c * f) ** 2 / NOISE_V ** 2, rel=1e-3)


def test_the_information_between_layers_is_the_closed_forms():
    """Between two layers of the linear synthetic (dz = 0.5 mm) the 3 x 3 information is the
    closed form's: slopes ((1 + c dz) d bump/dx, (1 + c dz) d bump/dy, c bump) over the noise."""
    from electrolocation.estimator.depth import information_with_height
    im = layered()
    cars = [np.array([-0.01, 0.0]), np.array([0.0, 0.012]), np.array([0.008, -0.004])]
    truth, d = np.array([0.004, 0.001]), 0.5e-3
    j = information_with_height(_steps(im, cars), truth, 1e-3, dz_m=d)
    g = []
    for c in cars:
        r = truth - c
        f = bump_at(r, 0.0)
        g.append([-(1 + SCALE_PER_M * d) * r[0] / 0.015 ** 2 * f, -(1 + SCALE_PER_M * d) * r[1] / 0.015 ** 2 * f,
                  SCALE_PER_M * f])
    g = np.array(g)
    expect = g.T @ g / NOISE_V ** 2 + np.diag([0.0, 0.0, 1e6])
    assert np.allclose(j, expect, rtol=0.03, atol=1e-3 * np.abs(expect).max())
