"""Sparse direct solvers behind one small interface: factorise once, solve many.

A backend is a callable ``factorize(A) -> Factor`` with ``Factor.solve(b)`` (b may be 2D).
SuperLU (SciPy) is ample for the 2D model (~1 300 dofs, ~30 us per solve); faster or
distributed backends (CHOLMOD, PARDISO, PETSc) register here as one class each.
"""

from __future__ import annotations

import os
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


class PardisoFactor:
    """Intel MKL PARDISO through pypardiso, for the 3D model (the fastest that installs here).

    Symmetric matrices only, the upper triangle: real SPD (mtype 2), real symmetric indefinite
    with pivoting (``indefinite=True``, mtype -2) or complex symmetric (a complex matrix, mtype 6,
    for harmonic solves). pypardiso's own ``solve`` hashes the whole matrix on every call and
    accepts real matrices only; this class factorises once and calls PARDISO's phases directly.
    """

    def __init__(self, A: sp.spmatrix, indefinite: bool = False) -> None:
        try:
            from pypardiso import PyPardisoSolver
        except ImportError:
            raise RuntimeError("the 'pardiso' backend needs pypardiso (pip install 'tz3d[fe3d]')") from None
        self.dtype = complex if np.iscomplexobj(A.data if sp.issparse(A) else A) else float
        self._A = sp.triu(A, format="csr").astype(self.dtype)
        self._A.sort_indices()
        mtype = 6 if self.dtype is complex else (-2 if indefinite else 2)
        self._ps = PyPardisoSolver(mtype=mtype)
        # pypardiso searches the whole environment for libmkl_rt on every solver it creates (0.1-0.2 s);
        # its documented PYPARDISO_MKL_RT variable, set to the library it found, makes that once per process
        os.environ.setdefault("PYPARDISO_MKL_RT", self._ps.libmkl._name)
        self._ps.set_iparm(12, 0)
        self._ps.set_phase(12)
        self._ps._call_pardiso(self._A, np.zeros((self._A.shape[0], 1), dtype=self.dtype))

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.asfortranarray(np.asarray(b, dtype=self.dtype))
        self._ps.set_phase(33)
        return self._ps._call_pardiso(self._A, b)

    def __del__(self) -> None:
        ps = getattr(self, "_ps", None)
        if ps is not None:
            try:
                ps.set_phase(-1)
                ps._call_pardiso(self._A, np.zeros((self._A.shape[0], 1), dtype=self.dtype))
            except Exception:  # noqa: BLE001 - interpreter shutdown
                pass


class AMGSolver:
    """Smoothed-aggregation AMG (pyamg) as a CG preconditioner, for SPD systems too large to factorise
    (about 1e6 dofs and more here). ``near_nullspace`` (n x k, e.g. the rigid-body modes of the
    solid) makes the aggregation suited to elasticity; ``tol`` is the relative residual of each solve.
    """

    def __init__(self, A: sp.spmatrix, near_nullspace: np.ndarray | None = None, tol: float = 1e-8) -> None:
        import pyamg

        self._A = sp.csr_matrix(A)
        self.tol = tol
        self._ml = pyamg.smoothed_aggregation_solver(self._A, B=near_nullspace, symmetry="symmetric",
                                                     strength="symmetric", max_coarse=2000)
        self.iterations: list[int] = []

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.asarray(b, dtype=float)
        cols = b.reshape(b.shape[0], -1)
        out = np.empty_like(cols)
        for j in range(cols.shape[1]):
            res: list[float] = []
            out[:, j] = self._ml.solve(cols[:, j], tol=self.tol, accel="cg", maxiter=500, residuals=res)
            self.iterations.append(len(res) - 1)
        return out.reshape(b.shape)


BACKENDS: dict[str, Callable[[sp.spmatrix], Factor]] = {
    "superlu": SuperLUFactor, "banded-cholesky": BandedCholeskyFactor, "pardiso": PardisoFactor,
    "amg": AMGSolver,
}


def pardiso_available() -> bool:
    try:
        import pypardiso  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_backend(name: str) -> str:
    """'auto' is PARDISO where pypardiso is installed, else SuperLU."""
    if name == "auto":
        return "pardiso" if pardiso_available() else "superlu"
    return name


def factorize(A: sp.spmatrix, backend: str = "superlu", **options) -> Factor:
    backend = resolve_backend(backend)
    try:
        cls = BACKENDS[backend]
    except KeyError:
        raise ValueError(f"unknown linear solver backend {backend!r}; available: {', '.join(BACKENDS)}") from None
    return cls(A, **options)
