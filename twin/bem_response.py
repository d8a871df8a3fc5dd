"""A scene's boundary-element response in low-rank form (:mod:`electrolocation.twin.bem`): a direct
reading in well under a millisecond after a once-per-scene set-up.

The geometry is fixed while the carriage moves. A reading is linear in the emitters' incident
potential at the panels, phi (M,): nu = A^-1 2 lambda phi (the LU solve, O(M^2) for one right-hand
side: memory-bound, ~1.5 ms at 2,000 panels), then dphi = -D nu at the sensors. The incident fields
that sources in the electrodes' region can make on the bodies span few dimensions: the bodies see
them from outside, so they are smooth (harmonic) on the surface. :class:`ReducedResponse` samples
that span once (the incident fields of unit sources at ``samples`` points in the region, half uniform
in its box, half within ``NEAR_M`` of the bodies, where the fields vary fastest), keeps its
orthonormal basis P (M, r) from the singular values above ``rtol`` of the largest, and solves the
r right-hand sides once: R = A^-1 2 lambda P. A reading is then nu ~ R (P^T phi): two (M, r)
products, O(M r), and exact up to the part of phi outside the basis.

Sources outside the region (its box, within ``z`` of the electrodes' plane) take the full LU solve,
so every reading is either reduced (stated tolerance, tested against the full solve at random poses,
docs/bem.md) or exact.
"""

from __future__ import annotations

import numba as nb
import numpy as np
import scipy.linalg

from electrolocation.twin.bem_mesh import BemError

# Singular values of the sampled incident fields kept, as a fraction of the largest. Measured on the
# large-steel-fresh target (2,000 panels, surface and floor, 3,000 samples over +-90 mm and the tips'
# plane +-2 mm, half near the sphere; 290 random carriage poses, every tip jittered by +-1 mm, against
# the full LU solve), the largest error as a fraction of the peak reading: 1e-5 keeps 195 directions,
# 2.8e-5 (8.4e-5 at another 290 poses); 1e-6 294, 4.0e-6; 1e-7 400, 1.1e-6; 1e-8 505, 2.5e-7. 1e-6
# is three orders under the discretisation's 0.5 % (docs/bem.md) and costs ~0.08 ms a reading; the
# tests hold 1e-4 of the peak.
RESPONSE_RTOL = 1e-6
# Sample sources drawn in the region (half uniform in its box, half near the bodies). 3,000 gave the
# figures above (1,500 gave a basis of the same rank within 15 %); the rank (~300) is far below it.
RESPONSE_SAMPLES = 3000
# "Near the bodies": the half of the samples within this distance of a panel's centroid [m], where the
# incident field on the surface varies fastest (the carriage's tips come to 3 mm of the large spheres;
# 30 mm is about their radius plus the tips' spacing).
NEAR_M = 0.03


# Store the basis and the response in float32: they fit in the caches (2,000 x 294 x 4 bytes, 2.4 MB
# each), and rounding them changes the readings by < 2e-7 of the peak (measured as above), under
# RESPONSE_RTOL's 4e-6.
DTYPE = np.float32
# Below this many poses the two products run as compiled serial loops: the BLAS's threads, woken for
# one right-hand side on the shared 2-core machine, took 5-40 ms against ~0.2 ms for the products.
SERIAL_MAX = 16


@nb.njit(cache=True, fastmath=True)
def _reduced_density(pt, resp, phi):
    """nu = resp (pt phi) (M, K), pt (r, M) and resp (M, r) float32, phi (M, K), summed in float64."""
    r, m = pt.shape
    out = np.zeros((m, phi.shape[1]))
    c = np.zeros(r)
    for k in range(phi.shape[1]):
        for i in range(r):
            acc = 0.0
            for j in range(m):
                acc += pt[i, j] * phi[j, k]
            c[i] = acc
        for j in range(m):
            acc = 0.0
            for i in range(r):
                acc += resp[j, i] * c[i]
            out[j, k] = acc
    return out


# Columns of the randomised range finder (Halko, Martinsson and Tropp 2011: a Gaussian sketch, no
# power iteration, the singular values falling fast), doubled until the last value has fallen below
# RESPONSE_RTOL of the first. The rank at RESPONSE_RTOL is ~300 for a 2,000-panel sphere. A full
# thin SVD of the (M, N) samples took 5 s (one BLAS thread) to 54 s (its threads on the shared,
# loaded 2-core machine).
RANGE_COLUMNS = 400


