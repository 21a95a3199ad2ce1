"""The 3D pass-by's stress tracking in one compiled pass on every core (Numba).

Per step the tracker needs sigma = S u - sigma_0 at every geomaterial element, its p and q
(compression positive, q = sqrt(3/2 s:s)) and their running maxima. As NumPy expressions
(``fe3d.stress.voigt_p_q``) that is a sparse product on one core and half a dozen temporaries
of the (n_elements, 6) stresses: 6.1 ms per step on the default mesh (35 064 elements, 5.0 M
entries in S), 3.2 ms here. The same numbers up to the order of the sums
(``tests/test_fe3d.py``).

Measured and not kept: M x + C y in one parallel pass over their union pattern took 9.0 ms
against SciPy's 9.4 ms for the two products (memory-bound; docs/solvers.md).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import njit, prange


@njit(inline="always")
def _row(indptr, indices, data, u, row):  # pragma: no cover - compiled
    acc = 0.0
    for k in range(indptr[row], indptr[row + 1]):
        acc += data[k] * u[indices[k]]
    return acc


@njit(parallel=True, cache=True)
def _stress_maxima(indptr, indices, data, u, s0, p_am, q_am):  # pragma: no cover - compiled
    for e in prange(p_am.size):
        r = 6 * e
        xx = _row(indptr, indices, data, u, r) - s0[e, 0]
        yy = _row(indptr, indices, data, u, r + 1) - s0[e, 1]
        zz = _row(indptr, indices, data, u, r + 2) - s0[e, 2]
        xy = _row(indptr, indices, data, u, r + 3) - s0[e, 3]
        yz = _row(indptr, indices, data, u, r + 4) - s0[e, 4]
        zx = _row(indptr, indices, data, u, r + 5) - s0[e, 5]
        mean = (xx + yy + zz) / 3.0
        dev = (xx - mean) ** 2 + (yy - mean) ** 2 + (zz - mean) ** 2 + 2.0 * (xy**2 + yz**2 + zx**2)
        p = -mean
        q = np.sqrt(1.5 * dev)
        if p > p_am[e]:
            p_am[e] = p
        if q > q_am[e]:
            q_am[e] = q


class StressMaxima:
    """Running maxima of p and q of ``(S @ u).reshape(-1, 6) - s0`` (``fe3d.stress.voigt_p_q``),
    updated in place in ``p_am`` and ``q_am``."""

    def __init__(self, S: sp.csr_matrix, s0: np.ndarray) -> None:
        S = sp.csr_matrix(S)
        S.sort_indices()
        self.indptr = S.indptr.astype(np.int64)
        self.indices = S.indices
        self.data = S.data
        self.s0 = np.ascontiguousarray(s0, dtype=float)

    def update(self, u: np.ndarray, p_am: np.ndarray, q_am: np.ndarray) -> None:
        _stress_maxima(self.indptr, self.indices, self.data, np.ascontiguousarray(u, dtype=float), self.s0,
                       p_am, q_am)
