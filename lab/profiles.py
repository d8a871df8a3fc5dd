"""The estimator's settings on the command line: ``--profile``, ``--config``, ``--set`` and shortcuts.

A run's :class:`~electrolocation.estimator.config.EstimatorConfig` is built in this order, each
step overriding the one before: the profile (``--profile NAME``, a file of
``models/profiles/``; default ``paper``), a command's own default (``demo``'s controller), the
file ``--config FILE.toml`` (the same flat keys), every ``--set key=value`` in order, then the
shortcuts ``--controller`` and ``--particles`` (each a ``--set`` of ``controller`` and
``n_particles``). A bad key or value is refused in one line naming it (exit 2), before any work.

What a run takes from its profile, and not from the user, may be left off where it cannot apply
(the target's height on a map, a refined image on a grid already that fine), with a note: see
:meth:`Settings.soften`. A value set by hand is refused there instead, by the command's checks.
"""

from __future__ import annotations

import sys
import tomllib
from dataclasses import dataclass, replace

from electrolocation.estimator.backend import UsageError
from electrolocation.estimator.config import KEYS, ConfigError, EstimatorConfig
from electrolocation.estimator.controllers import CONTROLLERS
from electrolocation.lab.args import int_at_least
from electrolocation.lab.stats import stop_words
from electrolocation.models.profiles import builtin_profiles, read_profile

PROFILES = tuple(builtin_profiles())
DEFAULT_PROFILE = "paper"


def load_profile(name_or_path: str, *, source: str | None = None) -> tuple[EstimatorConfig, tuple[str, ...], dict]:
    """(config, the controllers a table compares, the keys as written) of a profile or settings
    file; ConfigError naming the file and key."""
    where = source or str(name_or_path)
    raw = _read(name_or_path)
    compare = raw.pop("compare", None)
    config = EstimatorConfig.from_dict(raw, source=where)
    return config, (config.controller,) if compare is None else _compare(compare, where), raw


def _read(name_or_path) -> dict:
    try:
        return read_profile(name_or_path)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _compare(compare, where: str) -> tuple[str, ...]:
    names = (compare,) if isinstance(compare, str) else tuple(compare) if isinstance(compare, list) else None
    bad = [c for c in names or () if c not in CONTROLLERS]
    if not names or bad:
        raise ConfigError(f"{where}: compare must list controllers, any of {', '.join(CONTROLLERS)}; got {compare!r}")
    return names


def parse_set(text: str) -> tuple[str, object]:
    """``key=value`` -> (key, value): the value read as TOML (``1``, ``0.35``, ``true``, ``[1, 0.1]``),
    else as a bare word or list (``move``, ``1,0.1``); the schema checks it."""
    key, eq, value = str(text).partition("=")
    key, value = key.strip(), value.strip()
    if not eq or not key:
        raise UsageError(f"--set {text!r}: expected KEY=VALUE, e.g. --set stop_spread_mm=5 (the settings: "
                         f"{', '.join(KEYS)})")
    try:
        return key, tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key, value


def describe_profiles(*, table: bool = False) -> str:
    """Each built-in profile in a few words (its stop rule and what differs from the paper's)."""
    out = []
    base = EstimatorConfig()
    for name in PROFILES:
        cfg, compare, _ = load_profile(name)
        ctrl = ",".join(compare) if table else cfg.controller
        diff = [f"{k}={_show(getattr(cfg, k))}" for k in cfg.differences(base) if k != "controller"]
        out.append(f"{name}: {ctrl}, until {stop_words(cfg.stop_rule, cfg.stop_spread_mm)} or {cfg.max_steps} steps"
                   + (f" ({', '.join(diff)})" if diff else ""))
    return "; ".join(out)


def _show(v) -> str:
    return ",".join(f"{f:g}" for f in v) if isinstance(v, tuple) else f"{v:g}" if isinstance(v, float) else str(v)


def add_config_arguments(p, *, several: bool = False, controller_help: str = "", controller: bool = True) -> None:
    """--profile, --config, --set, and the shortcuts --controller (a comma list if ``several``;
    none if not ``controller``) and --particles."""
    g = p.add_argument_group("estimator settings (profile, then --config, then --set, then the shortcuts; "
                             "docs/estimator.md lists every key)")
    g.add_argument("--profile", choices=PROFILES, default=DEFAULT_PROFILE,
                   help=f"named settings (models/profiles/NAME.toml; default {DEFAULT_PROFILE}): "
                        + describe_profiles(table=several))
    g.add_argument("--config", metavar="FILE.toml", help="settings from a TOML file of the same keys, over the profile's")
    g.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="set_values",
                   help=f"one setting (repeatable), over the file's: e.g. --set stop_spread_mm=5 --set jitter=move "
                        f"--set gain_factors=1,0.1. Keys: {', '.join(KEYS)}")
    names = ["--controller", "--controllers"] if several else ["--controller"]
    if controller:
        g.add_argument(*names, dest="controller", default=None, metavar="A,B" if several else "NAME",
                       help=(controller_help or ("controllers to compare, comma-separated (default: the profile's "
                                                 "'compare'; paper: random-walk,min-variance)" if several else
                                                 "how the next move is chosen (default: the profile's; paper: "
                                                 "min-variance)"))
                       + f"; any of {', '.join(CONTROLLERS)}. Same as --set controller=NAME")
    else:
        p.set_defaults(controller=None)
    g.add_argument("--particles", type=int_at_least(10), default=None, metavar="M",
                   help="particles M (default: the profile's; paper: 2500). Same as --set n_particles=M")


