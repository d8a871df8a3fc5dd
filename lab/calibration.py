"""Fitting a scene to a recorded electric image by maximum likelihood (``electrolocate calibrate``).

An image (paper V-C) holds, at each grid point, the mean and the sample variance of n readings
taken with the carriage at ``truth - (x_s, y_s)``. For a scene, each reading is
clip(G (s + b) + e, -rail, rail) with s the field solver's signal at that carriage position, b the
sensors' misalignment baseline and e ~ N(0, sd^2), sd = hypot(G sd_in, sd_out). So each cell's mean
is the mean of n draws of a clipped normal, whose mean m and variance v are closed forms, and
(n - 1) S^2 / v is chi-squared with n - 1 degrees of freedom. The negative log-likelihood of the
whole image sums, over the cells,

    (ave - m)^2 / (2 v / n) + log(v / n) / 2            (the cell's mean)
  + (n - 1) S^2 / (2 v) + (n - 1) log(v) / 2            (its sample variance)

and a cell whose every reading was at a rail contributes n log P(reading at that rail) instead.
It is minimised over the free parameters with ``scipy.optimize.minimize`` (Powell, then L-BFGS-B, within bounds);
the uncertainties are the square roots of the diagonal of the inverse Hessian (central
differences), and a parameter the image cannot resolve is said: at a bound, strongly correlated
with another (|r| > 0.9), or with a Hessian that is not positive definite.

Parameters, by the scene file's own dotted keys: ``amplifier.gain``, ``amplifier.input_noise_uv``,
``amplifier.output_noise_mv``, ``target.x_mm``, ``target.y_mm``, ``target.z_mm``,
``target.diameter_mm``, ``target.conductivity_us_per_cm``,
``imperfections.sensor_misalignment_um``, ``electrodes.depth_mm``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from datetime import date
from pathlib import Path

import numpy as np

from electrolocation.estimator.backend import UsageError
from electrolocation.models.scene import Scene, parse_scene
from electrolocation.twin.field import FieldModel

_SQRT_2PI = math.sqrt(2 * math.pi)


def _target(scene: Scene):
    return scene.objects[0]


def _move_target(scene: Scene, axis: int, mm: float) -> Scene:
    t = _target(scene)
    pos = list(t.position_m)
    pos[axis] = mm * 1e-3
    return replace(scene, objects=(replace(t, position_m=tuple(pos)), *scene.objects[1:]))


def _resize_target(scene: Scene, mm: float) -> Scene:
    t = _target(scene)
    return replace(scene, objects=(replace(t, radius_m=mm * 0.5e-3), *scene.objects[1:]))


def _target_conductivity(scene: Scene, us: float) -> Scene:
    t = _target(scene)
    return replace(scene, objects=(replace(t, conductivity_s_per_m=us * 1e-4, material=None), *scene.objects[1:]))


@dataclass(frozen=True)
class Param:
    """A fittable scene value, in the scene file's units, and where it lives in the file."""

    key: str
    get: object            # (Scene) -> value
    set: object            # (Scene, value) -> Scene
    bounds: object         # (Scene, value0) -> (lo, hi)
    log: bool = False      # fitted in log space (a scale factor)
    scale: float = 1.0     # a typical step, for the optimiser's units


