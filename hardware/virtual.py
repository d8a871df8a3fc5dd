"""The virtual rig: simulated devices behind pseudo-terminals.

:class:`PtyDevice` serves one simulator (``receive(bytes)``, ``attach(write)``)
on the master side of a pseudo-terminal; clients open the slave path with
``serial.serial_for_url`` exactly as they would a USB port. :class:`VirtualRig`
puts a :class:`~electrolocation.hardware.grbl_sim.GrblSim` and a
:class:`~electrolocation.hardware.board_sim.BoardSim` in front of one backend (the MuJoCo twin,
or any other :class:`electrolocation.estimator.backend.Backend`) and can write a rig config
pointing at the two ports.
"""

from __future__ import annotations

import dataclasses

import errno
import os
import select
import threading
import tty

from electrolocation.hardware.board_sim import BoardQuirks, BoardSim
from electrolocation.hardware.config import MachineFrame, PortConfig, RigConfig, format_rig_config
from electrolocation.hardware.grbl import SoftLimits
from electrolocation.hardware.grbl_sim import GrblQuirks, GrblSim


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
    """

    def __init__(self, backend, *, gain: float, frame: MachineFrame = VIRTUAL_FRAME,
                 grbl_quirks: GrblQuirks | None = None, board_quirks: BoardQuirks | None = None,
                 grbl_settings: dict | None = None, wco_mm=(0.0, 0.0, 0.0), gantry: bool = True, board: bool = True,
                 homed: bool = False, realtime: bool = False):
        self.backend, self.frame = backend, frame
        self.grbl = self.board = None
        self.gantry_dev = self.board_dev = None
        settings = {130: VIRTUAL_TRAVEL_MM, 131: VIRTUAL_TRAVEL_MM, **(grbl_settings or {})}
        if gantry:
            if realtime:
                grbl_quirks = dataclasses.replace(grbl_quirks or GrblQuirks(), realtime=True)
            self.grbl = GrblSim(backend, frame, settings=settings, quirks=grbl_quirks, wco_mm=wco_mm, homed=homed)
            self.gantry_dev = PtyDevice(self.grbl, name="gantry")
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
        (default: the backend's limits); soft limits are the virtual machine's travel less 1 mm."""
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

