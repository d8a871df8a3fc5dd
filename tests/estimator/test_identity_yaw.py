"""An elongated target's yaw in the belief (estimator/identity.py: YawLayers, YawIdentity; a scene's
[identify] yaw = true), each check against a second method: the trigonometric interpolant against
trigonometric polynomials it must hold exactly; the circular moments against a wrapped sample
across the half-turn's seam; the resample-move cloud against a grid posterior over (x, y, yaw) by
quadrature of a closed-form two-lobe family that turns with the yaw; readings that say nothing
keep the uniform yaw; Liu and West's circular kernel keeps the circular mean and sd; the yaw's
bound against a hand-summed information; the stop rule's yaw sd; the identity's JSON."""

import numpy as np
import pytest

from electrolocation.estimator.identity import decided, identity_json, information
from electrolocation.estimator.identity_yaw import (YawIdentity, YawLayers, circular_moments, make_identity,
                                                     wrap_half_turn, yaw_basis, yaw_coefficients)
from electrolocation.estimator.image import ElectricImage, ImageError
from electrolocation.estimator.particles import make_filter
from electrolocation.models.scene import Box

NOISE_V = 0.15
BOX = Box(-0.02, 0.02, -0.02, 0.02)
NODES = 13


def family(x, y, yaw):
    """A closed form that turns with the yaw (a two-fold object): two lobes along the long axis
    at +-8 mm of amplitude 3 V, and a broad isotropic term, seen from a fixed sensor frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    xb, yb = c * x + s * y, -s * x + c * y                  # body frame (the long axis along xb)
    lobes = np.exp(-((np.abs(xb) - 0.008) ** 2 + yb ** 2) / 0.005 ** 2)
    return 3.0 * lobes + 0.5 * np.exp(-(x ** 2 + y ** 2) / 0.02 ** 2)


def synthetic(cell_m=5e-4, hw=0.06, nodes=41):
    """YawLayers of :func:`family` on a fine grid from ``nodes`` yaw nodes (41: the family's yaw
    harmonics above 20 are below 1e-9 of its peak), off the grid the closed form itself."""
    ax = np.arange(-hw, hw + 1e-12, cell_m)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    psi = np.arange(nodes) * np.pi / nodes
    vals = np.stack([family(gx, gy, p) for p in psi])
    lay = YawLayers(x_m=ax, y_m=ax.copy(), coef=yaw_coefficients(vals), noise_var=NOISE_V ** 2, rail_v=100.0,
                    cls="conductor", contrast=1.0, diameter_m=0.012, aspect=2.5,
                    off_grid_model=lambda p, u: family(p[:, 0], p[:, 1], u))
    base = ElectricImage(x_m=ax, y_m=ax.copy(), ave_v=vals[0], var_v=np.full(gx.shape, NOISE_V ** 2), rail_v=100.0)
    from dataclasses import replace
    return replace(base, property_layers=lay)


@pytest.fixture(scope="module")
def image():
    return synthetic()


def test_the_interpolant_holds_a_trigonometric_polynomial_exactly():
    rng = np.random.default_rng(0)
    h = (NODES - 1) // 2
    a = rng.normal(size=(2 * h + 1, 3))                 # three "pixels"
    psi_nodes = np.arange(NODES) * np.pi / NODES

    def poly(u):                                       # sum a0 + a_h cos 2hu + b_h sin 2hu, written out
        u = np.asarray(u, float)
        out = a[0][None, :] + 0 * u[:, None]
        for k in range(1, h + 1):
            out = out + a[2 * k - 1][None, :] * np.cos(2 * k * u)[:, None] + a[2 * k][None, :] * np.sin(2 * k * u)[:, None]
        return out

    coef = yaw_coefficients(poly(psi_nodes))
    assert np.allclose(coef, a, atol=1e-12)
    u = rng.uniform(-4, 4, 50)
    assert np.allclose(yaw_basis(u, h).T @ coef, poly(u), atol=1e-12)
    with pytest.raises(ImageError, match="odd number"):
        yaw_coefficients(poly(np.arange(12) * np.pi / 12))


def test_the_basis_derivative_is_the_central_difference():
    u = np.linspace(0, 3, 7)
    d = yaw_basis(u, 4, derivative=True)
    fd = (yaw_basis(u + 1e-6, 4) - yaw_basis(u - 1e-6, 4)) / 2e-6
    assert np.allclose(d, fd, atol=1e-6)


def test_circular_moments_across_the_seam():
    rng = np.random.default_rng(1)
    mu, sd = np.radians(178.0), np.radians(3.0)
    u = np.mod(mu + sd * rng.standard_normal(20000), np.pi)     # straddles 0 / 180
    m, v = circular_moments(u, np.ones(len(u)))
    assert abs(wrap_half_turn(m - mu)) < np.radians(0.1)
    assert abs(np.sqrt(v) / sd - 1) < 0.03
    # uniform yaws: no mean direction, the resultant ~0 and the sd large
    m, v = circular_moments(rng.uniform(0, np.pi, 20000), np.ones(20000))
    assert np.sqrt(v) > np.radians(60)


def test_a_reading_is_the_same_at_yaw_and_yaw_plus_a_half_turn(image):
    lay = image.property_layers
    rel = np.random.default_rng(2).uniform(-0.05, 0.05, (200, 2))
    u = np.random.default_rng(3).uniform(0, np.pi, 200)
    a0, _ = lay.evaluate(rel, u, 0)
    a1, _ = lay.evaluate(rel, u + np.pi, 0)
    assert np.allclose(a0, a1, atol=1e-12)
    # the interpolant between nodes is the family itself (to its bilinear cells)
    assert np.abs(a0 - family(rel[:, 0], rel[:, 1], u)).max() < 0.02 * 3.0


CARRIAGES = [np.array(c) for c in ([-0.008, 0.0], [0.0, 0.006], [0.01, -0.004], [0.002, -0.008],
                                   [-0.004, 0.003], [0.006, 0.002], [0.0, 0.0], [-0.01, -0.006])]
TRUTH = np.array([0.0021, -0.0013])
TRUTH_YAW = np.radians(171.0)      # near the seam: the cloud's yaws straddle 0 / 180


def readings(rng):
    return [(cc, float(family(*(TRUTH - cc), TRUTH_YAW) + NOISE_V * rng.standard_normal())) for cc in CARRIAGES]


def grid_posterior(rs):
    """The posterior by quadrature of the closed form: x, y on a 0.1 mm grid over +/-2 mm about the
    truth, the yaw on 360 nodes over its period; the prior uniform. The x, y means and sd, and the
    yaw's circular mean and sd (the doubled angle's)."""
    xs = TRUTH[0] + np.arange(-0.002, 0.002 + 1e-12, 1e-4)
    ys = TRUTH[1] + np.arange(-0.002, 0.002 + 1e-12, 1e-4)
    us = np.arange(360) * np.pi / 360
    gx, gy, gu = np.meshgrid(xs, ys, us, indexing="ij")
    ll = np.zeros(gx.shape)
    for cc, z in rs:
        ll += -0.5 * ((z - family(gx - cc[0], gy - cc[1], gu)) / NOISE_V) ** 2
    w = np.exp(ll - ll.max())
    w /= w.sum()
    out = {}
    for name, g in (("x", gx), ("y", gy)):
        mu = float((w * g).sum())
        out[name] = (mu, float(np.sqrt((w * (g - mu) ** 2).sum())))
    m, v = circular_moments(gu.ravel(), w.ravel())
    out["yaw"] = (m, float(np.sqrt(v)))
    return out


def moved_cloud(image, rs, seed=0, n=4000):
    pf = make_filter(image, BOX, np.random.default_rng(seed), kind="move", identify=True, n_particles=n)
    assert isinstance(pf.identity, YawIdentity)
    for cc, z in rs:
        pf.update([z], cc)
        pf.resample()
    return pf


def test_the_moved_cloud_is_the_grid_posterior_over_position_and_yaw(image):
    rs = readings(np.random.default_rng(4))
    want = grid_posterior(rs)
    pf = moved_cloud(image, rs)
    w = pf.weights
    for name, vals in (("x", pf.particles[:, 0]), ("y", pf.particles[:, 1])):
        mu_w, sd_w = want[name]
        mu = float(w @ vals)
        sd = float(np.sqrt(w @ (vals - mu) ** 2))
        assert abs(mu - mu_w) < 0.25 * sd_w, (name, mu, mu_w, sd_w)
        assert abs(sd / sd_w - 1) < 0.25, (name, sd, sd_w)
    s = pf.identity_summary()
    mu_w, sd_w = want["yaw"]
    assert abs(wrap_half_turn(s["yaw_rad"] - mu_w)) < 0.25 * sd_w, (np.degrees(s["yaw_rad"]), np.degrees(mu_w))
    assert abs(s["yaw_sd_rad"] / sd_w - 1) < 0.25, (np.degrees(s["yaw_sd_rad"]), np.degrees(sd_w))
    # and the posterior itself is near the truth: within 3 of its sd, the sd a few degrees
    assert abs(wrap_half_turn(mu_w - TRUTH_YAW)) < 3 * sd_w and sd_w < np.radians(5)


def test_the_importance_filter_finds_the_yaw_too(image):
    rs = readings(np.random.default_rng(5))
    want = grid_posterior(rs)
    pf = make_filter(image, BOX, np.random.default_rng(6), kind="adaptive", identify=True, n_particles=20000)
    for cc, z in rs:
        pf.update([z], cc)
        pf.resample()
    s = pf.identity_summary()
    assert abs(wrap_half_turn(s["yaw_rad"] - want["yaw"][0])) < max(0.5 * want["yaw"][1], np.radians(1.0))


def test_readings_that_say_nothing_keep_the_uniform_yaw(image):
    pf = make_filter(image, BOX, np.random.default_rng(7), kind="move", identify=True, n_particles=4000)
    for _ in range(4):
        pf.update([0.0], np.array([0.2, 0.2]))        # 200 mm away: every particle predicts 0 V
        pf.resample()
    u = np.mod(pf.log_d, np.pi)
    # uniform on the half-turn: the doubled angle's resultant ~ 1/sqrt(n), each quarter holds a quarter
    assert abs(np.mean(np.exp(2j * u))) < 0.05
    counts = np.histogram(u, bins=4, range=(0, np.pi))[0] / len(u)
    assert np.all(np.abs(counts - 0.25) < 0.03)


def test_the_circular_kernel_keeps_the_mean_and_sd(image):
    ident = make_identity(image)
    rng = np.random.default_rng(8)
    n = 20000
    mu, sd = np.radians(2.0), np.radians(4.0)           # across the seam
    u = np.mod(mu + sd * rng.standard_normal(n), np.pi)
    w = np.ones(n) / n
    moments = ident.class_moments(u, np.zeros(n, np.int64), w)
    out = ident.resample(rng, u, np.zeros(n, np.int64), moments)
    m2, v2 = circular_moments(out, w)
    assert abs(wrap_half_turn(m2 - mu)) < np.radians(0.1)
    assert abs(np.sqrt(v2) / sd - 1) < 0.03
    assert np.all((out >= 0) & (out < np.pi))


def test_the_information_about_the_yaw_is_the_hand_summed_one(image):
    from electrolocation.estimator.crb import Step
    lay = image.property_layers
    steps = [Step(image, cc, 3) for cc in CARRIAGES[:4]]
    j = information(steps, TRUTH, float(TRUTH_YAW), 0, lay.range)
    want = np.zeros((3, 3))
    want[2, 2] = 12.0 / np.pi ** 2
    h, hu = 1e-5, 1e-5
    for cc in CARRIAGES[:4]:
        x, y = TRUTH - cc
        g = np.array([(family(x + h, y, TRUTH_YAW) - family(x - h, y, TRUTH_YAW)) / (2 * h),
                      (family(x, y + h, TRUTH_YAW) - family(x, y - h, TRUTH_YAW)) / (2 * h),
                      (family(x, y, TRUTH_YAW + hu) - family(x, y, TRUTH_YAW - hu)) / (2 * hu)])
        want += 3 / NOISE_V ** 2 * np.outer(g, g)
    # the layers' slopes are their bilinear cells' (0.5 mm): each entry within 10 % of its scale
    # sqrt(J_ii J_jj), the yaw's own within 5 %
    scale = np.sqrt(np.outer(np.diag(want), np.diag(want)))
    assert np.all(np.abs(j - want) <= 0.1 * scale), (j, want)
    assert abs(j[2, 2] / want[2, 2] - 1) < 0.05


def test_the_stop_needs_the_yaw_decided_and_the_json_reports_it(image):
    ident = make_identity(image)
    n = 1000
    rng = np.random.default_rng(9)
    tight = np.mod(np.radians(40.0) + np.radians(1.0) * rng.standard_normal(n), np.pi)
    loose = np.mod(np.radians(40.0) + np.radians(6.0) * rng.standard_normal(n), np.pi)
    cls = np.zeros(n, np.int64)
    w = np.ones(n)
    s_tight, s_loose = ident.summary(tight, cls, w), ident.summary(loose, cls, w)
    assert decided(s_tight, 0.99, 0.02, np.radians(2.0))
    assert not decided(s_loose, 0.99, 0.02, np.radians(2.0))
    assert decided(s_loose, 0.99, 0.02)               # no yaw key given: the yaw does not hold the stop
    js = identity_json(s_tight)
    assert abs(js["yaw_deg"] - 40.0) < 0.3 and abs(js["yaw_sd_deg"] - 1.0) < 0.15
    assert js["aspect"] == 2.5 and js["diameter_mm"] == 12.0 and js["diameter_sd_mm"] == 0.0
    assert js["known"] == ["class", "diameter", "aspect"]


def test_the_yaw_and_the_targets_height_do_not_combine_yet(capsys):
    """A yaw = true scene: the precise profile's target height (depth_sd_mm = 1) is left off with a
    note, since yaw layers are of the one height; the same height set by hand is refused in one line
    naming the scene file, before any image is built."""
    from electrolocation.lab.profiles import Settings, load_profile
    from electrolocation.models.scene import load_scene
    from tests.helpers import cli

    scene = load_scene("unknown-capsule-steel-fresh")
    config, controllers, _ = load_profile("precise")
    assert config.depth_sd_mm > 0
    softened = Settings(config, controllers, "precise", frozenset()).soften([scene], "locate")
    assert softened.config.depth_sd_mm == 0
    note = capsys.readouterr().err
    assert "unknown-capsule-steel-fresh" in note and "yaw" in note and "height" in note
    kept = Settings(config, controllers, "precise", frozenset({"depth_sd_mm"})).soften([scene], "locate")
    assert kept.config.depth_sd_mm == config.depth_sd_mm

    code, out, err = cli(capsys, "locate", "unknown-capsule-steel-fresh", "--profile", "precise",
                         "--set", "depth_sd_mm=1")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1, err
    assert str(scene.source) in lines[0] and "yaw = true" in lines[0] and "depth_sd_mm=1" in lines[0]