PARAMS = {p.key: p for p in (
    Param("amplifier.gain", lambda s: s.amplifier.gain, lambda s, v: s.with_amplifier(gain=float(v)),
          lambda s, v: (v / 20, v * 20), log=True, scale=0.05),
    Param("amplifier.input_noise_uv", lambda s: s.amplifier.input_noise_v * 1e6,
          lambda s, v: s.with_amplifier(input_noise_v=float(v) * 1e-6), lambda s, v: (0.0, 100.0), scale=0.05),
    Param("amplifier.output_noise_mv", lambda s: s.amplifier.output_noise_v * 1e3,
          lambda s, v: s.with_amplifier(output_noise_v=float(v) * 1e-3), lambda s, v: (1.0, 5000.0), scale=20.0),
    Param("target.x_mm", lambda s: _target(s).position_m[0] * 1e3, lambda s, v: _move_target(s, 0, v),
          lambda s, v: (v - 20.0, v + 20.0), scale=0.5),
    Param("target.y_mm", lambda s: _target(s).position_m[1] * 1e3, lambda s, v: _move_target(s, 1, v),
          lambda s, v: (v - 20.0, v + 20.0), scale=0.5),
    Param("target.z_mm", lambda s: _target(s).position_m[2] * 1e3, lambda s, v: _move_target(s, 2, v),
          lambda s, v: (v - 15.0, min(v + 15.0, -s.electrodes.depth_m * 1e3 - _target(s).radius_m * 1e3 - 0.1)),
          scale=0.5),
    Param("target.diameter_mm", lambda s: _target(s).radius_m * 2e3, lambda s, v: _resize_target(s, v),
          lambda s, v: (v / 3, v * 3), log=True, scale=0.02),
    Param("target.conductivity_us_per_cm", lambda s: max(_target(s).conductivity_s_per_m * 1e4, 1e-9),
          lambda s, v: _target_conductivity(s, v), lambda s, v: (1e-9, 1e12), log=True, scale=0.5),
    Param("imperfections.sensor_misalignment_um", lambda s: s.imperfections.sensor_misalignment_m * 1e6,
          lambda s, v: replace(s, imperfections=replace(s.imperfections, enabled=True,
                                                        sensor_misalignment_m=float(v) * 1e-6)),
          lambda s, v: (-200.0, 200.0), scale=1.0),
    Param("electrodes.depth_mm", lambda s: s.electrodes.depth_m * 1e3,
          lambda s, v: replace(s, electrodes=replace(s.electrodes, depth_m=float(v) * 1e-3)),
          lambda s, v: (max(v - 20.0, 1.0), v + 20.0), scale=0.5),
)}
DEFAULT_FREE = ("amplifier.gain", "amplifier.output_noise_mv", "target.x_mm", "target.y_mm", "target.z_mm",
                "imperfections.sensor_misalignment_um")


def parse_free(text: str | None) -> tuple[str, ...]:
    """``--free KEY,KEY`` -> the keys, or a UsageError naming the unknown ones."""
    if not text:
        return DEFAULT_FREE
    keys = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in keys if k not in PARAMS]
    if bad or not keys:
        raise UsageError(f"--free: unknown parameter(s) {bad or [text]}; choose from {', '.join(PARAMS)}")
    return keys


def clipped_moments(mu, sd, rail):
    """Mean and variance of clip(N(mu, sd^2), -rail, rail), elementwise."""
    from scipy.special import ndtr               # imported when used: scipy.special costs a CLI 0.4-0.8 s
    sd = np.maximum(sd, 1e-12)
    a, b = (-rail - mu) / sd, (rail - mu) / sd
    pa, pb = ndtr(a), ndtr(b)
    fa, fb = np.exp(-0.5 * a * a) / _SQRT_2PI, np.exp(-0.5 * b * b) / _SQRT_2PI
    inside = pb - pa
    m = -rail * pa + rail * (1 - pb) + mu * inside + sd * (fa - fb)
    m2 = rail ** 2 * (pa + 1 - pb) + mu ** 2 * inside + 2 * mu * sd * (fa - fb) + sd ** 2 * (inside + a * fa - b * fb)
    return m, np.maximum(m2 - m * m, 0.0)


def misalignment_baseline_v(scene: Scene) -> float:
    """The input-referred baseline of the scene's sensor misalignment (twin.realism's geometry)."""
    m = scene.imperfections.sensor_misalignment_m if scene.imperfections.enabled else 0.0
    if not m:
        return 0.0
    f = FieldModel(scene)
    o = scene.electrodes.offsets_m()
    half = np.array([0.5 * m, 0.0, 0.0])
    ep, en = o["emitter_pos"], o["emitter_neg"]
    return float(f.potential(o["sensor_a"] + half, ep, en) - f.potential(o["sensor_b"] - half, ep, en))


