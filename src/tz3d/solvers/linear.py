"""Sparse direct solvers behind one small interface: factorise once, solve many.

A backend is a callable ``factorize(A) -> Factor`` with ``Factor.solve(b)`` (b may be 2D).
SuperLU (SciPy) is ample for the 2D model (~1 300 dofs, ~30 us per solve); faster or
distributed backends (CHOLMOD, PARDISO, PETSc) register here as one class each.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
from collections.abc import Callable
from typing import Protocol

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from tz3d.solvers import mpi
from tz3d.solvers.columns import available_memory_bytes

MEMORY_CHECK_ENV = "TZ3D_MEMORY_CHECK"  # "off": factorise whatever the estimate says


class FactorMemoryError(MemoryError, RuntimeError):
    """A factorisation that would need more memory than the machine has free (checked before it
    starts: being killed by the kernel's out-of-memory killer says nothing). A RuntimeError too:
    the CLI reports it as one line, exit status 2."""


def check_factor_memory(need_bytes: float, n: int, what: str, options: str) -> None:
    """Refuse a factorisation of ``n`` unknowns whose estimated peak ``need_bytes`` exceeds the
    free memory, naming ``options`` (what the user can do instead)."""
    free = available_memory_bytes()
    if os.environ.get(MEMORY_CHECK_ENV, "").lower() == "off" or need_bytes <= free:
        return
    raise FactorMemoryError(
        f"factorising the {n}-unknown system needs about {need_bytes / 1e9:.1f} GB ({what}), and this machine has "
        f"{free / 1e9:.1f} GB free: {options}; or set {MEMORY_CHECK_ENV}=off to try anyway")


#: what a user of the 3D model can do about a factor too large for the machine
LARGE_FACTOR_OPTIONS = ("use a coarser mesh (--mesh-size, solid3d.mesh_size_m), or the petsc backend "
                        "(--solver petsc) under mpiexec over more machines, or with its factors on disk "
                        "(solid3d.petsc_out_of_core = true)")


def pardiso_memory_estimate(A: sp.spmatrix) -> float:
    """PARDISO's own prediction of the peak memory [bytes] of factorising A, from its analysis
    (phase 11) alone: max(iparm[14], iparm[15] + iparm[16]) kB (oneMKL's iparm table)."""
    f = PardisoFactor(A, analysis_only=True)
    return f.memory_bytes


class Factor(Protocol):
    def solve(self, b: np.ndarray) -> np.ndarray: ...


class SuperLUFactor:
    def __init__(self, A: sp.spmatrix) -> None:
        self._lu = spla.splu(sp.csc_matrix(A))

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._lu.solve(b)


def spd_lu_arrays(A: sp.spmatrix) -> tuple[spla.SuperLU, tuple[np.ndarray, ...]]:
    """SuperLU's factorisation Pr A Pc = L U of an SPD matrix (minimum degree on A^T + A, no
    pivoting), and its factors as arrays for a compiled triangular solve
    (``newmark_kernel.lu_solve``): L's and U's CSC indptr, indices and data (int64, float64,
    rows sorted), then perm_r and perm_c."""
    f = spla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                  options={"SymmetricMode": True})
    out = []
    for T in (f.L, f.U):
        T = sp.csc_matrix(T)
        T.sort_indices()
        out += [T.indptr.astype(np.int64), T.indices.astype(np.int64), np.ascontiguousarray(T.data, dtype=np.float64)]
    return f, (*out, f.perm_r.astype(np.int64), f.perm_c.astype(np.int64))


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

    def __init__(self, A: sp.spmatrix, indefinite: bool = False, upper: bool = False,
                 analysis_only: bool = False, single: bool = False) -> None:
        """``upper``: A is already its upper triangle, CSR with sorted indices. The analysis
        (phase 11) predicts the factorisation's memory (``memory_bytes``); one that would not
        fit in the free memory is refused (FactorMemoryError) before it starts.
        ``analysis_only``: stop after the analysis (pardiso_memory_estimate). ``single``: the
        factor in single precision (iparm(28) = 1): half the memory, and 0.55-0.6x the time of a
        complex factorisation at 62 000-134 000 dofs; its solves are accurate to about 1e-4 of
        the right-hand side only, and come back in double (MixedPrecisionFactor refines them)."""
        try:
            from pypardiso import PyPardisoSolver
        except ImportError:
            raise RuntimeError("the 'pardiso' backend needs pypardiso (pip install 'tz3d[fe3d]')") from None
        self.dtype = complex if np.iscomplexobj(A.data if sp.issparse(A) else A) else float
        # the factor's own precision (the data PARDISO reads and writes)
        self._fdtype = (np.complex64 if self.dtype is complex else np.float32) if single else self.dtype
        self.single = single
        if upper:
            self._A = A if A.dtype == self._fdtype else A.astype(self._fdtype)
        else:
            self._A = sp.triu(A, format="csr").astype(self._fdtype)
            self._A.sort_indices()
        # PARDISO's 1-based index arrays, made once (pypardiso's call makes them anew every time:
        # 5 ms per back-substitution at the default 3D mesh)
        self._ia = (self._A.indptr + 1).astype(np.int32)
        self._ja = (self._A.indices + 1).astype(np.int32)
        mtype = 6 if self.dtype is complex else (-2 if indefinite else 2)
        self._ps = PyPardisoSolver(mtype=mtype)
        # pypardiso searches the whole environment for libmkl_rt on every solver it creates (0.1-0.2 s);
        # its documented PYPARDISO_MKL_RT variable, set to the library it found, makes that once per process
        os.environ.setdefault("PYPARDISO_MKL_RT", self._ps.libmkl._name)
        if single:  # iparm(28) is read by the analysis only, and only with iparm(1) = 1: PARDISO's defaults first
            self._ps.libmkl.pardisoinit(self._ps.pt.ctypes.data_as(ctypes.POINTER(self._ps._pt_type[0])),
                                        ctypes.byref(ctypes.c_int32(mtype)),
                                        self._ps.iparm.ctypes.data_as(ctypes.POINTER(ctypes.c_int32)))
            self._ps.iparm[27] = 1
        self._ps.set_iparm(12, 0)
        zero = np.zeros(self._A.shape[0], dtype=self._fdtype)
        self._call(11, zero)
        iparm = self._ps.iparm
        self.memory_bytes = 1024.0 * max(int(iparm[14]), int(iparm[15]) + int(iparm[16]))
        if analysis_only:
            return
        check_factor_memory(self.memory_bytes, self._A.shape[0], "PARDISO's prediction from its analysis",
                            LARGE_FACTOR_OPTIONS)
        self._call(22, zero)
        # The defaults PARDISO filled in (iparm(1) = 0 before the first call) make every
        # solve run two steps of iterative refinement, each a back-substitution and a product
        # with A: 300 ms against 121 ms per solve at the default 3D mesh, same residual (2e-14).
        # 0 refines only when the factorisation perturbed pivots (indefinite or complex systems).
        self._ps.set_iparm(8, 0)

    def _call(self, phase: int, b: np.ndarray) -> np.ndarray:
        """One call of PARDISO's phase on the stored matrix; b (n,) or (n, k) in Fortran order."""
        ps = self._ps
        x = np.zeros_like(b)
        err = ctypes.c_int32(0)
        i32 = ctypes.POINTER(ctypes.c_int32)
        f64 = ctypes.POINTER(ctypes.c_double)
        ps._mkl_pardiso(ps.pt.ctypes.data_as(ctypes.POINTER(ps._pt_type[0])), ctypes.byref(ctypes.c_int32(1)),
                        ctypes.byref(ctypes.c_int32(1)), ctypes.byref(ctypes.c_int32(ps.mtype)),
                        ctypes.byref(ctypes.c_int32(phase)), ctypes.byref(ctypes.c_int32(self._A.shape[0])),
                        self._A.data.ctypes.data_as(f64), self._ia.ctypes.data_as(i32), self._ja.ctypes.data_as(i32),
                        ps.perm.ctypes.data_as(i32), ctypes.byref(ctypes.c_int32(1 if b.ndim == 1 else b.shape[1])),
                        ps.iparm.ctypes.data_as(i32), ctypes.byref(ctypes.c_int32(0)), b.ctypes.data_as(f64),
                        x.ctypes.data_as(f64), ctypes.byref(err))
        if err.value != 0:
            raise RuntimeError(f"PARDISO phase {phase} failed with error {err.value} (-4: zero pivot, "
                               "the matrix is singular: a part of the model without support?)")
        return np.ascontiguousarray(x)

    def refactor(self, A: sp.csr_matrix) -> None:
        """Numerical refactorisation (phase 22) of a matrix on the same pattern: the upper
        triangle, CSR, sorted indices, as the first one."""
        if A.nnz != self._A.nnz or not np.array_equal(A.indices, self._A.indices):
            raise ValueError("refactor needs the pattern of the first factorisation")
        self._A = A if A.dtype == self._fdtype else A.astype(self._fdtype)
        self._call(22, np.zeros(self._A.shape[0], dtype=self._fdtype))

    def solve(self, b: np.ndarray) -> np.ndarray:
        x = self._call(33, np.asfortranarray(np.asarray(b, dtype=self._fdtype)))
        return x.astype(self.dtype) if self.single else x

    def __del__(self) -> None:
        ps = getattr(self, "_ps", None)
        if ps is not None:
            try:
                self._call(-1, np.zeros(self._A.shape[0], dtype=self._fdtype))
            except Exception:  # noqa: BLE001 - interpreter shutdown
                pass


FACTOR_PRECISIONS = ("mixed", "double")

#: a mixed-precision solve is refined until every column's residual is within this share of its
#: right-hand side (2-norms): at 62 000 and 134 000 dofs one refinement step gets there at 25-240 Hz, and
#: the solution then differs from the double-precision factor's by about 1e-6 of itself
MIXED_RTOL = 1e-6
MIXED_MAX_STEPS = 4  # refinement steps before the solve is made again with a double-precision factor


class MixedPrecisionFactor:
    """Mixed precision: a single-precision PARDISO factor whose solves are refined in double
    against the double-precision matrix (iterative refinement, r = b - A x, x += A~^-1 r) until
    each column's residual is within ``rtol`` of its right-hand side. A solve that does not get
    there in MIXED_MAX_STEPS steps is made again by a double-precision factor, made once per
    matrix (``fallbacks`` counts them; ``refinements`` the steps). The single factor costs
    0.55-0.6x the double one's time and half its memory; each step costs a solve and a product
    by A. ``A``: symmetric (real, or complex symmetric), or its upper triangle (``upper``: CSR,
    sorted indices)."""

    def __init__(self, A: sp.spmatrix, upper: bool = False, indefinite: bool = False,
                 rtol: float = MIXED_RTOL) -> None:
        self._indefinite, self.rtol = indefinite, rtol
        self.refinements = self.fallbacks = 0
        self._set(A, upper)
        self._single = PardisoFactor(self._U, indefinite=indefinite, upper=True, single=True)

    def _set(self, A: sp.spmatrix, upper: bool) -> None:
        if upper:
            self._U = sp.csr_matrix(A)
        else:
            self._U = sp.triu(A, format="csr")
            self._U.sort_indices()
        self._double: PardisoFactor | None = None
        self.dtype = complex if np.iscomplexobj(self._U.data) else float

    def refactor(self, A: sp.csr_matrix) -> None:
        """A new matrix on the same pattern (its upper triangle, CSR, sorted indices)."""
        self._set(A, upper=True)
        self._single.refactor(self._U)

    def solve(self, b: np.ndarray) -> np.ndarray:
        if np.iscomplexobj(b) and self.dtype is float:  # a real factor: the two parts apart
            return self.solve(np.real(b)) + 1j * self.solve(np.imag(b))
        from tz3d.solvers.fused import upper_symmetric_product  # Numba: compiled where a sweep runs

        b = np.asarray(b, dtype=self.dtype)
        x = self._single.solve(b)
        limit = self.rtol * np.linalg.norm(b, axis=0)
        for step in range(MIXED_MAX_STEPS + 1):
            r = b - upper_symmetric_product(self._U, x)
            if np.all(np.linalg.norm(r, axis=0) <= limit):
                return x
            if step < MIXED_MAX_STEPS:
                x += self._single.solve(r)
                self.refinements += 1
        self.fallbacks += 1
        if self._double is None:
            self._double = PardisoFactor(self._U, indefinite=self._indefinite, upper=True)
        return self._double.solve(b)


class _SweepFactor:
    """A's factor at one frequency inside a :class:`DynamicStiffness` sweep: valid until the
    sweep's next factorisation (PARDISO holds one numerical factor per analysed pattern)."""

    def __init__(self, sweep: DynamicStiffness, generation: int) -> None:
        self._sweep, self._generation = sweep, generation

    def _factor(self):
        if self._generation != self._sweep.generation:
            raise RuntimeError("this frequency's factor was replaced by a later one of the same sweep "
                               "(factor(..., keep=True) makes one that stays)")
        return self._sweep._pardiso

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._factor().solve(b)


class DynamicStiffness:
    """A(w) = K + i w C - w^2 M for a sweep over frequencies on one sparsity pattern.

    The upper triangle of the pattern of K + C + M is built once, with each matrix's entries
    on it, so a frequency's matrix is one compiled pass over three arrays into a buffer the
    sweep keeps (``fused.dynamic_data``). With PARDISO the ordering and symbolic factorisation
    (its phase 11: a fifth to a quarter of a complex factorisation at 56 000-123 000 dofs) are
    also made once, and each frequency is a numerical refactorisation (phase 22). ``factor(w)``
    is then valid until the next one; ``keep=True`` makes a factor of its own.
    Other backends factorise each frequency anew.

    ``like``: an earlier sweep whose K, C and M had the same upper-triangle patterns (a fit that
    changes the values on one mesh: calibrate --model 3d). Its pattern, the places of each
    matrix's entries on it and its PARDISO analysis are taken over (3.5 s of a sweep's
    26 factorisations at 134 000 dofs), and it can factorise no more; with other patterns it
    is ignored.
    """

    def __init__(self, K: sp.spmatrix, C: sp.spmatrix, M: sp.spmatrix, backend: str,
                 precision: str = "double", like: DynamicStiffness | None = None) -> None:
        """``precision`` (the system's factor_precision, solid3d.factor_precision in 3D):
        ``mixed``, PARDISO's factor in single precision with each solve refined in double
        (MixedPrecisionFactor), or ``double``. Other backends factorise in double."""
        if precision not in FACTOR_PRECISIONS:
            raise ValueError(f"factor precision {precision!r}; allowed: {', '.join(FACTOR_PRECISIONS)}")
        self.backend = complex_backend(backend)
        self.precision = precision
        self.generation = 0
        self._pardiso: PardisoFactor | MixedPrecisionFactor | None = None
        uppers = [_canonical_upper(A) for A in (K, C, M)]
        if like is not None and like.precision == precision and like.backend == self.backend and all(
                np.array_equal(U.indptr, p[0]) and np.array_equal(U.indices, p[1])
                for U, p in zip(uppers, like._patterns, strict=True)):
            self._pattern, self._patterns, self._places = like._pattern, like._patterns, like._places
            self._pardiso, like._pardiso = like._pardiso, None
            like.generation += 1  # the earlier sweep's factors are gone
        else:
            from tz3d.solvers.fused import places_in

            # the union of the three patterns, on ones: nothing cancels, explicit zeros included
            pattern = sum((sp.csr_matrix((np.ones(U.nnz), U.indices, U.indptr), shape=U.shape) for U in uppers[1:]),
                          sp.csr_matrix((np.ones(uppers[0].nnz), uppers[0].indices, uppers[0].indptr),
                                        shape=uppers[0].shape))
            pattern.sum_duplicates()
            self._pattern = sp.csr_matrix((np.ones(pattern.nnz, dtype=complex), pattern.indices, pattern.indptr),
                                          shape=pattern.shape)
            self._patterns = [(U.indptr, U.indices) for U in uppers]
            self._places = [places_in(pattern, U) for U in uppers]
        self._data = []
        for U, places in zip(uppers, self._places, strict=True):  # K may be complex (hysteretic damping, K + i H)
            d = np.zeros(self._pattern.nnz, dtype=complex if np.iscomplexobj(U.data) else float)
            d[places] = U.data  # canonical: each entry once
            self._data.append(d)
        self._buffer = np.empty(self._pattern.nnz, dtype=complex)

    def matrix(self, w: float, out: np.ndarray | None = None) -> sp.csr_matrix:
        """The upper triangle of A(w) (complex, CSR, sorted indices), its values in ``out``
        (a new array if None), its index arrays the sweep's own, shared by every frequency."""
        data = np.empty(self._pattern.nnz, dtype=complex) if out is None else out
        from tz3d.solvers.fused import dynamic_data

        dynamic_data(*self._data, float(w), data)
        P = self._pattern
        return sp.csr_matrix((data, P.indices, P.indptr), shape=P.shape, copy=False)

    def factor(self, w: float, keep: bool = False) -> Factor:
        if self.backend != "pardiso" or keep:
            A = self.matrix(w)
            if self.backend == "pardiso" and self.precision == "mixed":
                return MixedPrecisionFactor(A, upper=True)
            full = A + sp.triu(A, k=1, format="csr").T
            return factorize(full.tocsc(), self.backend)
        A = self.matrix(w, out=self._buffer)  # the factor holds it until the next frequency
        if self._pardiso is None:
            self._pardiso = MixedPrecisionFactor(A, upper=True) if self.precision == "mixed" else \
                PardisoFactor(A, upper=True)
        else:
            self._pardiso.refactor(A)
        self.generation += 1
        return _SweepFactor(self, self.generation)


def _canonical_upper(A: sp.spmatrix) -> sp.csr_matrix:
    """The upper triangle of A, CSR, sorted, each entry once."""
    U = sp.triu(A, format="csr")
    U.sum_duplicates()  # sorts the indices too
    return U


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


PETSC_METHODS = {  # name: (KSP type, PC type, PETSc options)
    "gamg": ("cg", "gamg", {"pc_gamg_threshold": 0.01, "mg_levels_ksp_max_it": 2}),
    "hypre": ("cg", "hypre", {"pc_hypre_type": "boomeramg", "pc_hypre_boomeramg_nodal_coarsen": 6,
                              "pc_hypre_boomeramg_vec_interp_variant": 3, "pc_hypre_boomeramg_strong_threshold": 0.5}),
    "mumps": ("preonly", "cholesky", {"pc_factor_mat_solver_type": "mumps"}),
}
PETSC_METHOD_NAMES = sorted(PETSC_METHODS)  # a method travels to the serving ranks as its index here


def looks_symmetric(A: sp.spmatrix, rtol: float = 1e-10, seed: int = 0) -> bool:
    """x^T A y = y^T A x for random x, y: a symmetry test in two products, without A^T's copy
    (1 GB at a million dofs)."""
    rng = np.random.default_rng(seed)
    x, y = rng.standard_normal(A.shape[0]), rng.standard_normal(A.shape[0])
    ay, ax = A @ y, A @ x
    return bool(abs(x @ ay - y @ ax) <= rtol * np.linalg.norm(x) * np.linalg.norm(ay))


class DistributedSystem:
    """The collective half of the ``petsc`` backend: one matrix, its KSP and its vectors, built
    and used by every rank together. Rank 0 holds the whole matrix and the right-hand sides and
    gets the solutions; every rank keeps only its block of rows (PETSc's near-equal split).
    The other ranks build and use it on rank 0's requests (tz3d/solvers/mpi.py)."""

    def __init__(self, A: sp.csr_matrix | None, n: int, method: str, tol: float, max_iterations: int,
                 out_of_core: bool, symmetric: bool, nullspace: np.ndarray | None, n_null: int) -> None:
        PETSc = mpi.petsc()
        self._PETSc = PETSc
        comm = PETSc.COMM_WORLD
        self.n = n
        self._M = _distributed_matrix(PETSc, A, n)
        ksp_type, pc_type, opts = PETSC_METHODS[method]
        if out_of_core and method == "mumps":
            opts = {**opts, "mat_mumps_icntl_22": 1}  # MUMPS's factors on disk
        if pc_type == "cholesky":
            # MUMPS's LDL^T of the 3D model's symmetric systems: one triangle stored (a 434 390-dof static
            # run peaked at 9.8 GB against 12.9 GB with LU, docs/benchmarks.md); LU for one not symmetric
            if symmetric:
                self._M.setOption(PETSc.Mat.Option.SYMMETRIC, True)
            else:
                pc_type = "lu"
        self._x, self._b = self._M.createVecs()
        self._scatter, self._zero = PETSc.Scatter().toZero(self._x)  # the whole vector, on rank 0
        self._null = []
        for j in range(n_null):
            v = self._M.createVecRight()
            self._put(v, None if nullspace is None else nullspace[:, j])
            self._null.append(v)
        if self._null:
            self._M.setNearNullSpace(PETSc.NullSpace().create(vectors=self._null, comm=comm))
        options = PETSc.Options()
        prefix = "tz3d_"  # PETSC_OPTIONS="-tz3d_ksp_monitor -tz3d_pc_gamg_threshold 0.05" reaches this solver
        ours = [key for key in opts if not options.hasName(prefix + key)]  # the user's options win
        for key in ours:
            options.setValue(prefix + key, opts[key])
        self._ksp = PETSc.KSP().create(comm)
        self._ksp.setOptionsPrefix(prefix)
        self._ksp.setOperators(self._M)
        self._ksp.setType(ksp_type)
        self._ksp.getPC().setType(pc_type)
        self._ksp.setTolerances(rtol=tol, max_it=max_iterations)
        self._ksp.setFromOptions()  # the prefixed defaults above; -ksp_* / -pc_* on the command line as usual
        self._ksp.setUp()
        for key in ours:
            options.delValue(prefix + key)
        self.method = method

    def _put(self, v, full: np.ndarray | None) -> None:
        """Rank 0's whole vector ``full`` into the distributed ``v``."""
        if full is not None:
            self._zero.setArray(full)
        self._scatter.scatter(self._zero, v, addv=self._PETSc.InsertMode.INSERT,
                              mode=self._PETSc.ScatterMode.REVERSE)

    def _get(self, v) -> np.ndarray | None:
        """The distributed ``v`` whole on rank 0 (None elsewhere)."""
        self._scatter.scatter(v, self._zero, addv=self._PETSc.InsertMode.INSERT,
                              mode=self._PETSc.ScatterMode.FORWARD)
        return np.array(self._zero.getArray(), copy=True) if self._zero.getSize() else None

    def solve(self, cols: np.ndarray | None, k: int, guess: np.ndarray | None, has_guess: bool):
        """Solve for ``k`` columns (rank 0's ``cols``, n x k); returns (solutions on rank 0, the
        Krylov iterations of each)."""
        if self.method == "mumps" and k > 1:
            return self._solve_block(cols, k), [1] * k
        out = None if cols is None else np.empty_like(cols)
        iterations = []
        self._ksp.setInitialGuessNonzero(has_guess and self.method != "mumps")
        for j in range(k):
            self._put(self._b, None if cols is None else cols[:, j])
            if has_guess:
                self._put(self._x, None if guess is None else guess[:, j])
            self._ksp.solve(self._b, self._x)
            reason = self._ksp.getConvergedReason()
            if reason < 0:  # the same on every rank: each raises (a serving rank goes on serving)
                raise RuntimeError(f"PETSc {self.method} did not converge (KSP reason {reason}, "
                                   f"{self._ksp.getIterationNumber()} iterations)")
            iterations.append(self._ksp.getIterationNumber())
            x = self._get(self._x)
            if out is not None:
                out[:, j] = x
        return out, iterations

    def _solve_block(self, cols: np.ndarray | None, k: int) -> np.ndarray | None:
        """Several right-hand sides in one MUMPS solve (MatMatSolve with the factor at hand: the
        pass-by's rail and contact columns)."""
        PETSc = self._PETSc
        comm = PETSc.COMM_WORLD
        lo, hi = self._x.getOwnershipRange()
        local = np.empty((hi - lo, k), order="F")
        for j in range(k):
            self._put(self._b, None if cols is None else cols[:, j])
            local[:, j] = self._b.getArray()
        factor = self._ksp.getPC().getFactorMatrix()
        B = PETSc.Mat().createDense(((hi - lo, self.n), (None, k)), array=local, comm=comm)
        X = PETSc.Mat().createDense(((hi - lo, self.n), (None, k)), comm=comm)
        X.setUp()
        B.assemble()
        X.assemble()
        factor.matSolve(B, X)
        solved = np.array(X.getDenseArray(), copy=True)
        B.destroy()
        X.destroy()
        out = None if cols is None else np.empty_like(cols)
        for j in range(k):
            self._x.setArray(solved[:, j])
            x = self._get(self._x)
            if out is not None:
                out[:, j] = x
        return out

    def destroy(self) -> None:
        """Collective (MUMPS's clean-up is): every rank at the same request."""
        for name in ("_ksp", "_M", "_x", "_b", "_zero", "_scatter"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.destroy()
        for v in self._null:
            v.destroy()


def _distributed_matrix(PETSc, A: sp.csr_matrix | None, n: int):
    """The AIJ matrix of rank 0's ``A`` with each rank's block of rows: in one process A itself;
    under mpiexec first held by rank 0 alone, then moved into the row blocks by PETSc
    (MatCreateSubMatrix), so that no rank but 0 ever holds the whole matrix."""
    comm = PETSc.COMM_WORLD

    def aij(B, rows):
        return PETSc.Mat().createAIJ(size=((rows, n), (rows, n)), comm=comm, csr=(
            B.indptr.astype(PETSc.IntType), B.indices.astype(PETSc.IntType), B.data))

    if comm.getSize() == 1:
        M = aij(A, n)
        M.assemble()
        return M
    held = A if A is not None else sp.csr_matrix((0, n))
    M0 = aij(held, held.shape[0])
    M0.assemble()
    lo, hi = _row_block(n, comm.getSize(), comm.getRank())
    rows = PETSc.IS().createStride(hi - lo, first=lo, step=1, comm=comm)
    M = M0.createSubMatrix(rows, rows)
    M0.destroy()
    rows.destroy()
    return M


# requests of rank 0 to the serving ranks (tz3d/solvers/mpi.py); arguments as numbers
_OPEN, _SOLVE, _FREE = 1, 2, 3
_systems: dict[int, DistributedSystem] = {}  # every rank: the live systems by number
_retired: list[int] = []  # rank 0: systems whose solver is gone, to be freed together at the next request
_next_id = [0]


def _serve_open(args: np.ndarray) -> None:
    sid, n, method, tol, max_it, ooc, sym, n_null = args[:8]
    _systems[int(sid)] = DistributedSystem(None, int(n), PETSC_METHOD_NAMES[int(method)], float(tol), int(max_it),
                                           bool(ooc), bool(sym), None, int(n_null))


def _serve_solve(args: np.ndarray) -> None:
    sid, k, has_guess = args[:3]
    try:
        _systems[int(sid)].solve(None, int(k), None, bool(has_guess))
    except RuntimeError:  # did not converge: rank 0 raises it for all
        pass


def _serve_free(args: np.ndarray) -> None:
    _systems.pop(int(args[0])).destroy()


def _free_all() -> None:
    for sid in sorted(_systems):
        _systems.pop(sid).destroy()


def _free_retired() -> None:
    while _retired:
        sid = _retired.pop(0)
        mpi.request(_FREE, sid)
        _systems.pop(sid).destroy()


def _register_requests() -> None:
    mpi.register(_OPEN, _serve_open)
    mpi.register(_SOLVE, _serve_solve)
    mpi.register(_FREE, _serve_free)
    mpi.on_exit(_free_all)


class PETScSolver:
    """A Krylov solver with a preconditioner, or MUMPS, through petsc4py; under ``mpiexec -n N``
    the matrix and its factor are distributed by rows over the ranks.

    Rank 0 runs the command and holds the assembled matrix; the other ranks receive only their
    rows and serve the factorisation and the solves (tz3d/solvers/mpi.py), so the contact Newton and
    the time stepping run on rank 0 alone. ``method``: ``mumps`` (distributed direct), ``gamg``
    (smoothed aggregation with the rigid-body near-nullspace, CG) or ``hypre`` (BoomerAMG with
    nodal coarsening, CG); on the default mesh the AMG options need 323 (gamg) and 234 (hypre)
    iterations to 1e-9, 53 and 147 s, against MUMPS's 5.6 s factorisation
    (docs/benchmarks.md). Each solve starts from the previous solution of the same shape (a
    time step's neighbour); ``iterations`` records the Krylov iterations of every solve. Real
    matrices only (Debian's petsc4py is the real build): complex harmonic systems go to
    another backend.
    """

    def __init__(self, A: sp.spmatrix, near_nullspace: np.ndarray | None = None, tol: float = 1e-9,
                 method: str = "mumps", max_iterations: int = 2000, out_of_core: bool = False) -> None:
        if np.iscomplexobj(A.data if sp.issparse(A) else A):
            raise ValueError("the 'petsc' backend solves real systems only (this petsc4py is the real build); "
                             "use solid3d.linear_solver = 'pardiso' or 'superlu' for receptances")
        if method not in PETSC_METHODS:
            raise ValueError(f"unknown PETSc method {method!r}; allowed: {', '.join(PETSC_METHOD_NAMES)}")
        mpi.petsc()  # the PETSc hint before anything is asked of the other ranks
        A = sp.csr_matrix(A, dtype=float)
        A.sort_indices()
        n = A.shape[0]
        if method == "mumps" and not out_of_core:
            check_mumps_memory(A)
        symmetric = PETSC_METHODS[method][1] == "cholesky" and looks_symmetric(A)
        null = None
        if near_nullspace is not None and method == "gamg":
            null, _ = np.linalg.qr(np.asarray(near_nullspace, dtype=float))  # NullSpace wants orthonormal vectors
        n_null = 0 if null is None else null.shape[1]
        _free_retired()
        self._id = _next_id[0]
        _next_id[0] += 1
        mpi.request(_OPEN, self._id, n, PETSC_METHOD_NAMES.index(method), tol, max_iterations, out_of_core,
                    symmetric, n_null)
        self._system = _systems[self._id] = DistributedSystem(A, n, method, tol, max_iterations, out_of_core,
                                                              symmetric, null, n_null)
        self._ksp = self._system._ksp
        self.n, self.method = n, method
        self.iterations: list[int] = []
        self._last: dict[tuple, np.ndarray] = {}

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.asarray(b, dtype=float)
        cols = b.reshape(b.shape[0], -1)
        guess = self._last.get(cols.shape)
        has_guess = guess is not None and self.method != "mumps"
        _free_retired()
        mpi.request(_SOLVE, self._id, cols.shape[1], has_guess)
        out, iterations = self._system.solve(cols, cols.shape[1], guess, has_guess)
        self.iterations += iterations
        if self.method != "mumps":
            self._last[cols.shape] = out.copy()
        return out.reshape(b.shape)

    def __del__(self) -> None:
        sid = getattr(self, "_id", None)
        try:
            if sid not in _systems:
                return
            if mpi.size() == 1:
                _systems.pop(sid).destroy()
            else:  # collective: freed on every rank at rank 0's next request (or at exit)
                _retired.append(sid)
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


MUMPS_CHECK_FROM = 200_000  # unknowns: smaller systems are not worth an extra analysis


def check_mumps_memory(A: sp.csr_matrix) -> None:
    """Before MUMPS factorises in memory: PARDISO's analysis of the same matrix predicts the factor
    (both order by METIS nested dissection), checked against this machine's free memory, which
    the ranks of one machine share. Ranks on several machines: set TZ3D_MEMORY_CHECK=off."""
    if A.shape[0] < MUMPS_CHECK_FROM or not pardiso_available() or os.environ.get(MEMORY_CHECK_ENV, "").lower() == "off":
        return
    check_factor_memory(pardiso_memory_estimate(A), A.shape[0],
                        "PARDISO's analysis of the same matrix, as a prediction of MUMPS's factor",
                        "set solid3d.petsc_out_of_core = true (MUMPS's factors on disk), spread the ranks over "
                        "more machines, or use a coarser mesh (--mesh-size)")


def _row_block(n: int, size: int, rank: int) -> tuple[int, int]:
    """Rows [lo, hi) of ``rank``: n split into ``size`` near-equal blocks, as PETSc splits them."""
    base, extra = divmod(n, size)
    lo = rank * base + min(rank, extra)
    return lo, lo + base + (1 if rank < extra else 0)


BACKENDS: dict[str, Callable[[sp.spmatrix], Factor]] = {
    "superlu": SuperLUFactor, "banded-cholesky": BandedCholeskyFactor, "pardiso": PardisoFactor,
    "amg": AMGSolver, "petsc": PETScSolver,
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


def complex_backend(name: str) -> str:
    """The backend for complex (harmonic) systems: the named one when it takes them, else the
    direct solver 'auto' picks (AMG/CG and the real PETSc build solve real SPD systems only;
    under mpiexec every rank then sweeps the receptance on its own)."""
    return resolve_backend("auto") if name in ("amg", "petsc") else resolve_backend(name)


def blas_beside(backend: str):
    """Context in which the BLAS thread pool of NumPy and SciPy (OpenBLAS) runs on one thread
    while ``backend`` solves with threads of its own (PARDISO: MKL's OpenMP threads). OpenBLAS's
    idle workers spin after every dense call and take the cores PARDISO needs: in a 3D pass-by at
    the 0.6 m mesh a back-substitution took 98 ms between the step's small dense products
    against 46 ms alone (docs/benchmarks.md). The dense work beside the solves is small (the
    contact Newton's 4x4 and open-element systems), so one thread loses nothing there."""
    if backend != "pardiso":
        return contextlib.nullcontext()
    try:
        from threadpoolctl import threadpool_info, threadpool_limits
    except ImportError:  # without the fe3d extra's threadpoolctl: as before, only slower
        return contextlib.nullcontext()
    # keyed by library prefix (an "openblas" key would be ignored; "blas" would take MKL too)
    return threadpool_limits(limits={i["prefix"]: 1 for i in threadpool_info() if i["internal_api"] == "openblas"})


def factorize(A: sp.spmatrix, backend: str = "superlu", **options) -> Factor:
    backend = resolve_backend(backend)
    try:
        cls = BACKENDS[backend]
    except KeyError:
        raise ValueError(f"unknown linear solver backend {backend!r}; available: {', '.join(BACKENDS)}") from None
    return cls(A, **options)


_register_requests()


def factorize_system(system, A: sp.spmatrix) -> Factor:
    """Factorise (or precondition) a matrix of a TrackSystem with the system's backend."""
    return factorize(A, system.backend, **system.solver_options)


def solver_metadata(system) -> dict:
    """Which linear solver a system runs, and on how many MPI ranks (result attributes of 3D runs)."""
    method = system.solver_options.get("method")
    return {"linear_solver": system.backend + (f" ({method})" if method else ""), "mpi_ranks": mpi.size()}
