"""The structural system every solver works on, whatever the model (2D or 3D).

A :class:`TrackSystem` holds sparse K, M, C over the free dofs with every unilateral element
in its closed state, the gravity load, the rail (Euler-Bernoulli beam, so a wheel at x maps
to rail dofs through Hermite shape functions), the unilateral elements (sleeper-ballast
springs / contact) and named probes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import scipy.sparse as sp

from tz3d.layout import Layout

if TYPE_CHECKING:
    import xarray


class PassbyObserver(Protocol):
    """A model's extra outputs of a pass-by (the 3D model: sleeper-centre displacements, the
    element stresses of the settlement law, displacement frames), made by the system's
    ``passby_observer``. The pass-by observes ``rows`` with its own observations, calls the
    observer after every step with the track displacement (read-only), and merges
    ``fields(time, observed_rows)`` into its result; ``attrs`` go to the result's attributes."""

    rows: sp.csr_matrix
    attrs: dict

    def __call__(self, k: int, u: np.ndarray) -> None: ...

    def fields(self, time: np.ndarray, observed: np.ndarray) -> xarray.Dataset: ...


@dataclass(frozen=True)
class Unilateral:
    """Unilateral spring-dampers: force k <d - gap>+ + c d' while closed, never tensile.

    ``d = u[dof_top] - u[dof_bottom]`` (displacements positive downward). K and C of the
    system contain k and c of every element (the closed state); solvers correct for open ones.
    """

    dof_top: np.ndarray
    dof_bottom: np.ndarray  # -1 = ground
    stiffness: np.ndarray
    damping: np.ndarray
    gap: np.ndarray
    sleeper: np.ndarray  # sleeper number of each element (0: under no sleeper, e.g. the 3D base slab)

    @property
    def size(self) -> int:
        return self.dof_top.size

    def with_gap(self, gap: np.ndarray) -> Unilateral:
        gap = np.asarray(gap, dtype=float)
        if gap.shape != self.gap.shape:
            raise ValueError(f"gap needs {self.gap.size} values, got {gap.size}")
        return dataclasses.replace(self, gap=gap)

    def per_sleeper(self) -> tuple[np.ndarray, sp.csr_matrix]:
        """Sleeper numbers and the matrix S (n_sleepers x n_el) summing element values per sleeper
        (the identity in 2D, one row per sleeper over its contact nodes in 3D)."""
        on = np.flatnonzero(self.sleeper != 0)  # 0: an element under no sleeper (the 3D slab's support)
        numbers, col = np.unique(self.sleeper[on], return_inverse=True)
        S = sp.csr_matrix((np.ones(on.size), (col, on)), shape=(numbers.size, self.size))
        return numbers, S

    def selector(self, n_dof: int) -> sp.csc_matrix:
        """B (n_dof x n_el) with d = B^T u."""
        cols = np.arange(self.size)
        rows = [self.dof_top]
        vals = [np.ones(self.size)]
        keep = self.dof_bottom >= 0
        rows.append(self.dof_bottom[keep])
        vals.append(-np.ones(keep.sum()))
        return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate([cols, cols[keep]]))),
                             shape=(n_dof, self.size))


