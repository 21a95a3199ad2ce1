"""The 3D pass-by's stress tracking in one compiled pass on every core (Numba).

Per step the tracker needs sigma(u) - sigma_0 at every geomaterial element, its p and q
(compression positive, q = sqrt(3/2 s:s)) and their running maxima. As NumPy expressions
(``fe3d.stress.voigt_p_q``) over a sparse stress operator S that was a product on one core and
half a dozen temporaries of the (n_elements, 6) stresses: 6.1 ms per step on the default mesh
(35 064 elements, 5.0 M entries in S); compiled over S's rows 3.2-4.5 ms, memory-bound; from
each element's 24 dofs and 24 shape-function gradients (what S was made of; 13 MB a step
against 60 MB) 0.94 ms. The same
numbers up to the order of the sums (``tests/test_fe3d.py``).

The predictor's M x (``NodalMass``): the solids' mass is M_scalar (x) I3, so x goes into a
(node, component) array and M_scalar (a third of M's entries, 1.07 M at the default mesh) is
read once for all three components: 1.3 ms against SciPy's 3.4 ms for M x in the same run (a
parallel product over M's rows: 2.4 against SciPy's 2.9 ms in another), the rail's few
entries added by SciPy. Reading M_scalar with
each entry's three dofs looked up instead took as long as SciPy (4.6 against 4.4 ms).

The Newmark update of a 3D step (``newmark_advance``): the new displacement, the rail columns
of the four wheels added, and the new velocity and acceleration in one pass over the track's
state instead of a gather of 16 rows and half a dozen vector expressions.

A harmonic sweep's matrix A(w) = K + i w C - w^2 M on one pattern (``dynamic_data``): one
pass over the three value arrays into a buffer the sweep keeps, 0.19 s a frequency at 134 000
dofs as NumPy expressions (a fresh 70 MB array each time, half a dozen passes).

A sparse matrix times a block of dense columns (``csr_times_dense``, the reduced-order model's
projections V^T A V): the same sum as SciPy's, over the rows on every core.

An assembly's restriction to the free dofs (``add_kept``, fe3d/assemble.py's ``FreeRestriction``):
the solid's entries and the coupling triplets each go to their place on the free matrix's
pattern, found once per pattern, in one pass (0.7 s an assembly at 134 000 dofs as SciPy's
embedding, sum and double slicing).

Measured and not kept: M x + C y in one parallel pass over their union pattern took 9.0 ms
against SciPy's 9.4 ms for the two products (memory-bound; docs/solvers.md).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import njit, prange


@njit(parallel=True, cache=True)
def _stress_maxima(dofs, grads, lam, mu, u, s0, s_ini, p_am, q_am, q_max):  # pragma: no cover - compiled
    for e in prange(p_am.size):
        # grad u at the centre, h_ij = sum_k u_(k,i) d(phi_k)/dx_j, in scalars (no array per element)
        h00 = h01 = h02 = h10 = h11 = h12 = h20 = h21 = h22 = 0.0
        for k in range(dofs.shape[1]):
            g0, g1, g2 = grads[e, k, 0], grads[e, k, 1], grads[e, k, 2]
            d = dofs[e, k, 0]
            if d >= 0:
                h00 += u[d] * g0
                h01 += u[d] * g1
                h02 += u[d] * g2
            d = dofs[e, k, 1]
            if d >= 0:
                h10 += u[d] * g0
                h11 += u[d] * g1
                h12 += u[d] * g2
            d = dofs[e, k, 2]
            if d >= 0:
                h20 += u[d] * g0
                h21 += u[d] * g1
                h22 += u[d] * g2
        tr = h00 + h11 + h22
        m2 = 2.0 * mu[e]
        xx = lam[e] * tr + m2 * h00 - s0[e, 0]
        yy = lam[e] * tr + m2 * h11 - s0[e, 1]
        zz = lam[e] * tr + m2 * h22 - s0[e, 2]
        xy = mu[e] * (h01 + h10) - s0[e, 3]
        yz = mu[e] * (h12 + h21) - s0[e, 4]
        zx = mu[e] * (h20 + h02) - s0[e, 5]
        mean = (xx + yy + zz) / 3.0
        dev = (xx - mean) ** 2 + (yy - mean) ** 2 + (zz - mean) ** 2 + 2.0 * (xy**2 + yz**2 + zx**2)
        p = -mean
        q = np.sqrt(1.5 * dev)
        if p > p_am[e]:
            p_am[e] = p
        if q > q_am[e]:
            q_am[e] = q
        # the combined state: the initial stresses plus the increment (q is not additive)
        xx += s_ini[e, 0]
        yy += s_ini[e, 1]
        zz += s_ini[e, 2]
        xy += s_ini[e, 3]
        yz += s_ini[e, 4]
        zx += s_ini[e, 5]
        mean = (xx + yy + zz) / 3.0
        dev = (xx - mean) ** 2 + (yy - mean) ** 2 + (zz - mean) ** 2 + 2.0 * (xy**2 + yz**2 + zx**2)
        q = np.sqrt(1.5 * dev)
        if q > q_max[e]:
            q_max[e] = q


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
    and c_d y (``newmark.Stepper.predict``, the split Rayleigh damping)."""
    x, yd, y = np.empty_like(u), np.empty_like(u), np.empty_like(u)
    _predictor_vectors(u, v, acc, *a, c_m, c_d, x, yd, y)
    return x, yd, y


