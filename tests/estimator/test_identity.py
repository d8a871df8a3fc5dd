"""The target's properties in the belief (estimator/identity.py, a scene's [identify]): each check
against a second method. A synthetic image family whose lobes widen with the diameter (so size and
contrast separate, as the exact field's near field does) gives a grid posterior over (x, y, log d,
class) by quadrature of its closed form, against the resample-move cloud; the prior with readings
that say nothing; the blend's closed forms; Liu and West's kernel keeping each class's moments; the
bound against a hand-summed information; info-gain's information over the properties (log 2 for two
sizes told apart); the [identify] table refused in one line; and through the command line on the
exact field, the class and size recovered."""

import json
import subprocess
import sys

import numpy as np
import pytest

from electrolocation.estimator.config import EstimatorConfig
from electrolocation.estimator.controllers import InfoGain
from electrolocation.estimator.identity import (Identity, PropertyLayers, decided, information,
                                                 layer_log_diameters, properties_of)
from electrolocation.estimator.image import ElectricImage
from electrolocation.estimator.likelihood import reading_log_likelihood
from electrolocation.estimator.particles import make_filter
from electrolocation.models.scene import Box, SceneError, load_scene, parse_scene

CHI = (1.0, -0.5)                 # conductor, insulator: the classes' contrast factors
D0 = 0.0127                       # the reference diameter [m]
NOISE_V = 0.15
BOX = Box(-0.02, 0.02, -0.02, 0.02)
D_RANGE = (0.008, 0.020)


def family(x, y, d, c):
    """The closed form of the synthetic family: two lobes of amplitude chi (d/D0)^3 whose width
    grows with the diameter (near field: size and contrast separate)."""
    amp = 3.0 * CHI[c] * (d / D0) ** 3
    w = 0.004 + 0.4 * d
    return amp * (np.exp(-((x - 0.008) ** 2 + y ** 2) / w ** 2) - np.exp(-((x + 0.008) ** 2 + y ** 2) / w ** 2))


def synthetic_layers(step_log=0.02, cell_m=5e-4):
    ax = np.arange(-0.06, 0.06 + 1e-12, cell_m)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    log_d = layer_log_diameters(*D_RANGE, max_step=step_log)
    rows = [tuple(ElectricImage(x_m=ax, y_m=ax.copy(), ave_v=family(gx, gy, np.exp(u), c),
                                var_v=np.full(gx.shape, NOISE_V ** 2), rail_v=100.0) for u in log_d)
            for c in range(2)]
    layers = PropertyLayers(("conductor", "insulator"), log_d, rows, CHI)
    base = rows[0][0]
    from dataclasses import replace
    return replace(base, property_layers=layers)


@pytest.fixture(scope="module")
def image():
    return synthetic_layers()


CARRIAGES = [np.array(c) for c in ([-0.008, 0.0], [0.0, 0.006], [0.01, -0.004], [0.002, -0.008],
                                   [-0.004, 0.003], [0.006, 0.002], [0.0, 0.0], [-0.01, -0.006])]
TRUTH = np.array([0.0031, -0.0022])
TRUTH_D, TRUTH_C = 0.0127, 1            # a 12.7 mm insulator


def readings(rng, truth=TRUTH, d=TRUTH_D, c=TRUTH_C):
    return [(cc, float(family(*(truth - cc), d, c) + NOISE_V * rng.standard_normal())) for cc in CARRIAGES]


def grid_posterior(rs):
    """The posterior of readings ``rs`` by quadrature of the closed form: x, y on a 0.1 mm grid
    over +/-2.5 mm about the truth, log d on 120 nodes over its range, both classes; the prior
    uniform in x, y, log d and class. Returns the means of x, y and log d, their sd, P(class)."""
    xs = TRUTH[0] + np.arange(-0.0025, 0.0025 + 1e-12, 1e-4)
    ys = TRUTH[1] + np.arange(-0.0025, 0.0025 + 1e-12, 1e-4)
    us = np.linspace(np.log(D_RANGE[0]), np.log(D_RANGE[1]), 120)
    gx, gy, gu = np.meshgrid(xs, ys, us, indexing="ij")
    ll = np.zeros((2, *gx.shape))
    for c in range(2):
        for cc, z in rs:
            ave = family(gx - cc[0], gy - cc[1], np.exp(gu), c)
            ll[c] += -0.5 * ((z - ave) / NOISE_V) ** 2
    w = np.exp(ll - ll.max())
    w /= w.sum()
    p_c = w.reshape(2, -1).sum(axis=1)
    out = {}
    for name, g in (("x", gx), ("y", gy), ("u", gu)):
        mu = float((w * g[None]).sum())
        out[name] = (mu, float(np.sqrt((w * (g[None] - mu) ** 2).sum())))
    return out, p_c


