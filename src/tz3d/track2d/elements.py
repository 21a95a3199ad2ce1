"""Element matrices of the 2D model (Euler-Bernoulli beams, discrete spring-dampers)."""

from __future__ import annotations

import numpy as np


def beam_stiffness(ei: float, h: float) -> np.ndarray:
    """Euler-Bernoulli element stiffness for dofs (w1, theta1, w2, theta2)."""
    return ei / h**3 * np.array([
        [12, 6 * h, -12, 6 * h],
        [6 * h, 4 * h**2, -6 * h, 2 * h**2],
        [-12, -6 * h, 12, -6 * h],
        [6 * h, 2 * h**2, -6 * h, 4 * h**2],
    ])


def beam_mass(m: float, h: float) -> np.ndarray:
    """Consistent mass of a Hermite beam element."""
    return m * h / 420 * np.array([
        [156, 22 * h, 54, -13 * h],
        [22 * h, 4 * h**2, 13 * h, -3 * h**2],
        [54, 13 * h, 156, -22 * h],
        [-13 * h, -3 * h**2, -22 * h, 4 * h**2],
    ])


def beam_gravity(m: float, h: float, g: float) -> np.ndarray:
    """Consistent nodal load of the self-weight (downward positive)."""
    return m * g * np.array([h / 2, h**2 / 12, h / 2, -(h**2) / 12])


class Triplets:
    """Collects COO entries of K, M and C and the load vector (full dof numbering)."""

    def __init__(self) -> None:
        self.k: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.m: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.c: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.n = 0
        self.load: list[tuple[np.ndarray, np.ndarray]] = []

    def new_dofs(self, count: int) -> np.ndarray:
        out = np.arange(self.n, self.n + count)
        self.n += count
        return out

    def beam_chain(self, w: np.ndarray, th: np.ndarray, ei: float, m: float, h: float, g: float) -> None:
        """A chain of equal beam elements over consecutive nodes."""
        ke, me, fe = beam_stiffness(ei, h), beam_mass(m, h), beam_gravity(m, h, g)
        d = np.stack([w[:-1], th[:-1], w[1:], th[1:]], axis=1)  # (elements, 4), element by element
        if d.size == 0:
            return
        rows = np.repeat(d, 4, axis=1).ravel()  # the entries in the order of one block per element
        cols = np.tile(d, (1, 4)).ravel()
        n_el = d.shape[0]
        self.k.append((rows, cols, np.tile(ke.ravel(), n_el)))
        self.m.append((rows, cols, np.tile(me.ravel(), n_el)))
        self.load.append((d.ravel(), np.tile(fe, n_el)))

    def spring(self, a: np.ndarray, b: np.ndarray, k: np.ndarray, c: np.ndarray) -> None:
        """Spring-dampers between dofs a and b (b = -1: ground)."""
        a, b = np.atleast_1d(a), np.atleast_1d(b)
        k = np.broadcast_to(k, a.shape).astype(float)
        c = np.broadcast_to(c, a.shape).astype(float)
        for store, val in ((self.k, k), (self.c, c)):
            store.append((a, a, val))
            g = b >= 0
            store.append((b[g], b[g], val[g]))
            store.append((a[g], b[g], -val[g]))
            store.append((b[g], a[g], -val[g]))

    def mass(self, a: np.ndarray, m: np.ndarray, g: float) -> None:
        a = np.atleast_1d(a)
        m = np.broadcast_to(m, a.shape).astype(float)
        self.m.append((a, a, m))
        self.load.append((a, m * g))
