"""Figures of the accuracy study: the Fisher-information maps of the Table I conditions and the
error-against-steps plot of the estimator configurations (``bench/bench_accuracy.py``)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from electrolocation.estimator.crb import information_map  # noqa: E402
from electrolocation.models.scene import load_scene
from electrolocation.twin.images import model_image, scene_at_gain


def plot_information_maps(conditions, path, *, low_factor: float = 0.1, step_mm: float = 1.0) -> Path:
    """One column per condition: what one reading tells about the target, as a function of where
    the target sits relative to the carriage (the sensor frame). Rows: trace I at the scene's
    gain; the smallest eigenvalue of a five-reading cross (5 mm arms) at the scene's gain; trace I
    at ``low_factor`` times the gain. Shown as the rms error one reading would leave,
    1/sqrt(information) [mm]: dark is informative. Noise-free model images at each gain."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(conditions)
    fig, axes = plt.subplots(3, n, figsize=(2.1 * n + 1.2, 6.9), dpi=110, layout="constrained", squeeze=False)
    levels = np.linspace(-1.0, 2.0, 13)      # log10 of mm
    im_handle = None
    for j, cond in enumerate(conditions):
        scene = load_scene(cond)
        half = scene.image_grid.half_width_m
        ax_mm = np.arange(-half * 1e3, half * 1e3 + 1e-9, step_mm)
        gx, gy = np.meshgrid(ax_mm * 1e-3, ax_mm * 1e-3, indexing="ij")
        rel = np.stack([gx, gy], axis=-1)
        hi = model_image(scene, off_grid="model")
        low = model_image(scene_at_gain(scene, scene.amplifier.gain * low_factor), off_grid="model")
        tr, lam = information_map(hi, rel)
        tr_low, _ = information_map(low, rel)
        for i, (info, what) in enumerate(((tr, "trace I"), (lam, "lambda_min, cross"),
                                          (tr_low, f"trace I, gain x{low_factor:g}"))):
            err_mm = 1e3 / np.sqrt(np.maximum(info, 1e-300))
            ax = axes[i, j]
            im_handle = ax.contourf(ax_mm, ax_mm, np.log10(np.clip(err_mm, 10 ** levels[0], 10 ** levels[-1])).T,
                                    levels=levels, cmap="viridis")
            ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
            if i == 0:
                ax.set_title(Path(cond).stem, fontsize=7)
            if j == 0:
                ax.set_ylabel(f"{what}\ny_s [mm]", fontsize=7)
            if i == 2:
                ax.set_xlabel("x_s [mm]", fontsize=7)
    cb = fig.colorbar(im_handle, ax=axes, shrink=0.8, pad=0.01)
    cb.set_label("rms error one reading leaves, log10 mm (dark: informative)", fontsize=7)
    cb.ax.tick_params(labelsize=6)
    fig.suptitle("Fisher information of one reading, against the target relative to the carriage",
                 fontsize=9)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_error_against_steps(summary_rows, path, *, targets_mm: dict | None = None) -> Path:
    """Median error against median steps, one marker per configuration, one panel per sphere size:
    the accuracy each configuration buys per step. ``summary_rows``: dicts with ``arm``,
    ``controller``, ``group``, ``median_error_mm``, ``median_steps``, ``median_crb_mm``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    groups = [g for g in ("large", "small") if any(r["group"] == g for r in summary_rows)]
    colors = {"random-walk": "tab:orange", "min-variance": "tab:blue", "expected-variance": "tab:green",
              "info-gain": "tab:purple"}
    fig, axes = plt.subplots(1, max(1, len(groups)), figsize=(5.2 * max(1, len(groups)), 4.3), dpi=110,
                             layout="constrained", squeeze=False)
    for ax, g in zip(axes[0], groups):
        rows = [r for r in summary_rows if r["group"] == g]
        for r in rows:
            paper = r["arm"].startswith("paper")
            marker = "s" if paper else ("o" if "unimodal" in r["arm"] else "^")
            filled = "gains" in r["arm"] and "nogains" not in r["arm"]
            c = colors.get(r["controller"], "0.5")
            ax.plot(r["median_steps"], r["median_error_mm"], marker, ms=7, color=c,
                    markerfacecolor=c if (filled or paper) else "none")
            if r.get("median_crb_mm") is not None and np.isfinite(r["median_crb_mm"]):
                ax.plot([r["median_steps"]] * 2, [r["median_crb_mm"], r["median_error_mm"]], color=c, lw=0.5, alpha=0.5)
                ax.plot(r["median_steps"], r["median_crb_mm"], "_", color=c, ms=8)
        if targets_mm and g in targets_mm:
            ax.axhline(targets_mm[g], color="red", lw=0.7, ls="--", label=f"target {targets_mm[g]:g} mm (3 % of D)")
        ax.axvline(8, color="red", lw=0.7, ls=":", label="target: 8 steps")
        ax.set_yscale("log")
        from matplotlib.ticker import FormatStrFormatter
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
        ax.tick_params(axis="y", which="minor", labelsize=6)
        ax.set_xlabel("median steps")
        ax.set_ylabel("median error [mm] (bar down to the median CRB)")
        ax.set_title(f"{g} spheres", fontsize=9)
        ax.grid(alpha=0.3, which="both")
        for ctrl, c in colors.items():
            ax.plot([], [], "o", color=c, label=ctrl)
        ax.plot([], [], "s", color="0.3", label="paper's settings")
        ax.plot([], [], "o", color="0.3", markerfacecolor="none", label="unimodal stop (filled: gain switching)")
        ax.plot([], [], "^", color="0.3", markerfacecolor="none", label="trace stop (filled: gain switching)")
        ax.legend(fontsize=6, loc="upper right")
    fig.savefig(path)
    plt.close(fig)
    return path
