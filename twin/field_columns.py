"""The vertical columns (paper section VI-C): a depth-resolved line of 2-D dipoles, its quadrature
nodes and the numpy reference of its sum (:class:`ColumnTerms`, a part of
:class:`electrolocation.twin.field.FieldModel`; ``field_kernels.columns`` is the compiled one).

A vertical cylinder spanning the water column (section VI-C) is resolved in
depth. A long cylinder in a transverse field that varies slowly along it polarises
locally like the infinite one, whose 2-D potential chi2 a^2 E_h . r_h / |r_h|^2
(chi2 = (sigma_t - sigma_w) / (sigma_t + sigma_w)) is the field of a line of point
dipoles of density q(z) = chi2 a^2 E_h(z) / 2 (integrating the point-dipole kernel
along an infinite line gives 2 r_h / |r_h|^2). So each column is that line over
the water depth, -D <= z <= 0, with E_h(z) the emitters' horizontal field at each
height on the axis:

    dphi(r) = int_{-D}^{0} q(z) . r_h / (|r_h|^2 + (z_r - z)^2)^(3/2) dz,

by Gauss-Legendre quadrature in theta = atan((z - z_r) / rho_0), which takes out
the kernel's peak at the sensor depth (COLUMN_NODES = 10 nodes on each side of it, on the scale rho_0 of
the nearest sensor's distance from the axis; tested against
scipy's adaptive quadrature). With ``boundary_images`` the insulating surface and
floor add the column's first mirror images, as they do the emitters'. The 2-D form
with E_h at the electrode depth, used before, overstates the reading: the field of
point emitters falls off above and below their depth, and the column ends at the
surface and the floor. Over the six-cylinder map, where the 2-D reading is over a tenth of
its peak (and no electrode touches a column), the depth-resolved one is 0.15-0.9 of it, a
median of about 0.5 (tests/twin/test_field_shapes.py).
"""

from __future__ import annotations

import numpy as np

# Depth quadrature of a vertical column: Gauss-Legendre nodes on each side of the sensors'
# depth, in theta = atan((z - z_r) / rho_0), rho_0 the nearest sensor's distance from the axis
# (module docstring). 10 a side: within 1e-5 of scipy's adaptive quadrature at every pose of
# tests/twin/test_field_shapes.py, and within 4e-7 of the map's peak over 150 random poses of the
# six-column map (bench/bench_field.py's reference), far below the noise (~1e-3 of the peak);
# 16 a side gave 4e-9 at 1.65x the cost, 8 gave 2e-6 at 0.8x.
COLUMN_NODES = 10
_GL_X, _GL_W = np.polynomial.legendre.leggauss(COLUMN_NODES)


class ColumnTerms:
    """The columns' depth quadrature and their numpy sum, read from the FieldModel's attributes
    (``depth_m``, ``strength``, ``is_cylinder``, ``radius_m``, ``images``, ``k``)."""

    def _column_nodes(self, z_ref, rho0) -> tuple[np.ndarray, np.ndarray]:
        """Heights z (n, Kc, 2Q) and weights of the depth quadrature over -D <= z <= 0, dense
        around each pose's sensor depth ``z_ref`` (n,) on the scale ``rho0`` (n, Kc): the
        nearest sensor's horizontal distance from each column's axis."""
        d = self.depth_m
        zr = z_ref[:, None, None]
        r0 = rho0[..., None]
        out_z, out_w = [], []
        for lo, hi in ((np.arctan((-d - zr) / r0), np.zeros_like(r0)), (np.zeros_like(r0), np.arctan(-zr / r0))):
            half = (hi - lo) / 2
            th = half * _GL_X + (hi + lo) / 2
            out_z.append(zr + r0 * np.tan(th))
            out_w.append(_GL_W * half * r0 / np.cos(th) ** 2)
        return np.concatenate(out_z, axis=-1), np.concatenate(out_w, axis=-1)

    def _columns(self, points, ep, en, c, *, block: int = 2_000_000) -> np.ndarray:
        """(N, P) perturbation of the vertical columns at ``c`` (N, Kc, 3) (module docstring)."""
        n_pose, n_pts = points.shape[:2]
        st = 0.5 * self.strength[self.is_cylinder]                      # q = chi2 a^2 E_h / 2
        kc = len(st)
        out = np.zeros((n_pose, n_pts))
        step = max(1, block // (kc * 2 * COLUMN_NODES * n_pts))
        for s in range(0, n_pose, step):
            pts, cc = points[s:s + step], c[s:s + step]
            rho = np.hypot(pts[:, :, None, 0] - cc[:, None, :, 0], pts[:, :, None, 1] - cc[:, None, :, 1])
            rho0 = np.maximum(rho.min(axis=1), self.radius_m[self.is_cylinder][None, :])   # (n, Kc)
            z, w = self._column_nodes(pts[..., 2].mean(axis=1), rho0)           # (n, Kc, Q2)
            # the emitters' horizontal field on each column's axis, at the nodes: (n, Kc, Q2)
            ex = ey = 0.0
            for src, sign in ((ep[s:s + step, 0], 1.0), (en[s:s + step, 0], -1.0)):    # (n, 3) tips
                for img in self._source_images(src):
                    hx = cc[:, :, None, 0] - img[:, None, None, 0]                 # (n, Kc, 1)
                    hy = cc[:, :, None, 1] - img[:, None, None, 1]
                    hz = z - img[:, None, None, 2]                                 # (n, Kc, Q2)
                    r2 = hx * hx + hy * hy + hz * hz
                    g = sign / (r2 * np.sqrt(r2))
                    ex = ex + hx * g
                    ey = ey + hy * g
            scale = self.k * st[None, :, None] * w
            qx, qy = scale * ex, scale * ey                                         # (n, Kc, Q2)
            dx = (pts[:, :, None, 0] - cc[:, None, :, 0])[..., None]            # (n, P, Kc, 1)
            dy = (pts[:, :, None, 1] - cc[:, None, :, 1])[..., None]
            rho2 = dx * dx + dy * dy
            heights = [z] if not self.images else [z, -z, -2.0 * self.depth_m - z]   # the column and its mirrors
            for zz in heights:
                dz = pts[:, :, None, None, 2] - zz[:, None, :, :]              # (n, P, Kc, Q2)
                r2 = rho2 + dz * dz
                out[s:s + step] += ((dx * qx[:, None] + dy * qy[:, None]) / (r2 * np.sqrt(r2))).sum(axis=(2, 3))
        return out