@dataclass(frozen=True)
class Rail:
    """Rail beam: node positions and the free-dof index of each node's w and theta (-1 fixed)."""

    node_x: np.ndarray
    w_dof: np.ndarray
    theta_dof: np.ndarray
    bending_stiffness: float
    shear_stiffness: float | None = None  # kappa G A of Timoshenko elements (the synthetic generator's other form)

    def shape(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hermite shape functions at points x: (dofs (n,4), values (n,4)); fixed dofs get value 0."""
        x = np.atleast_1d(np.asarray(x, dtype=float))
        h = self.node_x[1] - self.node_x[0]
        e = np.clip(np.floor((x - self.node_x[0]) / h).astype(int), 0, self.node_x.size - 2)
        xi = (x - self.node_x[e]) / h
        vals = np.stack([1 - 3 * xi**2 + 2 * xi**3, h * (xi - 2 * xi**2 + xi**3),
                         3 * xi**2 - 2 * xi**3, h * (-(xi**2) + xi**3)], axis=1)
        dofs = np.stack([self.w_dof[e], self.theta_dof[e], self.w_dof[e + 1], self.theta_dof[e + 1]], axis=1)
        vals = np.where(dofs >= 0, vals, 0.0)
        return np.where(dofs >= 0, dofs, 0), vals

    def shape_matrix(self, x: np.ndarray, n_dof: int) -> sp.csr_matrix:
        """Rows N(x_k)^T: rail displacement at x_k = row_k . u."""
        dofs, vals = self.shape(x)
        rows = np.repeat(np.arange(dofs.shape[0]), 4)
        return sp.csr_matrix((vals.ravel(), (rows, dofs.ravel())), shape=(dofs.shape[0], n_dof))

    def moment_matrix(self, x: np.ndarray, n_dof: int) -> sp.csr_matrix:
        """Rows giving the bending moment M = -EI w'' at points x (mean of both sides at a node).

        Positive M is sagging (rail foot in tension) with w positive downward. For Timoshenko
        elements (shear parameter phi = 12 EI / (kappa G A h^2)) the moment is the element's end
        moments interpolated linearly, -EI / (1 + phi) / h^2 times the coefficients below: with
        phi = 0 exactly the Euler-Bernoulli curvature.
        """
        x = np.atleast_1d(np.asarray(x, dtype=float))
        h = self.node_x[1] - self.node_x[0]
        phi = 0.0 if self.shear_stiffness is None else 12 * self.bending_stiffness / (self.shear_stiffness * h**2)
        ei = self.bending_stiffness / (1 + phi)
        rows, cols, vals = [], [], []
        for r, xr in enumerate(x):
            s = (xr - self.node_x[0]) / h
            k = int(round(s))
            if abs(s - k) < 1e-9:  # on node k: left element at xi = 1, right element at xi = 0
                parts = [(e, xi) for e, xi in ((k - 1, 1.0), (k, 0.0)) if 0 <= e < self.node_x.size - 1]
            else:
                e = int(np.floor(s))
                parts = [(e, s - e)]
            for e, xi in parts:
                c = (-6 + 12 * xi, h * (-4 - phi + 6 * xi), 6 - 12 * xi, h * (-2 + phi + 6 * xi))  # h^2 w''
                d = (self.w_dof[e], self.theta_dof[e], self.w_dof[e + 1], self.theta_dof[e + 1])
                for dof, coef in zip(d, c, strict=True):
                    if dof >= 0:
                        rows.append(r)
                        cols.append(dof)
                        vals.append(-ei * coef / h**2 / len(parts))
        return sp.csr_matrix((vals, (rows, cols)), shape=(x.size, n_dof))


@dataclass(frozen=True)
class Probes:
    """Where the schema's quantities are read, per support (sleeper / rail seat) number."""

    sleeper: np.ndarray  # support numbers, ascending
    sleeper_x: np.ndarray
    sleeper_dof: np.ndarray  # sleeper (ballasted) or top-block node under the rail seat (slab)
    rail_node: np.ndarray  # rail node above each support


@dataclass(frozen=True)
class TrackSystem:
    model: str
    K: sp.csc_matrix
    M: sp.csc_matrix
    C: sp.csc_matrix
    f_gravity: np.ndarray
    rail: Rail
    unilateral: Unilateral
    probes: Probes
    layout: Layout
    backend: str = "superlu"  # sparse direct solver for this system's size (solvers.linear)
    solid: Any = None  # the 3D model's mesh and dof maps (fe3d.assemble.SolidModel); None in 2D
    solver_options: dict = dataclasses.field(default_factory=dict)  # extra arguments of the backend
    factor_precision: str = "double"  # of the harmonic (complex) factorisations: solid3d.factor_precision in 3D
    banded: bool = False  # narrow-banded matrices (a beam model): banded solvers for time steps and sweeps
    time_step_s: float = 1e-3  # the model's pass-by time step unless a run asks for another
    spectral_radius_infinity: float = 1.0  # generalised-alpha's rho_inf of the model's pass-by (1: average acceleration)
    # (system, u_gravity, n_steps, frames) -> PassbyObserver: the model's extra pass-by outputs
    passby_observer: Callable[..., PassbyObserver] | None = None
    # (alpha, beta) of the Rayleigh damping most of the model shares (3D: the largest material's),
    # so that the pass-by's predictor writes C = alpha M + beta K + D with D sparse (newmark.rayleigh_rest)
    rayleigh: tuple[float, float] | None = None
    # hysteretic damping of the harmonic solves, A(w) = K + i H + i w C - w^2 M (3D:
    # solid3d.soil_hysteretic_damping_ratio); None: none. The time domain never sees it
    H: sp.csc_matrix | None = None
    # a reduced-order model's basis (fe3d.reduction.ReducedBasis: the full dofs from these
    # coordinates); None for a full model
    reduction: Any = None

    @property
    def step_backend(self) -> str:
        """The solver of the time integration's effective stiffness: banded Cholesky for a
        beam model, else the system's backend."""
        return "banded-cholesky" if self.banded else self.backend

    @property
    def n_dof(self) -> int:
        return self.K.shape[0]

    def with_gap(self, gap: np.ndarray) -> TrackSystem:
        return dataclasses.replace(self, unilateral=self.unilateral.with_gap(gap))
