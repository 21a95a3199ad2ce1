"""The 2D pass-by's time steps compiled (Numba): the same algorithm as ``newmark.Stepper``, function by function.

A 2D step is a sparse back-substitution (n ~ 1 300), a sparse predictor and a few 4 x 4 and
|open| x |open| solves: some 40 000 flops, on which the interpreted loop spent ~0.5 ms of NumPy
call overhead. Here the step loop runs in one compiled call per block of steps. K_eff is
factorised by SuperLU (minimum degree on A^T + A, no pivoting: K_eff is SPD), whose triangular
factors hold 15 000 entries at the default site, which the two sweeps read once each; the
banded Cholesky factor after reverse Cuthill-McKee holds 18 000, read twice: 32 us against 62
us per solve, both compiled.
``tests/test_passby2d.py`` checks that both loops give the same histories; docs/solvers.md
explains the algorithm. ``CompiledFactor`` holds the factors; the columns of K_eff^-1 at the
rail dofs and the contact elements come from them too.

The state and the histories are arrays that the kernel updates in place, so that the caller can
report progress between blocks.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tz3d.solvers.linear import spd_lu_arrays


@njit(cache=True)
def lu_solve(Lp, Li, Lx, Up, Ui, Ux, perm_r, perm_c, b, work, out):
    """out = A^-1 b from SuperLU's factors Pr A Pc = L U (``linear.spd_lu_arrays``: CSC arrays, rows sorted;
    L with its unit diagonal first in each column, U with its diagonal last)."""
    n = b.size
    for i in range(n):
        work[perm_r[i]] = b[i]
    for j in range(n):  # L y = Pr b, by columns
        yj = work[j]
        for p in range(Lp[j] + 1, Lp[j + 1]):
            work[Li[p]] -= Lx[p] * yj
    for j in range(n - 1, -1, -1):  # U z = y, by columns
        zj = work[j] / Ux[Up[j + 1] - 1]
        work[j] = zj
        for p in range(Up[j], Up[j + 1] - 1):
            work[Ui[p]] -= Ux[p] * zj
    for j in range(n):  # x = Pc z
        out[j] = work[perm_c[j]]


class CompiledFactor:
    """K_eff factorised once by SuperLU (``linear.spd_lu_arrays``): the one factor of a compiled
    pass-by. Its columns (``solve``, a few hundred right-hand sides once) are SuperLU's own
    solves, its steps' solves the compiled sweeps over the same factors (``arrays``, passed to
    ``newmark_steps``): a compiled solver of the columns cost a second kernel to load at every
    start (0.2 s of a 2.5 s ``tz3d run --model 2d``) to save nothing."""

    def __init__(self, A) -> None:
        self._superlu, self.arrays = spd_lu_arrays(A)

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._superlu.solve(np.asarray(b, dtype=np.float64))


@njit(cache=True)
def predict(u, v, acc, a0, a1, a2, a3, a4, a5, M_data, M_indices, M_indptr, C_data, C_indices, C_indptr, f_ext,
            g, lu, zm, zc, rhs, work, u_lin):
    """Stepper.predict: K_eff u_lin = f_ext + g + M (a0 u + a2 v + a3 a) + C (a1 u + a4 v + a5 a)
    (a0, a2, a3 weighted on the mass, g the generalised-alpha history load: NewmarkConstants.am)."""
    n = f_ext.size
    for i in range(n):
        zm[i] = a0 * u[i] + a2 * v[i] + a3 * acc[i]
        zc[i] = a1 * u[i] + a4 * v[i] + a5 * acc[i]
    for i in range(n):
        s = f_ext[i] + g[i]
        for p in range(M_indptr[i], M_indptr[i + 1]):
            s += M_data[p] * zm[M_indices[p]]
        for p in range(C_indptr[i], C_indptr[i + 1]):
            s += C_data[p] * zc[C_indices[p]]
        rhs[i] = s
    Lp, Li, Lx, Up, Ui, Ux, perm_r, perm_c = lu
    lu_solve(Lp, Li, Lx, Up, Ui, Ux, perm_r, perm_c, rhs, work, u_lin)


@njit(cache=True)
def wheels(vals, dofs, cols, GRR, GBR_T, u_lin, q_lin, offset, W, V, delta_lin):
    """Stepper.wheels: the rail under the wheels per unit wheel force (W) and per unit
    correction (V), and the linear state's wheel-rail penetration."""
    nb = V.shape[1]
    for a in range(4):
        for b in range(4):
            s = 0.0
            for j in range(4):
                for m in range(4):
                    s += vals[a, j] * GRR[cols[a, j], cols[b, m]] * vals[b, m]
            W[a, b] = s
        for e in range(nb):
            s = 0.0
            for j in range(4):
                s += vals[a, j] * GBR_T[cols[a, j], e]
            V[a, e] = s
        w = 0.0
        for j in range(4):
            w += vals[a, j] * u_lin[dofs[a, j]]
        delta_lin[a] = q_lin[a] - w + offset[a]


