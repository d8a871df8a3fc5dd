"""CLI commands of the twin: ``scenes``, ``reading``, ``image``, ``view``."""

from __future__ import annotations

import json
import sys

import numpy as np

from electrolocation.lab.cli import add_backend_argument, add_recording_arguments, make_backend, parse_xy_mm


def add_commands(sub) -> None:
    p = sub.add_parser("scenes", help="list the built-in scenes")
    p.set_defaults(func=cmd_scenes)

    p = sub.add_parser("reading", help="one sensor reading with the carriage at a position")
    p.add_argument("scene", metavar="SCENE", help="built-in scene name or path to a TOML file")
    p.add_argument("--at", required=True, type=parse_xy_mm, metavar="X_MM,Y_MM",
                   help="carriage centre in the tank frame [mm]")
    p.add_argument("--noise-free", action="store_true", help="no noise: the settled output")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_reading)

    p = sub.add_parser("image", help="record an electric image on the paper's protocol (V-C)")
    p.add_argument("scene", metavar="SCENE")
    p.add_argument("--out", required=True, metavar="FILE.npz")
    p.add_argument("--step-mm", type=float, default=None, help="grid step (default: the scene's, 4 mm)")
    p.add_argument("--readings", type=int, default=10, help="readings per grid point (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--png", metavar="FILE", help="also draw the image like the paper's Fig. 5")
    p.add_argument("--no-progress", action="store_true")
    add_backend_argument(p, default="twin")
    add_recording_arguments(p)
    p.set_defaults(func=cmd_image)

    p = sub.add_parser("view", help="open the MuJoCo viewer on a scene, or render it to a PNG")
    p.add_argument("scene", metavar="SCENE")
    p.add_argument("--png", metavar="FILE", help="render headless to FILE instead of opening a viewer")
    p.add_argument("--camera", default="overview", choices=["overview", "closeup", "top"])
    p.add_argument("--size", default="960x720", metavar="WxH")
    p.add_argument("--at", type=parse_xy_mm, default=None, metavar="X_MM,Y_MM", help="carriage start position")
    p.set_defaults(func=cmd_view)


def cmd_view(args) -> int:
    from electrolocation.twin import render
    from electrolocation.models.scene import load_scene
    scene = load_scene(args.scene)
    try:
        if args.png:
            try:
                w, h = (int(v) for v in args.size.lower().split("x"))
            except ValueError:
                print(f"electrolocate view: --size must be WxH, got {args.size!r}", file=sys.stderr)
                return 2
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
        print(f"{name:24s} {s.description}")
    return 0


def cmd_reading(args) -> int:
    from electrolocation.twin.electronics import Electronics
    from electrolocation.twin.field import FieldModel
    from electrolocation.models.scene import load_scene
    scene = load_scene(args.scene)
    box = scene.tank_box
    if not bool(box.contains(args.at)):
        print(f"electrolocate reading: --at {args.at[0]*1e3:g},{args.at[1]*1e3:g} mm puts the electrodes "
              f"outside the tank (carriage must stay within +/-{box.x_max_m*1e3:.0f} mm)", file=sys.stderr)
        return 2
    signal = float(FieldModel(scene).carriage_signal_v(args.at[None])[0])
    el = Electronics(scene.amplifier, scene.electrodes.drive_hz)
    if args.noise_free:
        volts = float(el.output_v(signal))
    else:
        volts = float(el.readings(np.asarray(signal), 1, np.random.default_rng(args.seed))[0])
    out = {"volts": volts, "saturated": bool(el.is_saturated(volts)), "signal_v": signal,
           "noise_v": 0.0 if args.noise_free else el.noise_v, "at_mm": [float(v) for v in args.at * 1e3],
           "scene": scene.name}
    if args.json:
        print(json.dumps(out))
    else:
        sat = " (saturated)" if out["saturated"] else ""
        print(f"{volts:+.4f} V{sat}  at ({out['at_mm'][0]:g}, {out['at_mm'][1]:g}) mm in {scene.name}")
    return 0


def cmd_image(args) -> int:
    from electrolocation.lab.figures import save_image_png
    from electrolocation.estimator.survey import record_image
    from electrolocation.models.scene import load_scene
    scene = load_scene(args.scene)
    if args.readings < 2:
        print("electrolocate image: --readings must be >= 2 (a variance needs two)", file=sys.stderr)
        return 2
    if args.step_mm is not None and not (0 < args.step_mm <= 2 * scene.image_grid.half_width_m * 1e3):
        print(f"electrolocate image: --step-mm must be in (0, {2*scene.image_grid.half_width_m*1e3:g}]",
              file=sys.stderr)
        return 2
    from electrolocation.lab.experiments import backend_stream
    rng = backend_stream(args.seed)  # the stream a virtual rig started with the same --seed draws from
    args.limits = scene.survey_box
    from electrolocation.lab.recording import recorder_from_args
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
    out = img.save(args.out)
    print(f"wrote {out} ({len(img.x_m)} x {len(img.y_m)} points, {args.readings} readings each, "
          f"backend {args.backend})")
    if args.png:
        print(f"wrote {save_image_png(img, scene, args.png)}")
    return 0