class ImageFit:
    """The likelihood of a recorded image under a scene, as a function of the free parameters."""

    def __init__(self, scene: Scene, image, free, *, n_readings: int | None = None):
        self.scene0 = scene
        self.free = tuple(free)
        self.params = [PARAMS[k] for k in self.free]
        n = int(n_readings or image.n_readings or 10)
        if n < 2:
            raise UsageError(f"the image holds {n} reading(s) a point; a fit needs at least 2 (its variance)")
        self.n = n
        gx, gy = np.meshgrid(image.x_m, image.y_m, indexing="ij")
        rel = np.column_stack([gx.ravel(), gy.ravel()])
        self.carriage_m = scene.truth_xy_m[None, :] - rel          # where the carriage stood
        self.ave = image.ave_v.ravel()
        self.var = image.var_v.ravel()
        self.rail = scene.amplifier.rail_v
        self.at_rail = np.abs(self.ave) >= self.rail - 1e-6
        self.x0 = np.array([self._to_x(p, p.get(scene), p.get(scene)) for p in self.params])
        self.value0 = np.array([p.get(scene) for p in self.params])
        self.bounds = []
        for p, v0 in zip(self.params, self.value0):
            lo, hi = p.bounds(scene, v0)
            self.bounds.append((self._to_x(p, lo, v0), self._to_x(p, hi, v0)))

    @staticmethod
    def _to_x(p: Param, value: float, value0: float) -> float:
        if p.log:
            return math.log(max(value, 1e-300) / max(value0, 1e-300)) / p.scale
        return (value - value0) / p.scale

    def values(self, x) -> np.ndarray:
        return np.array([v0 * math.exp(xi * p.scale) if p.log else v0 + xi * p.scale
                         for p, v0, xi in zip(self.params, self.value0, x)])

    def scene_at(self, x) -> Scene:
        s = self.scene0
        for p, v in zip(self.params, self.values(x)):
            s = p.set(s, v)
        return s

    def moments(self, scene: Scene):
        sig = FieldModel(scene).carriage_signal_v(self.carriage_m) + misalignment_baseline_v(scene)
        amp = scene.amplifier
        return clipped_moments(amp.gain * sig, amp.noise_v, self.rail) + (amp.gain * sig, amp.noise_v)

    def nll(self, x) -> float:
        try:
            m, v, mu, sd = self.moments(self.scene_at(x))
        except ValueError:
            return 1e300
        n, free = self.n, ~self.at_rail
        v = np.maximum(v, (1e-3 * sd) ** 2 + 1e-12)
        out = np.sum((self.ave[free] - m[free]) ** 2 / (2 * v[free] / n) + 0.5 * np.log(v[free] / n))
        out += np.sum((n - 1) * self.var[free] / (2 * v[free]) + 0.5 * (n - 1) * np.log(v[free]))
        if self.at_rail.any():
            from scipy.special import log_ndtr
            hi = self.ave[self.at_rail] > 0
            z = (mu[self.at_rail] - self.rail) / sd
            zl = (-self.rail - mu[self.at_rail]) / sd
            out -= n * np.sum(np.where(hi, log_ndtr(z), log_ndtr(zl)))
        return float(out) if np.isfinite(out) else 1e300

    def residual(self, scene: Scene) -> float:
        """rms of (ave - m) / sqrt(v / n) over the cells off the rails: about 1 for a scene that
        explains the image down to its noise."""
        m, v, _, _ = self.moments(scene)
        free = ~self.at_rail
        z = (self.ave[free] - m[free]) / np.sqrt(np.maximum(v[free], 1e-12) / self.n)
        return float(np.sqrt(np.mean(z * z)))

    def hessian(self, x, h: float = 0.05) -> np.ndarray:
        k = len(x)
        H = np.zeros((k, k))
        f0 = self.nll(x)
        for i in range(k):
            for j in range(i, k):
                ei, ej = np.eye(k)[i] * h, np.eye(k)[j] * h
                if i == j:
                    H[i, i] = (self.nll(x + ei) - 2 * f0 + self.nll(x - ei)) / h ** 2
                else:
                    H[i, j] = H[j, i] = (self.nll(x + ei + ej) - self.nll(x + ei - ej) - self.nll(x - ei + ej)
                                         + self.nll(x - ei - ej)) / (4 * h * h)
        return H


@dataclass
class Calibration:
    scene: Scene                 # the fitted scene
    params: dict                 # key -> {"value", "sd"} (file units)
    residual: float
    warnings: list
    start_residual: float

    def to_json(self) -> dict:
        return {"params": self.params, "residual": round(self.residual, 4), "warnings": list(self.warnings)}


