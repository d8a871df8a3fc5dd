"""The ``electrolocate`` command line.

Each area registers its own subcommands (``COMMAND_MODULES``), and each backend
its own factory (``BACKENDS``); both are imported lazily so that a command
pulls in only what it needs (mujoco for the twin, pyserial for the rig).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from electrolocation.models.scene import SceneError

# Modules with ``add_commands(subparsers)``; each parser sets ``func(args) -> int``.
COMMAND_MODULES = (
    "electrolocation.lab.commands.localise",
    "electrolocation.lab.commands.twin",
    "electrolocation.lab.commands.rig",
)

# --backend NAME -> "module:callable"; the callable is factory(scene, args, rng) -> Backend.
BACKENDS = {
    "twin": "electrolocation.twin.backend:backend_from_args",
    "model": "electrolocation.twin.model_backend:backend_from_args",
    "rig": "electrolocation.hardware.rig:backend_from_args",
}


def make_backend(name: str, scene, args, rng):
    """Build the backend called ``name`` for ``scene`` (see BACKENDS)."""
    try:
        target = BACKENDS[name]
    except KeyError:
        raise SystemExit(f"electrolocate: unknown backend {name!r}; choose from {', '.join(BACKENDS)}") from None
    mod, _, attr = target.partition(":")
    return getattr(importlib.import_module(mod), attr)(scene, args, rng)


def parse_xy_mm(text: str):
    """'X,Y' in mm -> (2,) metres; a clear argparse error otherwise."""
    import numpy as np
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 2 or not all(np.isfinite(parts)):
        raise argparse.ArgumentTypeError(f"expected X_MM,Y_MM (two numbers), got {text!r}")
    return np.array(parts) * 1e-3


def add_backend_argument(p: argparse.ArgumentParser, default: str = "twin") -> None:
    p.add_argument("--backend", choices=sorted(BACKENDS), default=default,
                   help=f"where readings come from (default: {default})")
    p.add_argument("--rig", metavar="RIG.toml", help="rig config file, with --backend rig")


def add_recording_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("recording (rerun)")
    g.add_argument("--rrd", metavar="FILE", help="write a rerun recording to FILE")
    g.add_argument("--spawn", action="store_true", help="open a rerun viewer and stream to it")
    g.add_argument("--connect", metavar="URL", help="stream to a running rerun viewer at URL")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="electrolocate",
        description="Robotic active electrolocation: digital twin, electric images, particle-filter localisation.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # an area that has no commands yet
                continue
            raise
        mod.add_commands(sub)
    return parser


def _user_errors() -> tuple[tuple[type, ...], tuple[type, ...]]:
    """(bad input, failed device) exception classes that get one line, not a traceback.

    Classes of modules that were never imported cannot have been raised, so they are
    looked up in ``sys.modules`` rather than imported here.
    """
    from electrolocation.estimator.backend import BackendError, UsageError, WorkspaceError
    from electrolocation.estimator.image import ImageError
    bad_input = [SceneError, ImageError, WorkspaceError, UsageError]
    failed = [BackendError]
    for mod, name, kind in (("electrolocation.hardware.config", "RigConfigError", bad_input),
                            ("electrolocation.lab.recording", "RecordingError", bad_input),
                            ("electrolocation.lab.executors", "ExecutorError", failed),
                            ("electrolocation.lab.experiments", "TableError", failed)):
        cls = getattr(sys.modules.get(mod), name, None)
        if cls is not None:
            kind.append(cls)
    return tuple(bad_input), tuple(failed)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from electrolocation.estimator.recorder import wait_for_recordings
    try:
        code = _run(args)
    finally:             # recordings finish in the background: every file complete on return
        unwritten = wait_for_recordings()
    return code or (1 if unwritten else 0)


def _run(args) -> int:
    try:
        return int(args.func(args) or 0)
    except Exception as exc:
        bad_input, failed = _user_errors()
        if isinstance(exc, bad_input):
            print(f"electrolocate {args.command}: {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, failed):
            print(f"electrolocate {args.command}: {exc}", file=sys.stderr)
            return 1
        raise
    except KeyboardInterrupt:
        print("electrolocate: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. piped into `head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
