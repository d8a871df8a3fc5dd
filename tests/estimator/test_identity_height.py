"""The target's height and its properties in one belief (estimator/identity.py's layers over (log d,
height) per class, estimator/height.py's prior and kernel): each check against a second method. A
synthetic image family whose lobes grow and narrow as the target comes up and grow and widen with
its diameter gives the posterior over (x, y, height, log d, class) by quadrature of its closed form,
against the resample-move cloud; readings that say nothing keep the prior (the height's truncated
normal, the log-uniform diameter, the classes at 1/2); a target placed 2 mm higher than it is held
biases the diameter of a belief that takes the height as held, and not the joint belief's (the true
diameter the reference); the bilinear blend's closed forms; the bound against a hand-summed 4 x 4
information; bad input refused in one line; and on the exact field through the command line."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from electrolocation.estimator.identity import PropertyLayers, information, layer_log_diameters, properties_of
from electrolocation.estimator.image import ElectricImage, ImageError
from electrolocation.estimator.particles import make_filter
from electrolocation.models.scene import Box, load_scene

CHI = (1.0, -0.5)                 # conductor, insulator: the classes' contrast factors
D0 = 0.0127                       # the reference diameter [m]
L_M = 0.004                       # the reading grows as exp(dz / L) as the target comes up
NOISE_V = 0.1
BOX = Box(-0.02, 0.02, -0.02, 0.02)
D_RANGE = (0.008, 0.020)
SD_M = 1e-3                       # the height's prior sd (the twin's placement_depth_sd)
DZ = np.arange(-3.0, 3.0 + 1e-9, 0.5) * 1e-3     # the layers' heights: +/- 3 sd


def family(x, y, d, c, dz):
    """The closed form: two lobes of amplitude chi (d/D0)^3 exp(dz/L), wider with the diameter and
    narrower as the target comes up (size, contrast and height separate, as in the near field)."""
    amp = 3.0 * CHI[c] * (d / D0) ** 3 * np.exp(dz / L_M)
    w = 0.004 + 0.4 * d - 0.4 * dz
    return amp * (np.exp(-((x - 0.008) ** 2 + y ** 2) / w ** 2) - np.exp(-((x + 0.008) ** 2 + y ** 2) / w ** 2))


AX = np.arange(-0.04, 0.04 + 1e-12, 1e-3)
GX, GY = np.meshgrid(AX, AX, indexing="ij")
VAR = np.full(GX.shape, NOISE_V ** 2)
LOG_D = layer_log_diameters(*D_RANGE, max_step=0.04)


def layer(d, c, dz):
    return ElectricImage(x_m=AX, y_m=AX.copy(), ave_v=family(GX, GY, d, c, dz), var_v=VAR, rail_v=100.0)


@pytest.fixture(scope="module")
def joint():
    """Layers over (log d, height) per class."""
    rows = [tuple(tuple(layer(np.exp(u), c, dz) for dz in DZ) for u in LOG_D) for c in range(2)]
    layers = PropertyLayers(("conductor", "insulator"), LOG_D, rows, CHI, dz_m=DZ)
    return replace(rows[0][0][6], property_layers=layers)


@pytest.fixture(scope="module")
def held():
    """Layers over log d alone, every candidate at the height it is held at (dz = 0)."""
    rows = [tuple(layer(np.exp(u), c, 0.0) for u in LOG_D) for c in range(2)]
    return replace(rows[0][0], property_layers=PropertyLayers(("conductor", "insulator"), LOG_D, rows, CHI))


CARRIAGES = [np.array(c) for c in ([-0.008, 0.0], [0.0, 0.006], [0.01, -0.004], [0.002, -0.008],
                                   [-0.004, 0.003], [0.006, 0.002], [0.0, 0.0], [-0.01, -0.006],
                                   [0.012, 0.008], [-0.006, -0.012])]
TRUTH = np.array([0.0031, -0.0022])


def readings(rng, d, c, dz, truth=TRUTH):
    return [(cc, float(family(*(truth - cc), d, c, dz) + NOISE_V * rng.standard_normal())) for cc in CARRIAGES]


def moved_cloud(image, rs, seed=0, n=4000, height=True):
    pf = make_filter(image, BOX, np.random.default_rng(seed), kind="move", identify=True, n_particles=n,
                     depth_sd_m=SD_M if height else 0.0)
    for cc, z in rs:
        pf.update([z], cc)
        pf.resample()
    return pf


def grid_posterior(rs):
    """The posterior of readings ``rs`` by quadrature of the closed form over x, y (0.2 mm over
    +/- 2.4 mm about the truth), log d (60 nodes over its range), the height (41 nodes over
    +/- 3 sd) and both classes; the prior uniform in x, y, log d and class, N(0, SD) in height cut
    at 3 sd. Returns each dimension's (mean, sd) within the most probable class, and P(class)."""
    xs = TRUTH[0] + np.arange(-0.0024, 0.0024 + 1e-12, 2e-4)
    ys = TRUTH[1] + np.arange(-0.0024, 0.0024 + 1e-12, 2e-4)
    us = np.linspace(np.log(D_RANGE[0]), np.log(D_RANGE[1]), 60)
    zs = np.linspace(-3 * SD_M, 3 * SD_M, 41)
    gx, gy, gu, gz = np.meshgrid(xs, ys, us, zs, indexing="ij")
    ll = np.zeros((2, *gx.shape))
    for c in range(2):
        ll[c] = -0.5 * (gz / SD_M) ** 2
        for cc, z in rs:
            ave = family(gx - cc[0], gy - cc[1], np.exp(gu), c, gz)
            ll[c] += -0.5 * ((z - ave) / NOISE_V) ** 2
    w = np.exp(ll - ll.max())
    w /= w.sum()
    p_c = w.reshape(2, -1).sum(axis=1)
    best = int(np.argmax(p_c))
    wb = w[best] / w[best].sum()
    out = {}
    for name, g in (("x", gx), ("y", gy), ("u", gu), ("z", gz)):
        mu = float((wb * g).sum())
        out[name] = (mu, float(np.sqrt((wb * (g - mu) ** 2).sum())))
    # the grid holds the posterior: its mass at the x-y edges is negligible
    edge = wb[[0, -1], :, :, :].sum() + wb[:, [0, -1], :, :].sum()
    assert edge < 1e-3
    return out, p_c


