"""The accuracy settings on the command line: --profile, --set stop_spread_mm/stop_rule/gain_factors/
jitter/depth_sd_mm/image_step_mm, --controller info-gain. Bad values exit 2 with one line before any work; the precise profile runs."""

from __future__ import annotations

import json

import pytest

from tests.helpers import cli



BAD = [
    (["--set", "stop_spread_mm=0"], "stop_spread_mm"),
    (["--set", "stop_spread_mm=-1"], "stop_spread_mm"),
    (["--set", "stop_spread_mm=nan"], "stop_spread_mm"),
    (["--set", "stop_spread_mm=inf"], "a finite number > 0"),
    (["--set", "stop_spread_mm=ten"], "stop_spread_mm"),
    (["--set", "stop_rule=median"], "stop_rule"),
    (["--profile", "fastest"], "--profile"),
    (["--set", "gain_factors=0.1"], "must include 1"),
    (["--set", "gain_factors=1,0"], "> 0"),
    (["--set", "gain_factors=1,1"], "repeated"),
    (["--set", "gain_factors=1,x"], "gain_factors"),
    (["--set", "gain_factors=1,0.5,0.2,0.1,0.05"], "at most"),
    (["--set", "jitter=wide"], "jitter"),
    (["--controller", "info_gain"], "--controller"),
    (["--set", "depth_sd_mm=-1"], "depth_sd_mm"),
    (["--set", "depth_sd_mm=nan"], "depth_sd_mm"),
    (["--set", "depth_sd_mm=one"], "depth_sd_mm"),
    (["--set", "image_step_mm=-1"], "image_step_mm"),
    (["--set", "image_step_mm=one"], "image_step_mm"),
    (["--set", "image_step_mm=8"], "coarser than the grid of the image"),
    (["--set", "image_step_mm=0.1"], ">= 0.25 mm"),
]


@pytest.mark.parametrize("command", ["locate", "demo", "table1", "table2"])
@pytest.mark.parametrize("extra,needle", BAD)
def test_bad_values_exit_2_with_one_line(capsys, tmp_path, command, extra, needle):
    if command in ("table1", "table2") and extra[0] == "--controller":
        extra = ["--controllers", "info-gain,bogus"]       # the old spelling, an alias of --controller
        needle = "--controller"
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
    code, out, err = cli(capsys, "locate", "small-steel-fresh", "--backend", "model", "--set", "gain_factors=1,0.1",
                         "--image", str(path))
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "no electric image for gain" in err and "one npz per gain" in err


def test_locate_with_the_precise_profile(capsys):
    code, out, err = cli(capsys, "locate", "small-steel-fresh", "--backend", "model", "--profile", "precise",
                         "--particles", "400", "--start", "20,-10", "--json", "--image", "model")
    assert code == 0, err
    rec = json.loads(out)
    assert rec["profile"] == "precise" and rec["controller"] == "info-gain"
    assert rec["stop_rule"] == "unimodal" and rec["jitter"] == "move" and rec["gain_factors"] == [1.0, 0.1]
    assert len(rec["gains"]) == rec["steps"] and rec["crb_mm"] > 0 and rec["crb_belief_mm"] > 0
    # an option given wins over the profile's value
    code, out, err = cli(capsys, "locate", "small-steel-fresh", "--backend", "model", "--profile", "precise",
                         "--particles", "400", "--start", "20,-10", "--json", "--image", "model",
                         "--controller", "expected-variance", "--set", "gain_factors=1", "--set", "stop_spread_mm=4")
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
    assert rows[0]["gain_factors"] == [1.0, 0.1] and rows[0]["stop_mm"] == 0.35 and rows[0]["crb_mm"] > 0
    md = (out / "table1.md").read_text()
    assert "Median error/CRB" in md
    # the legend's success rule is this run's stop rule, not the paper's 10 mm
    assert "if it stops (sqrt(trace P) <= 0.35 mm and the cloud is one mode)" in md and "<= 10 mm" not in md
    # min-variance does not run: the default recording is the first controller's first trial
    assert (out / "recordings" / "small-steel-fresh.rrd").exists()
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["estimator"]["stop_rule"] == "unimodal" and manifest["estimator"]["gain_factors"] == [1.0, 0.1]
    # a resume with other settings is refused (the manifest holds them)
    code, text, err = cli(capsys, "table1", "--backend", "model", "--trials", "1", "--particles", "300",
                          "--conditions", "small-steel-fresh", "--out", str(out), "--no-progress", "--resume")
    assert code == 2 and "stop_rule" in err


