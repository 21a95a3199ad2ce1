"""Moving-vehicle time integration: Newmark with Newton iterations on the contacts.

The linear track (every unilateral element closed) is factorised once:
K_eff = K + a0 M + a1 C. Each step splits the new displacement into
u = u_lin + K_eff^-1 (N F - B_A r_A), where u_lin answers the linear predictor, F are the
four Hertz wheel-rail forces entering the rail through Hermite shape functions N(x(t)),
and r_A are the corrections of the open unilateral elements (a closed element over a gap is
a constant load k gap on the right-hand side, no unknown). The nonlinear problem is then only (4 + |A|) unknowns, solved by Newton
with dense algebra on precomputed columns of K_eff^-1 (rail dofs and unilateral elements):
no refactorisation, ever. See docs/solvers.md.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import lapack

from tz3d.solvers.columns import ContactColumns, rail_columns
from tz3d.solvers.fused import NodalMass, expanded_scalar_mass, newmark_advance, predictor_vectors
from tz3d.solvers.linear import blas_beside, factorize, factorize_system
from tz3d.solvers.newmark_kernel import CompiledFactor, newmark_steps
from tz3d.solvers.static import rail_point_load, solve_static
from tz3d.system import TrackSystem
from tz3d.vehicle import Irregularity, VehicleModel

MAX_STATE_SWEEPS = 12  # contact-state sweeps per step before the state is kept
EAGER_CONTACT_COLUMNS = 400  # up to this many unilateral elements, all their columns are computed at once
# above it, the columns of the sleepers within this distance of the wheels' path are computed
# before the steps, in full blocks: a 3D pass-by opens elements of every sleeper it passes
# (1 020 of 1 438 columns needed at the default mesh), and a block of 64 costs 14.5 ms per column
# alone against 18.7 ms for the same columns computed when they open, inside the loop
PREFETCH_REACH_M = 1.5
@dataclass(frozen=True)
class NewmarkConstants:
    dt: float
    beta: float = 0.25
    gamma: float = 0.5

    @property
    def a(self) -> tuple[float, ...]:
        b, g, dt = self.beta, self.gamma, self.dt
        return (1 / (b * dt * dt), g / (b * dt), 1 / (b * dt), 1 / (2 * b) - 1, g / b - 1,
                dt / 2 * (g / b - 2))


@dataclass
class PassbyHistory:
    """Raw histories of one pass-by (SI units); turned into the result schema by results.schema."""
    time: np.ndarray
    wheel_x: np.ndarray  # (nt, 4)
    observed: np.ndarray  # (nt, n_obs) rows of the observation matrix
    accel_observed: np.ndarray  # (nt, n_acc)
    unilateral_d: np.ndarray  # (nt, n_uni) relative displacement
    unilateral_v: np.ndarray  # (nt, n_uni) relative velocity
    wheel_rail_force: np.ndarray  # (nt, 4)
    vehicle: np.ndarray  # (nt, 8)
    newton_iterations: int
    wall_time_s: float
    step_loop_wall_time_s: float = float("nan")  # the time steps alone, without the set-up before them


def free_vibration_energy(system: TrackSystem, u0: np.ndarray, dt: float, steps: int, beta: float = 0.25,
                          gamma: float = 0.5, damping: bool = True) -> np.ndarray:
    """Total energy 1/2 v'Mv + 1/2 u'Ku of the linear track released from ``u0`` at rest,
    integrated with the pass-by's Newmark constants and backend (no load, every contact closed).
    A verification tool: with ``damping=False`` average acceleration conserves it."""
    nc = NewmarkConstants(dt, beta, gamma)
    a0, a1, a2, a3, a4, a5 = nc.a
    K, M = system.K, system.M
    C = system.C if damping else sp.csc_matrix(K.shape)
    lu = factorize(K + a0 * M + a1 * C, "banded-cholesky") if system.banded else factorize_system(system, K + a0 * M + a1 * C)
    u, v = u0.copy(), np.zeros_like(u0)
    acc = (factorize(M, "superlu") if system.banded else factorize_system(system, M)).solve(-(K @ u))  # M a = -K u
    out = np.empty(steps + 1)
    out[0] = 0.5 * u @ (K @ u)
    for k in range(1, steps + 1):
        rhs = M @ (a0 * u + a2 * v + a3 * acc) + C @ (a1 * u + a4 * v + a5 * acc)
        u_new = lu.solve(rhs)
        acc_new = a0 * (u_new - u) - a2 * v - a3 * acc
        v = v + dt * ((1 - gamma) * acc + gamma * acc_new)
        u, acc = u_new, acc_new
        out[k] = 0.5 * v @ (M @ v) + 0.5 * u @ (K @ u)
    return out


def sparse_rest(C: sp.spmatrix, terms: list[tuple[float, sp.spmatrix]], rtol: float = 1e-9) -> sp.csr_matrix:
    """C - the sum of coef A over ``terms``, without the round-off left where they cancel
    (entries below rtol times the sum of the magnitudes that made them)."""
    mats = [sp.coo_matrix(A) for A in (C, *(A for _, A in terms))]
    rows = np.concatenate([A.row for A in mats])
    cols = np.concatenate([A.col for A in mats])
    coef = np.repeat([1.0, *(-c for c, _ in terms)], [A.nnz for A in mats])
    vals = np.concatenate([A.data for A in mats]) * coef
    D = sp.csr_matrix((vals, (rows, cols)), shape=C.shape)  # one pattern for the values and their scale
    scale = sp.csr_matrix((np.abs(vals), (rows, cols)), shape=C.shape)
    D.sum_duplicates()
    scale.sum_duplicates()
    D.data[np.abs(D.data) <= rtol * scale.data] = 0.0
    D.eliminate_zeros()
    return D


def rayleigh_rest(K: sp.spmatrix, M: sp.spmatrix, C: sp.spmatrix, alpha: float, beta: float,
                  rtol: float = 1e-9) -> sp.csr_matrix | None:
    """D = C - alpha M - beta K (``sparse_rest``), or None when D is not sparser than C (no gain)."""
    D = sparse_rest(C, [(alpha, M), (beta, K)], rtol)
    return D if D.nnz < C.nnz else None


def mass_product(system: TrackSystem, M: sp.csr_matrix):
    """x -> M x for the predictor: a solid model's solids through their scalar node mass
    (M_solid = M_scalar (x) I3, ``fused.NodalMass``) and the rest of M (the rail's) as a sparse
    matrix; any other system, or a rest not much sparser than M, through M itself."""
    solid = system.solid
    if solid is None or getattr(solid, "scalar_mass", None) is None:
        return M.__matmul__

    node_dofs = solid.index[solid.nodal_dofs].T  # (n_nodes, 3) free dof, -1 where constrained
    rest = sparse_rest(M, [(1.0, expanded_scalar_mass(solid.scalar_mass, node_dofs, M.shape[0]))], rtol=1e-12)
    return NodalMass(solid.scalar_mass, node_dofs, rest).product if rest.nnz < M.nnz // 10 else M.__matmul__


def elements_along(system: TrackSystem, x_lo: float, x_hi: float) -> np.ndarray:
    """The unilateral elements under the sleepers whose centre lies in [x_lo, x_hi]."""
    uni, pr = system.unilateral, system.probes
    on = np.flatnonzero(uni.sleeper > 0)
    x = pr.sleeper_x[np.searchsorted(pr.sleeper, uni.sleeper[on])]
    return on[(x >= x_lo) & (x <= x_hi)]


def unilateral_dynamic_force(d, v, k, c, gap):
    """Sleeper-ballast force: k (d - gap) + c d' while closed and compressive, else 0."""
    s = k * (d - gap) + c * v
    return np.where((d > gap) & (s > 0), s, 0.0)


def initial_state(system: TrackSystem, vehicle: VehicleModel, irr: Irregularity,
                  x_lead: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Static track + vehicle under gravity with the vehicle standing at its start position."""
    x = vehicle.positions(x_lead)
    P = np.full(vehicle.n_wheels, vehicle.wheel_load_n)
    st = solve_static(system, rail_point_load(system, x, P))
    w_rail = system.rail.shape_matrix(x, system.n_dof) @ st.u
    z_w = w_rail + vehicle.contact_penetration(P) - irr.penetration_offset(x, 0.0)
    return st.u, vehicle.static_state(z_w), P


class PassbyReuse:
    """Opt-in: the parts of a pass-by's set-up that depend only on K, M, C, the rail, the
    contact elements' dofs, the solid model, the Newmark constants and the backend (the factor
    of K_eff, the rail columns, the predictor's Rayleigh rest and mass product, the contact
    columns), kept for the next pass-by over the same objects (matched by identity; the
    constants by equality). The 3D settlement loop changes only the contact gaps between its pass-bys (a
    column K_eff^-1 B_j does not depend on them). Holding these keeps the factor and the columns
    in memory between pass-bys, so only a caller that runs several pass-bys of one system asks
    for it; a pass-by over other matrices drops what is held before it makes its own (never two
    sets at once)."""
    def __init__(self) -> None:
        self._matrices: tuple = ()
        self._constants: tuple = ()
        self.parts: dict = {}
        self.reused = 0  # pass-bys that found their set-up here

    def parts_for(self, matrices: tuple, constants: tuple) -> dict:
        """The held parts when ``matrices`` (the objects the parts are made from) are the same
        objects and ``constants`` equal, else an emptied dict for the caller to fill."""
        same = len(matrices) == len(self._matrices) and all(a is b for a, b in zip(matrices, self._matrices, strict=True))
        if same and constants == self._constants:
            self.reused += 1
            return self.parts
        self.parts.clear()  # the old factor goes before the new one is made
        self._matrices, self._constants = matrices, constants
        return self.parts


SPLIT_INERTIA_DOFS = 20_000  # above this many dofs the predictor multiplies M and C separately (predictor())


def simulate_passby_system(system: TrackSystem, vehicle: VehicleModel, irr: Irregularity, *,
                           x_lead_start: float, x_lead_end: float, dt: float, beta: float = 0.25,
                           gamma: float = 0.5, observe=None, observe_acc=None,
                           progress: Callable[[int, int], None] | None = None,
                           backend: str | None = None,
                           on_step: Callable[[int, np.ndarray], None] | None = None,
                           loop: str = "auto", reuse: PassbyReuse | None = None) -> PassbyHistory:
    """Integrate the coupled vehicle-track system while the vehicle moves at constant speed.

    ``on_step(k, u)`` is called after every step with the track displacement (read-only; e.g.
    the 3D model's running maxima of the element stresses). ``loop``: "compiled" runs the steps
    in the compiled kernel (``newmark_kernel``: a banded system, every contact column computed
    at once, no ``on_step``), "python" in the interpreted loop, "auto" compiled where it applies
    (the 2D model). ``reuse`` (:class:`PassbyReuse`) keeps the set-up for the next pass-by over
    the same matrices (the interpreted loop only).
    """
    if backend is None:  # a beam model's matrices are narrow-banded after reordering; 3D: the system's solver
        backend = system.step_backend
    if loop not in LOOPS:
        raise ValueError(f"loop: {loop!r} is not one of {', '.join(LOOPS)}")
    with blas_beside(backend):
        return _integrate(system, vehicle, irr, x_lead_start=x_lead_start, x_lead_end=x_lead_end, dt=dt, beta=beta,
                          gamma=gamma, observe=observe, observe_acc=observe_acc, progress=progress,
                          backend=backend, on_step=on_step, loop=loop, reuse=reuse)


LOOPS = ("auto", "compiled", "python")


def _integrate(system: TrackSystem, vehicle: VehicleModel, irr: Irregularity, *, x_lead_start: float,
               x_lead_end: float, dt: float, beta: float, gamma: float, observe, observe_acc,
               progress: Callable[[int, int], None] | None, backend: str,
               on_step: Callable[[int, np.ndarray], None] | None, loop: str = "auto",
               reuse: PassbyReuse | None = None) -> PassbyHistory:
    t0 = _time.perf_counter()
    n = system.n_dof
    nc = NewmarkConstants(dt, beta, gamma)
    a0, a1, a2, a3, a4, a5 = nc.a
    K, M, C = system.K, system.M, system.C
    uni = system.unilateral
    # the 2D model's steps run compiled (newmark_kernel), on one SuperLU factor for columns and steps
    compilable = system.banded and uni.size <= EAGER_CONTACT_COLUMNS and on_step is None
    if loop == "compiled" and not compilable:
        raise ValueError("loop='compiled' needs a banded system (the 2D model), eager contact columns and no on_step")
    compiled = compilable and loop != "python"
    held = {} if reuse is None or compiled else reuse.parts_for(
        (K, M, C, system.rail, uni.dof_top, uni.dof_bottom, uni.sleeper, system.solid), (nc, backend, system.rayleigh))

    def kept(name: str, make: Callable[[], object]):
        if name not in held:
            held[name] = make()
        return held[name]

    if compiled:
        lu = CompiledFactor(K + a0 * M + a1 * C)
    else:
        lu = kept("factor", lambda: factorize(K + a0 * M + a1 * C, backend,
                                              **(system.solver_options if backend == system.backend else {})))

    # precomputed columns of K_eff^-1 at the rail dofs (one multi-RHS solve); the unilateral
    # elements' columns only where needed (ContactColumns): all at once in 2D, lazily in 3D
    rail_dofs = np.unique(np.concatenate([system.rail.w_dof, system.rail.theta_dof]))
    rail_dofs = rail_dofs[rail_dofs >= 0]
    col_of = -np.ones(n, dtype=int)
    col_of[rail_dofs] = np.arange(rail_dofs.size)
    GR_T = kept("rail_columns", lambda: rail_columns(lu, n, rail_dofs))  # (n_rail, n): row j = K_eff^-1 e_{rail_j}
    GRR = GR_T[:, rail_dofs]  # rail-rail block
    B = uni.selector(n)
    top, bot = uni.dof_top, uni.dof_bottom
    GBR_T = GR_T[:, top] - np.where(bot >= 0, GR_T[:, np.maximum(bot, 0)], 0.0)  # (n_rail, nb) = E^T K^-1 B
    kb, cb, gap = uni.stiffness, uni.damping, uni.gap

    # vehicle
    Kv_eff = vehicle.K + a0 * vehicle.M + a1 * vehicle.C
    Kv_inv = np.linalg.inv(Kv_eff)
    Dv = Kv_inv[:4, :4]
    Kv_inv_w = Kv_inv[:, :4]
    c_h = vehicle.hertz_constant
    k_lin = vehicle.linear_contact_stiffness

    travel = x_lead_start - x_lead_end
    n_steps = int(np.ceil(travel / (vehicle.speed * dt) - 1e-9))
    times = np.arange(n_steps + 1) * dt
    x_lead = x_lead_start - vehicle.speed * times

    u0, q, F = initial_state(system, vehicle, irr, x_lead_start)
    z = np.zeros(3 * n)  # track state [u; v; a], one array so the predictor is one matvec
    z[:n] = u0
    u, v, acc = z[:n], z[n:2 * n], z[2 * n:]
    H = sp.hstack([a0 * M + a1 * C, a2 * M + a4 * C, a3 * M + a5 * C]).tocsr() \
        if n <= SPLIT_INERTIA_DOFS and not compiled else None
    Mr, Cr = kept("csr", lambda: (M.tocsr(), C.tocsr())) if H is None else (None, None)
    D = kept("rayleigh_rest", lambda: rayleigh_rest(K, M, C, *system.rayleigh)) \
        if H is None and not compiled and system.rayleigh else None
    if D is not None:  # C = alpha M + beta K + D: the predictor's C product through K_eff (predictor())
        alpha, beta = system.rayleigh
        c_k = 1.0 + a1 * beta
        c_y, c_m, c_d = beta / c_k, alpha - beta * (a0 + a1 * alpha) / c_k, 1.0 / c_k
        mass = kept("mass_product", lambda: mass_product(system, Mr))

    def predictor() -> np.ndarray:
        """u_lin = K_eff^-1 (f_ext + M (a0 u + a2 v + a3 a) + C (a1 u + a4 v + a5 a)): one matvec over
        [u; v; a] for small systems; for large ones M and C once each on combined vectors (two
        matrices of K's pattern instead of three blocks of it); with a dominant Rayleigh pair,
        C = alpha M + beta K + D and beta K y = beta / c_k (K_eff y - (a0 + a1 alpha) M y - a1 D y),
        c_k = 1 + a1 beta, so that the solve returns the K_eff y part exactly and the step
        multiplies M and the sparse rest D only (default mesh: 12.8 -> 5.0 ms)."""
        if H is not None:
            return lu.solve(f_ext + H @ z)
        if D is None:
            return lu.solve(f_ext + Mr @ (a0 * u + a2 * v + a3 * acc) + Cr @ (a1 * u + a4 * v + a5 * acc))
        x, yd, y = predictor_vectors(u, v, acc, nc.a, c_m, c_d)
        rhs = mass(x)
        rhs += f_ext
        rhs += D @ yd
        out = lu.solve(rhs)
        out += c_y * y
        return out
    qd = np.zeros(8)
    qdd = np.zeros(8)
    # an element closed over a gap pushes k gap more than the closed element of K: that part is a
    # constant load, so only open elements need a correction (a settled 3D track has every
    # contact element over a gap, and would otherwise carry them all as unknowns at every step)
    f_ext = system.f_gravity + B @ (kb * gap)
    fv = vehicle.f_static
    BT = B.T.tocsr()

    n_obs = 0 if observe is None else observe.shape[0]
    n_acc = 0 if observe_acc is None else observe_acc.shape[0]
    observe = None if observe is None else observe.tocsr()
    observe_acc = None if observe_acc is None else observe_acc.tocsr()
    d_hist = np.empty((n_steps + 1, uni.size))
    v_hist = np.empty((n_steps + 1, uni.size))
    F_hist = np.empty((n_steps + 1, 4))
    q_hist = np.empty((n_steps + 1, 8))
    wx = vehicle.positions(x_lead)

    # record only the dofs the observations read; observe once at the end
    obs_cols = np.unique(observe.indices) if n_obs else np.zeros(0, dtype=int)
    acc_cols = np.unique(observe_acc.indices) if n_acc else np.zeros(0, dtype=int)
    u_rec = np.empty((n_steps + 1, obs_cols.size))
    a_rec = np.empty((n_steps + 1, acc_cols.size))

    def record(k, d, dv):
        u_rec[k] = u[obs_cols]
        a_rec[k] = acc[acc_cols]
        d_hist[k] = d
        v_hist[k] = dv
        F_hist[k] = F
        q_hist[k] = q

    d_cur, dv_cur, da_cur = BT @ u, np.zeros(uni.size), np.zeros(uni.size)
    record(0, d_cur, dv_cur)
    closed0 = d_cur > gap
    active = np.flatnonzero(~closed0)  # elements whose correction is not zero: the open ones
    # prefetched: the sleepers along the wheels' path and the elements open from the start (a
    # lifted sleeper beyond the path's reach: 36 columns computed alone in the first step, 0.8 s)
    along = elements_along(system, wx.min() - PREFETCH_REACH_M, wx.max() + PREFETCH_REACH_M)
    prefetch = np.union1d(along, active)
    cc = kept("contact_columns", lambda: ContactColumns(lu, B, eager=uni.size <= EAGER_CONTACT_COLUMNS,
                                                        groups=uni.sleeper, prefetch=prefetch))
    cc.ensure(prefetch)  # kept columns: those this pass-by's prefetch adds (none when it has them all)
    r_act = np.zeros(active.size)
    total_iter = 0
    shape = system.rail.shape
    irr_zero = irr.is_zero
    eye4 = np.eye(4)
    tol2 = (1e-9 * vehicle.wheel_load_n) ** 2
    n_rail = rail_dofs.size
    GRR_flat = GRR.ravel()
    all_bot = bool((bot >= 0).all())
    Hv = Kv_inv @ np.hstack([a0 * vehicle.M + a1 * vehicle.C, a2 * vehicle.M + a4 * vehicle.C,
                             a3 * vehicle.M + a5 * vehicle.C])
    qv_const = Kv_inv @ fv
    qz = np.empty(24)
    n_rows = np.repeat(np.arange(4), 4)
    n_cols = np.arange(16)
    Nblk = np.zeros((4, 16))
    dofs_all, vals_all = shape(wx.ravel())
    dofs_all = dofs_all.reshape(-1, 4, 4)
    vals_all = vals_all.reshape(-1, 4, 4)
    cols_all = col_of[dofs_all]
    offsets = None if irr_zero else np.array([irr.penetration_offset(wx[k], vehicle.speed * times[k])
                                              for k in range(n_steps + 1)])
    dgesv = lapack.dgesv
    F_prev = F.copy()
    progress_every = 200 if system.banded else 5
    first = 1  # the interpreted loop's first step: past the end when the kernel ran them all
    t_loop = _time.perf_counter()
    if compiled:
        F_prev, F, q = F_prev.astype(np.float64), F.astype(np.float64), q.astype(np.float64)  # copies, updated in place
        open_ = ~closed0
        counters = np.zeros(1, dtype=np.int64)
        # one dtype and layout per argument, so that the kernel is compiled (and cached) once
        def f64(a):
            return np.ascontiguousarray(a, dtype=np.float64)

        def i64(a):
            return np.ascontiguousarray(a, dtype=np.int64)
        fixed = (*lu.arrays, f64(Mr.data), i64(Mr.indices), i64(Mr.indptr), f64(Cr.data), i64(Cr.indices),
                 i64(Cr.indptr), f64(f_ext), f64(GR_T), f64(GRR), f64(GBR_T), f64(cc.S_cols), f64(cc.cols.T),
                 f64(kb), f64(cb), f64(gap), i64(top), i64(bot),
                 f64(Dv), f64(Hv), f64(qv_const), f64(Kv_inv_w), float(c_h), float(k_lin or 0.0),
                 f64(vals_all), i64(dofs_all), i64(np.maximum(cols_all, 0)),
                 np.zeros((n_steps + 1, 4)) if offsets is None else f64(offsets),
                 a0, a1, a2, a3, a4, a5, dt, gamma, tol2, MAX_STATE_SWEEPS,
                 i64(obs_cols), i64(acc_cols), u_rec, a_rec, d_hist, v_hist, F_hist, q_hist)
        for k0 in range(0, n_steps, progress_every):
            k1 = min(k0 + progress_every, n_steps)
            failed = newmark_steps(k0, k1, z, q, qd, qdd, F, F_prev, d_cur, dv_cur, da_cur, open_, counters, *fixed)
            if failed:
                raise RuntimeError(f"Newton did not converge at step {failed} (t = {times[failed]:.4f} s)")
            if progress is not None:
                progress(k1, n_steps)
        total_iter = int(counters[0])
        first = n_steps + 1
    for k in range(first, n_steps + 1):
        u_lin = predictor()
        qz[:8], qz[8:16], qz[16:] = q, qd, qdd
        q_lin = qv_const + Hv @ qz
        vals = vals_all[k]
        flat = dofs_all[k].ravel()
        cflat = cols_all[k].ravel()
        Nblk[n_rows, n_cols] = vals.ravel()
        W = Nblk @ GRR_flat.take(cflat[:, None] * n_rail + cflat) @ Nblk.T
        V = Nblk @ GBR_T[cflat]  # (4, nb): rail displacement at the wheels per unit correction
        w_lin = Nblk @ u_lin[flat]
        delta_lin = q_lin[:4] - w_lin
        if offsets is not None:
            delta_lin += offsets[k]
        F, F_prev = 2 * F - F_prev, F  # linear extrapolation as the Newton start
        d_lin = u_lin[top] - u_lin[bot] if all_bot else BT @ u_lin
        vel_const = -a1 * d_cur - a4 * dv_cur - a5 * da_cur  # d' = a1 d + vel_const
        A_DW = Dv + W

        # Outer loop: contact state of the unilateral elements. For a fixed state the
        # corrections are linear, r_A = D d_A + e (open: D = -(k + c a1), e = -c v0 + k gap, the
        # load k gap of f_ext taken back; closed: r = 0), so they are eliminated exactly and
        # Newton runs on the four Hertz forces only.
        for outer in range(MAX_STATE_SWEEPS):
            if active.size:
                Va = V[:, active]
                Saa = cc.S_block(active)
                ka, ca, ga = kb[active], cb[active], gap[active]
                Dg = -(ka + ca * a1)
                e = ka * ga - ca * vel_const[active]
                Mx = np.eye(active.size) + Dg[:, None] * Saa
                rhs_r = np.empty((active.size, 5))
                rhs_r[:, 0] = Dg * d_lin[active] + e
                rhs_r[:, 1:] = Dg[:, None] * Va.T
                sol = dgesv(Mx, rhs_r)[2]
                r0, R1 = sol[:, 0], sol[:, 1:]
                dl = delta_lin + Va @ r0
                A_eff = A_DW - Va @ R1
            else:
                dl, A_eff = delta_lin, A_DW
            for _it in range(50):
                total_iter += 1
                delta = np.maximum(dl - A_eff @ F, 0.0)
                if k_lin:  # linearised contact: F = k <d>+
                    slope, force = np.where(delta > 0, k_lin, 0.0), k_lin * delta
                else:  # Hertz law, inline: F = C_H d^1.5, dF/dd = 1.5 C_H d^0.5
                    root = np.sqrt(delta)
                    slope, force = 1.5 * c_h * root, c_h * delta * root
                step = dgesv(eye4 + slope[:, None] * A_eff, F - force)[2]
                F = F - step
                if step @ step < tol2:
                    break
            else:
                raise RuntimeError(f"Newton did not converge at step {k} (t = {times[k]:.4f} s)")
            if active.size:
                r_act = r0 + R1 @ F
                d_all = d_lin + V.T @ F - cc.S_dot(active, r_act)
            else:
                d_all = d_lin + V.T @ F
            vel_all = a1 * d_all + vel_const
            closed_all = (d_all > gap) & (kb * (d_all - gap) + cb * vel_all > 0)
            state_ok = not closed_all[active].any()
            outside = np.ones(kb.size, dtype=bool)
            outside[active] = False
            state_ok &= bool(closed_all[outside].all())
            if state_ok or outer == MAX_STATE_SWEEPS - 1:
                # (after MAX_STATE_SWEEPS the state is kept: the damper makes the force jump where
                # a gap closes with speed, and the state can then cycle between two neighbours)
                break
            active = np.flatnonzero(~closed_all)
        # the new state
        if not active.size:
            r_act = np.zeros(0)
        rows_b, r_b, rest, r_rest = cc.split_block(active, r_act)
        if rest.size:
            cc.subtract_into(rest, r_rest, u_lin)  # u_lin is not needed past this step
        # u = u_lin + the wheels' rail columns - the prefetched contact columns, and Newmark's v,
        # a: one pass over the state (fused.newmark_advance)
        newmark_advance(u, v, acc, u_lin, (GR_T, cflat, (vals * F[:, None]).ravel()), (cc.block, rows_b, -r_b),
                        a0=a0, a2=a2, a3=a3, dt=dt, gamma=gamma)
        q_new = q_lin - Kv_inv_w @ F
        qdd_new = a0 * (q_new - q) - a2 * qd - a3 * qdd
        qd = qd + dt * ((1 - gamma) * qdd + gamma * qdd_new)
        q, qdd = q_new, qdd_new
        # unilateral kinematics: d_all is B^T u_new; d', d'' follow from Newmark (linear in u)
        da_new = a0 * (d_all - d_cur) - a2 * dv_cur - a3 * da_cur
        dv_cur = dv_cur + dt * ((1 - gamma) * da_cur + gamma * da_new)
        d_cur, da_cur = d_all, da_new
        record(k, d_cur, dv_cur)  # the next step starts from this step's set of open elements
        if on_step is not None:
            on_step(k, u)
        if progress is not None and (k % progress_every == 0 or k == n_steps):
            progress(k, n_steps)

    obs = u_rec @ observe[:, obs_cols].T.toarray() if n_obs else np.empty((n_steps + 1, 0))
    acc_hist = a_rec @ observe_acc[:, acc_cols].T.toarray() if n_acc else np.empty((n_steps + 1, 0))
    t_end = _time.perf_counter()
    return PassbyHistory(times, wx, obs, acc_hist, d_hist, v_hist, F_hist, q_hist, total_iter, t_end - t0,
                         t_end - t_loop)
