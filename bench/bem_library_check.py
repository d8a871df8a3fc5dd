"""bempp-cl against twin.bem on the same problem: set-up time and accuracy (docs/bem.md, "Library").

The perfect-conductor sphere in a uniform field (dipole a^3 E0 exactly), on the same geodesic mesh, solved by bempp-cl 0.4.2
(numba backend; this machine has no OpenCL device) with the same double-layer equation,
nu + 2 lambda K nu = 2 lambda phi, in P0 Galerkin form, and by twin.bem's P0 collocation. Each
library's set-up is timed twice in this one process: the first includes its numba compilation
(bempp-cl compiles its assembly kernels in every new process; twin.bem's are cached on disk),
the second is the assembly alone. bempp-cl is not a dependency of the project:

    pip install bempp-cl==0.4.2 && python bench/bem_library_check.py [--refine 4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frequency", type=int, default=10, help="the geodesic sphere's 20 f^2 panels (10: 2,000)")
    args = ap.parse_args(argv)
    try:
        t = time.perf_counter()
        import bempp_cl.api as bempp
        t_import = time.perf_counter() - t
    except ImportError:
        raise SystemExit("bempp-cl is not installed (pip install bempp-cl==0.4.2): nothing to compare")
    lam, e0 = 1.0 - 1e-9, np.array([1.0, 0.0, 0.0])
    from electrolocation.twin import bem
    v, f = bem.geodesic_sphere(args.frequency)                  # the same mesh for both libraries
    grid = bempp.Grid(v.T.copy(), f.T.astype(np.uint32).copy())
    space = bempp.function_space(grid, "DP", 0)
    out = []
    for attempt in range(2):
        t = time.perf_counter()
        k = bempp.operators.boundary.laplace.double_layer(space, space, space, assembler="dense",
                                                          device_interface="numba").weak_form().A
        m = bempp.operators.boundary.sparse.identity(space, space, space).weak_form().A.toarray()
        out.append(time.perf_counter() - t)
    elements = grid.number_of_elements
    verts = grid.vertices.T[grid.elements.T]                                    # (F, 3, 3)
    cen = verts.mean(axis=1)
    cr = np.cross(verts[:, 1] - verts[:, 0], verts[:, 2] - verts[:, 0])
    area, normal = 0.5 * np.linalg.norm(cr, axis=1), cr / np.linalg.norm(cr, axis=1)[:, None]
    rhs = 2 * lam * area * -(cen @ e0)            # <phi, P0 basis> by the centroid rule
    nu = np.linalg.solve(m + 2 * lam * k + np.outer(area, area) / area.sum(), rhs)
    p_bempp = -(normal * area[:, None]).T @ nu / (4 * np.pi)
    print(f"bempp-cl 0.4.2: import {t_import:.2f} s; {elements} panels; double-layer assembly "
          f"{out[0]:.2f} s first (numba compiling), {out[1]:.2f} s again; dipole error {abs(p_bempp[0] - 1) * 100:.2f} %")

    times = []
    for attempt in range(2):
        t = time.perf_counter()
        s = bem.BemSolver([bem.sphere_body("s", (0, 0, 0), 1.0, 1e30, panels=elements)], 1.0)
        times.append(time.perf_counter() - t)
    p = s.dipole_moment(s.density(-(s.centroids @ e0)[:, None]))[:, 0]
    print(f"twin.bem: {s.panels} panels; set-up (assembly + LU) {times[0]:.2f} s first, {times[1]:.2f} s again; "
          f"dipole error {abs(p[0] - 1) * 100:.2f} %")


if __name__ == "__main__":
    main()
