"""Static, harmonic and moving-vehicle solvers, model-agnostic (they work on a TrackSystem)."""

from tz3d.solvers.harmonic import harmonic_response, linearised_matrices
from tz3d.solvers.linear import BACKENDS, factorize
from tz3d.solvers.newmark import PassbyHistory, simulate_passby_system, unilateral_dynamic_force
from tz3d.solvers.static import StaticState, rail_point_load, solve_static

__all__ = ["harmonic_response", "linearised_matrices", "BACKENDS", "factorize", "PassbyHistory",
           "simulate_passby_system", "unilateral_dynamic_force", "StaticState", "rail_point_load",
           "solve_static"]
