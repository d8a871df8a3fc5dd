"""The accuracy options on the command line: --profile, --stop-mm, --stop-rule, --gains, --jitter,
--controller info-gain. Bad values exit 2 with one line before any work; the precise profile runs."""

from __future__ import annotations

import json

import pytest

from tests.helpers import cli



BAD = [
    (["--stop-mm", "0"], "--stop-mm"),
    (["--stop-mm", "-1"], "--stop-mm"),
    (["--stop-mm", "nan"], "--stop-mm"),
    (["--stop-mm", "ten"], "--stop-mm"),
    (["--stop-rule", "median"], "--stop-rule"),
    (["--profile", "fastest"], "--profile"),
    (["--gains", "0.1"], "must include 1"),
    (["--gains", "1,0"], "> 0"),
    (["--gains", "1,1"], "repeated"),
    (["--gains", "1,x"], "--gains"),
    (["--gains", "1,0.5,0.2,0.1,0.05"], "at most"),
    (["--jitter", "wide"], "--jitter"),
    (["--controller", "info_gain"], "--controller"),
]


@pytest.mark.parametrize("command", ["locate", "demo", "table1", "table2"])
@pytest.mark.parametrize("extra,needle", BAD)
def test_bad_values_exit_2_with_one_line(capsys, tmp_path, command, extra, needle):
    if command in ("table1", "table2") and extra[0] == "--controller":
        extra = ["--controllers", "info-gain,bogus"]
        needle = "--controllers"
    head = [command, "large-delrin-fresh"] if command == "locate" else [command]
    out_opt = ["--out", str(tmp_path / "o")] if command != "locate" else []
    code, out, err = cli(capsys, *head, "--backend", "model", *out_opt, *extra)
    assert code == 2, (code, err)
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert needle in lines[0], lines[0]
    assert not (tmp_path / "o").exists()          # refused before any work


def test_gain_switching_with_one_image_file_says_what_it_needs(capsys, tmp_path):
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    path = model_image(load_scene("small-steel-fresh"), off_grid="baseline").save(tmp_path / "im.npz")
    code, out, err = cli(capsys, "locate", "small-steel-fresh", "--backend", "model", "--gains", "1,0.1",
                         "--image", str(path))
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "no electric image for gain" in err and "one npz per gain" in err


def test_locate_with_the_precise_profile(capsys):
    code, out, err = cli(capsys, "locate", "small-steel-fresh", "--backend", "model", "--profile", "precise",
                         "--particles", "400", "--start", "20,-10", "--json", "--image", "model")
    assert code == 0, err
    rec = json.loads(out)
    assert rec["profile"] == "precise" and rec["controller"] == "info-gain"
    assert rec["stop_rule"] == "unimodal" and rec["jitter"] == "adaptive" and rec["gain_factors"] == [1.0, 0.1]
    assert len(rec["gains"]) == rec["steps"] and rec["crb_mm"] > 0 and rec["crb_belief_mm"] > 0
    # an option given wins over the profile's value
    code, out, err = cli(capsys, "locate", "small-steel-fresh", "--backend", "model", "--profile", "precise",
                         "--particles", "400", "--start", "20,-10", "--json", "--image", "model",
                         "--controller", "expected-variance", "--gains", "1", "--stop-mm", "4")
    rec = json.loads(out)
    assert rec["controller"] == "expected-variance" and rec["gain_factors"] == [1.0] and rec["stop_mm"] == 4.0
    assert "gains" not in rec and rec["stop_rule"] == "unimodal"


@pytest.mark.slow
def test_table1_with_the_precise_profile_records_an_image_per_gain(capsys, tmp_path):
    out = tmp_path / "t"
    code, text, err = cli(capsys, "table1", "--backend", "model", "--profile", "precise", "--trials", "1",
                          "--particles", "300", "--conditions", "small-steel-fresh", "--out", str(out),
                          "--no-progress")
    assert code == 0, err
    assert (out / "images" / "small-steel-fresh.npz").exists()
    assert (out / "images" / "small-steel-fresh-gain0.1.npz").exists()
    rows = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert [r["controller"] for r in rows] == ["info-gain"]
    assert rows[0]["gain_factors"] == [1.0, 0.1] and rows[0]["stop_mm"] == 1.5 and rows[0]["crb_mm"] > 0
    assert "Median error/CRB" in (out / "table1.md").read_text()
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["stop_rule"] == "unimodal" and manifest["gain_factors"] == [1.0, 0.1]
    # a resume with other settings is refused (the manifest holds them)
    code, text, err = cli(capsys, "table1", "--backend", "model", "--trials", "1", "--particles", "300",
                          "--conditions", "small-steel-fresh", "--out", str(out), "--no-progress", "--resume")
    assert code == 2 and "stop_rule" in err