def cloud_moments(pf, c):
    w, sel = pf.weights, pf.cls == c
    out = {}
    for name, vals in (("x", pf.particles[:, 0]), ("y", pf.particles[:, 1]), ("u", pf.log_d), ("z", pf.depth)):
        mu = float(w[sel] @ vals[sel] / w[sel].sum())
        out[name] = (mu, float(np.sqrt(w[sel] @ (vals[sel] - mu) ** 2 / w[sel].sum())))
    return out


def test_the_moved_cloud_is_the_grid_posterior_over_position_height_size_and_class(joint):
    rs = readings(np.random.default_rng(3), 0.0127, 1, 0.8e-3)
    want, p_c = grid_posterior(rs)
    assert p_c[1] > 0.99
    pf = moved_cloud(joint, rs, n=2500)
    s = pf.identity_summary()
    assert s["class"] == "insulator" and abs(s["p_class"] - p_c[1]) < 0.01
    got = cloud_moments(pf, 1)
    for name in ("x", "y", "u", "z"):
        (mu, sd), (mu_w, sd_w) = got[name], want[name]
        assert abs(mu - mu_w) < 0.25 * sd_w, (name, mu, mu_w, sd_w)
        assert abs(sd / sd_w - 1) < 0.25, (name, sd, sd_w)
    # the readings told the height: its sd well under the prior's
    assert want["z"][1] < 0.6 * SD_M


def test_readings_that_say_nothing_keep_the_joint_prior(joint):
    # 200 mm away every particle predicts 0 V: the cloud stays the prior through the moves (the
    # height N(0, sd) truncated at 3 sd: sd 0.9866 sd; log d uniform: sd W / sqrt(12); classes 1/2)
    for kind in ("move", "adaptive"):
        pf = make_filter(joint, BOX, np.random.default_rng(5), kind=kind, identify=True, n_particles=3000,
                         depth_sd_m=SD_M)
        for _ in range(3):
            pf.update([0.0], np.array([0.2, 0.2]))
            pf.resample()
        lo, hi = np.log(D_RANGE[0]), np.log(D_RANGE[1])
        assert abs(np.mean(pf.log_d) - 0.5 * (lo + hi)) < 0.05 * (hi - lo), kind
        assert abs(np.std(pf.log_d) / ((hi - lo) / np.sqrt(12)) - 1) < 0.08, kind
        assert abs(np.mean(pf.cls == 0) - 0.5) < 0.05, kind
        assert abs(np.mean(pf.depth)) < 0.06 * SD_M, kind
        assert abs(np.std(pf.depth) / (0.9866 * SD_M) - 1) < 0.08, kind


def test_a_wrong_fixed_height_biases_the_diameter_and_the_joint_belief_does_not(joint, held):
    # the target 2 mm higher than it is held (two prior sd): a belief with the height as held reads
    # the larger lobes as a larger sphere, confidently; the joint belief finds the true diameter
    d_true = 0.0127
    rs = readings(np.random.default_rng(11), d_true, 0, 2e-3)
    fixed = moved_cloud(held, rs, n=2000, height=False).identity_summary()
    pf = moved_cloud(joint, rs, n=2000)
    both = pf.identity_summary()
    assert fixed["class"] == both["class"] == "conductor"
    err_fixed = fixed["diameter_m"] / d_true - 1
    err_both = both["diameter_m"] / d_true - 1
    assert err_fixed > 0.08 and abs(err_fixed) * d_true > 5 * fixed["diameter_sd_m"], fixed
    assert abs(err_both) * d_true < 3 * both["diameter_sd_m"] and abs(err_both) < 0.4 * abs(err_fixed), both
    # and the height came out where it is, not where it is held
    mu, var = pf.depth_moments()
    assert abs(mu - 2e-3) < 3 * np.sqrt(var) and mu > 1e-3


