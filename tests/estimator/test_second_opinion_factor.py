"""``second_opinion_factor``: resample-move's margin for its second opinion, an estimator setting.

A cloud that lost the target's mode is checked near a stop by a second cloud from the prior with
every reading, which replaces it if it explains the readings ``second_opinion_factor`` times
better. The factor reaches the filter from the config; the factor the readings give is computed
independently by quadrature (the mirror mode's posterior mass before and after the readings it
fits worse), and a factor below it replaces the cloud, one above it keeps it. The command line
refuses a bad factor in one line, and a table's ``run.json`` holds it."""

import json
import math

import numpy as np
import pytest

from electrolocation.estimator.config import ConfigError, EstimatorConfig
from electrolocation.estimator.image import ElectricImage
from electrolocation.estimator.likelihood import log_likelihood
from electrolocation.estimator.loop import new_filter
from electrolocation.models.scene import Box
from tests.helpers import cli

SD_V = 0.4                        # the image's reading sd [V]
SLOPE_V_PER_M = 1000.0            # 1 V/mm
TRUTH_X_M = 0.005
BOX = Box(-0.06, 0.06, -0.06, 0.06)


def v_image():
    """ave = slope * |x_s|, var = sd^2: two mirror modes for a carriage in line with the target."""
    ax = np.linspace(-0.2, 0.2, 101)
    gx, _ = np.meshgrid(ax, ax, indexing="ij")
    return ElectricImage(x_m=ax, y_m=ax.copy(), ave_v=SLOPE_V_PER_M * np.abs(gx),
                         var_v=np.full(gx.shape, SD_V ** 2), rail_v=1e3)


def mirror_cloud(factor):
    """A move filter from new_filter (the config's factor) whose first four readings, with the
    carriage at the origin, give it two mirror modes (x = +/-5 mm); the target's mode is then
    emptied by a resampling with no weight on it, and six updates of two readings each follow,
    the carriage 0.3 mm off the mirror's axis. Returns the filter and every (carriage x, z)."""
    rng = np.random.default_rng(12)
    pf = new_filter(v_image(), BOX, np.random.default_rng(13),
                    EstimatorConfig(n_particles=2000, jitter="move", second_opinion_factor=factor))
    z0 = SLOPE_V_PER_M * TRUTH_X_M + SD_V * rng.standard_normal(4)
    pf.update(z0, np.zeros(2))
    readings = [(0.0, z0)]
    mirror = pf.particles[:, 0] < 0
    pf.resample(mirror * pf.weights / np.sum(mirror * pf.weights))
    for k in range(6):
        c = np.array([0.0003, 0.01 * (k - 3)])
        z = SLOPE_V_PER_M * abs(TRUTH_X_M - c[0]) + SD_V * rng.standard_normal(2)
        pf.update(z, c)
        pf.resample()
        readings.append((float(c[0]), z))
    return pf, readings


def log_mass_ratio(readings):
    """log of the mirror mode's (x < 0) posterior mass after the first update over its mass after
    every update, by quadrature on a 10 um grid over the box (uniform prior; the image depends on x
    alone): what a cloud from the prior gains over one kept in the mirror."""
    x = np.arange(BOX.x_min_m, BOX.x_max_m + 1e-9, 1e-5)

    def mirror_mass(rs):
        ll = np.zeros_like(x)
        for c, z in rs:
            ave = SLOPE_V_PER_M * np.abs(x - c)
            ll = ll + log_likelihood(np.asarray(z), ave, np.full_like(x, SD_V ** 2), rail_v=1e3)
        w = np.exp(ll - ll.max())
        return w[x < 0].sum() / w.sum()

    return math.log(mirror_mass(readings[:1]) / mirror_mass(readings))


def test_the_factor_reaches_the_filter_and_decides_the_second_opinion():
    pf, readings = mirror_cloud(100.0)
    assert pf.evidence_margin == pytest.approx(math.log(100.0))
    gain = log_mass_ratio(readings)
    assert gain > math.log(100.0)                      # the readings give more than the default factor (e^5.9)
    below, _ = mirror_cloud(math.exp(gain - 1))
    assert abs(below.mean()[0] + TRUTH_X_M) < 1e-3                 # still in the mirror before it
    assert below.second_opinion() and below.n_second_opinions == 1
    below.resample()
    assert abs(below.mean()[0] - TRUTH_X_M) < 1e-3                 # the target's mode
    above, _ = mirror_cloud(math.exp(gain + 1))
    before = above.particles.copy()
    assert not above.second_opinion()
    assert above.n_second_opinions == 0 and np.array_equal(above.particles, before)


@pytest.mark.parametrize("value", [0.5, float("inf"), "many"])
def test_a_factor_out_of_range_is_refused(value):
    with pytest.raises(ConfigError, match="second_opinion_factor"):
        EstimatorConfig(second_opinion_factor=value)


def test_set_refuses_a_bad_factor_in_one_line(capsys):
    code, out, err = cli(capsys, "locate", "small-steel-fresh", "--backend", "model", "--set", "jitter=move",
                         "--set", "second_opinion_factor=0.5")
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "second_opinion_factor must be a finite number >= 1" in lines[0], err
    assert out == ""


def test_run_json_holds_the_factor_and_resume_compares_it(capsys, tmp_path):
    base = ["table1", "--backend", "model", "--conditions", "small-steel-fresh", "--trials", "1",
            "--particles", "200", "--controller", "random-walk", "--no-progress", "--out", str(tmp_path / "o"),
            "--set", "jitter=move"]
    code, _, err = cli(capsys, *base, "--set", "second_opinion_factor=1000")
    assert code == 0, err
    run = json.loads((tmp_path / "o" / "run.json").read_text())
    assert run["estimator"]["second_opinion_factor"] == 1000.0
    code, _, err = cli(capsys, *base, "--resume")            # the factor left at its default: another config
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "estimator.second_opinion_factor: 1000.0 -> 100.0" in lines[0], err
