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

MAX_STATE_SWEEPS = 12  # contact-state sweeps per step before cycling elements are held at their gap (as many again)
DIVERGED_DISPLACEMENT_M = 0.5  # a track displacement past this (ten times the plausibility warning's): diverged
CHATTER_SHARE = 0.5  # an element that opened or closed in more than this share of the recent steps chatters
EAGER_CONTACT_COLUMNS = 400  # up to this many unilateral elements, all their columns are computed at once
# above it, the columns of the sleepers within this distance of the wheels' path are computed
# before the steps, in full blocks: a 3D pass-by opens elements of every sleeper it passes
# (1 020 of 1 438 columns needed at the default mesh), and a block of 64 costs 14.5 ms per column
# alone against 18.7 ms for the same columns computed when they open, inside the loop
PREFETCH_REACH_M = 1.5


@dataclass(frozen=True)
class NewmarkConstants:
    """Newmark's beta and gamma, and the generalised-alpha weights (Chung and Hulbert 1993):
    equilibrium at t_{n+1-alpha_f} with the inertia at t_{n+1-alpha_m}; alpha_m = alpha_f = 0
    is Newmark itself (average acceleration with beta 1/4, gamma 1/2)."""

    dt: float
    beta: float = 0.25
    gamma: float = 0.5
    alpha_m: float = 0.0
    alpha_f: float = 0.0

    @classmethod
    def generalized_alpha(cls, dt: float, rho_inf: float) -> NewmarkConstants:
        """Second-order accurate, unconditionally stable, with the spectral radius ``rho_inf``
        at infinite frequency (the high modes' damping per step); rho_inf = 1 is average
        acceleration, without numerical dissipation."""
        if not 0.0 <= rho_inf <= 1.0:
            raise ValueError(f"rho_inf = {rho_inf!r}: the spectral radius at infinity lies in [0, 1]")
        if rho_inf == 1.0:
            return cls(dt)
        am, af = (2 * rho_inf - 1) / (rho_inf + 1), rho_inf / (rho_inf + 1)
        return cls(dt, 0.25 * (1 - am + af) ** 2, 0.5 - am + af, am, af)

    @property
    def a(self) -> tuple[float, ...]:
        """The kinematic constants: a_{n+1} = a0 (u_{n+1} - u_n) - a2 v_n - a3 a_n, v_{n+1} = a1 (...) - a4 v_n - a5 a_n."""
        b, g, dt = self.beta, self.gamma, self.dt
        return (1 / (b * dt * dt), g / (b * dt), 1 / (b * dt), 1 / (2 * b) - 1, g / b - 1,
                dt / 2 * (g / b - 2))

    @property
    def mass_weight(self) -> float:
        """w = (1 - alpha_m) / (1 - alpha_f): the step's equation, divided by 1 - alpha_f, is
        w M a_{n+1} + C v_{n+1} + K u_{n+1} + N_{n+1} = f_{n+1} + g_n."""
        return (1.0 - self.alpha_m) / (1.0 - self.alpha_f)

    @property
    def am(self) -> tuple[float, ...]:
        """The constants of the effective matrix and the predictor: a0, a2, a3 weighted by w on the mass."""
        a0, a1, a2, a3, a4, a5 = self.a
        w = self.mass_weight
        return (w * a0, a1, w * a2, w * a3, a4, a5)

    @property
    def history(self) -> tuple[float, float] | None:
        """(kappa, rho_f) of the history load g_n = kappa M a_n - rho_f g_{n-1} (from the step's
        equation at n: g_0 = 0 from a state at rest), or None for Newmark (g = 0)."""
        if self.alpha_m == self.alpha_f == 0.0:
            return None
        w = self.mass_weight
        return (self.alpha_f * w - self.alpha_m) / (1.0 - self.alpha_f), self.alpha_f / (1.0 - self.alpha_f)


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
    unsettled_contact_steps: int = 0  # steps whose contact state still disagreed after 2 MAX_STATE_SWEEPS (kept)
    held_contact_steps: int = 0  # steps with an element held at its gap (Stepper.sweep)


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


def single_precision_dense(M: sp.spmatrix, C: sp.spmatrix) -> tuple[np.ndarray, np.ndarray]:
    """A reduced-order model's M and C as dense single-precision arrays, for the predictor's
    products (``reduced_predictor``): they are read once or twice a step and their reading is
    the step's floor, which single precision more than halves (3 267 coordinates: 2.4 -> 0.9 ms
    a product)."""
    return M.toarray().astype(np.float32), C.toarray().astype(np.float32)


