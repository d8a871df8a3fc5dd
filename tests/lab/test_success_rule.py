"""The success rule a table's legend and a command's help state is the one in force: the paper's
sentence (V-D: stop at sqrt(trace P) <= 10 mm, within 35 steps, within 15 mm of the truth) for
the paper's settings, the run's stop, step limit and error bound otherwise."""

import pytest

from electrolocation.estimator.config import EstimatorConfig
from electrolocation.lab.stats import RULE_OF_SETTINGS, SUCCESS_RULE, rule_in_force
from tests.helpers import cli


def test_the_papers_settings_give_the_papers_sentence():
    assert rule_in_force(EstimatorConfig()) == SUCCESS_RULE
    for words in ("sqrt(trace P) <= 10 mm", "within 35 steps", "within 15 mm of the truth"):      # paper V-D
        assert words in SUCCESS_RULE


def test_another_config_gives_its_own_rule():
    rule = rule_in_force(EstimatorConfig(stop_rule="unimodal", stop_spread_mm=4, max_steps=20, fail_error_mm=8))
    for words in ("sqrt(trace P) <= 4 mm and the cloud is one mode", "within 20 steps", "within 8 mm of the truth"):
        assert words in rule
    assert "35" not in rule and "15 mm" not in rule and "10 mm" not in rule


def test_a_tables_legend_states_its_runs_rule(capsys, tmp_path):
    code, _, err = cli(capsys, "table1", "--backend", "model", "--conditions", "small-steel-fresh", "--trials", "1",
                       "--particles", "200", "--controller", "random-walk", "--no-progress", "--out",
                       str(tmp_path / "o"), "--set", "max_steps=6", "--set", "fail_error_mm=12")
    assert code == 0, err
    md = " ".join((tmp_path / "o" / "table1.md").read_text(encoding="utf-8").split())
    assert "(sqrt(trace P) <= 10 mm) within 6 steps with its estimate within 12 mm of the truth" in md
    assert "35 steps" not in md


@pytest.mark.parametrize("command", ["locate", "demo", "table1", "table2", "evaluate"])
def test_help_speaks_of_the_settings_rule(capsys, command):
    code, out, _ = cli(capsys, command, "--help")
    text = " ".join(out.split())
    assert code == 0 and " ".join(RULE_OF_SETTINGS.split()) in text
    assert "within 35 steps" not in text
