"""Faults over real pseudo-terminals: timeouts, a device that disappears mid-run."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from electrolocation.hardware import grbl_protocol as gp
from electrolocation.hardware.config import PortConfig
from electrolocation.hardware.grbl import GrblClient, SoftLimits
from electrolocation.hardware.link import DeviceGone, ReplyTimeout, RigError
from electrolocation.hardware.rig import RigBackend
from electrolocation.hardware.virtual import PtyDevice, VirtualRig
from electrolocation.twin.model_backend import ModelBackend
from electrolocation.models.scene import load_scene
from tests.helpers import PATIENT, spawn_virtual_rig



class Mute:
    """A device that takes everything and answers nothing."""

    def attach(self, write):
        pass

    def receive(self, data):
        pass

    def stop(self):
        pass


def test_gantry_reply_timeout_names_port_and_command():
    dev = PtyDevice(Mute(), name="mute")
    client = GrblClient(dev.path, soft_limits=SoftLimits(-10, 0, -10, 0), boot_timeout_s=0.2, reply_timeout_s=0.2)
    try:
        with pytest.raises(ReplyTimeout) as exc:
            client.connect()
        assert dev.path in str(exc.value) and "soft reset" in str(exc.value)
        from electrolocation.hardware.link import LineLink
        client.link = client.link or LineLink(dev.path)
        with pytest.raises(ReplyTimeout) as exc:
            client.command("$$")
        assert dev.path in str(exc.value) and "'$$'" in str(exc.value)
    finally:
        client.close()
        dev.close()


def test_partial_line_then_silence_is_a_timeout_not_a_hang():
    class Half(Mute):
        def attach(self, write):
            self.write = write

        def receive(self, data):
            if b"\n" in data:
                self.write(b"<Idle|MPos:0.0")   # cut off mid-line

    dev = PtyDevice(Half(), name="half")
    client = GrblClient(dev.path, soft_limits=SoftLimits(-10, 0, -10, 0), reply_timeout_s=0.2)
    from electrolocation.hardware.link import LineLink
    client.link = LineLink(dev.path)
    try:
        t = time.monotonic()
        with pytest.raises(ReplyTimeout, match="G21 G90"):
            client.command("G21 G90")
        assert time.monotonic() - t < 3.0
    finally:
        client.close()
        dev.close()


def _spawn_virtual_rig(only: str) -> tuple[subprocess.Popen, dict]:
    proc, ports, _ = spawn_virtual_rig("small-delrin-fresh", "--backend", "model", "--only", only, "--homed")
    return proc, ports


class FirstReplyLate:
    """A simulated device whose first reply comes ``late_s`` after its question, as a device thread
    that a loaded machine has not yet scheduled (or a child process still starting) answers."""

    def __init__(self, sim, late_s: float):
        self.sim, self.late_s, self.answered = sim, late_s, False

    def attach(self, write):
        def delayed(data):
            if not self.answered:
                time.sleep(self.late_s)
                self.answered = True
            write(data)
        self.sim.attach(delayed)

    def receive(self, data):
        self.sim.receive(data)

    def stop(self):
        self.sim.stop()


def test_a_device_slow_to_give_its_first_reply_is_waited_for_where_no_timeout_is_tested():
    """The board-fault tests once allowed the board 0.5 s for its first reply (``ID``), and a loaded
    machine took longer: ``ReplyTimeout ... (sent 'ID')``. Their timeouts are now the helpers'
    PATIENT ones; with a first reply 1.5 s late the short timeout still times out (it works), the
    patient one waits."""
    from electrolocation.hardware.board_sim import BoardSim
    scene = load_scene("small-delrin-fresh")
    be = ModelBackend(scene, np.random.default_rng(0))
    for timeout_s, fails in ((0.5, True), (PATIENT["board_timeout_s"], False)):
        dev = PtyDevice(FirstReplyLate(BoardSim(be, gain=scene.amplifier.gain), 1.5), name="late-board")
        client = BoardClient(dev.path, timeout_s=timeout_s)
        try:
            if fails:
                with pytest.raises(ReplyTimeout, match="'ID'"):
                    client.connect()
            else:
                assert client.connect().protocol == "EBP"
                assert client.measure(2).n == 2
        finally:
            client.close()
            dev.close()


def test_board_disappears_mid_run_and_the_gantry_gets_a_feed_hold():
    scene = load_scene("small-delrin-fresh")
    proc, ports = _spawn_virtual_rig("board")
    be = ModelBackend(scene, np.random.default_rng(0))
    vr = VirtualRig(be, gain=scene.amplifier.gain, board=False)
    rig = None
    try:
        cfg = vr.config(board=PortConfig(ports["board"]), **PATIENT)   # not a timeout test: the board is killed
        rig = RigBackend(cfg, scene=scene)
        record = []
        with pytest.raises(DeviceGone) as exc:
            for step, xy in enumerate([[0.0, 0.01], [0.01, 0.01], [0.02, 0.0], [0.0, -0.01]]):
                reached = rig.move_to(xy)
                if step == 2:
                    proc.send_signal(signal.SIGKILL)
                    proc.wait(10)
                m = rig.measure(3)
                record.append((reached, m.mean_v))
        assert ports["board"] in str(exc.value) and "sensor board" in str(exc.value)
        assert len(record) == 2                     # the steps before the fault are kept
        assert gp.FEED_HOLD in vr.grbl.log.realtime  # the gantry still answers: it was held and reset
        assert gp.SOFT_RESET in vr.grbl.log.realtime[vr.grbl.log.realtime.index(gp.FEED_HOLD):]
    finally:
        if proc.poll() is None:
            proc.kill()
        if rig is not None:
            rig.close()
        vr.close()


def test_gantry_disappears_mid_move_gives_a_clear_error():
    scene = load_scene("small-delrin-fresh")
    proc, ports = _spawn_virtual_rig("gantry")
    be = ModelBackend(scene, np.random.default_rng(0))
    vr = VirtualRig(be, gain=scene.amplifier.gain, gantry=False)
    rig = None
    try:
        cfg = vr.config(gantry=PortConfig(ports["gantry"]), **PATIENT)
        rig = RigBackend(cfg, scene=scene)
        rig.move_to([0.01, 0.0])
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        t = time.monotonic()
        with pytest.raises(RigError) as exc:
            rig.move_to([0.0, 0.01])
        assert ports["gantry"] in str(exc.value)
        assert isinstance(exc.value, (DeviceGone, ReplyTimeout))
        assert time.monotonic() - t < 10
    finally:
        if proc.poll() is None:
            proc.kill()
        if rig is not None:
            rig.close()
        vr.close()


class Scripted(Mute):
    """Answers every complete line with the bytes it is given."""

    def __init__(self):
        self.reply = b""

    def attach(self, write):
        self.write = write

    def receive(self, data):
        if b"\n" in data or data in (b"?", b"\x18"):
            self.write(self.reply)


@pytest.fixture(scope="module")
def scripted():
    sim = Scripted()
    dev = PtyDevice(sim, name="scripted")
    yield sim, dev
    dev.close()


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from electrolocation.hardware.board import BoardClient  # noqa: E402
from electrolocation.hardware.link import LineLink  # noqa: E402

REPLY = st.lists(st.sampled_from([b"ok", b"error:9", b"ALARM:1", b"<Idle|MPos:0.000,0.000,0.000>", b"[MSG:x]",
                                  b"[MSG:Reset to continue]",
                                  b"Grbl 1.1h ['$' for help]", b"\r", b"\n", b"<Run|MPos:1,", b"R 0 1.0*0000"])
                 | st.binary(max_size=40), max_size=6).map(b"".join)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(reply=REPLY)
def test_any_reply_bytes_give_a_result_or_a_rig_error(scripted, reply):
    sim, dev = scripted
    sim.reply = reply
    client = GrblClient(dev.path, soft_limits=SoftLimits(-10, 0, -10, 0), reply_timeout_s=0.05,
                        status_timeout_s=0.03, status_retries=1, boot_timeout_s=0.05,
                        alarm_timeout_s=0.05)
    client.link = LineLink(dev.path, name="gantry controller")
    try:
        t = time.monotonic()
        for call in (lambda: client.command("$$"), client.status):
            try:
                call()
            except RigError:
                pass
        assert time.monotonic() - t < 3.0
    finally:
        client.close()


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(reply=REPLY)
def test_any_board_reply_bytes_give_a_result_or_a_rig_error(scripted, reply):
    sim, dev = scripted
    sim.reply = reply
    client = BoardClient(dev.path, timeout_s=0.05, retries=1)
    client.link = LineLink(dev.path, name="sensor board")
    try:
        try:
            client.measure(1)
        except RigError:
            pass
    finally:
        client.close()


_CTRL_C_RUN = """
import json, signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)    # as a foreground process has it (see the test)
import numpy as np
from electrolocation.hardware import grbl_protocol as gp
from electrolocation.hardware.grbl_sim import GrblQuirks
from electrolocation.hardware.rig import RigBackend
from electrolocation.hardware.virtual import VirtualRig
from electrolocation.models.scene import load_scene
from electrolocation.twin.model_backend import ModelBackend
scene = load_scene("small-delrin-fresh")
be = ModelBackend(scene, np.random.default_rng(0))
import threading, time
# the move lasts 60 s unless interrupted: the parent's Ctrl-C comes in while it runs, however slow the machine
with VirtualRig(be, gain=scene.amplifier.gain, grbl_quirks=GrblQuirks(min_move_s=60.0)) as vr:
    rig = RigBackend(vr.config(status_timeout_s=2.0, reply_timeout_s=15.0, boot_timeout_s=15.0), scene=scene)

    def say_when_moving():           # "moving" once the controller's stepper runs the block, not before
        while vr.grbl.stepper.leg is None:
            time.sleep(0.005)
        print("moving", flush=True)

    try:
        n = len(vr.grbl.log.realtime)
        threading.Thread(target=say_when_moving, daemon=True).start()
        try:
            rig.move_to([0.02, 0.02])
            interrupted = False
        except KeyboardInterrupt:
            interrupted = True
        rt = vr.grbl.log.realtime[n:]
        print(json.dumps({"interrupted": interrupted, "hold": gp.FEED_HOLD in rt,
                          "reset_after_hold": gp.FEED_HOLD in rt and gp.SOFT_RESET in rt[rt.index(gp.FEED_HOLD):],
                          "needs_position": rig.gantry.needs_position}), flush=True)
    finally:
        rig.close()
