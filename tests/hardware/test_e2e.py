"""End to end over real serial ports: ``virtual-rig`` in one process, the CLI against it in another."""

from __future__ import annotations

import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from electrolocation.estimator.image import ElectricImage

from electrolocation.twin.images import model_image
from tests import helpers
from tests.helpers import PATIENT, spawn_virtual_rig

ROOT = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def start_virtual_rig(scene: str, config: Path, seed: int, backend: str = "model", *extra) -> subprocess.Popen:
    p, _, _ = spawn_virtual_rig(scene, "--backend", backend, "--seed", str(seed), "--write-config", str(config),
                                *extra)
    assert config.exists()
    return p


def run_cli(*args, **kw):
    """The shared runner (tests.helpers.run_cli) from the repository, with it first on PYTHONPATH."""
    return helpers.run_cli(*args, env=ENV, cwd=ROOT, **kw)


@pytest.mark.slow
def test_image_through_the_virtual_rig_equals_the_direct_backend(tmp_path):
    # Same seed on both sides: the rig's readings are the backend's own, carried as exact decimal
    # text over the sensor protocol, and every grid point (20 mm multiples) is exact at GRBL's 0.001 mm;
    # only the mm <-> m round trip of the positions leaves a last-bit difference (~1e-15 relative).
    cfg = tmp_path / "rig.toml"
    proc = start_virtual_rig("small-delrin-fresh", cfg, 3, "model", "--ideal")   # transport only: the ideal twin
    try:
        common = ["image", "small-delrin-fresh", "--step-mm", "20", "--readings", "3", "--seed", "3",
                  "--no-progress", "--ideal"]
        rig = run_cli(*common, "--backend", "rig", "--rig", str(cfg), "--out", str(tmp_path / "rig.npz"))
        assert rig.returncode == 0, rig.stderr
    finally:
        proc.terminate()
        proc.wait(10)
    direct = run_cli(*common, "--backend", "model", "--out", str(tmp_path / "direct.npz"))
    assert direct.returncode == 0, direct.stderr
    a, b = ElectricImage.load(tmp_path / "rig.npz"), ElectricImage.load(tmp_path / "direct.npz")
    assert a.ave_v.shape == (5, 5)
    np.testing.assert_allclose(a.ave_v, b.ave_v, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.var_v, b.var_v, rtol=1e-12)


def test_rig_backend_needs_a_config(tmp_path):
    p = run_cli("image", "small-delrin-fresh", "--backend", "rig", "--out", str(tmp_path / "x.npz"))
    assert p.returncode != 0 and "--rig" in p.stderr


