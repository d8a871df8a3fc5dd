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

MAP_REFERENCE_D_M = 0.0127           # the dictionary's reference diameter (electrolocation.twin.images.MAP_REFERENCE_DIAMETER_M)

MAP_CONTROLLERS = ("information", "raster")
SPHERE_DEPTHS_M = (0.0075, 0.009, 0.0105, 0.012, 0.014, 0.017, 0.020, 0.024, 0.029, 0.035, 0.044, 0.055)   # centres below the tips, ~15-25 % apart
MODELLED_SHAPES = ("sphere", "cylinder")      # what the dictionary can express (a cylinder is a vertical column)


def map_dictionary(scene, *, columns: bool = True):
    """The map's dictionary for ``scene``'s water and electrodes: a 12.7 mm perfect-conductor sphere
    at each of SPHERE_DEPTHS_M below the tips (electrolocation.twin.images.map_atoms) and, with
    ``columns``, a 12.7 mm perfect-conductor vertical column through the water (its image from the
    same field model, linear, gain applied, no rails)."""
    from dataclasses import replace

    from electrolocation.models.scene import ImageGrid, SceneObject
    from electrolocation.twin.images import MAP_REFERENCE_DIAMETER_M, MAP_REFERENCE_SIGMA_S_PER_M, map_atoms, model_image
    spheres = map_atoms(scene, depths_below_tips_m=SPHERE_DEPTHS_M)
    if not columns:
        return replace(spheres, kinds=("sphere",) * len(spheres.depths_m))
    col = SceneObject(name="reference column", shape="cylinder", position_m=(0.0, 0.0, -scene.water_depth_m / 2),
                      radius_m=MAP_REFERENCE_DIAMETER_M / 2, conductivity_s_per_m=MAP_REFERENCE_SIGMA_S_PER_M)
    s = replace(scene, objects=(col,), task="target", clutter=(), name=f"{scene.name} (map column reference)",
                image_grid=ImageGrid(0.12, 0.002))
    image = model_image(s, off_grid="baseline", linear=True)
    return replace(spheres, depths_m=spheres.depths_m + (float("nan"),), images=spheres.images + (image,),
                   kinds=("sphere",) * len(spheres.depths_m) + ("column",),
                   reference=spheres.reference + "; a 12.7 mm perfect-conductor column through the water")


def unmodelled(scene) -> list[str]:
    """One phrase per object of ``scene`` the dictionary cannot express (its shape)."""
    return [f"{o.name!r} ({o.shape})" for o in scene.objects if o.shape not in MODELLED_SHAPES]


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

    def to_json(self, truth_xy_m=None, *, config: MapConfig = MapConfig()) -> dict:
        objs = []
        for o in sorted(self.objects, key=lambda o: -abs(o.amplitude)):
            kind = self.atoms.kind(o.level)
            sd = np.sqrt(np.diag(o.cov_m2))
            if kind == "column":        # a 2-D dipole: strength ~ contrast a^2, contrast +1 / -1 (conductor / insulator)
                diameter = 1e3 * MAP_REFERENCE_D_M * float(np.sqrt(abs(o.amplitude)))
                depth, strength = None, None
            else:
                strength = float(o.amplitude * self.atoms.strength_m3) * 1e9
                chi = 1.0 if o.amplitude > 0 else 0.5    # a perfect conductor / insulator (Eq. 1 bounds)
                diameter = 2.0 * float((abs(strength) / chi) ** (1 / 3))
                depth = float(self.atoms.depths_m[o.level]) * 1e3
            objs.append({"class": kind, "x_mm": float(o.xy_m[0]) * 1e3, "y_mm": float(o.xy_m[1]) * 1e3,
                         "sd_mm": o.sd_m() * 1e3, "sd_x_mm": float(sd[0]) * 1e3, "sd_y_mm": float(sd[1]) * 1e3,
                         "depth_mm": depth, "depth_resolved": o.depth_resolved,
                         "contrast": "conductor" if o.amplitude > 0 else "insulator", "strength_mm3": strength,
                         "diameter_mm_if_ideal": diameter})
        out = {"objects": objs, "steps": int(self.steps), "controller": config.controller,
               "path_mm": (self.path_m * 1e3).round(3).tolist(),
               "explored_mm": [round(v * 1e3, 3) for v in self.explored_box_m(config)],
               "not_reported": [{"x_mm": float(xy[0]) * 1e3, "y_mm": float(xy[1]) * 1e3, "reason": why}
                                for xy, why in self.rejected],
               "warnings": list(self.warnings)}
        if truth_xy_m is not None:
            out["score"] = score(np.array([[o["x_mm"], o["y_mm"]] for o in objs]).reshape(-1, 2),
                                 np.asarray(truth_xy_m, float) * 1e3, config)
        return out


def score(found_mm, truth_mm, config: MapConfig = MapConfig()) -> dict:
    pr = em.precision_recall(found_mm, truth_mm, threshold=config.match_mm)
    return {"ospa_mm": em.ospa(found_mm, truth_mm, cutoff=config.ospa_cutoff_mm),
            "ospa_cutoff_mm": config.ospa_cutoff_mm, "threshold_mm": config.match_mm,
            "precision": pr["precision"], "recall": pr["recall"], "matched": pr["matched"],
            "found": int(len(np.reshape(found_mm, (-1, 2)))), "truth": int(len(np.reshape(truth_mm, (-1, 2)))),
            "mean_error_mm": pr["mean_error"]}


def run_map(backend, scene, atoms, rng: np.random.Generator, config: MapConfig = MapConfig(),
            recorder=None) -> MapResult:
    """Explore with ``backend`` and fit the map (module docstring). ``recorder``: an
    electrolocation.estimator.recorder.Recorder for the carriage, readings and path."""
    from electrolocation.estimator.recorder import NullRecorder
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
    path, z, rows_fine, sum_sq = [], [], [], np.zeros((len(atoms.depths_m), len(coarse)))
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
            from electrolocation.estimator.controllers import make_options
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
        warn.append("the map's dictionary has spheres and vertical columns only; not modelled: "
                    + ", ".join(unmodelled(scene)) + " (each is fitted as the atoms that explain its reading best)")
    return MapResult(found, np.array(path), np.array(z), len(z), atoms, gains, rejected, warn)


def truth_xy_m(scene) -> np.ndarray:
    return np.array([o.position_m[:2] for o in scene.objects], float).reshape(-1, 2)


# ------------------------------------------------------------------------------------ pictures

def plot_map(result: MapResult, scene, path, *, title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    from electrolocation.lab.recording import covariance_ellipse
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
    for k, o in enumerate(result.objects):
        ax.plot(o.xy_m[0] * 1e3, o.xy_m[1] * 1e3, "x", color="tab:blue", ms=9, mew=2,
                label="found (95 % ellipse)" if k == 0 else None)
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
    from electrolocation.lab.recording import covariance_ellipse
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
