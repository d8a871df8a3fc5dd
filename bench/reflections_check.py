"""An independent check of the tank's reflections (docs/physics.md, "The tank's surface and floor").

Written from the formulas, sharing no field code with electrolocation.twin (only the scene loader,
for the geometry, conductivities and the emitter current):

* the dipole level: point sources +k, -k and their images in the surface (z = 0) and floor
  (z = -D), the sphere's dipole p = chi a^3 E(c) in the total field at its centre, and p's images
  (the mirror of a dipole flips its z component; a double reflection translates it);
* the exact sphere: the Legendre series c_n (a / (d rho)) (a^2 / (d rho))^n P_n(cos gamma) for
  every (source image, sensor image) pair, summed with scipy's Legendre polynomials;
* the sphere polarised again by its own images: p = chi a^3 (E0 + G p), G the field of p's images
  at the centre (3 x 3, diagonal), solved for p.

For each built-in sphere scene in the mirrored tank, on the scene's image grid, it prints how much
the readings move from first-order mirrors (one reflection of the sources and of the response),
in the two metrics used in the project: the largest change over the grid as a fraction of the
image's peak, and the median change relative to each reading where the reading exceeds a tenth of
its peak (and the largest such relative change). Run: ``python bench/reflections_check.py``.
"""

from __future__ import annotations

import sys

import numpy as np
from scipy.special import eval_legendre

from electrolocation.models.scene import load_scene
from electrolocation.twin.field import emitter_current_a

SCENES = ("large-steel-fresh", "large-delrin-fresh", "small-steel-fresh", "small-delrin-fresh")
CONVERGED = 400        # reflections each side for the dipole term (its tail falls like 1 / R^2: ~1e-6 of the peak)
MULTI = 6              # reflections each side for the higher multipoles (their tail falls faster)
N_TERMS = 160          # Legendre orders for the exact sphere (x <= 0.75 on the grid: 0.75^160 ~ 1e-20)


def maps(order: int, depth: float):
    """Every image of the two planes with at most ``order`` reflections: (eps, shift) with
    z -> eps z + shift. An even count 2|m| is the translation by 2 m D; an odd count is the surface
    (m = 0) or the floor (m = -1) composed with translations."""
    out = []
    for m in range(-order, order + 1):
        if 2 * abs(m) <= order:
            out.append((1.0, 2.0 * m * depth))
        refl = 2 * m + 1 if m >= 0 else -2 * m - 1
        if refl <= order:
            out.append((-1.0, 2.0 * m * depth))
    return np.array(out)


def image(points, mp):
    """(G, ..., 3) the images of ``points`` under each map of ``mp``."""
    p = np.broadcast_to(points, (len(mp),) + np.shape(points)).copy()
    p[..., 2] = mp[:, 0].reshape((-1,) + (1,) * (p.ndim - 2)) * p[..., 2] + mp[:, 1].reshape((-1,) + (1,) * (p.ndim - 2))
    return p


def source_field(centre, ep, en, k, mp):
    """E at ``centre`` of +k at ep and -k at en (n, 3) with their images: (n, 3)."""
    e = np.zeros(ep.shape)
    for src, sign in ((ep, 1.0), (en, -1.0)):
        w = centre - image(src, mp)                                    # (G, n, 3)
        e += sign * k * (w / np.linalg.norm(w, axis=-1, keepdims=True) ** 3).sum(0)
    return e


def dipole_potential(p, centre, pts, mp):
    """The potential at (n, 3) ``pts`` of dipoles p (n, 3) at ``centre`` with their images."""
    out = np.zeros(len(pts))
    for eps, shift in mp:
        c_img = np.array([centre[0], centre[1], eps * centre[2] + shift])
        p_img = p * np.array([1.0, 1.0, eps])
        r = pts - c_img
        out += (p_img * r).sum(-1) / np.linalg.norm(r, axis=-1) ** 3
    return out


