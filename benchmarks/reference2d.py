"""A straightforward Python 2D pass-by: the yardstick of the start-up benchmark (issue 13, item 7).

What a careful engineer writes in an afternoon, with nothing of tz3d: Hermite rail beams on
rail pads, sleeper and ballast masses on springs and dampers (the default site's ballasted
values, no shear coupling), four wheels of the site's vehicle with Hertz contact, Newmark
average acceleration at dt = 0.1 ms, the effective matrix factorised once by SciPy's sparse
LU, and per step a Newton iteration on the four contact forces (the rail's response to each
contact force from one back-substitution each). ``python benchmarks/reference2d.py`` prints
the wall time of the time loop and the travel.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

G = 9.81


def hermite(xi: float, h: float) -> np.ndarray:
    """Displacement shape functions of a beam element at xi in [0, 1]."""
    return np.array([1 - 3 * xi**2 + 2 * xi**3, h * (xi - 2 * xi**2 + xi**3), 3 * xi**2 - 2 * xi**3,
                     h * (-xi**2 + xi**3)])


def reference_passby(travel_m: float = 30.0, dt: float = 1e-4) -> dict:
    spacing, per_bay = 0.6, 4
    EI, m_r = 6.4e6, 60.0
    k_rp, c_rp, m_s, k_b, c_b, m_b, k_sb, c_sb = 110e6, 15e3, 150.0, 160e6, 30e3, 300.0, 40e6, 160e3
    v, axle, m_w, c_h = 60 / 3.6, 31500.0, 1341.0, 1.07e11
    wheels = np.array([0.0, 1.78, 1.78 + 1.74, 2 * 1.78 + 1.74])  # behind the leading wheel [m]
    lead = 3.0
    length = travel_m + wheels[-1] + 2 * lead
    n_sl = int(np.ceil(length / spacing)) + 1
    h = spacing / per_bay
    n_el = (n_sl - 1) * per_bay
    n_rail = 2 * (n_el + 1)
    n = n_rail + 2 * n_sl  # rail dofs, then sleeper and ballast masses
    K = sp.lil_matrix((n, n))
    M = sp.lil_matrix((n, n))
    C = sp.lil_matrix((n, n))
    ke = EI / h**3 * np.array([[12, 6 * h, -12, 6 * h], [6 * h, 4 * h * h, -6 * h, 2 * h * h],
                               [-12, -6 * h, 12, -6 * h], [6 * h, 2 * h * h, -6 * h, 4 * h * h]])
    me = m_r * h / 420 * np.array([[156, 22 * h, 54, -13 * h], [22 * h, 4 * h * h, 13 * h, -3 * h * h],
                                   [54, 13 * h, 156, -22 * h], [-13 * h, -3 * h * h, -22 * h, 4 * h * h]])
    for e in range(n_el):
        d = slice(2 * e, 2 * e + 4)
        K[d, d] += ke
        M[d, d] += me

    def spring(a: int, b: int | None, k: float, c: float) -> None:
        for mat, val in ((K, k), (C, c)):
            mat[a, a] += val
            if b is not None:
                mat[b, b] += val
                mat[a, b] -= val
                mat[b, a] -= val

    for s in range(n_sl):
        rail, sl, bal = 2 * s * per_bay, n_rail + s, n_rail + n_sl + s
        M[sl, sl] += m_s
        M[bal, bal] += m_b
        spring(rail, sl, k_rp, c_rp)
        spring(sl, bal, k_b, c_b)
        spring(bal, None, k_sb, c_sb)
    free = np.setdiff1d(np.arange(n), [0, n_rail - 2])  # rail ends held
    K, M, C = (A.tocsr()[free][:, free].tocsc() for A in (K, M, C))
    a0, a1 = 4 / dt**2, 2 / dt
    lu = splu((K + a0 * M + a1 * C).tocsc())
    nf = free.size
    rail_of_free = {int(d): i for i, d in enumerate(free) if d < n_rail}

    def contact_vector(x: float) -> tuple[np.ndarray, np.ndarray]:
        e = min(int(x / h), n_el - 1)
        dofs = [rail_of_free.get(2 * e + j, -1) for j in range(4)]
        N = hermite(x / h - e, h)
        keep = [j for j in range(4) if dofs[j] >= 0]
        return np.array([dofs[j] for j in keep]), N[keep]

    P = axle / 2 * G  # static wheel load (half model, bogie and car body carried by the wheels)
    u, vel, acc = np.zeros(nf), np.zeros(nf), np.zeros(nf)
    x_lead0 = lead + wheels[-1]
    ext = np.zeros(nf)  # start in static equilibrium under the wheel loads
    for dj, Nj in (contact_vector(xi) for xi in x_lead0 - wheels):
        ext[dj] -= Nj * P
    u = splu(K).solve(ext)
    zw = np.array([Nj @ u[dj] for dj, Nj in (contact_vector(xi) for xi in x_lead0 - wheels)]) - (P / c_h) ** (2 / 3)
    vw, aw = np.zeros(4), np.zeros(4)
    steps = int(round(travel_m / v / dt))
    f = np.full(4, P)
    peak = 0.0
    t0 = time.perf_counter()
    for k in range(1, steps + 1):
        x = x_lead0 + v * k * dt - wheels
        rhs = M @ (a0 * u + 4 / dt * vel + acc) + C @ (a1 * u + vel)
        u0 = lu.solve(rhs)
        cols = [contact_vector(xi) for xi in x]
        Gm = np.empty((4, 4))
        for j, (dj, Nj) in enumerate(cols):
            e = np.zeros(nf)
            e[dj] = -Nj  # a contact force pushes the rail down (z positive up)
            g = lu.solve(e)
            for i, (di, Ni) in enumerate(cols):
                Gm[i, j] = Ni @ g[di]
        w0 = np.array([Ni @ u0[di] for di, Ni in cols])
        zw_pred = zw + dt * vw + dt * dt / 4 * aw  # wheel: m_w a = -P + f (z up)
        comp = dt * dt / 4 / m_w
        for _ in range(30):  # Newton on the four contact forces
            zwk = zw_pred + comp * (f - P)
            delta = (np.array(w0) + Gm @ f) - zwk  # rail above wheel = penetration
            pen = np.maximum(delta, 0.0)
            F = c_h * pen**1.5 - f
            dF = np.diag(1.5 * c_h * np.sqrt(pen)) @ (Gm - comp * np.eye(4)) - np.eye(4)
            df = np.linalg.solve(dF, -F)
            f = np.maximum(f + df, 0.0)
            if np.max(np.abs(df)) < 1e-6 * P:
                break
        aw_new = (f - P) / m_w
        vw, aw = vw + dt / 2 * (aw + aw_new), aw_new
        zw = zw_pred + dt * dt / 4 * aw
        ext = np.zeros(nf)
        for (dj, Nj), fj in zip(cols, f, strict=True):
            ext[dj] -= Nj * fj
        u_new = u0 + lu.solve(ext)
        acc_new = a0 * (u_new - u) - 4 / dt * vel - acc
        vel = vel + dt / 2 * (acc + acc_new)
        u, acc = u_new, acc_new
        peak = max(peak, float(f.max()))
    return {"wall_time_s": time.perf_counter() - t0, "travel_m": travel_m, "steps": steps, "dofs": nf,
            "peak_wheel_force_n": peak}


if __name__ == "__main__":
    print(json.dumps(reference_passby(*(float(a) for a in sys.argv[1:]))))
