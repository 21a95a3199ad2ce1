"""Two bogies of two adjacent wagons (half vehicle), paper Sec. 2.3.

Dofs q = [z_w1, z_w2, z_w3, z_w4, z_b1, phi_1, z_b2, phi_2] (positive downward). Wheel 1 leads
(smallest x, the train runs towards decreasing x); bogie 1 carries wheels 1-2. Each wheel is
hung from its bogie frame by the primary suspension (k1, c1); half the car-body weight acts
as a static point load at each bogie centre, chosen so that every wheel carries exactly
axle_load / 2 * g.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tz3d.params import G, Site
from tz3d.params.site import AXLES_PER_VEHICLE
from tz3d.vehicle.contact import hertz_penetration


@dataclass(frozen=True)
class VehicleModel:
    M: np.ndarray
    C: np.ndarray
    K: np.ndarray
    f_static: np.ndarray
    offsets: np.ndarray  # wheel positions relative to wheel 1 (>= 0)
    lever: np.ndarray  # s_j = x_wheel - x_bogie_centre per wheel
    wheel_load_n: float
    hertz_constant: float
    speed: float
    n_wheels: int = AXLES_PER_VEHICLE
    linear_contact_stiffness: float = 0.0  # > 0: linearised contact F = k <d>+ instead of Hertz

    def contact_penetration(self, force: np.ndarray) -> np.ndarray:
        """Static penetration of each wheel under ``force`` for the contact law in use."""

        if self.linear_contact_stiffness > 0:
            return np.maximum(force, 0.0) / self.linear_contact_stiffness
        return hertz_penetration(force, self.hertz_constant)

    def positions(self, x_lead: float | np.ndarray) -> np.ndarray:
        return np.add.outer(np.asarray(x_lead), self.offsets)

    def static_state(self, z_wheel: np.ndarray) -> np.ndarray:
        """Vehicle dofs in static equilibrium, given the wheel displacements."""
        k1 = self.K[0, 0]
        m_w = self.M[0, 0]
        q = np.zeros(8)
        q[:4] = z_wheel
        stroke = (self.wheel_load_n - m_w * G) / k1
        for b in range(2):
            j = np.array([2 * b, 2 * b + 1])
            pts = z_wheel[j] + stroke
            s = self.lever[j]
            q[4 + 2 * b + 1] = (pts[1] - pts[0]) / (s[1] - s[0])
            q[4 + 2 * b] = pts.mean() - q[4 + 2 * b + 1] * s.mean()
        return q


def build_vehicle(site: Site) -> VehicleModel:
    v = site.vehicle
    base, gap = v.wheelbase_m, v.bogie_gap_m
    offsets = np.array([0.0, base, base + gap, 2 * base + gap])
    lever = np.array([-base / 2, base / 2, -base / 2, base / 2])
    M = np.diag([v.wheel_mass_kg] * 4 + [v.bogie_mass_kg, v.bogie_pitch_inertia_kg_m2] * 2)
    K = np.zeros((8, 8))
    C = np.zeros((8, 8))
    for j in range(4):
        b = j // 2
        # suspension elongation e = z_b + s_j phi - z_wj : gradient vector g
        g = np.zeros(8)
        g[j] = -1.0
        g[4 + 2 * b] = 1.0
        g[4 + 2 * b + 1] = lever[j]
        K += v.primary_stiffness_n_per_m * np.outer(g, g)
        C += v.primary_damping_ns_per_m * np.outer(g, g)
    wheel_load = site.wheel_load_n
    car_body = 2 * wheel_load - G * (2 * v.wheel_mass_kg + v.bogie_mass_kg)
    if car_body < 0:
        raise ValueError("vehicle: wheel and bogie masses exceed the axle load")
    f = np.zeros(8)
    f[:4] = v.wheel_mass_kg * G
    f[[4, 6]] = v.bogie_mass_kg * G + car_body
    k_lin = v.linear_contact_stiffness_n_per_m if v.contact_law == "linear" else 0.0
    return VehicleModel(M, C, K, f, offsets, lever, wheel_load, v.hertz_constant_n_per_m1_5, v.speed_m_per_s,
                        linear_contact_stiffness=k_lin)