def image_coupling(centre, radius, depth, order: int = 4000) -> np.ndarray:
    """G (3,): the field at the centre of a unit dipole's images (x, y, z components, per unit of
    the same component; G is diagonal since every image lies on the vertical through the centre).
    A dipole q at distance R along z gives (3 (q.z) z - q) / R^3 at the centre."""
    g = np.zeros(3)
    for eps, shift in maps(order, depth):
        if eps == 1.0 and shift == 0.0:
            continue
        rz = eps * centre[2] + shift - centre[2]
        r3 = abs(rz) ** 3
        g += np.array([-1.0, -1.0, 2.0 * eps]) / r3
    return g


def higher_multipoles(centre, radius, coef, ep, en, pts, k, mp):
    """The exact sphere's n >= 2 terms at (n, 3) ``pts``, every (source image, point image) pair."""
    out = np.zeros(len(pts))
    n = np.arange(2, len(coef))
    for src, sign in ((ep, 1.0), (en, -1.0)):
        for s_img in image(src, mp):
            u = s_img - centre
            d = np.linalg.norm(u, axis=-1)
            for p_img in image(pts, mp):
                v = p_img - centre
                rho = np.linalg.norm(v, axis=-1)
                mu = np.clip((u * v).sum(-1) / (d * rho), -1.0, 1.0)
                x = radius ** 2 / (d * rho)
                terms = coef[2:, None] * x[None, :] ** n[:, None] * eval_legendre(n[:, None], mu[None, :])
                out += sign * k * radius / (d * rho) * terms.sum(0)
    return out


def readings(scene, *, order_dipole, order_multi, exact, self_consistent=False):
    o = scene.objects[0]
    c = np.asarray(o.position_m, float)
    a = o.radius_m
    sw, st = scene.water_conductivity_s_per_m, o.conductivity_s_per_m
    chi = (st - sw) / (st + 2 * sw) if np.isfinite(st) else 1.0
    k = emitter_current_a(scene) / (4 * np.pi * sw)
    offs = scene.electrodes.offsets_m()
    h = scene.image_grid.half_width_m
    ax = np.arange(-h, h + 1e-9, scene.image_grid.step_m)
    xx, yy = np.meshgrid(ax, ax, indexing="ij")
    car = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    ep, en = car + offs["emitter_pos"], car + offs["emitter_neg"]
    sa, sb = car + offs["sensor_a"], car + offs["sensor_b"]
    depth = scene.water_depth_m
    m1 = maps(order_dipole, depth)
    p = chi * a ** 3 * source_field(c, ep, en, k, m1)
    if self_consistent:
        p = p / (1.0 - chi * a ** 3 * image_coupling(c, a, depth))
    val = dipole_potential(p, c, sa, m1) - dipole_potential(p, c, sb, m1)
    if exact:
        nn = np.arange(N_TERMS + 1, dtype=float)
        coef = np.where(nn > 0, nn * (sw - st) / (nn * st + (nn + 1) * sw), 0.0) if np.isfinite(st) else -(nn > 0)
        m2 = maps(order_multi, depth)
        val = val + (higher_multipoles(c, a, coef, ep, en, sa, k, m2) - higher_multipoles(c, a, coef, ep, en, sb, k, m2))
    return val


def metrics(new, ref):
    peak = np.abs(ref).max()
    d = np.abs(new - ref)
    big = np.abs(ref) > 0.1 * peak
    rel = d[big] / np.abs(ref[big])
    return d.max() / peak, np.median(rel), rel.max(), peak


def main(names=SCENES) -> None:
    print("change from first-order mirrors: max |change| / peak, median and max |change| / |reading| where "
          "|reading| > 0.1 peak")
    print(f"{'scene':20s} {'model':8s} {'what':34s} {'of peak':>8s} {'median rel':>10s} {'max rel':>8s}")
    for name in names:
        sc = load_scene(name)
        if not sc.boundary_images:
            sc = sc.replace(boundary_images=True) if hasattr(sc, "replace") else sc
        noise = np.hypot(sc.amplifier.input_noise_v, sc.amplifier.output_noise_v / sc.amplifier.gain)
        for exact in (False, True):
            model = "exact" if exact else "Eq. 1"
            first = readings(sc, order_dipole=1, order_multi=1, exact=exact)
            conv = readings(sc, order_dipole=CONVERGED, order_multi=MULTI, exact=exact)
            scc = readings(sc, order_dipole=CONVERGED, order_multi=MULTI, exact=exact, self_consistent=True)
            for what, new, ref in (("to convergence", conv, first),
                                   ("+ self-consistent, vs first order", scc, first),
                                   ("self-consistent term alone", scc, conv)):
                a, b, c, peak = metrics(new, ref)
                print(f"{name:20s} {model:8s} {what:34s} {a:8.2%} {b:10.2%} {c:8.2%}")
            print(f"{'':20s} {model:8s} peak {peak * 1e6:.2f} uV; noise {noise * 1e6:.2f} uV "
                  f"(self-consistent term's largest change {np.abs(scc - conv).max() / noise:.2f} noise sd)")




