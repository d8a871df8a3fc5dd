"""``locate`` and ``demo``: one localisation, with its pictures."""

from __future__ import annotations

import sys

import numpy as np

from electrolocation.lab.args import (add_backend_argument, add_ideal_argument, add_recording_arguments, check_common,
                                      int_at_least, parse_xy_mm, scene_from_args)
from electrolocation.lab.outputs import json_text
from electrolocation.lab.profiles import add_config_arguments, describe_profiles, settings_from_args
from electrolocation.lab.stats import RULE_OF_SETTINGS, counted

IMAGE_HELP = ("electric image: 'model' (the field solver's, the paper's future-work option), 'record' "
              "(survey the grid with this backend first), or an npz from 'electrolocate image' (it must have "
              "been made for this scene's setup; with gain_factors, one npz per gain, comma-separated)")

VERDICT_EXIT = (" A FAILURE is a result, not a failed run: the exit status is 0 whatever the verdict (1 only "
                "if the run itself failed, e.g. a device); a script tests \"success\" in --json (demo: "
                "result.json).")


# the stop rule in force is the settings' (each profile's below), not the paper's alone
STOPS_BY_RULE = RULE_OF_SETTINGS


def add_commands(sub) -> None:
    p = sub.add_parser("locate", help="localise the target (or the map origin) with the particle filter",
                       description="One localisation (paper section IV): sense, update the belief, move, until "
                                   "the profile's stop rule holds (" + describe_profiles() + "). "
                                   + STOPS_BY_RULE + VERDICT_EXIT)
    p.add_argument("scene", metavar="SCENE", help="built-in scene name or path to a TOML file")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="seed of every random stream (default 0)")
    p.add_argument("--start", type=parse_xy_mm, metavar="X_MM,Y_MM",
                   help="carriage start [mm], e.g. --start -20,15 (default: drawn uniformly in the start box)")
    p.add_argument("--image", default="model", metavar="model|record|FILE.npz", help=IMAGE_HELP + " (default: model)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--png", metavar="FILE", help="Fig. 6-style snapshot sequence")
    add_config_arguments(p)
    add_backend_argument(p, default="twin")
    add_ideal_argument(p)
    add_recording_arguments(p)
    p.set_defaults(func=cmd_locate, command_name="locate")

    p = sub.add_parser("demo", help="full localisation on the default scene, with its pictures",
                       description="Record the default scene's electric image, localise the sphere, and write "
                                   "image.png, localisation.png and result.json. " + STOPS_BY_RULE + VERDICT_EXIT)
    p.add_argument("--out", default="electrolocate-demo", metavar="DIR",
                   help="where the pictures and result.json go (default: electrolocate-demo); a folder that "
                        "already holds a demo's result.json or pictures is refused without --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier demo's files in --out")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="(default 0)")
    # info-gain, not the paper profile's min-variance: min-variance voting drives the carriage to the
    # workspace's edge and stays there on some starts (12 of 150 Table I starts of this scene ran out of
    # steps so; of the demo's first 6 seeds, seed 2 stops 17.4 mm off). Not the exact field's doing: particles no candidate
    # move can see still vote, for the move that prunes the cloud's edge, outward (docs/physics.md,
    # bench/minvar_corner.py); info-gain found the sphere on all 6 in 3-6 steps
    demo_controller = ("(default: info-gain, over the profile's; --controller min-variance for the paper's, which "
                       "gets stuck at the workspace's edge on some starts, docs/physics.md)")
    p.add_argument("--image", default="record", metavar="model|record|FILE.npz",
                   help=IMAGE_HELP + " (default: record)")
    add_config_arguments(p, controller_help=demo_controller)
    add_backend_argument(p, default="twin")
    add_ideal_argument(p)
    add_recording_arguments(p)
    p.set_defaults(func=cmd_demo)