def reduced_predictor(M32: np.ndarray, C32: np.ndarray, rhs_ref: np.ndarray, du: np.ndarray, v: np.ndarray,
                      acc: np.ndarray, am: tuple[float, ...]) -> np.ndarray:
    """M (a0 u + a2 v + a3 a) + C (a1 u + a4 v + a5 a) for u = u_ref + du, with the start's part
    ``rhs_ref`` = M a0 u_ref + C a1 u_ref in double precision and the change's in single, so
    that the round-off scales with the pass-by's own motion, not with the static state: the
    pass-by then differs from double-precision products by at most 2.5e-5 of a channel's peak
    (the small mesh of tests/test_reduction.py)."""
    a0, a1, a2, a3, a4, a5 = am
    x = (a0 * du + a2 * v + a3 * acc).astype(np.float32)
    y = (a1 * du + a4 * v + a5 * acc).astype(np.float32)
    out = (M32 @ x).astype(np.float64)
    out += C32 @ y
    out += rhs_ref
    return out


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
                           gamma: float = 0.5, rho_inf: float = 1.0, observe=None, observe_acc=None,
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
    the same matrices (the interpreted loop only). ``rho_inf`` < 1: generalised-alpha with that
    spectral radius at infinity (its own beta and gamma); 1: Newmark with ``beta``, ``gamma``.
    """
    if backend is None:  # a beam model's matrices are narrow-banded after reordering; 3D: the system's solver
        backend = system.step_backend
    if loop not in LOOPS:
        raise ValueError(f"loop: {loop!r} is not one of {', '.join(LOOPS)}")
    with blas_beside(backend):
        return _integrate(system, vehicle, irr, x_lead_start=x_lead_start, x_lead_end=x_lead_end,
                          nc=time_integration(dt, beta, gamma, rho_inf), observe=observe,
                          observe_acc=observe_acc, progress=progress, backend=backend, on_step=on_step, loop=loop, reuse=reuse)


LOOPS = ("auto", "compiled", "python")


def time_integration(dt: float, beta: float, gamma: float, rho_inf: float) -> NewmarkConstants:
    """Newmark (rho_inf = 1) with its beta and gamma, or generalised-alpha, whose rho_inf sets
    beta and gamma (then they must be left at average acceleration's)."""
    if rho_inf == 1.0:
        return NewmarkConstants(dt, beta, gamma)
    if (beta, gamma) != (0.25, 0.5):
        raise ValueError(f"spectral_radius_infinity = {rho_inf:g} (analysis. for the 2D model, solid3d. for the 3D) "
                         "sets Newmark's beta and gamma itself; "
                         f"leave analysis.newmark_beta and newmark_gamma at 0.25 and 0.5 (got {beta:g}, {gamma:g})")
    return NewmarkConstants.generalized_alpha(dt, rho_inf)


def _integrate(system: TrackSystem, vehicle: VehicleModel, irr: Irregularity, *, x_lead_start: float,
               x_lead_end: float, nc: NewmarkConstants, observe, observe_acc,
               progress: Callable[[int, int], None] | None, backend: str,
               on_step: Callable[[int, np.ndarray], None] | None, loop: str = "auto",
               reuse: PassbyReuse | None = None) -> PassbyHistory:
    """Set up (the factor, the columns, the wheels' path), run the steps (compiled or through
    :class:`Stepper`), observe."""
    t0 = _time.perf_counter()
    uni = system.unilateral
    # the 2D model's steps run compiled (newmark_kernel), on one SuperLU factor for columns and steps
    compilable = system.banded and uni.size <= EAGER_CONTACT_COLUMNS and on_step is None
    if loop == "compiled" and not compilable:
        raise ValueError("loop='compiled' needs a banded system (the 2D model), eager contact columns and no on_step")
    compiled = compilable and loop != "python"
    held = {} if reuse is None or compiled else reuse.parts_for(
        (system.K, system.M, system.C, system.rail, uni.dof_top, uni.dof_bottom, uni.sleeper, system.solid),
        (nc, backend, system.rayleigh))
    st = Stepper(system, vehicle, irr, nc, held, backend, compiled, x_lead_start, x_lead_end)
    rec = Recorder(st, observe, observe_acc)
    rec.record(0)
    t_loop = _time.perf_counter()
    if compiled:
        run_compiled(st, rec, progress)
    else:
        for k in range(1, st.n_steps + 1):
            st.step(k)
            rec.record(k)  # the next step starts from this step's set of open elements
            if on_step is not None:
                on_step(k, st.u)
            if k % st.progress_every == 0 or k == st.n_steps:
                if (error := diverged(st, k, st.progress_every)) is not None:
                    raise error
                st.switches[:] = 0
                if progress is not None:
                    progress(k, st.n_steps)
    obs, acc_hist = rec.observed()
    t_end = _time.perf_counter()
    return PassbyHistory(st.times, st.wx, obs, acc_hist, rec.d_hist, rec.v_hist, rec.F_hist, rec.q_hist,
                         st.total_iter, t_end - t0, t_end - t_loop, st.unsettled, st.held_steps)


class PassbyDiverged(RuntimeError):
    """A pass-by whose displacements grew past any track's, stopped before it returns a result.
    Carries the step, its time and the contact elements that chattered before it."""

    def __init__(self, message: str, step: int, time_s: float, chattering: np.ndarray) -> None:
        super().__init__(message)
        self.step, self.time_s, self.chattering = step, time_s, chattering


def diverged(st: Stepper, k: int, steps: int) -> PassbyDiverged | None:
    """The error to raise when the state after step ``k`` is no track's (not finite, or a
    displacement past DIVERGED_DISPLACEMENT_M); None otherwise. ``steps``: how many steps the
    chatter counts (Stepper.switches) cover."""
    umax = float(np.max(np.abs(st.u)))
    if np.isfinite(umax) and umax <= DIVERGED_DISPLACEMENT_M:
        return None
    chattering = np.flatnonzero(st.switches > CHATTER_SHARE * max(steps, 1))
    where = int(np.argmax(np.abs(np.nan_to_num(st.u, nan=np.inf))))
    sleepers = sorted({int(i) for i in st.uni.sleeper[chattering]})
    if chattering.size:
        names = ", ".join("the slab" if i == 0 else f"sleeper {i}" for i in sleepers[:12])
        cause = (f"{chattering.size} of {st.uni.size} contact elements ({names}) opened and closed in more than "
                 f"{CHATTER_SHARE:.0%} of the last {steps} steps: contact chatter feeding stiff modes "
                 + ("that average-acceleration Newmark does not damp (try a spectral radius at infinity below 1: "
                    "analysis.spectral_radius_infinity for the 2D model, solid3d.spectral_radius_infinity for the 3D; "
                    if st.nc.history is None else f"that generalised-alpha at rho_inf = "
                    f"{st.nc.alpha_f / (1 - st.nc.alpha_f):.2g} does not damp enough (try a lower spectral radius at "
                    "infinity or a smaller time step; docs/solvers.md has a case that needed 0.6; ")
                 + "likely causes: a softer or voided support, a larger time step)")
    else:
        cause = ("no contact chatter was counted (the compiled 2D loop does not count it): a support or "
                 "pad far softer or stiffer than a track's, or a time step too large for the contact")
    return PassbyDiverged(f"the pass-by diverged at step {k} (t = {st.times[k]:.4f} s, the wheels at "
                          f"x = {st.wx[k].min():.2f}-{st.wx[k].max():.2f} m): a displacement reached {umax:.3g} m at "
                          f"dof {where} (a track's stay below {DIVERGED_DISPLACEMENT_M:g} m); {cause}.",
                          k, float(st.times[k]), chattering)


def kept_in(held: dict):
    """name, make -> held[name], made once."""
    def kept(name: str, make: Callable[[], object]):
        if name not in held:
            held[name] = make()
        return held[name]
    return kept


class Stepper:
    """One pass-by's Newmark-Newton steps. Fixed over the pass-by (``__init__``): the factor of
    K_eff = K + w a0 M + a1 C (w = 1 but for generalised-alpha: NewmarkConstants.am), the
    columns of K_eff^-1 at the rail dofs and at the unilateral elements, the vehicle's
    effective matrices and the wheels' path. Each step (:meth:`step`):

    1. :meth:`predict`: the linear track's answer u_lin to the Newmark predictor;
    2. :meth:`wheels`: the rail under the wheels, per unit wheel force (W) and per unit
       contact correction (V), and the wheel-rail penetration of the linear state;
    3. :meth:`sweep`: the contact state of the unilateral elements, swept until it agrees
       with the displacements it gives (elements that cycle held at their gap); for each state
       the open and held elements' corrections are eliminated (:meth:`condense_open`) and
       Newton runs on the four wheel forces (:meth:`wheel_newton`);
    4. :meth:`advance`: u, v, a of the track, the vehicle and the unilateral elements, and
       with generalised-alpha the next step's history loads (:meth:`history_load`).

    The compiled 2D kernel (``newmark_kernel.newmark_steps``) runs the same functions.
    """

    def __init__(self, system: TrackSystem, vehicle: VehicleModel, irr: Irregularity, nc: NewmarkConstants,
                 held: dict, backend: str, compiled: bool, x_lead_start: float, x_lead_end: float) -> None:
        kept = kept_in(held)
        self.nc, self.a, self.am = nc, nc.a, nc.am  # kinematics; effective matrix and predictor
        a0, a1, a2, a3, a4, a5 = self.am
        n = self.n = system.n_dof
        K, M, C = system.K, system.M, system.C
        uni = self.uni = system.unilateral
        if compiled:
            self.lu = CompiledFactor(K + a0 * M + a1 * C)
        else:
            self.lu = kept("factor", lambda: factorize(K + a0 * M + a1 * C, backend,
                                                       **(system.solver_options if backend == system.backend else {})))
        self._rail_columns(system, kept)
        self._vehicle(vehicle)
        self._path(system, vehicle, irr, x_lead_start, x_lead_end)
        # state: the track's [u; v; a] in one array (the small systems' predictor is one matvec)
        u0, self.q, self.F = initial_state(system, vehicle, irr, x_lead_start)
        self.z = np.zeros(3 * n)
        self.z[:n] = u0
        self.u, self.v, self.acc = self.z[:n], self.z[n:2 * n], self.z[2 * n:]
        self.qd, self.qdd = np.zeros(8), np.zeros(8)
        self.F_prev = self.F.copy()
        self._predictor(system, compiled, kept)
        # an element closed over a gap pushes k gap more than the closed element of K: that part is a
        # constant load, so only open elements need a correction (a settled 3D track has every
        # contact element over a gap, and would otherwise carry them all as unknowns at every step)
        self.B = uni.selector(n)
        self.BT = self.B.T.tocsr()
        self.kb, self.cb, self.gap = uni.stiffness, uni.damping, uni.gap
        self.top, self.bot = uni.dof_top, uni.dof_bottom
        self.all_bot = bool((self.bot >= 0).all())
        self.f_ext = system.f_gravity + self.B @ (self.kb * self.gap)
        self.d_cur, self.dv_cur, self.da_cur = self.BT @ self.u, np.zeros(uni.size), np.zeros(uni.size)
        self.closed0 = self.d_cur > self.gap
        self.active = np.flatnonzero(~self.closed0)  # elements whose correction is not zero: the open ones
        self.r_act = np.zeros(self.active.size)
        self.switches = np.zeros(uni.size, dtype=np.int64)  # per element: state changes since the last check
        # generalised-alpha's history loads (None for Newmark); zero from the state at rest
        self.g = None if nc.history is None else np.zeros(n)
        self.gv = None if nc.history is None else np.zeros(8)
        if nc.history is None:
            self.history_mass = None
        elif self.D is not None:  # the history's M a through the predictor's mass product (the 3D model's nodal mass)
            self.history_mass = self.mass
        elif self.M_dense is not None:  # one product by the dense matrix (two vectors at once are slower)
            self.history_mass = lambda a: (self.M_dense @ a.astype(np.float32)).astype(np.float64)
        else:
            self.history_mass = kept("csr", lambda: (M.tocsr(), C.tocsr()))[0].__matmul__
        # prefetched: the sleepers along the wheels' path and the elements open from the start (a
        # lifted sleeper beyond the path's reach: 36 columns computed alone in the first step, 0.8 s)
        along = elements_along(system, self.wx.min() - PREFETCH_REACH_M, self.wx.max() + PREFETCH_REACH_M)
        prefetch = np.union1d(along, self.active)
        self.cc = kept("contact_columns", lambda: ContactColumns(self.lu, self.B,
                                                                 eager=uni.size <= EAGER_CONTACT_COLUMNS,
                                                                 groups=uni.sleeper, prefetch=prefetch))
        self.cc.ensure(prefetch)  # kept columns: those this pass-by's prefetch adds (none when it has them all)
        self.GBR_T = self.GR_T[:, self.top] - np.where(self.bot >= 0, self.GR_T[:, np.maximum(self.bot, 0)], 0.0)
        self.total_iter = 0
        self.unsettled = 0  # steps whose contact state did not settle within MAX_STATE_SWEEPS
        self.held_steps = 0  # steps with an element held at its gap (Stepper.sweep)
        self.tol2 = (1e-9 * vehicle.wheel_load_n) ** 2
        self.progress_every = 200 if system.banded else 5

    # --- set-up -------------------------------------------------------------------------------

    def _rail_columns(self, system: TrackSystem, kept) -> None:
        """Columns of K_eff^-1 at the rail dofs (one multi-RHS solve): row j of GR_T is K_eff^-1 e_{rail_j}."""
        rail_dofs = np.unique(np.concatenate([system.rail.w_dof, system.rail.theta_dof]))
        self.rail_dofs = rail_dofs = rail_dofs[rail_dofs >= 0]
        self.col_of = -np.ones(self.n, dtype=int)
        self.col_of[rail_dofs] = np.arange(rail_dofs.size)
        self.GR_T = kept("rail_columns", lambda: rail_columns(self.lu, self.n, rail_dofs))  # (n_rail, n)
        self.GRR = self.GR_T[:, rail_dofs]  # rail-rail block
        self.GRR_flat = self.GRR.ravel()
        self.n_rail = rail_dofs.size

    def _vehicle(self, vehicle: VehicleModel) -> None:
        """The vehicle's Newmark step is linear: q_new = q_lin - Kv_eff^-1 [I; 0] F."""
        a0, a1, a2, a3, a4, a5 = self.am
        Kv_inv = self.Kv_inv = np.linalg.inv(vehicle.K + a0 * vehicle.M + a1 * vehicle.C)
        self.Mv = vehicle.M
        self.Dv = Kv_inv[:4, :4]
        self.Kv_inv_w = Kv_inv[:, :4]
        self.Hv = Kv_inv @ np.hstack([a0 * vehicle.M + a1 * vehicle.C, a2 * vehicle.M + a4 * vehicle.C,
                                      a3 * vehicle.M + a5 * vehicle.C])
        self.qv_const = Kv_inv @ vehicle.f_static
        self.c_h = vehicle.hertz_constant
        self.k_lin = vehicle.linear_contact_stiffness
        self.qz = np.empty(24)

    def _path(self, system: TrackSystem, vehicle: VehicleModel, irr: Irregularity, x_lead_start: float,
              x_lead_end: float) -> None:
        """The wheels' positions at every step, the rail dofs and shape-function values under them,
        and the irregularity's penetration offsets."""
        dt = self.nc.dt
        self.n_steps = int(np.ceil((x_lead_start - x_lead_end) / (vehicle.speed * dt) - 1e-9))
        self.times = np.arange(self.n_steps + 1) * dt
        self.wx = vehicle.positions(x_lead_start - vehicle.speed * self.times)
        dofs_all, vals_all = system.rail.shape(self.wx.ravel())
        self.dofs_all = dofs_all.reshape(-1, 4, 4)
        self.vals_all = vals_all.reshape(-1, 4, 4)
        self.cols_all = self.col_of[self.dofs_all]
        self.offsets = None if irr.is_zero else irr.penetration_offsets(self.wx, vehicle.speed * self.times)
        self.n_rows, self.n_cols = np.repeat(np.arange(4), 4), np.arange(16)
        self.Nblk = np.zeros((4, 16))

    def _predictor(self, system: TrackSystem, compiled: bool, kept) -> None:
        a0, a1, a2, a3, a4, a5 = self.am
        M, C, K = system.M, system.C, system.K
        self.M_dense = self.C_dense = None
        if system.reduction is not None:  # a reduced-order model: dense over its solid coordinates
            self.M_dense, self.C_dense = kept("dense", lambda: single_precision_dense(M, C))
            # the predictor's products act on the state's change from the start (reduced_predictor)
            self.u_ref = self.u.copy()
            self.rhs_ref = M @ (a0 * self.u_ref) + C @ (a1 * self.u_ref)
        self.H = sp.hstack([a0 * M + a1 * C, a2 * M + a4 * C, a3 * M + a5 * C]).tocsr() \
            if self.n <= SPLIT_INERTIA_DOFS and not compiled and self.M_dense is None else None
        self.Mr, self.Cr = kept("csr", lambda: (M.tocsr(), C.tocsr())) if self.H is None else (None, None)
        self.D = kept("rayleigh_rest", lambda: rayleigh_rest(K, M, C, *system.rayleigh)) \
            if self.H is None and not compiled and system.rayleigh else None
        if self.D is not None:  # C = alpha M + beta K + D: the predictor's C product through K_eff (predict())
            alpha, beta = system.rayleigh
            c_k = 1.0 + a1 * beta
            self.c_y, self.c_m, self.c_d = beta / c_k, alpha - beta * (a0 + a1 * alpha) / c_k, 1.0 / c_k
            self.mass = kept("mass_product", lambda: mass_product(system, self.Mr))

    # --- one step -----------------------------------------------------------------------------

    def step(self, k: int) -> None:
        u_lin = self.predict()
        self.qz[:8], self.qz[8:16], self.qz[16:] = self.q, self.qd, self.qdd
        q_lin = self.qv_const + self.Hv @ self.qz
        if self.g is not None:
            q_lin += self.Kv_inv @ self.gv
        cflat, W, V, delta_lin = self.wheels(k, u_lin, q_lin)
        self.F, self.F_prev = 2 * self.F - self.F_prev, self.F  # linear extrapolation as the Newton start
        d_all = self.sweep(k, u_lin, W, V, delta_lin)
        self.advance(k, u_lin, q_lin, cflat, d_all)

    def predict(self) -> np.ndarray:
        """u_lin = K_eff^-1 (f_ext + M (a0 u + a2 v + a3 a) + C (a1 u + a4 v + a5 a)): one matvec over
        [u; v; a] for small systems; for large ones M and C once each on combined vectors (two
        matrices of K's pattern instead of three blocks of it); with a dominant Rayleigh pair,
        C = alpha M + beta K + D and beta K y = beta / c_k (K_eff y - (a0 + a1 alpha) M y - a1 D y),
        c_k = 1 + a1 beta, so that the solve returns the K_eff y part exactly and the step
        multiplies M and the sparse rest D only (default mesh: 12.8 -> 5.0 ms)."""
        a0, a1, a2, a3, a4, a5 = self.am
        u, v, acc = self.u, self.v, self.acc
        f = self.f_ext if self.g is None else self.f_ext + self.g  # generalised-alpha: + the history load
        if self.M_dense is not None:  # a reduced-order model: two dense products (not one over [u; v; a])
            return self.lu.solve(f + reduced_predictor(self.M_dense, self.C_dense, self.rhs_ref, u - self.u_ref, v,
                                                       acc, self.am))
        if self.H is not None:
            return self.lu.solve(f + self.H @ self.z)
        if self.D is None:
            return self.lu.solve(f + self.Mr @ (a0 * u + a2 * v + a3 * acc)
                                 + self.Cr @ (a1 * u + a4 * v + a5 * acc))
        x, yd, y = predictor_vectors(u, v, acc, self.am, self.c_m, self.c_d)
        rhs = self.mass(x)
        rhs += f
        rhs += self.D @ yd
        out = self.lu.solve(rhs)
        out += self.c_y * y
        return out

    def wheels(self, k: int, u_lin: np.ndarray, q_lin: np.ndarray):
        """The rail under the four wheels at step k: W (4, 4), its displacement per unit wheel force,
        V (4, nb) per unit correction of each unilateral element, and the wheel-rail
        penetration of the linear state, delta_lin (with the irregularity's offset)."""
        vals, flat, cflat = self.vals_all[k], self.dofs_all[k].ravel(), self.cols_all[k].ravel()
        Nblk = self.Nblk
        Nblk[self.n_rows, self.n_cols] = vals.ravel()
        W = Nblk @ self.GRR_flat.take(cflat[:, None] * self.n_rail + cflat) @ Nblk.T
        V = Nblk @ self.GBR_T[cflat]
        delta_lin = q_lin[:4] - Nblk @ u_lin[flat]
        if self.offsets is not None:
            delta_lin += self.offsets[k]
        return cflat, W, V, delta_lin

    def sweep(self, k: int, u_lin: np.ndarray, W: np.ndarray, V: np.ndarray, delta_lin: np.ndarray) -> np.ndarray:
        """The contact state of the unilateral elements, swept until the displacements it gives
        agree with it. Where a gap closes with speed the damper makes the force jump (c d' > 0
        at d = gap), and the state can cycle between two neighbours: closed, the damper pushes
        the element open; open, it closes again. No state of the law is consistent then, and
        the solution lies on the gap. After MAX_STATE_SWEEPS the elements that disagree are
        held there for the step (d = gap, the force whatever stops them: a plastic impact),
        and released if that force pulls. Another MAX_STATE_SWEEPS without agreement is
        counted (``unsettled``) and the last state kept. Sets F, the open (and held) set and
        its corrections; returns every element's d = B^T u_new."""
        a1 = self.a[1]
        kb, cb, gap = self.kb, self.cb, self.gap
        d_lin = u_lin[self.top] - u_lin[self.bot] if self.all_bot else self.BT @ u_lin
        vel_const = -a1 * self.d_cur - self.a[4] * self.dv_cur - self.a[5] * self.da_cur  # d' = a1 d + vel_const
        A_DW = self.Dv + W
        active = self.active
        held = np.zeros(kb.size, dtype=bool)  # elements held at their gap in this step (see below)
        for outer in range(2 * MAX_STATE_SWEEPS):
            dl, A_eff, r0, R1 = self.condense_open(active, V, d_lin, vel_const, delta_lin, A_DW, held[active])
            self.F = self.wheel_newton(k, dl, A_eff, self.F)
            if active.size:
                r_act = r0 + R1 @ self.F
                d_all = d_lin + V.T @ self.F - self.cc.S_dot(active, r_act)
            else:
                r_act = np.zeros(0)
                d_all = d_lin + V.T @ self.F
            closed_all = contact_closed(d_all, a1 * d_all + vel_const, kb, cb, gap)
            is_open = np.zeros(kb.size, dtype=bool)
            is_open[active] = True
            is_open &= ~held
            # a held element carries c d' + r (its correction r keeps d at the gap): compressive, or it opens
            push = np.zeros(kb.size)
            push[active] = cb[active] * (a1 * d_all[active] + vel_const[active]) + r_act
            free = ~held
            if not (closed_all & is_open).any() and bool(closed_all[free & ~is_open].all()) \
                    and bool((push[held] >= 0).all()):
                break
            if outer == 2 * MAX_STATE_SWEEPS - 1:
                self.unsettled += 1  # kept as it is; counted, and reported with the result
                break
            if outer == MAX_STATE_SWEEPS - 1:
                # the state cycles: an element closing with speed is pushed open by its damper's
                # jump (c d' > 0 at d = gap) and closes again. The solution lies on the gap: such
                # elements are held there for this step (the impact's force whatever stops them)
                held |= closed_all == is_open
            held &= push >= 0  # a held element pulled on opens
            active = np.flatnonzero(~closed_all | held)
        if active.size or self.active.size:  # the elements that opened or closed in this step
            self.switches[np.setxor1d(active, self.active, assume_unique=True)] += 1
        self.active, self.r_act = active, r_act
        self.held_steps += bool(held.any())
        return d_all

    def condense_open(self, active: np.ndarray, V: np.ndarray, d_lin: np.ndarray, vel_const: np.ndarray,
                      delta_lin: np.ndarray, A_DW: np.ndarray, held: np.ndarray | None = None):
        """For a fixed state the open elements' corrections are linear in the wheel forces,
        r_A = r0 + R1 F (open: r = D d + e, D = -(k + c a1), e = -c v0 + k gap, the load k gap of
        f_ext taken back; ``held`` (over ``active``): d = gap, i.e. (S r)_i = d_lin,i - gap_i +
        (V^T F)_i; closed: r = 0), and are eliminated exactly: the wheels then see the
        penetration dl - A_eff F."""
        if not active.size:
            return delta_lin, A_DW, None, None
        Va = V[:, active]
        Saa = self.cc.S_block(active)
        ka, ca, ga = self.kb[active], self.cb[active], self.gap[active]
        Dg = -(ka + ca * self.a[1])
        e = ka * ga - ca * vel_const[active]
        Mx = np.eye(active.size) + Dg[:, None] * Saa
        rhs_r = np.empty((active.size, 5))
        rhs_r[:, 0] = Dg * d_lin[active] + e
        rhs_r[:, 1:] = Dg[:, None] * Va.T
        if held is not None and held.any():  # held at the gap: d = gap, i.e. (S r)_j = d_lin_j - gap_j + (V^T F)_j
            Mx[held] = Saa[held]
            rhs_r[held, 0] = d_lin[active[held]] - ga[held]
            rhs_r[held, 1:] = Va[:, held].T
        sol = lapack.dgesv(Mx, rhs_r)[2]
        r0, R1 = sol[:, 0], sol[:, 1:]
        return delta_lin + Va @ r0, A_DW - Va @ R1, r0, R1

    def wheel_newton(self, k: int, dl: np.ndarray, A_eff: np.ndarray, F: np.ndarray) -> np.ndarray:
        """Newton on the four wheel-rail forces: F = contact_law(max(dl - A_eff F, 0))."""
        eye4 = np.eye(4)
        for _it in range(50):
            self.total_iter += 1
            delta = np.maximum(dl - A_eff @ F, 0.0)
            slope, force = contact_law(delta, self.c_h, self.k_lin)
            step = lapack.dgesv(eye4 + slope[:, None] * A_eff, F - force)[2]
            F = F - step
            if step @ step < self.tol2:
                return F
        raise RuntimeError(f"Newton did not converge at step {k} (t = {self.times[k]:.4f} s)")

    def advance(self, k: int, u_lin: np.ndarray, q_lin: np.ndarray, cflat: np.ndarray, d_all: np.ndarray) -> None:
        """The new state: u = u_lin + the wheels' rail columns - the open elements' contact columns,
        and Newmark's v, a in one pass (fused.newmark_advance); the vehicle; the unilateral
        elements' d, d', d'' (linear in u)."""
        a0, a1, a2, a3, a4, a5 = self.a
        dt, gamma = self.nc.dt, self.nc.gamma
        rows_b, r_b, rest, r_rest = self.cc.split_block(self.active, self.r_act)
        if rest.size:
            self.cc.subtract_into(rest, r_rest, u_lin)  # u_lin is not needed past this step
        newmark_advance(self.u, self.v, self.acc, u_lin,
                        (self.GR_T, cflat, (self.vals_all[k] * self.F[:, None]).ravel()), (self.cc.block, rows_b, -r_b),
                        a0=a0, a2=a2, a3=a3, dt=dt, gamma=gamma)
        q_new = q_lin - self.Kv_inv_w @ self.F
        qdd_new = a0 * (q_new - self.q) - a2 * self.qd - a3 * self.qdd
        self.qd = self.qd + dt * ((1 - gamma) * self.qdd + gamma * qdd_new)
        self.q, self.qdd = q_new, qdd_new
        da_new = a0 * (d_all - self.d_cur) - a2 * self.dv_cur - a3 * self.da_cur
        self.dv_cur = self.dv_cur + dt * ((1 - gamma) * self.da_cur + gamma * da_new)
        self.d_cur, self.da_cur = d_all, da_new
        if self.g is not None:
            self.history_load()

    def history_load(self) -> None:
        """Generalised-alpha's load of the next step from this one: g = kappa M a - rho_f g, the
        vehicle's likewise (NewmarkConstants.history)."""
        kappa, rho_f = self.nc.history
        self.g = kappa * self.history_mass(self.acc) - rho_f * self.g
        self.gv = kappa * (self.Mv @ self.qdd) - rho_f * self.gv


def contact_law(delta: np.ndarray, c_h: float, k_lin: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Slope and force of the wheel-rail contact at penetration delta >= 0: Hertz F = C_H d^1.5
    (dF/dd = 1.5 C_H d^0.5), or linearised F = k <d>+."""
    if k_lin:
        return np.where(delta > 0, k_lin, 0.0), k_lin * delta
    root = np.sqrt(delta)
    return 1.5 * c_h * root, c_h * delta * root


def contact_closed(d: np.ndarray, vel: np.ndarray, kb: np.ndarray, cb: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """A unilateral element is closed where it is over its gap and pushes: k (d - gap) + c d' > 0."""
    return (d > gap) & (kb * (d - gap) + cb * vel > 0)


class Recorder:
    """The histories of a pass-by: the dofs the observations read (observed once at the end),
    the unilateral elements, the wheel forces and the vehicle."""

    def __init__(self, st: Stepper, observe, observe_acc) -> None:
        self.st = st
        n1 = st.n_steps + 1
        self.observe = None if observe is None else observe.tocsr()
        self.observe_acc = None if observe_acc is None else observe_acc.tocsr()
        self.obs_cols = np.unique(self.observe.indices) if observe is not None and observe.shape[0] \
            else np.zeros(0, dtype=int)
        self.acc_cols = np.unique(self.observe_acc.indices) if observe_acc is not None and observe_acc.shape[0] \
            else np.zeros(0, dtype=int)
        self.u_rec = np.empty((n1, self.obs_cols.size))
        self.a_rec = np.empty((n1, self.acc_cols.size))
        self.d_hist = np.empty((n1, st.uni.size))
        self.v_hist = np.empty((n1, st.uni.size))
        self.F_hist = np.empty((n1, 4))
        self.q_hist = np.empty((n1, 8))

    def record(self, k: int) -> None:
        st = self.st
        self.u_rec[k] = st.u[self.obs_cols]
        self.a_rec[k] = st.acc[self.acc_cols]
        self.d_hist[k] = st.d_cur
        self.v_hist[k] = st.dv_cur
        self.F_hist[k] = st.F
        self.q_hist[k] = st.q

    def observed(self) -> tuple[np.ndarray, np.ndarray]:
        n1 = self.st.n_steps + 1
        obs = self.u_rec @ self.observe[:, self.obs_cols].T.toarray() if self.observe is not None \
            and self.observe.shape[0] else np.empty((n1, 0))
        acc = self.a_rec @ self.observe_acc[:, self.acc_cols].T.toarray() if self.observe_acc is not None \
            and self.observe_acc.shape[0] else np.empty((n1, 0))
        return obs, acc


def run_compiled(st: Stepper, rec: Recorder, progress: Callable[[int, int], None] | None) -> None:
    """Every step in the compiled kernel (newmark_kernel.newmark_steps), in blocks of
    ``progress_every`` steps; the state and the histories are updated in place."""
    a0, a1, a2, a3, a4, a5 = st.a
    st.F_prev, st.F, st.q = st.F_prev.astype(np.float64), st.F.astype(np.float64), st.q.astype(np.float64)
    open_ = ~st.closed0
    counters = np.zeros(3, dtype=np.int64)  # Newton iterations, steps whose contact state did not settle, held

    # one dtype and layout per argument, so that the kernel is compiled (and cached) once
    def f64(a):
        return np.ascontiguousarray(a, dtype=np.float64)

    def i64(a):
        return np.ascontiguousarray(a, dtype=np.int64)
    fixed = (*st.lu.arrays, f64(st.Mr.data), i64(st.Mr.indices), i64(st.Mr.indptr), f64(st.Cr.data),
             i64(st.Cr.indices), i64(st.Cr.indptr), f64(st.f_ext), f64(st.GR_T), f64(st.GRR), f64(st.GBR_T),
             f64(st.cc.S_cols), f64(st.cc.cols.T), f64(st.kb), f64(st.cb), f64(st.gap), i64(st.top), i64(st.bot),
             f64(st.Dv), f64(st.Hv), f64(st.qv_const), f64(st.Kv_inv_w), float(st.c_h), float(st.k_lin or 0.0),
             f64(st.vals_all), i64(st.dofs_all), i64(np.maximum(st.cols_all, 0)),
             np.zeros((st.n_steps + 1, 4)) if st.offsets is None else f64(st.offsets),
             a0, a1, a2, a3, a4, a5, st.nc.dt, st.nc.gamma, st.tol2, MAX_STATE_SWEEPS,
             i64(rec.obs_cols), i64(rec.acc_cols), rec.u_rec, rec.a_rec, rec.d_hist, rec.v_hist, rec.F_hist,
             rec.q_hist, st.am[0], st.am[2], st.am[3], *(st.nc.history or (0.0, 0.0)),
             np.zeros(st.n) if st.g is None else st.g, np.zeros(8) if st.gv is None else st.gv,
             f64(st.Kv_inv), f64(st.Mv))
    for k0 in range(0, st.n_steps, st.progress_every):
        k1 = min(k0 + st.progress_every, st.n_steps)
        failed = newmark_steps(k0, k1, st.z, st.q, st.qd, st.qdd, st.F, st.F_prev, st.d_cur, st.dv_cur, st.da_cur,
                               open_, counters, *fixed)
        if failed:
            raise RuntimeError(f"Newton did not converge at step {failed} (t = {st.times[failed]:.4f} s)")
        if (error := diverged(st, k1, k1 - k0)) is not None:
            raise error
        if progress is not None:
            progress(k1, st.n_steps)
    st.total_iter, st.unsettled, st.held_steps = int(counters[0]), int(counters[1]), int(counters[2])
