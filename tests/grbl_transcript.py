"""A scripted session with the simulated GRBL, recorded line for line (``tests/data/grbl_transcript.txt``).

Two parts. The first drives the simulator through its real pseudo-terminal, as a host would: ``$$``,
homing, moves with feeds, G90/G91, G20/G21, G10/G92 offsets, status reports during and after moves,
feed hold and resume, soft resets, a soft-limit alarm, ``$X``, check mode, startup lines, jogging and
the firmware's error codes for bad blocks. Every line the controller sends is recorded; the few that
depend on wall time (a position taken in mid-move, after a hold or a reset that stopped a move
part-way) are recorded by what is certain about them (the state word, the fields other than the
position, and whether the position lies between the move's start and its target). Every other report
comes after a ``G4 P0``, whose ``ok`` the firmware sends only once motion has ended.

The second part calls the simulator's pure pieces directly, where everything is deterministic: the
G-code parser on a list of blocks, the planner, homing cycles, the segment buffer's feed hold and the
status-report formatter.

``python -m tests.grbl_transcript --write`` writes the transcript again (only when a change of
behaviour is meant, and said in its commit); the test ``tests/hardware/test_grbl_transcript.py``
replays the script and compares.
"""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path

import numpy as np

from electrolocation.hardware import grbl_format as fmt
from electrolocation.hardware import grbl_gcode as gc
from electrolocation.hardware import grbl_motion as gm
from electrolocation.hardware import grbl_stepper as gs
from electrolocation.hardware.config import MachineFrame
from electrolocation.hardware.grbl_sim import DEFAULT_SETTINGS, GrblQuirks
from tests.helpers import Carriage, RawPort, serve_grbl

TRANSCRIPT = Path(__file__).parent / "data" / "grbl_transcript.txt"
BANNER = "Grbl 1.1h ['$' for help]"
UNLOCK = "[MSG:'$H'|'$X' to unlock]"
MOVING_S = 2.0             # min_move_s while a report is taken in mid-move: far longer than a report's trip
SETTLE_S = 0.5             # for a hold or a jog cancel to complete (a few ms; generous, for a loaded machine)
PATIENT_S = 20.0           # a reply that does come, on a loaded machine

_MPOS = re.compile(r"(MPos|WPos):([-\d.]+),([-\d.]+),([-\d.]+)")

# Blocks that the firmware refuses, each with a different check (and a few it accepts).
BAD_BLOCKS = [
    "1", "G0 X", "X-1 X-2", "G0 G1 X-1", "G1.5 X-1", "M1.5", "Q1", "G1 X-5", "$100=-1", "$0=2",
    "$999=1", "$Q", "$$x", "$X1", "G4", "G10 L2 P7 X0", "G10 L3 P1 X0", "G10 X-1", "G92", "G80 X-1",
    "G53 G2 X-1 Y-1 R5", "G0 X-10 P1", "T300", "N99999999", "G43.1 X1", "G61.1", "G90.1", "G91.1",
    "S-1", "F-1", "G20 G21", "M3 M5", "G17 G18", "G54 G55", "M8 M9", "G38.2 X-10 F100",
    "G2 X-10 Y-10 R1 F100", "G2 X-10 Y-10 I-5 F100", "G3 X-10 F100", "G1 G28 X-1", "G28.2", "G1 F100",
    "$J=G0 X-1 F100", "$J=X-1", "$J=G91 X-1 F100 M3", "$JX-1", "G" + "0" * 80, "X-1 ; a comment",
    "(a comment only)", "g0x-3y-4", "G93 G1 X-5", "M7", "M0.1", "G4 P-1",
]