class StressMaxima:
    """Running maxima of p and q of the centre stresses less ``s0`` (``fe3d.stress.voigt_p_q``),
    updated in place in ``p_am`` and ``q_am``, and of q of that increment plus the initial
    stresses ``s_ini`` (the combined state), in ``q_max``; from each element's dofs, shape-function
    gradients and Lame parameters (``fe3d.stress.centre_kinematics``): 35 064 elements read
    13 MB a step, against the 60 MB of a stress operator's 5.0 M entries."""

    def __init__(self, dofs: np.ndarray, grads: np.ndarray, lam: np.ndarray, mu: np.ndarray, s0: np.ndarray,
                 s_ini: np.ndarray) -> None:
        self.dofs = np.ascontiguousarray(dofs, dtype=np.int32)
        self.grads = np.ascontiguousarray(grads, dtype=float)
        self.lam = np.ascontiguousarray(lam, dtype=float)
        self.mu = np.ascontiguousarray(mu, dtype=float)
        self.s0 = np.ascontiguousarray(s0, dtype=float)
        self.s_ini = np.ascontiguousarray(s_ini, dtype=float)

    def update(self, u: np.ndarray, p_am: np.ndarray, q_am: np.ndarray, q_max: np.ndarray) -> None:
        _stress_maxima(self.dofs, self.grads, self.lam, self.mu, np.ascontiguousarray(u, dtype=float), self.s0,
                       self.s_ini, p_am, q_am, q_max)



@njit(parallel=True, cache=True)
def _nodal_mass(indptr, indices, data, node_dofs, x, X, y):  # pragma: no cover - compiled
    n = node_dofs.shape[0]
    for i in prange(n):  # x by node and component (0 where constrained)
        for c in range(3):
            d = node_dofs[i, c]
            X[i, c] = x[d] if d >= 0 else 0.0
    for i in prange(n):
        a0 = a1 = a2 = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            j, m = indices[k], data[k]
            a0 += m * X[j, 0]
            a1 += m * X[j, 1]
            a2 += m * X[j, 2]
        for c, a in ((0, a0), (1, a1), (2, a2)):
            d = node_dofs[i, c]
            if d >= 0:
                y[d] += a


def expanded_scalar_mass(scalar: sp.csr_matrix, node_dofs: np.ndarray, n: int) -> sp.csr_matrix:
    """The solids' mass over the free dofs from their scalar node mass: P^T (M_scalar (x) I3) P."""
    flat = np.asarray(node_dofs).ravel()  # node-major: 3 node + component
    where = np.flatnonzero(flat >= 0)
    P = sp.csr_matrix((np.ones(where.size), (where, flat[where])), shape=(flat.size, n))
    return (P.T @ sp.kron(scalar, sp.identity(3), format="csr") @ P).tocsr()


