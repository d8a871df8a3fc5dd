"""The estimator's settings: one frozen schema, checked once.

Every setting that decides how a run localises is a field of :class:`EstimatorConfig`, with its
unit in its name, its default the paper's (sections IV, V-D), and its rule in
:meth:`EstimatorConfig.__post_init__`; the settings that do not combine are refused there too, each
with one line naming both. A config is written as a flat TOML table or dict of these keys
(``models/profiles/*.toml``, ``--config FILE.toml``, ``--set key=value``, a trial's ``run.json``):
:meth:`EstimatorConfig.from_dict` reads one, :meth:`EstimatorConfig.to_dict` writes one. Lengths
are in mm where a person writes them and converted once, here (the ``*_m`` properties).

Adding a setting: a field here (default, comment with its source and range, a rule in
``__post_init__`` if it needs one), and the code that uses it (for a filter's, its class's keyword
and one entry in ``estimator.loop.filter_settings``). The command line (``--set``), the profiles, ``run.json``, ``--resume``'s comparison
and the sweep's grid all take it from this schema.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from electrolocation.estimator.controllers import CONTROLLERS, METHODS
from electrolocation.estimator.particles import JITTERS
from electrolocation.estimator.stopping import STOP_RULES

RESAMPLERS = ("multinomial", "systematic")
CLUTTER_MODES = ("none", "known", "unknown", "ignore")
MAX_GAINS = 4                          # gain switching: options = 16 x gains, each a likelihood per particle


class ConfigError(ValueError):
    """A setting that is not in the schema, of the wrong type or out of its range."""


@dataclass(frozen=True)
class EstimatorConfig:
    """How a run localises. Defaults: the paper's protocol (``models/profiles/paper.toml``)."""

    controller: str = "min-variance"   # how the next move is chosen (estimator.controllers.CONTROLLERS)
    method: str = "fast"               # min-variance's, expected-variance's and info-gain's evaluation ("exact": every particle)
    n_particles: int = 2500            # M (paper IV: 2500); >= 10
    n_readings: int = 1                # readings per step (the paper's one reading z_i); >= 1
    max_steps: int = 35                # a trial fails if it has not stopped within this many updates (paper V-D)
    stop_rule: str = "trace"           # "trace": sqrt(trace P) <= stop_spread_mm (paper); "unimodal": and one mode
    stop_spread_mm: float = 10.0       # the stop threshold on sqrt(trace P) (paper V-D: 10 mm); > 0
    fail_error_mm: float = 15.0        # a stop further than this from the truth is a failure (paper V-D: 15 mm); > 0
    jitter: str = "fixed"              # "fixed" (jitter_mm after resampling, the paper's), "adaptive" (regularised kernel), "move" (resample-move)
    jitter_mm: float = 1.0             # the fixed jitter's sd (paper IV: 1 mm); > 0
    n_moves: int = 3                   # resample-move (jitter "move"): Metropolis-Hastings steps per particle after each resampling; >= 1
    second_opinion_factor: float = 100.0   # resample-move: near a stop, a second cloud from the prior replaces the first if its
                                           # estimate of p(readings) is this many times larger (100: Jeffreys' "decisive" Bayes
                                           # factor, Theory of Probability 1961, app. B); >= 1 (1: the better-explaining cloud wins)
    resampler: str = "multinomial"     # "multinomial" (the paper's) or "systematic"
    paper_filter: bool = False         # the paper's plain update: no kernel smoothing, tempering or depletion guard
    gain_factors: tuple[float, ...] = (1.0,)   # amplifier gains to choose from, as factors of the scene's; 1 first (where a run starts)
    depth_sd_mm: float = 0.0           # > 0: the target's height in the belief, this prior sd (estimator.depth); 0: the recorded height
    image_step_mm: float = 0.0         # > 0: the image refined to this step with the field model (twin.images.refined); 0: the image's own
    clutter: str = "none"              # objects besides the target: "none" (in the model image), "known", "unknown", "ignore" (docs/clutter.md)
    compiled: bool = False             # the filter's step by compiled loops (estimator.filter_kernels); the numpy form is the reference
    # > 0: a model image's off-grid model tabulated at this step over the reach of the prior from the workspace
    # (estimator.image.OffGridTable; speed, bilinear between the nodes: ~5e-4 V at 1 mm for the large Delrin sphere,
    # 1e-3 of its noise sd); 0: the model at every point. Applied to a trial's image and the Gymnasium environments'; >= 0
    off_grid_table_mm: float = 0.0
    # with a scene's [identify] (the target's diameter and class in the belief, estimator.identity) the stop
    # rule also asks that the class be this probable (issue 30: decided at 99 %); in (0.5, 1]
    stop_class_p: float = 0.99
    # ... and the diameter's sd at most this fraction of the diameter (2 %: a 5 % median error target,
    # issue 30, is 2.5 sd of a 2 % belief; the half-normal median of a 2 % sd is 1.35 %); > 0
    stop_diameter_frac: float = 0.02
    # ... and with [identify] yaw = true an elongated target's yaw's circular sd at most this [deg] (2: a
    # 5-degree median target, issue 30, is 2.5 sd; the half-normal median of a 2-degree sd is 1.35); > 0
    stop_yaw_sd_deg: float = 2.0

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, _coerce(f.name, getattr(self, f.name)))
        for name, allowed in (("controller", CONTROLLERS), ("method", METHODS), ("stop_rule", STOP_RULES),
                              ("jitter", JITTERS), ("resampler", RESAMPLERS), ("clutter", CLUTTER_MODES)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        for name, lowest in (("n_particles", 10), ("n_readings", 1), ("max_steps", 1), ("n_moves", 1)):
            if getattr(self, name) < lowest:
                raise ConfigError(f"{name} must be >= {lowest}, got {getattr(self, name)}")
        for name in ("stop_spread_mm", "fail_error_mm", "jitter_mm"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {getattr(self, name)!r}")
        if not (math.isfinite(self.stop_class_p) and 0.5 < self.stop_class_p <= 1.0):
            raise ConfigError(f"stop_class_p must be a probability in (0.5, 1], got {self.stop_class_p!r}")
        if not (math.isfinite(self.stop_diameter_frac) and self.stop_diameter_frac > 0):
            raise ConfigError(f"stop_diameter_frac must be a finite number > 0, got {self.stop_diameter_frac!r}")
        if not (math.isfinite(self.stop_yaw_sd_deg) and self.stop_yaw_sd_deg > 0):
            raise ConfigError(f"stop_yaw_sd_deg must be a finite number > 0, got {self.stop_yaw_sd_deg!r}")
        if not (math.isfinite(self.second_opinion_factor) and self.second_opinion_factor >= 1):
            raise ConfigError(f"second_opinion_factor must be a finite number >= 1 (how many times better the second "
                              f"cloud explains the readings), got {self.second_opinion_factor!r}")
        for name in ("depth_sd_mm", "image_step_mm", "off_grid_table_mm"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0 (0: off), got {getattr(self, name)!r}")
        g = self.gain_factors
        if 1.0 in g and g[0] != 1.0:       # the scene's gain first: where a run starts
            i = g.index(1.0)
            g = (1.0, *g[:i], *g[i + 1:])
            object.__setattr__(self, "gain_factors", g)
        if 1.0 not in g:
            raise ConfigError(f"gain_factors must include 1 (the scene's gain, where a run starts), got {list(g)}")
        if not all(math.isfinite(f) and f > 0 for f in g):
            raise ConfigError(f"gain_factors: every factor of the scene's gain must be > 0, got {list(g)}")
        if len(set(g)) != len(g):
            raise ConfigError(f"gain_factors: a factor is repeated in {list(g)}")
        if len(g) > MAX_GAINS:
            raise ConfigError(f"gain_factors: at most {MAX_GAINS} gains, got {len(g)}")
        # the settings that do not combine (yet), each with its reason
        if self.clutter != "none" and len(g) > 1:
            raise ConfigError(f"clutter {self.clutter!r} and gain switching (gain_factors {list(g)}) do not combine "
                              f"yet: the clutter's readings are modelled at the scene's gain only; set gain_factors=1")
        if self.clutter != "none" and self.depth_sd_mm > 0:
            raise ConfigError(f"depth_sd_mm and clutter {self.clutter!r} do not combine yet: the clutter's model is "
                              f"built at the recorded height of the target only; set depth_sd_mm=0 or clutter=none")
        if self.clutter != "none" and self.image_step_mm > 0:
            raise ConfigError(f"image_step_mm and clutter {self.clutter!r} do not combine yet: the clutter modes use "
                              f"an image of the target alone, which the scene's field model does not describe; set "
                              f"image_step_mm=0 or clutter=none")

    # ---- the loop's units
    @property
    def stop_spread_m(self) -> float:
        return self.stop_spread_mm * 1e-3

    @property
    def fail_error_m(self) -> float:
        return self.fail_error_mm * 1e-3

    @property
    def jitter_m(self) -> float:
        return self.jitter_mm * 1e-3

    @property
    def depth_sd_m(self) -> float:
        return self.depth_sd_mm * 1e-3

    @property
    def switching(self) -> bool:
        """More than one amplifier gain to choose from."""
        return len(self.gain_factors) > 1

    # ---- as written
    def to_dict(self) -> dict:
        """Every setting, as a TOML table or JSON object writes it (tuples as lists)."""
        d = asdict(self)
        d["gain_factors"] = list(self.gain_factors)
        return d

    @classmethod
    def from_dict(cls, values: dict, *, base: "EstimatorConfig | None" = None, source: str = "") -> "EstimatorConfig":
        """``base`` (default: the paper's) with ``values`` set; a key outside the schema, a value of
        the wrong type or out of range, or settings that do not combine raise ConfigError naming
        the key (and ``source``, the file or option it came from)."""
        where = f"{source}: " if source else ""
        unknown = sorted(set(values) - set(KEYS))
        if unknown:
            raise ConfigError(f"{where}no estimator setting {', '.join(map(repr, unknown))}; the settings are "
                              f"{', '.join(KEYS)}")
        try:
            return replace(base or cls(), **{k: _coerce(k, v) for k, v in values.items()})
        except ConfigError as exc:
            raise ConfigError(f"{where}{exc}") from None

    def differences(self, other: "EstimatorConfig") -> list[str]:
        """The keys whose values differ from ``other``'s, in schema order."""
        return [k for k in KEYS if getattr(self, k) != getattr(other, k)]


KEYS = tuple(f.name for f in fields(EstimatorConfig))
_TYPES = {f.name: f.type for f in fields(EstimatorConfig)}


def _coerce(name: str, value):
    """``value`` as setting ``name``'s type; a string (``--set``) is parsed. ConfigError if it is not one."""
    kind = _TYPES[name]
    try:
        if kind == "bool":
            if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                return value.lower() in ("true", "1", "yes", "on")
            if isinstance(value, bool):
                return value
            raise TypeError
        if kind == "int":
            if isinstance(value, bool):
                raise TypeError
            if isinstance(value, float) and not value.is_integer():
                raise TypeError
            return int(value)
        if kind == "float":
            if isinstance(value, bool):
                raise TypeError
            return float(value)
        if kind == "str":
            if not isinstance(value, str):
                raise TypeError
            return value
        # tuple[float, ...]: a list, or "1,0.1"
        items = value.split(",") if isinstance(value, str) else value
        if isinstance(items, (int, float)) and not isinstance(items, bool):
            items = [items]
        out = tuple(float(v) for v in items)
        if any(isinstance(v, bool) for v in items):
            raise TypeError
        return out
    except (TypeError, ValueError):
        what = {"bool": "true or false", "int": "a whole number", "float": "a number", "str": "a name"}.get(
            kind, "numbers separated by commas (e.g. 1,0.1)")
        raise ConfigError(f"{name} must be {what}, got {value!r}") from None