def load_image_for(spec: str, scene, backend_name: str, rng, *, quiet=False, rig=None, gains=(1.0,)):
    """The image ``--image`` names, for ``scene``: made by the field model, recorded with the
    backend, or read from a file (which must have been made for this scene's setup). With more
    than one gain factor, a GainImages: one image per gain (modelled, recorded at each gain, or
    one file per gain)."""
    from electrolocation.lab.backends import survey
    from electrolocation.twin.images import model_gain_images, model_image, scene_at_gain
    if len(gains) > 1:
        from electrolocation.estimator.image import GainImages
        absolute = tuple(scene.amplifier.gain * f for f in gains)
        if spec == "model":
            return model_gain_images(scene, absolute)
        if spec == "record":
            return GainImages(absolute, tuple(
                survey(backend_name, scene_at_gain(scene, g), rng, rig=rig, gain=g,
                       progress=not quiet and sys.stderr.isatty()) for g in absolute))
        return read_gain_images_for(spec, scene, gains)
    if spec == "model":
        return model_image(scene)
    if spec == "record":
        return survey(backend_name, scene, rng, rig=rig, progress=not quiet and sys.stderr.isatty())
    return read_image_for(spec, scene)


def read_gain_images_for(spec: str, scene, gains):
    """``--image A.npz,B.npz`` with ``--gains``: one file per gain, each matched to its gain by the
    scene it was made for."""
    from electrolocation.estimator.image import GainImages, ImageError
    from electrolocation.estimator.image_scene import check_image_for_scene
    from electrolocation.models.scene import SceneError, parse_scene
    from electrolocation.twin.images import load_image, scene_at_gain
    absolute = [scene.amplifier.gain * f for f in gains]
    found = {}
    for path in (p.strip() for p in spec.split(",") if p.strip()):
        img = load_image(path)
        try:
            g = parse_scene(img.scene_text, source=f"{path} (its scene)").amplifier.gain if img.scene_text else None
        except SceneError as exc:
            raise ImageError(f"--image {path}: its scene cannot be read ({exc})") from None
        match = [a for a in absolute if g is not None and abs(a - g) <= 1e-9 * a]
        if not match:
            raise ImageError(f"--image {path}: made at gain {g if g is None else f'{g:g}'}, not at one of the "
                             f"--gains ({', '.join(f'{a:g}' for a in absolute)})")
        for warning in check_image_for_scene(img, scene_at_gain(scene, match[0]), source=f"--image {path}"):
            print(f"electrolocate: warning: --image {path}: {warning}", file=sys.stderr)
        found[match[0]] = img
    missing = [a for a in absolute if a not in found]
    if missing:
        raise ImageError(f"--image: no electric image for gain {', '.join(f'{a:g}' for a in missing)}; with --gains "
                         f"give one npz per gain, comma-separated (or --image model|record)")
    return GainImages(tuple(absolute), tuple(found[a] for a in absolute))


def read_image_for(path: str, scene):
    """An image file for ``scene``: an error if it was made for another setup, a warning if only
    its name or noise settings differ."""
    from electrolocation.estimator.image_scene import check_image_for_scene
    from electrolocation.twin.images import load_image
    img = load_image(path)
    for warning in check_image_for_scene(img, scene, source=f"--image {path}"):
        print(f"electrolocate: warning: --image {path}: {warning}", file=sys.stderr)
    return img


def check_start(start, scene, rig_path=None) -> None:
    """--start inside the scene's workspace (and a rig's), before any image survey or move."""
    from electrolocation.estimator.backend import WorkspaceError
    boxes = [(f"the workspace of scene {scene.name!r}", scene.workspace)]
    if rig_path:
        from electrolocation.hardware.config import load_rig_config
        cfg = load_rig_config(rig_path)
        boxes.append((f"the [workspace] of {cfg.source}", cfg.limits))
    for what, ws in boxes:
        if not bool(ws.contains(list(map(float, start)))):
            raise WorkspaceError(f"--start {start[0] * 1e3:g},{start[1] * 1e3:g}: the carriage start is outside "
                                 f"{what}, x [{ws.x_min_m * 1e3:g}, {ws.x_max_m * 1e3:g}] mm, "
                                 f"y [{ws.y_min_m * 1e3:g}, {ws.y_max_m * 1e3:g}] mm; nothing was moved")