class NodalMass:
    """M x with the solids' mass as one scalar matrix over node pairs (each of x, y, z sees the
    same mass, M_solid = M_scalar (x) I3) plus ``rest``, the sparse remainder of M (the rail's),
    by SciPy over its few rows. Each free dof belongs to one node and component, so the parallel
    rows never write the same entry."""

    def __init__(self, scalar: sp.csr_matrix, node_dofs: np.ndarray, rest: sp.csr_matrix) -> None:
        scalar = sp.csr_matrix(scalar)
        scalar.sort_indices()
        self.indptr = scalar.indptr.astype(np.int64)
        self.indices = scalar.indices.astype(np.int32)
        self.data = np.ascontiguousarray(scalar.data, dtype=float)
        self.node_dofs = np.ascontiguousarray(node_dofs, dtype=np.int64)
        self.rest = sp.csr_matrix(rest)
        self._rest_rows = np.flatnonzero(np.diff(self.rest.indptr))
        self._rest_of_rows = self.rest[self._rest_rows]
        self._X = np.zeros((self.node_dofs.shape[0], 3))

    def product(self, x: np.ndarray) -> np.ndarray:
        y = np.zeros(self.rest.shape[0])
        y[self._rest_rows] = self._rest_of_rows @ x
        _nodal_mass(self.indptr, self.indices, self.data, self.node_dofs, np.ascontiguousarray(x, dtype=float),
                    self._X, y)
        return y


@njit(parallel=True, cache=True)
def _csr_dense(indptr, indices, data, X, Y):  # pragma: no cover - compiled
    for i in prange(Y.shape[0]):
        for k in range(indptr[i], indptr[i + 1]):
            j, a = indices[k], data[k]
            for c in range(X.shape[1]):
                Y[i, c] += a * X[j, c]


def csr_times_dense(A: sp.spmatrix, X: np.ndarray) -> np.ndarray:
    """A X for a sparse A and a dense block X (n x k), over A's rows in parallel (SciPy's
    product of a sparse matrix and several vectors runs on one core)."""
    A = sp.csr_matrix(A)
    Y = np.zeros((A.shape[0], X.shape[1]))
    _csr_dense(A.indptr, A.indices, np.ascontiguousarray(A.data, dtype=float), np.ascontiguousarray(X, dtype=float), Y)
    return Y


@njit(parallel=True, cache=True)
def _dynamic_data(Kd, Cd, Md, w, out):  # pragma: no cover - compiled
    w2 = w * w
    for k in prange(out.size):
        out[k] = Kd[k] - w2 * Md[k] + 1j * (w * Cd[k])


def dynamic_data(Kd: np.ndarray, Cd: np.ndarray, Md: np.ndarray, w: float, out: np.ndarray) -> np.ndarray:
    """K + i w C - w^2 M entry by entry into ``out`` (complex): the values of three matrices on
    one pattern (K real, or complex with hysteretic damping)."""
    _dynamic_data(Kd, Cd, Md, w, out)
    return out


@njit(parallel=True, cache=True)
def _places_in(indptr, indices, sub_indptr, sub_indices, out):  # pragma: no cover - compiled
    for i in prange(sub_indptr.size - 1):
        k, end = indptr[i], indptr[i + 1]
        for m in range(sub_indptr[i], sub_indptr[i + 1]):
            j = sub_indices[m]
            while k < end and indices[k] != j:
                k += 1
            out[m] = k if k < end else -1


def places_in(pattern: sp.csr_matrix, sub: sp.csr_matrix) -> np.ndarray:
    """Where each entry of ``sub`` sits in ``pattern``'s entries (both CSR, sorted indices,
    each entry once; ``sub``'s pattern inside ``pattern``'s): a merge along each row."""
    out = np.empty(sub.indices.size, dtype=np.int64)
    _places_in(pattern.indptr, pattern.indices, sub.indptr, sub.indices, out)
    if out.size and out.min() < 0:
        raise ValueError("places_in: an entry of the matrix is not in the pattern")
    return out


@njit(parallel=True, cache=True)
def _scatter_add(out, places, data, scales):  # pragma: no cover - compiled
    for k in prange(places.size):
        v = data[k]
        for s in scales:
            v = s * v
        out[places[k]] += v


