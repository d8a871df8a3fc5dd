"""``locate`` and ``demo``: one localisation, with its pictures."""

from __future__ import annotations

import sys

import numpy as np

from electrolocation.estimator.controllers import CONTROLLERS
from electrolocation.lab.args import (add_backend_argument, add_ideal_argument, add_recording_arguments, check_common,
                                      int_at_least, parse_xy_mm, scene_from_args)
from electrolocation.lab.outputs import json_text
from electrolocation.lab.profiles import add_profile_arguments, resolve_profile
from electrolocation.lab.stats import SUCCESS_RULE, counted

IMAGE_HELP = ("electric image: 'model' (the field solver's, the paper's future-work option), 'record' "
              "(survey the grid with this backend first), or an npz from 'electrolocate image' (it must have "
              "been made for this scene's setup; with --gains, one npz per gain, comma-separated)")

VERDICT_EXIT = (" A FAILURE is a result, not a failed run: the exit status is 0 whatever the verdict (1 only "
                "if the run itself failed, e.g. a device); a script tests \"success\" in --json (demo: "
                "result.json).")


def add_commands(sub) -> None:
    p = sub.add_parser("locate", help="localise the target (or the map origin) with the particle filter",
                       description="One localisation (paper section IV): sense, update the belief, move, until "
                                   "sqrt(trace P) <= 10 mm or 35 steps. " + SUCCESS_RULE + VERDICT_EXIT)
    p.add_argument("scene", metavar="SCENE", help="built-in scene name or path to a TOML file")
    p.add_argument("--controller", choices=CONTROLLERS, default=None,
                   help="how the next move is chosen (default: the profile's; paper: min-variance)")
    p.add_argument("--method", choices=("fast", "exact"), default="fast",
                   help="min-variance, expected-variance and info-gain method (default: fast)")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="seed of every random stream (default 0)")
    p.add_argument("--start", type=parse_xy_mm, metavar="X_MM,Y_MM",
                   help="carriage start [mm], e.g. --start -20,15 (default: drawn uniformly in the start box)")
    p.add_argument("--image", default="model", metavar="model|record|FILE.npz", help=IMAGE_HELP + " (default: model)")
    p.add_argument("--particles", type=int_at_least(10), default=2500, help="particles M (default 2500)")
    p.add_argument("--readings", type=int_at_least(1), default=1, help="readings per step (default 1)")
    p.add_argument("--resampler", choices=("multinomial", "systematic"), default="multinomial",
                   help="(default: multinomial)")
    p.add_argument("--paper-filter", action="store_true",
                   help="the paper's plain update (no kernel smoothing, tempering or depletion guard)")
    p.add_argument("--clutter", choices=("known", "unknown", "ignore"), default=None,
                   help="the scene's objects other than the target are clutter: 'known' (their map is given; the "
                        "filter predicts clutter plus target), 'unknown' (a Student-t likelihood robust to what the "
                        "target's image does not explain), 'ignore' (the target's image alone); docs/clutter.md. "
                        "Default: none (the model image is made of the whole scene around the true target)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--png", metavar="FILE", help="Fig. 6-style snapshot sequence")
    add_profile_arguments(p)
    add_backend_argument(p, default="twin")
    add_ideal_argument(p)
    add_recording_arguments(p)
    p.set_defaults(func=cmd_locate)

    p = sub.add_parser("demo", help="full localisation on the default scene, with its pictures",
                       description="Record the default scene's electric image, localise the sphere, and write "
                                   "image.png, localisation.png and result.json. " + SUCCESS_RULE + VERDICT_EXIT)
    p.add_argument("--out", default="electrolocate-demo", metavar="DIR",
                   help="where the pictures and result.json go (default: electrolocate-demo); a folder that "
                        "already holds a demo's result.json or pictures is refused without --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier demo's files in --out")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="(default 0)")
    # info-gain, not the paper profile's min-variance: on the exact field (the built-in scenes'
    # [field] model) min-variance voting drives the carriage into the workspace's corner and stays
    # there on 2 of the demo's first 6 seeds (0 and 2), as it did in 11 of 50 Table I starts for
    # this scene (docs/physics.md); info-gain found the sphere on all 6 in 3-6 steps
    p.add_argument("--controller", choices=CONTROLLERS, default="info-gain",
                   help="(default: info-gain; --controller min-variance for the paper's, which on the exact "
                        "field gets stuck at the workspace's edge on some starts, docs/physics.md)")
    p.add_argument("--image", default="record", metavar="model|record|FILE.npz",
                   help=IMAGE_HELP + " (default: record)")
    add_profile_arguments(p)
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
    from electrolocation.estimator.image import GainImages, ImageError, check_image_for_scene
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
    from electrolocation.estimator.image import check_image_for_scene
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


