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
                  title: str = "", gains=None, gain_factors=None, identity: dict | None = None) -> Path:
    """Fig. 6: up to ``panels`` beliefs from a HistoryRecorder, with path and contours.

    ``gains``: the amplifier gain of each reading (a run's ``gains``), marked on the path where
    more than one was used; ``gain_factors``: the gains the run could choose (as factors of the
    scene's), each in the legend, "not used" for one it never chose. The last panel gets an inset zoomed on the final cloud when the cloud
    is too small to see in the window (a spread under 2 % of its width). ``identity``: a run's
    (``--json``'s ``identity``, the target's properties in the belief): the estimated object drawn
    to scale on the last panel, its outline at the estimated diameter (dashed: the diameter +/- 2 sd), coloured
    by its class, with the class, its probability and the diameter with its sd."""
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
    gain_of = _gain_factors(gains, scene)
    switching = len(set(gain_of)) > 1
    offered = sorted(set(gain_of) | {round(float(f), 6) for f in (gain_factors or [])}, reverse=True)
    zoomed = False
    for n, (ax, bi) in enumerate(zip(axes.flat, idx)):
        b = beliefs[bi]
        c = b["carriage"] if b["carriage"] is not None else carriages[0]
        upto = [x for s, x in history.carriages if s <= b["step"]]
        label = "initial belief" if b["step"] == 0 else f"after reading {b['step']}"
        last = n == len(idx) - 1
        draw_belief(ax, image, scene, c, b["particles"], np.array(upto).reshape(-1, 2), truth_xy_m=truth_xy_m,
                    estimate_m=b["estimate"] if last else None,
                    title=f"({chr(65 + n)}) {label}, spread {b['spread'] * 1e3:.1f} mm", ext=ext, grid_m=grid_m)
        if switching:
            _mark_gains(ax, np.array(upto).reshape(-1, 2), gain_of, offered)
        if last and identity is not None:
            _draw_identity(ax, b["estimate"], identity)
        if last and b["spread"] * 1e3 < 0.02 * (ext[1] - ext[0]):
            _zoom_inset(ax, b, scene, truth_xy_m)
            zoomed = True
        if n % ncols == 0:
            ax.set_ylabel("y [mm], tank frame", fontsize=7)
        if n >= len(idx) - ncols:
            ax.set_xlabel("x [mm], tank frame", fontsize=7)
    _legend(fig, axes, idx, scene, gain_factors=offered if len(offered) > 1 else None,
            used=set(gain_of), zoom=zoomed)
    if len(beliefs) > len(idx):
        note = f"{len(idx)} of {len(beliefs)} beliefs shown"
        title = f"{title} ({note})" if title else note
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(path)
    plt.close(fig)
    return path


CLASS_COLOURS = {"conductor": "tab:orange", "insulator": "tab:cyan"}


