"""CLI commands of the estimator: ``locate``, ``demo``, ``table1``, ``table2``."""

from __future__ import annotations

import json
import sys
from pathlib import Path


from electrolocation.lab.cli import add_backend_argument, add_recording_arguments, parse_xy_mm
from electrolocation.estimator.controllers import CONTROLLERS


def add_commands(sub) -> None:
    p = sub.add_parser("locate", help="localise the target (or the map origin) with the particle filter")
    p.add_argument("scene", metavar="SCENE", help="built-in scene name or path to a TOML file")
    p.add_argument("--controller", choices=CONTROLLERS, default="min-variance",
                   help="how the next move is chosen (default: min-variance, the paper's)")
    p.add_argument("--method", choices=("fast", "exact"), default="fast",
                   help="min-variance voting method (default: fast)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random stream (default 0)")
    p.add_argument("--start", type=parse_xy_mm, metavar="X_MM,Y_MM",
                   help="carriage start [mm] (default: drawn uniformly in the start box)")
    p.add_argument("--image", default="model", metavar="model|record|FILE.npz",
                   help="electric image: 'model' (field solver, the paper's future-work option; default), "
                        "'record' (survey the grid with this backend first), or an npz from 'electrolocate image'")
    p.add_argument("--particles", type=int, default=2500, help="particles M (default 2500)")
    p.add_argument("--readings", type=int, default=1, help="readings per step (default 1)")
    p.add_argument("--resampler", choices=("multinomial", "systematic"), default="multinomial",
                   help="(default: multinomial)")
    p.add_argument("--paper-filter", action="store_true",
                   help="the paper's plain update (no kernel smoothing, tempering or depletion guard)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--png", metavar="FILE", help="Fig. 6-style snapshot sequence")
    add_backend_argument(p, default="twin")
    add_recording_arguments(p)
    p.set_defaults(func=cmd_locate)

    p = sub.add_parser("demo", help="full localisation on the default scene, with its pictures")
    p.add_argument("--out", default="electrolocate-demo", metavar="DIR",
                   help="where the pictures and result.json go (default: electrolocate-demo)")
    p.add_argument("--seed", type=int, default=0, help="(default 0)")
    p.add_argument("--controller", choices=CONTROLLERS, default="min-variance", help="(default: min-variance)")
    p.add_argument("--image", default="record", metavar="model|record|FILE.npz",
                   help="electric image (default: record it with the backend first)")
    add_backend_argument(p, default="twin")
    add_recording_arguments(p)
    p.set_defaults(func=cmd_demo)

    for name, helptext in (("table1", "Table I: the eight target conditions, both controllers"),
                           ("table2", "Table II: global localisation in the six-cylinder map")):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--trials", type=int, default=50, help="start positions per condition (default 50)")
        p.add_argument("--out", default=f"{name}-out", metavar="DIR",
                       help=f"output folder: tables, trials.jsonl, figures, images, recordings (default: {name}-out)")
        p.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
        p.add_argument("--scheduler", metavar="tcp://HOST:PORT|local:N",
                       help="run trials on a Dask cluster (local:N starts a LocalCluster of N workers)")
        p.add_argument("--rrd-dir", metavar="DIR", help="write a rerun recording of every trial into DIR")
        p.add_argument("--controllers", default="random-walk,min-variance", metavar="A,B",
                       help="controllers to compare (default: the paper's two; also expected-variance)")
        p.add_argument("--resume", action="store_true", help="skip trials already in DIR/trials.jsonl")
        p.add_argument("--seed", type=int, default=0, help="(default 0)")
        p.add_argument("--method", choices=("fast", "exact"), default="fast", help="(default: fast)")
        p.add_argument("--particles", type=int, default=2500, help="particles M (default 2500)")
        p.add_argument("--conditions", metavar="A,B", help="only these scenes (default: the paper's)")
        p.add_argument("--paper-filter", action="store_true",
                       help="the paper's plain update (no kernel smoothing, tempering or depletion guard)")
        p.add_argument("--no-progress", action="store_true")
        add_backend_argument(p, default="twin")
        add_recording_arguments(p)
        p.set_defaults(func=cmd_table, table=name)

    p = sub.add_parser("sweep", help="a grid of scene parameters x controllers x particle counts x seeds")
    p.add_argument("sweep_file", metavar="SWEEP.toml")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT|local:N",
                   help="run trials on a Dask cluster (local:N starts a LocalCluster of N workers)")
    p.add_argument("--resume", action="store_true", help="skip trials already in DIR/trials.jsonl")
    p.add_argument("--backend", choices=None, default=None, help="override the sweep file's backend")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_sweep)


def _recorder(args, scene, *, suffix=None):
    """The rerun recorder asked for with --rrd/--spawn/--connect (a no-op recorder if none)."""
    from electrolocation.lab.recording import recorder_from_args
    return recorder_from_args(args, scene, suffix=suffix)