def check_clutter(args, scene) -> None:
    """--clutter against the scene and --image, before any work."""
    from electrolocation.estimator.backend import UsageError
    mode = getattr(args, "clutter", None)
    if mode is None:
        return
    if scene.task != "target":
        raise UsageError(f"--clutter {mode}: scene {scene.name!r} is a map (task 'map'): every object is part of "
                         f"the map, none is clutter")
    if len(getattr(args, "gains", None) or (1.0,)) > 1:
        raise UsageError(f"--clutter {mode} and gain switching (--gains with more than one gain, or --profile "
                         f"precise) do not combine yet: the clutter's readings are modelled at the scene's gain "
                         f"only; give --gains 1")
    if mode == "known" and args.image != "model":
        raise UsageError(f"--clutter known adds the stones' readings to the target's before the rails clip them, "
                         f"so it needs the model's image of the target (--image model), not {args.image!r}")
    if args.image == "record" and len(scene.objects) > 1:
        raise UsageError(f"--clutter {mode} --image record: a survey of scene {scene.name!r} would record the clutter "
                         f"too; use --image model, or an image of the target alone (--image FILE)")


def check_depth(args, scene):
    """``--depth-sd``: a target of finite height, and no clutter model beside it."""
    from electrolocation.estimator.backend import UsageError
    from electrolocation.lab.experiments import check_depth_scene
    from electrolocation.lab.profiles import drop_profile_depth
    drop_profile_depth(args, [scene], getattr(args, "command_name", "locate"))
    if not (getattr(args, "depth_sd", None) or 0.0) > 0:
        return
    check_depth_scene(scene)
    if getattr(args, "clutter", None) is not None:
        raise UsageError(f"--depth-sd and --clutter {args.clutter} do not combine yet: the clutter's model "
                         f"is built at the recorded height of the target only; give one of them "
                         f"(--depth-sd 0 turns the precise profile's off)")


def check_image_step(args, scene, image=None):
    """``--image-step``: no clutter model beside it (the clutter modes' images are of the target
    alone, which the scene's field model, the target among its clutter, does not describe), and a
    step the image can be refined to: ``image``'s own grid (an image file, or a GainImages of
    files), evenly spaced, no finer than the step, or without ``image`` the scene's image grid. The
    profile's value is left off, with a note, where it cannot apply; a value given by hand is
    refused there."""
    from electrolocation.estimator.backend import UsageError
    from electrolocation.lab.profiles import drop_profile_image_step, note_profile_image_step_off
    from electrolocation.twin.images import image_step_problem, refine_problem
    command = getattr(args, "command_name", "locate")
    drop_profile_image_step(args, [scene], command)
    step = getattr(args, "image_step", None) or 0.0
    if not step > 0:
        return
    if getattr(args, "clutter", None) is not None:
        raise UsageError(f"--image-step and --clutter {args.clutter} do not combine yet: the clutter modes use "
                         f"an image of the target alone, which the scene's field model does not describe; give "
                         f"one of them (--image-step 0 turns the precise profile's off)")
    if image is None:
        problems = [image_step_problem(step * 1e-3, scene.image_grid.step_m, source=f"the image of scene {scene.name!r}")]
    else:
        problems = [refine_problem(im, step * 1e-3, source=f"the image file {args.image}")
                    for im in getattr(image, "images", (image,))]
    problem = next((p for p in problems if p), None)
    if problem:
        if getattr(args, "image_step_from_profile", False):
            note_profile_image_step_off(args, command, problem)
            return
        raise UsageError(f"--image-step: {problem}")