def test_locate_with_the_targets_height_in_the_belief(capsys):
    """--depth-sd: the result carries the height's prior, its estimate and the bound with it; the
    precise profile turns it on at 1 mm, --depth-sd 0 (or the paper profile) leaves it off."""
    args = ["locate", "large-delrin-fresh", "--backend", "model", "--particles", "400",
            "--start", "20,-10", "--json", "--image", "model"]
    code, out, err = cli(capsys, *args, "--profile", "precise")
    assert code == 0, err
    rec = json.loads(out)
    assert rec["depth_sd_mm"] == 1.0 and -3.0 <= rec["depth_mm"] <= 3.0
    assert rec["crb_height_mm"] >= rec["crb_mm"] > 0           # an unknown nuisance never lowers the bound
    code, out, err = cli(capsys, *args, "--set", "depth_sd_mm=0.5")
    assert code == 0, err
    rec = json.loads(out)
    assert rec["depth_sd_mm"] == 0.5 and -1.5 <= rec["depth_mm"] <= 1.5 and rec["controller"] == "min-variance"
    for extra in (["--profile", "precise", "--set", "depth_sd_mm=0"], []):
        code, out, err = cli(capsys, *args, *extra)
        assert code == 0, err
        rec = json.loads(out)
        assert "depth_mm" not in rec and "crb_height_mm" not in rec


@pytest.mark.parametrize("extra,needle", [
    (["global-six-cylinders"], "is a map"),
    (["large-delrin-fresh", "--set", "clutter=ignore"], "do not combine"),
])
def test_the_targets_height_is_refused_where_it_cannot_apply(capsys, extra, needle):
    code, out, err = cli(capsys, "locate", *extra, "--backend", "model", "--set", "depth_sd_mm=1")
    assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err


def test_table2_refuses_the_height_before_any_work(capsys, tmp_path):
    code, out, err = cli(capsys, "table2", "--backend", "model", "--set", "depth_sd_mm=1", "--trials", "1",
                         "--out", str(tmp_path / "t"), "--no-progress")
    assert code == 2 and "is a map" in err, err
    assert not (tmp_path / "t" / "trials.jsonl").exists()


@pytest.mark.slow
def test_table1_with_the_height_records_it_and_resumes_only_with_it(capsys, tmp_path):
    out = tmp_path / "t"
    base = ["table1", "--backend", "model", "--trials", "1", "--particles", "300", "--conditions",
            "large-delrin-fresh", "--controllers", "min-variance", "--out", str(out), "--no-progress"]
    code, text, err = cli(capsys, *base, "--set", "depth_sd_mm=1")
    assert code == 0, err
    rows = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert rows[0]["depth_sd_mm"] == 1.0 and "depth_mm" in rows[0]
    assert json.loads((out / "run.json").read_text())["estimator"]["depth_sd_mm"] == 1.0
    code, text, err = cli(capsys, *base, "--resume")
    assert code == 2 and "depth_sd_mm" in err


