"""Columns of a factorised matrix's inverse at a few dofs, by blocks of multi-right-hand-side
solves: the rail dofs and the unilateral (contact) elements, whose columns turn a contact
problem on the whole track into a dense one of their size (Newmark steps, static contact)."""

from __future__ import annotations

import os

import numpy as np
import scipy.sparse as sp
from scipy.linalg.blas import daxpy

RHS_BLOCK = 64  # right-hand sides per multi-RHS solve when the columns are computed
# prefetched columns may take at most this share of the memory available when they are made;
# beyond it they are computed as their elements open (as without prefetching)
PREFETCH_MEMORY_SHARE = 0.5
PREFETCH_SLEEPERS = 1  # a sleeper's first open contact element brings this many neighbours' columns


def available_memory_bytes() -> float:
    """The memory the system can give without swapping (Linux MemAvailable; elsewhere the free pages)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))


def rail_columns(lu, n: int, dofs: np.ndarray) -> np.ndarray:
    """Rows A^-1 e_j for the given dofs, (len(dofs), n), by blocks of multi-RHS solves (A
    symmetric)."""
    out = np.empty((dofs.size, n))
    for a in range(0, dofs.size, RHS_BLOCK):
        blk = dofs[a:a + RHS_BLOCK]
        E = np.zeros((n, blk.size))
        E[blk, np.arange(blk.size)] = 1.0
        out[a:a + blk.size] = lu.solve(E).T
    return out


class ContactColumns:
    """Columns A^-1 B_j of the unilateral elements and their block S = B^T A^-1 B, for a
    factorised A (K_eff in the time steps, K in the static contact state).

    The 2D model has a few dozen elements: all columns are computed at once. The 3D model has a
    contact element per sleeper-bottom node (about a thousand): a column is computed the first
    time its element opens or carries a gap, and kept. With ``groups`` (each element's sleeper,
    0 for none) the first element of a sleeper to open brings the columns of every element of
    that sleeper and its PREFETCH_SLEEPERS neighbours on either side in one multi-RHS solve: a
    passing bogie opens every sleeper's elements, a few at a time, and at the default mesh a
    block of 54 columns cost 37 ms per column against 145 ms for a single one (docs/benchmarks.md,
    before PARDISO's refinement was turned off; about 20 ms per column in blocks since).
    ``prefetch``: elements whose columns are computed at once, in full blocks (the pass-by's:
    every sleeper along the wheels' path).
    """

    def __init__(self, lu, B: sp.csc_matrix, eager: bool, groups: np.ndarray | None = None,
                 prefetch: np.ndarray | None = None) -> None:
        self.lu, self.B, self.BT = lu, B.tocsc(), B.T.tocsr()
        n, nb = B.shape
        self.eager = eager
        self.groups = None if groups is None else np.asarray(groups)
        self.have = np.zeros(nb, dtype=bool)
        self.cols = np.zeros((n, nb)) if eager else {}
        self.S_cols = np.zeros((nb, nb)) if eager else np.zeros((nb, 0), order="F")  # lazy: one slot per column
        self.slot = -np.ones(nb, dtype=np.int64)  # lazy: element -> its column of S_cols
        self.used = 0  # lazy: columns of S_cols filled
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # the last S(active) and its active set
        # prefetched columns as the rows of one array (``block``, ``block_row``: element -> row,
        # -1 outside), so that a step can add them in one compiled pass (fused.newmark_advance)
        self.block = np.zeros((0, n))
        self.block_row = -np.ones(nb, dtype=np.int64)
        prefetch = np.zeros(0, dtype=np.int64) if prefetch is None else np.unique(prefetch)
        if eager:
            self._compute(np.arange(nb))
        elif prefetch.size and prefetch.size * n * 8 <= PREFETCH_MEMORY_SHARE * available_memory_bytes():
            self.block = np.empty((prefetch.size, n))  # the elements the caller knows it will need
            self.block_row[prefetch] = np.arange(prefetch.size)
            self._compute(prefetch)

    def _compute(self, idx: np.ndarray) -> None:
        for a in range(0, idx.size, RHS_BLOCK):
            blk = idx[a:a + RHS_BLOCK]
            G = self.lu.solve(self.B[:, blk].toarray()).reshape(self.B.shape[0], -1)
            S = self.BT @ G
            if self.eager:
                self.cols[:, blk] = G
                self.S_cols[:, blk] = S
            else:
                rows = self.block_row[blk]
                if (rows >= 0).all():  # prefetched: rows of the block, contiguous
                    self.block[rows] = G.T
                    for j, row in zip(blk.tolist(), rows.tolist(), strict=True):
                        self.cols[j] = self.block[row]
                else:
                    G = np.asfortranarray(G)  # one contiguous column per element: a strided view of
                    for k, j in enumerate(blk):  # a row-major block cost 35x per axpy in G_dot (0.6 m mesh)
                        self.cols[j] = G[:, k]
                used = self.used
                if used + blk.size > self.S_cols.shape[1]:  # grow the slots by doubling
                    grown = np.zeros((self.S_cols.shape[0], max(2 * self.S_cols.shape[1], used + blk.size)), order="F")
                    grown[:, :used] = self.S_cols[:, :used]
                    self.S_cols = grown
                self.S_cols[:, used:used + blk.size] = S
                self.slot[blk] = np.arange(used, used + blk.size)
                self.used += blk.size
            self.have[blk] = True
        self._last = None

    def ensure(self, active: np.ndarray) -> None:
        """Compute the columns of ``active`` that are missing (lazy: with every element of their
        sleepers and PREFETCH_SLEEPERS neighbours on either side)."""
        missing = active[~self.have[active]]
        if missing.size and self.groups is not None:
            g = np.unique(self.groups[missing])
            g = g[g > 0]
            near = np.unique((g[:, None] + np.arange(-PREFETCH_SLEEPERS, PREFETCH_SLEEPERS + 1)).ravel())
            missing = np.union1d(missing, np.flatnonzero(np.isin(self.groups, near[near > 0]) & ~self.have))
        if missing.size:
            self._compute(missing)

    def G_dot(self, active: np.ndarray, r: np.ndarray) -> np.ndarray:
        """A^-1 B_active r without gathering the (n, |active|) columns: in 3D the strided
        copy of the open elements' columns cost half a back-substitution per default-mesh step
        (113 ms, against 49 ms for one axpy per column, which reads each column once)."""
        out = np.zeros(self.B.shape[0])
        self.subtract_into(active, -np.asarray(r, dtype=float), out)
        return out

    def split_block(self, active: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(rows of ``block``, their r; the other elements, their r) of the active elements."""
        rows = self.block_row[active]
        inside = rows >= 0
        return rows[inside], r[inside], active[~inside], r[~inside]

    def subtract_into(self, active: np.ndarray, r: np.ndarray, out: np.ndarray) -> None:
        """out -= A^-1 B_active r, in place (one axpy per column)."""
        self.ensure(active)
        if self.eager:
            out -= self.cols[:, active] @ r
            return
        for j, rj in zip(active.tolist(), r.tolist(), strict=True):
            daxpy(self.cols[j], out, a=-rj)

    def S_block(self, active: np.ndarray) -> np.ndarray:
        """The (|active|, |active|) block of S = B^T A^-1 B (read-only). The set of open
        elements is mostly the same from one step to the next, so the last block is kept:
        gathering the (nb, |active|) columns anew took 37 ms per call at the default mesh."""
        if self._last is not None and np.array_equal(self._last[0], active):
            return self._last[1]
        self.ensure(active)
        out = self.S_cols[np.ix_(active, active if self.eager else self.slot[active])]
        self._last = (active.copy(), out)
        return out

    def S_dot(self, active: np.ndarray, r: np.ndarray) -> np.ndarray:
        """S[:, active] r, (nb,): the active columns gathered when they are a small part of the
        computed ones (each a contiguous column; about 52 of 1 000 in a default-mesh pass-by,
        where the product over all computed columns read 11 MB a call), else one product over
        all of them (no gather)."""
        self.ensure(active)
        if self.eager:
            return self.S_cols[:, active] @ r
        if 4 * active.size < self.used:
            return self.S_cols[:, self.slot[active]] @ r
        full = np.zeros(self.used)
        full[self.slot[active]] = r
        return self.S_cols[:, :self.used] @ full
