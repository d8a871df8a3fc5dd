"""Electric-image figures in the style of the paper's Fig. 3 and Fig. 5.

Grey map from black (-10 V) to white (+10 V) on a fixed scale (a 0.66 V region is a mid grey,
whatever the image's own range), dashed contours every 500 mV as in the paper where they stay
readable (:func:`contour_sets`), emitters as red squares and sensors as green diamonds (with a
legend). For a target scene the
axes are the target position in the sensor frame (the electrodes drawn where
they are relative to the carriage centre); for a map scene they are the
carriage position over the map, with the objects outlined.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import textwrap

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from electrolocation.estimator.image import ElectricImage  # noqa: E402

FINE_STEP_V = 0.5          # the paper's contour spacing (Figs. 3 and 5: "dashed lines at 500 mV")
COARSE_STEP_V = 2.0        # where 0.5 V lines would crowd
CONTOUR_NOTE = "dashed: every 0.5 V; every 2 V where denser lines would merge"


def contour_sets(ave_v, x_mm, y_mm, rail_v: float, *, fine_v: float = FINE_STEP_V, coarse_v: float = COARSE_STEP_V):
    """The contour levels to draw and where: [(levels, masked ave), ...] and whether any were thinned.

    Lines every ``fine_v`` are kept where neighbouring lines stay at least a hundredth of the
    image's width apart (slope <= fine_v / gap); levels that are multiples of ``coarse_v`` are
    kept where they stay that far apart at that spacing; on steeper edges (the flanks of the
    saturated lobes) no line is drawn: 0.5 V lines there, up to 38 of them, merge into a band.
    """
    ave = np.asarray(ave_v, float)
    gx, gy = np.gradient(ave, np.asarray(x_mm, float), np.asarray(y_mm, float))
    slope = np.hypot(gx, gy)                                  # V/mm
    gap_mm = 0.01 * max(float(np.ptp(x_mm)), float(np.ptp(y_mm)))
    top = float(np.nanmax(np.abs(ave))) if np.isfinite(ave).any() else 0.0
    n = int(math.floor(min(top, rail_v) / fine_v + 1e-9))
    levels = [k * fine_v for k in range(-n, n + 1) if k != 0 and abs(k * fine_v) < rail_v - 1e-9]
    is_coarse = [abs(lv / coarse_v - round(lv / coarse_v)) < 1e-9 for lv in levels]
    fine = [lv for lv, c in zip(levels, is_coarse) if not c]
    coarse = [lv for lv, c in zip(levels, is_coarse) if c]
    fine_ok = _erode(slope <= fine_v / gap_mm)
    coarse_ok = _erode(slope <= coarse_v / gap_mm)
    thinned = bool(levels) and not fine_ok.all()
    sets = []
    if thinned:
        if fine:
            sets.append((fine, np.ma.masked_where(~fine_ok, ave)))
        if coarse:
            sets.append((coarse, np.ma.masked_where(~coarse_ok, ave)))
    elif levels:
        sets.append((levels, ave))
    return sets, thinned


def _erode(ok: np.ndarray) -> np.ndarray:
    """``ok`` where the node and its eight neighbours are ok: a line drawn between nodes stays clear."""
    padded = np.pad(ok, 1, constant_values=True)
    out = np.ones_like(ok)
    for i in range(3):
        for j in range(3):
            out &= padded[i:i + ok.shape[0], j:j + ok.shape[1]]
    return out


def plot_image(ax, image: ElectricImage, scene, *, title: str | None = None, rail_v: float | None = None,
               show_electrodes: bool = True):
    """Draw one electric image (the ave component) on ``ax``; returns the image artist."""
    rail = scene.amplifier.rail_v if rail_v is None else rail_v
    x_mm, y_mm = image.x_m * 1e3, image.y_m * 1e3
    ave = image.ave_v
    if scene.task == "map":
        # grid value at sensor-frame s was read with the carriage at truth - s
        tx, ty = scene.truth_xy_m * 1e3
        x_mm, y_mm, ave = (tx - x_mm)[::-1], (ty - y_mm)[::-1], ave[::-1, ::-1]
    # imshow's extent is the outer edges of the pixels; the grid values are at their centres
    art = ax.imshow(ave.T, origin="lower", cmap="gray", vmin=-rail, vmax=rail, interpolation="bilinear",
                    extent=[*_pixel_edges(x_mm), *_pixel_edges(y_mm)])
    sets, thinned = contour_sets(ave, x_mm, y_mm, rail)
    for levels, data in sets:
        ax.contour(x_mm, y_mm, data.T, levels=levels, colors="tab:blue", linestyles="dashed",
                   linewidths=0.45, alpha=0.7)
    ax.thinned_contours = thinned
    if scene.task == "map":
        for k, o in enumerate(scene.objects):
            ax.add_patch(plt.Circle((o.position_m[0] * 1e3, o.position_m[1] * 1e3), o.radius_m * 1e3,
                                    fill=False, color="gold", lw=1.2,
                                    label=None if k else "objects, as placed in the scene"))
    elif show_electrodes:
        offs = scene.electrodes.offsets_m()
        emit = np.array([offs[k][:2] for k in ("emitter_pos", "emitter_neg")]) * 1e3
        sens = np.array([offs[k][:2] for k in ("sensor_a", "sensor_b")]) * 1e3
        ax.plot(emit[:, 0], emit[:, 1], "s", color="red", ms=6, ls="none", label="emitters")
        ax.plot(sens[:, 0], sens[:, 1], "D", color="limegreen", ms=6, ls="none", label="sensors")
    ax.set_aspect("equal")
    frame = "carriage" if scene.task == "map" else "target - carriage"
    ax.set_xlabel(f"x [mm], {frame}")
    ax.set_ylabel(f"y [mm], {frame}")
    ax.set_title(title if title is not None else scene.name, fontsize=9)
    return art


def _contour_note(fig, axes) -> None:
    if any(getattr(ax, "thinned_contours", False) for ax in axes):
        fig.supxlabel(CONTOUR_NOTE, fontsize=7, color="tab:blue")


def _pixel_edges(centres_mm) -> tuple[float, float]:
    """The outer edges of a row of pixels centred on ``centres_mm`` (evenly spaced)."""
    c = np.asarray(centres_mm, float)
    half = 0.5 * (c[-1] - c[0]) / (len(c) - 1) if len(c) > 1 else 0.5
    return float(c[0] - half), float(c[-1] + half)


def _electrode_legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=6, framealpha=0.8, handletextpad=0.2, borderpad=0.3)


def save_image_png(image: ElectricImage, scene, path: str | Path, *, title: str | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5.2, 4.4), dpi=120)
    art = plot_image(ax, image, scene, title=title)
    _electrode_legend(ax)
    fig.colorbar(art, ax=ax, label="sensor output [V]")
    _contour_note(fig, [ax])
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_images(images: dict, path: str | Path, *, ncols: int = 4, title: str = "") -> Path:
    """A Fig. 5-style panel: ``images`` maps a label to (ElectricImage, Scene); ``title`` over it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(images)
    ncols = min(ncols, n)
    nrows = int(math.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.2 * ncols + 1.0, 3.2 * nrows), dpi=110, squeeze=False,
                             layout="constrained")
    art = None
    for k, (ax, (label, (img, scene))) in enumerate(zip(axes.flat, images.items())):
        art = plot_image(ax, img, scene, title=label)
        if k == 0:
            _electrode_legend(ax)
        if k % ncols:
            ax.set_ylabel("")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    if art is not None:
        fig.colorbar(art, ax=axes, shrink=0.8, label="sensor output [V]")
    _contour_note(fig, axes.flat)
    if title:                           # wrapped to the figure's width (about 13 characters an inch at 9 pt)
        fig.suptitle(textwrap.fill(title, width=int(fig.get_figwidth() * 13)), fontsize=9)
    fig.savefig(path)
    plt.close(fig)
    return path