@njit(cache=True)
def condense_open(active, held, V, S_all, kb, cbd, gap, a1, d_lin, vel_const, delta_lin, A_DW):
    """Stepper.condense_open: the open (and held) elements' corrections r = r0 + R1 F
    eliminated; ``held`` over every element; returns (dl, A_eff, r0, R1)."""
    na = active.size
    if na == 0:
        return delta_lin.copy(), A_DW.copy(), np.zeros(0), np.zeros((0, 4))
    Va = np.empty((4, na))
    Mx = np.empty((na, na))
    rhs_r = np.empty((na, 5))
    for i in range(na):
        ei = active[i]
        for a in range(4):
            Va[a, i] = V[a, ei]
        if held[ei]:  # held at its gap: (S r)_i = d_lin_i - gap_i + (V^T F)_i
            for j in range(na):
                Mx[i, j] = S_all[ei, active[j]]
            rhs_r[i, 0] = d_lin[ei] - gap[ei]
            for a in range(4):
                rhs_r[i, 1 + a] = V[a, ei]
            continue
        Dg = -(kb[ei] + cbd[ei] * a1)
        for j in range(na):
            Mx[i, j] = Dg * S_all[ei, active[j]]
        Mx[i, i] += 1.0
        rhs_r[i, 0] = Dg * d_lin[ei] + kb[ei] * gap[ei] - cbd[ei] * vel_const[ei]
        for a in range(4):
            rhs_r[i, 1 + a] = Dg * V[a, ei]
    sol = np.linalg.solve(Mx, rhs_r)
    r0 = sol[:, 0].copy()
    R1 = sol[:, 1:].copy()
    return delta_lin + Va @ r0, A_DW - Va @ R1, r0, R1


@njit(cache=True)
def wheel_newton(dl, A_eff, F, c_h, k_lin, tol2, counters):
    """Stepper.wheel_newton (and contact_law): Newton on the four wheel forces, F updated in
    place; False if it did not converge."""
    eye4 = np.eye(4)
    for _it in range(50):
        counters[0] += 1
        delta = np.maximum(dl - A_eff @ F, 0.0)
        slope = np.empty(4)
        force = np.empty(4)
        for a in range(4):
            if k_lin > 0.0:
                slope[a] = k_lin if delta[a] > 0.0 else 0.0
                force[a] = k_lin * delta[a]
            else:
                root = np.sqrt(delta[a])
                slope[a] = 1.5 * c_h * root
                force[a] = c_h * delta[a] * root
        step = np.linalg.solve(eye4 + slope.reshape(4, 1) * A_eff, F - force)
        F -= step
        if step @ step < tol2:
            return True
    return False