@dataclass(frozen=True)
class Settings:
    """A run's estimator settings: the config, the controllers a table compares (each a config
    with that controller), the profile's name and the keys set by hand (not the profile's)."""

    config: EstimatorConfig
    controllers: tuple[str, ...]
    profile: str
    given: frozenset

    def configs(self) -> list[EstimatorConfig]:
        """One config per controller compared."""
        return [replace(self.config, controller=c) for c in self.controllers]

    def soften(self, scenes, command: str) -> "Settings":
        """The profile's target height and refined image left off, with a note, for scenes they
        cannot apply to: no target of finite height (a map, a column target), an image grid
        already as fine as the step. A value set by hand is kept (the command refuses it)."""
        cfg = self.config
        if cfg.depth_sd_mm > 0 and "depth_sd_mm" not in self.given:
            odd = [sc.name for sc in scenes if sc.task != "target" or (sc.objects and sc.objects[0].shape == "cylinder")]
            if odd:
                note(command, f"the profile's target height in the belief is left off: {', '.join(odd)} "
                              f"{'has' if len(odd) == 1 else 'have'} no target of finite height")
                cfg = replace(cfg, depth_sd_mm=0.0)
        if cfg.depth_sd_mm > 0 and "depth_sd_mm" not in self.given:
            yawed = [sc.name for sc in scenes if sc.identify is not None and sc.identify.yaw]
            if yawed:
                note(command, f"the profile's target height in the belief is left off: {', '.join(yawed)} "
                              f"{'puts' if len(yawed) == 1 else 'put'} the yaw in the belief ([identify] yaw = true), "
                              "which does not combine with the height yet")
                cfg = replace(cfg, depth_sd_mm=0.0)
        if cfg.image_step_mm > 0 and "image_step_mm" not in self.given:
            # lazy: twin.images loads the field model, which the command line's start-up does without
            from electrolocation.twin.images import image_step_problem
            for sc in scenes:
                problem = image_step_problem(cfg.image_step_mm * 1e-3, sc.image_grid.step_m,
                                             source=f"the image of scene {sc.name!r}")
                if problem:
                    note(command, f"the profile's refined image is left off: {problem}")
                    cfg = replace(cfg, image_step_mm=0.0)
                    break
        return replace(self, config=cfg)

    def without_image_step(self, command: str, why: str) -> "Settings":
        note(command, f"the profile's refined image is left off: {why}")
        return replace(self, config=replace(self.config, image_step_mm=0.0))


def note(command: str, text: str) -> None:
    print(f"electrolocate {command}: note: {text}", file=sys.stderr)


def settings_from_args(args, *, several: bool = False, defaults: dict | None = None) -> Settings:
    """The run's settings from --profile, --config, --set and the shortcuts (module docstring);
    ``defaults``: the command's own, over the profile's. Each source's keys and values are checked
    on their own (the message names the source), the combination once, at the end. UsageError
    (exit 2) naming a bad key or value."""
    profile = args.profile
    try:
        _, compare, values = load_profile(profile, source=f"--profile {profile}")
        values = {**values, **(defaults or {})}
        given: dict = {}
        sources: list[tuple[str, dict]] = []
        path = args.config
        if path:
            raw = _read(path)
            file_compare = raw.pop("compare", None)
            sources.append((f"--config {path}", raw))
            if file_compare is not None:
                compare = _compare(file_compare, f"--config {path}")
        for text in args.set_values:
            key, value = parse_set(text)
            sources.append((f"--set {text}", {key: value}))
        controllers = None
        shortcut = args.controller
        if shortcut is not None:
            names = tuple(c.strip() for c in str(shortcut).split(",") if c.strip())
            bad = [c for c in names if c not in CONTROLLERS]
            if bad or not names or (len(names) > 1 and not several):
                raise ConfigError(f"--controller {shortcut}: " + (f"unknown controller(s) {', '.join(bad)}" if bad
                                                                  else "one controller here" if names
                                                                  else "no controller given")
                                  + f"; choose from {', '.join(CONTROLLERS)}")
            sources.append(("--controller", {"controller": names[0]}))
            controllers = names
        if args.particles is not None:
            sources.append(("--particles", {"n_particles": args.particles}))
        for source, d in sources:
            EstimatorConfig.from_dict(d, source=source)      # its keys and values, named by their source
            given.update(d)
        config = EstimatorConfig.from_dict({**values, **given}, source="the settings")
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    if controllers is None:
        controllers = (config.controller,) if "controller" in given else compare
    return Settings(config, tuple(controllers) if several else (config.controller,), profile, frozenset(given))