def test_the_study_runs_arms_with_the_height_and_reports_its_bound():
    """bench/bench_accuracy.py: --depth on adds '.depth' arms; their rows carry the median of
    error / crb_height_mm beside error / crb_mm (medians of three made-up trials, by hand)."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    import bench_accuracy as ba
    arms = ba.arms_for(["info-gain"], ["unimodal"], [True], paper=False, depth=(False, True), depth_sd_mm=0.5)
    assert [a.label for a in arms] == ["info-gain.unimodal.gains.move", "info-gain.unimodal.gains.depth0.5.move"]
    assert [a.config.depth_sd_mm for a in arms] == [0.0, 0.5]
    trials = [dict(arm=arms[1].label, condition="large-delrin-fresh", error_mm=e, crb_mm=c, crb_height_mm=h,
                   steps=6, success=True, stopped=True)
              for e, c, h in ((1.0, 0.5, 1.0), (0.6, 0.4, 0.6), (2.0, 0.5, 0.8))]
    rows = {r["group"]: r for r in ba.summarise(trials, arms)}
    assert rows["all"]["median_ratio"] == pytest.approx(2.0)          # 2.0, 1.5, 4.0
    assert rows["all"]["median_ratio_height"] == pytest.approx(1.0)   # 1.0, 1.0, 2.5
    md = ba.markdown(ba.summarise(trials, arms), arms, size_note="3 trials", precise_label="")
    assert "height sd 0.5 mm" in md and "1.00 with the height unknown" in md


def test_the_precise_profiles_height_is_left_off_for_a_map_with_a_note(capsys):
    code, out, err = cli(capsys, "locate", "global-six-cylinders", "--backend", "model", "--profile", "precise",
                         "--particles", "300", "--json", "--image", "model", "--start", "10,10")
    assert code == 0, err
    assert "height in the belief is left off" in err and "depth_mm" not in json.loads(out)


def test_the_height_with_an_image_file_that_names_no_scene_and_a_wide_prior(capsys, tmp_path):
    """An npz without its scene takes the run's; a prior far wider than the tank allows is cut
    where the target would touch the electrodes (3 mm above a Table I target) or the floor."""
    import numpy as np
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    im = model_image(load_scene("large-delrin-fresh"), off_grid="baseline")
    path = tmp_path / "noscene.npz"
    np.savez(path, x_mm=im.x_m * 1e3, y_mm=im.y_m * 1e3, ave_v=im.ave_v, var_v=im.var_v)
    base = ["locate", "large-delrin-fresh", "--backend", "model", "--particles", "300", "--start", "20,-10",
            "--json"]
    code, out, err = cli(capsys, *base, "--set", "depth_sd_mm=1", "--image", str(path))
    assert code == 0, err
    assert json.loads(out)["depth_sd_mm"] == 1.0
    code, out, err = cli(capsys, *base, "--set", "depth_sd_mm=50", "--image", "model")
    assert code == 0, err
    assert -77.0 < json.loads(out)["depth_mm"] <= 3.0 + 1e-9


def test_locate_with_the_refined_image(capsys):
    """--image-step: the precise profile refines the image to 1 mm, and says so in the record;
    --image-step 0 (or the paper profile) leaves the image as it is; a step given by hand wins."""
    args = ["locate", "small-steel-fresh", "--backend", "model", "--particles", "400",
            "--start", "20,-10", "--json", "--image", "model"]
    code, out, err = cli(capsys, *args, "--profile", "precise")
    assert code == 0, err
    rec = json.loads(out)
    assert rec["image_step_mm"] == 1.0 and rec["depth_sd_mm"] == 1.0
    code, out, err = cli(capsys, *args, "--set", "image_step_mm=2")
    assert code == 0, err
    rec = json.loads(out)
    assert rec["image_step_mm"] == 2.0 and rec["controller"] == "min-variance"
    for extra in (["--profile", "precise", "--set", "image_step_mm=0"], []):
        code, out, err = cli(capsys, *args, *extra)
        assert code == 0, err
        assert "image_step_mm" not in json.loads(out)


def test_the_refined_image_is_refused_with_clutter_and_the_profile_refines_a_maps_image(capsys, tmp_path):
    code, out, err = cli(capsys, "locate", "large-delrin-fresh", "--backend", "model", "--set", "image_step_mm=1",
                         "--set", "clutter=ignore")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "do not combine" in err, err
    code, out, err = cli(capsys, "locate", "global-six-cylinders", "--backend", "model", "--profile", "precise",
                         "--particles", "300", "--json", "--image", "model", "--start", "10,10")
    assert code == 0, err
    rec = json.loads(out)
    assert "refined image is left off" not in err and rec["image_step_mm"] == 1.0 and rec["jitter"] == "move"
    assert "height in the belief is left off" in err and "depth_sd_mm" not in rec


def test_the_refined_image_is_checked_against_an_image_files_own_grid(capsys, tmp_path):
    """A file's own grid counts, not the scene's: an 8 mm file takes a 6 mm step, a 2 mm file
    refuses 3 mm, a file with uneven cells refuses any step given by hand, in one line; for the
    precise profile's 1 mm the file that cannot take it (uneven, or finer already) runs as it is,
    with a note."""
    from dataclasses import replace

    import numpy as np
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    scene = load_scene("large-delrin-fresh")
    coarse = model_image(scene, off_grid="baseline", step_m=8e-3).save(tmp_path / "c.npz")
    fine = model_image(scene, off_grid="baseline", step_m=2e-3).save(tmp_path / "f.npz")
    finer = model_image(scene, off_grid="baseline", step_m=0.5e-3, half_width_m=0.03).save(tmp_path / "ff.npz")
    im = model_image(scene, off_grid="baseline")
    uneven = replace(im, x_m=np.concatenate([im.x_m[:-1], [im.x_m[-1] + 1e-3]])).save(tmp_path / "u.npz")
    base = ["locate", "large-delrin-fresh", "--backend", "model", "--particles", "300", "--start", "20,-10", "--json"]
    code, out, err = cli(capsys, *base, "--image", str(coarse), "--set", "image_step_mm=6")
    assert code == 0 and json.loads(out)["image_step_mm"] == 6.0, err
    code, out, err = cli(capsys, *base, "--image", str(fine), "--set", "image_step_mm=3")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "the image file" in err and "(2 mm)" in err, err
    code, out, err = cli(capsys, *base, "--image", str(uneven), "--set", "image_step_mm=1")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "not evenly spaced along x" in err, err
    for path in (uneven, finer):
        code, out, err = cli(capsys, *base, "--image", str(path), "--profile", "precise", "--set", "gain_factors=1")
        assert code == 0, err
        assert "refined image is left off" in err and "image_step_mm" not in json.loads(out), err


def test_locate_and_a_table_trial_use_the_refined_image(capsys, tmp_path):
    """Refining the 4 mm model image to 1 mm gives the model image at 1 mm exactly, so a run on
    the refined image is the run on a 1 mm model image file, reading for reading; and the same
    for a table's trial."""
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.lab.trial import TrialSpec, run_spec
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    scene = load_scene("small-steel-fresh")
    path = model_image(scene, step_m=1e-3).save(tmp_path / "m1.npz")
    base = ["locate", "small-steel-fresh", "--backend", "model", "--particles", "400", "--start", "15,-10",
            "--json", "--seed", "3"]
    code, out, err = cli(capsys, *base, "--image", "model", "--set", "image_step_mm=1")
    assert code == 0, err
    refined_run = json.loads(out)
    code, out, err = cli(capsys, *base, "--image", str(path))
    assert code == 0, err
    file_run = json.loads(out)
    assert refined_run.pop("image_step_mm") == 1.0
    for rec in (refined_run, file_run):
        rec.pop("timing", None)
        rec.pop("time_s", None)
    keys = ("error_mm", "estimate_mm", "path_mm", "steps", "crb_mm", "readings_v")
    assert {k: refined_run.get(k) for k in keys} == {k: file_run.get(k) for k in keys}
    assert refined_run["path_mm"] and len(refined_run["path_mm"]) > 1
    spec = dict(condition="small-steel-fresh", start_index=0, start_mm=(15.0, -10.0), seed=(3, 1), backend="model",
                scene_obj=scene)
    cfg = EstimatorConfig(controller="min-variance", n_particles=300)
    a = run_spec(TrialSpec(**spec, config=EstimatorConfig(**{**cfg.to_dict(), "image_step_mm": 1.0}),
                           image_obj=model_image(scene)))
    b = run_spec(TrialSpec(**spec, config=cfg, image_obj=model_image(scene, step_m=1e-3)))
    assert a.pop("image_step_mm") == 1.0
    assert {k: a[k] for k in keys if k in a} == {k: b[k] for k in keys if k in b} and a["path_mm"]


