"""Table statistics on a hand-made set of trials (paper VI-B definitions)."""

import math

import pytest

from electrolocation.lab.stats import table_rows, to_csv, to_markdown


def T(cond, i, ctrl, ok, err, steps):
    return dict(condition=cond, start_index=i, controller=ctrl, success=ok, error_mm=err, steps=steps)


TRIALS = [
    # condition A: start 0 both succeed, start 1 only min-var, start 2 only rnd wlk
    T("A", 0, "random-walk", True, 2.0, 10), T("A", 0, "min-variance", True, 1.0, 4),
    T("A", 1, "random-walk", False, 40.0, 35), T("A", 1, "min-variance", True, 3.0, 6),
    T("A", 2, "random-walk", True, 4.0, 20), T("A", 2, "min-variance", False, 20.0, 9),
    # condition B: both starts succeed for both
    T("B", 0, "random-walk", True, 6.0, 8), T("B", 0, "min-variance", True, 5.0, 2),
    T("B", 1, "random-walk", True, 8.0, 12), T("B", 1, "min-variance", True, 7.0, 3),
]


def test_counts_paired_means_and_all_trial_medians():
    rows = {(r.condition, r.controller): r for r in table_rows(TRIALS)}
    a_rw, a_mv = rows["A", "random-walk"], rows["A", "min-variance"]
    assert (a_rw.success, a_rw.failures, a_mv.success, a_mv.failures) == (2, 1, 2, 1)
    # means only over start 0 (the one start where both succeeded)
    assert (a_rw.mean_error_mm, a_rw.mean_steps, a_rw.n_paired) == (2.0, 10.0, 1)
    assert (a_mv.mean_error_mm, a_mv.mean_steps) == (1.0, 4.0)
    # medians over all three trials, failures included
    assert a_rw.median_error_mm == 4.0 and a_rw.median_steps == 20.0
    assert a_mv.median_error_mm == 3.0 and a_mv.median_steps == 6.0
    # overall rows pool conditions: paired starts A0, B0, B1
    o_rw, o_mv = rows["overall", "random-walk"], rows["overall", "min-variance"]
    assert (o_rw.success, o_rw.failures) == (4, 1)
    assert o_rw.mean_error_mm == pytest.approx((2 + 6 + 8) / 3)
    assert o_mv.mean_steps == pytest.approx((4 + 2 + 3) / 3)
    assert o_mv.median_error_mm == 5.0            # of 1, 3, 20, 5, 7
    assert o_rw.median_steps == 12.0              # of 10, 35, 20, 8, 12


def test_no_paired_success_gives_nan_and_a_dash():
    rows = table_rows([T("C", 0, "random-walk", False, 30.0, 35), T("C", 0, "min-variance", True, 2.0, 5)])
    assert all(math.isnan(r.mean_error_mm) for r in rows)
    md = to_markdown(rows)
    assert "| 0 (1) | - |" in md and "| 1 (0) | - |" in md
    assert to_csv(rows).count("\n") == 3


def test_duplicates_are_refused():
    with pytest.raises(ValueError, match="duplicate"):
        table_rows([T("A", 0, "random-walk", True, 1.0, 3)] * 2)


def test_the_legend_names_the_runs_stop_rule():
    from electrolocation.lab.stats import SUCCESS_RULE, stop_words, success_rule
    assert success_rule() == SUCCESS_RULE and "sqrt(trace P) <= 10 mm" in SUCCESS_RULE
    assert stop_words("trace", 3.0) == "sqrt(trace P) <= 3 mm"
    assert stop_words("unimodal", 1.5) == "sqrt(trace P) <= 1.5 mm and the cloud is one mode"
    md = to_markdown([], stop=stop_words("unimodal", 1.5))
    assert "if it stops (sqrt(trace P) <= 1.5 mm and the cloud is one mode) within 35 steps" in md
    assert "<= 10 mm" not in md