def test_sense_move_sequence_through_the_virtual_rig_matches_the_direct_twin():
    # The same moves and measurements, with the same seed, on the MuJoCo twin directly and on the twin
    # behind the virtual rig's serial ports (started homed: homing would take the carriage away). The
    # rig reports GRBL's step counters: the target on whole steps (1/80 mm), printed to 0.001 mm. The
    # twin behind it is sent to that step position, so the two twins' carriages differ by at most half a
    # step (the commanded targets) plus both settling errors (0.1 mm tolerance each); the readings differ
    # by at most what that position difference can change: |grad v| * |dxy|, the gradient taken from
    # the field model by central differences (the noise draws are the same on both sides).
    from electrolocation.hardware.rig import RigBackend
    from electrolocation.hardware.virtual import VirtualRig
    from electrolocation.twin.backend import TwinBackend
    from electrolocation.twin.electronics import Electronics
    from electrolocation.twin.field import FieldModel
    from electrolocation.models.scene import load_scene

    scene = load_scene("small-steel-fresh").as_ideal()      # transport only: the ideal twin
    direct = TwinBackend(scene, np.random.default_rng(11))
    behind = TwinBackend(scene, np.random.default_rng(11))
    fm, el = FieldModel(scene), Electronics(scene.amplifier)
    rng = np.random.default_rng(2)
    try:
        with VirtualRig(behind, gain=scene.amplifier.gain, homed=True) as vr:
            rig = RigBackend(vr.config(**PATIENT, home=False), scene=scene)
            try:
                assert np.allclose(rig.position(), direct.position(), atol=1e-6)
                for _ in range(8):
                    target = np.clip(direct.position() + rng.uniform(-0.010, 0.010, 2), -0.045, 0.045)
                    a, reported = direct.move_to(target), rig.move_to(target)
                    assert np.abs(reported - target).max() <= (0.5 / 80 + 0.5e-3) * 1e-3, (reported, target)
                    b = behind.position()                            # where the rig's carriage really is
                    assert np.abs(a - b).max() <= (0.5 / 80) * 1e-3 + 2e-4 + 1e-9, (a, b)
                    ma, mb = direct.measure(5), rig.measure(5)
                    h = 1e-5
                    grad = [(fm.carriage_signal_v((a + d)[None])[0] - fm.carriage_signal_v((a - d)[None])[0]) / (2 * h)
                            for d in (np.array([h, 0.0]), np.array([0.0, h]))]
                    bound = scene.amplifier.gain * float(np.hypot(*grad)) * float(np.linalg.norm(a - b) + 1e-6) + 1e-9
                    assert np.abs(ma.readings_v - mb.readings_v).max() <= bound, (ma.readings_v, mb.readings_v, bound)
                    assert ma.saturated == mb.saturated or np.any(np.abs(np.abs(ma.readings_v) - el.amp.rail_v) < bound)
            finally:
                rig.close()
    finally:
        direct.close()
        behind.close()


def test_virtual_rig_quirk_option():
    from electrolocation.lab.commands.rig import _quirks
    q = _quirks(["idle_before_motion_s=0.05", "drop_status=3", "boot_banner=true", "version=1.1f",
                 "homing_cycles=Z,XY", "alarm_pause_s=0.1"])
    assert (q.idle_before_motion_s, q.drop_status, q.boot_banner, q.version) == (0.05, 3, True, "1.1f")
    assert (q.homing_cycles, q.alarm_pause_s) == ("Z,XY", 0.1)
    with pytest.raises(ValueError, match="homing_cycles"):
        _quirks(["homing_cycles=XQ"])
    p = run_cli("virtual-rig", "small-delrin-fresh", "--backend", "model", "--quirk", "nonsense=1")
    assert p.returncode == 2 and "nonsense" in p.stderr


class AsGrblReportsIt:
    """A backend seen the way GRBL 1.1 drives and reports it, through the same frame as the rig: a
    target is sent with 3 decimals (the client's G53 G1 X%.3f), moved to on whole steps (lround(mm x 80),
    $100 = $101 = 80 steps/mm), and the position reported is the step counters printed to 3 decimals,
    rounded half up on the magnitude (printFloat), not where the carriage settled. A target on the
    current step is no move (the planner drops the empty block)."""

    STEPS_PER_MM = 80

    def __init__(self, backend, frame):
        self.b, self.frame = backend, frame
        self._steps = self._to_steps(frame.to_machine_mm(backend.position()))

    def __getattr__(self, name):
        return getattr(self.b, name)

    def _to_steps(self, mm):
        return [int(math.copysign(math.floor(abs(v) * self.STEPS_PER_MM + 0.5), v)) for v in mm]

    def _tank(self, steps, printed: bool):
        mm = [s / self.STEPS_PER_MM for s in steps]
        if printed:
            mm = [math.copysign(math.floor(abs(v) * 1000 + 0.5), v) / 1000 for v in mm]
        return self.frame.to_tank_m(mm)

    def position(self):
        return self._tank(self._steps, printed=True)

    def move_to(self, xy):
        mm = self.frame.to_machine_mm(xy)
        steps = self._to_steps([float(f"{mm[0]:.3f}"), float(f"{mm[1]:.3f}")])
        if steps != self._steps:                   # a move shorter than a step does not move at all
            self._steps = steps
            self.b.move_to(self._tank(self._steps, printed=False))
        return self.position()


