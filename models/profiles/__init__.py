"""Named estimator profiles, shipped like the scenes: ``paper.toml``, ``precise.toml``.

A profile is a flat TOML table of estimator settings (the schema and its checks are
``electrolocation.estimator.config.EstimatorConfig``'s; this layer imports nothing of ours, so
it returns the table as a dict) plus one key of its own, ``compare``: the controllers a table
runs side by side. ``--config FILE.toml`` reads a file of the same form.
"""

from __future__ import annotations

import tomllib
from pathlib import Path


def profiles_dir() -> Path:
    return Path(__file__).parent


def builtin_profiles() -> dict[str, Path]:
    """Profile name -> its file."""
    return {p.stem: p for p in sorted(profiles_dir().glob("*.toml"))}


def read_profile(name_or_path: str | Path) -> dict:
    """A built-in profile by name, or a TOML file by path, as a dict; ValueError naming the file
    if it cannot be read or is not TOML."""
    builtin = builtin_profiles()
    path = builtin.get(str(name_or_path), Path(name_or_path))
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        known = ", ".join(builtin)
        raise ValueError(f"{name_or_path}: cannot read the settings file ({exc.strerror or exc}); "
                         f"the built-in profiles are {known}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