def _range(g, rng, rtol):
    """Left singular vectors (M, l) and singular values (l,) of g (M, N) to ``rtol`` of the largest:
    a randomised range finder of RANGE_COLUMNS columns, doubled until its last singular value is
    under rtol of the first; the full thin SVD when that reaches g's size."""
    m, n = g.shape
    cols = RANGE_COLUMNS
    while cols < min(m, n):
        q, _ = np.linalg.qr(g @ rng.standard_normal((n, cols)))
        b = q.T @ g
        # b's singular vectors from its (cols, cols) Gram matrix: the values squared span 1e-12 at
        # rtol 1e-6, well inside double precision (a LAPACK SVD of the wide b took 10-20 s here)
        w, ub = np.linalg.eigh(b @ b.T)
        s = np.sqrt(np.maximum(w[::-1], 0.0))
        if s[-1] < rtol * s[0]:
            return q @ ub[:, ::-1], s
        cols *= 2
    u, s, _ = scipy.linalg.svd(g, full_matrices=False)
    return u, s


class ReducedResponse:
    """The low-rank response of a :class:`~electrolocation.twin.bem.BemSolver` to sources in a box.

    Args:
        solver: the assembled and factorised solver.
        lo_m, hi_m: (3,) corners [m] of the box the sources (emitters) may take (e.g. the workspace
            plus the tips' offsets, the electrodes' plane +- a few mm).
        rtol: singular values kept above this fraction of the largest (``RESPONSE_RTOL``).
        samples: sample sources (``RESPONSE_SAMPLES``).
        rng: the generator of the sample points (seeded 0 by default: the same basis every run).
    """

    def __init__(self, solver, lo_m, hi_m, *, rtol: float = RESPONSE_RTOL, samples: int = RESPONSE_SAMPLES,
                 rng: np.random.Generator | None = None):
        lo, hi = np.asarray(lo_m, float).reshape(3), np.asarray(hi_m, float).reshape(3)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (hi >= lo).all()):
            raise BemError(f"reduced response: the region's corners must be finite with lo <= hi, got {lo}, {hi}")
        if not (0 < rtol < 1) or samples < 10:
            raise BemError(f"reduced response: rtol in (0, 1) and samples >= 10, got {rtol!r}, {samples!r}")
        rng = np.random.default_rng(0) if rng is None else rng
        self.solver, self.lo_m, self.hi_m, self.rtol = solver, lo, hi, float(rtol)
        n_near = samples // 2
        uni = lo + (hi - lo) * rng.random((samples - n_near, 3))
        cen = solver.centroids[rng.integers(0, solver.panels, n_near)]
        d = rng.standard_normal((n_near, 3))
        d *= (NEAR_M * rng.random(n_near) ** (1 / 3) / np.linalg.norm(d, axis=1))[:, None]
        near = np.clip(cen + d, lo, hi)
        pts = np.concatenate([uni, near])
        pts = pts[solver.clear_mask(pts)]       # sources the solver refuses need no basis
        self.samples = len(pts)
        g = solver.incident(pts[:, None, :], np.ones(1))           # (M, N)
        u, s = _range(g, rng, self.rtol)
        r = int((s > self.rtol * s[0]).sum())
        self.singular_values = s
        basis = u[:, :r]                                               # P (M, r)
        self._pt = np.ascontiguousarray(basis.T, dtype=DTYPE)          # P^T (r, M)
        self._resp = np.ascontiguousarray(solver.density(basis), dtype=DTYPE)   # A^-1 2 lambda P (M, r)

    @property
    def rank(self) -> int:
        return self._pt.shape[0]

    def contains(self, sources) -> np.ndarray:
        """(N,) whether every source of each pose (N, S, 3) lies in the region's box."""
        src = np.asarray(sources, float)
        return ((src >= self.lo_m) & (src <= self.hi_m)).all(axis=(-1, -2))

    def density(self, phi) -> np.ndarray:
        """nu (M, K) ~ R (P^T phi) for incident potentials (M, K) of sources in the region."""
        phi = np.ascontiguousarray(np.asarray(phi, float).reshape(self.solver.panels, -1))
        if phi.shape[1] < SERIAL_MAX:
            return _reduced_density(self._pt, self._resp, phi)
        return (self._resp @ (self._pt @ phi.astype(DTYPE))).astype(float)

    def perturbation(self, points, sources, strengths, *, check: bool = True) -> np.ndarray:
        """As :meth:`BemSolver.perturbation` (dphi (N, P) [V]): the reduced solve for poses whose
        sources lie in the region, the full LU solve for the others."""
        s = self.solver
        points, sources = np.asarray(points, float), np.asarray(sources, float)
        if check:
            s.check_clear(np.concatenate([points.reshape(-1, 3), sources.reshape(-1, 3)]))
        phi = s.incident(sources, strengths)
        inside = self.contains(sources)
        if inside.all():
            nu = self.density(phi)
        else:
            nu = np.empty_like(phi)
            nu[:, inside] = self.density(phi[:, inside])
            nu[:, ~inside] = s.density(phi[:, ~inside])
        return s.potential(points, nu)