def moved_cloud(image, rs, seed=0, n=4000):
    pf = make_filter(image, BOX, np.random.default_rng(seed), kind="move", identify=True, n_particles=n)
    for cc, z in rs:
        pf.update([z], cc)
        pf.resample()
    return pf


def test_the_moved_cloud_is_the_grid_posterior_over_position_size_and_class(image):
    rs = readings(np.random.default_rng(3))
    want, p_c = grid_posterior(rs)
    pf = moved_cloud(image, rs)
    w = pf.weights
    s = pf.identity_summary()
    assert p_c[TRUTH_C] > 0.99 and s["class"] == "insulator"
    assert abs(s["p_class"] - p_c[TRUTH_C]) < 0.01
    sel = pf.cls == TRUTH_C
    for name, vals in (("x", pf.particles[:, 0]), ("y", pf.particles[:, 1]), ("u", pf.log_d)):
        mu_w, sd_w = want[name]
        mu = float(w[sel] @ vals[sel] / w[sel].sum())
        sd = float(np.sqrt(w[sel] @ (vals[sel] - mu) ** 2 / w[sel].sum()))
        assert abs(mu - mu_w) < 0.25 * sd_w, (name, mu, mu_w, sd_w)
        assert abs(sd / sd_w - 1) < 0.25, (name, sd, sd_w)
    # the diameter within a few of its sd of the truth, the sd a few per cent
    assert abs(want["u"][0] - np.log(TRUTH_D)) < 3 * want["u"][1] and want["u"][1] < 0.05


def test_the_true_class_is_recovered_for_a_conductor_too(image):
    rs = readings(np.random.default_rng(4), d=0.010, c=0)
    pf = moved_cloud(image, rs, seed=1, n=2000)
    s = pf.identity_summary()
    assert s["class"] == "conductor" and s["p_class"] > 0.99
    assert abs(s["diameter_m"] / 0.010 - 1) < 0.05


def test_readings_that_say_nothing_keep_the_prior(image):
    # far from every lobe: the readings carry no information, the cloud stays the prior (log-uniform
    # diameter: mean mid-range, sd W / sqrt(12); classes 1/2 each) through the moves
    pf = make_filter(image, BOX, np.random.default_rng(5), kind="move", identify=True, n_particles=4000)
    for _ in range(4):
        pf.update([0.0], np.array([0.2, 0.2]))        # 200 mm away: every particle predicts 0 V
        pf.resample()
    lo, hi = np.log(D_RANGE[0]), np.log(D_RANGE[1])
    assert abs(np.mean(pf.log_d) - 0.5 * (lo + hi)) < 0.05 * (hi - lo)
    assert abs(np.std(pf.log_d) / ((hi - lo) / np.sqrt(12)) - 1) < 0.08
    assert abs(np.mean(pf.cls == 0) - 0.5) < 0.05


def test_the_blend_is_a_node_on_a_node_and_linear_in_log_diameter_between(image):
    layers = properties_of(image)
    rel = np.array([[0.004, 0.001], [-0.007, 0.002]])
    k = 5
    for c in range(2):
        on = layers.evaluate(rel[:, None, :].repeat(1, axis=1).reshape(2, 1, 2), [layers.log_d[k]], [c])[0][:, 0]
        assert np.allclose(on, layers.images[c][k].lookup(rel)[0], rtol=0, atol=1e-12)
        mid = 0.5 * (layers.log_d[k] + layers.log_d[k + 1])
        got = layers.evaluate(rel.reshape(2, 1, 2), [mid], [c])[0][:, 0]
        want = 0.5 * (layers.images[c][k].lookup(rel)[0] + layers.images[c][k + 1].lookup(rel)[0])
        assert np.allclose(got, want, rtol=0, atol=1e-12)
    # many particles of mixed classes and sizes at once: each its own closed form (to the blend's error)
    rng = np.random.default_rng(0)
    u = rng.uniform(*layers.range, 50)
    c = rng.integers(2, size=50)
    p = rng.uniform(-0.01, 0.01, (50, 2))
    ave = layers.evaluate(p, u, c)[0]
    want = np.array([family(*p[i], np.exp(u[i]), c[i]) for i in range(50)])
    assert np.max(np.abs(ave - want)) < 0.02 * np.max(np.abs(want))


