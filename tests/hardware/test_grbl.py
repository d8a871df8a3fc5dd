"""GRBL 1.1 parser and client, against the simulated controller over a pseudo-terminal."""

from __future__ import annotations

import math
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from electrolocation.hardware import grbl_protocol as gp
from electrolocation.hardware.grbl import (
    GrblAlarm,
    GrblClient,
    GrblCommandError,
    GrblVersionError,
    SoftLimits,
)
from electrolocation.hardware.grbl_sim import GrblQuirks, GrblSim
from electrolocation.hardware.link import RigError
from electrolocation.hardware.link import ProtocolError, ReplyTimeout
from electrolocation.hardware.virtual import PtyDevice
from tests.helpers import GRBL_FRAME, GRBL_SOFT, Carriage, serve_grbl, served

FRAME, WIDE = GRBL_FRAME, GRBL_SOFT


def on_step(mm: float, steps_per_mm: float = 80.0) -> float:
    """Where GRBL puts a target sent with 3 decimals: the nearest whole step, halves away from zero."""
    v = round(mm, 3) * steps_per_mm
    return math.copysign(math.floor(abs(v) + 0.5), v) / steps_per_mm


serve = serve_grbl        # the virtual GRBL on a pseudo-terminal and a client: tests.helpers


@pytest.fixture
def rig_factory():
    with served(serve) as make:
        yield make


# --- parser -----------------------------------------------------------------------


def test_parse_the_grbl_documentation_examples():
    s = gp.parse_line(b"<Idle|MPos:-10.000,-20.500,0.000|FS:0,0>")
    assert s.state == "Idle" and s.mpos_mm == (-10.0, -20.5, 0.0) and s.wpos_mm is None
    s = gp.parse_line(b"<Hold:0|WPos:1.000,2.000,3.000|Bf:15,128|FS:0,0|WCO:10.000,20.000,0.000>")
    assert (s.state, s.substate) == ("Hold", 0)
    assert s.machine_mm() == (11.0, 22.0, 3.0)          # WPos = MPos - WCO
    assert gp.parse_line(b"<Jog|WPos:0.000,0.000,0.000>").machine_mm() is None   # no WCO yet
    assert gp.parse_line(b"<Jog|WPos:1.000,0.000,0.000>").machine_mm((2.0, 0.0, 0.0)) == (3.0, 0.0, 0.0)
    for state in ("Idle", "Run", "Jog", "Alarm", "Check", "Home", "Sleep"):
        assert gp.parse_line(f"<{state}|MPos:0.000,0.000,0.000>".encode()).state == state
    assert gp.parse_line(b"<Door:2|MPos:0.000,0.000,0.000>").substate == 2
    assert gp.parse_line(b"ok") == gp.Ok()
    e = gp.parse_line(b"error:22")
    assert e == gp.Error(22) and e.meaning == "Feed rate has not yet been set or is undefined."
    a = gp.parse_line(b"ALARM:2")
    assert a == gp.Alarm(2) and a.meaning.startswith("Soft limit alarm.")
    w = gp.parse_line(b"Grbl 1.1h ['$' for help]")
    assert (w.major, w.minor, w.version) == (1, 1, "1.1h")
    assert gp.parse_line(b"$110=5000.000") == gp.Setting(110, 5000.0)
    assert gp.parse_line(b"[MSG:Reset to continue]") == gp.Feedback("MSG", "Reset to continue")
    assert gp.parse_line(b"") == gp.Blank()


@pytest.mark.parametrize("line", [b"<Idle|MPos:1,2,3", b"<Dancing|MPos:0.000,0.000,0.000>",
                                  b"<Idle|MPos:0.000,0.000,0.000|WPos:0.000,0.000,0.000>", b"<Idle|FS:0,0>",
                                  b"<Idle|MPos:nan,0,0>", b"<Idle|MPos:1e5,0,0>", b"oK", b"error:", b"\xff\xfe",
                                  b"ok\x00", b"<Idle:3|MPos:0,0,0>"])
def test_malformed_lines_are_parse_errors(line):
    with pytest.raises(gp.GrblParseError):
        gp.parse_line(line)


