"""``table1``, ``table2`` and ``sweep``: many trials, run by an executor, into an output folder."""

from __future__ import annotations

import sys
from pathlib import Path

from electrolocation.lab.args import (add_backend_argument, add_ideal_argument, add_recording_arguments, check_common,
                                      int_at_least)
from electrolocation.lab.profiles import add_config_arguments, settings_from_args
from electrolocation.lab.stats import RULE_OF_SETTINGS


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


# the stop rule in force is the settings' (each profile's below), not the paper's alone
STOPS_BY_RULE = RULE_OF_SETTINGS


def add_commands(sub) -> None:
    for name, helptext in (("table1", "Table I: the eight target conditions, both controllers"),
                           ("table2", "Table II: global localisation in the six-cylinder map")):
        p = sub.add_parser(name, help=helptext, description=helptext + ". " + STOPS_BY_RULE)
        p.add_argument("--trials", type=int_at_least(1), default=50,
                       help="start positions per condition (default 50)")
        _add_run_arguments(p, out_default=f"{name}-out")
        p.add_argument("--rrd-dir", metavar="DIR", help="write a rerun recording of every trial into DIR")
        p.add_argument("--seed", type=int_at_least(0), default=0, help="(default 0)")
        p.add_argument("--conditions", metavar="A,B",
                       help=f"only these scenes (default: the paper's), each a "
                            f"{'target' if name == 'table1' else 'map'} scene")
        add_config_arguments(p, several=True)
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
    from electrolocation.models.scene import load_scene
    settings = settings_from_args(args, several=True)
    conds = TABLE1_CONDITIONS if args.table == "table1" else TABLE2_CONDITIONS
    if args.conditions:
        conds = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
    if settings.config.depth_sd_mm > 0 or settings.config.image_step_mm > 0:
        try:
            scenes = [load_scene(c) for c in conds]
        except (ValueError, OSError):      # run_table names the bad condition
            scenes = []
        settings = settings.soften(scenes, args.table)    # a no-op unless a value is the profile's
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

    def connect():
        """The viewers the run streams to, started by run_table once its own checks passed (the
        folder, the conditions): a refused run spawns no viewer and serves no page."""
        urls = args.connect
        if args.spawn:
            from electrolocation.lab.recording import spawn_viewer
            urls = spawn_viewer() or urls
        if args.serve_web is not None:
            from electrolocation.lab.recording import viewer_urls
            urls = viewer_urls(args, urls)
        return urls

    res = run_table(conds, args.out, configs=settings.configs(), table=args.table, trials=args.trials,
                    executor_spec=ex_spec, resume=args.resume, overwrite=args.overwrite, backend=args.backend,
                    seed=args.seed, progress=not args.no_progress, rrd_dir=args.rrd_dir, first_rrd=args.rrd,
                    rrd_connect=connect, rig=args.rig, ideal=args.ideal, profile=settings.profile)
    print(res["paths"]["md"].read_text(encoding="utf-8"))
    for v in res["paths"].values():
        print(f"wrote {v}")
    earlier = [c for c in res["columns"] if c not in settings.controllers]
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
