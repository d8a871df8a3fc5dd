"""``electrolocate map``: explore the workspace, find every object, score the map against the truth.

The maths is electrolocation.estimator.mapping (dictionary fit, information gain, OSPA); this
module runs it on a backend: each step one reading, then a move chosen by the controller
(``information``: the candidate move of most expected information, among 16 like the paper's
options but within +/-25 mm; ``raster``: a boustrophedon over the workspace). The map is refitted
every ``refit_every`` readings (its found objects steer the information controller) and once at
the end. docs/clutter.md describes the method and what limits it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from electrolocation.estimator import mapping as em
from electrolocation.estimator.controllers import make_options
from electrolocation.estimator.recorder import NullRecorder
from electrolocation.lab.recording import covariance_ellipse
from electrolocation.twin.map_atoms import default_spec, dictionary

MAP_CONTROLLERS = ("information", "raster")


def map_dictionary(scene, *, columns: bool = True, capsules: bool = True):
    """The map's dictionary for ``scene``'s water, tank, electrodes, field model and gain
    (electrolocation.twin.map_atoms): spheres of four sizes, each a perfect conductor and a perfect
    insulator, at 15 gaps under the tips; with ``capsules``, a flat capsule (each contrast, 11
    gaps, its yaw fitted); with ``columns``, a vertical column through the water."""
    return dictionary(scene, spec=default_spec(columns=columns, capsules=capsules))


CAPSULE_AXIS_TOL = 0.15         # a capsule: its two short semi-axes within 15 % of each other ...
CAPSULE_TILT_DEG = 10.0         # ... and its long axis within 10 degrees of horizontal


def object_class(o) -> str | None:
    """The dictionary's class of a scene object ("sphere", "capsule", "column"), or None where the
    dictionary cannot express it: an ellipsoid or mesh (its inertia-equivalent ellipsoid, as the
    field models it) is a capsule if it is a flat prolate spheroid (CAPSULE_AXIS_TOL, CAPSULE_TILT_DEG)."""
    if o.shape == "sphere":
        return "sphere"
    if o.shape == "cylinder":
        return "column"
    ax = np.asarray(o.semi_axes_m, float)
    order = np.argsort(ax)[::-1]
    long_, s1, s2 = ax[order]
    if abs(s1 - s2) > CAPSULE_AXIS_TOL * max(s1, s2) or long_ < 1.3 * s1:
        return None
    u = o.rotation_matrix[:, order[0]]
    tilt = np.degrees(np.arcsin(min(1.0, abs(u[2]))))
    return "capsule" if tilt <= CAPSULE_TILT_DEG else None


def object_yaw_deg(o) -> float | None:
    """A capsule's yaw [deg] in [-90, 90): its long axis against the tank's x axis (modulo 180)."""
    if object_class(o) != "capsule":
        return None
    ax = np.asarray(o.semi_axes_m, float)
    u = o.rotation_matrix[:, int(np.argmax(ax))]
    return float((np.degrees(np.arctan2(u[1], u[0])) + 90.0) % 180.0 - 90.0)


def unmodelled(scene) -> list[str]:
    """One phrase per object of ``scene`` the dictionary cannot express, naming what is not modelled."""
    out = []
    for o in scene.objects:
        if object_class(o) is not None:
            continue
        what = f"mesh {o.mesh_file}" if o.shape == "mesh" and o.mesh_file else o.shape
        out.append(f"{o.name!r} ({what}: its equivalent ellipsoid is not a flat capsule)")
    return out


@dataclass(frozen=True)
class MapConfig:
    controller: str = "information"
    max_objects: int = 10
    max_steps: int = 150                 # readings at most (a raster visits its own points)
    raster_spacing_m: float = 0.020      # 11 x 11 points over the +/-100 mm of a 200 mm workspace
    n_options: int = 16                  # the paper's 16 options (stay + 15 drawn) ...
    move_half_side_m: float = 0.025      # ... in a 50 mm square (the paper's 20 mm is for one target)
    min_steps: int = 20
    stop_nats: float = 0.05              # stop once no option is expected to tell this much
    refit_every: int = 10
    grid_step_m: float = 0.003           # candidate objects for the fit
    explore_step_m: float = 0.006        # candidate objects for the information gain
    margin_m: float = 0.020              # candidates this far beyond the workspace
    false_alarm: float = em.FALSE_ALARM  # probability of a spurious object per map under the noise model
    model_error: float = em.MODEL_ERROR  # the dictionary's relative error, added to the noise
    reach_m: float = em.REACH_M          # the explored area: the readings' bounding box grown by this
    match_mm: float = 15.0               # precision/recall threshold (the paper's failure distance)
    ospa_cutoff_mm: float = 20.0

    def __post_init__(self):
        if self.controller not in MAP_CONTROLLERS:
            raise ValueError(f"MapConfig.controller must be one of {MAP_CONTROLLERS}, got {self.controller!r}")
        for name in ("max_objects", "max_steps", "n_options", "refit_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"MapConfig.{name} must be >= 1, got {getattr(self, name)!r}")


@dataclass
class MapResult:
    objects: list
    path_m: np.ndarray
    readings_v: np.ndarray
    steps: int
    atoms: object = field(repr=False, default=None)
    gains: list = field(default_factory=list)
    rejected: list = field(default_factory=list)     # (xy_m, reason): fitted, not reported
    warnings: list = field(default_factory=list)

    def explored_box_m(self, config=None):
        return em.explored_box(self.path_m, (config or MapConfig()).reach_m)

    def to_json(self, truth_xy_m=None, *, config: MapConfig = MapConfig(), truth: list | None = None) -> dict:
        """``truth_xy_m``: (T, 2) [m] the objects' positions, for the score; ``truth``: their
        :func:`truth_objects`, for the score of class, size and yaw too."""
        objs = [object_json(o, self.atoms) for o in sorted(self.objects, key=lambda o: -abs(o.amplitude))]
        out = {"objects": objs, "steps": int(self.steps), "controller": config.controller,
               "dictionary": getattr(self.atoms, "reference", ""),
               "path_mm": (self.path_m * 1e3).round(3).tolist(),
               "explored_mm": [round(v * 1e3, 3) for v in self.explored_box_m(config)],
               "not_reported": [{"x_mm": float(xy[0]) * 1e3, "y_mm": float(xy[1]) * 1e3, "reason": why}
                                for xy, why in self.rejected],
               "warnings": list(self.warnings)}
        if truth_xy_m is not None:
            out["score"] = score(np.array([[o["x_mm"], o["y_mm"]] for o in objs]).reshape(-1, 2),
                                 np.asarray(truth_xy_m, float) * 1e3, config, found=objs, truth=truth)
        return out


def _finite(v, scale=1.0):
    """A float for JSON: None where it is not finite."""
    if v is None:
        return None
    v = float(v) * scale
    return v if np.isfinite(v) else None


def object_json(o, atoms) -> dict:
    """One found object as JSON: position and sd, class (sphere, capsule, column), material (the
    atom's contrast), P(class), diameter and depth with their sd, a capsule's aspect and yaw with
    its sd (estimator.mapping.identify)."""
    e = atoms.entries[o.level]
    kind, material = em.class_name(e, o.amplitude)
    ident = o.identity or {}
    sd = np.sqrt(np.diag(o.cov_m2))
    d = ident.get("diameter_m", em.object_size_m(e, o.amplitude))
    yaw = ident.get("yaw_rad")
    return {"class": kind, "material": material, "p_class": _finite(ident.get("p_class")),
            "x_mm": float(o.xy_m[0]) * 1e3, "y_mm": float(o.xy_m[1]) * 1e3,
            "sd_mm": o.sd_m() * 1e3, "sd_x_mm": float(sd[0]) * 1e3, "sd_y_mm": float(sd[1]) * 1e3,
            "diameter_mm": _finite(d, 1e3), "diameter_sd_mm": _finite(ident.get("diameter_sd_m"), 1e3),
            "depth_mm": None if kind == "column" else _finite(ident.get("depth_m", e.depth_m), 1e3),
            "depth_sd_mm": None if kind == "column" else _finite(ident.get("depth_sd_m"), 1e3),
            "depth_resolved": bool(o.depth_resolved),
            "aspect": _finite(e.aspect) if e.has_yaw else None,
            "yaw_deg": _finite(np.degrees(yaw)) if yaw is not None else None,
            "yaw_sd_deg": _finite(np.degrees(ident["yaw_sd_rad"])) if ident.get("yaw_sd_rad") is not None else None,
            "fisher_sd": _fisher_json(o),
            "amplitude": float(o.amplitude), "atom": {"kind": e.kind, "material": e.material,
                                                      "diameter_mm": _finite(e.diameter_m, 1e3),
                                                      "depth_mm": _finite(e.depth_m, 1e3)}}


def _fisher_json(o) -> dict | None:
    """The Fisher sd (the noise model's, readings independent) that the reported sd replaced where it was
    smaller (estimator.map_model.spatial_covariance), for comparison; None if the sd are the Fisher sd."""
    f = o.fisher
    if not f:
        return None
    sd = np.sqrt(np.clip(np.diag(f["cov_m2"]), 0.0, None))
    return {"sd_x_mm": _finite(sd[0], 1e3), "sd_y_mm": _finite(sd[1], 1e3),
            "yaw_sd_deg": _finite(np.degrees(f["yaw_sd_rad"])) if np.isfinite(f["yaw_sd_rad"]) else None}


def truth_objects(scene) -> list[dict]:
    """Each scene object's class (object_class; None where the dictionary cannot express it),
    diameter [mm] (a sphere's or column's; a capsule's short axis, twice its middle semi-axis) and yaw."""
    out = []
    for o in scene.objects:
        cls = object_class(o)
        if o.shape in ("sphere", "cylinder"):
            d = 2e3 * o.radius_m
        else:
            d = 2e3 * float(np.sort(np.asarray(o.semi_axes_m))[1])
        out.append({"name": o.name, "class": cls, "diameter_mm": d, "yaw_deg": object_yaw_deg(o),
                    "conductor": bool(o.conductivity_s_per_m > scene.water_conductivity_s_per_m)})
    return out


def score(found_mm, truth_mm, config: MapConfig = MapConfig(), *, found=None, truth=None) -> dict:
    pr = em.precision_recall(found_mm, truth_mm, threshold=config.match_mm)
    out = {"ospa_mm": em.ospa(found_mm, truth_mm, cutoff=config.ospa_cutoff_mm),
           "ospa_cutoff_mm": config.ospa_cutoff_mm, "threshold_mm": config.match_mm,
           "precision": _finite(pr["precision"]), "recall": _finite(pr["recall"]), "matched": pr["matched"],
           "found": int(len(np.reshape(found_mm, (-1, 2)))), "truth": int(len(np.reshape(truth_mm, (-1, 2)))),
           "mean_error_mm": _finite(pr["mean_error"])}
    if found is not None and truth is not None and pr["pairs"]:
        cls, mat, derr, yerr = [], [], [], []
        for i, j, _ in pr["pairs"]:
            f, t = found[i], truth[j]
            cls.append(f["class"] == t["class"])
            mat.append((f["material"] == "conductor") == t["conductor"])
            if f["diameter_mm"] is not None and f["class"] == t["class"]:
                derr.append(abs(f["diameter_mm"] - t["diameter_mm"]) / t["diameter_mm"])
            if f["yaw_deg"] is not None and t["yaw_deg"] is not None:
                yerr.append(abs((f["yaw_deg"] - t["yaw_deg"] + 90.0) % 180.0 - 90.0))
        out.update(class_right=float(np.mean(cls)), material_right=float(np.mean(mat)),
                   diameter_error_median=_finite(np.median(derr)) if derr else None,
                   yaw_error_deg_median=_finite(np.median(yerr)) if yerr else None)
    return out


def run_map(backend, scene, atoms, rng: np.random.Generator, config: MapConfig = MapConfig(),
            recorder=None) -> MapResult:
    """Explore with ``backend`` and fit the map (module docstring). ``recorder``: an
    electrolocation.estimator.recorder.Recorder for the carriage, readings and path."""
    rec = recorder or NullRecorder()
    ws = backend.limits
    sigma, rail = scene.amplifier.noise_v, scene.amplifier.rail_v
    fine = em.candidate_grid(ws, config.grid_step_m, config.margin_m)
    coarse = em.candidate_grid(ws, config.explore_step_m, 0.0)      # what the explorer wants to know
    clock0 = backend.clock_s
    rec.set_time(0, 0.0)
    rec.scene(scene, backend)
    here = np.asarray(backend.position(), float)
    rec.carriage(here, backend)
    raster = em.raster_path(ws, config.raster_spacing_m) if config.controller == "raster" else None
    if raster is not None:
        here = np.asarray(backend.move_to(raster[0]), float)
    path, z, rows_fine, sum_sq = [], [], [], np.zeros((len(atoms.screen), len(coarse)))
    found: list = []
    gains: list = []
    limit = len(raster) if raster is not None else config.max_steps
    for step in range(1, limit + 1):
        meas = backend.measure(1)
        rec.set_time(step, backend.clock_s - clock0)
        rec.reading(meas)
        path.append(here.copy())
        z.append(float(meas.mean_v))
        rows_fine.append(em.design(atoms, fine, here[None])[:, 0, :])
        sum_sq += em.design(atoms, coarse, here[None])[:, 0, :] ** 2
        if step == limit:
            break
        if raster is not None:
            target = raster[step]
        else:
            if step % config.refit_every == 0:
                found = em.fit_map(np.array(path), np.array(z), atoms, fine, sigma_v=sigma, rail_v=rail,
                                   max_objects=config.max_objects, false_alarm=config.false_alarm,
                                   model_error=config.model_error, reach_m=config.reach_m,
                                   design_matrix=np.stack(rows_fine, axis=1), refine_each=False)
            variances = 1.0 / (1.0 / em.PRIOR_AMPLITUDE ** 2 + sum_sq / sigma ** 2)
            options = make_options(here, ws, rng, n=config.n_options, half_side_m=config.move_half_side_m)
            ig = em.information_gain(options, atoms, coarse, variances, found, sigma_v=sigma)
            best = int(np.argmax(ig))
            gains.append(float(ig[best]))
            rec.options(options, best, None)
            if step >= config.min_steps and ig[best] < config.stop_nats:
                break
            target = options[best]
        here = np.asarray(backend.move_to(target), float)
        rec.set_time(step, backend.clock_s - clock0)
        rec.carriage(here, backend)
        rec.path(np.array(path + [here]))
    rejected: list = []
    found = em.fit_map(np.array(path), np.array(z), atoms, fine, sigma_v=sigma, rail_v=rail,
                       max_objects=config.max_objects, false_alarm=config.false_alarm,
                       model_error=config.model_error, reach_m=config.reach_m,
                       design_matrix=np.stack(rows_fine, axis=1), notes=rejected)
    warn = []
    if unmodelled(scene):
        warn.append("the map's dictionary has spheres, flat capsules and vertical columns only; not modelled: "
                    + ", ".join(unmodelled(scene)) + " (each is fitted as the atoms that explain its reading best)")
    return MapResult(found, np.array(path), np.array(z), len(z), atoms, gains, rejected, warn)


def run_scene(backend, scene):
    """The scene as this run placed it (a target scene's first object moved by its placement
    error, twin.realism), for the score; ``scene`` itself for a backend without one."""
    rig = getattr(backend, "rig", None)
    placed = getattr(rig, "scene", None)
    return placed if placed is not None and len(placed.objects) == len(scene.objects) else scene


def truth_xy_m(scene) -> np.ndarray:
    return np.array([o.position_m[:2] for o in scene.objects], float).reshape(-1, 2)


# ------------------------------------------------------------------------------------ pictures

def plot_map(result: MapResult, scene, path, *, title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    ws = scene.workspace
    ax.add_patch(Rectangle((ws.x_min_m * 1e3, ws.y_min_m * 1e3), (ws.x_max_m - ws.x_min_m) * 1e3,
                           (ws.y_max_m - ws.y_min_m) * 1e3, fill=False, ls=":", color="grey"))
    for o in scene.objects:
        conductor = o.conductivity_s_per_m > scene.water_conductivity_s_per_m
        ax.add_patch(Circle((o.position_m[0] * 1e3, o.position_m[1] * 1e3), o.radius_m * 1e3,
                            color="goldenrod" if conductor else "tan", alpha=0.45, lw=0))
    bx = np.array(result.explored_box_m()) * 1e3
    ax.add_patch(Rectangle((bx[0], bx[2]), bx[1] - bx[0], bx[3] - bx[2], fill=False, ls="--", color="tab:green",
                           lw=0.8, label="explored area (readings + 20 mm reach)"))
    p = result.path_m * 1e3
    ax.plot(p[:, 0], p[:, 1], "-", color="0.55", lw=0.7)
    ax.plot(p[:, 0], p[:, 1], ".", color="darkorange", ms=3, label=f"readings ({len(p)})")
    from matplotlib.patches import Ellipse
    for k, o in enumerate(result.objects):
        ax.plot(o.xy_m[0] * 1e3, o.xy_m[1] * 1e3, "x", color="tab:blue", ms=9, mew=2,
                label="found (95 % ellipse; its class and size dashed)" if k == 0 else None)
        j = object_json(o, result.atoms)
        if j["diameter_mm"] is not None:          # the estimated object to scale, and what it is
            d = j["diameter_mm"]
            if j["class"] == "capsule":
                ax.add_patch(Ellipse((j["x_mm"], j["y_mm"]), d * j["aspect"], d, angle=j["yaw_deg"] or 0.0,
                                     fill=False, ls="--", color="tab:blue", lw=0.8))
            else:
                ax.add_patch(Circle((j["x_mm"], j["y_mm"]), d / 2, fill=False, ls="--", color="tab:blue", lw=0.8))
            ax.annotate(f"{j['material'][:4]}. {j['class']} {d:.0f} mm", (j["x_mm"], j["y_mm"]),
                        xytext=(6, -10), textcoords="offset points", fontsize=6, color="tab:blue")
        e = covariance_ellipse(o.xy_m, o.cov_m2)
        if e is not None:
            ax.plot(e[:, 0] * 1e3, e[:, 1] * 1e3, color="tab:blue", lw=1)
    ax.plot([], [], "o", color="tan", alpha=0.6, label="truth (drawn to size)")
    ax.set_xlim(min(bx[0], ws.x_min_m * 1e3) - 10, max(bx[1], ws.x_max_m * 1e3) + 10)
    ax.set_ylim(min(bx[2], ws.y_min_m * 1e3) - 10, max(bx[3], ws.y_max_m * 1e3) + 10)
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def log_map(recorder, result: MapResult, scene) -> None:
    """The truth (one batch, ``truth/objects``) and each found object as its own entity
    (``found/<k>``, with its 95 % ellipse at ``found/<k>/ellipse``), static, in a RerunRecorder's stream."""
    import rerun as rr

    from electrolocation.lab import rerun_scene as rs
    rec = recorder.rec
    t = truth_xy_m(scene)
    rec.log(rs.TRUTH_OBJECTS, rr.Points2D(t, colors=[(220, 30, 30, 255)], radii=[-6.0],
                                          labels=[o.name for o in scene.objects]), static=True)
    for k, o in enumerate(result.objects):
        rec.log(f"{rs.FOUND}/{k}", rr.Points2D([o.xy_m], colors=[(30, 90, 220, 255)], radii=[-6.0],
                                               labels=[f"#{k} {o.amplitude:+.2f}, sd {o.sd_m() * 1e3:.1f} mm"]),
                static=True)
        e = covariance_ellipse(o.xy_m, o.cov_m2)
        if e is not None:
            rec.log(f"{rs.FOUND}/{k}/ellipse", rr.LineStrips2D([e], colors=[(30, 90, 220, 255)], radii=[-1.0]),
                    static=True)
