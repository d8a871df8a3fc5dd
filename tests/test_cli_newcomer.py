"""What a new user hit (issue 32): negative seeds, damaged images, silent overwrites, options
that were ignored, output that was not JSON, and messages that misled."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import cli

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_work(monkeypatch):
    """Fails the test if a survey, a localisation, a map or a table starts."""
    import electrolocation.estimator.loop as loop
    import electrolocation.estimator.survey as survey
    import electrolocation.lab.executors as executors
    import electrolocation.lab.mapping as mapping

    def refuse(*a, **k):
        raise AssertionError("work started before the input was checked")
    monkeypatch.setattr(survey, "record_image", refuse)
    monkeypatch.setattr(loop, "localise", refuse)
    monkeypatch.setattr(executors, "run_keyed", refuse)
    monkeypatch.setattr(mapping, "run_map", refuse)


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ----------------------------------------------------------------- 2. a negative seed

@pytest.mark.parametrize("argv", [
    ["reading", "large-delrin-fresh", "--at", "0,0"],
    ["locate", "large-delrin-fresh", "--backend", "model"],
    ["demo", "--backend", "model", "--out", "{tmp}/d"],
    ["image", "large-delrin-fresh", "--backend", "model", "--out", "{tmp}/i.npz"],
    ["map", "global-six-cylinders"],
    ["virtual-rig", "small-delrin-fresh", "--backend", "model"],
    ["table1", "--backend", "model", "--trials", "1", "--out", "{tmp}/t"],
    ["table2", "--backend", "model", "--trials", "1", "--out", "{tmp}/t"],
    ["evaluate", "min-variance", "--out", "{tmp}/e"],
])
def test_a_negative_seed_is_refused_in_one_line_before_any_work(capsys, tmp_path, no_work, argv):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code, out, err = cli(capsys, *argv, "--seed", "-1")
    line = _one_line(err)
    assert code == 2 and "--seed" in line and ">= 0" in line and "-1" in line
    assert list(tmp_path.iterdir()) == []          # no run.json, failed.jsonl or image left behind


# ----------------------------------------------------------------- 3. a damaged image

def _damaged_images(tmp_path) -> dict[str, str]:
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import model_image
    good = model_image(load_scene("large-delrin-fresh")).save(tmp_path / "good.npz")
    data = Path(good).read_bytes()
    corrupt = bytearray(data)
    i = len(corrupt) // 3
    corrupt[i:i + 64] = bytes(64)                   # inside a member: the zip's CRC no longer matches
    files = {"truncated": data[:len(data) // 2], "corrupted": bytes(corrupt), "empty": b""}
    out = {}
    for name, blob in files.items():
        (tmp_path / f"{name}.npz").write_bytes(blob)
        out[name] = str(tmp_path / f"{name}.npz")
    return out


@pytest.mark.parametrize("damage", ["truncated", "corrupted", "empty"])
@pytest.mark.parametrize("argv", [
    ["locate", "large-delrin-fresh", "--backend", "model", "--image"],
    ["demo", "--backend", "model", "--out", "{tmp}/d", "--image"],
    ["calibrate", "large-delrin-fresh", "--image"],
])
def test_a_damaged_image_is_refused_in_one_line(capsys, tmp_path, no_work, damage, argv):
    path = _damaged_images(tmp_path)[damage]
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code, _, err = cli(capsys, *argv, path)
    line = _one_line(err)
    assert code == 2 and path in line and "damaged" in line
    assert not (tmp_path / "d").exists()
