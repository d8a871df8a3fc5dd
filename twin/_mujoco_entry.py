"""The ``mujoco.plugins`` entry point (pyproject.toml): ``import mujoco`` in a process where this
package is installed loads the field sensor plugin, so ``python -m mujoco.viewer --mjcf=...`` opens
an exported model (electrolocate export) with its sensor.

Standalone on purpose (ctypes and the standard library only): mujoco calls it while its own
``__init__`` runs, possibly from inside ``import mujoco`` in :mod:`electrolocation.twin.plugin`
itself, which is then half imported. Quiet: a twin says why it falls back, when one is built."""

from __future__ import annotations

import ctypes
import os
from pathlib import Path


def load() -> None:
    if os.environ.get("ELECTROLOCATION_NO_PLUGIN", "") not in ("", "0"):
        return
    found = sorted(Path(__file__).resolve().parent.glob("_field_plugin*.so"))
    if found:
        ctypes.CDLL(str(found[0]))        # its constructor registers the plugin (if the engine matches)
