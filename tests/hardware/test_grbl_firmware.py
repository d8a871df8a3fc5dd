"""The simulated controller against GRBL 1.1h's own behaviour, byte by byte over a pseudo-terminal.

The expected behaviour and numbers come from the firmware's source (gnea/grbl 1.1h: protocol.c,
report.c, limits.c, system.c, gcode.c, planner.c; see docs/rig.md), worked out here by hand: the
trapezoid of a rest-to-rest block, the four phases of a homing cycle, the report refresh counters.
Timings are scaled down through the settings (fast homing rates, short debounce) and the alarm pause
(``alarm_pause_s``), so each test takes a second or less; the full-rate figures are bench_rig's.
"""

from __future__ import annotations

import math
import re
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from electrolocation.hardware import grbl_protocol as gp
from electrolocation.hardware.config import MachineFrame
from electrolocation.hardware.grbl_sim import GrblQuirks
from tests.helpers import Carriage, RawPort, serve_grbl

BANNER = "Grbl 1.1h ['$' for help]"
UNLOCK = "[MSG:'$H'|'$X' to unlock]"


class Rig:
    """A simulated controller on a pseudo-terminal, and a raw port to it (woken with a reset)."""

    def __init__(self, *, origin_mm=(-200.0, -150.0), settings=None, homed=True, wake=True, **quirks):
        quirks.setdefault("alarm_pause_s", 0.15)
        self.world = Carriage(0.5)     # anywhere in +/-0.5 m of the tank origin
        self.sim, self.dev, _ = serve_grbl(backend=self.world, frame=MachineFrame(origin_mm=origin_mm, sign=(1, 1)),
                                           settings=settings, homed=homed, quirks=GrblQuirks(**quirks), client=False)
        self.port = RawPort(self.dev.path)
        if wake:
            assert BANNER in self.port.ask(b"\x18", lambda t: t == BANNER)
            self.port.lines(0.05)                       # the unlock message, if locked

    def report(self) -> str:
        return self.port.ask(b"?", lambda t: t.startswith("<"))[-1]

    def cmd(self, line: str, timeout_s: float = 2.0) -> list[str]:
        """Send a line, return every line up to its ok / error:N."""
        return self.port.ask(line.encode() + b"\n", lambda t: t == "ok" or t.startswith("error:"), timeout_s)

    def close(self):
        self.port.close()
        self.dev.close()


