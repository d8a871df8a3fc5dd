"""The fidelity study's pieces (lab/fidelity.py, bench/fidelity_study.py), each against a hand-built case."""

import importlib.util
import inspect
import math
from pathlib import Path

import numpy as np
import pytest

from electrolocation.estimator.image import ElectricImage
from electrolocation.lab.fidelity import (SENSITIVITY, binomial_sd, failure_kind, kind_counts, reliable_mask,
                                          reliable_stats, sensitivity_levels, sweep_text, wilson_interval)
from electrolocation.lab.sweep_spec import parse_sweep
from electrolocation.models.scene import Imperfections
from tests.helpers import synthetic_image

ROOT = Path(__file__).resolve().parents[2]


def _image(reliable):
    """A 31 x 31 image on the paper's 4 mm grid (+/-60 mm): 1 V with sd 0.1 V where ``reliable(x_mm,
    y_mm)``, 0.1 V (one sd) elsewhere."""
    return synthetic_image(lambda gx, gy: np.where(reliable(gx * 1e3, gy * 1e3), 1.0, 0.1), np.linspace(-0.06, 0.06, 31),
                           var_v=0.01, rail_v=10.0)


def test_reliable_square_inside_45_mm():
    # |x|, |y| <= 20 mm: 11 x 11 cells of the 27 x 27 inside the +/-55 mm box (cells at -52 ... 52 mm)
    img = _image(lambda x, y: (np.abs(x) <= 20 + 1e-6) & (np.abs(y) <= 20 + 1e-6))
    s = reliable_stats(img)
    assert s.n_box == 27 * 27
    assert s.share_box == pytest.approx(121 / 729)
    assert s.share_beyond == 0.0                      # its corners are at 28 mm
    assert s.max_radius_mm == pytest.approx(20 * math.sqrt(2))


def test_reliable_ring_beyond_45_mm_and_outside_the_box():
    # reliable only at r >= 48 mm: nothing inside the disc, everything reliable lies beyond it;
    # the 56 and 60 mm columns are outside the start box and do not count
    img = _image(lambda x, y: np.hypot(x, y) >= 48)
    s = reliable_stats(img)
    assert s.share_inside == 0.0
    assert s.share_beyond == 1.0
    assert s.max_radius_mm == pytest.approx(52 * math.sqrt(2))   # the box's corner cell, not the grid's
    only_outside = _image(lambda x, y: x >= 56)
    t = reliable_stats(only_outside)
    assert t.share_box == 0.0 and math.isnan(t.share_beyond) and math.isnan(t.max_radius_mm)


def test_reliable_threshold_and_saturated_cells():
    ax = np.linspace(-0.06, 0.06, 31)
    ave = np.zeros((31, 31))
    var = np.full((31, 31), 1.0)
    ave[15, 15] = 10.0          # saturated: no variance at all, the most reliable reading there is
    var[15, 15] = 0.0
    ave[15, 16] = 2.9           # 2.9 sd: not reliable at k = 3, reliable at k = 2
    img = ElectricImage(ax, ax.copy(), ave, var, rail_v=10.0)
    assert reliable_mask(img).sum() == 1 and reliable_mask(img)[15, 15]
    assert reliable_mask(img, k=2.0).sum() == 2


def test_disc_share_is_the_papers_53_percent():
    # paper VI-B: a target within 45 mm "only about 53 % of the time" for starts in +/-55 mm
    s = reliable_stats(_image(lambda x, y: x < 0))
    assert s.disc_share_of_box == pytest.approx(0.53, abs=0.005)


def _rec(success, stopped, **kw):
    return {"success": success, "stopped": stopped, **kw}


def test_failure_kinds():
    assert failure_kind(_rec(True, True)) == "success"
    assert failure_kind(_rec(False, False)) == "out of steps"       # no stop within 35 steps
    assert failure_kind(_rec(False, True)) == "wrong stop"          # stopped > 15 mm off
    assert failure_kind(_rec(False, False, aborted="link lost")) == "aborted"
    k = kind_counts([_rec(True, True)] * 3 + [_rec(False, False)] * 2 + [_rec(False, True)])
    assert (k["n"], k["success"], k["failures"], k["out of steps"], k["wrong stop"]) == (6, 3, 3, 2, 1)


def test_binomial_uncertainty_closed_forms():
    assert binomial_sd(15, 50) == pytest.approx(math.sqrt(0.3 * 0.7 / 50))
    lo, hi = wilson_interval(0, 50)                  # 0 of n: upper end z^2 / (n + z^2)
    assert lo == 0.0 and hi == pytest.approx(1.96 ** 2 / (50 + 1.96 ** 2))
    lo, hi = wilson_interval(25, 50)                 # symmetric about one half
    assert lo == pytest.approx(1 - hi)
    with pytest.raises(ValueError):
        binomial_sd(51, 50)


def test_levels_follow_the_scene_schema():
    src = inspect.getsource(Imperfections)
    for key in SENSITIVITY:
        zero, default, top = sensitivity_levels(key)
        assert zero == 0.0 and 0 < default <= top
        # the top of each range is the one the schema's comment states
        assert f"{top:g}" in src, key
    with pytest.raises(KeyError):
        sensitivity_levels("conductivity_temp_coeff_per_c")


def test_sweep_text_makes_the_intended_variants():
    sw = parse_sweep(sweep_text("t", {"imperfections.sensor_misalignment_um": [0.0, 25.0]}, trials=3,
                                controllers=["random-walk", "min-variance"]), source="<test>")
    (p0, s0), (p1, s1) = sw.variants()
    assert sw.trials == 3 and sw.backend == "model"
    assert s0.imperfections.sensor_misalignment_m == 0.0
    assert s1.imperfections.sensor_misalignment_m == pytest.approx(25e-6)
    # the other imperfections stay at their defaults
    assert s1.imperfections.placement_sd_m == Imperfections().placement_sd_m
    off = parse_sweep(sweep_text("off", {f"imperfections.{k}": [0.0] for k in SENSITIVITY}, trials=1,
                                 controllers=["random-walk"]), source="<test>")
    assert off.variants()[0][1].ideal


def _study():
    spec = importlib.util.spec_from_file_location("fidelity_study", ROOT / "bench" / "fidelity_study.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_study_pattern_check_and_bad_options():
    st = _study()
    rw = kind_counts([_rec(False, False)] * 8 + [_rec(False, True)] * 2 + [_rec(True, True)] * 40)
    mv = kind_counts([_rec(False, False)] + [_rec(True, True)] * 49)
    chk = st.pattern_check(rw, mv, 10.0, 7.0)
    assert chk == {"rw >= 20 %": True, "rw mostly out of steps": True, "mv <= 5 %": True, "median steps 6-12": True}
    rw2 = kind_counts([_rec(False, True)] * 9 + [_rec(True, True)] * 41)
    chk2 = st.pattern_check(rw2, mv, 13.0, 7.0)
    assert not chk2["rw >= 20 %"] and not chk2["rw mostly out of steps"] and not chk2["median steps 6-12"]
    for bad in (["--parts", "tables"], ["--trials", "0"], ["--conditions", "no-such-scene"]):
        with pytest.raises(SystemExit) as exc:
            st.parse_args(bad)
        assert exc.value.code == 2
