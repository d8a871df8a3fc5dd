"""GRBL 1.1h's line pre-processing and G-code block parser, for the simulated controller.

A port of ``protocol_main_loop``'s character filter (``protocol.c``), ``read_float``
(``nuts_bolts.c``) and steps 1-3 of ``gc_execute_line`` (``gcode.c``): every check, in the
firmware's order, with the firmware's error code. :func:`parse_block` never executes anything; it
returns the checked block (targets already in machine mm) or the error code, and the simulator
carries the block out (step 4). Arcs (G2/G3) and probing (G38.x) pass the firmware's checks and are
then refused as not modelled (:class:`NotModelled`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

LINE_BUFFER_SIZE = 80            # protocol.h: 79 significant characters
MAX_INT_DIGITS = 8
MM_PER_INCH = 25.4
MAX_LINE_NUMBER = 10_000_000
MAX_TOOL_NUMBER = 255
N_COORDINATE_SYSTEM = 6
TLO_AXIS = 2                     # TOOL_LENGTH_OFFSET_AXIS: Z

# motion modes (gcode.h)
SEEK, LINEAR, CW_ARC, CCW_ARC, MOTION_NONE = 0, 1, 2, 3, 80
PROBE_MODES = (140, 141, 142, 143)
# non-modal commands (gcode.h)
NO_ACTION, DWELL, SET_COORD_DATA, GO_HOME_0, SET_HOME_0, GO_HOME_1, SET_HOME_1 = 0, 4, 10, 28, 38, 30, 40
ABSOLUTE_OVERRIDE, SET_COORD_OFFSET, RESET_COORD_OFFSET = 53, 92, 102
# axis commands
AXIS_NONE, AXIS_NON_MODAL, AXIS_MOTION, AXIS_TLO = 0, 1, 2, 3
# modal groups (the bit numbers of gcode.h)
G0, G1, G2, G3, G4, G5, G6, G7, G8, G12, G13, M4, M7, M8 = range(14)
PROGRAM_PAUSED, PROGRAM_END_M2, PROGRAM_END_M30 = 3, 2, 30


def _c_round(x: float) -> int:
    """C's ``round``: halves away from zero (Python's ``round`` goes to even)."""
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def preprocess(raw: bytes) -> tuple[str, bool]:
    """The main loop's filter: drop whitespace and control characters, ``/``, ``( ... )`` and ``;``
    comments; upcase; more than 79 characters set the overflow flag (``error:11``)."""
    out: list[str] = []
    overflow = paren = semicolon = False
    for c in raw:
        if overflow or paren or semicolon:
            if c == 0x29 and paren:                # ')'
                paren = False
        elif c <= 0x20 or c == 0x2F:                # whitespace, control characters, '/' (block delete)
            continue
        elif c == 0x28:                             # '('
            paren = True
        elif c == 0x3B:                             # ';'
            semicolon = True
        elif len(out) >= LINE_BUFFER_SIZE - 1:
            overflow = True
        elif 0x61 <= c <= 0x7A:
            out.append(chr(c - 32))
        else:
            out.append(chr(c))
    return "".join(out), overflow


def read_float(line: str, i: int) -> tuple[float, int] | None:
    """``read_float``: a signed decimal (no exponent) from ``line[i:]``, in float32; None if no digit."""
    n = len(line)
    negative = False
    if i < n and line[i] in "+-":
        negative = line[i] == "-"
        i += 1
    intval, exp, ndigit, decimal = 0, 0, 0, False
    while i < n:
        c = line[i]
        if "0" <= c <= "9":
            ndigit += 1
            if ndigit <= MAX_INT_DIGITS:
                if decimal:
                    exp -= 1
                intval = intval * 10 + (ord(c) - 48)
            elif not decimal:
                exp += 1
        elif c == "." and not decimal:
            decimal = True
        else:
            break
        i += 1
    if not ndigit:
        return None
    f = np.float32(intval)
    if f != 0:
        while exp <= -2:
            f = np.float32(f * np.float32(0.01))
            exp += 2
        if exp < 0:
            f = np.float32(f * np.float32(0.1))
        while exp > 0:
            f = np.float32(f * np.float32(10.0))
            exp -= 1
    return (-float(f) if negative else float(f)), i


@dataclass
class Modal:
    motion: int = SEEK
    plane: int = 0          # 0 XY, 1 ZX, 2 YZ
    units: int = 0          # 0 mm (G21), 1 inch (G20)
    distance: int = 0       # 0 absolute (G90), 1 incremental (G91)
    feed_mode: int = 0      # 0 units/min (G94), 1 inverse time (G93)
    coord_select: int = 0   # G54 .. G59 -> 0 .. 5
    program_flow: int = 0
    spindle: int = 0        # 0 off (M5), 1 CW (M3), 2 CCW (M4)
    coolant: int = 0        # 1: flood (M8)
    tool_length: int = 0    # 0 cancel (G49), 1 dynamic (G43.1)


@dataclass
class ParserState:
    """``gc_state``: what ``gc_init`` zeroes at every reset, with the G54 offsets reloaded."""

    modal: Modal = field(default_factory=Modal)
    feed_rate: float = 0.0
    spindle_speed: float = 0.0
    tool: int = 0
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))   # machine mm
    coord_system: np.ndarray = field(default_factory=lambda: np.zeros(3))
    coord_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))   # G92
    tool_length_offset: float = 0.0

    def wco(self) -> np.ndarray:
        w = self.coord_system + self.coord_offset
        w[TLO_AXIS] += self.tool_length_offset
        return w


@dataclass
class ParsedBlock:
    modal: Modal
    non_modal: int
    axis_command: int
    axis_words: int
    command_words: int
    xyz: np.ndarray                 # machine mm target (or G92 offsets)
    ijk: np.ndarray                 # G10/G28/G30 data, arc centre offsets
    f: float
    s: float
    p: float
    t: int
    l_word: int
    coord_index: int = 0            # G10: which coordinate system to write
    coord_system: np.ndarray | None = None   # the block's coordinate system offsets
    jog: bool = False


@dataclass(frozen=True)
class NotModelled:
    """A block the firmware would execute but the simulated controller does not model."""

    what: str


def parse_block(line: str, state: ParserState, coords: dict, *, jog: bool = False):
    """``gc_execute_line`` steps 1-3 for ``line`` (pre-processed). Returns a ParsedBlock, a
    NotModelled, or a GRBL error code (int). ``coords``: stored offsets, 0-5 G54-G59, 6 G28, 7 G30."""
    blk_modal = replace(state.modal)
    if jog:
        blk_modal.motion, blk_modal.feed_mode = LINEAR, 0
    axis_command = AXIS_NONE
    axis_words = ijk_words = command_words = 0
    value_words: set[str] = set()
    non_modal = NO_ACTION
    xyz, ijk = np.zeros(3), np.zeros(3)
    f = s = p = r = 0.0
    t = l_word = 0
    n_value = 0
    i = 3 if jog else 0
    while i < len(line):
        letter = line[i]
        if not ("A" <= letter <= "Z"):
            return 1
        got = read_float(line, i + 1)
        if got is None:
            return 2
        value, i = got
        int_value = math.trunc(value)
        mantissa = _c_round(100 * (value - int_value))
        if letter in "GM":
            if not 0 <= int_value <= 255:
                return 20
        if letter == "G":
            iv = int_value
            if iv in (10, 28, 30, 92) or iv in (4, 53):
                if iv in (10, 28, 30, 92) and mantissa == 0:
                    if axis_command:
                        return 24
                    axis_command = AXIS_NON_MODAL
                group = G0
                non_modal = iv
                if iv in (28, 30, 92):
                    if mantissa not in (0, 10):
                        return 20
                    non_modal += mantissa
                    mantissa = 0
            elif iv in (0, 1, 2, 3, 38, 80):
                if iv != 80:
                    if axis_command:
                        return 24
                    axis_command = AXIS_MOTION
                group = G1
                blk_modal.motion = iv
                if iv == 38:
                    if mantissa not in (20, 30, 40, 50):
                        return 20
                    blk_modal.motion += mantissa // 10 + 100
                    mantissa = 0
            elif iv in (17, 18, 19):
                group, blk_modal.plane = G2, iv - 17
            elif iv in (90, 91):
                if mantissa == 0:
                    group, blk_modal.distance = G3, iv - 90
                else:
                    group = G4
                    if mantissa != 10 or iv == 90:
                        return 20
                    mantissa = 0
            elif iv in (93, 94):
                group, blk_modal.feed_mode = G5, 94 - iv
            elif iv in (20, 21):
                group, blk_modal.units = G6, 21 - iv
            elif iv == 40:
                group = G7
            elif iv in (43, 49):
                group = G8
                if axis_command:
                    return 24
                axis_command = AXIS_TLO
                if iv == 49:
                    blk_modal.tool_length = 0
                elif mantissa == 10:
                    blk_modal.tool_length = 1
                else:
                    return 20
                mantissa = 0
            elif 54 <= iv <= 59:
                group, blk_modal.coord_select = G12, iv - 54
            elif iv == 61:
                group = G13
                if mantissa != 0:
                    return 20
            else:
                return 20
            if mantissa > 0:
                return 23
            if command_words & (1 << group):
                return 21
            command_words |= 1 << group
        elif letter == "M":
            if mantissa > 0:
                return 23
            iv = int_value
            if iv in (0, 1, 2, 30):
                group = M4
                if iv == 0:
                    blk_modal.program_flow = PROGRAM_PAUSED
                elif iv in (2, 30):
                    blk_modal.program_flow = iv
            elif iv in (3, 4, 5):
                group, blk_modal.spindle = M7, {3: 1, 4: 2, 5: 0}[iv]
            elif iv in (8, 9):                     # M7 needs ENABLE_M7, off in the default build
                group = M8
                blk_modal.coolant = 1 if iv == 8 else 0
            else:
                return 20
            if command_words & (1 << group):
                return 21
            command_words |= 1 << group
        else:
            if letter not in "FIJKLNPRSTXYZ":
                return 20
            if letter == "T" and value > MAX_TOOL_NUMBER:
                return 38
            if letter in value_words:
                return 25
            if letter in "FNPST" and value < 0.0:
                return 4
            value_words.add(letter)
            if letter in "XYZ":
                xyz["XYZ".index(letter)] = value
                axis_words |= 1 << "XYZ".index(letter)
            elif letter in "IJK":
                ijk["IJK".index(letter)] = value
                ijk_words |= 1 << "IJK".index(letter)
            elif letter == "F":
                f = value
            elif letter == "S":
                s = value
            elif letter == "P":
                p = value
            elif letter == "R":
                r = value
            elif letter == "T":
                t = int_value
            elif letter == "L":
                l_word = int_value & 0xFF
            elif letter == "N":
                n_value = int_value

    # --- step 3: error checks, in the firmware's order ---
    if axis_words and not axis_command:
        axis_command = AXIS_MOTION
    if "N" in value_words and n_value > MAX_LINE_NUMBER:
        return 27
    inches = blk_modal.units == 1
    if jog:
        if "F" not in value_words:
            return 22
        if inches:
            f *= MM_PER_INCH
    elif blk_modal.feed_mode == 1:
        if axis_command == AXIS_MOTION and blk_modal.motion not in (MOTION_NONE, SEEK) and "F" not in value_words:
            return 22
    elif state.modal.feed_mode == 0:
        if "F" in value_words:
            if inches:
                f *= MM_PER_INCH
        else:
            f = state.feed_rate
    if "S" not in value_words:
        s = state.spindle_speed
    if non_modal == DWELL:
        if "P" not in value_words:
            return 28
        value_words.discard("P")
    axis_0, axis_1 = {0: (0, 1), 1: (2, 0), 2: (1, 2)}[blk_modal.plane]
    if inches:
        for k in range(3):
            if axis_words & (1 << k):
                xyz[k] *= MM_PER_INCH
    if axis_command == AXIS_TLO and blk_modal.tool_length == 1:
        if axis_words ^ (1 << TLO_AXIS):
            return 37
    blk_coords = state.coord_system.copy()
    if command_words & (1 << G12) and state.modal.coord_select != blk_modal.coord_select:
        blk_coords = np.array(coords[blk_modal.coord_select], float)
    coord_index = 0
    if non_modal == SET_COORD_DATA:
        if not axis_words:
            return 26
        if "P" not in value_words and "L" not in value_words:
            return 28
        coord_index = math.trunc(p)
        if coord_index > N_COORDINATE_SYSTEM:
            return 29
        if l_word != 20:
            if l_word != 2 or "R" in value_words:
                return 20
        value_words -= {"L", "P"}
        coord_index = coord_index - 1 if coord_index > 0 else blk_modal.coord_select
        ijk = np.array(coords[coord_index], float)
        for k in range(3):
            if axis_words & (1 << k):
                if l_word == 20:
                    ijk[k] = state.position[k] - state.coord_offset[k] - xyz[k]
                    if k == TLO_AXIS:
                        ijk[k] -= state.tool_length_offset
                else:
                    ijk[k] = xyz[k]
    elif non_modal == SET_COORD_OFFSET:
        if not axis_words:
            return 26
        for k in range(3):
            if axis_words & (1 << k):
                xyz[k] = state.position[k] - blk_coords[k] - xyz[k]
                if k == TLO_AXIS:
                    xyz[k] -= state.tool_length_offset
            else:
                xyz[k] = state.coord_offset[k]
    else:
        if axis_command != AXIS_TLO and axis_words:
            for k in range(3):
                if not axis_words & (1 << k):
                    xyz[k] = state.position[k]
                elif non_modal != ABSOLUTE_OVERRIDE:
                    if blk_modal.distance == 0:
                        xyz[k] += blk_coords[k] + state.coord_offset[k]
                        if k == TLO_AXIS:
                            xyz[k] += state.tool_length_offset
                    else:
                        xyz[k] += state.position[k]
        if non_modal in (GO_HOME_0, GO_HOME_1):
            ijk = np.array(coords[6 if non_modal == GO_HOME_0 else 7], float)
            if axis_words:
                for k in range(3):
                    if not axis_words & (1 << k):
                        ijk[k] = state.position[k]
            else:
                axis_command = AXIS_NONE
        elif non_modal == ABSOLUTE_OVERRIDE:
            if blk_modal.motion not in (SEEK, LINEAR):
                return 30
    not_modelled = None
    if blk_modal.motion == MOTION_NONE:
        if axis_words:
            return 31
    elif axis_command == AXIS_MOTION:
        if blk_modal.motion == SEEK:
            if not axis_words:
                axis_command = AXIS_NONE
        else:
            if f == 0.0:
                return 22
            if blk_modal.motion == LINEAR:
                if not axis_words:
                    axis_command = AXIS_NONE
            elif blk_modal.motion in (CW_ARC, CCW_ARC):
                code = _arc_checks(state, xyz, ijk, r, axis_words, ijk_words, value_words, axis_0, axis_1, inches)
                if code:
                    return code
                not_modelled = "G2/G3 arcs"
            else:
                if not axis_words:
                    return 26
                if np.array_equal(np.float32(state.position), np.float32(xyz)):
                    return 33
                not_modelled = "G38 probing (no probe input)"
    if jog:
        value_words -= {"N", "F"}
    else:
        value_words -= {"N", "F", "S", "T"}
    if axis_command:
        value_words -= {"X", "Y", "Z"}
    if value_words:
        return 36
    if jog:
        if command_words & ~((1 << G3) | (1 << G6) | (1 << G0)):
            return 16
        if non_modal not in (ABSOLUTE_OVERRIDE, NO_ACTION):
            return 16
    if not_modelled:
        return NotModelled(not_modelled)
    return ParsedBlock(modal=blk_modal, non_modal=non_modal, axis_command=axis_command, axis_words=axis_words,
                       command_words=command_words, xyz=xyz, ijk=ijk, f=f, s=s, p=p, t=t, l_word=l_word,
                       coord_index=coord_index, coord_system=blk_coords, jog=jog)


def _arc_checks(state, xyz, ijk, r, axis_words, ijk_words, value_words, axis_0, axis_1, inches) -> int:
    """The G2/G3 error checks of step 3 (radius and centre-offset formats); 0 if the arc is valid."""
    if not axis_words:
        return 26
    if not axis_words & ((1 << axis_0) | (1 << axis_1)):
        return 32
    x = xyz[axis_0] - state.position[axis_0]
    y = xyz[axis_1] - state.position[axis_1]
    if "R" in value_words:
        value_words.discard("R")
        if np.array_equal(np.float32(state.position), np.float32(xyz)):
            return 33
        if inches:
            r *= MM_PER_INCH
        if 4.0 * r * r - x * x - y * y < 0:
            return 34
        return 0
    if not ijk_words & ((1 << axis_0) | (1 << axis_1)):
        return 35
    value_words -= {"I", "J", "K"}
    if inches:
        ijk = ijk * MM_PER_INCH
    target_r = math.hypot(x - ijk[axis_0], y - ijk[axis_1])
    radius = math.hypot(ijk[axis_0], ijk[axis_1])
    delta_r = abs(target_r - radius)
    if delta_r > 0.005 and (delta_r > 0.5 or delta_r > 0.001 * radius):
        return 33
    return 0