"""


def test_ctrl_c_during_a_move_holds_and_resets_the_controller():
    """A real Ctrl-C (SIGINT) to a process whose rig is moving: the move raises KeyboardInterrupt
    after a feed hold and a soft reset, and the next move re-reads where the carriage is.

    In its own process, with Python's SIGINT handler set first: a suite started in the background
    (``pytest &`` from a script) runs with SIGINT ignored, as POSIX shells start background jobs;
    an interrupt simulated in the pytest process (``interrupt_main``) then does nothing, and a
    child process inherits the ignored signal."""
    import json
    proc = subprocess.Popen([sys.executable, "-c", _CTRL_C_RUN], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "moving", proc.stderr.read()
        proc.send_signal(signal.SIGINT)          # Ctrl-C while the move runs (it is said once it has started)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    got = json.loads(out.strip().splitlines()[-1])
    assert got == {"interrupted": True, "hold": True, "reset_after_hold": True, "needs_position": True}, got


def test_board_vanishing_mid_localisation_keeps_the_recording_and_the_history(tmp_path):
    from electrolocation.estimator.controllers import make_controller
    from electrolocation.twin.images import model_image
    from electrolocation.estimator.config import EstimatorConfig
    from electrolocation.estimator.loop import LocaliseAborted, localise
    from electrolocation.estimator.recorder import HistoryRecorder, TeeRecorder
    from electrolocation.lab.recording import RerunRecorder, open_recording

    scene = load_scene("small-delrin-fresh")
    proc, ports = _spawn_virtual_rig("board")
    be = ModelBackend(scene, np.random.default_rng(0))
    vr = VirtualRig(be, gain=scene.amplifier.gain, board=False)
    rrd = tmp_path / "run.rrd"
    hist = HistoryRecorder()
    rerun = RerunRecorder(open_recording(rrd=str(rrd)), scene=scene, owns_stream=True, live=False)

    class KillAfterTwoReadings(HistoryRecorder):
        n = 0

        def reading(self, measurement):
            self.n += 1
            if self.n == 2:
                proc.send_signal(signal.SIGKILL)
                proc.wait(10)

    rec = TeeRecorder(hist, rerun, KillAfterTwoReadings())
    rig = None
    try:
        rig = RigBackend(vr.config(board=PortConfig(ports["board"]), **PATIENT), scene=scene)
        with pytest.raises(LocaliseAborted, match="sensor board") as info:
            localise(rig, model_image(scene), scene.prior_box, make_controller("random-walk"),
                     np.random.default_rng(1), config=EstimatorConfig(n_particles=300, stop_spread_mm=0.001),
                     truth_xy_m=scene.truth_xy_m, recorder=rec, scene=scene)
        assert isinstance(info.value.__cause__, DeviceGone)
        # the result record up to the last finished step comes with the error
        assert info.value.partial.steps == 2 and len(info.value.partial.readings_v) == 2
    finally:
        rec.close()
        if proc.poll() is None:
            proc.kill()
        if rig is not None:
            rig.close()
        vr.close()
    # Two steps were complete when the board vanished: the prior and two updated beliefs are kept,
    # the recording file holds them, and the gantry, which still answered, was held and reset.
    assert [b["step"] for b in hist.beliefs] == [0, 1, 2]
    assert rrd.exists() and rrd.stat().st_size > 1000
    rt = vr.grbl.log.realtime
    assert gp.FEED_HOLD in rt and gp.SOFT_RESET in rt[rt.index(gp.FEED_HOLD):]
