"""The virtual rig: simulated devices behind pseudo-terminals.

:class:`PtyDevice` serves one simulator (``receive(bytes)``, ``attach(write)``)
on the master side of a pseudo-terminal; clients open the slave path with
``serial.serial_for_url`` exactly as they would a USB port. :class:`VirtualRig`
puts a :class:`~electrolocation.hardware.grbl_sim.GrblSim` and a
:class:`~electrolocation.hardware.board_sim.BoardSim` in front of one backend (the MuJoCo twin,
or any other :class:`electrolocation.estimator.backend.Backend`) and can write a rig config
pointing at the two ports.

With ``follow`` (``virtual-rig SCENE --only board --follow RIG.toml``) the gantry is a real one:
a :class:`GantryRelay` on a third pseudo-terminal passes every byte between the client and the real
controller, and moves the backend's carriage to each position the controller reports, before the
client sees the report; the simulated board then reads the twin where the real carriage is.
"""

from __future__ import annotations

import dataclasses

import errno
import os
import select
import threading
import tty

import numpy as np
import serial

from electrolocation.hardware import grbl_protocol as gp
from electrolocation.hardware.board_sim import BoardQuirks, BoardSim
from electrolocation.hardware.config import MachineFrame, PortConfig, RigConfig, format_rig_config
from electrolocation.hardware.grbl import SoftLimits
from electrolocation.hardware.grbl_sim import GrblQuirks, GrblSim
from electrolocation.hardware.link import DeviceGone


