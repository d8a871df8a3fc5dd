"""Sensor-board protocol EBP/1: checksum, parser, client retries, against the simulated board."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from electrolocation.estimator.backend import Measurement
from electrolocation.hardware.board import (
    BoardClient,
    BoardError,
    BoardParseError,
    BoardVersionError,
    ChecksumError,
    GainSet,
    Ident,
    Reading,
    Summary,
    crc16,
    frame_line,
    parse_board_line,
)
from electrolocation.hardware.board_sim import BoardQuirks, BoardSim
from electrolocation.hardware.link import LineLink, ProtocolError, ReplyTimeout
from electrolocation.hardware.virtual import PtyDevice
from tests.helpers import served


class FixedReadings:
    """A backend whose readings are a known sequence: 0.5, 1.5, 2.5, ... V, then the +10 V rail."""

    def __init__(self, values):
        self.values = np.asarray(values, float)

    def measure(self, n):
        r = self.values[:n]
        return Measurement(readings_v=r, mean_v=float(r.mean()), var_v=0.0, saturated=False, duration_s=0.07 * n)


def serve(values=(0.5, 1.5, 2.5, 10.0, -3.25), quirks=None, **kw):
    sim = BoardSim(FixedReadings(values), gain=60000.0, quirks=quirks)
    dev = PtyDevice(sim, name="board")
    client = BoardClient(dev.path, timeout_s=kw.pop("timeout_s", 0.3), retries=kw.pop("retries", 3))
    return sim, dev, client


@pytest.fixture
def board():
    with served(serve) as make:
        yield make


def test_crc_is_ccitt_false():
    assert crc16(b"123456789") == 0x29B1   # the catalogue check value of CRC-16/CCITT-FALSE
    assert frame_line("ok") == b"ok*%04X\r\n" % crc16(b"ok")


def test_parse_each_reply_kind():
    def line(body):
        return frame_line(body).rstrip(b"\r\n")
    i = parse_board_line(line("ID proto=EBP/1 board=b fw=1.0 rail_v=10.0"))
    assert isinstance(i, Ident) and (i.protocol, i.version, i.get("rail_v")) == ("EBP", 1, "10.0")
    assert parse_board_line(line("OK GAIN 60000.0")) == GainSet(60000.0)
    assert parse_board_line(line("R 3 -1.25e-05")) == Reading(3, -1.25e-05)
    assert parse_board_line(line("MEAS n=2 mean=1.0 var=0.5 sat=1")) == Summary(2, 1.0, 0.5, 1)
    e = parse_board_line(line("ERR 4 n out of range"))
    assert e.code == 4 and "out of range" in e.meaning


def test_a_changed_character_fails_the_checksum():
    raw = bytearray(frame_line("R 0 1.2345").rstrip(b"\r\n"))
    raw[4] = ord("7")
    with pytest.raises(ChecksumError):
        parse_board_line(bytes(raw))


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=80))
def test_any_bytes_parse_or_raise_parse_error(raw):
    try:
        parse_board_line(raw)
    except BoardParseError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet="IDOKGAINRMESnmeavrst=*0123456789.-+eE ", max_size=50))
def test_well_checksummed_garbage_is_parsed_or_refused(body):
    # Even a line whose checksum is right must parse to a message or raise a parse error.
    try:
        parse_board_line(frame_line(body).rstrip(b"\r\n"))
    except BoardParseError:
        pass


def test_measure_returns_the_boards_readings(board):
    sim, dev, client = board()
    ident = client.connect()
    assert ident.get("board") == "electrosense-virtual"
    m = client.measure(4)
    assert m.readings_v.tolist() == [0.5, 1.5, 2.5, 10.0]
    assert m.mean_v == pytest.approx(3.625)
    assert m.var_v == pytest.approx(np.var([0.5, 1.5, 2.5, 10.0], ddof=1))
    assert m.saturated == 1   # the +10 V reading is at the rail
    assert client.measure(2).saturated == 0


def test_gain(board):
    sim, dev, client = board()
    client.connect()
    assert client.set_gain(60000) == 60000.0
    with pytest.raises(BoardError, match="error 3"):
        client.set_gain(1000)


def test_corrupted_reply_is_retried(board):
    q = BoardQuirks(corrupt_line=2)
    sim, dev, client = board(quirks=q)
    client.connect()
    q.corrupt_next = 1
    m = client.measure(4)
    assert m.readings_v.tolist() == [0.5, 1.5, 2.5, 10.0]
    assert client.corrupted_replies == 1
    assert sim.log.lines.count("MEAS 4") == 2


def test_corruption_that_persists_gives_up_after_the_bounded_retries(board):
    q = BoardQuirks(corrupt_next=100)
    sim, dev, client = board(quirks=q, retries=2)
    client.link = LineLink(dev.path, name="sensor board")   # corrupted from the start: connect by hand
    with pytest.raises(ProtocolError) as exc:
        client.measure(3)
    assert "3 corrupted replies" in str(exc.value) and dev.path in str(exc.value) and "MEAS 3" in str(exc.value)
    assert sim.log.lines.count("MEAS 3") == 3


def test_wrong_protocol_version_is_refused(board):
    sim, dev, client = board(quirks=BoardQuirks(version="EBP/2"))
    with pytest.raises(BoardVersionError, match="EBP/2.*EBP/1"):
        client.connect()


def test_reply_timeout_names_port_and_command(board):
    sim, dev, client = board()
    client.connect()
    sim.quirks.silent = True
    with pytest.raises(ReplyTimeout) as exc:
        client.measure(5)
    assert dev.path in str(exc.value) and "MEAS 5" in str(exc.value)


def test_error_reply_carries_its_code(board):
    sim, dev, client = board(quirks=BoardQuirks())
    client.connect()
    sim.quirks.error_next = 5
    with pytest.raises(BoardError) as exc:
        client.measure(2)
    assert exc.value.code == 5 and "ADC fault" in str(exc.value)


def test_the_protocol_documents_example_lines_parse():
    from pathlib import Path
    doc = (Path(__file__).resolve().parents[2] / "hardware" / "PROTOCOL.md").read_text()
    replies = [line[2:].encode() for line in doc.splitlines() if line.startswith("< ")]
    msgs = [parse_board_line(r) for r in replies]
    assert isinstance(msgs[0], Ident) and msgs[0].protocol == "EBP" and msgs[0].version == 1
    values = [m.value_v for m in msgs[1:4]]
    assert values == [0.4312, 0.3925, 0.461]
    assert msgs[4].mean_v == pytest.approx(np.mean(values)) and msgs[4].var_v == pytest.approx(np.var(values, ddof=1))
