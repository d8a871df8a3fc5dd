"""The emitter pair's source terms and the tank's first-order mirrors, and the numpy reference of the
objects' sums (:class:`EmitterField`, a part of :class:`electrolocation.twin.field.FieldModel`).

Emitters. The two emitter tips are point current electrodes, +I and -I, in water
of conductivity sigma_w (an infinite medium, optionally with mirror images of
the insulating water surface and tank floor):

    phi(r) = I / (4 pi sigma_w) * (1/|r - r+| - 1/|r - r-|),    E = -grad phi.

The current follows from the drive. A 2 V RMS biphasic square wave (paper
III-A; a square wave's amplitude equals its RMS) is applied across

    R_water = 2 R_tip - 2 / (4 pi sigma_w d),   R_tip = ln(2 L / r) / (2 pi sigma_w L),

the spreading resistance of two bare wire tips of radius r = 0.19 mm and
exposed length L (Sunde's thin-cylinder formula; the second term is the mutual
resistance of tips d = 51 mm apart), in series with the electrode-water
interface impedance Z_i of each tip:

    I = V / (R_water + 2 Z_i).

This is why fresh and salt water give different fields for a physical reason:
in fresh water (160 uS/cm, R_water ~ 30 kOhm) the water limits the current, so
I / sigma_w, which sets the field, does not depend on the conductivity; in marine
water (56,000 uS/cm, R_water ~ 86 Ohm) the interface impedance takes part of the
drive (I = 12 mA, not the 23 mA the water alone would pass), and I / sigma_w is
about half the fresh-water value. Z_i = 40 Ohm per tip is a chlorided silver wire
of this area (0.024 cm^2) at ~1 Ohm cm^2, the order of a non-polarisable Ag/AgCl
interface at 1 kHz (range 0.3-10 Ohm cm^2, so 12-400 Ohm, and 0.85-0.15 of the
fresh-water field per volt). With it, the large spheres in marine water need about
twice the fresh gain, as the paper's Fig. 5 used the same gain setting for every
condition but the small spheres in salt water, which took ten times more (VI-A).
Boundaries. With ``scene.boundary_images`` the water surface (z = 0) and the
tank floor (z = -D) are insulating mirrors to first order: each emitter gets an
image of the same sign above the surface and below the floor, and each
induced dipole gets mirror dipoles (z component flipped). For the default
geometry (tips 50 mm under the surface, 110 mm above the floor, 51 mm apart,
the large sphere's centre 72 mm down) the images change the applied field at
the target by 2-5 %, but the differential reading by more, since the direct
terms at the two sensors largely cancel: a median of 19 % where the reading
exceeds a tenth of its peak, 4 % of the peak in rms over the image
(large-steel-fresh), and they end the large Delrin sphere's reliable range (|mean|
> 3 sigma) at about 50 mm instead of 60 mm on the diagonals, which is what the paper
found on its rig ("within roughly 45 mm", VI-B; docs/fidelity.md). The Table I
and Table II scenes have them on, as the real tank does; the many-object clutter
scenes keep them off (the mirrors triple the terms of their field sums);
``[tank] boundary_images = false`` gives the paper's free-space model (Eq. 1,
Fig. 3(A)), and is the default of a scene file that does not say. In ``"dipole"`` mode the
images are not iterated. That is not negligible against the model's own tolerance: reflected to
convergence, the exact spheres' readings move by up to 1.0 % of the image's peak (38.1 mm
spheres; 0.5 % for the 12.7 mm ones), a median 1.2-1.4 % where the reading exceeds a tenth of its
peak (0.5-0.6 %), below the ~1e-3-of-peak noise only at the image's edge (the same change is 2.2 %
of Eq. 1's smaller peak: docs/physics.md). The side walls are off unless ``[tank] side_walls``
(below).
"""

from __future__ import annotations

import math

import numpy as np

from electrolocation.models.scene import Scene
from electrolocation.twin import sphere

_FOUR_PI = 4.0 * math.pi


def tip_resistance_ohm(sigma_w: float, wire_radius_m: float, length_m: float) -> float:
    """Spreading resistance of one thin bare wire tip (Sunde)."""
    return math.log(2.0 * length_m / wire_radius_m) / (2.0 * math.pi * sigma_w * length_m)


def emitter_current_a(scene: Scene) -> float:
    """Amplitude of the emitter current [A] for the scene's water and electrodes."""
    el, sw = scene.electrodes, scene.water_conductivity_s_per_m
    r_tip = tip_resistance_ohm(sw, el.wire_diameter_m / 2, el.exposed_length_m)
    r_water = 2.0 * r_tip - 2.0 / (_FOUR_PI * sw * el.emitter_spacing_m)
    return el.drive_v_rms / (r_water + 2.0 * el.interface_impedance_ohm)


def _mirror_z(z, depth_m):
    """The first-order images of heights z under the surface (0) and floor (-depth): (3, ...)."""
    return np.stack([z, -z, -2.0 * depth_m - z])


