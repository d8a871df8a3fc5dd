"""RigBackend over the virtual rig: config, frame mapping, soft limits, the backend contract."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from electrolocation.estimator.backend import Backend, WorkspaceError, check_backend
from electrolocation.hardware.config import MachineFrame, RigConfigError, load_rig_config, parse_rig_config
from electrolocation.hardware.grbl_sim import GrblQuirks
from electrolocation.hardware.rig import RigBackend
from electrolocation.hardware.virtual import VirtualRig
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.models.scene import Box, load_scene
from tests.helpers import PATIENT

EXAMPLE = Path(__file__).resolve().parents[2] / "hardware" / "rig.example.toml"


@pytest.fixture(scope="module")
def scene():
    # transport only: the ideal twin (an imperfect one evolves with the carriage's path and the run's
    # clock, which homing, whole-step targets and the followed status reports rightly change)
    return load_scene("small-delrin-fresh").as_ideal()


def make_rig(scene, seed=0, quirks=None, **cfg):
    be = ModelBackend(scene, np.random.default_rng(seed))
    vr = VirtualRig(be, gain=scene.amplifier.gain, grbl_quirks=quirks)
    kw = dict(PATIENT)
    kw.update(cfg)
    rig = RigBackend(vr.config(**kw), scene=scene)
    return be, vr, rig


@pytest.fixture
def rig(scene):
    be, vr, rig = make_rig(scene, quirks=GrblQuirks(idle_before_motion_s=0.01, min_move_s=0.01))
    yield be, vr, rig
    rig.close()
    vr.close()


# --- config and frame ------------------------------------------------------------


def test_example_config_loads_and_maps_the_tank_frame():
    cfg = load_rig_config(EXAMPLE)
    assert cfg.gantry.port == "/dev/ttyUSB0" and cfg.board.baud == 115200
    # tank (0, 0) is machine (-210, -190); tank +y runs along machine -y.
    f = cfg.frame
    assert f.to_machine_mm([0.0, 0.0]) == pytest.approx([-210.0, -190.0])
    assert f.to_machine_mm([0.010, 0.020]) == pytest.approx([-200.0, -210.0])
    assert f.to_tank_m(f.to_machine_mm([0.033, -0.041])) == pytest.approx([0.033, -0.041])
    # workspace x [-270, -150], y [-250, -130] machine = +/-60 mm in the tank
    lim = cfg.limits
    assert (lim.x_min_m, lim.x_max_m, lim.y_min_m, lim.y_max_m) == pytest.approx((-0.06, 0.06, -0.06, 0.06))


@pytest.mark.parametrize("change, key", [
    (("[gantry] ", "[gantryX] "), "[gantry]"),
    (("feed_mm_per_min = 3000", "feedrate = 3000"), "feedrate"),
    (("tank_axes_in_machine = [1, -1]", "tank_axes_in_machine = [1, 2]"), "tank_axes_in_machine"),
    (('x_mm = [-270.0, -150.0]', 'x_mm = [-400.0, -150.0]'), "inside [soft_limits]"),
    (("feed_mm_per_min = 3000", "feed_mm_per_min = -5"), "feed_mm_per_min"),
    (('port = "/dev/ttyUSB0"', 'port = 7'), "port"),
])
def test_bad_config_names_file_and_key(change, key):
    text = EXAMPLE.read_text().replace(*change)
    with pytest.raises(RigConfigError) as exc:
        parse_rig_config(text, "my-rig.toml")
    assert "my-rig.toml" in str(exc.value) and key in str(exc.value)


# --- the backend ------------------------------------------------------------------------


def test_rig_is_a_backend_and_passes_the_contract(rig):
    be, vr, r = rig
    assert isinstance(r, Backend)
    check_backend(r)


def test_move_reaches_the_target_through_the_frame(rig):
    be, vr, r = rig
    reached = r.move_to([0.012, -0.034])
    assert reached == pytest.approx([0.012, -0.034], abs=1e-6)
    # the simulated controller was commanded in machine coordinates: x = -410 + 12, y = -390 + 34
    assert any(line.startswith("G53 G1 X-398.000 Y-356.000") for line in vr.grbl.log.lines)
    assert be.position() == pytest.approx([0.012, -0.034], abs=1e-9)


def test_measurement_matches_the_backend_behind_the_rig(scene):
    # Same seed: the rig's readings are the model backend's readings, to the bit.
    be, vr, r = make_rig(scene, seed=7)
    ref = ModelBackend(scene, np.random.default_rng(7))
    try:
        for xy in ([0.0, 0.01], [0.02, -0.015]):
            r.move_to(xy)
            ref.move_to(xy)
            m, mr = r.measure(6), ref.measure(6)
            assert m.readings_v.tolist() == mr.readings_v.tolist()
            assert m.mean_v == mr.mean_v and m.saturated == mr.saturated
            assert m.var_v == pytest.approx(mr.var_v, rel=1e-12)
    finally:
        r.close()
        vr.close()


def test_a_feed_above_the_controllers_max_rates_is_warned_about(scene):
    # GRBL caps each axis at its $110 / $111 max rate; the virtual controller reports 5000 mm/min
    for feed, expected in ((3000.0, []), (6000.0, ["$110=5000", "$111=5000"])):
        be, vr, r = make_rig(scene, feed_mm_per_min=feed)
        try:
            assert [w.split(" max rate ")[1].split(" ")[0] for w in r.warnings] == expected
            assert all("feed_mm_per_min = 6000" in w for w in r.warnings)
        finally:
            r.close()
            vr.close()
    be = ModelBackend(scene, np.random.default_rng(0))
    with VirtualRig(be, gain=scene.amplifier.gain) as vr:       # the config it writes is within them
        r = RigBackend(vr.config(), scene=scene)
        try:
            assert r.warnings == []
        finally:
            r.close()


def test_alarm_at_connect_needs_home_or_unlock(scene):
    be = ModelBackend(scene, np.random.default_rng(0))
    with VirtualRig(be, gain=scene.amplifier.gain, grbl_settings={22: 0}) as vr:  # no homing, starts Idle
        r = RigBackend(vr.config(home=True), scene=scene)   # $22=0: no $H sent
        assert "$H" not in vr.grbl.log.lines
        r.close()
        vr.grbl.state = "Alarm"
        with pytest.raises(Exception, match="unlock = true"):
            RigBackend(vr.config(home=False), scene=scene)
        assert "$X" not in vr.grbl.log.lines
        r = RigBackend(vr.config(home=False, unlock=True), scene=scene)
        assert "$X" in vr.grbl.log.lines
        r.close()


@pytest.fixture(scope="module")
def shared_rig(scene):
    be, vr, r = make_rig(scene)
    yield be, vr, r
    r.close()
    vr.close()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(x=st.floats(-0.1, 0.1, allow_nan=False), y=st.floats(-0.1, 0.1, allow_nan=False))
def test_nothing_is_sent_for_a_target_outside_the_limits(shared_rig, x, y):
    be, vr, r = shared_rig
    lim = r.limits
    inside = lim.x_min_m <= x <= lim.x_max_m and lim.y_min_m <= y <= lim.y_max_m
    if inside:   # GRBL moves to whole steps (80/mm) and prints 3 decimals: half a step and half a digit
        assert r.move_to([x, y]) == pytest.approx([x, y], abs=(0.5 / 80 + 0.5e-3) * 1e-3)
    else:
        # what the client writes, counted as it writes it (the bytes still go to the gantry): the
        # simulator logs its input on a thread of its own, so on a busy machine the last status
        # poll of the move before may reach its log after this test has read it
        written = []
        link = r.gantry.link
        real_write = link.write
        link.write = lambda data, **kw: (written.append(data), real_write(data, **kw))[1]
        n_lines = len(vr.grbl.log.lines)
        try:
            with pytest.raises(WorkspaceError):
                r.move_to([x, y])
        finally:
            del link.write
        assert written == [] and len(vr.grbl.log.lines) == n_lines


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(x=st.floats(-500, 100, allow_nan=False), y=st.floats(-500, 100, allow_nan=False))
def test_soft_limits_hold_whatever_the_client_is_asked(shared_rig, x, y):
    # Straight to the controller client, past the rig's workspace check.
    be, vr, r = shared_rig
    soft = r.config.soft_limits
    n = len(vr.grbl.log.received)
    if not soft.contains(x, y):
        with pytest.raises(WorkspaceError, match="soft limits"):
            r.gantry.move_to(x, y, feed_mm_per_min=6000)
        assert len(vr.grbl.log.received) == n


def test_soft_limits_narrower_than_the_workspace_are_refused_by_config(scene):
    be = ModelBackend(scene, np.random.default_rng(0))
    with VirtualRig(be, gain=scene.amplifier.gain) as vr:
        with pytest.raises(RigConfigError, match="inside"):
            vr.config(soft_limits=vr.frame.box_to_machine(Box(-0.01, 0.01, -0.01, 0.01)))


def test_frame_box_round_trip():
    f = MachineFrame((-100.0, -50.0), (-1, 1))
    b = Box(-0.02, 0.03, -0.01, 0.04)
    back = f.box_to_tank(f.box_to_machine(b))
    assert (back.x_min_m, back.x_max_m, back.y_min_m, back.y_max_m) == pytest.approx((-0.02, 0.03, -0.01, 0.04))
    assert f.box_to_machine(b).x_min_mm == pytest.approx(-130.0)   # x flipped: -100 - 30


def test_the_contract_holds_over_the_virtual_rig_with_the_mujoco_twin(scene):
    import argparse

    from electrolocation.lab.commands.rig import _world
    be = _world(argparse.Namespace(backend="twin", seed=0), scene)
    try:
        with VirtualRig(be, gain=scene.amplifier.gain) as vr:
            r = RigBackend(vr.config(**PATIENT), scene=scene)
            try:
                check_backend(r)
                # GRBL reports its step counters (open loop), not where the carriage settled: the target
                # on whole steps (here exact: -397.7 and -368.9 mm are multiples of 1/80 mm), while the
                # twin's carriage sits within its settling tolerance (0.1 mm) of it
                reached = r.move_to([0.0123, -0.0211])
                assert reached == pytest.approx([0.0123, -0.0211], abs=1e-9)
                assert np.linalg.norm(be.position() - reached) <= 1e-4 + 1e-9
            finally:
                r.close()
    finally:
        be.close()


def test_a_realtime_virtual_rig_takes_a_real_rigs_time(scene):
    # --realtime: a move lasts at least its length at the feed rate (here below the 5000 mm/min
    # max rates), a measurement at least the backend's own duration for it. Lower bounds only:
    # a loaded machine can make either longer, never shorter.
    be = ModelBackend(scene, np.random.default_rng(0))
    ref = ModelBackend(scene, np.random.default_rng(0)).measure(5).duration_s
    with VirtualRig(be, gain=scene.amplifier.gain, homed=True, realtime=True) as vr:
        r = RigBackend(vr.config(feed_mm_per_min=1500.0, **PATIENT), scene=scene)
        try:
            r.move_to([0.0, 0.0])
            m0, t0 = r.move_time_s, r.measure_time_s
            r.move_to([0.015, 0.020])                      # 25 mm at 25 mm/s
            r.measure(5)
            # GRBL's trapezoid: along (0.6, 0.8) the acceleration is min(500/0.6, 500/0.8) = 625 mm/s^2,
            # so 25 mm at 25 mm/s takes L/v + v/a = 1 + 0.04 s, plus the $1 = 25 ms step-idle delay
            assert r.move_time_s - m0 >= 1.0 + 0.04 + 0.025 - 0.02
            assert ref > 0 and r.measure_time_s - t0 >= ref - 0.02
        finally:
            r.close()
