"""GRBL 1.1h's G-code block parser, for the simulated controller.

A port of steps 1-3 of ``gc_execute_line`` (``gcode.c``): every check, in the firmware's order, with the
firmware's error code. :func:`parse_block` never executes anything; it returns the checked block
(targets already in machine mm) or the error code, and the simulator carries the block out (step 4,
:mod:`~electrolocation.hardware.grbl_system`). Arcs (G2/G3) and probing (G38.x) pass the firmware's
checks and are then refused as not modelled (:class:`NotModelled`).

It reads in pieces: the words (:func:`_read_words`: G and M commands by modal group, value words),
then the checks of step 3 (feed and values, the targets of G10, G92 and motion, the motion mode's
own checks, the words left unused). The vocabulary, the line filter and the parser's data are in
:mod:`~electrolocation.hardware.grbl_block`, imported here under their own names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from electrolocation.hardware.grbl_block import (  # noqa: F401 - re-exported: gc.X names the vocabulary
    ABSOLUTE_OVERRIDE, AXIS_MOTION, AXIS_NON_MODAL, AXIS_NONE, AXIS_TLO, CCW_ARC, CW_ARC, DWELL, G0, G1, G2, G3, G4,
    G5, G6, G7, G8, G12, G13, GO_HOME_0, GO_HOME_1, LINE_BUFFER_SIZE, LINEAR, M4, M7, M8, MAX_LINE_NUMBER,
    MAX_TOOL_NUMBER, MM_PER_INCH, MOTION_NONE, N_COORDINATE_SYSTEM, NO_ACTION, PROBE_MODES, PROGRAM_END_M2,
    PROGRAM_END_M30, PROGRAM_PAUSED, RESET_COORD_OFFSET, SEEK, SET_COORD_DATA, SET_COORD_OFFSET, SET_HOME_0,
    SET_HOME_1, TLO_AXIS, Modal, NotModelled, ParsedBlock, ParserState, c_round, preprocess, read_float)


@dataclass
class _Words:
    """What step 2 reads from a block: the block's modal state, its commands and its value words."""

    modal: Modal
    axis_command: int = AXIS_NONE
    axis_words: int = 0                  # bits of X, Y, Z
    ijk_words: int = 0                   # bits of I, J, K
    command_words: int = 0               # bits of the modal groups met
    value_words: set = field(default_factory=set)
    non_modal: int = NO_ACTION
    xyz: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ijk: np.ndarray = field(default_factory=lambda: np.zeros(3))
    f: float = 0.0
    s: float = 0.0
    p: float = 0.0
    r: float = 0.0
    t: int = 0
    l_word: int = 0
    n_value: int = 0


def parse_block(line: str, state: ParserState, coords: dict, *, jog: bool = False):
    """``gc_execute_line`` steps 1-3 for ``line`` (pre-processed). Returns a ParsedBlock, a
    NotModelled, or a GRBL error code (int). ``coords``: stored offsets, 0-5 G54-G59, 6 G28, 7 G30."""
    w = _read_words(line, state, jog)
    if isinstance(w, int):
        return w
    # --- step 3: error checks, in the firmware's order ---
    inches = w.modal.units == 1
    code = _feed_checks(w, state, jog, inches)
    if code:
        return code
    axis_0, axis_1 = {0: (0, 1), 1: (2, 0), 2: (1, 2)}[w.modal.plane]
    if inches:
        for k in range(3):
            if w.axis_words & (1 << k):
                w.xyz[k] *= MM_PER_INCH
    if w.axis_command == AXIS_TLO and w.modal.tool_length == 1:
        if w.axis_words ^ (1 << TLO_AXIS):
            return 37
    blk_coords = state.coord_system.copy()
    if w.command_words & (1 << G12) and state.modal.coord_select != w.modal.coord_select:
        blk_coords = np.array(coords[w.modal.coord_select], float)
    if w.non_modal == SET_COORD_DATA:
        got = _coord_data_target(w, state, coords)
        if isinstance(got, tuple):
            return got[0]
        coord_index = got
    else:
        coord_index = 0
        code = _offset_target(w, state, blk_coords) if w.non_modal == SET_COORD_OFFSET \
            else _motion_target(w, state, coords, blk_coords)
        if code:
            return code
    not_modelled = _motion_checks(w, state, axis_0, axis_1, inches)
    if isinstance(not_modelled, int):
        return not_modelled
    code = _leftover_checks(w, jog)
    if code:
        return code
    if not_modelled:
        return NotModelled(not_modelled)
    return ParsedBlock(modal=w.modal, non_modal=w.non_modal, axis_command=w.axis_command, axis_words=w.axis_words,
                       command_words=w.command_words, xyz=w.xyz, ijk=w.ijk, f=w.f, s=w.s, p=w.p, t=w.t,
                       l_word=w.l_word, coord_index=coord_index, coord_system=blk_coords, jog=jog)