def check_clutter(args, scene, config) -> None:
    """``clutter`` against the scene and --image, before any work (its combinations with other
    settings are the config's own checks)."""
    from electrolocation.estimator.backend import UsageError
    mode = config.clutter
    if mode == "none":
        return
    if scene.task != "target":
        raise UsageError(f"clutter {mode}: scene {scene.name!r} is a map (task 'map'): every object is part of "
                         f"the map, none is clutter")
    if mode == "known" and args.image != "model":
        raise UsageError(f"clutter known adds the stones' readings to the target's before the rails clip them, "
                         f"so it needs the model's image of the target (--image model), not {args.image!r}")
    if args.image == "record" and len(scene.objects) > 1:
        raise UsageError(f"clutter {mode} with --image record: a survey of scene {scene.name!r} would record the "
                         f"clutter too; use --image model, or an image of the target alone (--image FILE)")


def check_identify(args, scene, config) -> None:
    """A scene with ``[identify]`` (the target's size and material in the belief) against the
    settings and --image, before any work: the filter predicts with the model's images of every
    candidate, so the image is the model's; clutter and the compiled step do not combine with it
    yet (the height does: depth_sd_mm > 0 puts it in the property layers)."""
    from electrolocation.estimator.backend import UsageError
    if scene.identify is None:
        return
    where = f"{scene.source}: [identify]"
    if args.image != "model":
        raise UsageError(f"{where} the target is unknown, so its image is the field model's for every candidate; "
                         f"use --image model, not {args.image!r}")
    for bad, why in ((config.clutter != "none", f"clutter={config.clutter}"),
                     (config.compiled, "compiled=true"),
                     (scene.identify.yaw and config.depth_sd_mm > 0,
                      f"yaw = true and depth_sd_mm={config.depth_sd_mm:g} (the yaw with the target's height)")):
        if bad:
            raise UsageError(f"{where} does not combine with {why} yet; leave it off")


def check_image_step(args, scene, settings, image=None):
    """``image_step_mm``: a step the image can be refined to: ``image``'s own grid (an image file,
    or a GainImages of files), evenly spaced, no finer than the step, or without ``image`` the
    scene's image grid. The profile's value is left off, with a note, where it cannot apply; a
    value set by hand is refused there. Returns the settings in force."""
    from electrolocation.estimator.backend import UsageError
    from electrolocation.twin.images import image_step_problem, refine_problem
    command = args.command_name
    settings = settings.soften([scene], command)
    step = settings.config.image_step_mm
    if not step > 0:
        return settings
    if image is None:
        problems = [image_step_problem(step * 1e-3, scene.image_grid.step_m, source=f"the image of scene {scene.name!r}")]
    else:
        problems = [refine_problem(im, step * 1e-3, source=f"the image file {args.image}")
                    for im in getattr(image, "images", (image,))]
    problem = next((p for p in problems if p), None)
    if problem:
        if "image_step_mm" not in settings.given:
            return settings.without_image_step(command, problem)
        raise UsageError(f"image_step_mm: {problem}")
    return settings


