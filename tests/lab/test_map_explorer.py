"""``map --explorer information|raster``: the map's explorer, under its own name (``--controller``
is the estimator's setting everywhere else). The former ``map --controller`` still works with one
warning line naming the new option; both together are refused in one line before any work."""

from argparse import Namespace

from electrolocation.lab.commands.mapping import EXPLORERS, explorer_of
from tests.helpers import cli


def test_the_explorers_are_the_maps():
    from electrolocation.lab.mapping import MAP_CONTROLLERS
    assert EXPLORERS == MAP_CONTROLLERS


def test_explorer_and_its_former_name(capsys):
    assert explorer_of(Namespace(explorer=None, old_explorer=None)) == "information"      # the default
    assert explorer_of(Namespace(explorer="raster", old_explorer=None)) == "raster"
    assert capsys.readouterr().err == ""
    assert explorer_of(Namespace(explorer=None, old_explorer="raster")) == "raster"
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and "--explorer raster" in lines[0] and lines[0].startswith("warning:")


def test_both_names_are_refused_in_one_line(capsys):
    code, out, err = cli(capsys, "map", "capsule-steel-fresh", "--explorer", "raster", "--controller", "raster")
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "--explorer alone" in lines[0], err
    assert out == ""


def test_help_names_the_explorer(capsys):
    code, out, _ = cli(capsys, "map", "--help")
    text = " ".join(out.split())
    assert code == 0 and "--explorer {information,raster}" in text and "former name of --explorer" in text
