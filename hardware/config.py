"""The rig config file (TOML) and the tank <-> machine frame mapping.

The file speaks millimetres in machine coordinates, which is what a GRBL
controller reports: after homing they usually run *negative* from the home
corner. Nothing about the direction or origin is assumed: the ``[frame]``
table says where the tank origin lies in machine coordinates and which way
the tank axes point, and everything inside is SI in the tank frame.

Example: ``hardware/rig.example.toml``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from electrolocation.hardware.grbl import SoftLimits
from electrolocation.models.scene import Box


class RigConfigError(ValueError):
    """A rig config file is invalid; the message names the file, the key and the problem."""


@dataclass(frozen=True)
class MachineFrame:
    """machine_mm = origin_mm + sign * tank_m * 1000, per axis.

    origin_mm: (2,) machine coordinates of the tank origin [mm];
    sign: (2,) +1 or -1, the direction of each tank axis along the machine axis.
    """

    origin_mm: tuple[float, float]
    sign: tuple[int, int] = (1, 1)

    def __post_init__(self):
        if len(self.origin_mm) != 2 or not all(math.isfinite(v) for v in self.origin_mm):
            raise ValueError(f"MachineFrame.origin_mm must be two finite numbers, got {self.origin_mm!r}")
        if len(self.sign) != 2 or any(s not in (1, -1) for s in self.sign):
            raise ValueError(f"MachineFrame.sign must be two of +1/-1, got {self.sign!r}")

    def to_machine_mm(self, xy_m) -> np.ndarray:
        """(..., 2) tank positions [m] -> machine positions [mm]."""
        return np.asarray(self.origin_mm) + np.asarray(self.sign) * np.asarray(xy_m, float) * 1e3

    def to_tank_m(self, xy_mm) -> np.ndarray:
        """(..., 2) machine positions [mm] -> tank positions [m]."""
        return (np.asarray(xy_mm, float) - np.asarray(self.origin_mm)) * np.asarray(self.sign) * 1e-3

    def box_to_tank(self, lim: SoftLimits) -> Box:
        a = self.to_tank_m([lim.x_min_mm, lim.y_min_mm])
        b = self.to_tank_m([lim.x_max_mm, lim.y_max_mm])
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        return Box(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))

    def box_to_machine(self, box: Box) -> SoftLimits:
        a = self.to_machine_mm([box.x_min_m, box.y_min_m])
        b = self.to_machine_mm([box.x_max_m, box.y_max_m])
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        return SoftLimits(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


@dataclass(frozen=True)
class PortConfig:
    port: str
    baud: int = 115200


HOME_MODES = (True, False, "once")


@dataclass(frozen=True)
class RigConfig:
    gantry: PortConfig
    board: PortConfig
    frame: MachineFrame
    workspace: SoftLimits          # where a run may take the carriage [machine mm]
    soft_limits: SoftLimits        # the hard fence every command is checked against [machine mm]
    feed_mm_per_min: float = 3000.0
    home: bool | str = "once"      # $H at connect (needs $22=1): True every time, "once" only if in Alarm, False never
    unlock: bool = False           # $X at connect if in Alarm; only when you know the position is right
    gain: float | None = None      # sensor-board gain to set at connect (None: leave as it is)
    status_timeout_s: float = 0.25
    status_retries: int = 4
    reply_timeout_s: float = 2.0
    boot_timeout_s: float = 2.5
    board_timeout_s: float = 5.0   # per board reply line (a measurement adds n x its window)
    board_retries: int = 3         # re-sends after a corrupted board reply
    operator_hold: str = "wait"    # a feed hold the client did not send: "wait" for the resume, or "stop" the run
    operator_hold_timeout_s: float = 600.0   # how long "wait" waits for the operator's resume
    source: str = "<memory>"

    def __post_init__(self):
        w, s = self.workspace, self.soft_limits
        if not (s.x_min_mm <= w.x_min_mm and w.x_max_mm <= s.x_max_mm
                and s.y_min_mm <= w.y_min_mm and w.y_max_mm <= s.y_max_mm):
            raise RigConfigError(f"{self.source}: [workspace] {w} must lie inside [soft_limits] {s}")
        if self.home not in HOME_MODES or isinstance(self.home, (int, float)) and not isinstance(self.home, bool):
            raise RigConfigError(f"{self.source}: [gantry] home must be true, false or \"once\", got {self.home!r}")
        if not (math.isfinite(self.feed_mm_per_min) and self.feed_mm_per_min > 0):
            raise RigConfigError(f"{self.source}: [gantry] feed_mm_per_min must be > 0, got {self.feed_mm_per_min!r}")
        if self.operator_hold not in ("wait", "stop"):
            raise RigConfigError(f"{self.source}: [gantry] operator_hold must be \"wait\" or \"stop\", "
                                 f"got {self.operator_hold!r}")
        for name in ("status_timeout_s", "reply_timeout_s", "boot_timeout_s", "board_timeout_s",
                     "operator_hold_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise RigConfigError(f"{self.source}: {name} must be > 0, got {v!r}")
        for name in ("status_retries", "board_retries"):
            if not (0 <= getattr(self, name) <= 100):
                raise RigConfigError(f"{self.source}: {name} must be in 0..100, got {getattr(self, name)!r}")

    @property
    def limits(self) -> Box:
        """The workspace in the tank frame [m]."""
        return self.frame.box_to_tank(self.workspace)


def _get(table: dict, key: str, kind, source: str, section: str, default=None, required=False):
    if key not in table:
        if required:
            raise RigConfigError(f"{source}: [{section}] missing key {key!r}")
        return default
    v = table[key]
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
        raise RigConfigError(f"{source}: [{section}] {key} must be {kind.__name__}, got {v!r}")
    return v


def _home(table: dict, source: str) -> bool | str:
    v = table.get("home", "once")
    if v is True or v is False or v == "once":
        return v
    raise RigConfigError(f"{source}: [gantry] home must be true, false or \"once\", got {v!r}")


def _range(table: dict, key: str, source: str, section: str) -> tuple[float, float]:
    v = table.get(key)
    if (not isinstance(v, list) or len(v) != 2 or not all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                           and math.isfinite(a) for a in v) or not v[0] < v[1]):
        raise RigConfigError(f"{source}: [{section}] {key} must be [min, max] in mm with min < max, got {v!r}")
    return float(v[0]), float(v[1])


def _limits(doc: dict, section: str, source: str) -> SoftLimits:
    t = doc.get(section)
    if not isinstance(t, dict):
        raise RigConfigError(f"{source}: missing table [{section}] (x_mm, y_mm in machine coordinates)")
    (x0, x1), (y0, y1) = _range(t, "x_mm", source, section), _range(t, "y_mm", source, section)
    return SoftLimits(x0, x1, y0, y1)


KEYS = {
    "gantry": {"port", "baud", "feed_mm_per_min", "home", "unlock", "status_timeout_ms", "status_retries",
               "reply_timeout_s", "boot_timeout_s", "operator_hold", "operator_hold_timeout_s"},
    "board": {"port", "baud", "gain", "reply_timeout_s", "retries"},
    "frame": {"tank_origin_machine_mm", "tank_axes_in_machine"},
    "workspace": {"x_mm", "y_mm"},
    "soft_limits": {"x_mm", "y_mm"},
}


def parse_rig_config(text: str, source: str = "<memory>") -> RigConfig:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigConfigError(f"{source}: not valid TOML: {exc}") from None
    for section, table in doc.items():
        if section not in KEYS or not isinstance(table, dict):
            raise RigConfigError(f"{source}: unknown table [{section}]; expected {', '.join(f'[{k}]' for k in KEYS)}")
        unknown = sorted(set(table) - KEYS[section])
        if unknown:
            raise RigConfigError(f"{source}: [{section}] unknown key {unknown[0]!r}; "
                                 f"expected one of {', '.join(sorted(KEYS[section]))}")
    ports = {}
    for section in ("gantry", "board"):
        t = doc.get(section)
        if not isinstance(t, dict):
            raise RigConfigError(f"{source}: missing table [{section}] (port, baud)")
        port = _get(t, "port", str, source, section, required=True)
        if not port.strip():
            raise RigConfigError(f"{source}: [{section}] port is empty")
        baud = _get(t, "baud", int, source, section, 115200)
        if baud <= 0:
            raise RigConfigError(f"{source}: [{section}] baud must be > 0, got {baud}")
        ports[section] = PortConfig(port, baud)
    g, b = doc["gantry"], doc["board"]
    f = doc.get("frame")
    if not isinstance(f, dict):
        raise RigConfigError(f"{source}: missing table [frame] (tank_origin_machine_mm, tank_axes_in_machine)")
    origin = f.get("tank_origin_machine_mm")
    if (not isinstance(origin, list) or len(origin) != 2
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in origin)):
        raise RigConfigError(f"{source}: [frame] tank_origin_machine_mm must be [x, y] in mm, got {origin!r}")
    sign = f.get("tank_axes_in_machine", [1, 1])
    if not isinstance(sign, list) or len(sign) != 2 or any(s not in (1, -1) or isinstance(s, bool) for s in sign):
        raise RigConfigError(f"{source}: [frame] tank_axes_in_machine must be two of 1/-1, got {sign!r}")
    gain = _get(b, "gain", float, source, "board")
    if gain is not None and not (math.isfinite(gain) and gain > 0):
        raise RigConfigError(f"{source}: [board] gain must be > 0, got {gain!r}")
    try:
        return RigConfig(
            gantry=ports["gantry"], board=ports["board"],
            frame=MachineFrame((float(origin[0]), float(origin[1])), (int(sign[0]), int(sign[1]))),
            workspace=_limits(doc, "workspace", source), soft_limits=_limits(doc, "soft_limits", source),
            feed_mm_per_min=_get(g, "feed_mm_per_min", float, source, "gantry", 3000.0),
            home=_home(g, source),
            unlock=_get(g, "unlock", bool, source, "gantry", False),
            gain=gain,
            status_timeout_s=_get(g, "status_timeout_ms", float, source, "gantry", 250.0) / 1e3,
            status_retries=_get(g, "status_retries", int, source, "gantry", 4),
            reply_timeout_s=_get(g, "reply_timeout_s", float, source, "gantry", 2.0),
            boot_timeout_s=_get(g, "boot_timeout_s", float, source, "gantry", 2.5),
            board_timeout_s=_get(b, "reply_timeout_s", float, source, "board", 5.0),
            board_retries=_get(b, "retries", int, source, "board", 3),
            operator_hold=_get(g, "operator_hold", str, source, "gantry", "wait"),
            operator_hold_timeout_s=_get(g, "operator_hold_timeout_s", float, source, "gantry", 600.0),
            source=source)
    except ValueError as exc:
        if isinstance(exc, RigConfigError):
            raise
        raise RigConfigError(f"{source}: {exc}") from None


def load_rig_config(path: str | Path) -> RigConfig:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise RigConfigError(f"{path}: cannot read rig config: {exc}") from None
    return parse_rig_config(text, str(path))


def _toml_home(home) -> str:
    return '"once"' if home == "once" else str(bool(home)).lower()


def format_rig_config(cfg: RigConfig, *, comment: str = "") -> str:
    """TOML text that :func:`parse_rig_config` reads back to ``cfg``."""
    def rng(lim: SoftLimits, axis: str) -> str:
        lo, hi = (lim.x_min_mm, lim.x_max_mm) if axis == "x" else (lim.y_min_mm, lim.y_max_mm)
        return f"[{lo!r}, {hi!r}]"
    head = "".join(f"# {line}\n" for line in comment.splitlines())
    gain = f"gain = {cfg.gain!r}\n" if cfg.gain is not None else ""
    return (f"{head}[gantry]\nport = \"{cfg.gantry.port}\"\nbaud = {cfg.gantry.baud}\n"
            f"feed_mm_per_min = {cfg.feed_mm_per_min!r}\nhome = {_toml_home(cfg.home)}\n"
            f"unlock = {str(cfg.unlock).lower()}\nstatus_timeout_ms = {cfg.status_timeout_s * 1e3!r}\n"
            f"status_retries = {cfg.status_retries}\nreply_timeout_s = {cfg.reply_timeout_s!r}\n"
            f"boot_timeout_s = {cfg.boot_timeout_s!r}\noperator_hold = \"{cfg.operator_hold}\"\n"
            f"operator_hold_timeout_s = {cfg.operator_hold_timeout_s!r}\n\n"
            f"[board]\nport = \"{cfg.board.port}\"\nbaud = {cfg.board.baud}\n{gain}"
            f"reply_timeout_s = {cfg.board_timeout_s!r}\nretries = {cfg.board_retries}\n\n"
            f"[frame]\ntank_origin_machine_mm = [{cfg.frame.origin_mm[0]!r}, {cfg.frame.origin_mm[1]!r}]\n"
            f"tank_axes_in_machine = [{cfg.frame.sign[0]}, {cfg.frame.sign[1]}]\n\n"
            f"[workspace]\nx_mm = {rng(cfg.workspace, 'x')}\ny_mm = {rng(cfg.workspace, 'y')}\n\n"
            f"[soft_limits]\nx_mm = {rng(cfg.soft_limits, 'x')}\ny_mm = {rng(cfg.soft_limits, 'y')}\n")