def test_meaning_tables_are_grbl_11s():
    # A few entries checked against GRBL 1.1's doc/csv tables, by code.
    assert gp.ERROR_CODES[9] == "G-code commands are locked out during alarm or jog state."
    assert gp.ERROR_CODES[15] == "Jog target exceeds machine travel. Jog command has been ignored."
    assert gp.ALARM_CODES[1].startswith("Hard limit has been triggered.")
    assert sorted(gp.ALARM_CODES) == list(range(1, 11))
    assert set(gp.ERROR_CODES) == set(range(1, 18)) | set(range(20, 39))
    assert "unknown" in gp.error_meaning(99)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=80) | st.text(alphabet="<>|:,.-0123456789MPosWIdleRunHold", max_size=60).map(str.encode))
def test_any_bytes_parse_or_raise_parse_error(raw):
    try:
        gp.parse_line(raw)
    except gp.GrblParseError:
        pass


# --- client against the simulated controller -----------------------------------------


def test_connect_wakes_a_controller_whose_banner_is_gone(rig_factory):
    sim, dev, client = rig_factory(quirks=GrblQuirks(boot_banner=False))
    w = client.connect()
    assert w.version == "1.1h"
    assert sim.log.realtime[0] == gp.SOFT_RESET   # the banner came only because the client reset it


def test_a_second_banner_from_a_late_boot_is_absorbed(rig_factory):
    sim, dev, client = rig_factory(quirks=GrblQuirks(late_boot_banner_s=0.1))
    client.connect()
    assert client.move_to(-190.0, -150.0, feed_mm_per_min=6000) == pytest.approx((-190.0, -150.0), abs=1e-3)


def test_wrong_version_is_refused(rig_factory):
    sim, dev, client = rig_factory(quirks=GrblQuirks(version="0.9j"))
    with pytest.raises(GrblVersionError, match=r"1\.1.*0\.9j"):
        client.connect()


def test_lines_end_in_newline_only(rig_factory):
    sim, dev, client = rig_factory()
    client.connect()
    client.move_to(-190.0, -160.0, feed_mm_per_min=6000)
    assert b"\r" not in bytes(sim.log.received)
    assert "" not in sim.log.lines   # a "\r\n" would have produced an empty line and a stray ok


def test_settings_are_read(rig_factory):
    sim, dev, client = rig_factory(settings={100: 80.0, 130: 300.0})
    client.connect()
    s = client.settings()
    assert s[100] == 80.0 and s[130] == 300.0 and s[22] == 1


def test_idle_before_motion_does_not_end_the_move_early(rig_factory):
    q = GrblQuirks(idle_before_motion_s=0.4, min_move_s=0.05)
    sim, dev, client = rig_factory(quirks=q)
    client.connect()
    # The quirk is live: straight after a move's ok the report still says Idle at the old place.
    client.command("G21 G90")
    client.command("G53 G1 X-190.000 Y-150.000 F6000")
    early = client.status()
    assert early.state == "Idle" and early.mpos_mm[:2] == (-200.0, -150.0)
    client._wait_motion_end("test", timeout_s=2.0)
    # The client's move waits for the dwell, so it returns where the carriage went, not where it was.
    reached = client.move_to(-180.0, -140.0, feed_mm_per_min=6000)
    assert reached == pytest.approx((-180.0, -140.0), abs=1e-3)
    assert sim.backend.xy == pytest.approx([0.020, -0.010])   # tank = (machine - origin) * sign


def test_a_late_run_report_after_the_dwell_is_asked_again_not_fatal(rig_factory):
    q = GrblQuirks(run_reports_after_dwell=2, min_move_s=0.02)
    sim, dev, client = rig_factory(quirks=q)
    client.connect()
    assert client.move_to(-180.0, -140.0, feed_mm_per_min=6000) == pytest.approx((-180.0, -140.0), abs=1e-3)
    assert client.last_status.state == "Idle"
    q.run_reports_after_dwell = 50                  # a controller that keeps saying Run: that is an error
    with pytest.raises(RigError, match="ended in state Run"):
        client.move_to(-170.0, -140.0, feed_mm_per_min=6000)


