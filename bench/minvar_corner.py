"""Why min-variance voting strands the carriage in the workspace's corner on the exact field.

    python bench/minvar_corner.py [--seed 0] [--scene large-delrin-fresh] [--png docs/minvar-corner.png]

Runs `electrolocate demo --controller min-variance --seed S` (the paper profile, the twin) in this
process with `MinVariance.choose` wrapped (not changed) so that every decision's state is kept:
the particles and weights, the 16 options, every voter's cost for every option (the trace of the
cloud reweighted by that voter's expected reading) and the votes. For each step it prints:

- how many of the 16 options are distinct positions (the options are clipped to the workspace),
- the share of the vote the "stay" option (index 0) got, and the share of voters for which every
  option costs the same to 1e-9 relative (a tie, which `argmin` gives to index 0: stay),
- the winner by the vote and by the expected cost (what `expected-variance` would pick),
- the belief's spread and the share of particles the carriage's image can see (|predicted
  reading| > 3 sd from any option).

The figure: the cloud, the carriage's path, the options with their votes and expected costs, over
the noise-free reading the carriage would get at each option for a target at each point.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import electrolocation.estimator.controllers as ctl
from electrolocation.lab.cli import main as cli_main
from electrolocation.lab.figures import plt

KEPT: list[dict] = []
_choose = ctl.MinVariance.choose


def _recording_choose(self, pf, options_xy_m, rng, option_images=None):
    c = self.costs(pf, options_xy_m, option_images)
    d = _choose(self, pf, options_xy_m, rng, option_images)
    ave, var = ctl._lookup(pf, options_xy_m, option_images)
    KEPT.append(dict(particles=pf.particles.copy(), weights=pf.weights.copy(), options=np.array(options_xy_m, float),
                     costs=c, votes=d.votes, index=d.index, ave=ave, sd=np.sqrt(var), rail=pf.image.rail_v))
    return d


def analyse(kept):
    rows = []
    for step, k in enumerate(kept, start=1):
        opts, c, w = k["options"], k["costs"], k["weights"]
        distinct = len(np.unique(np.round(opts * 1e6), axis=0))
        same_as_stay = int(np.sum(np.all(np.abs(opts - opts[0]) < 1e-9, axis=1))) - 1
        cmin, cmax = c.min(axis=0), c.max(axis=0)
        tied = (cmax - cmin) <= 1e-9 * np.abs(cmin)
        votes = k["votes"] / k["votes"].sum()
        expected = c @ w / w.sum()
        p = k["particles"]
        sees = np.any(np.abs(k["ave"]) > 3 * k["sd"], axis=0)      # a particle some option's reading would show
        mean = np.average(p, axis=0, weights=w)
        spread = float(np.sqrt(np.sum(np.average((p - mean) ** 2, axis=0, weights=w))))
        # outward: the move's component along (carriage - cloud mean), for the vote's and the expected cost's pick
        out_dir = (opts[0] - mean) / max(np.linalg.norm(opts[0] - mean), 1e-12)
        outward = float((opts[k["index"]] - opts[0]) @ out_dir)
        exp_outward = float((opts[int(np.argmin(expected))] - opts[0]) @ out_dir)
        # the voters the carriage cannot see from any option (their own expected reading within 3 sd of 0
        # everywhere): their share of the belief, and of the winner's votes
        blind = ~np.any(np.abs(k["ave"]) > 3 * k["sd"], axis=0)
        best = np.argmin(np.where(np.isfinite(c), c, np.inf), axis=0)
        won = best == k["index"]
        blind_won = float(np.sum(w[won & blind]) / max(np.sum(w[won]), 1e-300))
        rows.append(dict(step=step, outward=outward, exp_outward=exp_outward, blind_won=blind_won, here_mm=opts[0] * 1e3, distinct=distinct, same_as_stay=same_as_stay,
                         stay_vote=float(votes[0]), tied=float(np.average(tied, weights=w)),
                         tied_stay=float(np.average(tied & (np.argmin(c, axis=0) == 0), weights=w)),
                         winner=k["index"], exp_winner=int(np.argmin(expected)),
                         exp_gain=float(1 - expected.min() / expected[0]) if expected[0] > 0 else 0.0,
                         spread_mm=spread * 1e3, mean_mm=mean * 1e3, seen=float(np.average(sees, weights=w))))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--png", default="docs/minvar-corner.png")
    ap.add_argument("--steps", default="1,3,5,12", help="the decisions to draw")
    ap.add_argument("--scene", default=None,
                    help="instead of the demo: `locate SCENE --controller min-variance --image record --start ...`")
    ap.add_argument("--start", default="37,-46", help="with --scene: the start [mm] (the demo's seed 0 start)")
    a = ap.parse_args(argv)
    ctl.MinVariance.choose = _recording_choose
    with tempfile.TemporaryDirectory() as tmp:
        if a.scene is None:
            cli_main(["demo", "--controller", "min-variance", "--seed", str(a.seed), "--out", tmp, "--overwrite"])
        else:
            cli_main(["locate", a.scene, "--controller", "min-variance", "--seed", str(a.seed), "--start", a.start,
                      "--image", "record", "--profile", "paper", "--backend", "twin"])
    ctl.MinVariance.choose = _choose
    rows = analyse(KEPT)
    print("| decision | carriage [mm] | distinct options | vote for stay | voters tied (all options equal) | "
          "vote's pick: outward move | its votes from blind voters | expected cost's pick: outward move (its gain over stay) | "
          "spread [mm] | particles some option sees |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['step']} | ({r['here_mm'][0]:.0f}, {r['here_mm'][1]:.0f}) | {r['distinct']} | "
              f"{100 * r['stay_vote']:.0f} % | {100 * r['tied']:.0f} % | {1e3 * r['outward']:+.1f} mm | {100 * r['blind_won']:.0f} % | "
              f"{1e3 * r['exp_outward']:+.1f} mm ({100 * r['exp_gain']:.1f} %) | {r['spread_mm']:.1f} | {100 * r['seen']:.0f} % |")
    steps = [int(s) for s in a.steps.split(",") if int(s) <= len(KEPT)]
    fig, axes = plt.subplots(2, len(steps), figsize=(4.2 * len(steps), 8.2), dpi=110, squeeze=False, layout="constrained")
    for col, s in enumerate(steps):
        k = KEPT[s - 1]
        ax = axes[0, col]
        p, opts = k["particles"] * 1e3, k["options"] * 1e3
        ax.scatter(p[:, 0], p[:, 1], s=1, c="tab:blue", alpha=0.3, label="particles")
        ax.plot([0], [0], "o", color="gold", mec="k", ms=9, label="target")
        path = np.array([KEPT[i]["options"][0] for i in range(s)]) * 1e3
        ax.plot(path[:, 0], path[:, 1], "*-", color="tab:orange", ms=6, label="carriage")
        v = k["votes"] / k["votes"].sum()
        sc = ax.scatter(opts[:, 0], opts[:, 1], s=20 + 400 * v, c=v, cmap="Reds", edgecolors="k", zorder=5,
                        label="options (size, colour: votes)")
        ax.plot(*opts[k["index"]], "x", color="k", ms=10, zorder=6)
        ax.add_patch(plt.Rectangle((-60, -60), 120, 120, fill=False, ls="--", color="grey"))
        ax.set_xlim(-100, 100)
        ax.set_ylim(-100, 100)
        ax.set_aspect("equal")
        ax.set_title(f"decision {s}: carriage ({opts[0, 0]:.0f}, {opts[0, 1]:.0f}) mm, "
                     f"vote for stay {100 * v[0]:.0f} %", fontsize=8)
        if col == 0:
            ax.legend(fontsize=6, loc="lower left")
        # bottom: each voter's best option's cost against its cost of staying, coloured by what the
        # image shows from the carriage (|ave| / sd at stay)
        ax2 = axes[1, col]
        c = k["costs"]
        snr = np.abs(k["ave"][0]) / k["sd"][0]
        ax2.scatter(np.sqrt(c[0]) * 1e3, np.sqrt(c.min(axis=0)) * 1e3, s=2, c=np.clip(snr, 0, 6), cmap="viridis")
        lim = [0, float(np.sqrt(c.max()) * 1e3) * 1.05]
        ax2.plot(lim, lim, "k:", lw=0.8)
        ax2.set_xlabel("voter's spread if it stays [mm]")
        ax2.set_ylabel("voter's spread at its best option [mm]")
        ax2.set_title("each voter (colour: |reading| / sd at the voter, from here, 0-6)", fontsize=8)
    what = f"demo seed {a.seed}" if a.scene is None else f"{a.scene}, start ({a.start}) mm, seed {a.seed}"
    fig.suptitle(f"min-variance voting, {what}", fontsize=9)
    Path(a.png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.png)
    print(f"wrote {a.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
