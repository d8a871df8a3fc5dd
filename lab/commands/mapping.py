"""``scene`` and ``map``: a scene's objects, expanded; every object found by exploring."""

from __future__ import annotations

import sys

import numpy as np

from electrolocation.lab.args import (add_backend_argument, add_recording_arguments, check_common, int_at_least,
                                      parse_xy_mm)
from electrolocation.lab.outputs import json_text
from electrolocation.lab.stats import counted

# the map's explorers: lab.mapping.MAP_CONTROLLERS, written here so that --help does not load the map
EXPLORERS = ("information", "raster")


def add_commands(sub) -> None:
    p = sub.add_parser("scene", help="a scene's objects and clutter tables; --expand writes every object out",
                       description="Summarise a scene: its objects by origin (explicit, or each [[clutter]] "
                                   "table). With --expand, print (or --out) the scene file with each [[clutter]] "
                                   "table replaced by the [[objects]] it generates (the tables kept as comments); "
                                   "loading that file gives the same objects.")
    p.add_argument("scene", metavar="SCENE", help="built-in scene name or path to a TOML file")
    p.add_argument("--expand", action="store_true", help="write the scene with every object listed")
    p.add_argument("--out", metavar="FILE.toml", help="with --expand: write to FILE.toml instead of printing")
    p.set_defaults(func=cmd_scene)

    p = sub.add_parser("map", help="find every object in a scene: explore, fit, score against the truth",
                       description="Map an unknown number of objects (docs/clutter.md): each step one reading, then "
                                   "a move; the objects are found by a greedy fit of a dictionary of sphere and column images "
                                   "at a few depths, refined by least squares, and stop when no further object "
                                   "lowers chi^2 by the likelihood-ratio threshold (a 1 % false-alarm chance per map under the noise model). Scored against the scene's objects with OSPA and "
                                   "matched precision/recall at 15 mm.")
    p.add_argument("scene", metavar="SCENE", help="built-in scene name or path to a TOML file")
    p.add_argument("--max-objects", type=int_at_least(1), default=10, help="most objects to report (default 10)")
    p.add_argument("--explorer", choices=EXPLORERS, default=None,
                   help="how the map is explored: 'information' (each move the candidate of most expected "
                        "information, default) or 'raster' (a boustrophedon, the baseline)")
    # the former name, kept for the scripts that use it: elsewhere --controller is the estimator's
    p.add_argument("--controller", dest="old_explorer", choices=EXPLORERS, default=None,
                   help="the former name of --explorer (works, with a warning)")
    p.add_argument("--steps", type=int_at_least(2), default=150,
                   help="readings at most for 'information' (default 150)")
    p.add_argument("--spacing-mm", type=float, default=20.0,
                   help="raster row and column spacing (default 20 mm: 121 readings over 200 mm)")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="(default 0)")
    p.add_argument("--start", type=parse_xy_mm, metavar="X_MM,Y_MM", default=None,
                   help="carriage start [mm] (default: the workspace centre)")
    p.add_argument("--json", action="store_true",
                   help='print {"objects": [{"x_mm", "y_mm", "sd_mm", ...}], "steps", "score"}')
    p.add_argument("--png", metavar="FILE", help="top view: truth, path, found objects with 95 %% ellipses")
    add_backend_argument(p, default="model")
    add_recording_arguments(p)
    p.set_defaults(func=cmd_map)


def cmd_scene(args) -> int:
    from electrolocation.estimator.backend import UsageError
    from electrolocation.models.clutter import expand_scene_text, object_counts
    from electrolocation.models.scene import load_scene
    from electrolocation.lab.outputs import check_output_file, save_or_rescue
    if args.out and not args.expand:
        raise UsageError("--out goes with --expand (it is where the expanded scene is written)")
    if args.out:
        check_output_file("--out", args.out)
    scene = load_scene(args.scene)
    if not args.expand:
        counts = object_counts(scene)
        parts = ", ".join(f"{n} {'explicit' if k == 'explicit' else f'from [[clutter]] {k!r}'}"
                          for k, n in counts.items())
        print(f"{scene.name}: {len(scene.objects)} object(s) ({parts}); task {scene.task}; {scene.description}")
        return 0
    text = expand_scene_text(scene)
    if not args.out:
        sys.stdout.write(text)
        return 0
    where, ok = save_or_rescue(lambda p: p.write_text(text, encoding="utf-8"), args.out, "the expanded scene")
    print(f"wrote {where} ({len(scene.objects)} objects)")
    return 0 if ok else 1


def _rate(v) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def _pm(v, sd, unit, fmt=".1f") -> str:
    if v is None:
        return "?"
    return f"{v:{fmt}}" + (f" +/- {sd:.2g}" if sd is not None else "") + f" {unit}"     # an sd below 0.5 is not "0"


