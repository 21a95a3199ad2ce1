"""A reduced-order 3D model for the pass-by that keeps every contact exact (issue 35).

The full 3D TrackSystem's dofs split into the rail's (kept as they are: the wheels move along
it) and the solid's (sleepers, slab, ballast, soils). The solid's displacement is sought in a
basis ``u_S = V q`` whose first coordinates *are* the quantities the nonlinear steps touch:

- the relative displacement d_j = u_top - u_bottom of every unilateral (contact) element,
- the displacement of every solid dof the rail's pads act on, and of every probe dof.

These constraints are the columns of a selector E (n_S x n_e), so ``E^T V = [I 0]``. The basis
(``reduced_basis``) is

1. the static modes Psi = K_SS^-1 E (E^T K_SS^-1 E)^-1: the solid's static answer to a unit
   value of one constraint with the others zero (Craig-Bampton's constraint modes, for
   constraints that are relative displacements as well as dofs);
2. the gravity load's static answer with the constraints held at zero, so that the static
   state (gravity, the contact state, the wheels standing) is exactly the full model's: every
   static load enters through E or is this vector;
3. ``n_modes`` low modes of the solid (K_SS phi = omega^2 M_SS phi, every contact closed), the
   seats' inertia vectors K_SS^-1 M_SS Psi_seat (the next moment of the static answer to the
   pads' forces: the interior's inertia as the track moves under the wheels) and their damping
   vectors K_SS^-1 D_SS Psi_seat (the same for the damping the undamped modes miss: the
   absorbing boundaries', ``damping_rest``), with their constraint values removed (phi - Psi
   E^T phi), so that the interface stays exact;
4. the a-posteriori check's vectors (``check_passby``): after each reduced pass-by the full
   model's residual at sampled steps (``residual_check``) gives the corrections the basis
   misses; while the estimate exceeds CHECK_TOLERANCE their leading singular vectors join the
   basis and the pass-by runs again.

The reduced system is a TrackSystem like the full one (K_r = T^T K T, M_r, C_r for T =
blockdiag(I_rail, V), the contact elements acting on their own coordinate against ground), so
that the same Newmark-Newton solver runs on it and the contact stays exactly as in the full model.
Only the interior's dynamics is approximated. The model's other outputs (sleeper centres, the
settlement law's stresses, frames) are read from the full displacement ``T q``, expanded in
blocks of steps (``ReducedObserver``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import os
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from tz3d.solvers.columns import available_memory_bytes
from tz3d.solvers.fused import csr_times_dense
from tz3d.solvers.linear import MEMORY_CHECK_ENV, FactorMemoryError, factorize
from tz3d.solvers.newmark import rayleigh_rest
from tz3d.system import Probes, Rail, TrackSystem, Unilateral

EXPAND_BLOCK = 64  # steps expanded to the full displacement at once for the full model's observer
STATIC_MODE_BLOCK = 128  # static modes solved for at once
CONSTRAINT_ROUNDOFF = 1e-10  # constraint values of an orthonormal vector left by round-off that are removed again
PSI_ROW_BLOCK = 8192  # rows of the static modes made from K_SS^-1 E at once (in place)
PROJECTION_BLOCK = 384  # columns of V^T A V made at once (_grown: the upper triangle only)
DIRECT_BACKENDS = ("pardiso", "superlu")  # the backends the reduction factorises K_SS with (not petsc, amg)


@dataclass(frozen=True)
class ReducedBasis:
    """T = blockdiag(I_rail, V) from the reduced coordinates to the full model's dofs.

    ``rail``: the full dofs kept as they are (the rail's), first in the reduced numbering;
    ``solid``: the full dofs represented by V; ``V`` (n_solid x r_solid); ``n_constraints``:
    how many of V's columns are static modes (the exact coordinates), then the gravity vector,
    the modes and the a-posteriori check's vectors; ``mode_hz``: the modes' frequencies; ``E``
    and ``G`` = E^T K_SS^-1 E; ``where``: the contact elements' and the unit dofs' coordinates;
    ``checks``: the a-posteriori estimates that led to each of its ``enrichments``
    (``check_passby``)."""

    n_full: int
    rail: np.ndarray
    solid: np.ndarray
    V: np.ndarray
    n_constraints: int
    mode_hz: np.ndarray
    build_s: float
    E: sp.csc_matrix
    G: np.ndarray
    where: dict
    checks: tuple[float, ...] = ()  # the estimates that led to each enrichment
    enrichments: int = 0
    blocks: tuple[np.ndarray, ...] | None = None  # V^T K V, V^T M V, V^T C V over its first columns (solid_blocks)
    damping: tuple = ()  # (solid_damping_rest's answer,) once made

    @property
    def size(self) -> int:
        return self.rail.size + self.V.shape[1]

    def expand(self, q: np.ndarray) -> np.ndarray:
        """The full model's displacement(s) T q; q (r,) or (r, k)."""
        nr = self.rail.size
        out = np.zeros((self.n_full,) + q.shape[1:])
        out[self.rail] = q[:nr]
        out[self.solid] = self.V @ q[nr:]
        return out

    @functools.cached_property
    def V_single(self) -> np.ndarray:
        """V in single precision, for expanding displacement increments (``expand_rows``)."""
        return self.V.astype(np.float32)

    def expand_rows(self, dq: np.ndarray, u_ref: np.ndarray) -> np.ndarray:
        """(k, n_full): row j is u_ref + T dq_j, for increments dq (r, k) from the reference state
        whose full displacement is u_ref; T dq in single precision (half the time of ``expand``;
        relative error about 1e-7 of the increment, far below what an observer of stresses
        reads). Rows, so that each step's displacement is contiguous for the observer."""
        nr = self.rail.size
        out = np.empty((dq.shape[1], self.n_full))
        out[:, self.rail] = dq[:nr].T
        out[:, self.solid] = dq[nr:].T.astype(np.float32) @ self.V_single.T  # BLAS reads V^T in place
        out += u_ref
        return out

    def project_rows(self, A: sp.spmatrix) -> sp.csr_matrix:
        """Rows of A over the full dofs as rows over the reduced coordinates: A T."""
        A = sp.csr_matrix(A)
        rail_part = A[:, self.rail]
        solid_part = A[:, self.solid] @ self.V
        return sp.hstack([rail_part, sp.csr_matrix(solid_part)]).tocsr()

    def constraint_free(self, W: np.ndarray) -> np.ndarray:
        """W with its constraint values removed (E^T W = 0), orthogonalised (conditioning only)
        and scaled so that each coordinate is the largest displacement its vector makes (m)."""
        Psi = self.V[:, :self.n_constraints]
        W = orthonormal(W - Psi @ (self.E.T @ W))
        left = self.E.T @ W  # round-off only (about 1e-13): removed again where it is not
        if np.abs(left).max(initial=0.0) > CONSTRAINT_ROUNDOFF:
            W -= Psi @ left
        return W / np.abs(W).max(axis=0)

    def extended(self, vectors: np.ndarray, estimate: float, seconds: float) -> ReducedBasis:
        """This basis with ``vectors`` (over the solid dofs) added, free of the constraints and
        of the vectors it has."""
        old = self.V[:, self.n_constraints:]
        new = vectors - old @ np.linalg.lstsq(old, vectors, rcond=None)[0]
        V = np.hstack([self.V, self.constraint_free(new)])
        return dataclasses.replace(self, V=V, build_s=self.build_s + seconds, checks=(*self.checks, estimate),
                                   enrichments=self.enrichments + 1, blocks=self.blocks)


def orthonormal(W: np.ndarray) -> np.ndarray:
    """An orthonormal basis of W's columns: Cholesky QR twice (four products over W's rows,
    several times faster than Householder QR for a tall W), or Householder QR where W's
    columns are too near to dependent for it (its R's diagonal spans more than 1e7)."""
    W = W / np.linalg.norm(W, axis=0)
    try:
        for _ in range(2):
            R = sla.cholesky(W.T @ W, lower=False, check_finite=False)
            d = np.abs(np.diag(R))
            if d.min() < 1e-7 * d.max():
                raise np.linalg.LinAlgError("nearly dependent columns")
            W = sla.solve_triangular(R, W.T, trans="T", check_finite=False).T  # W R^-1
    except np.linalg.LinAlgError:
        W = np.linalg.qr(W)[0]
    return np.ascontiguousarray(W)


def constraint_selector(system: TrackSystem, rail: np.ndarray, solid: np.ndarray) -> tuple[sp.csc_matrix, dict]:
    """E (n_solid x n_e): the contact elements' relative displacements, then the solid dofs the
    rail couples to (its pads' seat nodes) and the probes' dofs, as unit columns. Also where each
    group's coordinates are: {"contact": (n_uni,), "dof": full dof -> coordinate}."""
    n = system.n_dof
    local = -np.ones(n, dtype=int)
    local[solid] = np.arange(solid.size)
    uni = system.unilateral
    top, bot = local[uni.dof_top], np.where(uni.dof_bottom >= 0, local[np.maximum(uni.dof_bottom, 0)], -1)
    if (top < 0).any() or ((uni.dof_bottom >= 0) & (bot < 0)).any():
        raise ValueError("a contact element acts on a rail dof: the reduction keeps the rail as it is and needs "
                         "every contact element inside the solid")
    rail_rows = sp.csr_matrix(system.K)[rail] + sp.csr_matrix(system.M)[rail] + sp.csr_matrix(system.C)[rail]
    coupled = np.unique(rail_rows.tocoo().col)
    coupled = coupled[local[coupled] >= 0]  # the solid dofs the rail's rows reach: the pads' seat nodes
    units = np.union1d(coupled, system.probes.sleeper_dof[system.probes.sleeper_dof >= 0])
    m = uni.size
    keep = bot >= 0
    rows = np.concatenate([top, bot[keep], local[units]])
    cols = np.concatenate([np.arange(m), np.arange(m)[keep], m + np.arange(units.size)])
    vals = np.concatenate([np.ones(m), -np.ones(int(keep.sum())), np.ones(units.size)])
    E = sp.csc_matrix((vals, (rows, cols)), shape=(solid.size, m + units.size))
    dof_coord = {int(d): m + i for i, d in enumerate(units)}
    return E, {"contact": np.arange(m), "dof": dof_coord}


def reduced_basis(system: TrackSystem, n_modes: int, *, inertia: bool = True,
                  progress=None) -> tuple[ReducedBasis, object]:
    """The basis of the module docstring for ``system`` (the full 3D model): static modes,
    the gravity vector, ``n_modes`` low modes and (``inertia``) the seats' inertia and damping
    vectors with their constraint values removed; with the factor of K_SS (for the a-posteriori check's
    corrections)."""
    t0 = time.perf_counter()
    n = system.n_dof
    rail = np.unique(np.concatenate([system.rail.w_dof, system.rail.theta_dof]))
    rail = rail[rail >= 0]
    solid = np.setdiff1d(np.arange(n), rail)
    E, where = constraint_selector(system, rail, solid)
    K_ss = sp.csc_matrix(system.K[solid][:, solid])
    M_ss = sp.csc_matrix(system.M[solid][:, solid])
    if progress:
        progress(f"reduction: {E.shape[1]} exact coordinates, {n_modes} modes, {solid.size} solid dofs")
    m = E.shape[1]
    rest = solid_damping_rest(system, solid, K_ss, M_ss)
    D = damping_rest(system, solid, rest)
    n_extra = 1 + n_modes + (m - system.unilateral.size) * (int(inertia) + int(inertia and D.nnz > 0))
    check_basis_memory(solid.size, m, n_extra)  # before the factor: the basis is the larger
    lu = factorize(K_ss, system.backend, **system.solver_options)
    # V in one array from the start: X = K_SS^-1 E in its first m columns, solved for in blocks
    V = np.empty((solid.size, m + n_extra))
    for j in range(0, m, STATIC_MODE_BLOCK):
        cols = slice(j, min(j + STATIC_MODE_BLOCK, m))
        V[:, cols] = lu.solve(E[:, cols].toarray()).reshape(solid.size, -1)
    Et = sp.csr_matrix(E.T)  # one or two entries a row: E^T X gathers rows of X
    G = np.add.reduceat(Et.data[:, None] * V[Et.indices, :m], Et.indptr[:-1], axis=0)  # E^T K^-1 E, SPD
    G = 0.5 * (G + G.T)
    factor = sla.cho_factor(G)
    for i in range(0, solid.size, PSI_ROW_BLOCK):  # Psi = X G^-1 (E^T Psi = I), in place, a block of rows at a time
        rows = slice(i, min(i + PSI_ROW_BLOCK, solid.size))
        V[rows, :m] = sla.cho_solve(factor, V[rows, :m].T, check_finite=False).T
    Psi = V[:, :m]
    extra = [lu.solve(system.f_gravity[solid])[:, None]]
    mode_hz = np.zeros(0)
    if n_modes > 0:
        op = spla.LinearOperator(K_ss.shape, matvec=lambda b: lu.solve(np.asarray(b).ravel()), dtype=float)
        lam, phi = spla.eigsh(K_ss, k=n_modes, M=M_ss, sigma=0.0, which="LM", OPinv=op)
        order = np.argsort(lam)
        mode_hz = np.sqrt(np.maximum(lam[order], 0.0)) / (2 * np.pi)
        extra.append(phi[:, order])
    if inertia:  # K_SS^-1 M_SS Psi_seat and K_SS^-1 D_SS Psi_seat without their parts along E
        seats = Psi[:, system.unilateral.size:]
        extra.append(lu.solve(along_E_removed(E, M_ss @ seats)))
        if D.nnz:
            extra.append(lu.solve(along_E_removed(E, D @ seats)))
    statics = ReducedBasis(n, rail, solid, V, m, mode_hz, 0.0, E, G, where, damping=(rest,))
    V[:, m:] = statics.constraint_free(np.hstack(extra))
    return dataclasses.replace(statics, build_s=time.perf_counter() - t0), lu


STEPS_CHECKED_AT_MOST = 1100  # the memory estimate's pass-by length for the check's states (the default site's 1 101 steps)


def basis_memory_bytes(n_solid: int, n_constraints: int, n_extra: int) -> float:
    """The reduced model's peak memory beyond the full model's [bytes]: V dense over the solid
    (double, and single for the observer), the interior vectors and their orthonormalisation,
    the projections' blocks of columns and the a-posteriori check's states and corrections."""
    r = n_constraints + n_extra
    columns = 1.5 * r + 3 * n_extra + 2 * PROJECTION_BLOCK + 6 * (STEPS_CHECKED_AT_MOST // CHECK_EVERY)
    return 8.0 * n_solid * columns


def check_basis_memory(n_solid: int, n_constraints: int, n_extra: int) -> None:
    """Refuse a basis whose estimated memory (basis_memory_bytes) exceeds what is free, before
    any of it is made: its columns grow with the contact elements, which grow with the mesh's
    refinement (1 614 exact coordinates at the default 0.3 m mesh, 3 690 at 0.15 m)."""
    need, free = basis_memory_bytes(n_solid, n_constraints, n_extra), available_memory_bytes()
    if os.environ.get(MEMORY_CHECK_ENV, "").lower() == "off" or need <= free:
        return
    raise FactorMemoryError(
        f"solid3d.reduction: the reduced model's basis over {n_solid} solid dofs and {n_constraints} exact "
        f"coordinates (every contact element, seat and probe) needs about {need / 1e9:.1f} GB, and this machine has "
        f"{free / 1e9:.1f} GB free: run the full model (solid3d.reduction = none, --reduction none), which needs only "
        f"its factor, or use a coarser mesh (--mesh-size, solid3d.mesh_size_m); or set {MEMORY_CHECK_ENV}=off to "
        "try anyway")


def solid_damping_rest(system: TrackSystem, solid: np.ndarray, K_ss: sp.spmatrix,
                       M_ss: sp.spmatrix) -> sp.csr_matrix | None:
    """The solid's C_SS - alpha M_SS - beta K_SS for the system's Rayleigh pair
    (newmark.rayleigh_rest), or None: no pair, or a rest not sparser than C_SS."""
    if not system.rayleigh:
        return None
    return rayleigh_rest(sp.csr_matrix(K_ss), sp.csr_matrix(M_ss), sp.csr_matrix(system.C[solid][:, solid]),
                         *system.rayleigh)


def damping_rest(system: TrackSystem, solid: np.ndarray, rest: sp.csr_matrix | None) -> sp.csr_matrix:
    """The solid's damping that is not proportional to its K and M (the Lysmer dashpots and
    viscous-spring bottom, materials of other Rayleigh pairs): ``rest`` (solid_damping_rest),
    or C_SS itself without one. The modes, computed undamped, miss its answer."""
    return sp.csr_matrix(system.C[solid][:, solid]) if rest is None else rest


def along_E_removed(E: sp.spmatrix, R: np.ndarray) -> np.ndarray:
    """R without its part along E's columns (orthogonal to each other: each contact pair's and
    each unit dof's own dofs): the forces the reduced model carries exactly."""
    return R - E @ ((E.T @ R) / np.asarray((E.T @ E).diagonal())[:, None])


def _coupled(A: sp.spmatrix, basis: ReducedBasis, solid_block: np.ndarray) -> sp.csc_matrix:
    """T^T A T with T = blockdiag(I_rail, V), given its solid block V^T A_SS V: the rail's
    blocks are sparse (the rail reaches the solid only at its pads' seats, exact coordinates)."""
    A = sp.csr_matrix(A)
    r, s, V = basis.rail, basis.solid, basis.V
    rs = sp.csr_matrix(A[r][:, s] @ V)
    sr = sp.csr_matrix((A[s][:, r].T @ V).T)
    for block in (rs, sr):
        block.data[np.abs(block.data) <= 1e-12 * max(np.abs(block.data).max(initial=0.0), 1e-300)] = 0.0
        block.eliminate_zeros()
    return sp.bmat([[A[r][:, r], rs], [sr, sp.csr_matrix(0.5 * (solid_block + solid_block.T))]], format="csc")


def solid_blocks(system: TrackSystem, basis: ReducedBasis) -> tuple[np.ndarray, ...]:
    """V^T K V, V^T M V, V^T C V over the solid. K's: blockdiag(G^-1, W^T K W), since
    Psi^T K Psi = G^-1 E^T K^-1 E G^-1 = G^-1 and Psi^T K W = G^-1 E^T W = 0. C's: with the
    system's Rayleigh pair, C = alpha M + beta K + D and only D's rows (other materials, the
    absorbing boundaries) are projected anew (newmark.rayleigh_rest). Where the basis carries
    the blocks of its first columns (``ReducedBasis.blocks``: an enriched basis), only the new
    columns' products are made."""
    s, V, nc = basis.solid, basis.V, basis.n_constraints
    K, M, C = (sp.csr_matrix(A[s][:, s]) for A in (system.K, system.M, system.C))
    r = V.shape[1]
    old = 0 if basis.blocks is None else basis.blocks[0].shape[0]
    W = V[:, nc:]
    Kr = np.zeros((r, r))
    Kr[:nc, :nc] = basis.blocks[0][:nc, :nc] if old else np.linalg.inv(basis.G)
    Kr[nc:, nc:] = W.T @ csr_times_dense(K, W)
    Mr = _grown(basis.blocks[1] if old else None, V, M)
    D = basis.damping[0] if basis.damping else solid_damping_rest(system, s, K, M)
    if D is None:
        alpha = beta = 0.0
        Vd, Dd = V, C
    else:
        alpha, beta = system.rayleigh
        rows = np.unique(D.tocoo().row)
        Vd, Dd = V[rows], D[rows][:, rows]
    known_d = basis.blocks[2] - alpha * basis.blocks[1] - beta * basis.blocks[0] if old else None
    Cr = alpha * Mr + beta * Kr + _grown(known_d, Vd, Dd)
    return Kr, Mr, Cr


def _grown(known: np.ndarray | None, V: np.ndarray, A: sp.spmatrix) -> np.ndarray:
    """V^T A V for a symmetric A, given ``known`` = its block over V's first columns (or None).
    Only the upper triangle is multiplied out, in column blocks of PROJECTION_BLOCK: about 0.6
    of the plain product's flops, though the thin blocks run slower per flop (default mesh:
    17.5 s against 19.1 s), and A V is never held whole (2 GB there)."""
    r = V.shape[1]
    old = 0 if known is None else known.shape[0]
    out = np.zeros((r, r))
    if old:
        out[:old, :old] = known
    for j in range(old, r, PROJECTION_BLOCK):
        cols = slice(j, min(j + PROJECTION_BLOCK, r))
        out[:cols.stop, cols] = V[:, :cols.stop].T @ csr_times_dense(A, V[:, cols])
    block = np.triu(out[old:, old:])  # the new columns' own block: its upper triangle was made
    out[old:, old:] = block + np.triu(block, 1).T
    out[old:, :old] = out[:old, old:].T
    return out


def reduce_system(system: TrackSystem, n_modes: int, *, inertia: bool = True, progress=None) -> TrackSystem:
    """The reduced TrackSystem of a full 3D one (module docstring), outside the a-posteriori
    check (which runs on ``passby_system``'s); its ``reduction`` is the basis, its observer the
    full model's fed with expanded displacements."""
    return reduced_system(system, reduced_basis(system, n_modes, inertia=inertia, progress=progress)[0])


def reduced_system(system: TrackSystem, basis: ReducedBasis) -> TrackSystem:
    """The TrackSystem of ``system`` in the coordinates of ``basis``."""
    nr = basis.rail.size
    blocks = solid_blocks(system, basis)
    basis = dataclasses.replace(basis, blocks=blocks)
    K, M, C = (_coupled(A, basis, block) for A, block in zip((system.K, system.M, system.C), blocks, strict=True))
    f = np.concatenate([system.f_gravity[basis.rail], basis.V.T @ system.f_gravity[basis.solid]])
    rail_index = -np.ones(system.n_dof, dtype=int)
    rail_index[basis.rail] = np.arange(nr)

    def renumber(dofs):
        dofs = np.asarray(dofs)
        return np.where(dofs >= 0, rail_index[np.maximum(dofs, 0)], -1)

    r = system.rail
    rail = Rail(r.node_x, renumber(r.w_dof), renumber(r.theta_dof), r.bending_stiffness, r.shear_stiffness)
    uni = system.unilateral
    uni_r = Unilateral(dof_top=nr + basis.where["contact"], dof_bottom=-np.ones(uni.size, dtype=int),
                       stiffness=uni.stiffness, damping=uni.damping, gap=uni.gap, sleeper=uni.sleeper)
    pr = system.probes
    probes = Probes(pr.sleeper, pr.sleeper_x, np.array([nr + basis.where["dof"][int(d)] for d in pr.sleeper_dof]),
                    pr.rail_node)
    full_observer = system.passby_observer

    def observer(reduced, u_gravity, n_steps, frames=0):
        every = CHECK_EVERY_HELD if _HELD.get("passed") is basis else CHECK_EVERY
        return ReducedObserver(full_observer(system, basis.expand(u_gravity), n_steps, frames), basis, u_gravity,
                               every)

    return dataclasses.replace(
        system, K=K, M=M, C=C, f_gravity=f, rail=rail, unilateral=uni_r, probes=probes, solid=None,
        solver_options={}, backend=system.backend if system.backend in DIRECT_BACKENDS else "superlu",
        passby_observer=None if full_observer is None else observer, rayleigh=None, H=None, reduction=basis)


CHECK_EVERY = 8  # the a-posteriori check samples every this many steps of a basis's first pass-by
CHECK_EVERY_HELD = 32  # ... and of the later pass-bys on a basis that passed (a settlement loop's: 4x cheaper)
CHECK_TOLERANCE = 0.005  # enrich while the estimated error exceeds this share of the largest displacement
CHECK_ROUNDS = 3  # at most this many enrichments
CHECK_SINGULAR_SHARE = 1e-2  # enrichment vectors: the corrections' singular vectors above this share of the first


def residual_check(system: TrackSystem, basis: ReducedBasis, lu, u_samples: np.ndarray,
                   dt: float) -> tuple[float, np.ndarray]:
    """The a-posteriori check of a reduced pass-by against the full model's equations of motion.

    ``u_samples`` (r, 3 m): the reduced states at steps k - 1, then k, then k + 1 of m sampled
    steps (``ReducedObserver.check_states``; the first step's k - 1 stands for the start). The full model's
    residual R = f - M a - C v - K u over the solid dofs (v, a by central differences of T q),
    without its part along E (the contact and pad forces, which the reduced model carries
    exactly), gives the correction du = K_SS^-1 R the basis misses. Returns the estimate
    max |du| / max |u_k - u_start| and the corrections (n_solid, m)."""
    m = u_samples.shape[1] // 3
    U = basis.expand(u_samples)
    before, now, after = U[:, :m], U[:, m:2 * m], U[:, 2 * m:]
    vel, acc = (after - before) / (2 * dt), (after - 2 * now + before) / dt**2
    s, E = basis.solid, basis.E
    R = (system.f_gravity[:, None] - csr_times_dense(system.M, acc) - csr_times_dense(system.C, vel)
         - csr_times_dense(system.K, now))[s]
    du = lu.solve(along_E_removed(E, R)).reshape(s.size, -1)
    du -= basis.V[:, :basis.n_constraints] @ (E.T @ du)
    moved = np.abs(now[s] - before[s, :1]).max()
    return float(np.abs(du).max() / max(moved, 1e-300)), du


class ReducedObserver:
    """The full model's pass-by observer fed with the full displacement T q, expanded in blocks
    of EXPAND_BLOCK steps (one matrix product each rather than one per step) as the increment
    from the gravity state ``q_gravity`` (``ReducedBasis.expand_rows``). It keeps the
    states the a-posteriori check reads: steps k - 1, k, k + 1 of every ``every``-th step k."""

    def __init__(self, full, basis: ReducedBasis, q_gravity: np.ndarray, every: int = CHECK_EVERY) -> None:
        self.full, self.basis, self.every = full, basis, every
        self.q_gravity, self.u_gravity = q_gravity.copy(), basis.expand(q_gravity)
        self.rows = basis.project_rows(full.rows)
        self.attrs = {**full.attrs, "reduction": "constraint_modes (fe3d/reduction.py)",
                      "reduced_coordinates": basis.size, "reduced_modes": int(basis.mode_hz.size),
                      "reduced_exact_coordinates": basis.n_constraints + basis.rail.size,
                      "reduction_build_s": basis.build_s, "reduction_enrichments": basis.enrichments}
        self._steps: list[int] = []
        self._q: list[np.ndarray] = []
        self.samples: dict[int, np.ndarray] = {}

    def __call__(self, k: int, u: np.ndarray) -> None:
        if k % self.every in (self.every - 1, 0, 1) and k >= self.every - 1:
            self.samples[k] = u.copy()
        self._steps.append(k)
        self._q.append(u.copy())
        if len(self._steps) >= EXPAND_BLOCK:
            self._flush()

    def check_states(self) -> np.ndarray:
        """(r, 3 m): the kept states at k - 1, then k, then k + 1 (``residual_check``)."""
        kept = self.samples
        centres = [k for k in sorted(kept) if k % self.every == 0 and k - 1 in kept and k + 1 in kept]
        return np.stack([kept[k + o] for o in (-1, 0, 1) for k in centres], axis=1)

    def _flush(self) -> None:
        if not self._steps:
            return
        dq = np.stack(self._q, axis=1) - self.q_gravity[:, None]
        for k, u in zip(self._steps, self.basis.expand_rows(dq, self.u_gravity), strict=True):
            self.full(k, u)
        self._steps, self._q = [], []

    def fields(self, time_s: np.ndarray, observed: np.ndarray):
        self._flush()
        return self.full.fields(time_s, observed)


_HELD: dict = {}  # the last reduction: its key, the full system, the factor of K_SS, the reduced system


def passby_system(site, system: TrackSystem, progress=None) -> TrackSystem:
    """The system a 3D pass-by of ``site`` runs on: ``system`` itself unless solid3d.reduction
    asks for the reduced model. That is built once per full system (matched by the identity of
    its matrices, rail and contact dofs, else by their content: ``basis_digest``; and by the
    mode count) and given the full system's gaps, so that the settlement loop and a diagnosis's
    void candidates, which change only gaps, reuse its basis; every pass-by on it is checked
    afterwards (``check_passby``)."""
    s3 = site.solid3d
    if s3.reduction == "none" or system.reduction is not None:
        return system
    if system.backend not in DIRECT_BACKENDS:
        raise ValueError(f"solid3d.reduction = {s3.reduction!r} needs a direct solver on one process (solid3d."
                         f"linear_solver: {', '.join(DIRECT_BACKENDS)}, or auto); the {system.backend} backend is "
                         "not supported by the reduction: set solid3d.reduction = none (--reduction none) to run the "
                         "full model on it")
    objects = (system.K, system.M, system.C, system.f_gravity, system.unilateral.dof_top,
               system.unilateral.dof_bottom, system.rail)
    held = _HELD.get("objects")
    same = held is not None and all(a is b for a, b in zip(held, objects, strict=True))
    if not same or _HELD["modes"] != s3.reduction_modes:
        key = (basis_digest(system), s3.reduction_modes)
        equal = _HELD.get("key") == key and same_gravity(_HELD["full"].f_gravity, system.f_gravity)
        if not equal and _REUSE_ONLY["on"] and "system" in _HELD:
            return system  # a one-off system: its own basis would cost more than the full pass-by (reuse_only)
        if not equal:  # not the same objects, nor equal ones (a system assembled anew)
            _HELD.clear()  # the old basis goes before the new one is made
            basis, lu = reduced_basis(system, s3.reduction_modes, progress=progress)
            _HELD.update(key=key, full=system, lu=lu, system=reduced_system(system, basis))
        _HELD.update(objects=objects, modes=s3.reduction_modes)
    return _HELD["system"].with_gap(system.unilateral.gap)


_REUSE_ONLY = {"on": False}


@contextlib.contextmanager
def reuse_only():
    """Within it, a 3D pass-by whose matrices differ from the held basis's runs on the full
    model instead of building a basis of its own. For a sequence of one-off pass-bys (the 3D
    diagnosis's candidates): a basis pays only where pass-bys share it, and a new one costs
    more than the full pass-by (0.6 m mesh: 66 s a run against 58 s; on a held basis 35 s).
    Systems that differ from the held one only in their gaps still reuse it."""
    before = _REUSE_ONLY["on"]
    _REUSE_ONLY["on"] = True
    try:
        yield
    finally:
        _REUSE_ONLY["on"] = before


def basis_digest(system: TrackSystem) -> str:
    """What the basis depends on, as one digest: K, M, C, the contact elements' and the rail's
    dofs; the gravity load is compared apart (``same_gravity``). The gaps are not in it, so
    systems that differ only in their gaps (a settlement step, a void candidate of a diagnosis)
    share a basis."""
    h = hashlib.sha1()
    for A in (system.K, system.M, system.C):
        A = sp.csc_matrix(A)
        for part in (A.indptr, A.indices, A.data):
            h.update(np.ascontiguousarray(part).tobytes())
    for part in (system.unilateral.dof_top, system.unilateral.dof_bottom, system.rail.w_dof, system.rail.theta_dof):
        h.update(np.ascontiguousarray(part).tobytes())
    return h.hexdigest()


# the gravity load holds the geostatic tractions, from a factorisation on two threads whose
# rounding varies from run to run: two assemblies of one site differed by 1.3e-15 of the
# largest entry in 5 of 6 tries (0.3 m test mesh), so a digest of it made equal systems unequal
GRAVITY_RTOL = 1e-12


def same_gravity(a: np.ndarray, b: np.ndarray) -> bool:
    """Two gravity loads equal to GRAVITY_RTOL of the largest entry."""
    return a.shape == b.shape and bool(np.abs(a - b).max(initial=0.0) <= GRAVITY_RTOL * np.abs(a).max(initial=0.0))


def check_passby(reduced: TrackSystem, observer, dt: float) -> TrackSystem | None:
    """The a-posteriori check of a pass-by just run on the reduced system ``passby_system`` gave
    (``residual_check`` on the states its observer kept). None when the estimate is within
    CHECK_TOLERANCE, or after CHECK_ROUNDS enrichments (the estimate is in the result's
    attributes either way); else the reduced system with the corrections' leading singular
    vectors in its basis, for the caller to run the pass-by again. Systems reduced by the caller
    (``reduce_system``) are not checked."""
    held = _HELD.get("system")
    if held is None or reduced.reduction is not held.reduction or not isinstance(observer, ReducedObserver):
        return None
    t0 = time.perf_counter()
    basis = held.reduction
    estimate, du = residual_check(_HELD["full"], basis, _HELD["lu"], observer.check_states(), dt)
    observer.attrs.update(reduction_check_estimate=estimate, reduction_check_tolerance=CHECK_TOLERANCE)
    if estimate <= CHECK_TOLERANCE or basis.enrichments >= CHECK_ROUNDS:
        if estimate <= CHECK_TOLERANCE:
            _HELD["passed"] = basis  # its later pass-bys sample CHECK_EVERY_HELD
        return None
    vectors, sv, _ = np.linalg.svd(du, full_matrices=False)
    basis = basis.extended(vectors[:, sv > CHECK_SINGULAR_SHARE * sv[0]], estimate, time.perf_counter() - t0)
    _HELD["system"] = reduced_system(_HELD["full"], basis)
    return _HELD["system"].with_gap(reduced.unilateral.gap)