def test_unanswered_status_is_resent_a_bounded_number_of_times(rig_factory):
    q = GrblQuirks(drop_status=2)
    sim, dev, client = rig_factory(quirks=q, status_timeout_s=0.3)   # generous: a slow answer is not a drop
    client.connect()
    n0 = sim.log.realtime.count(gp.STATUS_QUERY)
    q.drop_status = 2
    st = client.status()
    assert st.state == "Idle"
    assert sim.log.realtime.count(gp.STATUS_QUERY) - n0 == 3
    q.drop_status = 1000
    t = time.monotonic()
    with pytest.raises(ReplyTimeout) as exc:
        client.status()
    assert dev.path in str(exc.value) and "'?'" in str(exc.value)
    assert sim.log.realtime.count(gp.STATUS_QUERY) - n0 == 3 + client.status_retries + 1
    assert time.monotonic() - t < 5.0   # bounded, not a hang


def test_wpos_reports_are_mapped_to_machine_coordinates(rig_factory):
    sim, dev, client = rig_factory(settings={10: 0}, wco_mm=(-5.0, 7.5, 0.0))
    client.connect()
    assert client.position_mm() == pytest.approx((-200.0, -150.0), abs=1e-3)
    assert client.move_to(-185.0, -160.0, feed_mm_per_min=6000) == pytest.approx((-185.0, -160.0), abs=1e-3)


def test_soft_limit_alarm_blocks_until_reset_then_position_is_reread(rig_factory):
    # The controller's own x travel (180 mm) is shorter than the client's soft limits think.
    sim, dev, client = rig_factory(settings={130: 180.0, 131: 400.0}, soft=WIDE)
    client.connect()
    with pytest.raises(GrblAlarm) as exc:
        client.move_to(-190.0, -150.0, feed_mm_per_min=6000)
    assert exc.value.code == 2 and "Soft limit alarm" in str(exc.value) and dev.path in str(exc.value)
    assert "re-read" in str(exc.value)
    assert gp.SOFT_RESET in sim.log.realtime[1:]
    end = time.monotonic() + 2.0          # the reset byte is logged as it arrives, then carried out
    while sim.blocked and time.monotonic() < end:
        time.sleep(0.01)
    assert sim.state == "Alarm" and not sim.blocked
    # Locked: no move until the user unlocks, and nothing is sent for it.
    n = len(sim.log.lines)
    with pytest.raises(GrblAlarm, match=r"unlock"):
        client.move_to(-170.0, -150.0, feed_mm_per_min=6000)
    assert not any(line.startswith("G53") for line in sim.log.lines[n:])
    client.unlock()
    assert client.move_to(-170.0, -150.0, feed_mm_per_min=6000) == pytest.approx((-170.0, -150.0), abs=1e-3)


def test_simulated_soft_limit_alarm_ignores_status_queries_until_reset():
    # report_alarm_message pauses, then [MSG:Reset to continue]; then nothing, not even '?', is
    # answered until a reset; the offending line's ok comes after the reset, before the banner.
    sim = GrblSim(Carriage(), FRAME, settings={130: 100.0}, homed=True, quirks=GrblQuirks(alarm_pause_s=0.1))
    out = []
    sim.attach(out.append)
    try:
        sim.receive(b"G21 G90\nG53 G1 X-150 Y-150 F6000\n")
        t = time.monotonic()
        while not sim.blocked and time.monotonic() - t < 2:
            time.sleep(0.01)
        assert b"".join(out) == b"ok\r\nALARM:2\r\n[MSG:Reset to continue]\r\n"
        out.clear()
        sim.receive(b"?")
        time.sleep(0.05)
        assert out == []
        sim.receive(b"\x18")
        while b"unlock]" not in b"".join(out) and time.monotonic() - t < 3:
            time.sleep(0.01)
        assert b"".join(out) == b"ok\r\n\r\nGrbl 1.1h ['$' for help]\r\n[MSG:'$H'|'$X' to unlock]\r\n"
        out.clear()
        sim.receive(b"?")
        while not out and time.monotonic() - t < 3:
            time.sleep(0.01)
        assert b"".join(out).startswith(b"<Alarm|MPos:-200.000,-150.000,0.000|")   # the '?' in the lock: never
    finally:
        sim.stop()


