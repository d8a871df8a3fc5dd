"""CLI: ``virtual-rig SCENE`` serves the twin behind two pseudo-terminals; ``rig-check RIG.toml``
connects to a rig and prints what it reports."""

from __future__ import annotations

import argparse
import signal
import sys
import time

from electrolocation.lab.args import int_at_least, parse_xy_mm
from electrolocation.lab.stats import counted


def _mm3(x_mm: float, y_mm: float) -> str:
    """'(x, y)' to the micrometre, without a "-0.000" for a value that rounds to zero."""
    return "(" + ", ".join(f"{round(float(v), 3) + 0.0:.3f}" for v in (x_mm, y_mm)) + ")"


def add_commands(sub) -> None:
    p = sub.add_parser(
        "virtual-rig", help="serve a scene's twin as a GRBL gantry and a sensor board on two pseudo-terminals",
        description="Serve the twin behind two pseudo-terminals: one speaks GRBL 1.1 (moves run in the twin, "
                    "status reports give its carriage position), one the sensor-board protocol EBP/1 "
                    "(readings from the twin's sensor). Prints the two port paths, then serves until Ctrl-C. "
                    "Run 'electrolocate locate SCENE --backend rig --rig FILE' against it.")
    p.add_argument("scene", metavar="SCENE", help="scene name (models/scenes) or path to a scene .toml")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="seed of the twin's noise (default 0)")
    p.add_argument("--backend", choices=("twin", "model"), default="twin",
                   help="what moves and measures behind the ports: the MuJoCo twin, or the field model "
                        "without dynamics (default: twin)")
    p.add_argument("--write-config", metavar="FILE", help="write a rig.toml pointing at the two ports")
    p.add_argument("--only", choices=("gantry", "board"), help="serve only one of the two devices")
    p.add_argument("--follow", metavar="RIG.toml",
                   help="rehearse a real gantry with the simulated board: serve the board and a third "
                        "pseudo-terminal that relays to the gantry port of RIG.toml, moving the twin's "
                        "carriage to every position the real controller reports (through RIG.toml's "
                        "[frame]); --write-config then writes RIG.toml with the relay's and the board's ports")
    p.add_argument("--homed", action="store_true", help="start homed (Idle) rather than in the Alarm state")
    p.add_argument("--ideal", action="store_true",
                   help="serve the ideal twin: every imperfection of the scene off (the scene's [imperfections])")
    p.add_argument("--realtime", action="store_true",
                   help="moves, homing and measurements take as long as on a real rig (a move GRBL's "
                        "accelerated profile at $110-$121; homing its seek, locate and pull-off phases at "
                        "$24/$25 with the $26 debounces; a measurement the twin's duration for it). Default: "
                        "motion is instant, so a rehearsal's move and measure times are near zero")
    p.add_argument("--quirk", action="append", default=[], metavar="NAME=VALUE",
                   help="switch on a firmware quirk of the simulated controller, e.g. idle_before_motion_s=0.05, "
                        "min_move_s=0.2, drop_status=3 (see electrolocation.hardware.grbl_sim.GrblQuirks); repeatable")
    p.set_defaults(func=_virtual_rig)
    add_rig_check(sub)


def _world(args, scene):
    """The backend behind the virtual ports, free to go wherever the electrodes stay in the tank
    (or, for the twin, as far as its slides travel); the run's own limits are the rig config's."""
    import numpy as np

    from electrolocation.lab.backends import backend_stream, make_backend
    from electrolocation.models.scene import Box

    def build(limits):
        ns = argparse.Namespace(**vars(args), limits=limits)
        # the same noise stream a local backend of `locate --seed N` would draw from
        return make_backend(args.backend, scene, ns, backend_stream(args.seed))

    try:
        return build(getattr(scene, "tank_box", None))
    except ValueError:
        b = build(None)                       # the scene's workspace always fits
        travel = getattr(getattr(b, "twin", None), "joint_range_m", None)
        if travel is None:
            return b
        b.close()
        (x0, x1), (y0, y1) = np.asarray(travel, float)
        return build(Box(float(x0), float(x1), float(y0), float(y1)))


def _quirks(items):
    """['name=value', ...] -> GrblQuirks, each value converted to the field's type."""
    import dataclasses

    from electrolocation.hardware.grbl_sim import GrblQuirks
    q = GrblQuirks()
    fields = {f.name: f for f in dataclasses.fields(q)}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in fields:
            raise ValueError(f"--quirk {item!r}: expected NAME=VALUE with NAME one of {', '.join(fields)}")
        current = getattr(q, name)
        try:
            if isinstance(current, bool):
                value = {"1": True, "true": True, "0": False, "false": False}[text.lower()]
            elif isinstance(current, str):
                value = text
            elif isinstance(current, int) or name in ("error_on_move", "alarm_mid_move"):
                value = int(text)
            else:
                value = float(text)
            if name == "homing_cycles":
                from electrolocation.hardware.grbl_motion import parse_homing_cycles
                parse_homing_cycles(value)
        except (KeyError, ValueError):
            raise ValueError(f"--quirk {item!r}: bad value for {name}") from None
        setattr(q, name, value)
    return q