class PtyDevice:
    """One simulated device on a pseudo-terminal, served by a thread."""

    def __init__(self, sim, *, name: str = "device"):
        self.sim, self.name = sim, name
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)          # no echo, no line discipline: bytes pass as on a USB-serial port
        self.path = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._wlock = threading.Lock()
        self._thread = threading.Thread(target=self._serve, name=f"pty-{name}", daemon=True)
        sim.attach(self._write)
        self._thread.start()

    def _write(self, data: bytes) -> None:
        # Under the lock close() takes: once the fds are closed their numbers are reused by the next
        # pseudo-terminal, and a late write from this device's simulator must not land there.
        view = memoryview(data)
        with self._wlock:
            while view and not self._stop.is_set():
                try:
                    k = os.write(self.master, view)
                except BlockingIOError:
                    select.select([], [self.master], [], 0.05)
                    continue
                except OSError:
                    return
                view = view[k:]

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.master], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(self.master, 4096)
            except OSError as exc:
                if exc.errno in (errno.EIO, errno.EBADF):
                    return
                raise
            if data:
                self.sim.receive(data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.sim.stop()
        with self._wlock:
            for fd in (self.master, self._slave):
                try:
                    os.close(fd)
                except OSError:
                    pass


class GantryRelay:
    """Between a client (on a pseudo-terminal, through :class:`PtyDevice`) and a real GRBL controller
    at ``url``: bytes pass unchanged both ways; each status report's machine position (MPos, or WPos
    plus the last WCO) moves ``backend``'s carriage there (through ``frame``, clipped to the backend's
    limits) before the report is passed on, so a reading taken after a move is taken where the
    real carriage stopped. ``reports`` counts the reports seen, ``clipped`` those outside the backend."""

    def __init__(self, backend, frame: MachineFrame, url: str, *, baud: int = 115200):
        self.backend, self.frame, self.url = backend, frame, url
        try:
            self.ser = serial.serial_for_url(url, baudrate=baud, timeout=0.02, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceGone(f"cannot open the gantry controller to follow: {exc}", port=url) from None
        self.wco_mm = None
        self.reports = self.clipped = 0
        self._at = None
        self._write = None
        self._buf = bytearray()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._from_controller, name="gantry-relay", daemon=True)

    def attach(self, write) -> None:
        self._write = write
        self._thread.start()

    def receive(self, data: bytes) -> None:
        """From the client: to the controller as it is."""
        try:
            self.ser.write(data)
        except (serial.SerialException, OSError):
            pass                                   # the controller is gone; the client will time out

    def _from_controller(self) -> None:
        while not self._stop.is_set():
            try:
                chunk = self.ser.read(max(1, self.ser.in_waiting))
            except (serial.SerialException, OSError, TypeError):
                return
            if not chunk:
                continue
            self._buf += chunk
            while b"\n" in self._buf:
                line, _, rest = bytes(self._buf).partition(b"\n")
                self._buf = bytearray(rest)
                self._follow(line.rstrip(b"\r"))
                if self._write is not None:
                    self._write(line + b"\n")
            if len(self._buf) > 4096 and self._write is not None:     # no newline in sight: pass it on
                self._write(bytes(self._buf))
                self._buf.clear()

    def _follow(self, line: bytes) -> None:
        try:
            msg = gp.parse_line(line)
        except gp.GrblParseError:
            return
        if not isinstance(msg, gp.Status):
            return
        if msg.wco_mm is not None:
            self.wco_mm = msg.wco_mm
        mpos = msg.machine_mm(self.wco_mm)
        if mpos is None:
            return
        self.reports += 1
        tank = self.frame.to_tank_m(np.asarray(mpos[:2], float))
        lim = self.backend.limits
        clipped = np.array([min(max(tank[0], lim.x_min_m), lim.x_max_m), min(max(tank[1], lim.y_min_m), lim.y_max_m)])
        if not np.allclose(clipped, tank, atol=1e-12):
            self.clipped += 1
        if self._at is not None and np.allclose(self._at, clipped, atol=1e-12):
            return
        try:
            self.backend.move_to(clipped)
            self._at = clipped
        except Exception:  # noqa: BLE001 - the world failing must not stop the relay
            self._at = None

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        try:
            self.ser.close()
        except (serial.SerialException, OSError):
            pass


# Machine geometry of the virtual gantry: 800 x 800 mm of travel (over a 750 mm tank), homed at the
# (+x, +y) corner so that machine coordinates run negative; the tank centre sits at (-410, -390) mm and
# the tank's y axis points along machine -y (a table whose y carriage is mounted the other way round).
VIRTUAL_FRAME = MachineFrame(origin_mm=(-410.0, -390.0), sign=(1, -1))
VIRTUAL_TRAVEL_MM = 800.0


class VirtualRig:
    """A GRBL controller and a sensor board, simulated in front of ``backend``.

    Args:
        backend: the world (``move_to``, ``position``, ``measure``; tank frame).
        gain: the board's amplifier gain (the scene's).
        frame: tank <-> machine mapping of the virtual gantry.
        gantry, board: build only one of the two devices if False.
        realtime: moves and measurements take as long as on a real rig (a move its firmware
            trapezoid, homing its phases at the homing rates; a measurement the backend's duration
            for it), so that a rehearsal's wall times mean something. Off: as fast as the backend.
        follow: a real rig's config: instead of a simulated controller, a :class:`GantryRelay` to
            its gantry port, through its frame (the board is simulated); :meth:`config` then
            returns that rig's config with the relay's and the virtual board's ports.
    """

    def __init__(self, backend, *, gain: float, frame: MachineFrame = VIRTUAL_FRAME,
                 grbl_quirks: GrblQuirks | None = None, board_quirks: BoardQuirks | None = None,
                 grbl_settings: dict | None = None, wco_mm=(0.0, 0.0, 0.0), gantry: bool = True, board: bool = True,
                 homed: bool = False, realtime: bool = False, follow: RigConfig | None = None):
        if follow is not None:
            frame, gantry = follow.frame, False
        self.backend, self.frame = backend, frame
        self.follow = follow
        self.grbl = self.board = self.relay = None
        self.gantry_dev = self.board_dev = None
        settings = {130: VIRTUAL_TRAVEL_MM, 131: VIRTUAL_TRAVEL_MM, **(grbl_settings or {})}
        if gantry:
            if realtime:
                grbl_quirks = dataclasses.replace(grbl_quirks or GrblQuirks(), realtime=True)
            self.grbl = GrblSim(backend, frame, settings=settings, quirks=grbl_quirks, wco_mm=wco_mm, homed=homed)
            self.gantry_dev = PtyDevice(self.grbl, name="gantry")
        if follow is not None:
            self.relay = GantryRelay(backend, follow.frame, follow.gantry.port, baud=follow.gantry.baud)
            self.gantry_dev = PtyDevice(self.relay, name="gantry-relay")
        if board:
            self.board = BoardSim(backend, gain=gain, quirks=board_quirks, realtime=realtime)
            self.board_dev = PtyDevice(self.board, name="board")

    @property
    def gantry_path(self) -> str | None:
        return self.gantry_dev.path if self.gantry_dev else None

    @property
    def board_path(self) -> str | None:
        return self.board_dev.path if self.board_dev else None

    def config(self, *, workspace_tank=None, gantry_port: str | None = None, board_port: str | None = None,
               **overrides) -> RigConfig:
        """A rig config for these ports. ``workspace_tank``: a Box in the tank frame [m]
        (default: the backend's limits); soft limits are the virtual machine's travel less 1 mm.
        Following a real rig: that rig's config, with the relay's and the virtual board's ports."""
        if self.follow is not None:
            return dataclasses.replace(self.follow, gantry=PortConfig(gantry_port or self.gantry_path),
                                       board=PortConfig(board_port or self.board_path or "<none>"), **overrides)
        box = workspace_tank or self.backend.limits
        ws = self.frame.box_to_machine(box)
        soft = SoftLimits(-VIRTUAL_TRAVEL_MM + 1, -1.0, -VIRTUAL_TRAVEL_MM + 1, -1.0)
        kw = dict(gantry=PortConfig(gantry_port or self.gantry_path or "<none>"),
                  board=PortConfig(board_port or self.board_path or "<none>"), frame=self.frame,
                  workspace=ws, soft_limits=soft, feed_mm_per_min=3000.0, home="once", unlock=False)
        kw.update(overrides)
        return RigConfig(**kw)

    def write_config(self, path, **kw) -> RigConfig:
        cfg = self.config(**kw)
        with open(path, "w") as f:
            f.write(format_rig_config(cfg, comment="Virtual rig (electrolocate virtual-rig); ports valid while it runs."))
        return cfg

    def close(self) -> None:
        for dev in (self.gantry_dev, self.board_dev):
            if dev is not None:
                dev.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

