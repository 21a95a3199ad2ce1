"""Static equilibrium with unilateral (sleeper-ballast) elements, Newton on the contact state.

Solves K u + B r(d) = f, where K holds every unilateral element closed and r corrects the
open ones: element force k <d - gap>+ ; r = -k gap (closed) or -k d (open), d = B^T u.
The open elements are a low-rank change of the one factorised K (solve_static).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from tz3d.solvers.columns import ContactColumns
from tz3d.solvers.linear import factorize_system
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


_STATIC_FACTOR: list = []  # [(weakref to K, its factor)]: the last system's, shared by its static solves


def static_factor(system: TrackSystem):
    """The factor of K (every unilateral element closed), kept for the last K it was made for:
    a pass-by solves the gravity state and then the state with the vehicle on one factor."""
    if _STATIC_FACTOR and _STATIC_FACTOR[0][0]() is system.K:
        return _STATIC_FACTOR[0][1]
    lu = factorize_system(system, system.K)
    _STATIC_FACTOR[:] = [(weakref.ref(system.K), lu)]
    return lu


def solve_static(system: TrackSystem, load: np.ndarray | None = None, *, gravity: bool = True,
                 max_iter: int = 60) -> StaticState:
    """Static displacement under gravity (and an extra load vector), contact state by Newton.

    K is factorised once with every element closed; an open set O is then the low-rank change
    K - B_O k_O B_O^T, solved by the Sherman-Morrison-Woodbury identity on the columns
    K^-1 B_O (one block of back-substitutions per newly opened sleeper, ContactColumns): one
    factorisation per solve instead of one per contact-state iteration (4.8 s each at the
    default 3D mesh)."""
    uni = system.unilateral
    n = system.n_dof
    B = uni.selector(n)
    f = np.zeros(n)
    if gravity:
        f = f + system.f_gravity
    if load is not None:
        f = f + load
    k, gap = uni.stiffness, uni.gap
    lu = static_factor(system)
    cc = ContactColumns(lu, B, eager=False, groups=uni.sleeper)
    closed = np.ones(uni.size, dtype=bool)
    for it in range(1, max_iter + 1):
        u = lu.solve(f + B @ np.where(closed, k * gap, 0.0))  # a closed element over a gap: the load k gap
        op = np.flatnonzero(~closed)
        if op.size:
            X = np.diag(1.0 / k[op]) - cc.S_block(op)
            try:
                y = np.linalg.solve(X, (B.T @ u)[op])
            except np.linalg.LinAlgError:
                raise RuntimeError(f"static contact state: with {op.size} elements open the track has no "
                                   "support (a part of it floats)") from None
            u = u + cc.G_dot(op, y)
        d = B.T @ u
        new_closed = d > gap
        if np.array_equal(new_closed, closed):
            return StaticState(u, closed, unilateral_static_force(d, k, gap), it)
        closed = new_closed
    raise RuntimeError(f"static contact state did not settle in {max_iter} iterations")


def rail_point_load(system: TrackSystem, x: np.ndarray, forces: np.ndarray) -> np.ndarray:
    """Consistent (Hermite) nodal load vector of point forces on the rail (downward positive)."""
    return system.rail.shape_matrix(np.atleast_1d(x), system.n_dof).T @ np.atleast_1d(forces)