@pytest.fixture
def rigs():
    made = []

    def make(**kw):
        r = Rig(**kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def mpos(report: str) -> tuple[float, ...]:
    return tuple(float(v) for v in re.search(r"MPos:([-\d.,]+)", report).group(1).split(","))


# --- alarms ---------------------------------------------------------------------------------------------


def test_a_reset_during_the_alarm_pause_is_thrown_away_and_the_ok_comes_before_the_banner(rigs):
    # report_alarm_message: ALARM:2, then delay_ms(500) (0.15 s here), then [MSG:Reset to continue], then
    # protocol_exec_rt_system clears EXEC_RESET: a reset sent at once is lost. Only a reset after the
    # message is heard; the offending line's ok comes after it, then the banner and the unlock message.
    r = rigs(settings={130: 100.0})
    r.port.send(b"G53 G0 X-150\n")                      # outside the 100 mm of x travel
    t_alarm = r.port.lines(2.0, lambda t: t.startswith("ALARM"))[-1][0]
    r.port.send(b"\x18?")                                # at once, as a naive client does
    got = r.port.lines(1.0)                              # nothing is answered for a second, not even '?'
    assert [t for _, t in got] == ["[MSG:Reset to continue]"]
    assert got[0][0] - t_alarm >= 0.15 - 0.01
    assert r.sim.blocked
    lines = r.port.ask(b"\x18", lambda t: t == UNLOCK)
    assert lines == ["ok", "", BANNER, UNLOCK]
    assert r.report().startswith("<Alarm|MPos:-200.000,-150.000,0.000|")   # the line never moved


def test_alarm3_for_a_reset_during_motion_pauses_then_resets_itself(rigs):
    # A reset while moving: ALARM:3, 500 ms, banner; no [MSG:Reset to continue], no second reset needed.
    # The carriage stops where it was (no deceleration), and the state stays Alarm.
    r = rigs(realtime=True)
    r.cmd("G1 X-100 F600")                               # 100 mm at 10 mm/s
    time.sleep(0.3)
    t0 = r.port.send(b"\x18")
    lines = r.port.lines(2.0, lambda t: t == UNLOCK)
    texts = [t for _, t in lines]
    assert texts == ["ALARM:3", "", BANNER, UNLOCK]
    assert lines[1][0] - t0 >= 0.15 - 0.01               # the pause before the banner
    x = mpos(r.report())[0]
    assert -200.0 + 1.0 < x < -150.0                      # ~3 mm along after 0.3 s, nowhere near the target
    assert r.report().startswith("<Alarm|")


def test_status_requests_in_the_critical_lock_are_never_answered(rigs):
    r = rigs(settings={130: 100.0})
    r.port.send(b"G53 G0 X-150\n")
    r.port.lines(1.0, lambda t: "Reset to continue" in t)
    r.port.send(b"????")
    assert r.port.lines(0.3) == []
    r.port.send(b"\x18")
    r.port.lines(1.0, lambda t: t == UNLOCK)
    assert r.port.lines(0.2) == []                       # the pending '?' were discarded by the reset


# --- homing ---------------------------------------------------------------------------------------------


def homing_time_s(distance_mm, seek_mm_min, locate_mm_min, accel, pulloff_mm, debounce_s):
    """limits_go_home for one XY cycle, per axis (both axes alike): the seek stops dead at the switch
    (no deceleration), each pull-off is a full rest-to-rest move at the seek rate, the locate stops at
    the switch one pull-off away; a debounce after each of the four phases."""
    def reach(d, v, a):                 # time to cover d from rest, accelerating at a up to v
        return math.sqrt(2 * d / a) if d <= v * v / (2 * a) else v / a + (d - v * v / (2 * a)) / v

    def rest_to_rest(d, v, a):
        return 2 * math.sqrt(d / a) if d <= v * v / a else d / v + v / a

    vs, vl = seek_mm_min / 60, locate_mm_min / 60
    return (reach(distance_mm, vs, accel) + rest_to_rest(pulloff_mm, vs, accel) + reach(pulloff_mm, vl, accel)
            + rest_to_rest(pulloff_mm, vs, accel) + 4 * debounce_s)


def test_homing_is_silent_then_one_merged_report_and_ends_at_minus_pulloff(rigs):
    # The carriage 20 mm (x) and 15 mm (y) from the switches at MPos 0 (homing towards +, $23=0).
    # Rates below the 5000 mm/min max rates: seek 50 mm/s, locate 5 mm/s, 1000 mm/s^2, 1 mm pull-off.
    s = {24: 300.0, 25: 3000.0, 26: 10, 27: 1.0, 120: 1000.0, 121: 1000.0}
    r = rigs(origin_mm=(-20.0, -15.0), settings=s, homed=False, realtime=True)
    expected = homing_time_s(20.0, 3000.0, 300.0, 1000.0, 1.0, 0.010) + 0.025   # + $1 before the ok
    t0 = r.port.send(b"$H\n")
    got = r.port.lines(0.05)             # (a '?' before the line is taken is answered first, in Alarm)
    while time.monotonic() - t0 < expected + 1.0 and not any(t == "ok" for _, t in got):
        r.port.send(b"?")
        got += r.port.lines(0.02)
    texts = [t for _, t in got]
    end = texts.index("ok")
    sent = r.sim.log.realtime.count(b"?")
    reports = [t for t in texts[:end] if t.startswith("<")]
    # a '?' that arrives before the $H line is taken is answered at once, in Alarm (on a loaded
    # machine the first few can); once homing runs, the '?'s get one report, just before the ok
    early = [t for t in reports if t.startswith("<Alarm|")]
    assert reports[:len(early)] == early
    homing = reports[len(early):]
    assert sent >= 20 and homing == texts[end - 1:end]
    assert homing[0].startswith("<Home|MPos:-1.000,-1.000,0.000|FS:0,0")
    took = got[end][0] - t0
    assert expected - 0.02 <= took <= expected + 1.5, (took, expected)   # (late only on a loaded machine)
    assert r.report().startswith("<Idle|MPos:-1.000,-1.000,0.000|")
    # the world's carriage went (as near as it can) to the home corner: machine (-1, -1) = tank (19, 14) mm
    assert r.world.xy == pytest.approx([0.019, 0.014], abs=1e-9)


def test_a_reset_during_homing_is_alarm6_and_the_homing_line_gets_its_ok(rigs):
    s = {24: 60.0, 25: 600.0, 26: 10, 120: 1000.0, 121: 1000.0}
    r = rigs(origin_mm=(-20.0, -15.0), settings=s, homed=False, realtime=True)
    r.port.send(b"$H\n")
    time.sleep(0.5)                                       # seeking at 10 mm/s: 20 mm take 2 s
    r.port.send(b"\x18")
    texts = [t for _, t in r.port.lines(2.0, lambda t: t == UNLOCK)]
    assert texts == ["ALARM:6", "ok", "", BANNER, UNLOCK]
    # sys_position restarts at 0 for each phase: the counters show the seek's ~5 mm, not the carriage
    x, y, _ = mpos(r.report())
    assert 2.0 < x < 19.5 and x == pytest.approx(y)     # ~5 mm: still seeking, short of the switch at 20


def test_homing_without_a_switch_fails_with_alarm9(rigs):
    # The seek runs its whole 1.5 x $13x without meeting the Y switch: ALARM:9, the pause, the $H line's
    # ok, then the reset the alarm causes.
    r = rigs(homed=False, missing_switch="Y")
    assert r.port.ask(b"$H\n", lambda t: t == UNLOCK) == ["ALARM:9", "ok", "", BANNER, UNLOCK]
    assert r.report().startswith("<Alarm|")


def test_the_stock_build_homes_z_first_and_leaves_unhomed_axes_alone(rigs):
    r = rigs(homed=False, homing_cycles="Z,XY")
    assert r.cmd("$H") == ["ok"]
    assert mpos(r.report()) == (-1.0, -1.0, -1.0)
    r2 = rigs(homed=False, homing_cycles="X")                # an X-only build: Y keeps its count
    assert r2.cmd("$H") == ["ok"]
    assert mpos(r2.report()) == (-1.0, -150.0, 0.0)


def test_homing_needs_22(rigs):
    r = rigs(settings={22: 0, 20: 0})
    assert r.cmd("$H") == ["error:5"]
    assert r.cmd("$HX") == ["error:5"]
    r2 = rigs(homed=False)
    assert r2.cmd("$HX") == ["error:3"]                   # single-axis homing is not compiled in


# --- motion ---------------------------------------------------------------------------------------------


def test_a_10mm_move_at_f3000_follows_the_firmwares_trapezoid(rigs):
    # $120 = 500 mm/s^2, 50 mm/s: 2.5 mm to accelerate (0.1 s), 5 mm at speed (0.1 s), 2.5 mm to stop
    # (0.1 s): 0.300 s of motion, then the $1 = 25 ms step-idle delay before the state reads Idle.
    r = rigs(realtime=True)
    r.cmd("G21 G90")
    samples = []
    t0 = r.port.send(b"G1 X-190 F3000\n")
    while time.monotonic() - t0 < 0.6:
        r.port.ask(b"?", lambda t: t.startswith("<"), 0.5)     # one '?' at a time: each report is
        samples.append((r.port.got[-1][0] - t0, r.port.got[-1][1]))   # made before it arrives
    runs = [(t, s) for t, s in samples if s.startswith("<Run")]
    assert runs and samples[-1][1].startswith("<Idle|MPos:-190.000")
    first_idle = min(t for t, s in samples if s.startswith("<Idle") and t > runs[0][0])
    assert first_idle >= 0.325 - 0.02, first_idle        # (later on a loaded machine: no upper bound)
    assert runs[-1][0] >= 0.29
    for t, s in runs:
        # never ahead of the trapezoid started when the line was sent (a profile without acceleration
        # would be: 50 t mm), and always on a whole step (80/mm) as printed to 0.001 mm
        x = mpos(s)[0] + 200.0
        assert x <= trapezoid_mm(t) + 0.02, (t, x, trapezoid_mm(t))
        k = round(mpos(s)[0] * 80)
        assert abs(mpos(s)[0] - k / 80) <= 0.0005 + 1e-9, s
    speeds = [float(re.search(r"FS:([\d.]+)", s).group(1)) for _, s in runs]
    assert max(speeds) == 3000 and min(speeds) < 3000      # FS: ramps up and down


def trapezoid_mm(t: float) -> float:
    """Distance covered after t s by 10 mm at 50 mm/s with 500 mm/s^2, from rest to rest."""
    if t <= 0.1:
        return 250.0 * t * t
    if t <= 0.2:
        return 2.5 + 50.0 * (t - 0.1)
    if t <= 0.3:
        return 10.0 - 250.0 * (0.3 - t) ** 2
    return 10.0


def test_positions_are_whole_steps_and_a_move_shorter_than_a_step_does_not_move(rigs):
    r = rigs()
    r.cmd("G21 G91")
    assert r.cmd("G1 X0.004 F100") == ["ok"]            # 0.32 of a step: the planner drops the block
    assert mpos(r.report())[0] == -200.0
    for _ in range(9):                                   # ... but the parser's position moved on:
        r.cmd("G1 X0.004")                               # 10 x 0.004 = 0.04 mm = 3.2 steps in all
    time.sleep(0.05)
    # lround((-200 + 0.04) x 80) = -15997 steps = -199.9625 mm, printed half up: -199.963 (GRBL's
    # printFloat; Python's round-half-even would print -199.962)
    assert mpos(r.report())[0] == -199.963
    assert r.cmd("G90 G1 X-10.00625") == ["ok"]          # exactly half a step: lround goes away from zero
    time.sleep(0.05)
    assert mpos(r.report())[0] == -10.013                 # -801 steps = -10.0125 mm


# --- reports ---------------------------------------------------------------------------------------------


def test_reports_carry_wco_and_ov_by_the_refresh_counts_and_bf_only_if_asked(rigs):
    # After a reset both counters are 0: report 1 has WCO (and sets the Ov counter to 1), report 2 has
    # Ov; idle, they refresh every 10 reports. Bf: only with $10 bit 1.
    r = rigs()
    reports = [r.report() for _ in range(23)]
    wco = [i + 1 for i, s in enumerate(reports) if "|WCO:" in s]
    ov = [i + 1 for i, s in enumerate(reports) if "|Ov:" in s]
    assert wco == [1, 11, 21] and ov == [2, 12, 22]
    assert not any("Bf:" in s for s in reports)
    assert r.cmd("$10=3") == ["ok"]
    assert "|Bf:15,128|" in r.report()
    r.cmd("G92 X5")                                      # a new offset forces WCO into the next report
    assert "|WCO:-205.000,0.000,0.000" in r.report()


def test_status_requests_merge_until_the_main_program_gets_to_them(rigs):
    # In a dwell the main program looks at its flags every 50 ms (delay_sec): any number of '?' sent in
    # between get one report. (Idle, each '?' is answered at once.)
    r = rigs()
    r.port.send(b"G4 P0.5\n")
    t0 = time.monotonic()
    got = []
    while time.monotonic() - t0 < 0.45:
        r.port.send(b"?")
        got += r.port.lines(0.005)
    got += r.port.lines(0.5, lambda t: t == "ok")
    reports = [t for _, t in got if t.startswith("<")]
    sent = r.sim.log.realtime.count(b"?")
    assert 3 <= len(reports) <= 11 < sent, (sent, len(reports))   # at most one per 50 ms slot
    r.port.send(b"??")
    time.sleep(0.05)
    r.port.send(b"?")
    assert len([t for _, t in r.port.lines(0.2) if t.startswith("<")]) >= 2


# --- commands the firmware accepts ----------------------------------------------------------------------


def test_relative_moves_jogging_offsets_and_comments(rigs):
    r = rigs()
    assert r.cmd("G91 (relative) G0 X5 ; five mm") == ["ok"]
    assert r.cmd("g0 y-2.5") == ["ok"]                    # lower case, modal G91
    time.sleep(0.05)
    assert mpos(r.report())[:2] == (-195.0, -152.5)
    assert r.cmd("$J=G90 G21 X-190 F1000") == ["ok"]
    time.sleep(0.05)
    assert mpos(r.report())[:2] == (-190.0, -152.5)
    assert r.cmd("$G") == ["[GC:G0 G54 G17 G21 G91 G94 M5 M9 T0 F0 S0]", "ok"]   # the jog's G90 did not stick
    assert r.cmd("G92 X0 Y0") == ["ok"]
    assert r.cmd("$#")[8:11] == ["[G92:-190.000,-152.500,0.000]", "[TLO:0.000]", "[PRB:0.000,0.000,0.000:0]"]
    assert r.cmd("G90 G0 X10") == ["ok"]                  # work coordinates, through G92
    time.sleep(0.05)
    assert mpos(r.report())[0] == -180.0
    assert r.cmd("$I") == ["[VER:1.1h.20190830:]", "[OPT:V,15,128]", "ok"]
    assert r.cmd("$") == ["[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]", "ok"]
    r.port.ask(b"\x18", lambda t: t == BANNER)           # a reset clears G92 and the modal state
    assert r.cmd("$#")[8] == "[G92:0.000,0.000,0.000]"
    assert r.cmd("$G")[0] == "[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]"


@pytest.mark.parametrize("line, reply", [
    ("G1 X1", "error:22"),            # no feed rate since the reset
    ("G17 G18", "error:21"),          # two planes: a modal group violation
    ("G0 G1 X1", "error:24"),         # two motion commands: the axis-command conflict is checked first
    ("G0 X1 X2", "error:25"),         # a repeated word
    ("G5 X1", "error:20"),            # not a G-code GRBL has
    ("G41", "error:20"),              # cutter compensation
    ("M7", "error:20"),               # mist coolant: not in the default build
    ("M6", "error:20"),
    ("A10", "error:20"),
    ("X1.2.3", "error:1"),
    ("G", "error:2"),
    ("G1.5 X1", "error:23"),
    ("F-5", "error:4"),
    ("G4", "error:28"),
    ("G92", "error:26"),
    ("G80 X1", "error:31"),
    ("G53 G2 X1 Y1 I1", "error:30"),
    ("G10 L3 P1 X0", "error:20"),
    ("T300", "error:38"),
    ("G1 X1 F10 S100 Q1", "error:20"),
    ("G0 X1 P1", "error:36"),
    ("$J=X1", "error:22"),            # a jog needs F
    ("$J=G1 X1 F100", "error:16"),    # only G90/G91, G20/G21, G53 in a jog
    ("$J=G4 P1 F100", "error:16"),
    ("$J=X1 S5 F100", "error:36"),
    ("$J X1", "error:3"),
    ("$J=G53 X100 F100", "error:15"),  # a jog outside the travel: an error, not an alarm
    ("$103=1", "error:3"),
    ("$7=1", "error:3"),
    ("$0=2", "error:6"),
    ("$1=-3", "error:4"),
    ("$x=1", "error:3"),
    ("$a=1", "error:2"),
    ("$20=1 junk", "error:3"),
    ("$$$", "error:3"),
    ("X" + "1" * 80, "error:11"),     # 79 characters at most
    ("$N5=G21", "error:3"),
])
def test_the_firmwares_own_errors(rigs, line, reply):
    r = rigs()
    assert r.cmd(line)[-1] == reply


def test_what_the_alarm_state_allows(rigs):
    r = rigs(homed=False)
    assert r.cmd("G0 X-190") == ["error:9"]
    assert r.cmd("$J=G91 X1 F100") == ["error:8"]         # 8, not 9: system_execute_line's state check
    assert r.cmd("$C") == ["error:8"]
    assert r.cmd("$N0=G21") == ["error:8"]
    assert r.cmd("") == ["ok"]                           # an empty line, and a comment-only line
    assert r.cmd("(just a comment)") == ["ok"]
    assert r.cmd("$X") == ["[MSG:Caution: Unlocked]", "ok"]
    assert r.cmd("G0 X-190") == ["ok"]


def test_arcs_and_probing_are_checked_then_said_to_be_not_modelled(rigs):
    r = rigs()
    assert r.cmd("G2 X1 Y1 F100") == ["error:35"]         # no centre offset in the plane (firmware check)
    lines = r.cmd("G2 X-190 Y-150 I5 J0 F100")
    assert lines == ["[MSG:virtual controller: G2/G3 arcs not modelled]", "error:20"]
    assert "G38" in r.cmd("G38.2 X-190 F100")[0]


def test_startup_lines_run_after_a_reset_and_after_homing(rigs):
    r = rigs()
    assert r.cmd("$N0=G91") == ["ok"]
    assert r.cmd("$N") == ["$N0=G91", "$N1=", "ok"]
    texts = r.port.ask(b"\x18", lambda t: t.startswith(">"))
    assert texts[-2:] == [BANNER, ">G91:ok"]
    assert r.cmd("$G")[0].split()[4] == "G91"


# --- any bytes at all -----------------------------------------------------------------------------------

JUNK = st.lists(st.sampled_from([b"G0X-190\n", b"G4P0.01\n", b"$H\n", b"$X\n", b"$$\n", b"$J=G91X1F100\n",
                                 b"G91G1X5F600\n", b"?", b"!", b"~", b"\x85", b"(c)\n", b"\r\n", b"$C\n",
                                 b"$SLP\n", b"$RST=#\n", b"G53G0X100\n", b"\x18"])
                | st.binary(max_size=30), max_size=8).map(b"".join)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=JUNK)
