"""Harmonic response of the unloaded linear track: (K + i w C - w^2 M) u = f.

The contact state is that of the gravity equilibrium (a sleeper hanging in a void is open).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from tz3d.solvers.linear import DynamicStiffness
from tz3d.solvers.static import StaticState, solve_static
from tz3d.system import TrackSystem


def linearised_matrices(system: TrackSystem, state: StaticState | None = None
                        ) -> tuple[sp.csc_matrix, sp.csc_matrix, sp.csc_matrix]:
    """K, C, M with the unilateral elements open where the gravity state has them open; K is
    K + i H (complex) where the system has hysteretic damping."""
    state = solve_static(system) if state is None else state
    uni = system.unilateral
    B = uni.selector(system.n_dof)
    open_ = ~state.closed
    K = system.K - B @ sp.diags(np.where(open_, uni.stiffness, 0.0)) @ B.T
    C = system.C - B @ sp.diags(np.where(open_, uni.damping, 0.0)) @ B.T
    if system.H is not None:
        K = K + 1j * system.H
    return K.tocsc(), C.tocsc(), system.M


class BandedSweep:
    """K + i w C - w^2 M for many w on one band (reverse Cuthill-McKee), LAPACK zgbsv per w.

    The 2D track's matrices have a half-bandwidth of ~13 after reordering: a banded complex
    LU then costs ~0.7 ms at 1 300 dofs against ~1.7 ms for SuperLU with its sparse sums
    (docs/benchmarks.md). The band arrays of K, C and M are built once; per frequency they are
    only combined.
    """

    def __init__(self, K: sp.spmatrix, C: sp.spmatrix, M: sp.spmatrix) -> None:
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        pattern = (abs(K) + abs(C) + abs(M)).tocsr()
        pattern.eliminate_zeros()
        self.perm = reverse_cuthill_mckee(pattern, symmetric_mode=True)
        n = K.shape[0]
        bands = []
        for A in (K, C, M):
            Ap = sp.csr_matrix(A)[self.perm][:, self.perm].tocoo()
            keep = Ap.data != 0  # stored zeros (the mass matrix has some off the band) widen nothing
            bands.append(sp.coo_matrix((Ap.data[keep], (Ap.row[keep], Ap.col[keep])), shape=Ap.shape))
        self.bw = max((int(np.max(np.abs(Ap.col - Ap.row))) if Ap.nnz else 0) for Ap in bands)
        kl = ku = self.bw
        self.abs = []
        for Ap in bands:  # gbsv storage: A(i, j) at row kl + ku + i - j (the first kl rows hold the LU's fill)
            ab = np.zeros((2 * kl + ku + 1, n))
            np.add.at(ab, (kl + ku + Ap.row - Ap.col, Ap.col), Ap.data)
            self.abs.append(ab)
        from scipy.linalg import lapack

        self._gbsv = lapack.zgbsv

    def solve(self, omega: float, b: np.ndarray) -> np.ndarray:
        abK, abC, abM = self.abs
        ab = abK + (1j * omega) * abC - (omega * omega) * abM
        x, info = self._gbsv(self.bw, self.bw, ab, np.asarray(b, dtype=complex)[self.perm])[2:]
        if info != 0:
            raise np.linalg.LinAlgError(f"banded LU failed at {omega / (2 * np.pi):g} Hz (info={info}): singular")
        out = np.empty_like(x)
        out[self.perm] = x
        return out


_SWEEP_CACHE: dict[bytes, np.ndarray] = {}  # digest of the sweep's inputs -> responses (a few recent ones)
SWEEP_CACHE_SIZE = 8


def _sweep_digest(mats, frequencies, force, observe) -> bytes:
    """Digest of everything a harmonic sweep depends on: equal digests, equal responses. Lets a
    fit that changes only the vehicle or the rail profile (no track matrix) skip the sweep."""
    import hashlib

    h = hashlib.blake2b(digest_size=20)
    for A in (*mats, sp.csr_matrix(observe)):
        A = sp.csr_matrix(A)
        for part in (A.indptr, A.indices, A.data):
            h.update(np.ascontiguousarray(part).tobytes())
    for part in (frequencies, force):
        h.update(np.ascontiguousarray(part).tobytes())
    return h.digest()


def harmonic_response(system: TrackSystem, frequencies: np.ndarray, force: np.ndarray,
                      observe: sp.spmatrix, state: StaticState | None = None, progress=None) -> np.ndarray:
    """Complex responses ``observe @ u`` to unit-amplitude force vectors.

    ``force`` is one vector (result n_obs x n_freq) or a matrix of them, one per column (result
    n_obs x n_freq x n_forces): each frequency is factorised once for all of them. ``state`` is
    the gravity state if the caller has it already. The 2D model uses a banded LU
    (:class:`BandedSweep`); the last few sweeps are remembered by a digest of their inputs.
    """
    K, C, M = linearised_matrices(system, state)
    frequencies = np.asarray(frequencies, dtype=float)
    f = np.asarray(force, dtype=complex)
    single = f.ndim == 1
    f2 = f[:, None] if single else f
    key = _sweep_digest((K, C, M), frequencies, f2, observe)
    out = _SWEEP_CACHE.get(key)
    if out is None:
        out = np.empty((observe.shape[0], frequencies.size, f2.shape[1]), dtype=complex)
        if system.banded:  # a beam model: narrow band (a 3D mesh's band is wide: sparse LU)
            band = BandedSweep(K, C, M)
            solve = band.solve
        else:
            sweep = DynamicStiffness(K, C, M, system.backend, system.factor_precision)

            def solve(w, b):
                return sweep.factor(w).solve(b)
        for k, fr in enumerate(frequencies):
            u = solve(2 * np.pi * fr, f2)
            out[:, k, :] = observe @ u
            if progress is not None:
                progress(k + 1, frequencies.size)
        while _SWEEP_CACHE and len(_SWEEP_CACHE) >= SWEEP_CACHE_SIZE:
            _SWEEP_CACHE.pop(next(iter(_SWEEP_CACHE)))
        if SWEEP_CACHE_SIZE:
            _SWEEP_CACHE[key] = out
    elif progress is not None:
        progress(frequencies.size, frequencies.size)
    out = out.copy()
    return out[:, :, 0] if single else out


# --- dense sweeps by a reduced-order model ------------------------------------------------

ROM_TOLERANCE = 2e-3  # relative change of the observed magnitudes between successive models that stops the greedy
ROM_CHECK_TOLERANCE = 0.01  # error against a direct solve at a check frequency that sends it back to enrich
ROM_MAX_POINTS = 40
ROM_MOMENTS = 8  # the response and its first seven frequency derivatives per factorisation (one solve each)


@dataclass
class ReducedSweep:
    """What a reduced sweep did: expansion and check frequencies, the check errors, the cost."""

    expansion_hz: list[float] = field(default_factory=list)
    check_hz: list[float] = field(default_factory=list)
    check_error: float = float("nan")  # max relative magnitude error at check_hz against direct solves
    basis_size: int = 0
    factorisations: int = 0


class _Projection:
    """A real orthonormal basis V and K, C, M, F and the observation projected on it, grown
    block by block (each block costs one product per matrix with the new columns only)."""

    def __init__(self, K: sp.spmatrix, C: sp.spmatrix, M: sp.spmatrix, F: np.ndarray, observe: sp.spmatrix):
        self.mats = (K, C, M)
        self.F, self.observe = F, observe
        self.V = np.zeros((K.shape[0], 0))
        self.reduced = [np.zeros((0, 0)) for _ in range(3)]

    def add(self, W: np.ndarray) -> None:
        for _ in range(2):  # block Gram-Schmidt, twice is enough
            W = W - self.V @ (self.V.T @ W)
        U, s, _ = np.linalg.svd(W, full_matrices=False)
        W = U[:, s > 1e-10 * max(s.max(initial=0.0), 1e-300)]
        for i, A in enumerate(self.mats):
            AW = A @ W
            cross = self.V.T @ AW
            self.reduced[i] = np.block([[self.reduced[i], cross], [cross.T, W.T @ AW]])
        self.V = np.hstack([self.V, W])

    def outputs(self, omega: np.ndarray) -> np.ndarray:
        """observe @ u(omega) of the reduced model: n_obs x n_freq x n_forces.

        By the poles of the reduced model: (K + sC + s^2 M) y = F in first-order form
        (s A1 + A0) z = b, z = [y, s y], with A1 = [[C, M], [M, 0]] and A0 = [[K, 0], [0, -M]]
        symmetric, so (s A1 + A0)^-1 = sum_k v_k v_k^T / ((s - lambda_k) v_k^T A1 v_k): one
        eigendecomposition per basis, then O(r) per frequency. Checked against direct reduced
        solves at three frequencies (a nearly defective pencil falls back to them all)."""
        import scipy.linalg as sla

        Kr, Cr, Mr = self.reduced
        r = Kr.shape[0]
        Fr = self.V.T @ self.F
        Or = np.asarray(self.observe @ self.V)
        Z = np.zeros((r, r))
        A1 = np.block([[Cr, Mr], [Mr, Z]])
        A0 = np.block([[Kr, Z], [Z, -Mr]])
        w, vecs = sla.eig(A0, A1)
        poles = -w
        a = np.einsum("ik,ij,jk->k", vecs, A1, vecs)
        left = Or @ vecs[:r]  # n_obs x 2r
        right = (vecs[:r].T @ Fr) / a[:, None]  # 2r x n_forces
        s = 1j * omega
        H = np.einsum("ok,fk,km->ofm", left, 1.0 / (s[:, None] - poles[None, :]), right)
        probe = np.unique(np.linspace(0, omega.size - 1, 3).astype(int))
        Ap = Kr[None] + s[probe, None, None] * Cr[None] + (s[probe] ** 2)[:, None, None] * Mr[None]
        Hp = np.einsum("or,frm->ofm", Or, np.linalg.solve(Ap, np.broadcast_to(Fr, (probe.size, *Fr.shape))))
        if np.max(np.abs(Hp - H[:, probe])) > 1e-6 * np.max(np.abs(Hp)):
            A = Kr[None] + s[:, None, None] * Cr[None] + (s ** 2)[:, None, None] * Mr[None]
            H = np.einsum("or,frm->ofm", Or, np.linalg.solve(A, np.broadcast_to(Fr, (omega.size, *Fr.shape))))
        return H


def _relative_change(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|(|a| - |b|)| / |b| per frequency, the worst observed row and force (axis 1 is frequency)."""
    e = np.abs(np.abs(a) - np.abs(b)) / np.maximum(np.abs(b), 1e-300)
    return np.moveaxis(e, 1, 0).reshape(e.shape[1], -1).max(axis=1)