# Blocks for the parser alone, from a parser state with offsets set (machine mm out).
PARSE_BLOCKS = [
    "G0 X-10 Y-20", "G1 X-10 Y-20 F600", "G91 G1 X5 F100", "G20 G0 X1 Y2", "G20 G1 X1 F10", "G53 G0 X-1 Y-1",
    "G55 G0 X0 Y0", "G10 L2 P2 X-5 Y-6 Z-7", "G10 L20 P0 X1 Y1", "G92 X0 Y0", "G92 Z3", "G92.1", "G28",
    "G28 X-3", "G30.1", "G4 P0.25", "G93 G1 X-7 F2", "M3 S1000", "M4 S-1", "M8", "G43.1 Z2", "G49",
    "G0 X1.23456789 Y-0.0005", "X-1.5", "G17 G2 X-10 Y-10 R20 F100", "G19 G2 Y-1 Z-1 J-1 F100",
    "G38.3 X-5 F100", "N12 G1 X-2 F50", "T7 M5", "G0 X-1 Y-1 Z-1", "G21 G90 G94 G54 G17 G40 G61",
]
JOG_BLOCKS = ["$J=G91 X-1 F100", "$J=X-3 Y-4 F200", "$J=G20 X-1 F10", "$J=G53 X-2 F100", "$J=G91 G1 X-1 F100",
              "$J=X-1", "$J=G4 P1 F100"]


class _Session:
    def __init__(self, **quirks):
        quirks.setdefault("alarm_pause_s", 0.1)
        self.world = Carriage(0.5)
        frame = MachineFrame(origin_mm=(-200.0, -150.0), sign=(1, 1))
        self.sim, self.dev, _ = serve_grbl(backend=self.world, frame=frame, quirks=GrblQuirks(**quirks), homed=False,
                                           client=False)
        self.port = RawPort(self.dev.path)
        self.out: list[str] = []
        self.at = np.zeros(3)               # the machine position of the last report after motion

    def close(self):
        self.port.close()
        self.dev.close()

    def _record(self, sent: str, lines: list[str]) -> list[str]:
        self.out.append(f"> {sent}")
        self.out.extend(f"< {text}" for text in lines)
        return lines

    def cmd(self, line: str) -> list[str]:
        got = self.port.ask(line.encode() + b"\n", lambda t: t == "ok" or t.startswith("error:"), PATIENT_S)
        return self._record(line, got)

    def until(self, sent: str, data: bytes, last: str) -> list[str]:
        """Send ``data`` and record every line up to ``last``."""
        return self._record(sent, self.port.ask(data, lambda t: t == last, PATIENT_S))

    def report(self) -> str:
        """A report after motion has ended (its position recorded exactly)."""
        got = self._record("?", self.port.ask(b"?", lambda t: t.startswith("<"), PATIENT_S))
        m = _MPOS.search(got[-1])
        if m and m.group(1) == "MPos":
            self.at = np.array([float(v) for v in m.groups()[1:]])
        return got[-1]

    def report_between(self, start_mm, target_mm) -> None:
        """A report whose position depends on wall time: recorded with the position replaced by
        whether it lies between ``start_mm`` and ``target_mm`` (machine mm)."""
        got = self.port.ask(b"?", lambda t: t.startswith("<"), PATIENT_S)
        text = got[-1]
        m = _MPOS.search(text)
        pos = np.array([float(v) for v in m.groups()[1:]])
        lo, hi = np.minimum(start_mm, target_mm) - 1e-6, np.maximum(start_mm, target_mm) + 1e-6
        inside = bool(np.all((pos >= lo) & (pos <= hi)))
        text = text.replace(m.group(0), f"{m.group(1)}:<{'between' if inside else 'OUTSIDE'}>")
        self._record("?", got[:-1] + [text])

    def rt(self, sent: str, data: bytes) -> None:
        self.port.send(data)
        self.out.append(f"> {sent}")

    def pause(self, seconds: float) -> None:
        time.sleep(seconds)

    def note(self, text: str) -> None:
        self.out.append(f"# {text}")


def record_port_session() -> list[str]:
    s = _Session()
    try:
        _port_script(s)
        extra = [text for _, text in s.port.lines(0.2)]       # nothing may be left unanswered
        s.out.extend(f"< (late) {t}" for t in extra)
        s.out.append(f"# simulator faults: {len(s.sim.faults)}; bytes dropped: {s.sim.log.dropped}")
    finally:
        s.close()
    return s.out


