"""Line-oriented serial links and the errors every rig fault is reported with.

Both devices (the GRBL gantry controller and the sensor board) speak ASCII
lines over a serial port. :class:`LineLink` opens the port with
``serial.serial_for_url`` (so ``/dev/ttyUSB0``, ``socket://host:port`` and the
virtual rig's pseudo-terminals all work), writes whole lines ending in ``\\n``
and reads lines against a deadline, with a bound on line length so that a
device spewing garbage without newlines cannot hang or exhaust the client.

Every error names the port, the command that was sent and what came back.
"""

from __future__ import annotations

import time

import serial

from electrolocation.estimator.backend import BackendError, WorkspaceError

MAX_LINE_BYTES = 1024  # longer than any reply of either device; garbage past this is a protocol error


class RigError(BackendError):
    """A fault on one of the rig's serial ports.

    Attributes: port (the URL opened), command (what was sent, or ''), reply
    (the offending line, or '').
    """

    def __init__(self, message: str, *, port: str = "", command: str = "", reply: str = ""):
        self.port, self.command, self.reply = port, command, reply
        where = f"{port}: " if port else ""
        sent = f" (sent {command!r})" if command else ""
        got = f"; got {reply!r}" if reply else ""
        super().__init__(f"{where}{message}{sent}{got}")


class ReplyTimeout(RigError):
    """The device did not answer a command in time."""


class DeviceGone(RigError):
    """The port vanished or stopped working (unplugged, powered off, process killed)."""


class ProtocolError(RigError):
    """A line from the device could not be parsed, or failed its checksum, or broke the protocol."""


class SoftLimitError(WorkspaceError):
    """A target lies outside the configured soft limits; nothing was sent to the controller."""


def describe(data: bytes | str) -> str:
    """Printable form of a line for error messages (non-ASCII shown escaped, long lines cut)."""
    if isinstance(data, bytes):
        data = data.decode("ascii", "backslashreplace")
    return data if len(data) <= 120 else data[:117] + "..."


class LineLink:
    """A serial port that reads and writes ASCII lines.

    Args:
        url: anything ``serial.serial_for_url`` accepts.
        baud: baud rate (ignored by pseudo-terminals and sockets).
        name: a short label for messages ("gantry", "sensor board").
    """

    def __init__(self, url: str, *, baud: int = 115200, name: str = "device"):
        self.url, self.name = url, name
        try:
            self.ser = serial.serial_for_url(url, baudrate=baud, timeout=0.01, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceGone(f"cannot open the {name} port: {exc}", port=url) from None
        self._buf = bytearray()

    # --- writing -----------------------------------------------------------

    def write(self, data: bytes, *, command: str = "") -> None:
        """Write raw bytes (a line already ending in ``\\n``, or a real-time byte)."""
        try:
            self.ser.write(data)
            self.ser.flush()
        except (serial.SerialException, OSError) as exc:
            raise DeviceGone(f"the {self.name} stopped accepting data: {exc}", port=self.url,
                             command=command or describe(data)) from None

    def write_line(self, line: str) -> None:
        """Send one command line terminated by ``\\n`` only (GRBL treats ``\\r\\n`` as two lines)."""
        if "\n" in line or "\r" in line:
            raise ValueError(f"a command line must not contain line breaks: {line!r}")
        self.write(line.encode("ascii") + b"\n", command=line)

    # --- reading -----------------------------------------------------------

    def read_line(self, timeout_s: float, *, command: str = "") -> bytes | None:
        """The next line without its terminator (``\\r`` stripped), or None if none came in time.

        Raises DeviceGone if the port fails, ProtocolError if a line exceeds MAX_LINE_BYTES.
        """
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl]).rstrip(b"\r")
                del self._buf[:nl + 1]
                return line
            if len(self._buf) > MAX_LINE_BYTES:
                junk = bytes(self._buf[:MAX_LINE_BYTES])
                self._buf.clear()
                raise ProtocolError(f"the {self.name} sent a line longer than {MAX_LINE_BYTES} bytes",
                                    port=self.url, command=command, reply=describe(junk))
            if time.monotonic() >= deadline:
                return None
            try:
                waiting = self.ser.in_waiting
                chunk = self.ser.read(max(1, min(waiting, 4096)))
            except (serial.SerialException, OSError) as exc:
                raise DeviceGone(f"the {self.name} disappeared: {exc}", port=self.url,
                                 command=command) from None
            if chunk:
                self._buf += chunk

    def drain(self, quiet_s: float = 0.05, max_s: float = 1.0) -> None:
        """Discard input until the line has been quiet for ``quiet_s`` (at most ``max_s``)."""
        self._buf.clear()
        end = time.monotonic() + max_s
        last = time.monotonic()
        while time.monotonic() < end and time.monotonic() - last < quiet_s:
            try:
                chunk = self.ser.read(max(1, self.ser.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise DeviceGone(f"the {self.name} disappeared: {exc}", port=self.url) from None
            if chunk:
                last = time.monotonic()

    def close(self) -> None:
        try:
            self.ser.close()
        except (serial.SerialException, OSError):
            pass
