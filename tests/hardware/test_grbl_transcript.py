"""The simulated GRBL answers a scripted session exactly as recorded (``tests/data/grbl_transcript.txt``).

The transcript was recorded on the simulator before its state was gathered into one ``GrblState``;
a refactor of the simulator must leave every line of it as it is. Each line of the port session was
also read against the firmware's source and the checks of ``tests/hardware/test_grbl_firmware.py``: the
transcript only holds the behaviour still (``python -m tests.grbl_transcript --write`` records it
again, for a change of behaviour that is meant and said in its commit)."""

from __future__ import annotations

import difflib

from tests import grbl_transcript


def test_the_scripted_session_answers_as_recorded():
    expected = grbl_transcript.TRANSCRIPT.read_text()
    got = grbl_transcript.record()
    if got != expected:
        diff = "".join(difflib.unified_diff(expected.splitlines(True), got.splitlines(True), "recorded", "now", n=2))
        raise AssertionError(f"the simulated GRBL no longer answers as recorded:\n{diff[:6000]}")


def test_the_transcript_covers_the_session_it_is_meant_to():
    """Not an empty or truncated recording: the firmware's answers to each part of the script are in it."""
    text = grbl_transcript.TRANSCRIPT.read_text()
    for needle in ("$130=", "> $H", "<Run|MPos:<between>", "<Hold:0|MPos:<between>", "ALARM:3", "ALARM:2",
                   "[MSG:Reset to continue]", "[MSG:Caution: Unlocked]", "error:15", "error:21", "error:25",
                   "error:2\n", "error:20", "error:36", "|WPos:", "|Bf:15,128", "-3.5433", ">G21G91:ok",
                   "# simulator faults: 0; bytes dropped: 0", "hold at", "home (0, 1)"):
        assert needle in text, needle
    assert "(late)" not in text and "OUTSIDE" not in text