class EmitterField:
    """The emitters' potential and field with their first-order mirrors, and :meth:`perturbation`,
    the numpy reference of every object's sum (``FieldModel.perturbation_fast`` sums the same terms
    by compiled loops). A part of :class:`~electrolocation.twin.field.FieldModel`: it reads the
    model's attributes (``k``, ``images``, ``depth_m``, the objects' tables)."""

    def _source_images(self, src):
        """(..., 3) source positions -> (n_img, ..., 3)."""
        if not self.images:
            return src[None]
        z = _mirror_z(src[..., 2], self.depth_m)
        out = np.broadcast_to(src, (3,) + src.shape).copy()
        out[..., 2] = z
        return out

    def potential(self, points, emitter_pos, emitter_neg):
        """Emitter potential [V] at (..., 3) points; emitters broadcast against points."""
        points = np.asarray(points, float)
        px, py, pz = points[..., 0], points[..., 1], points[..., 2]
        phi = 0.0
        for src, sign in ((emitter_pos, 1.0), (emitter_neg, -1.0)):
            src = np.asarray(src, float)
            sz = src[..., 2]
            h2 = (px - src[..., 0]) ** 2 + (py - src[..., 1]) ** 2
            for z in ((sz, -sz, -2.0 * self.depth_m - sz) if self.images else (sz,)):   # _mirror_z's images
                phi = phi + sign / np.sqrt(h2 + (pz - z) ** 2)
        return self.k * phi

    def field(self, points, emitter_pos, emitter_neg):
        """Emitter field E = -grad phi [V/m] at (..., 3) points."""
        points = np.asarray(points, float)
        px, py, pz = points[..., 0], points[..., 1], points[..., 2]
        ex = ey = ez = 0.0
        for src, sign in ((emitter_pos, 1.0), (emitter_neg, -1.0)):
            for img in self._source_images(np.asarray(src, float)):
                dx, dy, dz = px - img[..., 0], py - img[..., 1], pz - img[..., 2]
                r2 = dx * dx + dy * dy + dz * dz
                w = sign / (r2 * np.sqrt(r2))
                ex = ex + dx * w
                ey = ey + dy * w
                ez = ez + dz * w
        return self.k * np.stack(np.broadcast_arrays(ex, ey, ez), axis=-1)

    # ---------------------------------------------------------------- perturbation
    def perturbation(self, points, emitter_pos, emitter_neg, centres_m=None):
        """Summed object perturbation dphi [V] at points.

        Args:
            points: (N, P, 3) observation points (the sensors) for N carriage poses.
            emitter_pos, emitter_neg: (N, 3) emitter tips.
            centres_m: (K, 3) or (N, K, 3) object centres; default the scene's.
        Returns:
            (N, P) perturbation potential [V] (amplitude, in phase with the drive).
        """
        points = np.asarray(points, float)
        ep = np.asarray(emitter_pos, float)[:, None, :]        # (N,1,3)
        en = np.asarray(emitter_neg, float)[:, None, :]
        c = self.centres_m if centres_m is None else np.asarray(centres_m, float)
        if c.ndim == 2:
            c = np.broadcast_to(c[None], (points.shape[0],) + c.shape)
        cyl = self.is_cylinder
        sph = self.is_dipole_solid
        out = np.zeros(points.shape[:2])
        if cyl.any():
            out += self._columns(points, ep, en, c[:, cyl])
        if self.is_series_column.any():           # the compiled series is its own reference (twin.column_series)
            self._series_columns(points, ep[:, 0], en[:, 0], np.ascontiguousarray(c[:, self.is_series_column]), out)
        for o in np.flatnonzero(self.is_exact_sphere):
            j = int(np.flatnonzero(np.flatnonzero(self.is_exact_sphere) == o)[0])
            for i in range(points.shape[0]):
                out[i] += sphere.tank_perturbation(
                    self.k, c[i, o], self.radius_m[o], self._sphere_coef[j], np.stack([ep[i, 0], en[i, 0]]), points[i],
                    dipole_order=self.dipole_reflections, multipole_order=self.multipole_reflections,
                    depth_m=self.depth_m, abs_tol=self._abs_tol, walls=self._walls)
        if self.is_bem.any():
            self._bem_add(points, ep[:, 0], en[:, 0], None if centres_m is None else c, out)
        if sph.any():
            e_f = self.field(c[:, sph], ep, en)                   # (N,Ks,3) at each centre
            if self._isotropic:
                p = e_f * self._iso_strength[None, :, None]         # (N,Ks,3) dipole terms
            else:
                p = np.einsum("kij,nkj->nki", self.tensors[sph], e_f)
            cs = c[:, sph]
            centres = [cs]
            moments = [p]
            if self.images:
                zi = _mirror_z(cs[..., 2], self.depth_m)
                for j in (1, 2):
                    ci = cs.copy()
                    ci[..., 2] = zi[j]
                    pi = p.copy()
                    pi[..., 2] *= -1.0
                    centres.append(ci)
                    moments.append(pi)
            for ci, pi in zip(centres, moments):
                dx = points[:, :, None, 0] - ci[:, None, :, 0]     # (N,P,Ks)
                dy = points[:, :, None, 1] - ci[:, None, :, 1]
                dz = points[:, :, None, 2] - ci[:, None, :, 2]
                r2 = dx * dx + dy * dy + dz * dz
                dot = dx * pi[:, None, :, 0] + dy * pi[:, None, :, 1] + dz * pi[:, None, :, 2]
                out += (dot / (r2 * np.sqrt(r2))).sum(-1)
        return out
