"""Wheel and rail irregularities entering the contact penetration.

penetration = z_wheel - w_rail(x) - rail_dip(x) + wheel_radius_deviation(s)
(all positive downward / outward; zero in the baseline).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tz3d.params import Site
from tz3d.params.contract import get


def dip_profile(x: np.ndarray, center: float, length: float) -> np.ndarray:
    """A unit cosine dip: 1/2 (1 + cos 2 pi s) within |s| < 1/2, s = (x - center) / length."""
    s = (np.asarray(x, dtype=float) - center) / length
    return np.where(np.abs(s) < 0.5, 0.5 * (1 + np.cos(2 * np.pi * s)), 0.0)


@dataclass(frozen=True)
class Irregularity:
    rail_dips: tuple[tuple[float, float, float], ...] = ()  # (center_x, length, depth)
    wheel_oor: tuple[tuple[int, float, float, float], ...] = ()  # (wheel index 0..3, wavelength, amp, phase)
    n_wheels: int = 4

    def rail(self, x: np.ndarray) -> np.ndarray:
        """Rail level dip [m, downward] at positions x (cosine-shaped)."""
        out = np.zeros_like(np.asarray(x, dtype=float))
        for xc, length, depth in self.rail_dips:
            out = out + depth * dip_profile(x, xc, length)
        return out

    def wheel(self, rolled: float) -> np.ndarray:
        """Radial deviation [m, outward] of each wheel after rolling a distance ``rolled``."""
        out = np.zeros(self.n_wheels)
        for n, lam, amp, phase in self.wheel_oor:
            out[n] += amp * np.cos(2 * np.pi * rolled / lam + phase)
        return out

    def penetration_offset(self, x: np.ndarray, rolled: float) -> np.ndarray:
        """What irregularities add to the penetration z_w - w_rail."""
        return self.wheel(rolled) - self.rail(x)

    def penetration_offsets(self, x: np.ndarray, rolled: np.ndarray) -> np.ndarray:
        """``penetration_offset`` at every step at once: x (n_steps, n_wheels) the wheels'
        positions, ``rolled`` (n_steps,) the distance rolled; the same terms in the same order."""
        x = np.asarray(x, dtype=float)
        wheel = np.zeros(x.shape)
        for n, lam, amp, phase in self.wheel_oor:
            wheel[:, n] += amp * np.cos(2 * np.pi * np.asarray(rolled, dtype=float) / lam + phase)
        return wheel - self.rail(x)

    @property
    def is_zero(self) -> bool:
        return not self.rail_dips and not self.wheel_oor


def build_irregularity(site: Site) -> Irregularity:
    """The wheel and rail irregularities of the site's effects (each kind's ``irregularity``
    in the registry); the same for both models."""
    parts: dict[str, list] = {"rail_dips": [], "wheel_oor": []}
    for e in site.effects:
        if (entry := get(e.kind).irregularity) is not None:
            where, item = entry(e.parameters)
            parts[where].append(item)
    return Irregularity(tuple(parts["rail_dips"]), tuple(parts["wheel_oor"]))