def object_line(o: dict) -> str:
    """One found object for the terminal: where, its sd, class and material with P(class), size
    (and a capsule's yaw) with their sd, depth."""
    where = f"({o['x_mm']:7.1f}, {o['y_mm']:7.1f}) mm  sd {o['sd_mm']:4.1f} mm"
    p = "" if o["p_class"] is None else f" (p {o['p_class']:.2f})"
    what = f"{o['material']} {o['class']}{p}, diameter {_pm(o['diameter_mm'], o['diameter_sd_mm'], 'mm')}"
    if o["class"] == "capsule":
        what += f", aspect {o['aspect']:.2g}, yaw {_pm(o['yaw_deg'], o['yaw_sd_deg'], 'deg', '.0f')}"
    if o["depth_mm"] is not None:
        what += f", centre {_pm(o['depth_mm'], o['depth_sd_mm'], 'mm deep', '.0f')}"
    return f"{where}  {what}"


def explorer_of(args) -> str:
    """--explorer, or its former name --controller with one warning line; both given: refused."""
    from electrolocation.estimator.backend import UsageError
    if args.old_explorer is None:
        return args.explorer or EXPLORERS[0]
    if args.explorer is not None:
        raise UsageError("map: --controller is the former name of --explorer; give --explorer alone")
    print(f"warning: map --controller is now --explorer (--controller is the estimator's elsewhere); "
          f"use --explorer {args.old_explorer}", file=sys.stderr)
    return args.old_explorer


def cmd_map(args) -> int:
    from electrolocation.estimator.backend import UsageError
    from electrolocation.lab.backends import build_backend, streams
    from electrolocation.lab.mapping import (MapConfig, log_map, map_dictionary, plot_map, run_map, run_scene,
                                             truth_objects, truth_xy_m)
    from electrolocation.lab.outputs import check_output_file, save_or_rescue
    from electrolocation.lab.recording import recorder_from_args
    from electrolocation.models.scene import load_scene
    scene = load_scene(args.scene)
    check_common(args)
    explorer = explorer_of(args)
    if args.png:
        check_output_file("--png", args.png)
    if not (np.isfinite(args.spacing_mm) and 2.0 <= args.spacing_mm <= 100.0):
        raise UsageError(f"--spacing-mm must be within 2..100 mm, got {args.spacing_mm:g}")
    start = scene.workspace.center_m if args.start is None else args.start
    if not bool(scene.workspace.contains(start)):
        raise UsageError(f"--start {start[0] * 1e3:g},{start[1] * 1e3:g}: outside the workspace of scene {scene.name!r}")
    config = MapConfig(controller=explorer, max_objects=args.max_objects, max_steps=args.steps,
                       raster_spacing_m=args.spacing_mm * 1e-3)
    atoms = map_dictionary(scene)
    _, backend_rng, rng = streams(args.seed)
    recorder = recorder_from_args(args, scene)
    backend = None
    try:
        backend = build_backend(args.backend, scene, backend_rng, start_xy_m=start, rig=args.rig)
        backend.move_to(start)
        result = run_map(backend, scene, atoms, rng, config, recorder=recorder)
        placed = run_scene(backend, scene)
        if hasattr(recorder, "rec"):
            log_map(recorder, result, scene)
    finally:
        if backend is not None:
            backend.close()
        recorder.close()
    truth = truth_xy_m(placed) if getattr(backend, "simulated", True) else None
    out = result.to_json(truth, config=config, truth=truth_objects(placed) if truth is not None else None)
    from electrolocation.twin.field import field_metadata
    out.update(scene=scene.name, backend=args.backend, seed=args.seed, field=field_metadata(scene))
    code = 0
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.png:
        title = f"{scene.name}: {len(result.objects)} found, {counted(result.steps, 'reading')} ({explorer})"
        where, ok = save_or_rescue(lambda p: plot_map(result, placed, p, title=title), args.png, "the --png figure")
        code = 0 if ok else 1
    if args.json:
        print(json_text(out))
    else:
        print(f"{scene.name} / {explorer} / backend {args.backend}: {len(out['objects'])} object(s) found "
              f"in {counted(out['steps'], 'reading')}")
        for o in out["objects"]:
            print("  " + object_line(o))
        if "score" in out:
            s = out["score"]
            print(f"score: OSPA {s['ospa_mm']:.1f} mm (cutoff {s['ospa_cutoff_mm']:g}), precision {_rate(s['precision'])}, "
                  f"recall {_rate(s['recall'])} at {s['threshold_mm']:g} mm ({s['matched']} of {s['truth']} matched)"
                  + (f"; class right {s['class_right']:.2f}" if "class_right" in s else ""))
        if args.png:
            print(f"wrote {where}")
    return code