def test_homing_only_where_enabled(rig_factory):
    sim, dev, client = rig_factory(settings={22: 0}, homed=True)
    client.connect()
    with pytest.raises(Exception, match=r"\$22=0"):
        client.home()
    assert "$H" not in sim.log.lines


def test_soft_limit_refusal_sends_nothing(rig_factory):
    sim, dev, client = rig_factory(soft=SoftLimits(-300, -100, -250, -50))
    client.connect()
    n = len(sim.log.received)
    for x, y in [(-99.0, -100.0), (-200.0, -49.9), (float("nan"), -100.0), (-301.0, -100.0)]:
        with pytest.raises(Exception, match="soft limits"):
            client.move_to(x, y, feed_mm_per_min=6000)
    assert len(sim.log.received) == n


def test_error_mid_move_raises_with_grbl_meaning_and_holds(rig_factory):
    sim, dev, client = rig_factory(quirks=GrblQuirks(error_on_move=33))
    client.connect()
    with pytest.raises(GrblCommandError) as exc:
        client.move_to(-190.0, -150.0, feed_mm_per_min=6000)
    assert exc.value.code == 33 and "Motion command target is invalid." in str(exc.value)
    assert "G53 G1 X-190.000 Y-150.000" in str(exc.value) and dev.path in str(exc.value)
    rt = sim.log.realtime
    assert gp.FEED_HOLD in rt and rt.index(gp.SOFT_RESET, rt.index(gp.FEED_HOLD)) > rt.index(gp.FEED_HOLD)


def test_alarm_mid_move_raises_with_grbl_meaning(rig_factory):
    sim, dev, client = rig_factory(quirks=GrblQuirks(alarm_mid_move=1, min_move_s=0.1))
    client.connect()
    with pytest.raises(GrblAlarm) as exc:
        client.move_to(-190.0, -150.0, feed_mm_per_min=6000)
    assert exc.value.code == 1 and "Hard limit has been triggered" in str(exc.value)
    # The alarm's recovery reset the controller and re-read the position: nothing is in motion, so no
    # abort follows (no second '!' and reset, no second banner): one reset after the move, the recovery's.
    rt = sim.log.realtime
    assert gp.FEED_HOLD not in rt and rt.count(gp.SOFT_RESET) == 2, (       # the connect's, the recovery's
        [b for b in rt if b != gp.STATUS_QUERY], client.messages, str(exc.value), sim.log.lines[-12:])
    assert "re-read" in str(exc.value) and not client.in_motion


def test_a_move_refused_in_the_alarm_state_sends_nothing_not_even_an_abort(rig_factory):
    sim, dev, client = rig_factory(homed=False)                  # powered up: Alarm until homed
    client.connect()
    n_bytes, n_rt = len(sim.log.received), len(sim.log.realtime)
    with pytest.raises(GrblAlarm, match="home"):
        client.move_to(-190.0, -150.0, feed_mm_per_min=6000)
    got = sim.log.realtime[n_rt:]
    assert gp.FEED_HOLD not in got and gp.SOFT_RESET not in got               # no abort: nothing moved
    assert set(bytes(sim.log.received[n_bytes:])) <= set(gp.STATUS_QUERY)     # only '?' to read the state


def test_garbage_from_the_controller_is_a_protocol_error_not_a_hang():
    class Spew:
        def attach(self, write):
            self.write = write

        def receive(self, data):
            self.write(b"\x00\xffgarbage" * 300)   # no newline, ever

        def stop(self):
            pass

    dev = PtyDevice(Spew(), name="spew")
    client = GrblClient(dev.path, soft_limits=WIDE, boot_timeout_s=0.3, reply_timeout_s=0.3)
    try:
        client.link = None
        from electrolocation.hardware.link import LineLink
        client.link = LineLink(dev.path, name="gantry controller")
        with pytest.raises(ProtocolError, match="longer than"):
            client.command("$$")
    finally:
        client.close()
        dev.close()


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(idle=st.sampled_from([0.0, 0.05]), drops=st.integers(0, 2), mpos=st.booleans(),
       wco=st.tuples(st.integers(-50, 50), st.integers(-50, 50)),
       targets=st.lists(st.tuples(st.floats(-290, -110), st.floats(-240, -60)), min_size=1, max_size=3))