def test_the_bilinear_blend_is_a_node_on_a_node_and_the_mean_between(joint):
    layers = properties_of(joint)
    rel = np.array([[0.004, 0.001], [-0.007, 0.002]]).reshape(2, 1, 2)
    k, j = 5, 7
    for c in range(2):
        node = layers.images[c][k][j].lookup(rel.reshape(2, 2))[0]
        on = layers.evaluate(rel, [LOG_D[k]], [c], dz=[DZ[j]])[0][:, 0]
        assert np.allclose(on, node, rtol=0, atol=1e-12)
        mid = layers.evaluate(rel, [0.5 * (LOG_D[k] + LOG_D[k + 1])], [c], dz=[0.5 * (DZ[j] + DZ[j + 1])])[0][:, 0]
        want = 0.25 * sum(layers.images[c][kk][jj].lookup(rel.reshape(2, 2))[0] for kk in (k, k + 1) for jj in (j, j + 1))
        assert np.allclose(mid, want, rtol=0, atol=1e-12)
    # many particles of mixed classes, sizes and heights: each its own closed form (to the blends' error),
    # and the slopes in log d and dz the closed form's central differences
    rng = np.random.default_rng(0)
    u, z = rng.uniform(*layers.range, 60), rng.uniform(-2.5e-3, 2.5e-3, 60)
    c, p = rng.integers(2, size=60), rng.uniform(-0.01, 0.01, (60, 2))
    ave, _, _, du, dz = layers.evaluate(p, u, c, dz=z, slope=True)
    want = np.array([family(*p[i], np.exp(u[i]), c[i], z[i]) for i in range(60)])
    assert np.max(np.abs(ave - want)) < 0.02 * np.max(np.abs(want))
    h = 1e-5
    du_w = np.array([(family(*p[i], np.exp(u[i] + h), c[i], z[i]) - family(*p[i], np.exp(u[i] - h), c[i], z[i])) / (2 * h)
                     for i in range(60)])
    dz_w = np.array([(family(*p[i], np.exp(u[i]), c[i], z[i] + 1e-7) - family(*p[i], np.exp(u[i]), c[i], z[i] - 1e-7)) / 2e-7
                     for i in range(60)])
    assert np.median(np.abs(du - du_w)) < 0.1 * np.median(np.abs(du_w))
    assert np.median(np.abs(dz - dz_w)) < 0.1 * np.median(np.abs(dz_w))


def linear_joint_image(h_v=2.0, k_v=500.0, g=(30.0, -20.0), c0=1.0):
    """ave = c0 + g . rel + h log_d + k dz on every layer: the blends exact, the slopes known."""
    ax = np.linspace(-0.05, 0.05, 11)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    log_d = layer_log_diameters(0.01, 0.03)
    dzs = np.array([-2e-3, -1e-3, 0.0, 1e-3, 2e-3])
    rows = [tuple(tuple(ElectricImage(x_m=ax, y_m=ax.copy(), ave_v=c0 + g[0] * gx + g[1] * gy + h_v * u + k_v * dz,
                                      var_v=np.full(gx.shape, 0.04), rail_v=1e3) for dz in dzs) for u in log_d)]
    return replace(rows[0][0][2], property_layers=PropertyLayers(("conductor",), log_d, rows, (1.0,), dz_m=dzs))


def test_the_joint_information_is_the_hand_summed_one():
    from electrolocation.estimator import crb
    from electrolocation.estimator.loop import bound_properties
    im = linear_joint_image()
    layers = properties_of(im)
    steps = [crb.Step(im, np.array(c), 2) for c in ([0.0, 0.0], [0.01, -0.01], [-0.02, 0.005])]
    gvec = np.array([30.0, -20.0, 2.0, 500.0])
    want = 3 * 2 * np.outer(gvec, gvec) / 0.04
    want[2, 2] += 12.0 / (layers.range[1] - layers.range[0]) ** 2
    want[3, 3] += 1.0 / SD_M ** 2
    for u in (float(np.log(0.015)), float(layers.log_d[3])):         # between nodes and on one
        got = information(steps, [0.001, 0.002], u, 0, layers.range, depth_sd_m=SD_M)
        assert np.allclose(got, want, rtol=1e-9)
    prior = Box(-0.05, 0.05, -0.05, 0.05)
    j = want.copy()
    j[:2, :2] += crb.prior_information(prior)
    inv = np.linalg.inv(j)
    sub = np.linalg.inv(j[np.ix_([0, 1, 3], [0, 1, 3])])
    b = bound_properties(steps, prior, [0.001, 0.002], (0.015, "conductor"), im, depth_sd_m=SD_M)
    assert b["crb_diameter_mm"] == pytest.approx(0.015 * np.sqrt(inv[2, 2]) * 1e3, rel=1e-5)
    assert b["crb_identify_mm"] == pytest.approx(np.sqrt(inv[0, 0] + inv[1, 1]) * 1e3, rel=1e-5)
    assert b["crb_height_mm"] == pytest.approx(np.sqrt(sub[0, 0] + sub[1, 1]) * 1e3, rel=1e-5)
    # a second unknown never lowers the bound
    assert b["crb_identify_mm"] >= b["crb_height_mm"]


