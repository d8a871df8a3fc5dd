"""A real gantry with the simulated board: ``virtual-rig --only board --follow RIG.toml``.

The "real" controller here is the simulated one on its own pseudo-terminal, with its own world (it
stands for the gantry and nothing else); the twin behind the virtual board must follow it through the
relay, so that the board reads the twin where the real carriage stopped."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import pytest

from electrolocation.hardware.config import load_rig_config
from electrolocation.hardware.grbl_sim import GrblQuirks
from electrolocation.hardware.rig import RigBackend
from tests.helpers import PATIENT, run_cli, serve_grbl, spawn_virtual_rig
from electrolocation.hardware.virtual import VIRTUAL_FRAME, VirtualRig
from electrolocation.models.scene import load_scene
from electrolocation.twin.model_backend import ModelBackend

ROOT = Path(__file__).resolve().parents[2]


class Gantry:
    """The gantry's own world: a carriage anywhere on the table (it senses nothing)."""

    def __init__(self, limits):
        self.limits = limits
        self.xy = np.zeros(2)

    def position(self):
        return self.xy.copy()

    def move_to(self, xy):
        self.xy = np.asarray(xy, float)
        return self.xy.copy()


@pytest.fixture(scope="module")
def scene():
    # transport only: the ideal twin (an imperfect one evolves with the carriage's path and the run's
    # clock, which homing, whole-step targets and the followed status reports rightly change)
    return load_scene("small-delrin-fresh").as_ideal()


@pytest.fixture
def real_gantry(scene, tmp_path):
    """A controller on a pseudo-terminal, and a rig config for it (the virtual rig's frame and limits)."""
    world = Gantry(scene.tank_box)
    sim, dev, _ = serve_grbl(backend=world, frame=VIRTUAL_FRAME, settings={130: 800.0, 131: 800.0}, homed=True,
                             quirks=GrblQuirks(alarm_pause_s=0.1), client=False, name="real-gantry")
    probe = VirtualRig(ModelBackend(scene, np.random.default_rng(0)), gain=scene.amplifier.gain, gantry=False,
                       board=False)
    path = tmp_path / "real-rig.toml"
    probe.write_config(path, gantry_port=dev.path, board_port="/dev/null", **PATIENT)
    yield world, sim, path
    dev.close()


def test_the_twin_follows_the_real_carriage_and_the_board_reads_it_there(scene, real_gantry):
    world, sim, path = real_gantry
    twin = ModelBackend(scene, np.random.default_rng(5))
    ref = ModelBackend(scene, np.random.default_rng(5))
    with VirtualRig(twin, gain=scene.amplifier.gain, follow=load_rig_config(path)) as vr:
        assert vr.grbl is None and vr.relay is not None            # no simulated controller here
        rig = RigBackend(vr.config(), scene=scene)
        try:
            for target in ([0.012, -0.02], [-0.03, 0.025]):
                reached = rig.move_to(target)
                assert reached == pytest.approx(target, abs=1e-6)
                assert world.xy == pytest.approx(target, abs=1e-9)      # the real carriage went there
                assert twin.position() == pytest.approx(target, abs=1e-9)   # and the twin with it
                ref.move_to(target)
                assert rig.measure(4).readings_v.tolist() == ref.measure(4).readings_v.tolist()
            assert vr.relay.reports >= 4 and vr.relay.clipped == 0
            assert any(line.startswith("G53 G1") for line in sim.log.lines)   # the real one was driven
        finally:
            rig.close()


def test_virtual_rig_follow_from_the_command_line(scene, real_gantry, tmp_path):
    from electrolocation.lab.commands.rig import _world
    world, sim, path = real_gantry
    out = tmp_path / "rehearsal.toml"
    proc, _, printed = spawn_virtual_rig("small-delrin-fresh", "--backend", "model", "--ideal", "--follow", str(path),
                                         "--write-config", str(out))
    try:
        assert out.exists(), printed
        assert any("relay to" in p for p in printed)
        cfg = load_rig_config(out)
        assert cfg.frame == load_rig_config(path).frame            # the real rig's frame and limits
        rig = RigBackend(cfg, scene=scene)
        try:
            rig.move_to([0.02, 0.01])
            assert world.xy == pytest.approx([0.02, 0.01], abs=1e-9)
            got = rig.measure(3).readings_v
        finally:
            rig.close()
        ref = _world(argparse.Namespace(backend="model", seed=0), scene)   # the world virtual-rig built
        ref.move_to([0.02, 0.01])
        assert got.tolist() == ref.measure(3).readings_v.tolist()
    finally:
        proc.terminate()
        proc.wait(10)


def test_follow_needs_a_readable_rig_config_and_not_only_gantry(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    def run(*a):
        return run_cli("virtual-rig", "small-delrin-fresh", "--backend", "model", *a, env=env, cwd=ROOT, timeout=60)
    p = run("--follow", str(tmp_path / "missing.toml"))
    assert p.returncode == 2 and "missing.toml" in p.stderr
    p = run("--follow", str(tmp_path / "missing.toml"), "--only", "gantry")
    assert p.returncode == 2 and "--only gantry" in p.stderr


def test_virtual_rig_only_board_without_follow_says_its_readings_cannot_follow():
    proc, ports, _ = spawn_virtual_rig("small-delrin-fresh", "--backend", "model", "--only", "board")
    proc.terminate()
    _, err = proc.communicate(timeout=30)
    assert "--only board without --follow" in err and "cannot follow a real gantry" in err
    assert len([line for line in err.splitlines() if "warning" in line]) == 1


def test_rig_check_measure_warns_of_a_board_whose_readings_do_not_follow_the_gantry(scene, tmp_path, capsys):
    """The gantry moves one world, the board reads another whose carriage never moves (what
    `virtual-rig --only board` without --follow serves in front of a real gantry): rig-check --measure
    says so in one line. With the board reading the gantry's own world (near the target, where a
    5-10 mm move changes the reading by far more than its noise), nothing is said."""
    from tests.helpers import cli
    gantry_world = ModelBackend(scene, np.random.default_rng(1))
    still_world = ModelBackend(scene, np.random.default_rng(2))
    with VirtualRig(gantry_world, gain=scene.amplifier.gain, homed=True, board=True) as moving, \
            VirtualRig(still_world, gain=scene.amplifier.gain, homed=True, gantry=False) as still:
        apart, together = tmp_path / "apart.toml", tmp_path / "together.toml"
        moving.write_config(apart, board_port=still.board_path, **PATIENT)
        moving.write_config(together, **PATIENT)
        for extra in (("--goto", "10,10"), ()):        # a --goto, or rig-check's own probe move and back
            code, out, err = cli(capsys, "rig-check", str(apart), *extra, "--measure", "10")
            assert code == 0, err
            warned = [line for line in out.splitlines() if "did not change while the carriage moved" in line]
            assert len(warned) == 1 and "--follow" in warned[0], out
            code, out, err = cli(capsys, "rig-check", str(together), *extra, "--measure", "10")
            assert code == 0, err
            assert "did not change" not in out, out