def test_any_bytes_give_replies_or_firmware_errors_never_a_hang_or_a_traceback(rigs, data):
    r = rigs(wake=False, alarm_pause_s=0.01)
    r.port.send(data)
    r.port.lines(0.1)
    # Whatever state that left it in (sleeping, held, dwelling, locked), a reset gets a banner.
    assert BANNER in r.port.ask(b"\x18", lambda t: t == BANNER, timeout_s=3.0)
    for _, text in r.port.got:
        gp.parse_line(text.encode())                      # every line is a GRBL 1.1 message
    assert r.sim.faults == [] and r.sim.alive


def test_the_receive_buffer_holds_128_bytes_while_the_main_program_is_busy(rigs):
    # serial.c: RX_BUFFER_SIZE 128; a byte that finds the ring full is dropped. In a dwell nothing is
    # taken out of it: of 20 eight-byte lines sent meanwhile, 16 fit and 4 are lost.
    r = rigs()
    r.port.send(b"G4 P0.3\n")
    deadline = time.monotonic() + 2
    while (r.sim.gstate.lines or r.sim.gstate.main_idle) and time.monotonic() < deadline:   # the dwell has begun
        time.sleep(0.002)
    r.port.send(b"G91G0X1\n" * 20)
    got = [t for _, t in r.port.lines(1.0)]
    assert got.count("ok") == 1 + 16 and r.sim.log.dropped == 4 * 8
    assert mpos(r.report())[0] == -200.0 + 16


