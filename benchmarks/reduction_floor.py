"""What a reduced-order 3D pass-by that keeps every contact element's dofs exact would cost
(issue 35, item 5), measured on this machine at the default mesh.

A Craig-Bampton (or moment-matching) model that keeps the interface exact keeps as generalised
coordinates at least: the rail's dofs, both dofs of every contact element (sleeper bottom and
ballast top, the slab's support), and the sensors' dofs. Its matrices are dense over them (the
Schur complement of the solid on the interface). This script counts those dofs on the default
site and times, in the same run:

- one back-substitution of the full model's Newmark factor (the floor of a full step);
- the dense products a reduced step needs (the predictor M_r x + C_r y and the solve with the
  reduced effective matrix's inverse: three products of an r x r matrix);
- a block of 64 back-substitutions (the constraint modes: one column per interface dof);
- one dense product of the size of the projection V^T (M V), n x r by r x r, timed on a slice.

    python benchmarks/reduction_floor.py [--mesh-size 0.3]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from run import timed  # benchmarks/run.py: the best of a few runs


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh-size", type=float, default=0.3)
    args = ap.parse_args(argv)
    from tz3d.params import default_site
    from tz3d.simulate import assemble
    from tz3d.solvers.linear import factorize_system
    from tz3d.solvers.newmark import NewmarkConstants

    site = default_site().replace(solid3d={"mesh_size_m": args.mesh_size})
    system = assemble(site, "3d")
    n = system.n_dof
    uni, rail, pr = system.unilateral, system.rail, system.probes
    interface = np.unique(np.concatenate([uni.dof_top, uni.dof_bottom[uni.dof_bottom >= 0],
                                          rail.w_dof[rail.w_dof >= 0], rail.theta_dof[rail.theta_dof >= 0],
                                          pr.sleeper_dof]))
    r = interface.size
    nc = NewmarkConstants(site.solid3d.time_step_s)
    a0, a1 = nc.a[0], nc.a[1]
    t = time.perf_counter()
    lu = factorize_system(system, system.K + a0 * system.M + a1 * system.C)
    t_factor = time.perf_counter() - t
    b = np.random.default_rng(0).standard_normal(n)
    t_solve, _ = timed(lambda: lu.solve(b), repeat=5)
    E = np.zeros((n, 64))
    E[interface[:64], np.arange(64)] = 1.0
    t_block, _ = timed(lambda: lu.solve(E), repeat=2)
    A = np.random.default_rng(1).standard_normal((r, r))
    x = np.random.default_rng(2).standard_normal(r)
    t_dense, _ = timed(lambda: A @ x, repeat=20)
    rows = min(n, 8192)
    V = np.random.default_rng(3).standard_normal((rows, r))
    t_gemm_slice, _ = timed(lambda: V @ A, repeat=2)
    out = {"dofs": n, "contact_elements": int(uni.size), "interface_dofs": int(r), "factor_s": t_factor,
           "full_step_floor_ms": 1e3 * t_solve, "dense_product_ms": 1e3 * t_dense,
           "reduced_step_floor_ms": 3e3 * t_dense, "constraint_modes_s": t_block / 64 * r,
           "projection_gemm_s": t_gemm_slice * n / rows}
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
