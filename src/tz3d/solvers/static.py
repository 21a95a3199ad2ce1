"""Static equilibrium with unilateral (sleeper-ballast) elements, Newton on the contact state.

Solves K u + B r(d) = f, where K holds every unilateral element closed and r corrects the
open ones: element force k <d - gap>+ ; r = -k gap (closed) or -k d (open), d = B^T u.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from tz3d.system import TrackSystem


@dataclass(frozen=True)
class StaticState:
    u: np.ndarray
    closed: np.ndarray  # state of each unilateral element
    force: np.ndarray  # unilateral element forces [N], compression positive
    iterations: int


def unilateral_static_force(d: np.ndarray, k: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """Bilinear ballast spring: F = k <d - gap>+ (paper Sec. 2.1.1)."""
    return k * np.maximum(d - gap, 0.0)


def solve_static(system: TrackSystem, load: np.ndarray | None = None, *, gravity: bool = True,
                 max_iter: int = 60) -> StaticState:
    """Static displacement under gravity (and an extra load vector), contact state by Newton."""
    uni = system.unilateral
    B = uni.selector(system.n_dof)
    f = np.zeros(system.n_dof)
    if gravity:
        f = f + system.f_gravity
    if load is not None:
        f = f + load
    closed = np.ones(uni.size, dtype=bool)
    for it in range(1, max_iter + 1):
        open_k = np.where(closed, 0.0, uni.stiffness)
        Kt = system.K - B @ sp.diags(open_k) @ B.T
        r = np.where(closed, -uni.stiffness * uni.gap, 0.0)
        u = system.factorize(Kt).solve(f - B @ r)
        d = B.T @ u
        new_closed = d > uni.gap
        if np.array_equal(new_closed, closed):
            return StaticState(u, closed, unilateral_static_force(d, uni.stiffness, uni.gap), it)
        closed = new_closed
    raise RuntimeError(f"static contact state did not settle in {max_iter} iterations")


def rail_point_load(system: TrackSystem, x: np.ndarray, forces: np.ndarray) -> np.ndarray:
    """Consistent (Hermite) nodal load vector of point forces on the rail (downward positive)."""
    return system.rail.shape_matrix(np.atleast_1d(x), system.n_dof).T @ np.atleast_1d(forces)