def test_liu_west_keeps_each_class_mean_and_variance(image):
    pf = make_filter(image, BOX, np.random.default_rng(7), kind="adaptive", identify=True, n_particles=3000)
    # give the classes different diameters: conductors small, insulators large
    pf.log_d = np.where(pf.cls == 0, np.log(0.009), np.log(0.017)) + 0.05 * np.random.default_rng(1).standard_normal(pf.n)
    before = [(np.mean(pf.log_d[pf.cls == c]), np.var(pf.log_d[pf.cls == c])) for c in range(2)]
    for _ in range(20):
        pf.resample()
    for c in range(2):
        sel = pf.cls == c
        assert abs(np.mean(pf.log_d[sel]) - before[c][0]) < 0.02
        assert abs(np.var(pf.log_d[sel]) / before[c][1] - 1) < 0.3


def linear_property_image(h_v=2.0, g=(30.0, -20.0), c0=1.0):
    """ave = c0 + g . rel + h log_d on every layer: bilinear and blend exact, the slopes known."""
    ax = np.linspace(-0.05, 0.05, 11)
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    log_d = layer_log_diameters(0.01, 0.03)
    rows = [tuple(ElectricImage(x_m=ax, y_m=ax.copy(), ave_v=c0 + g[0] * gx + g[1] * gy + h_v * u,
                                var_v=np.full(gx.shape, 0.04), rail_v=1e3) for u in log_d)]
    from dataclasses import replace
    return replace(rows[0][0], property_layers=PropertyLayers(("conductor",), log_d, rows, (1.0,)))


def test_the_information_about_the_diameter_is_the_hand_summed_one():
    from electrolocation.estimator import crb
    from electrolocation.estimator.loop import bound_properties
    im = linear_property_image()
    layers = properties_of(im)
    steps = [crb.Step(im, np.array(c), 2) for c in ([0.0, 0.0], [0.01, -0.01], [-0.02, 0.005])]
    u = float(np.log(0.015))
    gvec = np.array([30.0, -20.0, 2.0])
    want = 3 * 2 * np.outer(gvec, gvec) / 0.04
    want[2, 2] += 12.0 / (layers.range[1] - layers.range[0]) ** 2
    got = information(steps, [0.001, 0.002], u, 0, layers.range)
    assert np.allclose(got, want, rtol=1e-9)
    # the bound: the prior box added, inverted; the diameter's sd is d times the log diameter's
    prior = Box(-0.05, 0.05, -0.05, 0.05)
    j = want.copy()
    j[:2, :2] += crb.prior_information(prior)
    inv = np.linalg.inv(j)
    b = bound_properties(steps, prior, [0.001, 0.002], (0.015, "conductor"), im)
    assert b["crb_diameter_mm"] == pytest.approx(0.015 * np.sqrt(inv[2, 2]) * 1e3, rel=1e-5)
    assert b["crb_identify_mm"] == pytest.approx(np.sqrt(inv[0, 0] + inv[1, 1]) * 1e3, rel=1e-5)
    assert bound_properties(steps, prior, [0.0, 0.0], (0.015, "insulator"), im)["crb_diameter_mm"] is None


def test_info_gain_seeks_information_about_the_size_too(image):
    # two equally weighted particles at the same place, a 9 mm and a 16 mm conductor: a reading where
    # their predictions differ by many sd tells them apart, log 2 nats; where both read the same, 0
    pf = make_filter(image, BOX, np.random.default_rng(0), kind="adaptive", identify=True, n_particles=2)
    pf.particles = np.zeros((2, 2))
    pf.log_d = np.log([0.009, 0.016])
    pf.cls = np.array([0, 0])
    pf.equal_weights()
    options = np.array([[-0.008, 0.0], [0.3, 0.3]])
    g = InfoGain("exact").gains(pf, options)
    a = properties_of(image).evaluate(pf.particles[None] - options[:1, None], pf.log_d, pf.cls)[0][0]
    assert abs(a[0] - a[1]) > 20 * NOISE_V
    assert g[0] == pytest.approx(np.log(2), abs=0.01)
    assert abs(g[1]) < 0.01


def test_the_stop_needs_the_class_and_the_size_decided():
    s = {"p_class": 0.995, "diameter_m": 0.0127, "diameter_sd_m": 0.0002}
    assert decided(s, 0.99, 0.02)
    assert not decided({**s, "p_class": 0.98}, 0.99, 0.02)
    assert not decided({**s, "diameter_sd_m": 0.0003}, 0.99, 0.02)
    assert decided(None, 0.99, 0.02)
    from electrolocation.estimator.loop import stop_reached
    cfg = EstimatorConfig(stop_spread_mm=1.0)
    assert stop_reached(0.0005, cfg, identity=s) and not stop_reached(0.0005, cfg, identity={**s, "p_class": 0.5})