def _virtual_rig(args) -> int:
    from electrolocation.hardware.link import RigError
    from electrolocation.hardware.virtual import VirtualRig
    from electrolocation.models.scene import load_scene

    scene = load_scene(args.scene)
    if args.ideal:
        scene = scene.as_ideal()
    try:
        quirks = _quirks(args.quirk)
    except ValueError as exc:
        print(f"electrolocate virtual-rig: {exc}", file=sys.stderr)
        return 2
    follow = None
    if getattr(args, "follow", None):
        from electrolocation.hardware.config import RigConfigError, load_rig_config
        if args.only == "gantry":
            print("electrolocate virtual-rig: --follow serves the board in front of a real gantry; "
                  "it cannot go with --only gantry", file=sys.stderr)
            return 2
        try:
            follow = load_rig_config(args.follow)
        except RigConfigError as exc:
            print(f"electrolocate virtual-rig: {exc}", file=sys.stderr)
            return 2
    if args.write_config:
        from electrolocation.lab.outputs import check_output_file
        check_output_file("--write-config", args.write_config)
    try:
        backend = _world(args, scene)
    except ModuleNotFoundError as exc:
        if args.backend == "twin" and exc.name and exc.name.startswith(("electrolocation.twin", "mujoco")):
            print(f"electrolocate: the MuJoCo twin backend is not available ({exc}); use --backend model",
                  file=sys.stderr)
            return 2
        raise
    from electrolocation.twin import field_kernels
    field_kernels.warm_up()                      # the first reading answers within the board's timeout
    try:
        rig = VirtualRig(backend, gain=scene.amplifier.gain, gantry=args.only != "board", board=args.only != "gantry",
                         homed=args.homed, grbl_quirks=quirks, realtime=args.realtime, follow=follow)
    except RigError as exc:                      # the real controller to follow cannot be opened
        print(f"electrolocate virtual-rig: {exc}", file=sys.stderr)
        backend.close()
        return 2

    def _term(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    try:
        if rig.gantry_path:
            following = f" (relay to {follow.gantry.port})" if follow is not None else ""
            print(f"gantry: {rig.gantry_path}{following}")
        if rig.board_path:
            print(f"board: {rig.board_path}")
        if args.write_config:
            from electrolocation.lab.outputs import save_or_rescue
            where, _ = save_or_rescue(rig.write_config, args.write_config, "the rig config")
            print(f"config: {where}")
        print("serving; Ctrl-C to stop", flush=True)
        while True:
            time.sleep(0.2)
    except KeyboardInterrupt:
        return 0
    finally:
        rig.close()
        backend.close()


def add_rig_check(sub) -> None:
    p = sub.add_parser(
        "rig-check", help="connect to the rig, print what it reports, optionally go somewhere and measure",
        description="Connect to the gantry and the sensor board named in a rig config, print the controller's "
                    "version, the settings that matter, its state and position (machine and tank frame), and the "
                    "board's identity. With --goto, move there (tank frame, checked against the limits first); "
                    "with --measure N, take N readings there.")
    p.add_argument("rig", metavar="RIG.toml", help="rig config file")
    p.add_argument("--goto", type=parse_xy_mm, metavar="X_MM,Y_MM",
                   help="move the carriage there (tank frame, mm), e.g. --goto -30,10")
    p.add_argument("--measure", type=int_at_least(1), metavar="N", help="take N readings where the carriage is")
    p.set_defaults(func=_rig_check)


KEY_SETTINGS = {10: "status report mask (1: MPos)", 13: "report inches (must be 0)", 20: "soft limits",
                21: "hard limits", 22: "homing cycle", 23: "homing direction mask", 100: "x steps/mm",
                101: "y steps/mm", 110: "x max rate mm/min", 111: "y max rate mm/min",
                120: "x accel mm/s^2", 121: "y accel mm/s^2", 130: "x max travel mm", 131: "y max travel mm"}


def _rig_check(args) -> int:
    from electrolocation.estimator.backend import check_limits
    from electrolocation.hardware.config import load_rig_config
    from electrolocation.hardware.rig import RigBackend

    cfg = load_rig_config(args.rig)           # a bad file: exit 2, before any port is opened
    if args.goto is not None:                 # a --goto outside the workspace, too
        check_limits(cfg.limits, args.goto)
    rig = RigBackend(cfg)
    try:
        g = rig.gantry
        print(f"gantry {cfg.gantry.port}: Grbl {g.welcome.version}, state {g.last_status.state}")
        for k, label in KEY_SETTINGS.items():
            if k in rig.settings:
                print(f"  ${k}={rig.settings[k]:g}  {label}")
        for note in getattr(rig, "notes", []):
            print(f"  {note}")
        for warning in rig.warnings:
            print(f"  warning: {warning}")
        mm = g.position_mm()
        xy = cfg.frame.to_tank_m(mm)
        untrusted = f" (not to be trusted until homed: {g.position_lost})" if getattr(g, "position_lost", None) else ""
        print(f"  position: machine {_mm3(mm[0], mm[1])} mm = tank {_mm3(xy[0] * 1e3, xy[1] * 1e3)} mm{untrusted}")
        print(f"board {cfg.board.port}: " + " ".join(f"{k}={v}" for k, v in rig.board.ident.fields))
        lim = rig.limits
        print(f"limits (tank frame): x [{lim.x_min_m*1e3:g}, {lim.x_max_m*1e3:g}] mm, "
              f"y [{lim.y_min_m*1e3:g}, {lim.y_max_m*1e3:g}] mm")
        if args.goto is not None:
            reached = rig.move_to(args.goto)
            print(f"reached tank {_mm3(reached[0] * 1e3, reached[1] * 1e3)} mm")
        if args.measure:
            m = rig.measure(args.measure)
            sat = " (saturated)" if m.saturated else ""
            print(f"{counted(args.measure, 'reading')}: mean {m.mean_v:+.4f} V, sd {m.var_v ** 0.5:.4f} V{sat}")
        return 0
    finally:
        rig.close()
