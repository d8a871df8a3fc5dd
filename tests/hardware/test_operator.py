"""A feed hold the client did not send, mid-move, against the virtual GRBL over a pseudo-terminal:
the operator's hold (a ``!`` from a pendant or a hold button) is waited out, and the move carries on
after the resume (``~``) or ends with a clear error after a reset (``operator_hold = "wait"``);
``operator_hold = "stop"`` ends it at once, as before.

The operator's bytes go to the simulated controller's receive side directly (``sim.receive``), as a
hold button or a second terminal would reach the firmware, not through the client's port. The move
runs in a thread; the test acts on what the controller reports, never on a sleep's length."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from electrolocation.hardware import grbl_protocol as gp
from electrolocation.hardware.grbl import GrblAlarm
from electrolocation.hardware.grbl_sim import GrblQuirks
from electrolocation.hardware.link import RigError
from tests.helpers import PATIENT, serve_grbl, served, wait_for

START, TARGET = (-200.0, -150.0), (-140.0, -150.0)     # 60 mm at F1200 (20 mm/s, $120 = 500 mm/s^2): 3.04 s


@pytest.fixture
def grbl():
    with served(serve_grbl) as make:
        yield make


class Move(threading.Thread):
    """``client.move_to(TARGET)`` in a thread: ``result`` or ``error`` when it ends."""

    def __init__(self, client, target=TARGET, feed=1200.0):
        super().__init__(daemon=True)
        self.client, self.target, self.feed = client, target, feed
        self.result = self.error = None

    def run(self):
        try:
            self.result = self.client.move_to(*self.target, feed_mm_per_min=self.feed)
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            self.error = exc


def report(sim):
    return gp.parse_line(sim.status_report().encode())


def held_mid_move(sim, client, *, until_stopped=True):
    """Start the move, hold it as the operator once it runs, and wait for Hold:0 (stopped)."""
    client.connect()
    move = Move(client)
    move.start()
    assert wait_for(lambda: sim.stepper.leg is not None and sim.state == "Run")
    sim.receive(gp.FEED_HOLD)                                      # the operator's '!'
    if until_stopped:
        assert wait_for(lambda: (report(sim).state, report(sim).substate) == ("Hold", 0))
    return move


def test_an_operators_hold_is_waited_out_and_the_move_ends_on_target_after_the_resume(grbl):
    sim, dev, client = grbl(quirks=GrblQuirks(realtime=True))
    move = held_mid_move(sim, client)
    held_at = report(sim).machine_mm()
    assert START[0] < held_at[0] < TARGET[0] - 1.0                 # stopped part-way
    assert wait_for(lambda: any("feed hold by the operator" in e for e in client.events))
    assert move.is_alive()                                         # the client waits: no error, no abort
    sim.receive(gp.CYCLE_START)                                    # the operator's '~'
    move.join(60)
    assert move.error is None, move.error
    assert move.result == pytest.approx(TARGET, abs=1e-3)          # the rest of the move was carried out
    assert sim.log.realtime.count(gp.FEED_HOLD) == 1               # only the operator's '!': no abort
    assert gp.SOFT_RESET not in sim.log.realtime[1:]               # (the first is the connect's wake-up)
    said = " | ".join(client.events)
    assert "waiting for a resume" in said and ("resumed" in said or "ended on target" in said)


def test_an_operators_hold_then_reset_is_a_clear_error_with_the_position_reread(grbl):
    sim, dev, client = grbl(quirks=GrblQuirks(realtime=True))
    move = held_mid_move(sim, client)
    held_at = report(sim).machine_mm()
    resets = sim.log.realtime.count(gp.SOFT_RESET)
    sim.receive(gp.SOFT_RESET)                                     # the operator resets instead
    move.join(60)
    assert isinstance(move.error, RigError) and not isinstance(move.error, GrblAlarm)
    text = str(move.error)
    assert "reset during the operator's feed hold" in text and "abandoned" in text
    assert f"re-read: ({held_at[0]:.3f}, {held_at[1]:.3f}) mm" in text   # where the hold left it
    assert client.last_status.state == "Idle"                      # a reset in a completed hold: no alarm
    assert sim.log.realtime.count(gp.SOFT_RESET) == resets + 1     # the operator's: the client added none
    assert sim.log.realtime.count(gp.FEED_HOLD) == 1
    assert any("reset the controller" in e for e in client.events)
    # and the next move starts from there
    assert client.move_to(-150.0, -150.0, feed_mm_per_min=6000) == pytest.approx((-150.0, -150.0), abs=1e-3)


def test_operator_hold_stop_ends_the_move_as_before(grbl):
    sim, dev, client = grbl(quirks=GrblQuirks(realtime=True), operator_hold="stop")
    move = held_mid_move(sim, client, until_stopped=False)     # the client's abort may reset it before Hold:0
    move.join(60)
    assert isinstance(move.error, RigError) and "controller in Hold state" in str(move.error)
    assert 'operator_hold = "stop"' in str(move.error)
    rt = sim.log.realtime
    assert gp.SOFT_RESET in rt[rt.index(gp.FEED_HOLD):]             # held and reset by the client's abort


def test_a_hold_with_no_resume_ends_after_its_own_timeout(grbl):
    sim, dev, client = grbl(quirks=GrblQuirks(realtime=True), operator_hold_timeout_s=0.5)
    move = held_mid_move(sim, client)
    move.join(60)
    assert isinstance(move.error, RigError) and "operator_hold_timeout_s = 0.5 s" in str(move.error)
    rt = sim.log.realtime
    assert rt.count(gp.FEED_HOLD) == 2 and gp.SOFT_RESET in rt[rt.index(gp.FEED_HOLD, 1):]   # then aborted


def test_the_rig_config_carries_the_hold_policy_and_the_loop_logs_the_events(tmp_path):
    from electrolocation.estimator.loop import _log_events
    from electrolocation.estimator.recorder import HistoryRecorder, TeeRecorder
    from electrolocation.hardware.config import RigConfigError, format_rig_config, parse_rig_config
    from electrolocation.hardware.rig import RigBackend
    from electrolocation.hardware.virtual import VirtualRig
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.model_backend import ModelBackend

    scene = load_scene("small-delrin-fresh").as_ideal()
    with VirtualRig(ModelBackend(scene, np.random.default_rng(0)), gain=scene.amplifier.gain, homed=True,
                    realtime=True) as vr:
        cfg = vr.config(**PATIENT, feed_mm_per_min=1200.0, operator_hold_timeout_s=30.0)
        text = format_rig_config(cfg)
        assert 'operator_hold = "wait"' in text and parse_rig_config(text) == cfg      # written and read back
        with pytest.raises(RigConfigError, match="operator_hold"):
            parse_rig_config(text.replace('operator_hold = "wait"', 'operator_hold = "pause"'))
        rig = RigBackend(cfg, scene=scene)
        try:
            sim = vr.grbl
            move = threading.Thread(target=lambda: rig.move_to([0.04, 0.0]), daemon=True)   # 40 mm: 2 s
            move.start()
            assert wait_for(lambda: sim.stepper.leg is not None and sim.state == "Run")
            sim.receive(gp.FEED_HOLD)
            assert wait_for(lambda: "Hold:0" in sim.status_report())
            assert wait_for(lambda: rig.gantry.events)             # the client has seen the hold
            sim.receive(gp.CYCLE_START)
            move.join(60)
            assert rig.position() == pytest.approx([0.04, 0.0], abs=1e-6)
            from electrolocation.lab import rerun_scene as rs
            from electrolocation.lab.recording import RerunRecorder, open_recording
            from tests.rrd_read import read_rrd
            history = HistoryRecorder()
            rerun = RerunRecorder(open_recording(rrd=str(tmp_path / "run.rrd")), owns_stream=True, live=False)
            _log_events(rig, TeeRecorder(history, rerun, object()))  # a recorder without event() is skipped
            rerun.close()
            assert [t for _, t in history.events][0].endswith("waiting for a resume (~) or a reset, at most 30 s")
            assert len(history.events) == 2 and rig.take_events() == []
            assert rs.EVENTS in read_rrd(tmp_path / "run.rrd").rows             # the recording has them too
        finally:
            rig.close()
