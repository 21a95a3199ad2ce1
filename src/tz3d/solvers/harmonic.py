"""Harmonic response of the unloaded linear track: (K + i w C - w^2 M) u = f.

The contact state is that of the gravity equilibrium (a sleeper hanging in a void is open).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from tz3d.solvers.linear import factorize
from tz3d.solvers.static import StaticState, solve_static
from tz3d.system import TrackSystem


def linearised_matrices(system: TrackSystem, state: StaticState | None = None
                        ) -> tuple[sp.csc_matrix, sp.csc_matrix, sp.csc_matrix]:
    """K, C, M with the unilateral elements open where the gravity state has them open."""
    state = solve_static(system) if state is None else state
    uni = system.unilateral
    B = uni.selector(system.n_dof)
    open_ = ~state.closed
    K = system.K - B @ sp.diags(np.where(open_, uni.stiffness, 0.0)) @ B.T
    C = system.C - B @ sp.diags(np.where(open_, uni.damping, 0.0)) @ B.T
    return K.tocsc(), C.tocsc(), system.M


def harmonic_response(system: TrackSystem, frequencies: np.ndarray, force: np.ndarray,
                      observe: sp.spmatrix, state: StaticState | None = None, progress=None) -> np.ndarray:
    """Complex responses ``observe @ u`` to unit-amplitude force vectors.

    ``force`` is one vector (result n_obs x n_freq) or a matrix of them, one per column (result
    n_obs x n_freq x n_forces): each frequency is factorised once for all of them. ``state`` is
    the gravity state if the caller has it already.
    """
    K, C, M = linearised_matrices(system, state)
    K, C, M = (sp.csc_matrix(A, dtype=complex) for A in (K, C, M))
    f = np.asarray(force, dtype=complex)
    single = f.ndim == 1
    f2 = f[:, None] if single else f
    out = np.empty((observe.shape[0], frequencies.size, f2.shape[1]), dtype=complex)
    for k, fr in enumerate(frequencies):
        w = 2 * np.pi * fr
        u = factorize(K + 1j * w * C - w * w * M, system.backend).solve(f2)
        out[:, k, :] = observe @ u
        if progress is not None:
            progress(k + 1, frequencies.size)
    return out[:, :, 0] if single else out