def calibrate(scene: Scene, image, *, free=DEFAULT_FREE) -> Calibration:
    """Fit ``free`` parameters of ``scene`` to ``image`` (module docstring)."""
    if scene.task != "target":
        raise UsageError(f"calibrate fits a target scene's image; {scene.name!r} is a {scene.task} scene")
    fit = ImageFit(scene, image, free)
    start = fit.residual(scene)
    # the gain first, alone (a scale factor: the likelihood is far from quadratic a factor 2 off)
    x0 = fit.x0.copy()
    if "amplifier.gain" in fit.free:
        i = fit.free.index("amplifier.gain")
        tries = [x0.copy() for _ in range(7)]
        for t, f in zip(tries, (0.3, 0.5, 0.7, 1.0, 1.4, 2.0, 3.0)):
            t[i] = math.log(f) / PARAMS["amplifier.gain"].scale
        x0 = min(tries, key=fit.nll)
    # derivative-free first (far from the optimum the saturated cells make the likelihood steep and
    # rough), then a gradient polish from there
    from scipy.optimize import minimize        # half a second to import: only when a fit runs
    res = minimize(fit.nll, x0, method="Powell", bounds=fit.bounds, options=dict(maxiter=20000, xtol=1e-4, ftol=1e-9))
    polished = minimize(fit.nll, res.x, method="L-BFGS-B", bounds=fit.bounds, options=dict(maxiter=500))
    if polished.fun <= res.fun:
        res = polished
    x = res.x
    values = fit.values(x)
    warnings = []
    if not res.success:
        warnings.append(f"the optimiser stopped early: {res.message}")
    H = fit.hessian(x)
    sds = np.full(len(x), np.nan)
    try:
        eig = np.linalg.eigvalsh(H)
        if eig.min() <= 0:
            raise np.linalg.LinAlgError("not positive definite")
        cov = np.linalg.inv(H)
        sd_x = np.sqrt(np.diag(cov))
        corr = cov / np.outer(sd_x, sd_x)
        for i in range(len(x)):
            for j in range(i + 1, len(x)):
                if abs(corr[i, j]) > 0.9:
                    warnings.append(f"{fit.free[i]} and {fit.free[j]} are correlated (r = {corr[i, j]:+.2f}): the "
                                    f"image resolves a combination of them, not each")
        for i, p in enumerate(fit.params):
            sds[i] = values[i] * sd_x[i] * p.scale if p.log else sd_x[i] * p.scale
    except np.linalg.LinAlgError:
        warnings.append("the image does not resolve every free parameter (the likelihood's curvature is not "
                        "positive definite); fix some with --free")
    for i, (lo, hi) in enumerate(fit.bounds):
        span = hi - lo
        if x[i] - lo < 1e-3 * span or hi - x[i] < 1e-3 * span:
            warnings.append(f"{fit.free[i]} stopped at a bound of its range ({values[i]:.6g}): the image does "
                            f"not pin it down")
    fitted = fit.scene_at(x)
    params = {k: {"value": float(v), "sd": (None if not np.isfinite(s) else float(s))}
              for k, v, s in zip(fit.free, values, sds)}
    return Calibration(scene=fitted, params=params, residual=fit.residual(fitted), warnings=warnings,
                       start_residual=start)


# --------------------------------------------------------------------------- the scene file

def calibrated_text(scene: Scene, cal: Calibration, *, image_path: str) -> str:
    """The scene file of the fitted scene: the original file's tables with the fitted keys set."""
    raw = tomllib.loads(scene.to_toml())
    raw.setdefault("scene", {})["name"] = f"{scene.name}-calibrated"
    raw["scene"]["description"] = f"{scene.description} (calibrated from {Path(image_path).name})".strip()
    target = raw["objects"][0]
    for key, fitted in cal.params.items():
        v = fitted["value"]
        table, _, name = key.partition(".")
        if table == "target":
            if name in ("x_mm", "y_mm", "z_mm"):
                pos = list(target["position_mm"]) + [None] * (3 - len(target["position_mm"]))
                pos[("x_mm", "y_mm", "z_mm").index(name)] = v
                target["position_mm"] = [p if p is not None else round(cal.scene.objects[0].position_m[2] * 1e3, 6)
                                         for p in pos]
            elif name == "diameter_mm":
                target["diameter_mm"] = v
            elif name == "conductivity_us_per_cm":
                target.pop("material", None)
                target["conductivity_us_per_cm"] = v
        else:
            raw.setdefault(table, {})[name] = v
            if table == "imperfections":
                raw[table]["enabled"] = True
    head = [f"# {raw['scene']['name']}: fitted by `electrolocate calibrate` on {date.today().isoformat()} to "
            f"{image_path}",
            f"# (residual {cal.residual:.2f}; 1 means the image is explained down to its noise)"]
    for key, fitted in cal.params.items():
        sd = "?" if fitted["sd"] is None else f"{fitted['sd']:.3g}"
        head.append(f"#   {key} = {fitted['value']:.6g} +/- {sd}")
    head += [f"#   warning: {w}" for w in cal.warnings]
    text = "\n".join(head) + "\n\n" + dump_toml(raw)
    parse_scene(text, source="<calibrated scene>")        # it must load
    return text


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(raw: dict) -> str:
    """A scene file's tables back to TOML (tables of values, and arrays of tables)."""
    out = []
    for name, table in raw.items():
        if isinstance(table, dict):
            out.append(f"[{name}]")
            out += [f"{k} = {_value(v)}" for k, v in table.items()]
            out.append("")
        elif isinstance(table, list) and table and all(isinstance(t, dict) for t in table):
            for t in table:
                out.append(f"[[{name}]]")
                out += [f"{k} = {_value(v)}" for k, v in t.items()]
                out.append("")
        else:
            out.insert(0, f"{name} = {_value(table)}")
    return "\n".join(out)