def test_moves_reach_their_targets_whatever_the_quirks(rig_factory, idle, drops, mpos, wco, targets):
    q = GrblQuirks(idle_before_motion_s=idle, min_move_s=0.01)
    sim, dev, client = rig_factory(quirks=q, settings={10: int(mpos)}, wco_mm=(float(wco[0]), float(wco[1]), 0.0))
    client.connect()
    for x, y in targets:
        q.drop_status = drops            # up to 2 unanswered '?' per move, within the 3 retries
        reached = client.move_to(x, y, feed_mm_per_min=6000)
        # the client sends 3 decimals; GRBL moves to whole steps (lround(mm x $100), 80 steps/mm here) and
        # prints them to 3 decimals: within half a step and half a printed digit of the target
        assert reached == pytest.approx((x, y), abs=0.5 / 80 + 0.5e-3)
        assert sim.backend.xy == pytest.approx(FRAME.to_tank_m([on_step(x), on_step(y)]), abs=1e-9)


def test_a_move_slowed_by_the_max_rates_is_waited_for(rig_factory):
    # feed 6000 mm/min asked, but $110 = $111 = 1200 mm/min: GRBL takes 60 mm in 3 s. The
    # client's time-out must allow for that: from the feed alone it would be 1.5 x 0.6 s + the 1.5 s
    # margin = 2.4 s, too short; from the max rates 1.5 x 3 s + 1.5 s = 6 s, with 3 s to spare for a
    # loaded machine.
    sim, dev, client = rig_factory(quirks=GrblQuirks(realtime=True), settings={110: 1200.0, 111: 1200.0},
                                   move_margin_s=1.5)
    client.connect()
    assert client.settings()[110] == 1200.0
    client.command("$111 = 1200")                        # a rate set later is kept as well
    assert client.max_rates_mm_per_min == (1200.0, 1200.0)
    client.command("$RST=$")                             # defaults back: read again
    assert client.max_rates_mm_per_min == (5000.0, 5000.0)
    client.command("$110=1200")
    client.command("$111=1200")
    client.move_to(-190.0, -150.0, feed_mm_per_min=6000)
    t0 = time.monotonic()
    assert client.move_to(-130.0, -150.0, feed_mm_per_min=6000) == pytest.approx((-130.0, -150.0), abs=1e-3)
    assert time.monotonic() - t0 >= 3.0 - 0.05          # the simulated controller did take its time


def test_travel_time_caps_each_axis_at_its_max_rate():
    assert gp.travel_time_s((0, 0), (30, 40), 6000.0) == pytest.approx(0.5)             # 50 mm at 100 mm/s
    assert gp.travel_time_s((0, 0), (30, 40), 6000.0, 5000.0, 5000.0) == pytest.approx(0.5)  # no axis over
    assert gp.travel_time_s((0, 0), (30, 40), 9000.0, 5000.0, 5000.0) == pytest.approx(40 / (5000 / 60))
    assert gp.travel_time_s((5, 5), (5, 5), 100.0, 1.0, 1.0) == 0.0