def _image(spec: str, scene, backend_name: str, rng, *, quiet=False, rig=None):
    from electrolocation.lab.experiments import survey
    from electrolocation.twin.images import model_image, load_image
    if spec == "model":
        return model_image(scene)
    if spec == "record":
        return survey(backend_name, scene, rng, rig=rig, progress=not quiet and sys.stderr.isatty())
    img = load_image(spec)
    if img.scene_text:
        from electrolocation.models.scene import parse_scene
        try:
            name = parse_scene(img.scene_text, source=spec).name
        except ValueError:
            name = None
        if name is not None and name != scene.name:
            print(f"electrolocate: warning: {spec} was recorded for scene {name!r}, not {scene.name!r}",
                  file=sys.stderr)
    return img


def _check_start(start, scene, rig_path=None) -> None:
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


def run_locate(args, scene, *, history=None):
    from electrolocation.estimator.controllers import make_controller
    from electrolocation.lab.experiments import build_backend, streams
    from electrolocation.estimator.loop import LocaliseAborted, LoopConfig, localise
    n_particles = getattr(args, "particles", 2500)
    if n_particles < 10 or getattr(args, "readings", 1) < 1:
        from electrolocation.estimator.backend import UsageError
        raise UsageError(f"need --particles >= 10 and --readings >= 1, got {n_particles} and "
                         f"{getattr(args, 'readings', 1)}")
    image_rng, backend_rng, rng = streams(args.seed)
    rig = getattr(args, "rig", None)
    start = args.start if getattr(args, "start", None) is not None else scene.start_box.sample(rng, 1)[0]
    if getattr(args, "start", None) is not None:
        _check_start(start, scene, rig if args.backend == "rig" else None)
    image = _image(args.image, scene, args.backend, image_rng, quiet=getattr(args, "json", False), rig=rig)
    from electrolocation.estimator.recorder import TeeRecorder
    rec = TeeRecorder(history, _recorder(args, scene))
    backend = None
    try:                 # the recording is closed (and its file completed) however this ends
        backend = build_backend(args.backend, scene, backend_rng, start_xy_m=start, rig=rig)
        backend.move_to(start)
        cfg = LoopConfig(n_particles=getattr(args, "particles", 2500), n_readings=getattr(args, "readings", 1),
                         resampler=getattr(args, "resampler", "multinomial"),
                         paper_filter=bool(getattr(args, "paper_filter", False)))
        try:
            res = localise(backend, image, scene.prior_box,
                           make_controller(args.controller, method=getattr(args, "method", "fast")), rng,
                           config=cfg, truth_xy_m=scene.truth_xy_m, recorder=rec, scene=scene)
        except LocaliseAborted as exc:  # keep what was done: the caller reports it and exits non-zero
            res = exc.partial
    finally:
        if backend is not None:
            backend.close()
        rec.close()
    out = res.to_json()
    out.update(controller=args.controller, scene=scene.name, seed=args.seed, backend=args.backend,
               start_mm=[float(v) * 1e3 for v in start], truth_mm=[float(v) * 1e3 for v in scene.truth_xy_m])
    return res, out, image


def cmd_locate(args) -> int:
    from electrolocation.lab.experiments import BackendUnavailable
    from electrolocation.estimator.recorder import HistoryRecorder
    from electrolocation.models.scene import load_scene
    scene = load_scene(args.scene)
    hist = HistoryRecorder() if args.png else None
    try:
        res, out, image = run_locate(args, scene, history=hist)
    except BackendUnavailable as exc:
        print(f"electrolocate: {exc}", file=sys.stderr)
        return 2
    if args.png and hist.beliefs:
        from electrolocation.lab.figures_loc import plot_sequence
        plot_sequence(hist, image, scene, args.png, truth_xy_m=scene.truth_xy_m,
                      title=f"{scene.name}, {args.controller}")
    if args.json:
        print(json.dumps(out))
    else:
        verdict = "SUCCESS" if res.success else "FAILURE"
        print(f"{scene.name} / {args.controller} / backend {args.backend}: {verdict} after {res.steps} steps, "
              f"estimate ({out['estimate_mm'][0]:.1f}, {out['estimate_mm'][1]:.1f}) mm, "
              f"error {out['error_mm']:.1f} mm, spread {out['spread_mm']:.1f} mm, "
              f"moving {res.move_time_s:.1f} s, measuring {res.measure_time_s:.1f} s "
              f"({'wall time' if args.backend == 'rig' else 'simulated'})")
        if args.png and hist.beliefs:
            print(f"wrote {args.png}")
    if out.get("aborted"):
        print(f"electrolocate locate: the run stopped after {res.steps} step(s): {out['aborted']}; "
              f"the result up to there is above", file=sys.stderr)
        return 1
    return 0


