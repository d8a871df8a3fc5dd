"""Estimator profiles: the settings that decide how a run localises, under one name.

``--profile paper`` (the default) is the paper's protocol (section IV, V-D): min-variance voting
(random walk beside it in the tables), one amplifier gain, stop when sqrt(trace P) <= 10 mm, the
1 mm jitter, the target at its recorded height. ``--profile precise`` is the configuration
measured best against the accuracy targets in docs/estimator.md ("Beyond the paper: accuracy"):
info-gain with gain switching, resample-move (the belief the posterior of every reading so far),
the unimodal stop at 0.35 mm, the image refined to 1 mm with the field model (``--image-step
1``), and the target's height in the belief (``--depth-sd 1``), which applies to target scenes
only (a map has no one target; it is left off there, with a note). On the six-cylinder map
(Table II, 50 starts) resample-move and the refined image together gave the fewest failures and
steps of the four combinations tried (docs/estimator.md). Any option given on the command line
wins over its profile's value (``--profile precise --controller min-variance``).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from electrolocation.estimator.controllers import CONTROLLERS
from electrolocation.estimator.particles import JITTERS
from electrolocation.estimator.stopping import STOP_RULES

MAX_GAINS = 4


@dataclass(frozen=True)
class Profile:
    name: str
    controller: str                   # locate, demo
    controllers: tuple[str, ...]      # table1, table2
    gain_factors: tuple[float, ...]   # amplifier gains, as factors of the scene's; the first is where a run starts
    stop_rule: str
    stop_mm: float
    jitter: str
    depth_sd_mm: float = 0.0          # > 0: the target's height in the belief (estimator.depth)
    image_step_mm: float = 0.0        # > 0: the image refined to this step with the field model (twin.images.refined)

    def __post_init__(self):
        if self.controller not in CONTROLLERS or not set(self.controllers) <= set(CONTROLLERS):
            raise ValueError(f"Profile {self.name!r}: unknown controller")
        if self.stop_rule not in STOP_RULES or self.jitter not in JITTERS:
            raise ValueError(f"Profile {self.name!r}: bad stop rule or jitter")
        if self.gain_factors[0] != 1.0 or not self.stop_mm > 0:
            raise ValueError(f"Profile {self.name!r}: the first gain factor must be 1 and stop_mm > 0")


PROFILES = {
    "paper": Profile("paper", "min-variance", ("random-walk", "min-variance"), (1.0,), "trace", 10.0, "fixed"),
    "precise": Profile("precise", "info-gain", ("info-gain",), (1.0, 0.1), "unimodal", 0.35, "move",
                       depth_sd_mm=1.0, image_step_mm=1.0),
}


def parse_gains(text: str) -> tuple[float, ...]:
    """``--gains 1,0.1`` -> (1.0, 0.1): amplifier gains as factors of the scene's, 1 first."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected factors of the scene's gain separated by commas, e.g. 1,0.1; "
                                         f"got {text!r}") from None
    if not all(math.isfinite(v) and v > 0 for v in vals):
        raise argparse.ArgumentTypeError(f"every gain factor must be > 0, got {text!r}")
    if len(set(vals)) != len(vals):
        raise argparse.ArgumentTypeError(f"a gain factor is repeated in {text!r}")
    if 1.0 not in vals:
        raise argparse.ArgumentTypeError(f"the factors must include 1 (the scene's gain, where a run starts), "
                                         f"got {text!r}")
    if len(vals) > MAX_GAINS:
        raise argparse.ArgumentTypeError(f"at most {MAX_GAINS} gains, got {len(vals)} in {text!r}")
    vals.remove(1.0)
    return (1.0, *vals)


