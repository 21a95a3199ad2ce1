"""The 3D pass-by's stress tracking in one compiled pass on every core (Numba).

Per step the tracker needs sigma = S u - sigma_0 at every geomaterial element, its p and q
(compression positive, q = sqrt(3/2 s:s)) and their running maxima. As NumPy expressions
(``fe3d.stress.voigt_p_q``) that is a sparse product on one core and half a dozen temporaries
of the (n_elements, 6) stresses: 6.1 ms per step on the default mesh (35 064 elements, 5.0 M
entries in S), 3.2 ms here. The same numbers up to the order of the sums
(``tests/test_fe3d.py``).

The Newmark update of a 3D step (``newmark_advance``): the new displacement, the rail columns
of the four wheels added, and the new velocity and acceleration in one pass over the track's
state instead of a gather of 16 rows and half a dozen vector expressions.

Measured and not kept: M x + C y in one parallel pass over their union pattern took 9.0 ms
against SciPy's 9.4 ms for the two products (memory-bound; docs/solvers.md).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import njit, prange


@njit(inline="always")
def _row(indptr, indices, data, u, row):  # pragma: no cover - compiled
    acc = 0.0
    for k in range(indptr[row], indptr[row + 1]):
        acc += data[k] * u[indices[k]]
    return acc


@njit(parallel=True, cache=True)
def _stress_maxima(indptr, indices, data, u, s0, p_am, q_am):  # pragma: no cover - compiled
    for e in prange(p_am.size):
        r = 6 * e
        xx = _row(indptr, indices, data, u, r) - s0[e, 0]
        yy = _row(indptr, indices, data, u, r + 1) - s0[e, 1]
        zz = _row(indptr, indices, data, u, r + 2) - s0[e, 2]
        xy = _row(indptr, indices, data, u, r + 3) - s0[e, 3]
        yz = _row(indptr, indices, data, u, r + 4) - s0[e, 4]
        zx = _row(indptr, indices, data, u, r + 5) - s0[e, 5]
        mean = (xx + yy + zz) / 3.0
        dev = (xx - mean) ** 2 + (yy - mean) ** 2 + (zz - mean) ** 2 + 2.0 * (xy**2 + yz**2 + zx**2)
        p = -mean
        q = np.sqrt(1.5 * dev)
        if p > p_am[e]:
            p_am[e] = p
        if q > q_am[e]:
            q_am[e] = q


TILE = 2048  # entries of the state per inner pass: each row is then read in runs of 16 KB


@njit(parallel=True, cache=True)
def _advance(u, v, acc, u_lin, rows_a, which_a, coef_a, rows_b, which_b, coef_b, a0, a2, a3, dt,
             gamma):  # pragma: no cover - compiled
    n = u.size
    for t in prange((n + TILE - 1) // TILE):
        lo = t * TILE
        hi = min(lo + TILE, n)
        s = np.empty(hi - lo)
        for i in range(lo, hi):
            s[i - lo] = u_lin[i]
        for j in range(which_a.size):  # row by row within the tile: streams the prefetchers follow
            c, r = coef_a[j], which_a[j]
            for i in range(lo, hi):
                s[i - lo] += c * rows_a[r, i]
        for j in range(which_b.size):
            c, r = coef_b[j], which_b[j]
            for i in range(lo, hi):
                s[i - lo] += c * rows_b[r, i]
        for i in range(lo, hi):
            a_new = a0 * (s[i - lo] - u[i]) - a2 * v[i] - a3 * acc[i]
            v[i] += dt * ((1.0 - gamma) * acc[i] + gamma * a_new)
            u[i] = s[i - lo]
            acc[i] = a_new


def newmark_advance(u: np.ndarray, v: np.ndarray, acc: np.ndarray, u_lin: np.ndarray,
                    rail: tuple[np.ndarray, np.ndarray, np.ndarray], contact: tuple[np.ndarray, np.ndarray, np.ndarray],
                    *, a0: float, a2: float, a3: float, dt: float, gamma: float) -> None:
    """In place: u_new = u_lin + sum over the two (rows, which, coef) sets (the wheels' rail
    columns, the open elements' prefetched columns) of sum_j coef_j rows[which_j];
    a = a0 (u_new - u) - a2 v - a3 a; v += dt ((1 - gamma) a_old + gamma a); u = u_new."""
    (ra, wa, ca), (rb, wb, cb) = [(rows, np.ascontiguousarray(which, dtype=np.int64), np.ascontiguousarray(coef, dtype=float))
                                  for rows, which, coef in (rail, contact)]
    _advance(u, v, acc, u_lin, ra, wa, ca, rb, wb, cb, a0, a2, a3, dt, gamma)


@njit(parallel=True, cache=True)
def _predictor_vectors(u, v, acc, a0, a1, a2, a3, a4, a5, c_m, c_d, x, yd, y):  # pragma: no cover - compiled
    for i in prange(u.size):
        yi = a1 * u[i] + a4 * v[i] + a5 * acc[i]
        x[i] = a0 * u[i] + a2 * v[i] + a3 * acc[i] + c_m * yi
        yd[i] = c_d * yi
        y[i] = yi


def predictor_vectors(u: np.ndarray, v: np.ndarray, acc: np.ndarray, a: tuple[float, ...], c_m: float,
                      c_d: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Newmark's predictor vectors in one pass: y = a1 u + a4 v + a5 a, x = a0 u + a2 v + a3 a + c_m y
    and c_d y (``newmark._integrate``, the split Rayleigh damping)."""
    x, yd, y = np.empty_like(u), np.empty_like(u), np.empty_like(u)
    _predictor_vectors(u, v, acc, *a, c_m, c_d, x, yd, y)
    return x, yd, y


class StressMaxima:
    """Running maxima of p and q of ``(S @ u).reshape(-1, 6) - s0`` (``fe3d.stress.voigt_p_q``),
    updated in place in ``p_am`` and ``q_am``."""

    def __init__(self, S: sp.csr_matrix, s0: np.ndarray) -> None:
        S = sp.csr_matrix(S)
        S.sort_indices()
        self.indptr = S.indptr.astype(np.int64)
        self.indices = S.indices
        self.data = S.data
        self.s0 = np.ascontiguousarray(s0, dtype=float)

    def update(self, u: np.ndarray, p_am: np.ndarray, q_am: np.ndarray) -> None:
        _stress_maxima(self.indptr, self.indices, self.data, np.ascontiguousarray(u, dtype=float), self.s0,
                       p_am, q_am)