def test_bad_input_is_refused_in_one_line(joint, held):
    rows = properties_of(joint).images
    with pytest.raises(ImageError, match="dz_m must hold"):
        PropertyLayers(("conductor", "insulator"), LOG_D, rows, CHI, dz_m=DZ + 0.25e-3)     # no 0
    with pytest.raises(ImageError, match="one ElectricImage per height"):
        PropertyLayers(("conductor", "insulator"), LOG_D, [tuple(col[:-1] for col in r) for r in rows], CHI, dz_m=DZ)
    with pytest.raises(ImageError, match="needs dz"):
        properties_of(joint).evaluate(np.zeros((1, 2)), [LOG_D[0]], [0])
    with pytest.raises(ImageError, match="takes no dz"):
        properties_of(held).evaluate(np.zeros((1, 2)), [LOG_D[0]], [0], dz=[0.0])
    for image, sd, says in ((joint, 0.0, "run over the target's height, but the belief has no height"),
                            (held, SD_M, "do not run over the target's height, but the belief has a height")):
        with pytest.raises((ValueError, ImageError), match=says) as exc:
            make_filter(image, BOX, np.random.default_rng(0), kind="move", identify=True, n_particles=10, depth_sd_m=sd)
        assert "\n" not in str(exc.value)
    from electrolocation.twin.identify_images import with_property_layers
    scene = load_scene("unknown-small-delrin-fresh")
    with pytest.raises(ValueError, match="depth_sd_m must be >= 0"):
        with_property_layers(joint, scene=scene, depth_sd_m=-1e-3)


# ---------------------------------------------------------------- the physics' layers and the command line

def test_the_physics_layers_hold_every_candidate_clear_of_the_tips():
    # hold = "top": every candidate's top where the target's is, 3 mm under the tips; the height axis
    # is the prior's +/- 3 sd cut where the closest candidate would come nearer than its series allows
    from electrolocation.models.scene import series_min_gap_m
    from electrolocation.twin.identify_images import candidate_heights_m, candidate_scene
    scene = load_scene("unknown-small-delrin-fresh")
    log_d = layer_log_diameters(*scene.identify.diameter_range_m)
    dz = candidate_heights_m(scene, SD_M, log_d)
    assert dz[0] == pytest.approx(-3 * SD_M) and np.any(dz == 0.0) and np.all(np.diff(dz) <= SD_M + 1e-12)
    tips = -scene.electrodes.depth_m
    room = []
    for c in scene.identify.classes:
        for u in log_d:
            t = candidate_scene(scene, float(np.exp(u)), c).objects[0]
            top = t.position_m[2] + t.radius_m
            assert top == pytest.approx(scene.objects[0].position_m[2] + scene.objects[0].radius_m)
            room.append(tips - top - series_min_gap_m(t.radius_m))
    assert dz[-1] == pytest.approx(min(min(room), 3 * SD_M), abs=1e-12)


def run_cli(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "electrolocation.lab.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_locate_identifies_with_the_height_in_the_belief_on_the_exact_field():
    # the default twin's placement (x, y and the height) on the exact field: the class, the size and
    # the height's estimate reported, with the bounds that have the height unknown
    r = run_cli("locate", "unknown-small-steel-fresh", "--backend", "model", "--json", "--seed", "4",
                "--controller", "info-gain", "--set", "jitter=move", "--set", "stop_spread_mm=0.5",
                "--set", "depth_sd_mm=1", "--particles", "1500")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["identity"]["class"] == "conductor" and out["identity"]["p_class"] >= 0.99
    assert abs(out["identity"]["diameter_mm"] / 12.7 - 1) < 0.12, out["identity"]     # one short run (gain 1, 0.5 mm stop)
    assert out["depth_sd_mm"] == 1.0 and np.isfinite(out["depth_mm"])
    assert out["crb_identify_mm"] >= out["crb_height_mm"] > 0