def check_locate(args, scene):
    """Everything ``locate``/``demo`` could refuse, before any work: the shared options, the start,
    the outputs, and an image file (read here, returned, so it is read once)."""
    check_common(args)
    check_clutter(args, scene)
    check_depth(args, scene)
    if args.image in ("model", "record") or getattr(args, "clutter", None):
        check_image_step(args, scene)          # an image file's own grid is checked once it is read
    if getattr(args, "start", None) is not None:
        check_start(args.start, scene, args.rig if args.backend == "rig" else None)
    if getattr(args, "png", None):
        from electrolocation.lab.outputs import check_output_file
        check_output_file("--png", args.png)
    if args.image not in ("model", "record"):
        if getattr(args, "clutter", None):          # an image of the target alone
            from electrolocation.twin.images import target_alone
            return read_image_for(args.image, target_alone(scene))
        gains = getattr(args, "gains", None) or (1.0,)
        image = read_gain_images_for(args.image, scene, gains) if len(gains) > 1 else read_image_for(args.image, scene)
        check_image_step(args, scene, image)                # a file's own grid, which may differ from the scene's
        return image
    return None


def run_locate(args, scene, *, history=None, image=None):
    """One localisation as ``locate`` runs it; returns (TrialResult, its JSON record, the image)."""
    from electrolocation.estimator.controllers import make_controller
    from electrolocation.estimator.loop import LocaliseAborted, LoopConfig, localise
    from electrolocation.estimator.recorder import TeeRecorder
    from electrolocation.lab.backends import build_backend, rig_draw, streams, truth_of
    from electrolocation.lab.recording import recorder_from_args
    image_rng, backend_rng, rng = streams(args.seed)
    rig = getattr(args, "rig", None)
    start = args.start if getattr(args, "start", None) is not None else scene.start_box.sample(rng, 1)[0]
    gains = tuple(getattr(args, "gains", None) or (1.0,))
    mode, clutter = getattr(args, "clutter", None), None
    if mode is not None:
        from electrolocation.twin.images import clutter_setup
        image, clutter = clutter_setup(scene, mode, image=image)
    elif image is None:
        image = load_image_for(args.image, scene, args.backend, image_rng, quiet=getattr(args, "json", False),
                               rig=rig, gains=gains)
    image_step_mm = float(getattr(args, "image_step", None) or 0.0)
    if image_step_mm > 0:               # before the layers, which are built on the refined grid
        from electrolocation.twin.images import refined_all
        image = refined_all(image, image_step_mm * 1e-3, scene=scene)
    depth_sd_mm = float(getattr(args, "depth_sd", None) or 0.0)
    if depth_sd_mm > 0:
        from electrolocation.twin.images import with_depth_layers_all
        image = with_depth_layers_all(image, depth_sd_mm * 1e-3, scene=scene)
    rec = TeeRecorder(history, recorder_from_args(args, scene))
    backend = None
    try:                 # the recording is closed (and its file completed) however this ends
        backend = build_backend(args.backend, scene, backend_rng, start_xy_m=start, rig=rig)
        backend.move_to(start)
        truth = truth_of(backend, scene)
        cfg = LoopConfig(n_particles=getattr(args, "particles", 2500), n_readings=getattr(args, "readings", 1),
                         resampler=getattr(args, "resampler", "multinomial"),
                         paper_filter=bool(getattr(args, "paper_filter", False)),
                         stop_spread_m=float(getattr(args, "stop_mm", None) or 10.0) * 1e-3,
                         stop_rule=getattr(args, "stop_rule", None) or "trace",
                         jitter=getattr(args, "jitter", None) or "fixed", depth_sd_m=depth_sd_mm * 1e-3)
        try:
            res = localise(backend, image, scene.prior_box,
                           make_controller(args.controller, method=getattr(args, "method", "fast")), rng,
                           config=cfg, truth_xy_m=truth, recorder=rec, scene=scene, clutter=clutter)
        except LocaliseAborted as exc:  # keep what was done: the caller reports it and exits non-zero
            res = exc.partial
    finally:
        if backend is not None:
            backend.close()
        rec.close()
    out = res.to_json()
    out.update(controller=args.controller, scene=scene.name, seed=args.seed, backend=args.backend, clutter=mode,
               start_mm=[float(v) * 1e3 for v in start], truth_mm=[float(v) * 1e3 for v in truth])
    out.update(profile=getattr(args, "profile", None) or "paper", stop_rule=cfg.stop_rule,
               stop_mm=cfg.stop_spread_m * 1e3, jitter=cfg.jitter, gain_factors=list(gains))
    if image_step_mm > 0:
        out["image_step_mm"] = image_step_mm
    from electrolocation.twin.field import field_metadata
    out["field"] = field_metadata(scene)
    draw = rig_draw(backend)
    if draw is not None:
        out["imperfections"] = draw      # this run's draw of the scene's imperfections (any backend)
    return res, out, first_image(image)