@njit(cache=True)
def sweep(open_, F, V, S_all, kb, cbd, gap, a1, c_h, k_lin, tol2, max_sweeps, d_lin, vel_const, delta_lin, A_DW,
          d_all, closed, counters):
    """Stepper.sweep: the contact state swept until it agrees with the displacements it gives,
    elements that cycle held at their gap after ``max_sweeps``; F, ``open_`` (open or held)
    and d_all updated in place; returns (converged, active, r_act)."""
    nb = kb.size
    active = np.flatnonzero(open_)
    held = np.zeros(nb, dtype=np.bool_)
    push = np.zeros(nb)
    r_act = np.zeros(0)
    for outer in range(2 * max_sweeps):
        na = active.size
        dl, A_eff, r0, R1 = condense_open(active, held, V, S_all, kb, cbd, gap, a1, d_lin, vel_const, delta_lin,
                                          A_DW)
        if not wheel_newton(dl, A_eff, F, c_h, k_lin, tol2, counters):
            return False, active, r_act
        if na:
            r_act = r0 + R1 @ F
        for e in range(nb):
            push[e] = 0.0
        state_ok = True
        for e in range(nb):  # contact_closed
            s = d_lin[e]
            for a in range(4):
                s += V[a, e] * F[a]
            for i in range(na):
                s -= S_all[e, active[i]] * r_act[i]
            d_all[e] = s
            vel = a1 * s + vel_const[e]
            closed[e] = (s > gap[e]) and (kb[e] * (s - gap[e]) + cbd[e] * vel > 0.0)
            if not held[e] and closed[e] == open_[e]:
                state_ok = False
        for i in range(na):  # a held element carries c d' + r: compressive, or it opens
            ei = active[i]
            push[ei] = cbd[ei] * (a1 * d_all[ei] + vel_const[ei]) + r_act[i]
            if held[ei] and push[ei] < 0.0:
                state_ok = False
        if state_ok:
            break
        if outer == 2 * max_sweeps - 1:
            counters[1] += 1  # kept as it is, and counted (see newmark.Stepper.sweep)
            break
        if outer == max_sweeps - 1:  # the state cycles: hold the disagreeing elements at their gap
            for e in range(nb):
                if not held[e] and closed[e] == open_[e]:
                    held[e] = True
        for e in range(nb):
            if held[e] and push[e] < 0.0:
                held[e] = False
            open_[e] = (not closed[e]) or held[e]
        active = np.flatnonzero(open_)
    for e in range(nb):
        if held[e]:
            counters[2] += 1  # a step with an element held at its gap
            break
    return True, active, r_act


@njit(cache=True)
def advance(u, v, acc, u_lin, u_new, vals, cols, F, GR_T, active, r_act, G_T, q, qd, qdd, q_lin, Kv_inv_w,
            d_all, d_cur, dv_cur, da_cur, a0, a2, a3, dt, gamma):
    """Stepper.advance: the track's u, v, a, the vehicle and the unilateral elements' d, d', d''."""
    n = u.size
    u_new[:] = u_lin
    for a in range(4):
        for j in range(4):
            c = vals[a, j] * F[a]
            row = cols[a, j]
            for i in range(n):
                u_new[i] += c * GR_T[row, i]
    for i in range(active.size):
        c = r_act[i]
        e = active[i]
        for j in range(n):
            u_new[j] -= c * G_T[e, j]
    for i in range(n):
        acc_new = a0 * (u_new[i] - u[i]) - a2 * v[i] - a3 * acc[i]
        v[i] += dt * ((1.0 - gamma) * acc[i] + gamma * acc_new)
        u[i] = u_new[i]
        acc[i] = acc_new
    q_new = q_lin - Kv_inv_w @ F
    qdd_new = a0 * (q_new - q) - a2 * qd - a3 * qdd
    qd[:] = qd + dt * ((1.0 - gamma) * qdd + gamma * qdd_new)
    q[:] = q_new
    qdd[:] = qdd_new
    for e in range(d_all.size):
        da_new = a0 * (d_all[e] - d_cur[e]) - a2 * dv_cur[e] - a3 * da_cur[e]
        dv_cur[e] += dt * ((1.0 - gamma) * da_cur[e] + gamma * da_new)
        d_cur[e] = d_all[e]
        da_cur[e] = da_new


