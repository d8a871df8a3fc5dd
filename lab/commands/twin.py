"""``scenes``, ``reading``, ``image`` and ``view``: the scenes and the twin, one reading or image at a time."""

from __future__ import annotations

import sys

import numpy as np

from electrolocation.lab.args import (add_backend_argument, add_ideal_argument, add_recording_arguments, check_common,
                                      int_at_least, parse_xy_mm, positive_float, scene_from_args)
from electrolocation.lab.outputs import json_text


def add_commands(sub) -> None:
    p = sub.add_parser("scenes", help="list the built-in scenes")
    p.set_defaults(func=cmd_scenes)

    p = sub.add_parser("reading", help="one sensor reading with the carriage at a position")
    p.add_argument("scene", metavar="SCENE", help="built-in scene name or path to a TOML file")
    p.add_argument("--at", required=True, type=parse_xy_mm, metavar="X_MM,Y_MM",
                   help="carriage centre in the tank frame [mm], e.g. --at -30,10")
    p.add_argument("--noise-free", action="store_true", help="no noise: the settled output")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="(default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quadrature", action="store_true",
                   help="read the synchronous detector's quadrature (90 degree) output instead of the in-phase one "
                        "the rig reads: the scene's [amplifier] detector = \"quadrature\" (zero for resistive objects, but for "
                        "the run's baseline offset, which the twin adds in either channel unless --ideal; an object's bulk capacitance or double layer shows there, docs/physics.md)")
    add_ideal_argument(p)
    p.set_defaults(func=cmd_reading)

    p = sub.add_parser("image", help="record an electric image on the paper's protocol (V-C)")
    p.add_argument("scene", metavar="SCENE", help="built-in scene name or path to a TOML file")
    p.add_argument("--out", required=True, metavar="FILE.npz",
                   help="where the image goes (a name ending in .npz; an existing file is refused without --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out (and --png)")
    p.add_argument("--step-mm", type=positive_float, default=None,
                   help="grid step, > 0 and at most the grid's width (twice the scene's [image] half_width_mm, "
                        "80-360 mm in the built-in scenes); a step that does not divide the width is rounded to "
                        "the nearest that does, and said (default: the scene's, 4 mm)")
    p.add_argument("--readings", type=int_at_least(2), default=10,
                   help="readings per grid point, at least 2 (a variance needs two) (default 10)")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="(default 0)")
    p.add_argument("--png", metavar="FILE", help="also draw the image like the paper's Fig. 5")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_argument(p, default="twin")
    add_ideal_argument(p)
    add_recording_arguments(p)
    p.set_defaults(func=cmd_image)

    p = sub.add_parser("view", help="open the MuJoCo viewer on a scene, or render it to a PNG")
    p.add_argument("scene", metavar="SCENE", help="built-in scene name or path to a TOML file")
    p.add_argument("--png", metavar="FILE", help="render headless to FILE instead of opening a viewer")
    p.add_argument("--camera", default="overview", choices=["overview", "closeup", "top"],
                   help="overview (the tank from the front, above), closeup (the carriage), top (straight down "
                        "over the workspace and the objects) (default: overview)")
    p.add_argument("--size", default="960x720", metavar="WxH",
                   help="PNG size in pixels, within 16..1920 x 16..1080 (default 960x720)")
    p.add_argument("--at", type=parse_xy_mm, default=None, metavar="X_MM,Y_MM",
                   help="carriage position [mm] (default: the workspace's far corner, +x +y, behind the objects "
                        "as the overview camera sees them, so the carriage hides none of them)")
    p.set_defaults(func=cmd_view)


def cmd_view(args) -> int:
    from electrolocation.estimator.backend import UsageError
    from electrolocation.models.scene import load_scene
    from electrolocation.twin import render
    scene = load_scene(args.scene)
    if args.png:
        from electrolocation.lab.outputs import check_output_file
        expects = "expected WxH, a width and a height in pixels within 16..1920 x 16..1080 (e.g. 960x720)"
        try:
            w, h = (int(v) for v in args.size.lower().split("x"))
        except ValueError:
            raise UsageError(f"--size {args.size!r}: {expects}") from None
        if not (16 <= w <= 1920 and 16 <= h <= 1080):
            raise UsageError(f"--size {args.size!r}: {expects}")
        check_output_file("--png", args.png)
    if args.at is not None and not bool(scene.tank_box.contains(args.at)):
        raise UsageError(f"--at {args.at[0]*1e3:g},{args.at[1]*1e3:g}: puts the electrodes outside the tank")
    if args.at is None:             # over the target (the tank centre) the carriage would hide it
        args.at = np.array([scene.workspace.x_max_m, scene.workspace.y_max_m])
    try:
        if args.png:
            render.render_png(scene, args.png, width=w, height=h, camera=args.camera, start_xy_m=args.at)
            print(f"wrote {args.png}")
        else:
            render.view(scene, start_xy_m=args.at)
    except RuntimeError as exc:
        print(f"electrolocate view: {exc}", file=sys.stderr)
        return 1
    return 0


