"""Element matrices of the 2D model (Euler-Bernoulli beams, discrete spring-dampers; Timoshenko
beams for the synthetic generator's other form), and the parts both assemblers share: the rail
beam, its end conditions and the reduction to free dofs."""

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


def timoshenko_stiffness(ei: float, shear_stiffness: float, h: float) -> np.ndarray:
    """Timoshenko element stiffness for dofs (w1, theta1, w2, theta2), shear parameter
    phi = 12 EI / (kappa G A h^2) (the exact two-node element of a shear-flexible beam, e.g.
    Przemieniecki, Theory of Matrix Structural Analysis, 1968); phi = 0 is beam_stiffness."""
    phi = 12 * ei / (shear_stiffness * h**2)
    return ei / ((1 + phi) * h**3) * np.array([
        [12, 6 * h, -12, 6 * h],
        [6 * h, (4 + phi) * h**2, -6 * h, (2 - phi) * h**2],
        [-12, -6 * h, 12, -6 * h],
        [6 * h, (2 - phi) * h**2, -6 * h, (4 + phi) * h**2],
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

    def beam_chain(self, w: np.ndarray, th: np.ndarray, ei, m, h: float, g: float,
                   shear_stiffness: float | None = None) -> None:
        """A chain of beam elements of length h over consecutive nodes; ``ei`` and ``m`` one value
        for all or one per element; Timoshenko elements of that kappa G A when ``shear_stiffness``
        is given (with the Hermite beams' consistent mass: a rail's rotary inertia is negligible)."""
        d = np.stack([w[:-1], th[:-1], w[1:], th[1:]], axis=1)  # (elements, 4), element by element
        if d.size == 0:
            return
        rows = np.repeat(d, 4, axis=1).ravel()  # the entries in the order of one block per element
        cols = np.tile(d, (1, 4)).ravel()
        n_el = d.shape[0]
        if shear_stiffness is not None:
            ei = np.broadcast_to(np.asarray(ei, dtype=float), (n_el,))
            m = np.broadcast_to(np.asarray(m, dtype=float), (n_el,))
            self.k.append((rows, cols, np.concatenate([timoshenko_stiffness(e, shear_stiffness, h).ravel()
                                                       for e in ei])))
            self.m.append((rows, cols, np.outer(m, beam_mass(1.0, h).ravel()).ravel()))
            self.load.append((d.ravel(), np.outer(m, beam_gravity(1.0, h, g)).ravel()))
            return
        if np.ndim(ei) == 0 and np.ndim(m) == 0:
            ke, me, fe = beam_stiffness(ei, h), beam_mass(m, h), beam_gravity(m, h, g)
            self.k.append((rows, cols, np.tile(ke.ravel(), n_el)))
            self.m.append((rows, cols, np.tile(me.ravel(), n_el)))
            self.load.append((d.ravel(), np.tile(fe, n_el)))
            return
        ei = np.broadcast_to(np.asarray(ei, dtype=float), (n_el,))  # each matrix is linear in its property
        m = np.broadcast_to(np.asarray(m, dtype=float), (n_el,))
        self.k.append((rows, cols, np.outer(ei, beam_stiffness(1.0, h).ravel()).ravel()))
        self.m.append((rows, cols, np.outer(m, beam_mass(1.0, h).ravel()).ravel()))
        self.load.append((d.ravel(), np.outer(m, beam_gravity(1.0, h, g)).ravel()))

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

    def rail(self, site, lay, g: float, shear_stiffness: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The rail: an Euler-Bernoulli beam chain over the layout's rail nodes (the same in both
        models; Timoshenko with ``shear_stiffness``). Returns its deflection and slope dofs."""
        dofs = self.new_dofs(2 * lay.n_nodes).reshape(lay.n_nodes, 2)
        self.beam_chain(dofs[:, 0], dofs[:, 1], site.rail.bending_stiffness_n_m2, site.rail.mass_per_length_kg_per_m,
                        lay.element_length, g, shear_stiffness)
        return dofs[:, 0], dofs[:, 1]

    def load_vector(self, f: np.ndarray | None = None) -> np.ndarray:
        """The collected loads added to ``f`` (default zeros over every dof)."""
        f = np.zeros(self.n) if f is None else f
        for d, val in self.load:
            np.add.at(f, d, val)
        return f


def rail_end_constraints(rw: np.ndarray, rth: np.ndarray, condition: str) -> np.ndarray:
    """The rail ends sit at midspan: their slope is fixed (symmetry: an infinite periodic track
    under gravity), their deflection too when ``condition`` is "clamped"."""
    fixed = [rth[0], rth[-1]] + ([rw[0], rw[-1]] if condition == "clamped" else [])
    return np.array(fixed, dtype=int)


def free_dofs(n_full: int, fixed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The free dofs (full numbering) and each full dof's free index (-1 constrained)."""
    free = np.setdiff1d(np.arange(n_full), fixed)
    index = -np.ones(n_full, dtype=int)
    index[free] = np.arange(free.size)
    return free, index