def _draw_identity(ax, estimate_m, identity: dict) -> None:
    """The estimated object at the estimate, to scale (top view of a sphere: a circle of its
    diameter), and a label of what it is."""
    from matplotlib.patches import Circle, Ellipse
    x, y = (float(v) * 1e3 for v in estimate_m)
    d, sd = float(identity["diameter_mm"]), float(identity["diameter_sd_mm"])
    colour = CLASS_COLOURS.get(identity["class"], "tab:red")
    if identity.get("yaw_deg") is not None:      # an elongated target: its outline (known size) at the yaw, +/- sd
        yaw, ysd, length = float(identity["yaw_deg"]), identity.get("yaw_sd_deg"), d * float(identity["aspect"])
        ax.add_patch(Ellipse((x, y), length, d, angle=yaw, fill=False, lw=1.4, ec=colour, zorder=6))
        for a in ((yaw - ysd, yaw + ysd) if ysd is not None else ()):
            ax.add_patch(Ellipse((x, y), length, d, angle=a, fill=False, lw=0.7, ls="--", ec=colour, zorder=6))
        sd_text = f"{ysd:.1f}" if ysd is not None else "?"
        ax.annotate(f"{identity['class']}, {length:.1f} x {d:.1f} mm\nyaw {yaw:.1f} +/- {sd_text} deg",
                    (x, y + length / 2), xytext=(0, 4), textcoords="offset points", ha="center", va="bottom",
                    fontsize=6.5, color=colour, zorder=7,
                    bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": colour, "alpha": 0.85, "lw": 0.6})
        return
    ax.add_patch(Circle((x, y), d / 2, fill=False, lw=1.4, ec=colour, zorder=6))
    for r in (d / 2 - sd, d / 2 + sd):          # radius -/+ sd: the diameter -/+ 2 sd
        if r > 0:
            ax.add_patch(Circle((x, y), r, fill=False, lw=0.7, ls="--", ec=colour, zorder=6))
    ax.annotate(f"{identity['class']} (p {identity['p_class']:.2f})\n{d:.2f} +/- {sd:.2f} mm",
                (x, y + d / 2), xytext=(0, 4), textcoords="offset points", ha="center", va="bottom",
                fontsize=6.5, color=colour, zorder=7,
                bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": colour, "alpha": 0.85, "lw": 0.6})


GAIN_STYLES = ({"marker": "*", "color": "tab:orange"}, {"marker": "v", "color": "tab:purple"},
               {"marker": "^", "color": "tab:brown"}, {"marker": "P", "color": "tab:pink"})


def _gain_factors(gains, scene) -> list[float]:
    """Each reading's gain as a factor of the scene's (1 for the scene's own)."""
    g0 = scene.amplifier.gain
    return [round(float(g) / g0, 6) for g in (gains or [])]


def _gain_style(factor: float, factors: list[float]) -> dict:
    return GAIN_STYLES[min(factors.index(factor), len(GAIN_STYLES) - 1)]


def _mark_gains(ax, path_mm_m, gain_of, factors) -> None:
    """Over the path's stars, each reading at another gain than the first offered in its own marker."""
    pa = np.asarray(path_mm_m) * 1e3
    for k, xy in enumerate(pa[:len(gain_of)]):
        f = gain_of[k]
        if f != factors[0]:
            st = _gain_style(f, factors)
            ax.plot(xy[0], xy[1], ls="none", ms=7, mec="black", mew=0.4, **st)


def _zoom_inset(ax, belief, scene, truth_xy_m) -> None:
    """An inset on the final cloud: +/- 4 spreads (at least 1 mm) around the estimate, with the
    particles, the estimate and the true centre."""
    e = np.asarray(belief["estimate"]) * 1e3
    half = max(4 * belief["spread"] * 1e3, 1.0)
    if truth_xy_m is not None:
        t = np.asarray(truth_xy_m) * 1e3
        half = max(half, 1.3 * float(np.max(np.abs(t - e))))
    ins = ax.inset_axes([0.02, 0.56, 0.42, 0.42])
    p = np.asarray(belief["particles"]) * 1e3
    ins.plot(p[:, 0], p[:, 1], ".", color="tab:blue", ms=1.5, alpha=0.5)
    ins.plot(e[0], e[1], "x", color="red", ms=7, mew=1.5)
    if truth_xy_m is not None:
        ins.plot(t[0], t[1], "+", color="goldenrod", ms=10, mew=1.5)
    ins.set_xlim(e[0] - half, e[0] + half)
    ins.set_ylim(e[1] - half, e[1] + half)
    ins.set_aspect("equal")
    ins.set_xticks([])            # tick labels would spill over the panel's own; the box's size says the scale
    ins.set_yticks([])
    ins.text(0.03, 0.97, f"zoom: +/-{half:.2g} mm", transform=ins.transAxes, fontsize=6, va="top")
    ins.set_facecolor("white")
    ax.indicate_inset_zoom(ins, edgecolor="0.3")


def legend_handles(scene, gain_factors=None, zoom: bool = False, used=None) -> list:
    """The Fig. 6 legend's entries."""
    from matplotlib.lines import Line2D
    return [Line2D([], [], ls="", marker=".", color="tab:blue", label="particles"),
            Line2D([], [], ls="-", marker="*", color="tab:orange", label="carriage path"),
            Line2D([], [], ls="", marker="o", mfc="none", color="gold", ms=8,
                   label="true target" if scene.task == "target" else "true map origin"),
            Line2D([], [], ls="", marker="x", color="red", mew=2, label="final estimate"),
            Line2D([], [], ls="", marker="s", color="red", label="emitters"),
            Line2D([], [], ls="", marker="D", color="limegreen", label="sensors"),
            Line2D([], [], ls="-", color="0.6", lw=0.5, label="expected reading, 1 V steps")] + [
            Line2D([], [], ls="", ms=7, mec="black" if k else None, mew=0.4 if k else 1.0,
                   label=f"reading at gain x{f:g}" + ("" if used is None or f in used else " (not used)"),
                   **_gain_style(f, gain_factors))
            for k, f in enumerate(gain_factors or [])] + (
            [Line2D([], [], ls="", marker="+", color="goldenrod", ms=9, mew=1.5, label="true centre (zoom)")]
            if zoom else [])


def _legend(fig, axes, idx, scene, gain_factors=None, used=(), zoom=False) -> None:
    handles = legend_handles(scene, gain_factors, zoom, used)
    spare = list(axes.flat)[len(idx):]
    for ax in spare:
        ax.axis("off")
    if spare:
        spare[0].legend(handles=handles, loc="center", fontsize=8, frameon=False)
    else:
        fig.legend(handles=handles, loc="outside lower center", ncols=4, fontsize=7, frameon=False)


MIN_BOX = 5            # fewer trials than this in a group: its points, not a box (a box of 2 says nothing)


def plot_summary(trials, path, *, controllers=CONTROLLER_ORDER, by: str = "controller", title: str = "") -> Path:
    """Error and steps per condition and controller: box plots over all trials (each trial's
    point where a group has fewer than MIN_BOX), its success count s/n above it; ``by="arm"``:
    per labelled configuration instead. ``title``: what ran (the table, backend, profile)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    conds = []
    for t in trials:
        if t["condition"] not in conds:
            conds.append(t["condition"])
    fig, axes = plt.subplots(1, 2, figsize=(max(7, 1.6 * len(conds) + 3), 4.6), dpi=110, layout="constrained")
    colors = {"random-walk": "tab:orange", "min-variance": "tab:blue", "expected-variance": "tab:green",
              "info-gain": "tab:purple"}
    if by != "controller":
        colors = {c: plt.get_cmap("tab20")(i % 20) for i, c in enumerate(controllers)}
    width = 0.8 / max(1, len(controllers))
    sizes = set()
    for ax, field, label in ((axes[0], "error_mm", "final error [mm]"), (axes[1], "steps", "steps")):
        for k, ctrl in enumerate(controllers):
            groups = [[t for t in trials if t["condition"] == c and t.get(by) == ctrl] for c in conds]
            data = [[t[field] for t in g if t[field] is not None] for g in groups]
            pos = np.arange(len(conds)) + (k - (len(controllers) - 1) / 2) * width
            color = colors.get(ctrl, "0.7")
            boxed = [i for i, d in enumerate(data) if len(d) >= MIN_BOX]
            if boxed:
                bp = ax.boxplot([data[i] for i in boxed], positions=pos[boxed], widths=width * 0.9,
                                patch_artist=True, showfliers=True, flierprops=dict(ms=2), manage_ticks=False)
                for patch in bp["boxes"]:
                    patch.set_facecolor(color)
                    patch.set_alpha(0.6)
            for i, d in enumerate(data):
                if 0 < len(d) < MIN_BOX:           # each trial, spread a little across the slot
                    jitter = np.linspace(-0.15, 0.15, len(d)) * width if len(d) > 1 else [0.0]
                    ax.plot(pos[i] + np.asarray(jitter), d, "o", color=color, ms=4, mec="black", mew=0.4)
            if field == "error_mm":            # the success count of each group, above it
                for i, g in enumerate(groups):
                    if g:
                        sizes.add(len(g))
                        ax.text(pos[i], 1.0, f"{sum(bool(t['success']) for t in g)}/{len(g)}",
                                transform=ax.get_xaxis_transform(), ha="center", va="bottom", fontsize=7,
                                color=color)
            ax.plot([], [], "s", color=color, label=SHORT.get(ctrl, ctrl))
        ax.set_xticks(np.arange(len(conds)))
        ax.set_xticklabels([Path(c).stem for c in conds], rotation=35, ha="right", fontsize=7)
        ax.set_xlim(-0.6, len(conds) - 0.4)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].axhline(15, color="red", lw=0.6, ls="--", label="failure: error > 15 mm")
    axes[1].axhline(35, color="red", lw=0.6, ls="--", label="failure: 35 steps")
    axes[1].legend(fontsize=8)
    axes[0].legend(fontsize=8)
    n = f"n = {sizes.pop()}" if len(sizes) == 1 else "n per group as counted"
    note = (f"{n} trials per condition and {'configuration' if by != 'controller' else 'controller'}, "
            f"successes/trials above each;\nboxes where n >= {MIN_BOX}, else each trial's point")
    fig.suptitle(f"{title}\n{note}" if title else note, fontsize=9)
    fig.savefig(path)
    plt.close(fig)
    return path
