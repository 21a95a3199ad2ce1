"""Moving-vehicle time integration: Newmark with Newton iterations on the contacts.

The linear track (every unilateral element closed) is factorised once:
K_eff = K + a0 M + a1 C. Each step splits the new displacement into
u = u_lin + K_eff^-1 (N F - B_A r_A), where u_lin answers the linear predictor, F are the
four Hertz wheel-rail forces entering the rail through Hermite shape functions N(x(t)),
and r_A are the corrections of the unilateral elements whose state differs from closed
(open voids, gaps). The nonlinear problem is then only (4 + |A|) unknowns, solved by Newton
with dense algebra on precomputed columns of K_eff^-1 (rail dofs and unilateral elements):
no refactorisation, ever. See docs/solvers.md.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.linalg import lapack

from tz3d.solvers.linear import factorize
from tz3d.solvers.static import rail_point_load, solve_static
from tz3d.system import TrackSystem
from tz3d.vehicle import Irregularity, VehicleModel, hertz_force, hertz_stiffness
from tz3d.vehicle.contact import hertz_penetration


FREEZE_AFTER = 12  # Newton iterations after which the unilateral states of a step are frozen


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
    info: dict = field(default_factory=dict)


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
    z_w = w_rail + hertz_penetration(P, vehicle.hertz_constant) - irr.penetration_offset(x, 0.0)
    return st.u, vehicle.static_state(z_w), P


def simulate_passby_system(system: TrackSystem, vehicle: VehicleModel, irr: Irregularity, *,
                           x_lead_start: float, x_lead_end: float, dt: float, beta: float = 0.25,
                           gamma: float = 0.5, observe=None, observe_acc=None,
                           progress: Callable[[int, int], None] | None = None,
                           backend: str = "banded-cholesky") -> PassbyHistory:
    """Integrate the coupled vehicle-track system while the vehicle moves at constant speed."""
    t0 = _time.perf_counter()
    n = system.n_dof
    nc = NewmarkConstants(dt, beta, gamma)
    a0, a1, a2, a3, a4, a5 = nc.a
    K, M, C = system.K, system.M, system.C
    lu = factorize(K + a0 * M + a1 * C, backend)

    # precomputed columns of K_eff^-1: rail dofs and unilateral elements
    rail_dofs = np.unique(np.concatenate([system.rail.w_dof, system.rail.theta_dof]))
    rail_dofs = rail_dofs[rail_dofs >= 0]
    col_of = -np.ones(n, dtype=int)
    col_of[rail_dofs] = np.arange(rail_dofs.size)
    E = np.zeros((n, rail_dofs.size))
    E[rail_dofs, np.arange(rail_dofs.size)] = 1.0
    GR_T = np.ascontiguousarray(lu.solve(E).T)  # (n_rail, n): row j = K_eff^-1 e_{rail_j}
    GRR = GR_T[:, rail_dofs]  # rail-rail block
    uni = system.unilateral
    B = uni.selector(n)
    GB = lu.solve(B.toarray())  # (n, nb)
    S_BB = B.T @ GB  # (nb, nb)
    kb, cb, gap = uni.stiffness, uni.damping, uni.gap

    # vehicle
    Kv_eff = vehicle.K + a0 * vehicle.M + a1 * vehicle.C
    Kv_inv = np.linalg.inv(Kv_eff)
    Dv = Kv_inv[:4, :4]
    Kv_inv_w = Kv_inv[:, :4]
    c_h = vehicle.hertz_constant

    travel = x_lead_start - x_lead_end
    n_steps = int(np.ceil(travel / (vehicle.speed * dt) - 1e-9))
    times = np.arange(n_steps + 1) * dt
    x_lead = x_lead_start - vehicle.speed * times

    u0, q, F = initial_state(system, vehicle, irr, x_lead_start)
    z = np.zeros(3 * n)  # track state [u; v; a], one array so the predictor is one matvec
    z[:n] = u0
    u, v, acc = z[:n], z[n:2 * n], z[2 * n:]
    H = sp.hstack([a0 * M + a1 * C, a2 * M + a4 * C, a3 * M + a5 * C]).tocsr()
    qd = np.zeros(8)
    qdd = np.zeros(8)
    f_ext = system.f_gravity
    fv = vehicle.f_static
    BT = B.T.tocsr()

    n_obs = 0 if observe is None else observe.shape[0]
    n_acc = 0 if observe_acc is None else observe_acc.shape[0]
    observe = None if observe is None else observe.tocsc().tocsr()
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
    active = np.flatnonzero(gap > 0)  # unilateral elements carried as unknowns
    r_act = -kb[active] * gap[active]
    total_iter = 0
    shape = system.rail.shape
    irr_zero = irr.is_zero
    eye4 = np.eye(4)
    tol = 1e-9 * vehicle.wheel_load_n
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
    for k in range(1, n_steps + 1):
        u_lin = lu.solve(f_ext + H @ z)
        q_lin = Kv_inv @ (fv + vehicle.M @ (a0 * q + a2 * qd + a3 * qdd)
                          + vehicle.C @ (a1 * q + a4 * qd + a5 * qdd))
        vals = vals_all[k]
        flat = dofs_all[k].ravel()
        cflat = cols_all[k].ravel()
        Nblk[n_rows, n_cols] = vals.ravel()
        W = Nblk @ GRR[np.ix_(cflat, cflat)] @ Nblk.T
        V = Nblk @ GB[flat]  # (4, nb): rail displacement at the wheels per unit correction
        w_lin = Nblk @ u_lin[flat]
        delta_lin = q_lin[:4] - w_lin
        if offsets is not None:
            delta_lin += offsets[k]
        F, F_prev = 2 * F - F_prev, F  # linear extrapolation as the Newton start
        d_lin = BT @ u_lin
        vel_const = -a1 * d_cur - a4 * dv_cur - a5 * da_cur  # d' = a1 d + vel_const
        A_DW = Dv + W

        for outer in range(10):
            if active.size == 0:  # all unilateral elements closed, no gap: 4 Hertz unknowns
                for _it in range(50):
                    total_iter += 1
                    delta = delta_lin - A_DW @ F
                    k_h = hertz_stiffness(delta, c_h)
                    step = dgesv(eye4 + k_h[:, None] * A_DW, F - hertz_force(delta, c_h))[2]
                    F = F - step
                    if np.max(np.abs(step)) < tol:
                        break
                else:
                    raise RuntimeError(f"Newton did not converge at step {k} (t = {times[k]:.4f} s)")
                d_all = d_lin + V.T @ F
            else:
                Va = V[:, active]
                Sa = S_BB[:, active]
                Saa = Sa[active]
                ka, ca, ga = kb[active], cb[active], gap[active]
                na = active.size
                eye_a = np.eye(na)
                J = np.empty((4 + na, 4 + na))
                for it in range(60):
                    total_iter += 1
                    delta = delta_lin - A_DW @ F + Va @ r_act
                    da = d_lin[active] + Va.T @ F - Saa @ r_act
                    vel = a1 * da + vel_const[active]
                    if it < FREEZE_AFTER:
                        closed = (da > ga) & (ka * (da - ga) + ca * vel > 0)
                    # else: the damper makes the force jump where a gap closes with speed, and
                    # the state can cycle; it is then frozen and Newton finishes the Hertz part.
                    r_target = np.where(closed, -ka * ga, -(ka * da + ca * vel))
                    dr_dd = np.where(closed, 0.0, -(ka + ca * a1))
                    k_h = hertz_stiffness(delta, c_h)
                    res = np.concatenate([F - hertz_force(delta, c_h), r_act - r_target])
                    J[:4, :4] = eye4 + k_h[:, None] * A_DW
                    J[:4, 4:] = -k_h[:, None] * Va
                    J[4:, :4] = -dr_dd[:, None] * Va.T
                    J[4:, 4:] = eye_a + dr_dd[:, None] * Saa
                    step = dgesv(J, res)[2]
                    F = F - step[:4]
                    r_act = r_act - step[4:]
                    if np.max(np.abs(step)) < tol:
                        break
                else:
                    raise RuntimeError(f"Newton did not converge at step {k} (t = {times[k]:.4f} s)")
                d_all = d_lin + V.T @ F - Sa @ r_act
            # elements outside the active set must be closed with zero gap
            vel_all = a1 * d_all + vel_const
            closed_all = (d_all > gap) & (kb * (d_all - gap) + cb * vel_all > 0)
            if closed_all.all() or outer == 9:
                break
            opened = ~closed_all
            opened[active] = False
            if not opened.any():
                break
            newly = np.flatnonzero(opened)
            r_new = -(kb[newly] * d_all[newly] + cb[newly] * vel_all[newly])
            order = np.argsort(np.concatenate([active, newly]))
            active = np.concatenate([active, newly])[order]
            r_act = np.concatenate([r_act, r_new])[order]
        # the new state
        u_new = u_lin + (vals * F[:, None]).ravel() @ GR_T[cflat]
        if active.size:
            u_new -= GB[:, active] @ r_act
        acc_new = a0 * (u_new - u) - a2 * v - a3 * acc
        v += dt * ((1 - gamma) * acc + gamma * acc_new)
        u[:] = u_new
        acc[:] = acc_new
        q_new = q_lin - Kv_inv_w @ F
        qdd_new = a0 * (q_new - q) - a2 * qd - a3 * qdd
        qd = qd + dt * ((1 - gamma) * qdd + gamma * qdd_new)
        q, qdd = q_new, qdd_new
        # unilateral kinematics: d_all is B^T u_new; d', d'' follow from Newmark (linear in u)
        da_new = a0 * (d_all - d_cur) - a2 * dv_cur - a3 * da_cur
        dv_cur = dv_cur + dt * ((1 - gamma) * da_cur + gamma * da_new)
        d_cur, da_cur = d_all, da_new
        # drop elements that are closed again with zero gap (keeps the active set small)
        if active.size:
            d_a, v_a = d_cur[active], dv_cur[active]
            back = (gap[active] == 0) & (d_a > 0) & (kb[active] * d_a + cb[active] * v_a > 0)
            active, r_act = active[~back], r_act[~back]
        record(k, d_cur, dv_cur)
        if progress is not None and (k % 200 == 0 or k == n_steps):
            progress(k, n_steps)

    obs = u_rec @ observe[:, obs_cols].T.toarray() if n_obs else np.empty((n_steps + 1, 0))
    acc_hist = a_rec @ observe_acc[:, acc_cols].T.toarray() if n_acc else np.empty((n_steps + 1, 0))
    return PassbyHistory(times, wx, obs, acc_hist, d_hist, v_hist, F_hist, q_hist, total_iter,
                         _time.perf_counter() - t0)