def first_image(image):
    """The image a run starts with (the scene's gain), for the figures."""
    from electrolocation.estimator.image import GainImages
    return image.images[0] if isinstance(image, GainImages) else image


def cmd_locate(args) -> int:
    from electrolocation.estimator.recorder import HistoryRecorder
    resolve_profile(args)
    scene = scene_from_args(args)
    image = check_locate(args, scene)
    if args.clutter is None and scene.task == "target" and len(scene.objects) > 1 and not args.json:
        print(f"electrolocate locate: note: scene {scene.name!r} has {len(scene.objects) - 1} object(s) besides the "
              f"target, built into the model image where they lie around the true target; --clutter "
              f"known|unknown|ignore treats them as clutter", file=sys.stderr)
    hist = HistoryRecorder() if args.png else None
    res, out, image = run_locate(args, scene, history=hist, image=image)
    code = 0
    if args.png and hist.beliefs:
        from electrolocation.lab.figures_loc import plot_sequence
        from electrolocation.lab.outputs import save_or_rescue
        title = f"{scene.name}, {args.controller}"
        truth = np.array(out["truth_mm"]) * 1e-3
        where, ok = save_or_rescue(lambda p: plot_sequence(hist, image, scene, p, truth_xy_m=truth,
                                                           title=title, gains=out.get("gains"),
                                                           gain_factors=out.get("gain_factors")),
                                   args.png, "the --png figure")
        code = 0 if ok else 1
    if args.json:
        print(json_text(out))
    else:
        verdict = "SUCCESS" if res.success else "FAILURE"
        print(f"{scene.name} / {args.controller} / backend {args.backend}: {verdict} after {counted(res.steps, 'step')}, "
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
    import argparse

    from electrolocation.estimator.recorder import HistoryRecorder
    from electrolocation.lab.figures import save_image_png
    from electrolocation.lab.figures_loc import plot_sequence
    from electrolocation.lab.outputs import check_output_dir, save_or_rescue
    from electrolocation.models.scene import DEFAULT_SCENE, load_scene
    resolve_profile(args)
    scene = load_scene(DEFAULT_SCENE)
    if args.ideal:
        scene = scene.as_ideal()
    ns = argparse.Namespace(**vars(args))
    ns.start, ns.json, ns.method, ns.png, ns.command_name = None, False, "fast", None, "demo"
    out_dir = check_output_dir("--out", args.out, holds=DEMO_FILES, what="a demo", overwrite=args.overwrite)
    image = check_locate(ns, scene)
    hist = HistoryRecorder()
    res, out, image = run_locate(ns, scene, history=hist, image=image)
    written = [save_or_rescue(lambda p: save_image_png(image, scene, p, title=f"electric image, {scene.name}"
                                                                 + (f", refined to {ns.image_step:g} mm"
                                                                    if (ns.image_step or 0) > 0 else "")),
                              out_dir / "image.png", "the electric image figure"),
               save_or_rescue(lambda p: plot_sequence(hist, image, scene, p, truth_xy_m=np.array(out["truth_mm"]) * 1e-3,
                                                      title=f"{scene.name}, {args.controller}, backend {args.backend}",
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