# ---------------------------------------------------------------- the scene table and the command line

IDENT = '\n[identify]\nclasses = ["conductor", "insulator"]\ndiameter_mm = [10, 45]\n'


def unknown_scene_text(name="small-delrin-fresh"):
    return load_scene(name).to_toml() + IDENT


def test_identify_is_written_back_and_read_the_same():
    sc = parse_scene(unknown_scene_text(), "x.toml")
    assert sc.identify.classes == ("conductor", "insulator") and sc.identify.diameter_range_m == (0.01, 0.045)
    assert parse_scene(sc.to_toml(), "x.toml") == sc
    assert parse_scene(load_scene("small-delrin-fresh").to_toml(), "y.toml").identify is None


@pytest.mark.parametrize("table, says", [
    ('classes = ["metal"]\ndiameter_mm = [10, 45]', "classes must be one or more of"),
    ('classes = ["conductor"]\ndiameter_mm = [45, 10]', "0 < low < high"),
    ('classes = ["conductor"]', "identify.diameter_mm] missing required key"),
    ('classes = ["conductor"]\ndiameter_mm = [10, 200]', "through the tank's floor"),
    ('classes = ["conductor"]\ndiameter_mm = [10, 45]\nhold = "centre"', "from the electrode tips"),
    ('classes = []\ndiameter_mm = [10, 45]', "expected a list of class names"),
])
def test_a_bad_identify_table_is_refused_naming_the_file(table, says):
    with pytest.raises(SceneError) as exc:
        parse_scene(load_scene("small-delrin-fresh").to_toml() + "\n[identify]\n" + table, "bad.toml")
    assert str(exc.value).startswith("bad.toml: [identify") and says in str(exc.value)


def test_identify_on_a_map_is_refused():
    text = load_scene("global-six-cylinders").to_toml() + IDENT
    with pytest.raises(SceneError, match=r"\[identify\] a map"):
        parse_scene(text, "map.toml")


def run_cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "electrolocation.lab.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_locate_refuses_what_does_not_combine_in_one_line(tmp_path):
    path = tmp_path / "unknown.toml"
    path.write_text(unknown_scene_text())
    for extra, says in ((["--image", "record"], "use --image model"),
                        (["--set", "clutter=unknown"], "clutter=unknown"),
                        (["--set", "compiled=true"], "compiled=true")):
        r = run_cli("locate", str(path), "--backend", "model", *extra)
        assert r.returncode == 2, (extra, r.stderr)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and str(path) in lines[0] and says in lines[0], r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text(load_scene("small-delrin-fresh").to_toml() + '\n[identify]\nclasses = ["wood"]\ndiameter_mm = [10, 45]\n')
    r = run_cli("locate", str(bad), "--backend", "model")
    assert r.returncode == 2 and str(bad) in r.stderr and "classes" in r.stderr


def test_locate_identifies_a_delrin_sphere_on_the_exact_field(tmp_path):
    # the exact sphere series (a small Delrin sphere 3 mm under the tips), the ideal model backend,
    # resample-move: the class and the size from the readings alone
    path = tmp_path / "unknown.toml"
    path.write_text(unknown_scene_text())
    r = run_cli("locate", str(path), "--backend", "model", "--ideal", "--json", "--seed", "2",
                "--controller", "info-gain", "--set", "jitter=move", "--set", "stop_spread_mm=1",
                "--set", "stop_diameter_frac=0.04", "--particles", "1500", "--png", str(tmp_path / "seq.png"),
                "--rrd", str(tmp_path / "run.rrd"))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    # the picture, and the recording's identity belief at every step
    assert (tmp_path / "seq.png").stat().st_size > 10_000
    from electrolocation.lab.rrd import read_rrd
    rec = read_rrd(tmp_path / "run.rrd")
    for entity in ("identity/p_class/conductor", "identity/p_class/insulator", "identity/diameter_mm",
                   "identity/diameter_sd_mm", "identity/diameter_marginal", "world/identity"):
        assert list(rec.steps(entity)) == list(range(1, out["steps"] + 1)), entity
    ident = out["identity"]
    assert ident["class"] == "insulator" and ident["p_class"] >= 0.99
    assert abs(ident["diameter_mm"] / 12.7 - 1) < 0.08, ident
    assert ident["aspect"] is None and ident["yaw_deg"] is None
    assert out["error_mm"] < 2.0 and out["crb_diameter_mm"] > 0