# --- step 2: the words ----------------------------------------------------------------------------------

def _read_words(line: str, state: ParserState, jog: bool):
    """Every word of the block (a ``$J=`` line after its prefix): a _Words, or the error code."""
    w = _Words(modal=replace(state.modal))
    if jog:
        w.modal.motion, w.modal.feed_mode = LINEAR, 0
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
        mantissa = c_round(100 * (value - int_value))
        if letter in "GM":
            if not 0 <= int_value <= 255:
                return 20
            code, group = _g_word(w, int_value, mantissa) if letter == "G" else _m_word(w, int_value, mantissa)
            if code:
                return code
            if w.command_words & (1 << group):
                return 21
            w.command_words |= 1 << group
        else:
            code = _value_word(w, letter, value, int_value)
            if code:
                return code
    return w


def _g_word(w: _Words, iv: int, mantissa: int) -> tuple[int, int]:
    """A G command: (0, its modal group), or (the error code, -1) (the mantissa checks included)."""
    if iv in (10, 28, 30, 92, 4, 53, 0, 1, 2, 3, 38, 80, 43, 49):
        got = _g_axis_command(w, iv, mantissa)
    else:
        got = _g_modal_setting(w, iv, mantissa)
    if isinstance(got, int):
        return got, -1
    group, mantissa = got
    if mantissa > 0:
        return 23, -1
    return 0, group


def _g_axis_command(w: _Words, iv: int, mantissa: int):
    """The G commands that may use the axis words (non-modal, motion, tool length): (group, mantissa left)
    or the error code."""
    if iv in (10, 28, 30, 92, 4, 53):
        if iv in (10, 28, 30, 92) and mantissa == 0:
            if w.axis_command:
                return 24
            w.axis_command = AXIS_NON_MODAL
        w.non_modal = iv
        if iv in (28, 30, 92):
            if mantissa not in (0, 10):
                return 20
            w.non_modal += mantissa
            mantissa = 0
        return G0, mantissa
    if iv in (0, 1, 2, 3, 38, 80):
        if iv != 80:
            if w.axis_command:
                return 24
            w.axis_command = AXIS_MOTION
        w.modal.motion = iv
        if iv == 38:
            if mantissa not in (20, 30, 40, 50):
                return 20
            w.modal.motion += mantissa // 10 + 100
            mantissa = 0
        return G1, mantissa
    # G43.1, G49
    if w.axis_command:
        return 24
    w.axis_command = AXIS_TLO
    if iv == 49:
        w.modal.tool_length = 0
    elif mantissa == 10:
        w.modal.tool_length = 1
    else:
        return 20
    return G8, 0