def test_localisation_through_the_virtual_rig_ends_at_the_direct_twins_estimate():
    # The sense-move loop on the MuJoCo twin directly, and on the same twin (same seed) behind the
    # virtual rig's two serial ports. The rig moves to whole steps and reports its step counters to
    # 0.001 mm, and the particle filter's resampling is a discontinuous function of the weights, so a
    # sub-micrometre position difference can change which particles survive (measured: the unrounded
    # twin ends 0.1 to 4 mm away). The reference is therefore the direct twin driven and seen the way
    # GRBL drives and reports it; the serial path must then add nothing at all: same steps, same path,
    # same estimate.
    from electrolocation.estimator.controllers import make_controller
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.estimator.loop import localise
    from electrolocation.hardware.rig import RigBackend
    from electrolocation.hardware.virtual import VIRTUAL_FRAME, VirtualRig
    from electrolocation.twin.backend import TwinBackend
    from electrolocation.models.scene import load_scene

    scene = load_scene("small-steel-fresh").as_ideal()      # transport only: the ideal twin
    image = model_image(scene)
    cfg = EstimatorConfig(n_particles=1000)
    for seed in (0, 1):
        start = scene.start_box.sample(np.random.default_rng(100 + seed), 1)[0]
        direct = TwinBackend(scene, np.random.default_rng(seed), start_xy_m=start)
        try:
            a = localise(AsGrblReportsIt(direct, VIRTUAL_FRAME), image, scene.prior_box,
                         make_controller("min-variance"), np.random.default_rng(1000 + seed), config=cfg,
                         truth_xy_m=scene.truth_xy_m)
        finally:
            direct.close()
        behind = TwinBackend(scene, np.random.default_rng(seed), start_xy_m=start)
        try:
            with VirtualRig(behind, gain=scene.amplifier.gain, homed=True) as vr:   # homing would move it
                rig = RigBackend(vr.config(**PATIENT, home=False), scene=scene)
                try:
                    b = localise(rig, image, scene.prior_box, make_controller("min-variance"),
                                 np.random.default_rng(1000 + seed), config=cfg, truth_xy_m=scene.truth_xy_m)
                finally:
                    rig.close()
        finally:
            behind.close()
        assert b.steps == a.steps >= 2
        np.testing.assert_allclose(b.path_m, a.path_m, atol=1e-9)
        np.testing.assert_allclose(b.estimate_m, a.estimate_m, atol=1e-9)   # far below the 1e-6 m resolution
        assert [r.tolist() for r in b.readings_v] == [r.tolist() for r in a.readings_v]


@pytest.mark.slow
def test_table1_runs_over_the_virtual_rig(tmp_path):
    cfg = tmp_path / "rig.toml"
    proc = start_virtual_rig("small-delrin-fresh", cfg, seed=2)
    try:
        out = tmp_path / "t1"
        r = run_cli("table1", "--backend", "rig", "--rig", str(cfg), "--trials", "1", "--conditions",
                    "small-delrin-fresh", "--out", str(out), "--no-progress", "--particles", "500")
        assert r.returncode == 0, r.stderr
        lines = (out / "trials.jsonl").read_text().splitlines()
        assert len(lines) == 2 and (out / "images" / "small-delrin-fresh.npz").exists()
        from tests.rrd_read import read_rrd
        from electrolocation.lab import rerun_scene as rs
        recording = read_rrd(out / "recordings" / "small-delrin-fresh.rrd")    # the first min-variance trial
        assert len(recording.steps(rs.PARTICLES)) >= 2, "the rig trial's recording has no belief rows"
        assert rs.TRUTH not in recording.static and rs.TRUTH not in recording.rows   # a rig knows no truth
        r2 = run_cli("table1", "--backend", "rig", "--rig", str(cfg), "--trials", "1", "--workers", "2",
                     "--conditions", "small-delrin-fresh", "--out", str(tmp_path / "t2"), "--no-progress")
        assert r2.returncode == 2 and "one trial at a time" in r2.stderr
    finally:
        proc.terminate()
        proc.wait(10)