@pytest.mark.slow
def test_realtime_pacing_at_the_firmwares_own_rates(rigs):
    # The default settings ($24=25, $25=500 mm/min, $26=250 ms, 500 mm/s^2): homing 10 mm off the
    # switches takes 10/8.333 + 3.707 s (limits.c's four phases), a 10 mm move at F3000 0.300 s + $1.
    r = rigs(origin_mm=(-10.0, -10.0), homed=False, realtime=True)
    expected = homing_time_s(10.0, 500.0, 25.0, 500.0, 1.0, 0.250) + 0.025
    t0 = r.port.send(b"$H\n")
    t_ok = r.port.lines(expected + 5.0, lambda t: t == "ok")[-1][0]
    assert expected - 0.02 <= t_ok - t0 <= expected + 2.0
    t0 = r.port.send(b"G1 X-11 F3000\nG4 P0\n")
    t_ok = [t for t, text in r.port.lines(2.0) if text == "ok"][-1]
    assert 0.325 - 0.01 <= t_ok - t0 <= 0.325 + 0.5


# --- stopping after a feed hold, and the reset in motion -------------------------------------------------

DT_SEGMENT_S = 0.010      # stepper.c: DT_SEGMENT = 1 / (ACCELERATION_TICKS_PER_SECOND * 60) min, 100 ticks/s (config.h)
QUEUED = 6 - 2            # stepper.h SEGMENT_BUFFER_SIZE = 6: a full ring holds 5, the executing one and 4 queued


