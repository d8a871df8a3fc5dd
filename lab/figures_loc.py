"""Localisation figures: a Fig. 6-style sequence of snapshots and the table summary.

Fig. 6: particles as blue dots, the target as a yellow circle, the electrodes
at the carriage (sensors green diamonds, emitters red squares), the path as
orange asterisks, contours of the expected reading (about 1 V apart) with the
carriage where it is, and the final estimate as a red x.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from electrolocation.lab.stats import CONTROLLER_ORDER, SHORT  # noqa: E402


def _snapshots(n: int, k: int) -> list[int]:
    if n <= k:
        return list(range(n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, k)})


def top_view_extent_mm(scene, *, pad_m: float = 0.02) -> list[float]:
    """[x0, x1, y0, y1] of the top view [mm]: the workspace and ``pad_m`` around it."""
    ws = scene.workspace
    return [(ws.x_min_m - pad_m) * 1e3, (ws.x_max_m + pad_m) * 1e3, (ws.y_min_m - pad_m) * 1e3,
            (ws.y_max_m + pad_m) * 1e3]


def draw_belief(ax, image, scene, carriage_xy_m, particles_m, path_m, *, truth_xy_m=None, estimate_m=None,
                title: str = "", ext=None, grid_m=None) -> None:
    """One Fig. 6 panel on ``ax``: contours of the expected reading with the carriage at
    ``carriage_xy_m`` (2,), the particles (M, 2), the path so far (n, 2) [m], the truth, the
    electrodes and, if given, the estimate as a red x."""
    ext = top_view_extent_mm(scene) if ext is None else ext
    if grid_m is None:
        grid_m = (np.linspace(ext[0], ext[1], 121) * 1e-3, np.linspace(ext[2], ext[3], 121) * 1e-3)
    gx, gy = grid_m
    GX, GY = np.meshgrid(gx, gy, indexing="ij")
    offs = scene.electrodes.offsets_m()
    c = np.asarray(carriage_xy_m, float)
    # expected reading over truth positions with the carriage at c
    ave, _ = image.lookup(np.stack([GX - c[0], GY - c[1]], axis=-1))
    lv = [v for v in np.arange(-10, 10.5, 1.0) if v != 0]
    ax.contour(gx * 1e3, gy * 1e3, ave.T, levels=lv, colors="0.6", linewidths=0.5)
    p = np.asarray(particles_m) * 1e3
    ax.plot(p[:, 0], p[:, 1], ".", color="tab:blue", ms=1.0, alpha=0.5)
    if len(path_m):
        pa = np.asarray(path_m) * 1e3
        ax.plot(pa[:, 0], pa[:, 1], "*", color="tab:orange", ms=6)
        ax.plot(pa[:, 0], pa[:, 1], "-", color="tab:orange", lw=0.6)
    if truth_xy_m is not None and scene.task == "target":
        ax.add_patch(Circle(tuple(np.asarray(truth_xy_m) * 1e3), scene.target.radius_m * 1e3,
                            fill=False, color="gold", lw=1.5))
    elif truth_xy_m is not None:
        ax.plot(*(np.asarray(truth_xy_m) * 1e3), "o", color="gold", ms=8, mfc="none")
    for key in ("emitter_pos", "emitter_neg"):
        ax.plot(*((c + offs[key][:2]) * 1e3), "s", color="red", ms=4)
    for key in ("sensor_a", "sensor_b"):
        ax.plot(*((c + offs[key][:2]) * 1e3), "D", color="limegreen", ms=4)
    if estimate_m is not None:
        e = np.asarray(estimate_m) * 1e3
        ax.plot(e[0], e[1], "x", color="red", ms=9, mew=2)
    if title:
        ax.set_title(title, fontsize=8)
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)


def plot_sequence(history, image, scene, path, *, truth_xy_m=None, panels: int = 9,
                  title: str = "") -> Path:
    """Fig. 6: up to ``panels`` beliefs from a HistoryRecorder, with path and contours."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    beliefs = history.beliefs
    idx = _snapshots(len(beliefs), panels)
    ncols = min(3, len(idx))
    nrows = int(math.ceil(len(idx) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.6 * ncols, 3.6 * nrows), dpi=110, squeeze=False,
                             layout="constrained")
    ext = top_view_extent_mm(scene)
    grid_m = (np.linspace(ext[0], ext[1], 121) * 1e-3, np.linspace(ext[2], ext[3], 121) * 1e-3)
    carriages = [c for _, c in history.carriages]
    for n, (ax, bi) in enumerate(zip(axes.flat, idx)):
        b = beliefs[bi]
        c = b["carriage"] if b["carriage"] is not None else carriages[0]
        upto = [x for s, x in history.carriages if s <= b["step"]]
        label = "initial belief" if b["step"] == 0 else f"after reading {b['step']}"
        draw_belief(ax, image, scene, c, b["particles"], np.array(upto).reshape(-1, 2), truth_xy_m=truth_xy_m,
                    estimate_m=b["estimate"] if n == len(idx) - 1 else None,
                    title=f"({chr(65 + n)}) {label}, spread {b['spread'] * 1e3:.1f} mm", ext=ext, grid_m=grid_m)
        if n % ncols == 0:
            ax.set_ylabel("y [mm], tank frame", fontsize=7)
        if n >= len(idx) - ncols:
            ax.set_xlabel("x [mm], tank frame", fontsize=7)
    _legend(fig, axes, idx, scene)
    if len(beliefs) > len(idx):
        note = f"{len(idx)} of {len(beliefs)} beliefs shown"
        title = f"{title} ({note})" if title else note
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(path)
    plt.close(fig)
    return path