def walls(names=SCENES, cells: int = 2) -> None:
    """The glass side walls (the scene's size_mm, the tank centred on the origin), insulating, by
    3-D point images: every point and its surface/floor images also mirrored in x -> x + 2 k W_x and
    x -> (2 k + 1) W_x - x (whole cells, |k| <= ``cells``), likewise in y. Only Eq. 1's term is
    mirrored in the walls (the multipoles' wall images, 0.6 m away, are a fraction a^2 / (d rho) ~
    0.02 of it). Prints the walls' change against the same sum without them, as a fraction of the
    Eq. 1 image's peak, and in volts (the twin's exact peak is larger: 2.2x for the 38.1 mm steel)."""
    def axis(w):
        return [(1.0, 2.0 * k * w) for k in range(-cells, cells + 1)] + \
               [(-1.0, (2.0 * k + 1.0) * w) for k in range(-cells, cells + 1)]

    for name in names:
        sc = load_scene(name)
        o = sc.objects[0]
        c = np.asarray(o.position_m, float)
        a = o.radius_m
        sw, st = sc.water_conductivity_s_per_m, o.conductivity_s_per_m
        chi = (st - sw) / (st + 2 * sw)
        k = emitter_current_a(sc) / (4 * np.pi * sw)
        offs = sc.electrodes.offsets_m()
        ax = sc.image_grid.axis_m()
        xx, yy = np.meshgrid(ax, ax, indexing="ij")
        car = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
        ep, en = car + offs["emitter_pos"], car + offs["emitter_neg"]
        sa, sb = car + offs["sensor_a"], car + offs["sensor_b"]
        mz = maps(CONVERGED, sc.water_depth_m)
        wx, wy = sc.tank_size_m
        hmaps = [(ex, sx, ey, sy) for ex, sx in axis(wx) for ey, sy in axis(wy)]

        def hmap(p, ex, sx, ey, sy):
            q = p.copy()
            q[..., 0] = ex * p[..., 0] + sx
            q[..., 1] = ey * p[..., 1] + sy
            return q

        def reading(with_walls):
            hm = hmaps if with_walls else [(1.0, 0.0, 1.0, 0.0)]
            e = np.zeros(ep.shape)
            for src, sign in ((ep, 1.0), (en, -1.0)):
                for h in hm:
                    w = c - image(hmap(src, *h), mz)
                    e += sign * k * (w / np.linalg.norm(w, axis=-1, keepdims=True) ** 3).sum(0)
            p = chi * a ** 3 * e
            out = np.zeros(len(car))
            for pts, s in ((sa, 1.0), (sb, -1.0)):
                for ex, sx, ey, sy in hm:
                    # the dipole's wall image: its centre mapped, its moment's x (y) flipped by ex (ey)
                    cw = np.array([ex * c[0] + sx, ey * c[1] + sy, c[2]])
                    out += s * dipole_potential(p * [ex, ey, 1.0], cw, pts, mz)
            return out

        base, wall = reading(False), reading(True)
        d = np.abs(wall - base)
        print(f"{name:20s} walls {wx * 1e3:.0f} x {wy * 1e3:.0f} mm, {cells} cells a side: largest change "
              f"{d.max() / np.abs(base).max():.2e} of the Eq. 1 peak, {d.max() * 1e6:.2f} uV", flush=True)


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    (walls if "--walls" in sys.argv else main)(args or SCENES)
