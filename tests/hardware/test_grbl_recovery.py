"""The gantry client and the rig backend through GRBL's alarms, resets and homing, over pseudo-terminals:
recovering from ALARM:1/2 the way the firmware allows, an ALARM:3 met while connecting, and
``home = "once"``."""

from __future__ import annotations

import argparse
import time

import numpy as np
import pytest

from electrolocation.hardware.config import MachineFrame, RigConfigError, format_rig_config, parse_rig_config
from electrolocation.hardware.grbl import GrblAlarm, SoftLimits
from electrolocation.hardware.grbl_sim import GrblQuirks
from electrolocation.hardware.link import RigError
from electrolocation.hardware.rig import RigBackend, homing_needed
from electrolocation.hardware.virtual import VirtualRig
from tests.helpers import PATIENT, serve_grbl, served
from electrolocation.models.scene import load_scene
from electrolocation.twin.model_backend import ModelBackend

FRAME = MachineFrame(origin_mm=(-200.0, -150.0), sign=(1, -1))
WIDE = SoftLimits(-399.0, -1.0, -399.0, -1.0)
PAUSE_S = 0.2                     # the firmware's 500 ms after ALARM:N, shortened


class Timed:
    """Wraps a simulator: the time of every byte in and every line out (to check what came when)."""

    def __init__(self, sim):
        self.sim, self.events = sim, []
        rx, out = sim.receive, sim.gstate.out

        def receive(data):
            for b in data:
                self.events.append((time.monotonic(), "in", bytes([b])))
            rx(data)

        def emit(text):
            self.events.append((time.monotonic(), "out", text))
            out(text)
        sim.receive, sim.gstate.out = receive, emit

    def first(self, kind, what, after=0.0):
        return next(t for t, k, w in self.events if k == kind and w == what and t >= after)


@pytest.fixture
def gantry():
    with served(serve_grbl) as serve:
        def make(*, quirks=None, settings=None, homed=True):
            q = quirks or GrblQuirks()
            q.alarm_pause_s = PAUSE_S
            timed = []
            sim, dev, client = serve(quirks=q, settings=settings, homed=homed, frame=FRAME, soft=WIDE,
                                     prepare=lambda s: timed.append(Timed(s)), status_retries=4,
                                     alarm_timeout_s=2.0)
            return sim, timed[0], client

        yield make


def test_after_alarm2_the_client_resets_only_once_the_controller_listens_and_rereads_the_position(gantry):
    # GRBL's travel in x is 180 mm, less than the client's soft limits allow: the move gets ALARM:2.
    sim, timed, client = gantry(settings={130: 180.0})
    client.connect()
    t_start = time.monotonic()
    with pytest.raises(GrblAlarm) as exc:
        client.move_to(-190.0, -150.0, feed_mm_per_min=6000)
    msg = str(exc.value)
    assert exc.value.code == 2 and "re-read: (-200.000, -150.000) mm" in msg and "locked (Alarm)" in msg
    t_alarm = timed.first("out", "ALARM:2", t_start)
    t_prompt = timed.first("out", "[MSG:Reset to continue]", t_start)
    resets = [t for t, k, w in timed.events if k == "in" and w == b"\x18" and t > t_alarm]
    assert t_prompt - t_alarm >= PAUSE_S - 0.01
    assert resets and resets[0] >= t_prompt            # none thrown away in the pause
    assert sim.state == "Alarm" and not sim.blocked
    assert client.position_lost is None                # a soft limit keeps the position
    client.unlock()
    assert client.move_to(-170.0, -150.0, feed_mm_per_min=6000) == pytest.approx((-170.0, -150.0), abs=1e-3)