def check_locate(args, scene, settings):
    """Everything ``locate``/``demo`` could refuse, before any work: the shared options, the
    settings against the scene, the start, the outputs, and an image file (read here, so it is
    read once). Returns (the settings in force, the image file's image or None)."""
    from electrolocation.lab.experiments import check_depth_scene
    check_common(args)
    settings = settings.soften([scene], args.command_name)
    config = settings.config
    check_clutter(args, scene, config)
    check_identify(args, scene, config)
    if config.depth_sd_mm > 0:
        check_depth_scene(scene)
    if args.image in ("model", "record") or config.clutter != "none":
        settings = check_image_step(args, scene, settings)   # an image file's own grid is checked once it is read
    if args.start is not None:
        check_start(args.start, scene, args.rig if args.backend == "rig" else None)
    if args.png:
        from electrolocation.lab.outputs import check_output_file
        check_output_file("--png", args.png)
    if args.image not in ("model", "record"):
        if config.clutter != "none":          # an image of the target alone
            from electrolocation.twin.images import target_alone
            return settings, read_image_for(args.image, target_alone(scene))
        gains = config.gain_factors
        image = read_gain_images_for(args.image, scene, gains) if len(gains) > 1 else read_image_for(args.image, scene)
        settings = check_image_step(args, scene, settings, image)    # a file's own grid, which may differ from the scene's
        return settings, image
    return settings, None


def run_locate(args, scene, config, *, history=None, image=None, profile: str = "paper"):
    """One localisation as ``locate`` runs it (:func:`electrolocation.lab.trial.run_trial`);
    returns (TrialResult, its JSON record, the image it started with)."""
    from electrolocation.estimator.recorder import TeeRecorder
    from electrolocation.lab.backends import streams
    from electrolocation.lab.recording import recorder_from_args
    from electrolocation.lab.trial import run_trial
    from electrolocation.twin.field import field_metadata
    image_rng = streams(args.seed)[0]
    rig = args.rig
    clutter = None
    if config.clutter != "none":
        from electrolocation.twin.images import clutter_setup
        image, clutter = clutter_setup(scene, config.clutter, image=image)
    elif image is None:
        image = load_image_for(args.image, scene, args.backend, image_rng, quiet=args.json,
                               rig=rig, gains=config.gain_factors)
    rec = TeeRecorder(history, recorder_from_args(args, scene))
    try:                 # the recording is closed (and its file completed) however this ends
        trial = run_trial(scene, image, config, args.start, args.seed, args.backend, rig=rig,
                          clutter=clutter, recorder=rec, keep_partial=True)
    finally:
        rec.close()
    res = trial.result
    out = res.to_json()
    out.update(controller=config.controller, scene=scene.name, seed=args.seed, backend=args.backend,
               clutter=None if config.clutter == "none" else config.clutter,
               start_mm=[float(v) * 1e3 for v in trial.start_m], truth_mm=[float(v) * 1e3 for v in trial.truth_m])
    out.update(profile=profile, stop_rule=config.stop_rule, stop_mm=config.stop_spread_m * 1e3, jitter=config.jitter,
               gain_factors=list(config.gain_factors))
    if config.image_step_mm > 0:
        out["image_step_mm"] = config.image_step_mm
    out["field"] = field_metadata(scene)
    if trial.draw is not None:
        out["imperfections"] = trial.draw      # this run's draw of the scene's imperfections (any backend)
    return res, out, first_image(trial.image)


def first_image(image):
    """The image a run starts with (the scene's gain), for the figures."""
    from electrolocation.estimator.image import GainImages
    return image.images[0] if isinstance(image, GainImages) else image