def test_a_feed_hold_stops_a_realtime_move_where_it_is_and_a_reset_ends_it():
    sim = GrblSim(Carriage(), FRAME, quirks=GrblQuirks(realtime=True, alarm_pause_s=0.1), homed=True)
    sim.attach(lambda data: None)

    def state_and_x():
        report = gp.parse_line(sim.status_report().encode())
        return (report.state, report.substate), report.machine_mm(None)[0]

    def wait_for(pred, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            time.sleep(0.01)
        return False

    sim.receive(b"G53 G1 X-190 Y-150 F200\n")                   # 10 mm at 3.3 mm/s: 3 s
    assert wait_for(lambda: state_and_x()[0][0] == "Run")
    time.sleep(0.3)
    sim.receive(gp.FEED_HOLD)
    assert wait_for(lambda: state_and_x()[0] == ("Hold", 0))    # stopped, ready to resume
    held_at = state_and_x()[1]
    time.sleep(0.3)
    assert state_and_x()[1] == pytest.approx(held_at, abs=1e-9) and -200.0 < held_at < -190.0
    sim.receive(gp.CYCLE_START)                                  # resumes: the rest of the move
    assert wait_for(lambda: state_and_x()[0][0] == "Run")
    assert wait_for(lambda: state_and_x()[0][0] == "Idle", timeout=6.0)
    assert state_and_x()[1] == pytest.approx(-190.0, abs=1e-3)

    sim.receive(b"G53 G1 X-170 Y-150 F60\n")                    # 20 mm at 1 mm/s: 20 s
    assert wait_for(lambda: state_and_x()[0][0] == "Run")
    time.sleep(0.2)
    sim.receive(gp.FEED_HOLD)                                    # held, then reset (what abort() does)
    assert wait_for(lambda: state_and_x()[0] == ("Hold", 0))
    held_at = state_and_x()[1]
    t0 = time.monotonic()
    sim.receive(gp.SOFT_RESET)                                   # ends it now, where it was held
    assert wait_for(lambda: not sim.moving and sim.state == "Idle", timeout=2.0) and time.monotonic() - t0 < 2.0
    assert -190.0 < held_at < -170.0
    assert state_and_x()[1] == pytest.approx(held_at, abs=1e-3)  # not at the target
    assert state_and_x()[0][0] == "Idle"                          # a reset in a hold raises no alarm
    sim.receive(gp.FEED_HOLD)                                    # a hold in Idle: Hold:0 at once (GRBL)
    assert wait_for(lambda: state_and_x()[0] == ("Hold", 0))
    sim.receive(gp.CYCLE_START)                                  # nothing queued: back to Idle
    assert wait_for(lambda: state_and_x()[0][0] == "Idle")

    start = state_and_x()[1]
    sim.receive(b"G53 G1 X-150 Y-150 F60\n")                    # and a reset while it runs
    assert wait_for(lambda: state_and_x()[0][0] == "Run")
    time.sleep(0.2)
    sim.receive(gp.SOFT_RESET)
    assert wait_for(lambda: not sim.moving and sim.state == "Alarm", timeout=2.0)   # GRBL's ALARM:3
    assert start < state_and_x()[1] < start + 10.0               # about 0.2 mm along, not at -150
    sim.receive(gp.FEED_HOLD)
    time.sleep(0.05)
    assert state_and_x()[0][0] == "Alarm"                         # a hold is ignored in Alarm
    sim.stop()


def test_a_move_being_stopped_by_a_reset_takes_no_hold_and_raises_no_alarm():
    # The carriage is taken back to where a reset stopped it; while that takes time (a twin
    # settling), a feed hold or a second reset must not act on the move that is ending.
    class SlowCarriage(Carriage):
        def move_to(self, xy):
            time.sleep(0.8)
            return super().move_to(xy)

    sim = GrblSim(SlowCarriage(), FRAME, quirks=GrblQuirks(realtime=True, alarm_pause_s=0.1), homed=True)
    out = []
    sim.attach(out.append)

    def wait_for(pred, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end and not pred():
            time.sleep(0.01)
        return pred()

    try:
        sim.receive(b"G53 G1 X-180 Y-150 F60\n")
        assert wait_for(lambda: sim.state == "Run")
        time.sleep(1.0)                              # past the world's own 0.8 s move to the target
        sim.receive(gp.FEED_HOLD)
        assert wait_for(lambda: "Hold:0" in sim.status_report())
        sim.receive(gp.SOFT_RESET)                   # clean: in a hold; the move-back now runs
        assert wait_for(lambda: sim.state == "Idle", timeout=1.0)
        assert sim.moving                            # still taking the carriage back
        sim.receive(gp.FEED_HOLD)
        sim.receive(gp.SOFT_RESET)                   # abort() then a wake: a second reset
        assert wait_for(lambda: not sim.moving and sim.state == "Idle" and out.count(b"\r\n") >= 2)
        assert b"ALARM" not in b"".join(out)        # neither reset found a motion to cut short
        assert "FS:0," in sim.status_report()
        # and it moves again: 30 mm off where the hold left it (about X-199), so the Run state lasts
        # about half a second and a loaded machine's polling cannot miss it
        sim.receive(b"G53 G1 X-230 Y-150 F6000\n")
        assert wait_for(lambda: sim.state == "Run")
    finally:
        sim.stop()