def test_after_alarm1_the_position_is_reread_and_marked_as_lost_until_homed(gantry):
    sim, timed, client = gantry(quirks=GrblQuirks(alarm_mid_move=1, min_move_s=0.2))
    client.connect()
    with pytest.raises(GrblAlarm) as exc:
        client.move_to(-180.0, -150.0, feed_mm_per_min=6000)
    assert exc.value.code == 1 and "re-read" in str(exc.value) and "locked (Alarm)" in str(exc.value)
    x, _ = client.position_mm()
    assert -200.0 < x < -180.0                           # stopped part-way, as reported
    assert client.position_lost.startswith("ALARM:1")
    client.home()
    assert client.position_lost is None and client.position_mm() == pytest.approx((-1.0, -1.0))


def test_a_controller_that_never_asks_for_a_reset_is_reset_anyway_a_bounded_number_of_times(gantry):
    # A firmware that printed no [MSG:Reset to continue] (a fork, or a lost line): the client waits
    # alarm_timeout_s for it, then resets, and re-sends the reset while no banner comes.
    sim, timed, client = gantry(settings={130: 180.0})
    client.connect()
    real_out = sim.gstate.out
    sim.gstate.out = lambda text: None if text == "[MSG:Reset to continue]" else real_out(text)
    client.alarm_timeout_s = 0.3
    with pytest.raises(GrblAlarm) as exc:
        client.move_to(-190.0, -150.0, feed_mm_per_min=6000)
    assert "re-read" in str(exc.value)


def test_connecting_to_a_moving_controller_reports_the_alarm3_its_reset_raises(gantry):
    sim, timed, client = gantry(quirks=GrblQuirks(realtime=True))
    sim.receive(b"G53 G1 X-100 Y-150 F600\n")           # someone else's long move (10 s), under way
    deadline = time.monotonic() + 30
    while sim.mpos_mm()[0] < -199.0 and time.monotonic() < deadline:   # moving: 1 mm along, whatever the speed
        time.sleep(0.005)
    client.connect()
    assert client.wake_alarm == 3, sim.log.lines
    assert client.position_lost.startswith("ALARM:3") and client.last_status.state == "Alarm"
    assert -200.0 < client.position_mm()[0] < -150.0      # where the reset stopped it, not at the target
    sim.quirks.realtime = False                          # (homing instantly)
    client.home()
    assert client.position_lost is None


@pytest.fixture(scope="module")
def scene():
    return load_scene("small-delrin-fresh")


def busy_virtual_rig(scene):
    vr = VirtualRig(ModelBackend(scene, np.random.default_rng(0)), gain=scene.amplifier.gain, homed=True,
                    grbl_quirks=GrblQuirks(realtime=True, alarm_pause_s=PAUSE_S))
    vr.grbl.receive(b"G53 G1 X-450 Y-350 F300\n")       # 57 mm at 5 mm/s: 11 s
    deadline = time.monotonic() + 30
    while vr.grbl.stepper.leg is None and time.monotonic() < deadline:
        time.sleep(0.005)
    vr.grbl.quirks.realtime = False                      # (the move under way keeps its pace; homing is instant)
    return vr


def cfg_kw(**kw):
    return dict(PATIENT, **kw)


def test_the_rig_says_when_connecting_cut_a_motion_short(scene, tmp_path):
    with busy_virtual_rig(scene) as vr:                 # not homed again, locked: refused, with the reason
        with pytest.raises(RigError, match=r"cut a motion short \(ALARM:3\)"):
            RigBackend(vr.config(**cfg_kw(home=False, unlock=False)), scene=scene)
    with busy_virtual_rig(scene) as vr:                 # unlocked as asked: said to be unknown
        r = RigBackend(vr.config(**cfg_kw(home=False, unlock=True)), scene=scene)
        try:
            assert any("ALARM:3" in w for w in r.warnings)
            assert any("not known" in w and "home" in w for w in r.warnings)
        finally:
            r.close()
    with busy_virtual_rig(scene) as vr:                 # home = "once": the Alarm state homes it
        r = RigBackend(vr.config(**cfg_kw(home="once")), scene=scene)
        try:
            assert "$H" in vr.grbl.log.lines and r.gantry.position_lost is None
            assert any(n.startswith("homed") for n in r.notes)
        finally:
            r.close()