@pytest.mark.slow
def test_table1_with_the_refined_image_records_it_and_resumes_only_with_it(capsys, tmp_path):
    """run.json holds the config as written, image_step_mm 0 without the refinement; a resume with
    it is refused, and a folder made with it records it and refuses one without."""
    base = ["table1", "--backend", "model", "--trials", "1", "--particles", "300", "--conditions",
            "small-steel-fresh", "--controllers", "min-variance", "--no-progress"]
    plain, fine = tmp_path / "plain", tmp_path / "fine"
    code, text, err = cli(capsys, *base, "--out", str(plain))
    assert code == 0, err
    assert json.loads((plain / "run.json").read_text())["estimator"]["image_step_mm"] == 0.0
    assert "image_step_mm" not in json.loads((plain / "trials.jsonl").read_text().splitlines()[0])
    code, text, err = cli(capsys, *base, "--out", str(plain), "--resume", "--set", "image_step_mm=1")
    assert code == 2 and "image_step_mm" in err
    code, text, err = cli(capsys, *base, "--out", str(fine), "--set", "image_step_mm=1")
    assert code == 0, err
    rows = [json.loads(line) for line in (fine / "trials.jsonl").read_text().splitlines()]
    assert rows[0]["image_step_mm"] == 1.0
    assert json.loads((fine / "run.json").read_text())["estimator"]["image_step_mm"] == 1.0
    code, text, err = cli(capsys, *base, "--out", str(fine), "--resume")
    assert code == 2 and "image_step_mm" in err


def test_the_study_runs_arms_with_the_refined_image():
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    import bench_accuracy as ba
    arms = ba.arms_for(["info-gain"], ["unimodal"], [True], paper=False, depth=(True,), refine=(False, True),
                       image_step_mm=0.5)
    assert [a.label for a in arms] == ["info-gain.unimodal.gains.depth.move",
                                         "info-gain.unimodal.gains.depth.fine0.5.move"]
    assert [a.config.image_step_mm for a in arms] == [0.0, 0.5]
    assert ba.profile_label().endswith(".depth.fine.move")
    trials = [dict(arm=arms[1].label, condition="small-steel-fresh", error_mm=0.5, crb_mm=0.25, steps=6,
                   success=True, stopped=True)]
    md = ba.markdown(ba.summarise(trials, arms), arms, size_note="1 trial", precise_label="")
    assert "image refined to 0.5 mm" in md and "resample-move" in md
