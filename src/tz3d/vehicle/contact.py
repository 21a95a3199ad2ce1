"""Hertz wheel-rail contact (nonlinear, allows loss of contact)."""

from __future__ import annotations

import numpy as np


def hertz_force(penetration: np.ndarray, c_h: float) -> np.ndarray:
    """F = C_H <d>^(3/2) [N]; d is the wheel-rail penetration [m], positive in compression."""
    d = np.maximum(penetration, 0.0)
    return c_h * d * np.sqrt(d)


def hertz_stiffness(penetration: np.ndarray, c_h: float) -> np.ndarray:
    """dF/dd = 3/2 C_H <d>^(1/2) [N/m]."""
    return 1.5 * c_h * np.sqrt(np.maximum(penetration, 0.0))


def hertz_penetration(force: np.ndarray, c_h: float) -> np.ndarray:
    """Inverse law: d = (F / C_H)^(2/3)."""
    return (np.maximum(force, 0.0) / c_h) ** (2.0 / 3.0)