def legend_handles(scene) -> list:
    """The Fig. 6 legend's entries."""
    from matplotlib.lines import Line2D
    return [Line2D([], [], ls="", marker=".", color="tab:blue", label="particles"),
            Line2D([], [], ls="-", marker="*", color="tab:orange", label="carriage path"),
            Line2D([], [], ls="", marker="o", mfc="none", color="gold", ms=8,
                   label="true target" if scene.task == "target" else "true map origin"),
            Line2D([], [], ls="", marker="x", color="red", mew=2, label="final estimate"),
            Line2D([], [], ls="", marker="s", color="red", label="emitters"),
            Line2D([], [], ls="", marker="D", color="limegreen", label="sensors"),
            Line2D([], [], ls="-", color="0.6", lw=0.5, label="expected reading, 1 V steps")]


def _legend(fig, axes, idx, scene) -> None:
    handles = legend_handles(scene)
    spare = list(axes.flat)[len(idx):]
    for ax in spare:
        ax.axis("off")
    if spare:
        spare[0].legend(handles=handles, loc="center", fontsize=8, frameon=False)
    else:
        fig.legend(handles=handles, loc="outside lower center", ncols=4, fontsize=7, frameon=False)


def plot_summary(trials, path, *, controllers=CONTROLLER_ORDER, by: str = "controller") -> Path:
    """Error and steps per condition and controller (box plots over all trials); ``by="arm"``:
    per labelled configuration instead."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    conds = []
    for t in trials:
        if t["condition"] not in conds:
            conds.append(t["condition"])
    fig, axes = plt.subplots(1, 2, figsize=(max(7, 1.6 * len(conds) + 3), 4.2), dpi=110, layout="constrained")
    colors = {"random-walk": "tab:orange", "min-variance": "tab:blue", "expected-variance": "tab:green",
              "info-gain": "tab:purple"}
    if by != "controller":
        colors = {c: plt.get_cmap("tab20")(i % 20) for i, c in enumerate(controllers)}
    width = 0.8 / max(1, len(controllers))
    for ax, field, label in ((axes[0], "error_mm", "final error [mm]"), (axes[1], "steps", "steps")):
        for k, ctrl in enumerate(controllers):
            data = [[t[field] for t in trials if t["condition"] == c and t.get(by) == ctrl
                     and t[field] is not None] or [np.nan] for c in conds]
            pos = np.arange(len(conds)) + (k - (len(controllers) - 1) / 2) * width
            bp = ax.boxplot(data, positions=pos, widths=width * 0.9, patch_artist=True, showfliers=True,
                            flierprops=dict(ms=2))
            for patch in bp["boxes"]:
                patch.set_facecolor(colors.get(ctrl, "0.7"))
                patch.set_alpha(0.6)
            ax.plot([], [], "s", color=colors.get(ctrl, "0.7"), label=SHORT.get(ctrl, ctrl))
        ax.set_xticks(np.arange(len(conds)))
        ax.set_xticklabels([Path(c).stem for c in conds], rotation=35, ha="right", fontsize=7)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].axhline(15, color="red", lw=0.6, ls="--", label="failure: error > 15 mm")
    axes[1].axhline(35, color="red", lw=0.6, ls="--", label="failure: 35 steps")
    axes[1].legend(fontsize=8)
    axes[0].legend(fontsize=8)
    fig.savefig(path)
    plt.close(fig)
    return path