def cmd_scenes(args) -> int:
    from electrolocation.models.scene import builtin_scenes, load_scene
    for name, path in builtin_scenes().items():
        s = load_scene(path)
        print(f"{name:32s} {len(s.objects):6d} object{'s' if len(s.objects) != 1 else ' '}  {s.description}")
    return 0


def cmd_reading(args) -> int:
    from electrolocation.estimator.backend import UsageError
    from electrolocation.twin.electronics import Electronics
    from electrolocation.twin.field import field_metadata
    from electrolocation.twin.realism import RigState
    scene = scene_from_args(args)
    if args.quadrature:
        scene = scene.replace("amplifier.detector", "quadrature")
    box = scene.tank_box
    if not bool(box.contains(args.at)):
        raise UsageError(f"--at {args.at[0]*1e3:g},{args.at[1]*1e3:g} mm puts the electrodes outside the tank "
                         f"(carriage must stay within +/-{box.x_max_m*1e3:.0f} mm)")
    rng = np.random.default_rng(args.seed)
    signal = RigState(scene, rng).carriage_signal_v(args.at)    # the target as placed for this reading
    el = Electronics(scene.amplifier, scene.electrodes.drive_hz)
    if args.noise_free:
        volts = float(el.output_v(signal))
    else:
        volts = float(el.readings(np.asarray(signal), 1, rng)[0])
    out = {"volts": volts, "saturated": bool(el.is_saturated(volts)), "signal_v": signal,
           "noise_v": 0.0 if args.noise_free else el.noise_v, "at_mm": [float(v) for v in args.at * 1e3],
           "scene": scene.name, "field": field_metadata(scene)}
    if args.json:
        print(json_text(out))
    else:
        sat = " (saturated)" if out["saturated"] else ""
        quad = " (quadrature output)" if scene.amplifier.detector == "quadrature" else ""
        print(f"{volts:+.4f} V{sat}{quad}  at ({out['at_mm'][0]:g}, {out['at_mm'][1]:g}) mm in {scene.name}")
    return 0


def cmd_image(args) -> int:
    from electrolocation.estimator.backend import UsageError
    from electrolocation.estimator.survey import record_image
    from electrolocation.lab.backends import backend_stream, make_backend
    from electrolocation.lab.figures import save_image_png
    from electrolocation.lab.outputs import check_output_file, save_or_rescue
    from electrolocation.lab.recording import recorder_from_args
    scene = scene_from_args(args)
    if args.step_mm is not None and not args.step_mm <= 2 * scene.image_grid.half_width_m * 1e3:
        raise UsageError(f"--step-mm must be in (0, {2*scene.image_grid.half_width_m*1e3:g}], got {args.step_mm:g}")
    check_common(args)
    if not str(args.out).endswith(".npz"):          # numpy would add the suffix: the file would not be --out
        raise UsageError(f"--out {args.out!r}: an electric image is an .npz file; give a name ending in .npz")
    check_output_file("--out", args.out, overwrite=args.overwrite, what="an electric image")
    if args.png:
        check_output_file("--png", args.png, overwrite=args.overwrite, what="a figure")
    from electrolocation.lab.backends import survey_plan
    lines, _ = survey_plan(scene, step_m=None if args.step_mm is None else args.step_mm * 1e-3,
                           n_readings=args.readings, simulated=args.backend != "rig")
    for line in lines:               # before the survey: its size, its time, the step it uses
        print(f"electrolocate image: {line}", file=sys.stderr, flush=True)
    rng = backend_stream(args.seed)  # the stream a virtual rig started with the same --seed draws from
    args.limits = scene.survey_box
    args.place_target = False           # the survey defines the image's frame: the target where the scene puts it
    recorder = recorder_from_args(args, scene)
    backend = None
    try:                 # the recording is closed (and its file completed) however this ends
        backend = make_backend(args.backend, scene, args, rng)
        img = record_image(backend, scene, n_readings=args.readings, rng=rng,
                           progress=not args.no_progress and sys.stderr.isatty(),
                           step_m=None if args.step_mm is None else args.step_mm * 1e-3, recorder=recorder)
    finally:
        if backend is not None:
            backend.close()
        recorder.close()
    where, ok = save_or_rescue(img.save, args.out, "the electric image")
    print(f"wrote {where} ({len(img.x_m)} x {len(img.y_m)} points {(img.x_m[1] - img.x_m[0]) * 1e3:.4g} mm apart, "
          f"{args.readings} readings each, backend {args.backend})")
    if args.png:
        where_png, ok_png = save_or_rescue(lambda p: save_image_png(img, scene, p), args.png, "the image figure")
        print(f"wrote {where_png}")
        ok = ok and ok_png
    return 0 if ok else 1