def scatter_add(out: np.ndarray, places: np.ndarray, data: np.ndarray, scales: tuple[float, ...]) -> None:
    """out[places] += data times each of ``scales`` in turn (``places`` distinct)."""
    _scatter_add(out, places, data, np.asarray(scales, dtype=float))


@njit(cache=True)
def _find(indices, lo, hi, r):  # pragma: no cover - compiled
    while lo < hi:  # bisection in a sorted segment
        mid = (lo + hi) // 2
        if indices[mid] < r:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(parallel=True, cache=True)
def _places_on_free(indptr, indices, index, a_indptr, a_indices, rows, cols, out):  # pragma: no cover - compiled
    n_a = a_indices.size
    for i in prange(a_indptr.size - 1):
        ri = index[i]
        for k in range(a_indptr[i], a_indptr[i + 1]):
            ci = index[a_indices[k]]
            out[k] = -1 if ri < 0 or ci < 0 else _find(indices, indptr[ci], indptr[ci + 1], ri)
    for m in prange(rows.size):
        ri, ci = index[rows[m]], index[cols[m]]
        out[n_a + m] = -1 if ri < 0 or ci < 0 else _find(indices, indptr[ci], indptr[ci + 1], ri)


def places_on_free(pattern: sp.csc_matrix, index: np.ndarray, A: sp.csr_matrix, rows: np.ndarray,
                   cols: np.ndarray) -> np.ndarray:
    """Where each entry of the CSR matrix ``A`` (over the first dofs), then each (rows, cols)
    triplet, sits in the free-dof CSC ``pattern`` (sorted indices) after the renumbering
    ``index`` (-1: a constrained dof, the entry dropped: place -1): a bisection in its column."""
    out = np.empty(A.indices.size + rows.size, dtype=np.int64)
    _places_on_free(pattern.indptr, pattern.indices, index, A.indptr, A.indices, rows, cols, out)
    return out


@njit(cache=True)
def _add_kept(out, places, data):  # pragma: no cover - compiled
    for k in range(places.size):
        p = places[k]
        if p >= 0:
            out[p] += data[k]


@njit(parallel=True, cache=True)
def _add_kept_distinct(out, places, data):  # pragma: no cover - compiled
    for k in prange(places.size):
        p = places[k]
        if p >= 0:
            out[p] += data[k]


def add_kept(out: np.ndarray, places: np.ndarray, data: np.ndarray, distinct: bool = False) -> None:
    """out[places] += data in the order of the entries, -1 places dropped: np.add.at without
    its cost. Repeated places on one core; ``distinct`` (each kept place once) on every core."""
    (_add_kept_distinct if distinct else _add_kept)(out, places, data)


@njit(parallel=True, cache=True)
def _upper_symmetric_product(indptr, indices, data, X, Y, T):  # pragma: no cover - compiled
    n, k, parts = X.shape[0], X.shape[1], T.shape[0]
    for t in prange(parts):
        for i in range(t * n // parts, (t + 1) * n // parts):
            for m in range(indptr[i], indptr[i + 1]):
                j, a = indices[m], data[m]
                for c in range(k):
                    Y[i, c] += a * X[j, c]
                    if j != i:
                        T[t, j, c] += a * X[i, c]
    for i in prange(n):
        for t in range(parts):
            for c in range(k):
                Y[i, c] += T[t, i, c]


def upper_symmetric_product(U: sp.csr_matrix, x: np.ndarray) -> np.ndarray:
    """A x for a symmetric (or complex symmetric) A given by its upper triangle U (CSR): each
    entry read once for its row and its column, the rows split between the cores, each core's
    column sums apart: 0.075 s against 0.110 s for SciPy's U x + U^T x - D x with 7 complex
    columns at 134 000 dofs (memory-bound: the columns' rows are gathered; same sums to 3e-16)."""
    from numba import get_num_threads

    X = np.ascontiguousarray(x.reshape(x.shape[0], -1), dtype=np.result_type(U.dtype, x.dtype))
    Y = np.zeros_like(X)
    T = np.zeros((get_num_threads(), *X.shape), dtype=X.dtype)
    _upper_symmetric_product(U.indptr, U.indices, U.data, X, Y, T)
    return Y.reshape(x.shape)
