"""Arguments the commands share: coordinates, counts, backends, recordings.

Imports of what only some commands need (the rig's config, rerun, the web viewer) stay inside the
functions: every command loads this module at start-up.

Coordinates are typed the way people type them: ``--at -30,10`` works as well as
``--at=-30,10`` (argparse alone takes a value that starts with ``-`` for an option;
:func:`join_negative_values` fixes that before parsing).
"""

from __future__ import annotations

import argparse
import re

import numpy as np

from electrolocation.estimator.backend import UsageError
from electrolocation.lab.backends import BACKENDS
from electrolocation.lab.outputs import check_output_file
from electrolocation.models.scene import load_scene

# an X,Y value: two numbers separated by a comma (either may be negative)
_UNSIGNED = r"(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_NUMBER = rf"[-+]?{_UNSIGNED}"
_XY = re.compile(rf"^\s*{_NUMBER}\s*,\s*{_NUMBER}\s*$")
_NEGATIVE_NUMBER = re.compile(rf"^-{_UNSIGNED}$")
# a value that starts like a negative number (no option does: they start with a letter), so a
# malformed one (-30,10,5, -5x5) reaches the option's own check and its message, not argparse's
# "expected one argument"
_STARTS_NEGATIVE = re.compile(r"^-(?:\d|\.\d)")


def join_negative_values(argv: list[str], options_with_values: set[str]) -> list[str]:
    """``['--at', '-30,10']`` -> ``['--at=-30,10']`` for every option that takes a value, when
    the value starts with a minus and a digit (a number, an X,Y pair, or a malformed value of
    either), which argparse would take for an option."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        if tok in options_with_values and i + 1 < len(argv):
            nxt = argv[i + 1]
            if _XY.match(nxt) or _NEGATIVE_NUMBER.match(nxt) or _STARTS_NEGATIVE.match(nxt):
                out.append(f"{tok}={nxt}")
                i += 2
                continue
        out.append(tok)
        i += 1
    return out


def parse_xy_mm(text: str):
    """'X,Y' in mm -> (2,) metres; a clear argparse error otherwise."""
    parts = []
    if _XY.match(str(text)):
        parts = [float(p) for p in str(text).split(",")]
    if len(parts) != 2 or not all(np.isfinite(parts)):
        raise argparse.ArgumentTypeError(f"expected X_MM,Y_MM (two numbers, e.g. -30,10), got {text!r}")
    return np.array(parts) * 1e-3


def int_at_least(lowest: int):
    """An argparse type: an integer >= ``lowest``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < lowest:
            raise argparse.ArgumentTypeError(f"must be >= {lowest}, got {value}")
        return value
    parse.__name__ = f"integer >= {lowest}"
    return parse


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (np.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def add_backend_argument(p: argparse.ArgumentParser, default: str = "twin") -> None:
    p.add_argument("--backend", choices=sorted(BACKENDS), default=default,
                   help=f"where readings come from (default: {default})")
    p.add_argument("--rig", metavar="RIG.toml", help="rig config file, needed with --backend rig (and only with it)")


def add_ideal_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ideal", action="store_true",
                   help="the ideal twin: every imperfection of the scene off (placement, positioning, misalignment, "
                        "drift, interference; the scene's [imperfections] table)")


def scene_from_args(args, key: str = "scene"):
    """The scene the command names, ideal with ``--ideal``."""
    scene = load_scene(getattr(args, key))
    return scene.as_ideal() if getattr(args, "ideal", False) else scene


def add_recording_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("recording (rerun)")
    g.add_argument("--rrd", metavar="FILE", help="write a rerun recording to FILE")
    g.add_argument("--spawn", action="store_true", help="open a rerun viewer and stream to it")
    g.add_argument("--connect", metavar="URL", help="stream to a running rerun viewer at URL")
    from electrolocation.lab.web import DEFAULT_WEB_PORT, parse_serve_web
    g.add_argument("--serve-web", nargs="?", const="", default=None, type=parse_serve_web, metavar="HOST:PORT",
                   help=f"serve rerun's web viewer on PORT (default {DEFAULT_WEB_PORT}) and the run's gRPC stream "
                        f"on PORT+1, and print the URL to open from another machine; HOST is the name in that "
                        f"URL (default: this machine's address). Both ports listen on every interface "
                        f"(0.0.0.0). After the run it serves until Ctrl-C if stdin is a terminal, else it exits. "
                        f"Goes with --rrd, --spawn and --connect (docs/rerun.md)")


def check_common(args) -> None:
    """Checks every command's shared options before any work: ``--backend rig`` has ``--rig``
    (a readable config) and ``--rig`` has ``--backend rig``, ``--rrd`` can be written, ``--connect``
    is a viewer URL, ``--serve-web``'s two ports are free (nothing is served yet: the first recording
    starts it)."""
    if getattr(args, "rig", None) and getattr(args, "backend", None) != "rig":
        raise UsageError(f"--rig {args.rig} goes with --backend rig (this run's backend is {args.backend}, which "
                         f"would ignore it); add --backend rig, or leave --rig out")
    if getattr(args, "backend", None) == "rig" and "rig" in vars(args):
        if not args.rig:
            raise UsageError("--backend rig needs --rig RIG.toml (start from hardware/rig.example.toml)")
        from electrolocation.hardware.config import load_rig_config
        load_rig_config(args.rig)
    if getattr(args, "rrd", None):
        check_output_file("--rrd", args.rrd)
    if getattr(args, "connect", None):
        from electrolocation.lab.recording import check_connect_url
        check_connect_url(args.connect)
    if getattr(args, "serve_web", None) is not None:
        from electrolocation.lab.web import check_serve_web
        check_serve_web(args.serve_web)
