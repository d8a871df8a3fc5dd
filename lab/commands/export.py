"""``export``: a scene's MuJoCo model, with its field sensor as an engine plugin, as a folder that
MuJoCo's own viewer opens (:mod:`electrolocation.twin.export`)."""

from __future__ import annotations

import sys

from electrolocation.lab.args import parse_xy_mm


def add_commands(sub) -> None:
    p = sub.add_parser("export", help="write a scene's MJCF, its plugin library and a viewer launcher to a folder")
    p.add_argument("scene", metavar="SCENE", help="built-in scene name or path to a TOML file")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="the folder to write (created); one that already holds an export is refused without --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier export's files in --out")
    p.add_argument("--at", type=parse_xy_mm, default=None, metavar="X_MM,Y_MM",
                   help="the carriage's home position [mm] in the exported model (default: the tank centre)")
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    from pathlib import Path

    from electrolocation.estimator.backend import UsageError
    from electrolocation.models.scene import load_scene
    from electrolocation.twin import export

    from electrolocation.lab.outputs import check_output_dir

    scene = load_scene(args.scene)
    # a folder that holds an earlier export (its README.txt or view.py) is refused, as every command
    # refuses one holding its results; an unwritable one is said in one line before any work
    out = check_output_dir("--out", args.out, holds=("README.txt", "view.py", f"{scene.name}.xml"),
                           what="an export", overwrite=args.overwrite)
    if args.at is not None:
        ws = scene.workspace
        if not (ws.x_min_m <= args.at[0] <= ws.x_max_m and ws.y_min_m <= args.at[1] <= ws.y_max_m):
            raise UsageError(f"--at {args.at[0]*1e3:g},{args.at[1]*1e3:g}: outside the scene's workspace "
                             f"x [{ws.x_min_m*1e3:g}, {ws.x_max_m*1e3:g}] mm, y [{ws.y_min_m*1e3:g}, {ws.y_max_m*1e3:g}] mm")
    try:
        paths = export.export_scene(scene, out, start_xy_m=args.at)
    except RuntimeError as exc:
        print(f"electrolocate export: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {paths['xml']}")
    print(f"plugin library {paths['library']} (built at {paths['library_source']})")
    print(f"open it: python {paths['view']}   (see {out / 'README.txt'})")
    return 0
