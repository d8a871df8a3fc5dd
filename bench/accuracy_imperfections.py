"""Which imperfection costs the precise profile its accuracy: the profile on large Delrin and small
steel in fresh water with every imperfection off, all at their defaults, and each one alone at its
default (docs/estimator.md, "Which imperfection costs the accuracy").

Writes one scene file per variant (the built-in scene's text plus an ``[imperfections]`` table)
into ``OUT/scenes`` and runs ``bench/bench_accuracy.py`` on them as conditions, the precise profile
only; the summary lands in ``OUT/imperfections.md``.

    python bench/accuracy_imperfections.py --out acc-imperfections [--trials 10] [--seeds 0] [--workers 1]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from electrolocation.models.scene import IMPERFECTION_KEYS, Imperfections, load_scene

BASES = ("large-delrin-fresh", "small-steel-fresh")
# acts only through the temperature drift, so alone it changes nothing
SKIP = ("conductivity_temp_coeff_per_c",)


def variant_scenes(out: Path) -> list[Path]:
    default = Imperfections()
    keys = [k for k in IMPERFECTION_KEYS if k not in SKIP]
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for base in BASES:
        scene = load_scene(base)
        if "[imperfections]" in Path(scene.source).read_text(encoding="utf-8"):
            raise SystemExit(f"{base}: its scene file has its own [imperfections] table; edit this script")
        tables = {"none": "enabled = false\n", "all": ""}
        for key in keys:
            field, scale = IMPERFECTION_KEYS[key]
            lines = [f"{k} = 0" for k in keys if k != key] + [f"{key} = {getattr(default, field) / scale:.6g}"]
            tables[key] = "\n".join(lines) + "\n"
        for tag, table in tables.items():
            p = out / f"{base}--{tag}.toml"
            text = Path(scene.source).read_text(encoding="utf-8").replace(f'name = "{scene.name}"', f'name = "{scene.name}--{tag}"', 1)
            p.write_text(text + "\n[imperfections]\n" + table)
            load_scene(p)                       # it must load
            paths.append(p)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--resume", action="store_true")
    a = ap.parse_args()
    out = Path(a.out)
    scenes = variant_scenes(out / "scenes")
    md = out / "imperfections.md"
    if not md.exists():
        md.write_text("<!-- accuracy-study:begin -->\n<!-- accuracy-study:end -->\n")
    cmd = [sys.executable, str(Path(__file__).with_name("bench_accuracy.py")), "--out", str(out / "runs"),
           "--trials", str(a.trials), "--seeds", a.seeds, "--conditions", ",".join(map(str, scenes)),
           "--controllers", "info-gain", "--stop-rules", "unimodal", "--gain-switching", "on", "--no-paper",
           "--workers", str(a.workers), "--docs", str(md)] + (["--resume"] if a.resume else [])
    raise SystemExit(subprocess.call(cmd))


if __name__ == "__main__":
    main()