def _port_script(s: _Session) -> None:
    s.note("power-up: locked in Alarm until homed; woken by a reset")
    s.until("0x18", b"\x18", UNLOCK)
    s.cmd("$$")
    s.cmd("G0 X-10")
    s.cmd("$G")
    s.cmd("$H")
    s.report()
    s.cmd("$#")
    s.cmd("$I")
    s.cmd("$N")
    s.note("moves with feeds, absolute and incremental, mm and inches")
    for line in ("G21 G90 G0 X-10 Y-20", "G1 X-50 Y-40 F1200", "G91 G1 X5 Y-5 F600", "G90",
                 "G20 G0 X-2 Y-1", "G1 X-3 F20", "G21", "G91 G0 X-2.0004 Y0.0126 Z-0.5", "G90"):
        s.cmd(line)
        s.cmd("G4 P0")
        s.report()
    s.cmd("$G")
    s.note("work offsets: G10 L2, G10 L20, G92, G92.1")
    s.cmd("G10 L2 P1 X-100 Y-100")
    s.report()
    s.cmd("$#")
    s.cmd("G0 X10 Y10")
    s.cmd("G4 P0")
    s.report()
    s.cmd("G10 L20 P1 X0 Y0")
    s.cmd("$#")
    s.cmd("G92 X1 Y2")
    s.report()
    s.cmd("$#")
    s.cmd("G55")
    s.report()
    s.cmd("G54 G92.1")
    s.report()
    s.cmd("G10 L2 P1 X0 Y0")
    s.cmd("$#")
    s.note("report formats: WPos, buffer state, inches")
    for setting in ("$10=0", "$10=3", "$13=1", "$10=2", "$13=0", "$10=1"):
        s.cmd(setting)
        s.report()
    for _ in range(11):            # the WCO and Ov refresh counts
        s.report()
    s.note("a report in mid-move, a feed hold, a report in the hold, a resume")
    s.cmd("G0 X-200 Y-150")
    s.cmd("G4 P0")
    s.report()
    start, target = s.at.copy(), np.array([-150.0, -120.0, 0.0])
    s.sim.quirks.min_move_s = MOVING_S
    s.cmd("G1 X-150 Y-120 F1000")
    s.pause(0.3)
    s.report_between(start, target)
    s.rt("!", b"!")
    s.pause(SETTLE_S)
    s.report_between(start, target)
    s.rt("~", b"~")
    s.cmd("G4 P0")
    s.report()
    s.note("a soft reset in mid-move: ALARM:3, then the banner; the counters stop where they were")
    start, target = s.at.copy(), np.array([-100.0, -100.0, 0.0])
    s.cmd("G0 X-100 Y-100")
    s.pause(0.3)
    s.until("0x18", b"\x18", UNLOCK)
    s.report_between(start, target)
    s.cmd("G0 X-10")
    s.cmd("$X")
    s.sim.quirks.min_move_s = 0.0
    s.cmd("$H")
    s.report()
    s.note("soft limits: a jog outside is refused, a move outside is ALARM:2 until reset")
    s.cmd("$20=1")
    s.cmd("$J=G91 X10 F100")
    s.cmd("$J=G91 X-5 Y-5 F600")
    s.pause(0.3)
    s.report()
    # ALARM:2 and the firmware's "reset to continue"; the line's ok comes after the reset
    s.until("G0 X10", b"G0 X10\n", "[MSG:Reset to continue]")
    s.rt("?", b"?")                # never answered in the critical lock
    s.pause(0.2)
    s.until("0x18", b"\x18", UNLOCK)
    s.report()
    s.cmd("$X")
    s.cmd("$20=0")
    s.report()
    s.note("a jog cancelled in mid-jog")
    start, target = s.at.copy(), s.at + np.array([-20.0, 0.0, 0.0])
    s.sim.quirks.min_move_s = MOVING_S
    s.cmd("$J=G91 X-20 F600")
    s.pause(0.3)
    s.report_between(start, target)
    s.rt("0x85", b"\x85")
    s.pause(SETTLE_S)
    s.report_between(start, target)
    s.sim.quirks.min_move_s = 0.0
    s.cmd("G4 P0")
    s.note("the firmware's error codes")
    for line in BAD_BLOCKS:
        s.cmd(line)
    s.cmd("G4 P0")
    s.report()
    s.cmd("$G")
    s.note("check mode, program end, startup lines")
    s.cmd("$C")
    s.cmd("G0 X-30 Y-30")
    s.cmd("G4 P0")
    s.report()
    s.until("$C", b"$C\n", BANNER)
    s.cmd("M2")
    s.cmd("$N0=G21 G91")
    s.cmd("$N1=G4 P-1")
    s.cmd("$N")
    s.until("0x18", b"\x18", ">G21G91:ok")
    s.cmd("$G")
    s.until("$RST=#", b"$RST=#\n", ">G21G91:ok")
    s.cmd("$#")
    s.until("$RST=*", b"$RST=*\n", BANNER)
    s.cmd("$N")
    s.until("$SLP", b"$SLP\n", "[MSG:Sleeping]")
    s.report()
    s.until("0x18", b"\x18", UNLOCK)


