"""``calibrate``: fit a scene's parameters to a recorded electric image (lab.calibration)."""

from __future__ import annotations

from electrolocation.lab.calibration import DEFAULT_FREE, PARAMS
from electrolocation.lab.outputs import json_text


def add_commands(sub) -> None:
    p = sub.add_parser(
        "calibrate", help="fit a scene's parameters to a recorded electric image (maximum likelihood)",
        description="Fit the free parameters of SCENE to IMAGE (an npz from 'electrolocate image', from a rig or "
                    "the twin) by maximum likelihood on its ave/var, print each fitted value with its uncertainty, "
                    "the residual and warnings, and write the fitted scene file. Parameters: "
                    + ", ".join(PARAMS) + f". Free by default: {','.join(DEFAULT_FREE)}.")
    p.add_argument("scene", metavar="SCENE", help="built-in scene name or path to a TOML file")
    p.add_argument("--image", required=True, metavar="IMAGE.npz", help="the recorded image to fit")
    p.add_argument("--out", metavar="FILE.toml", help="write the fitted scene here (default: print nothing but the fit)")
    p.add_argument("--free", metavar="KEY,KEY", help="the parameters to fit (default: " + ",".join(DEFAULT_FREE) + ")")
    p.add_argument("--json", action="store_true",
                   help='print {"params": {KEY: {"value", "sd"}}, "residual", "warnings"}')
    p.set_defaults(func=cmd_calibrate)


def cmd_calibrate(args) -> int:
    from electrolocation.estimator.image_scene import check_image_for_scene
    from electrolocation.lab.calibration import calibrate, calibrated_text, parse_free
    from electrolocation.lab.outputs import check_output_file, save_or_rescue
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.images import load_image
    scene = load_scene(args.scene)
    free = parse_free(args.free)
    if args.out:
        check_output_file("--out", args.out)
    image = load_image(args.image)
    if image.scene_text:          # the same object and electrodes, whatever the values to be fitted
        from electrolocation.models.scene import parse_scene
        theirs = parse_scene(image.scene_text, source=f"{args.image} (its scene)")
        if theirs.task != scene.task or len(theirs.objects) != len(scene.objects) or \
                theirs.objects[0].shape != scene.objects[0].shape:
            check_image_for_scene(image, scene, source=f"--image {args.image}")
    cal = calibrate(scene, image, free=free)
    code = 0
    if args.json:
        print(json_text(cal.to_json()))
    else:
        print(f"{scene.name} fitted to {args.image}: residual {cal.residual:.2f} (was {cal.start_residual:.2f} "
              f"with the scene as given; 1 means explained down to the noise)")
        for key, p in cal.params.items():
            sd = "?" if p["sd"] is None else f"{p['sd']:.3g}"
            print(f"  {key:40s} {p['value']:12.6g} +/- {sd}")
        for w in cal.warnings:
            print(f"  warning: {w}")
    if args.out:
        text = calibrated_text(scene, cal, image_path=str(args.image))
        where, ok = save_or_rescue(lambda path: path.write_text(text, encoding="utf-8"), args.out, "the fitted scene")
        if not args.json:
            print(f"wrote {where}")
        code = 0 if ok else 1
    return code