def cmd_demo(args) -> int:
    import argparse

    from electrolocation.lab.experiments import BackendUnavailable
    from electrolocation.lab.figures import save_image_png
    from electrolocation.lab.figures_loc import plot_sequence
    from electrolocation.estimator.recorder import HistoryRecorder
    from electrolocation.models.scene import DEFAULT_SCENE, load_scene
    scene = load_scene(DEFAULT_SCENE)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    hist = HistoryRecorder()
    ns = argparse.Namespace(**vars(args))
    ns.start, ns.json, ns.method = None, False, "fast"
    try:
        res, out, image = run_locate(ns, scene, history=hist)
    except BackendUnavailable as exc:
        print(f"electrolocate: {exc}", file=sys.stderr)
        return 2
    img_png = save_image_png(image, scene, out_dir / "image.png", title=f"electric image, {scene.name}")
    seq_png = plot_sequence(hist, image, scene, out_dir / "localisation.png", truth_xy_m=scene.truth_xy_m,
                            title=f"{scene.name}, {args.controller}, backend {args.backend}")
    (out_dir / "result.json").write_text(json.dumps(out, indent=1), encoding="utf-8")
    verdict = "SUCCESS" if res.success else "FAILURE"
    print(f"{scene.name}: {verdict} in {res.steps} steps, error {out['error_mm']:.1f} mm "
          f"(start {out['start_mm'][0]:.0f}, {out['start_mm'][1]:.0f} mm)")
    print(f"wrote {img_png} (electric image), {seq_png} (Fig. 6-style sequence), {out_dir / 'result.json'}")
    return 0


def cmd_table(args) -> int:
    from electrolocation.lab.experiments import TABLE1_CONDITIONS, TABLE2_CONDITIONS, BackendUnavailable, TableError, run_table
    conds = TABLE1_CONDITIONS if args.table == "table1" else TABLE2_CONDITIONS
    if args.conditions:
        conds = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
    from electrolocation.lab.executors import ExecutorSpec
    try:
        ex_spec = ExecutorSpec(workers=args.workers, scheduler=args.scheduler)
    except ValueError as exc:
        print(f"electrolocate {args.table}: {exc}", file=sys.stderr)
        return 2
    if args.trials < 1 or args.particles < 10:
        print(f"electrolocate {args.table}: need --trials >= 1 and --particles >= 10, "
              f"got {args.trials} and {args.particles}", file=sys.stderr)
        return 2
    connect = args.connect
    if args.spawn:
        from electrolocation.lab.recording import VIEWER_PORT, _spawn_viewer
        connect = _spawn_viewer(VIEWER_PORT) or connect
    try:
        ctrls = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
        bad = [c for c in ctrls if c not in CONTROLLERS]
        if bad or not ctrls:
            print(f"electrolocate {args.table}: unknown controller(s) {bad}; choose from {', '.join(CONTROLLERS)}",
                  file=sys.stderr)
            return 2
        res = run_table(conds, args.out, table=args.table, trials=args.trials, executor_spec=ex_spec,
                        controllers=ctrls,
                        resume=args.resume, backend=args.backend, seed=args.seed, method=args.method,
                        n_particles=args.particles, progress=not args.no_progress,
                        paper_filter=args.paper_filter, rrd_dir=args.rrd_dir, first_rrd=args.rrd,
                        rrd_connect=connect, rig=args.rig)
    except (BackendUnavailable, TableError) as exc:
        print(f"electrolocate: {exc}", file=sys.stderr)
        return 2
    print(res["paths"]["md"].read_text(encoding="utf-8"))
    if res["failures"]:
        print(f"electrolocate {args.table}: {len(res['failures'])} trial(s) failed to run; "
              f"see {Path(args.out) / 'failed.jsonl'}", file=sys.stderr)
    for k, v in res["paths"].items():
        print(f"wrote {v}")
    if res["recording_errors"]:
        print(f"electrolocate {args.table}: {len(res['recording_errors'])} recording(s) not complete: "
              f"{res['recording_errors'][0]}", file=sys.stderr)
        return 1
    return 0


def cmd_sweep(args) -> int:
    from dataclasses import replace

    from electrolocation.lab.cli import BACKENDS
    from electrolocation.lab.executors import ExecutorSpec
    from electrolocation.lab.sweep import run_sweep
    from electrolocation.lab.sweep_spec import load_sweep
    sweep = load_sweep(args.sweep_file)
    if args.backend:
        sweep = replace(sweep, backend=args.backend)
    if sweep.backend not in BACKENDS:
        print(f"electrolocate sweep: unknown backend {sweep.backend!r}; choose from {', '.join(BACKENDS)}",
              file=sys.stderr)
        return 2
    try:
        ex_spec = ExecutorSpec(workers=args.workers, scheduler=args.scheduler)
    except ValueError as exc:
        print(f"electrolocate sweep: {exc}", file=sys.stderr)
        return 2
    from electrolocation.lab.experiments import BackendUnavailable, TableError
    try:
        res = run_sweep(sweep, args.out, executor_spec=ex_spec, resume=args.resume, progress=not args.no_progress)
    except (BackendUnavailable, TableError) as exc:
        print(f"electrolocate sweep: {exc}", file=sys.stderr)
        return 2
    print(res["paths"]["md"].read_text(encoding="utf-8"))
    for v in res["paths"].values():
        print(f"wrote {v}")
    if res["failures"]:
        print(f"electrolocate sweep: {len(res['failures'])} trial(s) failed to run; see "
              f"{Path(args.out) / 'failed.jsonl'}", file=sys.stderr)
    return 0