@njit(cache=True)
def newmark_steps(k0, k1, z, q, qd, qdd, F, F_prev, d_cur, dv_cur, da_cur, open_, counters,
                  Lp, Li, Lx, Up, Ui, Ux, perm_r, perm_c, M_data, M_indices, M_indptr, C_data, C_indices, C_indptr, f_ext,
                  GR_T, GRR, GBR_T, S_all, G_T, kb, cbd, gap, top, bot,
                  Dv, Hv, qv_const, Kv_inv_w, c_h, k_lin,
                  vals_all, dofs_all, cols_all, offsets,
                  a0, a1, a2, a3, a4, a5, dt, gamma, tol2, max_sweeps,
                  obs_cols, acc_cols, u_rec, a_rec, d_hist, v_hist, F_hist, q_hist,
                  m0, m2, m3, kappa, rho_f, g, gv, Kv_inv, Mv):
    """Steps k0..k1-1 of ``newmark.Stepper`` (each step k + 1 from the state of step k), through
    the same four functions: predict, wheels, sweep (condense_open, wheel_newton), advance.

    M and C are CSR arrays. State (updated): z = [u; v; a] of the track, q, qd, qdd of the vehicle, the wheel forces F
    and the previous step's F_prev, the unilateral elements' d, d', d'' and their open set
    ``open_`` (bool); ``counters[0]`` counts Newton iterations, ``counters[1]`` the steps whose
    contact state did not settle within 2 ``max_sweeps``, ``counters[2]`` those with an element
    held at its gap. Generalised-alpha: m0, m2, m3
    are a0, a2, a3 weighted on the mass for the predictor, and the history loads g (track) and
    gv (vehicle) follow Stepper.history_load (kappa = rho_f = 0: Newmark, g stays 0). Returns
    0, or the step at which Newton did not converge.
    """
    n = f_ext.size
    nb = kb.size
    u = z[:n]
    v = z[n:2 * n]
    acc = z[2 * n:]
    lu = (Lp, Li, Lx, Up, Ui, Ux, perm_r, perm_c)
    rhs = np.empty(n)
    zm = np.empty(n)
    zc = np.empty(n)
    u_lin = np.empty(n)
    work = np.empty(n)
    u_new = np.empty(n)
    qz = np.empty(24)
    q_lin = np.empty(8)
    W = np.empty((4, 4))
    V = np.empty((4, nb))
    delta_lin = np.empty(4)
    d_lin = np.empty(nb)
    vel_const = np.empty(nb)
    d_all = np.empty(nb)
    closed = np.zeros(nb, dtype=np.bool_)
    history = kappa != 0.0 or rho_f != 0.0
    for k in range(k0 + 1, k1 + 1):
        predict(u, v, acc, m0, a1, m2, m3, a4, a5, M_data, M_indices, M_indptr, C_data, C_indices, C_indptr, f_ext,
                g, lu, zm, zc, rhs, work, u_lin)
        qz[:8] = q
        qz[8:16] = qd
        qz[16:] = qdd
        q_lin[:] = qv_const + Hv @ qz
        if history:
            q_lin += Kv_inv @ gv
        wheels(vals_all[k], dofs_all[k], cols_all[k], GRR, GBR_T, u_lin, q_lin, offsets[k], W, V, delta_lin)
        for a in range(4):
            f = F[a]
            F[a] = 2.0 * f - F_prev[a]  # linear extrapolation as the Newton start
            F_prev[a] = f
        for e in range(nb):
            d_lin[e] = u_lin[top[e]] - (u_lin[bot[e]] if bot[e] >= 0 else 0.0)
            vel_const[e] = -a1 * d_cur[e] - a4 * dv_cur[e] - a5 * da_cur[e]
        ok, active, r_act = sweep(open_, F, V, S_all, kb, cbd, gap, a1, c_h, k_lin, tol2, max_sweeps, d_lin,
                                  vel_const, delta_lin, Dv + W, d_all, closed, counters)
        if not ok:
            return k
        advance(u, v, acc, u_lin, u_new, vals_all[k], cols_all[k], F, GR_T, active, r_act, G_T, q, qd, qdd, q_lin,
                Kv_inv_w, d_all, d_cur, dv_cur, da_cur, a0, a2, a3, dt, gamma)
        if history:  # Stepper.history_load
            for i in range(n):
                s = 0.0
                for p in range(M_indptr[i], M_indptr[i + 1]):
                    s += M_data[p] * acc[M_indices[p]]
                rhs[i] = s
            for i in range(n):
                g[i] = kappa * rhs[i] - rho_f * g[i]
            gv[:] = kappa * (Mv @ qdd) - rho_f * gv
        for i in range(obs_cols.size):
            u_rec[k, i] = u[obs_cols[i]]
        for i in range(acc_cols.size):
            a_rec[k, i] = acc[acc_cols[i]]
        d_hist[k] = d_cur
        v_hist[k] = dv_cur
        F_hist[k] = F
        q_hist[k] = q
    return 0