@pytest.mark.parametrize("feed, firmware_mm", [(3000, 4.54), (1200, 1.31)])
def test_a_feed_hold_finishes_the_prepared_segments_then_decelerates_as_the_firmware(rigs, feed, firmware_mm):
    """After '!' GRBL 1.1h runs out the step segments it has prepared (the executing 10 ms segment and
    the 4 queued behind it: 40-50 ms at the programmed speed, by where in its segment the '!' lands),
    then decelerates at $120 = 500 mm/s^2: v (4..5) DT + v^2 / 2a. The firmware's measured stops lie
    in that band; the band at F1200 is within 0.2 mm of the firmware's 1.31 mm throughout, at F3000
    the 0.5 mm of its segment phase wide (the firmware's 4.54 mm: a '!' 9.2 ms into a segment).
    A hold without the segments stops after v^2 / 2a alone: 2.50 and 0.40 mm."""
    v, a = feed / 60.0, 500.0
    lo, hi = v * QUEUED * DT_SEGMENT_S + v * v / (2 * a), v * (QUEUED + 1) * DT_SEGMENT_S + v * v / (2 * a)
    assert lo <= firmware_mm <= hi                            # the mechanism explains the measurement
    if feed == 1200:
        assert max(abs(lo - firmware_mm), abs(hi - firmware_mm)) <= 0.2
    r = rigs(realtime=True)
    r.cmd("G21 G90")
    r.port.send(f"G1 X-100 F{feed}\n".encode())               # 100 mm: seconds of cruise
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (r.report().startswith("<Run") and mpos(r.report())[0] > -195.0):
        pass                                                   # cruising: past the 2.5 mm of acceleration
    r.port.send(gp.FEED_HOLD)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not r.report().startswith("<Hold:0"):
        pass
    final = mpos(r.report())[0]
    _, at = r.sim.log.holds[-1]                                # where the carriage was when the '!' was taken
    step = 1 / 80 + 0.0005                                     # a whole step, printed to 0.001 mm
    assert lo - step <= final - at[0] <= hi + step, (final - at[0], lo, hi)
    assert r.report().startswith("<Hold:0")
    r.port.send(gp.CYCLE_START)                                # and it resumes to the target
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not r.report().startswith("<Idle"):
        pass
    assert mpos(r.report())[0] == -100.0