# --- the pure pieces ------------------------------------------------------------------------------------

def _arr(v) -> str:
    return "[" + ",".join(repr(float(x)) for x in np.asarray(v, float)) + "]"


def _block(b) -> str:
    if isinstance(b, int):
        return f"error:{b}"
    if isinstance(b, gc.NotModelled):
        return f"not modelled: {b.what}"
    m = b.modal
    modal = (m.motion, m.plane, m.units, m.distance, m.feed_mode, m.coord_select, m.program_flow, m.spindle,
             m.coolant, m.tool_length)
    return (f"modal={modal} nm={b.non_modal} ax={b.axis_command} aw={b.axis_words} cw={b.command_words} "
            f"xyz={_arr(b.xyz)} ijk={_arr(b.ijk)} f={b.f!r} s={b.s!r} p={b.p!r} t={b.t} l={b.l_word} "
            f"ci={b.coord_index} cs={_arr(b.coord_system)} jog={b.jog}")


def _parser_state() -> tuple[gc.ParserState, dict]:
    coords = {i: np.array([-1.0 - i, -2.0 - i, -0.5 * i]) for i in range(8)}
    p = gc.ParserState()
    p.coord_system = coords[0].copy()
    p.coord_offset = np.array([0.25, -0.5, 1.0])
    p.position = np.array([-12.5, -7.25, -3.0])
    p.tool_length_offset = 0.75
    p.feed_rate = 321.0
    p.spindle_speed = 12.0
    return p, coords


