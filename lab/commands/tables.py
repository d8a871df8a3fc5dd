"""``table1``, ``table2`` and ``sweep``: many trials, run by an executor, into an output folder."""

from __future__ import annotations

import sys
from pathlib import Path

from electrolocation.estimator.controllers import CONTROLLERS
from electrolocation.lab.args import (add_backend_argument, add_ideal_argument, add_recording_arguments, check_common,
                                      int_at_least)
from electrolocation.lab.profiles import add_profile_arguments, resolve_profile
from electrolocation.lab.stats import SUCCESS_RULE


def _add_run_arguments(p, *, out_required: bool = False, out_default: str | None = None) -> None:
    if out_required:
        p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    else:
        p.add_argument("--out", default=out_default, metavar="DIR",
                       help=f"output folder: tables, trials.jsonl, figures, images, recordings (default: {out_default})")
    p.add_argument("--workers", type=int_at_least(1), default=1, help="local worker processes (default 1)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT|local:N",
                   help="run trials on a Dask cluster (local:N starts a LocalCluster of N workers)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="carry on the run in DIR: skip the trials already in "
                                                         "DIR/trials.jsonl (a DIR without a run is refused)")
    g.add_argument("--overwrite", action="store_true", help="replace the trials already in DIR (without it, and "
                                                            "without --resume, a folder with trials is refused)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_commands(sub) -> None:
    for name, helptext in (("table1", "Table I: the eight target conditions, both controllers"),
                           ("table2", "Table II: global localisation in the six-cylinder map")):
        p = sub.add_parser(name, help=helptext, description=helptext + ". " + SUCCESS_RULE)
        p.add_argument("--trials", type=int_at_least(1), default=50,
                       help="start positions per condition (default 50)")
        _add_run_arguments(p, out_default=f"{name}-out")
        p.add_argument("--rrd-dir", metavar="DIR", help="write a rerun recording of every trial into DIR")
        p.add_argument("--controllers", default=None, metavar="A,B",
                       help=f"controllers to compare (default: the profile's; paper: random-walk,min-variance; "
                            f"any of {', '.join(CONTROLLERS)})")
        p.add_argument("--seed", type=int_at_least(0), default=0, help="(default 0)")
        p.add_argument("--method", choices=("fast", "exact"), default="fast", help="(default: fast)")
        p.add_argument("--particles", type=int_at_least(10), default=2500, help="particles M (default 2500)")
        p.add_argument("--conditions", metavar="A,B",
                       help=f"only these scenes (default: the paper's), each a "
                            f"{'target' if name == 'table1' else 'map'} scene")
        p.add_argument("--paper-filter", action="store_true",
                       help="the paper's plain update (no kernel smoothing, tempering or depletion guard)")
        add_profile_arguments(p, table=True)
        add_backend_argument(p, default="twin")
        add_ideal_argument(p)
        add_recording_arguments(p)
        p.set_defaults(func=cmd_table, table=name)

    p = sub.add_parser("sweep", help="a grid of scene parameters x controllers x particle counts x seeds")
    p.add_argument("sweep_file", metavar="SWEEP.toml")
    _add_run_arguments(p, out_required=True)
    p.add_argument("--backend", choices=("twin", "model", "rig"), default=None,
                   help="override the sweep file's backend")
    p.set_defaults(func=cmd_sweep)


def _executor(args):
    from electrolocation.estimator.backend import UsageError
    from electrolocation.lab.executors import ExecutorSpec
    try:
        return ExecutorSpec(workers=args.workers, scheduler=args.scheduler)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def cmd_table(args) -> int:
    from electrolocation.estimator.backend import UsageError
    from electrolocation.lab.experiments import TABLE1_CONDITIONS, TABLE2_CONDITIONS, run_table
    from electrolocation.lab.outputs import check_output_dir, check_resume
    resolve_profile(args, table=True)
    conds = TABLE1_CONDITIONS if args.table == "table1" else TABLE2_CONDITIONS
    if args.conditions:
        conds = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
    from electrolocation.lab.profiles import drop_profile_depth, drop_profile_image_step
    from electrolocation.models.scene import load_scene
    if ((getattr(args, "depth_sd_from_profile", False) and args.depth_sd > 0)
            or (getattr(args, "image_step_from_profile", False) and args.image_step > 0)):
        try:
            scenes = [load_scene(c) for c in conds]
        except (ValueError, OSError):      # run_table names the bad condition
            scenes = []
        drop_profile_depth(args, scenes, args.table)        # each a no-op unless its value is the profile's
        drop_profile_image_step(args, scenes, args.table)
    ctrls = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    bad = [c for c in ctrls if c not in CONTROLLERS]
    if bad or not ctrls:
        raise UsageError(f"--controllers: unknown controller(s) {bad}; choose from {', '.join(CONTROLLERS)}")
    ex_spec = _executor(args)
    check_common(args)
    check_output_dir("--out", args.out)
    if args.resume:
        check_resume(args.out)
    if args.rrd_dir:
        check_output_dir("--rrd-dir", args.rrd_dir)
    if args.serve_web is not None and args.rrd_dir:
        raise UsageError("--serve-web streams the first trial of each condition; with --rrd-dir every trial "
                         "goes to its file and none to a viewer: choose one")
    connect = args.connect
    if args.spawn:
        from electrolocation.lab.recording import spawn_viewer
        connect = spawn_viewer() or connect
    if args.serve_web is not None:
        from electrolocation.lab.recording import viewer_urls
        connect = viewer_urls(args, connect)
    res = run_table(conds, args.out, table=args.table, trials=args.trials, executor_spec=ex_spec,
                    controllers=ctrls, resume=args.resume, overwrite=args.overwrite, backend=args.backend,
                    seed=args.seed, method=args.method, n_particles=args.particles,
                    progress=not args.no_progress, paper_filter=args.paper_filter, rrd_dir=args.rrd_dir,
                    first_rrd=args.rrd, rrd_connect=connect, rig=args.rig, ideal=args.ideal, stop_rule=args.stop_rule,
                    stop_mm=args.stop_mm, jitter=args.jitter, gain_factors=args.gains, depth_sd_mm=args.depth_sd,
                    image_step_mm=args.image_step, profile=getattr(args, "profile", None) or "paper")
    print(res["paths"]["md"].read_text(encoding="utf-8"))
    for v in res["paths"].values():
        print(f"wrote {v}")
    earlier = [c for c in res["columns"] if c not in ctrls]
    if earlier:
        print(f"electrolocate {args.table}: note: the table also has the rows of {', '.join(earlier)}, whose "
              f"trials were already in {args.out} (the same starts)", file=sys.stderr)
    code = 0
    if res["failures"]:
        print(f"electrolocate {args.table}: {len(res['failures'])} trial(s) failed to run; "
              f"see {Path(args.out) / 'failed.jsonl'}", file=sys.stderr)
        code = 1
    if res["recording_errors"]:
        print(f"electrolocate {args.table}: {len(res['recording_errors'])} recording(s) not complete: "
              f"{res['recording_errors'][0]}", file=sys.stderr)
        code = 1
    return code


def cmd_sweep(args) -> int:
    from dataclasses import replace

    from electrolocation.lab.outputs import check_output_dir, check_resume
    from electrolocation.lab.sweep import run_sweep
    from electrolocation.lab.sweep_spec import load_sweep
    sweep = load_sweep(args.sweep_file)
    if args.backend:
        sweep = replace(sweep, backend=args.backend)
    ex_spec = _executor(args)
    check_output_dir("--out", args.out)
    if args.resume:
        check_resume(args.out)
    res = run_sweep(sweep, args.out, executor_spec=ex_spec, resume=args.resume, overwrite=args.overwrite,
                    progress=not args.no_progress)
    print(res["paths"]["md"].read_text(encoding="utf-8"))
    for v in res["paths"].values():
        print(f"wrote {v}")
    if res["failures"]:
        print(f"electrolocate sweep: {len(res['failures'])} trial(s) failed to run; see "
              f"{Path(args.out) / 'failed.jsonl'}", file=sys.stderr)
        return 1
    return 0