def test_the_hold_band_over_the_segment_phase_with_explicit_times():
    # No clock: the simulator's own hold start for a '!' at every phase of a cruising segment, against
    # the closed form v (5 DT - phase) + v^2 / 2a.
    from electrolocation.hardware.grbl_motion import Profile
    from electrolocation.hardware.grbl_stepper import hold_decel_start_s
    for feed in (3000, 1200):
        v, a = feed / 60.0, 500.0
        prof = Profile.rest_to_rest(100.0, v, a)
        for k in range(20):
            phase = k * DT_SEGMENT_S / 20
            tau = 50 * DT_SEGMENT_S + phase                      # 0.5 s in: cruising
            t = hold_decel_start_s(tau, prof.duration_s)
            stop = prof.s(t) + prof.v(t) ** 2 / (2 * a) - prof.s(tau)
            assert stop == pytest.approx(v * ((QUEUED + 1) * DT_SEGMENT_S - phase) + v * v / (2 * a), abs=1e-9)
    prof = Profile.rest_to_rest(10.0, 50.0, 500.0)             # a '!' 20 ms before the end: the block ends first
    assert hold_decel_start_s(prof.duration_s - 0.02, prof.duration_s) == prof.duration_s


@pytest.mark.parametrize("idle_ms", [25, 100])
def test_alarm3_comes_after_the_step_idle_delay_of_a_reset_in_motion(rigs, idle_ms):
    # mc_reset (in the serial interrupt) calls st_go_idle with the alarm set, which waits $1 ms before
    # anything else runs: ALARM:3 comes $1 ms after the reset at the earliest (firmware, $1 = 25: 25.8 ms).
    r = rigs(realtime=True, settings={1: idle_ms})
    r.cmd("G21 G90")
    r.port.send(b"G1 X-100 F600\n")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not r.report().startswith("<Run"):
        pass
    t0 = r.port.send(b"\x18")
    lines = r.port.lines(30.0, lambda t: t == "ALARM:3")
    assert lines and lines[-1][1] == "ALARM:3"
    assert lines[-1][0] - t0 >= idle_ms / 1000.0 - 0.001       # a lower bound: a loaded machine only adds