def _g_modal_setting(w: _Words, iv: int, mantissa: int):
    """The other G commands (plane, distance, feed mode, units, cutter compensation, coordinate system,
    path mode): (group, mantissa left) or the error code."""
    m = w.modal
    if iv in (17, 18, 19):
        m.plane = iv - 17
        return G2, mantissa
    if iv in (90, 91):
        if mantissa == 0:
            m.distance = iv - 90
            return G3, mantissa
        if mantissa != 10 or iv == 90:
            return 20
        return G4, 0
    if iv in (93, 94):
        m.feed_mode = 94 - iv
        return G5, mantissa
    if iv in (20, 21):
        m.units = 21 - iv
        return G6, mantissa
    if iv == 40:
        return G7, mantissa
    if 54 <= iv <= 59:
        m.coord_select = iv - 54
        return G12, mantissa
    if iv == 61:
        if mantissa != 0:
            return 20
        return G13, mantissa
    return 20


def _m_word(w: _Words, iv: int, mantissa: int) -> tuple[int, int]:
    """An M command: (0, its modal group), or (the error code, -1)."""
    if mantissa > 0:
        return 23, -1
    if iv in (0, 1, 2, 30):
        if iv == 0:
            w.modal.program_flow = PROGRAM_PAUSED
        elif iv in (2, 30):
            w.modal.program_flow = iv
        return 0, M4
    if iv in (3, 4, 5):
        w.modal.spindle = {3: 1, 4: 2, 5: 0}[iv]
        return 0, M7
    if iv in (8, 9):                     # M7 needs ENABLE_M7, off in the default build
        w.modal.coolant = 1 if iv == 8 else 0
        return 0, M8
    return 20, -1


def _value_word(w: _Words, letter: str, value: float, int_value: int) -> int:
    """A value word (F, I-K, L, N, P, R, S, T, X-Z): 0, or the error code."""
    if letter not in "FIJKLNPRSTXYZ":
        return 20
    if letter == "T" and value > MAX_TOOL_NUMBER:
        return 38
    if letter in w.value_words:
        return 25
    if letter in "FNPST" and value < 0.0:
        return 4
    w.value_words.add(letter)
    if letter in "XYZ":
        w.xyz["XYZ".index(letter)] = value
        w.axis_words |= 1 << "XYZ".index(letter)
    elif letter in "IJK":
        w.ijk["IJK".index(letter)] = value
        w.ijk_words |= 1 << "IJK".index(letter)
    elif letter in "FSPR":
        setattr(w, letter.lower(), value)
    elif letter == "T":
        w.t = int_value
    elif letter == "L":
        w.l_word = int_value & 0xFF
    else:                                   # N
        w.n_value = int_value
    return 0


# --- step 3: the checks, in the firmware's order ------------------------------------------------------

def _feed_checks(w: _Words, state: ParserState, jog: bool, inches: bool) -> int:
    """The line number, the feed rate (units, inverse time, jog), the spindle speed and the dwell's P."""
    if w.axis_words and not w.axis_command:
        w.axis_command = AXIS_MOTION
    if "N" in w.value_words and w.n_value > MAX_LINE_NUMBER:
        return 27
    if jog:
        if "F" not in w.value_words:
            return 22
        if inches:
            w.f *= MM_PER_INCH
    elif w.modal.feed_mode == 1:
        if w.axis_command == AXIS_MOTION and w.modal.motion not in (MOTION_NONE, SEEK) and "F" not in w.value_words:
            return 22
    elif state.modal.feed_mode == 0:
        if "F" in w.value_words:
            if inches:
                w.f *= MM_PER_INCH
        else:
            w.f = state.feed_rate
    if "S" not in w.value_words:
        w.s = state.spindle_speed
    if w.non_modal == DWELL:
        if "P" not in w.value_words:
            return 28
        w.value_words.discard("P")
    return 0


