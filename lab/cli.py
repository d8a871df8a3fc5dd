"""The ``electrolocate`` command line.

Each area registers its own subcommands (``COMMAND_MODULES``, each with
``add_commands(subparsers)``; a parser sets ``func(args) -> int``). Heavy modules are imported
inside the commands, so a command pulls in only what it needs.

Exit status, the same for every command: 0 success (the command ran to its end); 1 a run that
failed (a device failed, a trial could not be run, a recording or an output could not be
completed); 2 a usage or input error (a bad option value, scene, image, rig config, output path),
reported in one line before any work; 130 interrupted. A localisation whose verdict is FAILURE is
a result, not a failed run: exit 0, with ``"success": false`` in ``locate --json``.
With ``--serve-web`` the process keeps serving the page after the run until Ctrl-C
when stdin is a terminal, then exits with the run's status.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = (
    "electrolocation.lab.commands.localise",
    "electrolocation.lab.commands.tables",
    "electrolocation.lab.commands.twin",
    "electrolocation.lab.commands.calibrate",
    "electrolocation.lab.commands.rig",
    "electrolocation.lab.commands.mapping",
    "electrolocation.lab.commands.evaluate",
)


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line, naming the option (argparse prints its whole usage first)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from electrolocation.lab import __version__
    parser = _Parser(
        prog="electrolocate",
        description="Robotic active electrolocation: digital twin, electric images, particle-filter "
                    "localisation. Exit status: 0 the command ran to its end, 1 a failed run (a device failed, a trial "
                    "could not be run, an output could not be written), 2 a usage or input error, 130 interrupted. "
                    "A localisation whose verdict is FAILURE still exits 0: a script tests \"success\" in "
                    "locate --json (or the demo's result.json).")
    parser.add_argument("--version", action="version", version=f"electrolocate {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)
    return parser


def _options_with_values(parser: argparse.ArgumentParser) -> set[str]:
    """Every option string (of any subcommand) that takes one value."""
    out = set()
    for action in parser._actions:   # argparse has no public accessor for a parser's actions
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= _options_with_values(sub)
        elif action.option_strings and action.nargs is None and not isinstance(
                action, (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._VersionAction)):
            out |= set(action.option_strings)
    return out


def _user_errors() -> tuple[tuple[type, ...], tuple[type, ...]]:
    """(bad input, failed run) exception classes that get one line, not a traceback.

    Classes of modules that were never imported cannot have been raised, so they are looked up
    in ``sys.modules`` rather than imported here.
    """
    from electrolocation.estimator.backend import BackendError, UsageError, WorkspaceError
    from electrolocation.estimator.image import ImageError
    from electrolocation.models.scene import SceneError
    bad_input = [SceneError, ImageError, WorkspaceError, UsageError]
    failed = [BackendError]
    for mod, name, kind in (("electrolocation.hardware.config", "RigConfigError", bad_input),
                            ("electrolocation.lab.recording", "RecordingError", failed),
                            ("electrolocation.lab.executors", "ExecutorError", failed),
                            ("electrolocation.lab.experiments", "TableError", failed)):
        cls = getattr(sys.modules.get(mod), name, None)
        if cls is not None:
            kind.append(cls)
    return tuple(bad_input), tuple(failed)


def main(argv=None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(_join(argv, parser))
    try:
        code = int(args.func(args) or 0)
        web = sys.modules.get("electrolocation.lab.web")   # --serve-web: the page stays up after the run
        if web is not None:
            web.keep_serving()
        return code
    except KeyboardInterrupt:
        resumable = getattr(args, "resume", None) is not None and getattr(args, "out", None)
        hint = (f"; the finished trials are kept in {args.out}: the same command with --resume carries the run on"
                if resumable else "")
        print(f"electrolocate: interrupted{hint}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. piped into `head`
        sys.stderr.close()
        return 0
    except Exception as exc:
        bad_input, failed = _user_errors()
        if isinstance(exc, bad_input):
            print(f"electrolocate {args.command}: {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, failed):
            print(f"electrolocate {args.command}: {exc}", file=sys.stderr)
            return 1
        raise


def _join(argv, parser):
    from electrolocation.lab.args import join_negative_values
    return join_negative_values(argv, _options_with_values(parser))


if __name__ == "__main__":
    sys.exit(main())
