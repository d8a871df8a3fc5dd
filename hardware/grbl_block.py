"""GRBL 1.1h's G-code vocabulary and the parser's data, for the simulated controller.

The main loop's character filter (:func:`preprocess`, ``protocol.c``), ``read_float``
(``nuts_bolts.c``), the codes of ``gcode.h`` (motion modes, non-modal commands, modal groups) and the
parser's state (``gc_state``: :class:`Modal`, :class:`ParserState`) and its result
(:class:`ParsedBlock`, :class:`NotModelled`). The parser itself is
:func:`electrolocation.hardware.grbl_gcode.parse_block`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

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


def c_round(x: float) -> int:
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
