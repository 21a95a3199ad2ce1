"""Sparse direct solvers behind one small interface: factorise once, solve many.

A backend is a callable ``factorize(A) -> Factor`` with ``Factor.solve(b)`` (b may be 2D).
SuperLU (SciPy) is ample for the 2D model (~1 300 dofs, ~30 us per solve); faster or
distributed backends (CHOLMOD, PARDISO, PETSc) register here as one class each.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


class Factor(Protocol):
    def solve(self, b: np.ndarray) -> np.ndarray: ...


class SuperLUFactor:
    def __init__(self, A: sp.spmatrix) -> None:
        self._lu = spla.splu(sp.csc_matrix(A))

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._lu.solve(b)


class BandedCholeskyFactor:
    """SPD matrix with a narrow band after reverse Cuthill-McKee: LAPACK dpbtrf / dpbtrs.

    The 2D track matrices have a bandwidth of ~20 after reordering; a back-substitution then
    costs ~15 us at 1 300 dofs, five times less than SuperLU's.
    """

    def __init__(self, A: sp.spmatrix) -> None:
        from scipy.linalg import lapack
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        A = sp.csr_matrix(A)
        self.perm = reverse_cuthill_mckee(A, symmetric_mode=True)
        Ap = sp.triu(A[self.perm][:, self.perm]).tocoo()
        bw = int(np.max(Ap.col - Ap.row)) if Ap.nnz else 0
        ab = np.zeros((bw + 1, A.shape[0]), order="F")
        ab[bw + Ap.row - Ap.col, Ap.col] = Ap.data
        self.cb, info = lapack.dpbtrf(ab)
        if info != 0:
            raise np.linalg.LinAlgError(f"banded Cholesky failed (info={info}): matrix not SPD")
        self._trs = lapack.dpbtrs
        self.bandwidth = bw

    def solve(self, b: np.ndarray) -> np.ndarray:
        x = self._trs(self.cb, np.asarray(b, dtype=float)[self.perm])[0]
        out = np.empty_like(x)
        out[self.perm] = x
        return out


BACKENDS: dict[str, Callable[[sp.spmatrix], Factor]] = {
    "superlu": SuperLUFactor, "banded-cholesky": BandedCholeskyFactor,
}


def factorize(A: sp.spmatrix, backend: str = "superlu") -> Factor:
    try:
        return BACKENDS[backend](A)
    except KeyError:
        raise ValueError(f"unknown linear solver backend {backend!r}; available: {', '.join(BACKENDS)}") from None