def _coord_data_target(w: _Words, state: ParserState, coords: dict):
    """G10 L2/L20: the coordinate system's index (with its new offsets in ``w.ijk``), or (error code,)."""
    if not w.axis_words:
        return (26,)
    if "P" not in w.value_words and "L" not in w.value_words:
        return (28,)
    coord_index = math.trunc(w.p)
    if coord_index > N_COORDINATE_SYSTEM:
        return (29,)
    if w.l_word != 20:
        if w.l_word != 2 or "R" in w.value_words:
            return (20,)
    w.value_words -= {"L", "P"}
    coord_index = coord_index - 1 if coord_index > 0 else w.modal.coord_select
    w.ijk = np.array(coords[coord_index], float)
    for k in range(3):
        if w.axis_words & (1 << k):
            if w.l_word == 20:
                w.ijk[k] = state.position[k] - state.coord_offset[k] - w.xyz[k]
                if k == TLO_AXIS:
                    w.ijk[k] -= state.tool_length_offset
            else:
                w.ijk[k] = w.xyz[k]
    return coord_index


def _offset_target(w: _Words, state: ParserState, blk_coords) -> int:
    """G92: the new G92 offsets in ``w.xyz``."""
    if not w.axis_words:
        return 26
    for k in range(3):
        if w.axis_words & (1 << k):
            w.xyz[k] = state.position[k] - blk_coords[k] - w.xyz[k]
            if k == TLO_AXIS:
                w.xyz[k] -= state.tool_length_offset
        else:
            w.xyz[k] = state.coord_offset[k]
    return 0


def _motion_target(w: _Words, state: ParserState, coords: dict, blk_coords) -> int:
    """Any other block: the target in machine mm (absolute, incremental or G53), and G28/G30's stored position."""
    if w.axis_command != AXIS_TLO and w.axis_words:
        for k in range(3):
            if not w.axis_words & (1 << k):
                w.xyz[k] = state.position[k]
            elif w.non_modal != ABSOLUTE_OVERRIDE:
                if w.modal.distance == 0:
                    w.xyz[k] += blk_coords[k] + state.coord_offset[k]
                    if k == TLO_AXIS:
                        w.xyz[k] += state.tool_length_offset
                else:
                    w.xyz[k] += state.position[k]
    if w.non_modal in (GO_HOME_0, GO_HOME_1):
        w.ijk = np.array(coords[6 if w.non_modal == GO_HOME_0 else 7], float)
        if w.axis_words:
            for k in range(3):
                if not w.axis_words & (1 << k):
                    w.ijk[k] = state.position[k]
        else:
            w.axis_command = AXIS_NONE
    elif w.non_modal == ABSOLUTE_OVERRIDE:
        if w.modal.motion not in (SEEK, LINEAR):
            return 30
    return 0


def _motion_checks(w: _Words, state: ParserState, axis_0: int, axis_1: int, inches: bool):
    """The motion mode's checks: the error code, or what is not modelled ("" if it all is)."""
    m = w.modal
    if m.motion == MOTION_NONE:
        if w.axis_words:
            return 31
        return ""
    if w.axis_command != AXIS_MOTION:
        return ""
    if m.motion == SEEK:
        if not w.axis_words:
            w.axis_command = AXIS_NONE
        return ""
    if w.f == 0.0:
        return 22
    if m.motion == LINEAR:
        if not w.axis_words:
            w.axis_command = AXIS_NONE
        return ""
    if m.motion in (CW_ARC, CCW_ARC):
        code = _arc_checks(state, w.xyz, w.ijk, w.r, w.axis_words, w.ijk_words, w.value_words, axis_0, axis_1,
                           inches)
        return code or "G2/G3 arcs"
    if not w.axis_words:
        return 26
    if np.array_equal(np.float32(state.position), np.float32(w.xyz)):
        return 33
    return "G38 probing (no probe input)"


def _leftover_checks(w: _Words, jog: bool) -> int:
    """Value words no command used (36), and what a jog may not contain (16)."""
    if jog:
        w.value_words -= {"N", "F"}
    else:
        w.value_words -= {"N", "F", "S", "T"}
    if w.axis_command:
        w.value_words -= {"X", "Y", "Z"}
    if w.value_words:
        return 36
    if jog:
        if w.command_words & ~((1 << G3) | (1 << G6) | (1 << G0)):
            return 16
        if w.non_modal not in (ABSOLUTE_OVERRIDE, NO_ACTION):
            return 16
    return 0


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