def add_profile_arguments(p: argparse.ArgumentParser, *, table: bool = False) -> None:
    """--profile, --stop-mm, --stop-rule, --gains, --jitter (defaults: the profile's)."""
    from electrolocation.lab.args import non_negative_float, positive_float
    g = p.add_argument_group("estimator profile (any option given wins over the profile's value)")
    g.add_argument("--profile", choices=sorted(PROFILES), default="paper",
                   help="paper: the paper's protocol (default); precise: the configuration measured best "
                        "against the accuracy targets (" + _describe(PROFILES["precise"], table) + ")")
    g.add_argument("--stop-mm", type=positive_float, default=None, metavar="T",
                   help="stop when sqrt(trace P) <= T mm (paper: 10)")
    g.add_argument("--stop-rule", choices=STOP_RULES, default=None,
                   help="trace: the spread alone (paper); unimodal: and the cloud is one mode")
    g.add_argument("--gains", type=parse_gains, default=None, metavar="F1,F2",
                   help="amplifier gains to choose from, as factors of the scene's (paper: 1, no switching; "
                        "e.g. 1,0.1: the scene's gain and a tenth of it)")
    g.add_argument("--jitter", choices=JITTERS, default=None,
                   help="fixed: the paper's 1 mm after resampling; adaptive: a kernel that shrinks with the cloud; "
                        "move: resample-move, Metropolis-Hastings moves on the posterior of every reading so far")
    g.add_argument("--depth-sd", type=non_negative_float, default=None, metavar="MM",
                   help="> 0: the target's height in the belief too, with this prior sd in mm (how well its "
                        "height is known, e.g. 1 for a target put back by hand); 0: the recorded height "
                        "(paper, default)")
    g.add_argument("--image-step", type=non_negative_float, default=None, metavar="MM",
                   help="> 0: the electric image refined to cells this many mm apart with the field model's "
                        "shape (the image minus the model's reading, interpolated, plus the model's on the "
                        "finer cells; at most the image's own step, at least 0.25); 0: straight lines between "
                        "the image's own cells (paper, default)")


def _describe(pr: Profile, table: bool) -> str:
    ctrl = ",".join(pr.controllers) if table else pr.controller
    return (f"{ctrl}, gains {','.join(f'{f:g}' for f in pr.gain_factors)}, stop rule {pr.stop_rule} at "
            f"{pr.stop_mm:g} mm, jitter {pr.jitter}"
            + (f", the target's height in the belief with sd {pr.depth_sd_mm:g} mm" if pr.depth_sd_mm > 0 else "")
            + (f", the image refined to {pr.image_step_mm:g} mm" if pr.image_step_mm > 0 else ""))


def resolve_profile(args, *, table: bool = False) -> Profile:
    """Fill the options left unset from ``args.profile`` and return the profile. Sets
    ``args.controller`` (or ``args.controllers`` for a table, as 'A,B'), ``stop_mm``,
    ``stop_rule``, ``gains``, ``jitter``, ``depth_sd`` and ``image_step``."""
    pr = PROFILES[getattr(args, "profile", None) or "paper"]
    if table:
        if getattr(args, "controllers", None) is None:
            args.controllers = ",".join(pr.controllers)
    elif getattr(args, "controller", None) is None:
        args.controller = pr.controller
    args.depth_sd_from_profile = getattr(args, "depth_sd", None) is None
    args.image_step_from_profile = getattr(args, "image_step", None) is None
    for name, value in (("stop_mm", pr.stop_mm), ("stop_rule", pr.stop_rule), ("gains", pr.gain_factors),
                        ("jitter", pr.jitter), ("depth_sd", pr.depth_sd_mm), ("image_step", pr.image_step_mm)):
        if getattr(args, name, None) is None:
            setattr(args, name, value)
    return pr


def drop_profile_depth(args, scenes, command: str) -> None:
    """The profile's target height applies to target scenes with a target of finite height; for
    others (a map, a column target) it is left off, with a note. A ``--depth-sd`` given by hand is
    not touched (it is refused there, by the command's checks)."""
    import sys
    if not (getattr(args, "depth_sd_from_profile", False) and (args.depth_sd or 0.0) > 0):
        return
    odd = [sc.name for sc in scenes if sc.task != "target" or (sc.objects and sc.objects[0].shape == "cylinder")]
    if odd:
        print(f"electrolocate {command}: note: the profile's target height in the belief is left off: "
              f"{', '.join(odd)} {'has' if len(odd) == 1 else 'have'} no target of finite height", file=sys.stderr)
        args.depth_sd = 0.0


def drop_profile_image_step(args, scenes, command: str) -> None:
    """The profile's refined image, for a scene whose image grid is already as fine as the step,
    is left off, with a note. An ``--image-step`` given by hand is not touched (the command's
    checks refuse what cannot apply)."""
    from electrolocation.twin.images import image_step_problem
    if not (getattr(args, "image_step_from_profile", False) and (args.image_step or 0.0) > 0):
        return
    for sc in scenes:
        problem = image_step_problem(args.image_step * 1e-3, sc.image_grid.step_m, source=f"the image of scene {sc.name!r}")
        if problem:
            note_profile_image_step_off(args, command, problem)
            return


def note_profile_image_step_off(args, command: str, why: str) -> None:
    """Leave the profile's refined image off, saying why on stderr."""
    import sys
    print(f"electrolocate {command}: note: the profile's refined image is left off: {why}", file=sys.stderr)
    args.image_step = 0.0