def test_rig_check_prints_the_cut_short_motion_and_the_untrusted_position(scene, tmp_path, capsys):
    from electrolocation.lab.commands.rig import _rig_check
    with busy_virtual_rig(scene) as vr:
        path = tmp_path / "rig.toml"
        vr.write_config(path, **cfg_kw(home=False, unlock=True))
        assert _rig_check(argparse.Namespace(rig=str(path), goto=None, measure=None)) == 0
    out = capsys.readouterr().out
    assert "warning:" in out and "ALARM:3" in out
    assert "not to be trusted until homed" in out


def test_rig_check_after_homing_a_busy_controller_says_only_what_is_true_at_the_end(scene, tmp_path, capsys):
    from electrolocation.lab.commands.rig import _rig_check
    with busy_virtual_rig(scene) as vr:                 # home = "once": the ALARM:3 the wake raised homes it
        path = tmp_path / "rig.toml"
        vr.write_config(path, **cfg_kw(home="once"))
        assert _rig_check(argparse.Namespace(rig=str(path), goto=None, measure=None)) == 0
    out = capsys.readouterr().out
    assert "homed ($H" in out and "ALARM:3" in out              # both happened, and are said
    assert "unknown until it is homed" not in out and "not to be trusted" not in out
    assert "homed since, so its position is known again" in out


# --- home = "once" --------------------------------------------------------------------------------------

BASE = """
[gantry]
port = "/dev/null"
{home}
[board]
port = "/dev/null"
[frame]
tank_origin_machine_mm = [-210.0, -190.0]
[workspace]
x_mm = [-270.0, -150.0]
y_mm = [-250.0, -130.0]
[soft_limits]
x_mm = [-395.0, -5.0]
y_mm = [-395.0, -5.0]
"""


@pytest.mark.parametrize("line, expected", [("", "once"), ('home = "once"', "once"), ("home = true", True),
                                            ("home = false", False)])
def test_home_takes_true_false_or_once_and_once_is_the_default(line, expected):
    cfg = parse_rig_config(BASE.format(home=line), "rig.toml")
    assert cfg.home == expected
    assert parse_rig_config(format_rig_config(cfg), "again.toml").home == expected


@pytest.mark.parametrize("line", ['home = "always"', "home = 1", 'home = ""'])
def test_a_bad_home_names_the_file_and_the_key(line):
    with pytest.raises(RigConfigError, match=r"my-rig\.toml: \[gantry\] home must be true, false or \"once\""):
        parse_rig_config(BASE.format(home=line), "my-rig.toml")


def test_the_homing_rule():
    on, off = {22: 1}, {22: 0}
    assert homing_needed("once", on, "Alarm") and not homing_needed("once", on, "Idle")
    assert homing_needed(True, on, "Idle") and homing_needed(True, on, "Alarm")
    assert not homing_needed(False, on, "Alarm") and not homing_needed("once", off, "Alarm")


def test_home_once_homes_a_fresh_controller_and_not_a_homed_one(scene):
    be = ModelBackend(scene, np.random.default_rng(0))
    with VirtualRig(be, gain=scene.amplifier.gain) as vr:           # powered up: Alarm
        homings = lambda: vr.grbl.log.lines.count("$H")             # noqa: E731
        r = RigBackend(vr.config(**cfg_kw(home="once")), scene=scene)
        r.close()
        assert homings() == 1
        r = RigBackend(vr.config(**cfg_kw(home="once")), scene=scene)   # Idle since: homed before
        assert any("not homed" in n for n in r.notes)
        r.close()
        assert homings() == 1
        r = RigBackend(vr.config(**cfg_kw(home=True)), scene=scene)     # true: every connect
        r.close()
        assert homings() == 2
        vr.grbl.receive(b"G53 G0 X10\n")                             # a soft-limit alarm: Alarm again
        deadline = time.monotonic() + 2
        while not vr.grbl.blocked and time.monotonic() < deadline:
            time.sleep(0.01)
        r = RigBackend(vr.config(**cfg_kw(home="once")), scene=scene)
        r.close()
        assert homings() == 3
