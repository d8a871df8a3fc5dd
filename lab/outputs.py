"""Output paths, checked before any work starts, and results that are never lost at the end.

Every command that writes checks each of its output paths first (:func:`check_output_file`,
:func:`check_output_dir`): the folder must exist or be creatable, and be writable, and a file
path must not be a folder. The check really writes (a probe file, removed at once) rather than
asking for permissions, which say nothing for root or a read-only file system.

If a write still fails when the work is done (the disk filled up meanwhile, the folder was
removed), :func:`save_or_rescue` writes the result to a temporary file instead and says where:
a finished survey or run is never lost.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from electrolocation.estimator.backend import UsageError


class OutputError(UsageError):
    """An output path cannot be written. The message names the option and the path."""


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    return p


def _probe_folder(option: str, folder: Path, shown: Path) -> None:
    """Create ``folder`` if it is missing (removing what was created afterwards) and write a probe file in it."""
    existing = _nearest_existing(folder)
    if existing.exists() and not existing.is_dir():
        raise OutputError(f"{option} {str(shown)!r}: {str(existing)!r} is a file, not a folder")
    created = []
    try:
        for p in reversed([folder, *folder.parents]):
            if not p.exists():
                p.mkdir()
                created.append(p)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".electrolocate-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{option} {str(shown)!r}: cannot write there ({exc.strerror or exc})") from None
    finally:
        for p in reversed(created):
            try:
                p.rmdir()
            except OSError:
                pass


def check_output_file(option: str, path, *, overwrite: bool | None = None, what: str = "a file") -> Path:
    """``path`` can be written as a file: not a folder, in a folder that is or can be made writable.
    With ``overwrite`` False (a command that has ``--overwrite``), an existing file is refused:
    it may hold work that took long to make."""
    p = Path(path)
    if str(path) == "" or p.is_dir():
        raise OutputError(f"{option} {str(path)!r}: is a folder, expected a file name")
    if p.exists() and overwrite is False:
        raise OutputError(f"{option} {str(p)!r}: already holds {what}; --overwrite replaces it, or choose another "
                          f"{option}")
    if p.exists():
        try:
            with open(p, "ab"):            # appending keeps what is there
                pass
        except OSError as exc:
            raise OutputError(f"{option} {str(p)!r}: cannot write it ({exc.strerror or exc})") from None
        return p
    _probe_folder(option, p.parent if str(p.parent) else Path("."), p)
    return p


def check_output_dir(option: str, path, *, holds: tuple[str, ...] = (), what: str = "an earlier run",
                     overwrite: bool = False) -> Path:
    """``path`` is, or can be made, a writable folder. Unless ``overwrite``, a folder that already
    holds one of the files ``holds`` (an earlier run's results) is refused."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{option} {str(p)!r}: is a file, expected a folder")
    found = [name for name in holds if (p / name).exists()]
    if found and not overwrite:
        raise OutputError(f"{option} {str(p)!r}: already holds {what} ({p / found[0]}); --overwrite replaces it, "
                          f"or choose another {option}")
    _probe_folder(option, p, p)
    return p


def check_resume(path) -> None:
    """``--resume`` into ``path``: it must hold a run to carry on (its ``run.json`` or
    ``trials.jsonl``); a missing or empty folder is most often a mistyped ``--out``."""
    p = Path(path)
    if not ((p / "run.json").exists() or (p / "trials.jsonl").exists()):
        what = "does not exist" if not p.exists() else "holds no run (no run.json or trials.jsonl)"
        raise OutputError(f"--resume: {str(p)!r} {what}, so there is nothing to carry on; check --out, or leave "
                          f"--resume out to start a run there")


def save_or_rescue(write: Callable[[Path], object], path, what: str) -> tuple[Path, bool]:
    """``write(path)``; if that fails, ``write`` to a temporary file instead and say so on stderr.

    Returns (where it went, True if it went where asked).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(path)
        return path, True
    except OSError as exc:
        fd, tmp = tempfile.mkstemp(prefix=f"electrolocate-{path.stem}-", suffix=path.suffix)
        os.close(fd)
        write(Path(tmp))
        print(f"electrolocate: could not write {what} to {str(path)!r} ({exc.strerror or exc}); "
              f"it is saved in {tmp}", file=sys.stderr)
        return Path(tmp), False


def jsonable(obj):
    """``obj`` with every non-finite float (NaN, +/-inf: "not known", "no value") as None, numpy
    scalars and arrays as Python numbers and lists: what JSON can say (it has no NaN)."""

    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def json_text(obj, **kw) -> str:
    """``json.dumps`` of :func:`jsonable` ``(obj)``: strict JSON, a non-finite number as ``null``.
    Every JSON the commands print or write goes through here."""
    return json.dumps(jsonable(obj), allow_nan=False, **kw)
