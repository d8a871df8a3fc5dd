"""The precise profile's accuracy on the exact twin in three pairings of twin and estimator image:

- ``exact``:  the exact twin, the estimator's image from the exact field model (`--image model`);
- ``dipole``: the exact twin, the image from Eq. 1 (`[field] image_model = "dipole"`,
  `--image model`): the model mismatch a real rig imposes on the paper's estimator;
- ``record``: the exact twin, an image recorded on it (the paper's protocol, V-C: 10 readings a
  point on the scene's grid, once per gain of the profile, then reused for every start, as a rig
  records once and localises many times).

    python bench/pairings.py --out /tmp/pairings [--conditions large-delrin-fresh] [--starts 20]
        [--seed 0] [--pairings exact,dipole,record] [--report-only]

Each trial is `electrolocate locate SCENE --profile precise --start X,Y --seed S --image ... --json`
run in this process; the starts are Table I's (`lab.experiments.starts_for`, seed --seed), the same
in every pairing, and trial i has seed 1000 + i in each. Trials go to OUT/trials.jsonl as they
finish (an interrupted run carries on where it stopped). Printed: per condition and pairing the
median error against the median Cramer-Rao bound (`crb_mm`, at the truth, from the trial's own
readings and the estimator's own image: for the Eq. 1 pairing the bound Eq. 1 believes in), the
median per-trial ratio, the same error against the exact pairing's bound from the same start, the
failures and the median steps.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from pathlib import Path

import numpy as np

from electrolocation.lab.cli import main as cli_main
from electrolocation.lab.experiments import stable_id, starts_for
from electrolocation.models.scene import load_scene

PAIRINGS = ("exact", "dipole", "record")


def prepare(cond: str, out: Path, seed: int) -> dict:
    """The scene path and the --image argument of each pairing for condition ``cond``."""
    from electrolocation.lab.backends import survey
    from electrolocation.lab.profiles import PROFILES
    from electrolocation.twin.images import scene_at_gain
    scene = load_scene(cond)
    plain = out / f"{cond}.toml"
    plain.write_text(scene.text, encoding="utf-8")
    mism = out / f"{cond}-image-dipole.toml"
    mism.write_text(scene.with_field("exact", "dipole").text, encoding="utf-8")
    recs = []
    for k, f in enumerate(PROFILES["precise"].gain_factors):
        p = out / f"{cond}-recorded-x{f:g}.npz"
        if not p.is_file():
            g = scene.amplifier.gain * f
            rng = np.random.default_rng(np.random.SeedSequence([seed, stable_id(cond), k, 0x1A6E]))
            survey("twin", scene_at_gain(scene, g), rng, gain=g).save(p)
        recs.append(str(p))
    return {"exact": (str(plain), "model"), "dipole": (str(mism), "model"), "record": (str(plain), ",".join(recs))}


def run_one(scene_path: str, image: str, start_m, seed: int) -> dict:
    argv = ["locate", scene_path, "--profile", "precise", "--start", f"{start_m[0] * 1e3:.6f},{start_m[1] * 1e3:.6f}",
            "--seed", str(seed), "--image", image, "--json", "--backend", "twin"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli_main(argv)
    if rc != 0:
        raise RuntimeError(f"locate {' '.join(argv)} exited {rc}")
    return json.loads(buf.getvalue().strip().splitlines()[-1])


def report(rows: list[dict]) -> None:
    print("| condition | pairing | trials | median error | median crb_mm | median error / crb | "
          "median error / the exact pairing's crb (same start) | failures | median steps |")
    print("|---|---|---|---|---|---|---|---|---|")
    for cond in dict.fromkeys(r["condition"] for r in rows):
        for p in PAIRINGS:
            rs = [r for r in rows if r["condition"] == cond and r["pairing"] == p]
            if not rs:
                continue
            err = np.array([r["error_mm"] for r in rs])
            crb = np.array([r["crb_mm"] if r.get("crb_mm") else np.nan for r in rs])
            # crb_mm is the bound of the estimator's own image at the truth: for "dipole" the bound
            # Eq. 1 believes in; the exact pairing's (same start, same seed) is the true field's
            ref = {r["start_index"]: r.get("crb_mm") for r in rows if r["condition"] == cond and r["pairing"] == "exact"}
            vs_exact = [r["error_mm"] / ref[r["start_index"]] for r in rs if ref.get(r["start_index"])]
            print(f"| {cond} | {p} | {len(rs)} | {np.median(err):.2f} mm | {np.nanmedian(crb):.2f} mm | "
                  f"{np.nanmedian(err / crb):.2f} | {np.median(vs_exact) if vs_exact else float('nan'):.2f} | "
                  f"{sum(not r['success'] for r in rs)}/{len(rs)} | "
                  f"{np.median([r['steps'] for r in rs]):.0f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--conditions", default="large-delrin-fresh")
    ap.add_argument("--starts", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pairings", default=",".join(PAIRINGS))
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    pairings = [p.strip() for p in a.pairings.split(",") if p.strip()]
    bad = [p for p in pairings if p not in PAIRINGS]
    if bad:
        print(f"pairings.py: --pairings: unknown {bad}; choose from {PAIRINGS}", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "trials.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []
    if not a.report_only:
        done = {(r["condition"], r["pairing"], r["start_index"]) for r in rows}
        for cond in [c.strip() for c in a.conditions.split(",") if c.strip()]:
            setup = prepare(cond, out, a.seed)
            starts = starts_for(stable_id(cond), load_scene(cond), a.starts, a.seed)
            for i, st in enumerate(starts):
                for p in pairings:
                    if (cond, p, i) in done:
                        continue
                    scene_path, image = setup[p]
                    r = run_one(scene_path, image, st, 1000 + i)
                    rec = dict(condition=cond, pairing=p, start_index=i, start_mm=[float(v * 1e3) for v in st],
                               seed=1000 + i, error_mm=r["error_mm"], crb_mm=r.get("crb_mm"), steps=r["steps"],
                               success=r["success"], field=r.get("field"))
                    rows.append(rec)
                    with path.open("a", encoding="utf-8") as fh:
                        fh.write(json.dumps(rec) + "\n")
                    print(f"{cond} {p} #{i}: error {r['error_mm']:.2f} mm, crb {r.get('crb_mm')}, {r['steps']} steps",
                          file=sys.stderr, flush=True)
    report(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
