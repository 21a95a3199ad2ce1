"""Isotropic linear elasticity: the material constants the 3D assembly and the stresses share."""

from __future__ import annotations

import numpy as np


def lame(E: float, nu: float) -> tuple[float, float]:
    """Lame parameters (lambda, mu) of an isotropic material."""
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


def wave_speeds(E: float, nu: float, rho: float) -> tuple[float, float]:
    """P- and S-wave speeds c_p = sqrt((lambda + 2 mu) / rho), c_s = sqrt(mu / rho)."""
    lam, mu = lame(E, nu)
    return np.sqrt((lam + 2 * mu) / rho), np.sqrt(mu / rho)