def record_pure() -> list[str]:
    out = ["# the G-code parser (gcode.c steps 1-3), from a state with offsets"]
    for inches in (False, True):
        for line in PARSE_BLOCKS + JOG_BLOCKS:
            p, coords = _parser_state()
            p.modal.units = int(inches)
            text, overflow = gc.preprocess(line.encode())
            jog = text.startswith("$J=")
            got = gc.parse_block(text, p, coords, jog=jog)
            out.append(f"parse {'G20 ' if inches else ''}{line!r} -> {_block(got)}")
    for line in BAD_BLOCKS:
        text, overflow = gc.preprocess(line.encode())
        if text.startswith("$") and not text.startswith("$J="):
            continue
        p, coords = _parser_state()
        out.append(f"parse {line!r} -> overflow={overflow} "
                   f"{_block(gc.parse_block(text, p, coords, jog=text.startswith('$J=')))}")
    for raw in ("1.5", "-0.0625", "+12345678901", ".5", "-.", "3.14159265358979", "00012.000100", "7e3"):
        out.append(f"read_float {raw!r} -> {gc.read_float(raw, 0)}")
    out.append("# the planner")
    settings = dict(DEFAULT_SETTINGS)
    for start, target, kw in (((0, 0, 0), (-10.0, 0.0, 0.0), dict(feed_mm_per_min=3000.0)),
                              ((0, 0, 0), (-10.0, -20.0, -1.0), dict(rapid=True)),
                              ((800, -80, 0), (3.3, -4.4, 0.0), dict(feed_mm_per_min=2.0, inverse_time=True)),
                              ((0, 0, 0), (0.004, 0.0, 0.0), dict(feed_mm_per_min=100.0)),
                              ((0, 0, 0), (-0.5, -0.5, 0.0), dict(feed_mm_per_min=0.1))):
        b = gm.plan_block(start, target, settings, **kw)
        if b is None:
            out.append(f"plan {start} -> {target} {kw}: empty block")
            continue
        prof = gm.Profile.rest_to_rest(b.length_mm, b.speed_mm_s, b.accel_mm_s2)
        out.append(f"plan {start} -> {target} {kw}: end={b.end} L={float(b.length_mm)!r} a={float(b.accel_mm_s2)!r} "
                   f"v={float(b.speed_mm_s)!r} T={float(prof.duration_s)!r} "
                   f"s(T/3)={float(prof.s(prof.duration_s / 3))!r}")
    out.append("# the segment buffer's feed hold (10 mm at F3000 and at F1200, '!' at various times)")
    for feed in (3000.0, 1200.0):
        b = gm.plan_block((0, 0, 0), (10.0, 0.0, 0.0), settings, feed_mm_per_min=feed)
        prof = gm.Profile.rest_to_rest(b.length_mm, b.speed_mm_s, b.accel_mm_s2)
        for t in (0.0, 0.0049, 0.05, 0.1, 0.1099, 0.11, 0.15, prof.duration_s - 0.03):
            t_dec = gs.hold_decel_start_s(t, prof.duration_s)
            v = prof.v(t_dec)
            stop = prof.s(t_dec) + v * v / (2 * b.accel_mm_s2)
            out.append(f"F{feed:g} hold at {t:.4f} s: decelerates from {float(t_dec)!r} s at {float(v)!r} mm/s, "
                       f"stops at {float(min(stop, b.length_mm))!r} mm ({float(stop - prof.s(t))!r} mm after the '!')")
    out.append("# homing cycles")
    for axes, pos, extra, missing in (((0, 1), (-150.0, -20.0, 0.0), {}, ""), ((2,), (0.0, 0.0, -5.0), {}, ""),
                                      ((0, 1), (-30.0, -40.0, 0.0), {23: 3}, ""),
                                      ((0, 1), (-30.0, -40.0, 0.0), {}, "Y"), ((0,), (-700.0, 0.0, 0.0), {}, "")):
        cyc = gm.homing_cycle(axes, pos, {**settings, **extra}, missing_switch=missing)
        phases = "; ".join(f"{ph.name} dir={ph.direction} stop={float(ph.stop_mm)!r} t={float(ph.motion_s)!r}"
                           for ph in cyc.phases)
        out.append(f"home {axes} from {pos} {extra} missing={missing!r}: final={cyc.final_mm} "
                   f"failure={cyc.failure} T={float(cyc.duration_s)!r} | {phases}")
    out.append(f"homing cycles 'Z,XY' -> {gm.parse_homing_cycles('Z,XY')}")
    out.append("# printFloat and a status report")
    for v, d in ((0.0625, 3), (-0.00001, 3), (1234.5678, 1), (-200.0, 3), (0.5, 0), (99.99995, 4)):
        out.append(f"print_float({v!r}, {d}) -> {fmt.print_float(v, d)}")
    counters = fmt.ReportCounters()
    for i in range(12):
        out.append(fmt.status_report(state="Run" if i % 3 else "Idle", mpos_mm=(-1.5, -2.25, 0.125),
                                     wco_mm=np.array([1.0, 2.0, 0.5]), settings={**settings, 10: i % 4, 13: i % 2},
                                     counters=counters, feed_mm_per_min=1234.5, spindle_rpm=0.0, planner_free=15,
                                     rx_free=128, accessories="F" if i > 6 else ""))
    return out


def record() -> str:
    return "\n".join(["# port session"] + record_port_session() + ["# pure pieces"] + record_pure()) + "\n"


if __name__ == "__main__":
    text = record()
    if "--write" in sys.argv:
        TRANSCRIPT.parent.mkdir(parents=True, exist_ok=True)
        TRANSCRIPT.write_text(text)
        print(f"wrote {TRANSCRIPT} ({text.count(chr(10))} lines)")
    else:
        sys.stdout.write(text)