def cmd_locate(args) -> int:
    from electrolocation.estimator.recorder import HistoryRecorder
    scene = scene_from_args(args)
    settings, image = check_locate(args, scene, settings_from_args(args))
    config = settings.config
    if config.clutter == "none" and scene.task == "target" and len(scene.objects) > 1 and not args.json:
        print(f"electrolocate locate: note: scene {scene.name!r} has {len(scene.objects) - 1} object(s) besides the "
              f"target, built into the model image where they lie around the true target; --set "
              f"clutter=known|unknown|ignore treats them as clutter", file=sys.stderr)
    hist = HistoryRecorder() if args.png else None
    res, out, image = run_locate(args, scene, config, history=hist, image=image, profile=settings.profile)
    code = 0
    if args.png and hist.beliefs:
        from electrolocation.lab.figures_loc import plot_sequence
        from electrolocation.lab.outputs import save_or_rescue
        title = f"{scene.name}, {config.controller}"
        truth = np.array(out["truth_mm"]) * 1e-3
        where, ok = save_or_rescue(lambda p: plot_sequence(hist, image, scene, p, truth_xy_m=truth,
                                                           title=title, gains=out.get("gains"),
                                                           gain_factors=out.get("gain_factors"),
                                                           identity=out.get("identity")),
                                   args.png, "the --png figure")
        code = 0 if ok else 1
    if args.json:
        print(json_text(out))
    else:
        verdict = "SUCCESS" if res.success else "FAILURE"
        print(f"{scene.name} / {config.controller} / backend {args.backend}: {verdict} after {counted(res.steps, 'step')}, "
              f"estimate ({out['estimate_mm'][0]:.1f}, {out['estimate_mm'][1]:.1f}) mm, "
              f"error {out['error_mm']:.1f} mm (Cramer-Rao bound {_mm(out.get('crb_mm'))}), "
              f"spread {out['spread_mm']:.1f} mm, "
              f"moving {res.move_time_s:.1f} s, measuring {res.measure_time_s:.1f} s "
              f"({'wall time' if args.backend == 'rig' else 'simulated'})")
        if args.png and hist.beliefs:
            print(f"wrote {where}")
    if out.get("aborted"):
        print(f"electrolocate locate: the run stopped after {res.steps} step(s): {out['aborted']}; "
              f"the result up to there is above", file=sys.stderr)
        return 1
    return code


def _mm(v, nd: int = 2) -> str:
    return "-" if v is None else f"{v:.{nd}f} mm"


DEMO_FILES = ("result.json", "image.png", "localisation.png")


def cmd_demo(args) -> int:
    from electrolocation.estimator.recorder import HistoryRecorder
    from electrolocation.lab.figures import save_image_png
    from electrolocation.lab.figures_loc import plot_sequence
    from electrolocation.lab.outputs import check_output_dir, save_or_rescue
    from electrolocation.models.scene import DEFAULT_SCENE, load_scene
    settings = settings_from_args(args, defaults={"controller": "info-gain"})
    scene = load_scene(DEFAULT_SCENE)
    if args.ideal:
        scene = scene.as_ideal()
    args.start, args.json, args.png, args.command_name = None, False, None, "demo"
    out_dir = check_output_dir("--out", args.out, holds=DEMO_FILES, what="a demo", overwrite=args.overwrite)
    settings, image = check_locate(args, scene, settings)
    config = settings.config
    hist = HistoryRecorder()
    res, out, image = run_locate(args, scene, config, history=hist, image=image, profile=settings.profile)
    step = config.image_step_mm
    written = [save_or_rescue(lambda p: save_image_png(image, scene, p, title=f"electric image, {scene.name}"
                                                                 + (f", refined to {step:g} mm" if step > 0 else "")),
                              out_dir / "image.png", "the electric image figure"),
               save_or_rescue(lambda p: plot_sequence(hist, image, scene, p, truth_xy_m=np.array(out["truth_mm"]) * 1e-3,
                                                      title=f"{scene.name}, {config.controller}, backend {args.backend}",
                                                      gains=out.get("gains"),
                                                      gain_factors=out.get("gain_factors")),
                              out_dir / "localisation.png", "the localisation figure"),
               save_or_rescue(lambda p: p.write_text(json_text(out, indent=1), encoding="utf-8"),
                              out_dir / "result.json", "result.json")]
    verdict = "SUCCESS" if res.success else "FAILURE"
    print(f"{scene.name}: {verdict} in {counted(res.steps, 'step')}, error {_mm(out['error_mm'], 1)} "
          f"(Cramer-Rao bound {_mm(out.get('crb_mm'))}), start ({out['start_mm'][0]:.0f}, {out['start_mm'][1]:.0f}) mm")
    print(f"wrote {written[0][0]} (electric image), {written[1][0]} (Fig. 6-style sequence), {written[2][0]}")
    return 0 if all(ok for _, ok in written) else 1