def reduced_harmonic_response(system: TrackSystem, frequencies: np.ndarray, force: np.ndarray,
                              observe: sp.spmatrix, state: StaticState | None = None, *,
                              check_rows: slice | None = None, progress=None,
                              tol: float = ROM_TOLERANCE) -> tuple[np.ndarray, ReducedSweep]:
    """``harmonic_response`` on a dense grid from a few factorisations.

    Multi-point rational Krylov (a Galerkin projection of K, C, M on a real basis, so the
    reduced model is again a damped second-order system): at each expansion frequency the
    response and its first ROM_MOMENTS - 1 frequency derivatives (one more solve each with the
    same factor) join the basis. The next expansion point is where the last enrichment changed the model most; the
    greedy stops when the observed magnitudes (rows ``check_rows``) change by less than ``tol``
    between successive models. The result is then checked by direct solves at two grid
    frequencies that were not expansion points (where the last enrichment moved the model
    most, and the one farthest from every expansion point); a check error above
    ROM_CHECK_TOLERANCE makes them expansion points and the search goes on.
    """
    K, C, M = linearised_matrices(system, state)
    f = np.asarray(force, dtype=float)
    single = f.ndim == 1
    F = f[:, None] if single else f
    freqs = np.asarray(frequencies, dtype=float)
    omega = 2 * np.pi * freqs
    rows = check_rows if check_rows is not None else slice(None)
    proj = _Projection(K, C, M, F, observe)
    info = ReducedSweep()
    Kc, Cc, Mc = (sp.csc_matrix(A, dtype=complex) for A in (K, C, M))

    sweep = DynamicStiffness(K, C, M, system.backend, system.factor_precision)

    def direct(w: float, keep: bool = False) -> tuple[np.ndarray, object]:
        """The response at w and its factor (``keep``: one that outlives the next factorisation)."""
        fac = sweep.factor(w, keep=keep)
        info.factorisations += 1
        return fac.solve(F.astype(complex)), fac

    def expand(fr: float, solved: tuple | None = None) -> None:
        """``solved``: the (response, factor) of a check at fr, reused rather than refactorised."""
        w = 2 * np.pi * fr
        U, fac = direct(w) if solved is None else solved
        moments = [U]
        for k in range(1, ROM_MOMENTS):  # derivatives in omega: A u^(k) = -k A' u^(k-1) - k(k-1)/2 A'' u^(k-2)
            rhs = -k * (1j * (Cc @ moments[-1]) - 2 * w * (Mc @ moments[-1]))
            if k >= 2:
                rhs += k * (k - 1) * (Mc @ moments[-2])
            moments.append(fac.solve(rhs))
        proj.add(np.hstack([part for u in moments for part in (u.real, u.imag)]))
        info.expansion_hz.append(float(fr))
        if progress is not None:
            progress(len(info.expansion_hz), ROM_MAX_POINTS)

    H = None
    for fr in (freqs.min(), freqs.max(), math.sqrt(freqs.min() * freqs.max())):
        expand(fr)
        H, H_prev = proj.outputs(omega), H
    while True:
        while len(info.expansion_hz) < ROM_MAX_POINTS:
            change = _relative_change(H_prev[rows], H[rows])
            if change.max() < tol:
                break
            change[np.isin(freqs, info.expansion_hz)] = -1.0
            expand(freqs[int(np.argmax(change))])
            H, H_prev = proj.outputs(omega), H
        change = _relative_change(H_prev[rows], H[rows])
        change[np.isin(freqs, info.expansion_hz)] = -1.0
        # check where the last enrichment still moved the model most, and at the widest gap
        gaps = np.array([min(abs(math.log(fr / e)) for e in info.expansion_hz) for fr in freqs])
        checks = list(dict.fromkeys(int(i) for i in (np.argmax(change), np.argmax(gaps))))
        solved = {i: direct(omega[i], keep=True) for i in checks}  # both may become expansion points
        errors = [float(_relative_change(H[rows][:, i:i + 1], np.asarray(observe @ solved[i][0])[rows][:, None])[0])
                  for i in checks]
        info.check_hz, info.check_error = [float(freqs[i]) for i in checks], max(errors)
        if info.check_error <= ROM_CHECK_TOLERANCE or len(info.expansion_hz) >= ROM_MAX_POINTS:
            break
        for i in checks:
            expand(freqs[i], solved[i])
        H, H_prev = proj.outputs(omega), H
    info.basis_size = proj.V.shape[1]
    return (H[:, :, 0] if single else H), info
