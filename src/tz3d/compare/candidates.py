"""How each effect kind is fitted: where it can be, its parameters in a fitting space, and
its bounds (within those of tz-effects/1).

A fitter turns a parameter vector theta into an Effect; the screening step proposes locations
(which sleepers, which wheel, which x) and a start for theta.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tz3d.measurements import Bundle
from tz3d.params import Effect, Site

USP_DAMPING_RATIO = 120e3 / 157e6  # c/k of the source's USP (s); the pad damping follows its stiffness
SHEAR_DAMPING_RATIO = 90e3 / 120e6  # c_w/k_w of the calibrated data (s)


@dataclass(frozen=True)
class Proposal:
    """A location (or variant) and a start vector with its bounds in fitting space."""

    label: str
    build: Callable[[np.ndarray], Effect]
    theta0: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    # linear screening: responses at these thetas are combined linearly (coefficients within
    # coef_bounds) and start_from turns the best coefficients into a start theta; without a
    # basis the proposal is screened by evaluating theta0 itself
    basis: tuple[np.ndarray, ...] = ()
    coef_bounds: tuple[float, float] = (-np.inf, np.inf)
    start_from: Callable[[np.ndarray], np.ndarray] | None = None
    family: str | None = None  # variants at one location (refined together when it wins the screening)


def scaled(theta0: np.ndarray, index: int) -> Callable[[np.ndarray], np.ndarray]:
    def start(c: np.ndarray) -> np.ndarray:
        th = theta0.copy()
        th[index] *= float(c[0])
        return th

    return start


def sensor_sleepers(bundle: Bundle) -> list[int]:
    out = sorted({c.sleeper for c in bundle.channels if c.sleeper is not None and c.sleeper > 0
                  and c.kind != "receptance"})
    return out or sorted({c.sleeper for c in bundle.channels if c.sleeper is not None and c.sleeper > 0})


def voided_sleepers(site: Site, bundle: Bundle) -> list[Proposal]:
    cands = set()
    for s in sensor_sleepers(bundle):
        cands |= {s - 1, s, s + 1}
    cands = sorted(c for c in cands if 1 <= c <= site.n_sleepers)

    def make(s: int) -> Callable[[np.ndarray], Effect]:
        return lambda th: Effect("voided_sleepers", {"sleepers": (s,), "gaps_m": (float(th[0]) * 1e-3,)})

    th0 = np.array([1.0])
    return [Proposal(f"sleeper {s}", make(s), th0, np.array([0.01]), np.array([10.0]), (th0,), (0.05, 8.0),
                     scaled(th0, 0)) for s in cands]


def stiffness_proposals(kind: str, k_key: str, c_key: str, ratio: float, starts_log10: tuple[float, ...],
                        bounds_log10: tuple[float, float]) -> list[Proposal]:
    """One stiffness (log10, fitted) with its damping following it (c = ratio * k)."""

    def build(th: np.ndarray) -> Effect:
        k = 10 ** float(th[0])
        return Effect(kind, {k_key: k, c_key: k * ratio})

    return [Proposal(f"k {10**v / 1e6:.0f} MN/m", build, np.array([v]), np.array([bounds_log10[0]]),
                     np.array([bounds_log10[1]])) for v in starts_log10]


def ballast_shear_coupling(site: Site, bundle: Bundle) -> list[Proposal]:
    if site.ballasted.shear_stiffness_n_per_m > 0:
        return []  # already in the model (its stiffness is a nuisance parameter)
    return stiffness_proposals("ballast_shear_coupling", "k_w_n_per_m", "c_w_ns_per_m", SHEAR_DAMPING_RATIO,
                               (7.2, 7.6, 8.0, 8.4, 8.8), (6.0, 9.0))


def support_stiffness_variation(site: Site, bundle: Bundle) -> list[Proposal]:
    out = []
    for s in sensor_sleepers(bundle):
        for half in (0, 1):
            sl = tuple(i for i in range(s - half, s + half + 1) if 1 <= i <= site.n_sleepers)

            def build(th: np.ndarray, sl=sl) -> Effect:
                return Effect("support_stiffness_variation", {"sleepers": sl, "factor": float(np.exp(th[0]))})

            for f0 in (0.4, 2.5):
                out.append(Proposal(f"sleepers {sl[0]}-{sl[-1]} x{f0}", build, np.array([math.log(f0)]),
                                    np.array([math.log(0.05)]), np.array([math.log(20.0)]),
                                    family=f"sleeper {s} {'soft' if f0 < 1 else 'hard'}"))
    return out


def under_sleeper_pads(site: Site, bundle: Bundle) -> list[Proposal]:
    return stiffness_proposals("under_sleeper_pads", "k_n_per_m", "c_ns_per_m", USP_DAMPING_RATIO,
                               (7.2, 7.5, 7.8, 8.1, 8.5), (7.0, 9.5))


def wheel_out_of_roundness(site: Site, bundle: Bundle, wavelengths: list[float] | None = None) -> list[Proposal]:
    """Each wheel at a few wavelengths: those of the residual's periodic content when known
    (and +-1.5 % around them: the phase must hold over the whole record), else a coarse grid."""
    if wavelengths:
        lams = sorted({round(lam * f, 4) for lam in wavelengths for f in (0.985, 1.0, 1.015)
                       if 0.05 <= lam * f <= 3.2})
    else:
        lams = list(np.geomspace(0.25, 3.0, 10))
    out = []
    for wheel in (1, 2, 3, 4):
        for lam in lams:
            def build(th: np.ndarray, wheel=wheel) -> Effect:
                return Effect("wheel_out_of_roundness", {"wheel": wheel, "wavelength_m": float(th[0]),
                                                         "amplitude_m": float(th[1]) * 1e-3,
                                                         "phase_rad": float(th[2])})

            a0 = 0.1  # mm; cos(theta + phi) = cos(phi) cos(theta) - sin(phi) sin(theta)

            def start(c: np.ndarray, lam=lam, a0=a0) -> np.ndarray:
                return np.array([lam, min(a0 * float(np.hypot(c[0], c[1])), 1.9), math.atan2(-c[1], c[0])])

            out.append(Proposal(f"wheel {wheel}, wavelength {lam:.2f} m", build, np.array([lam, a0, 0.0]),
                                np.array([0.05, 0.0, -2 * math.pi]), np.array([3.2, 2.0, 2 * math.pi]),
                                (np.array([lam, a0, 0.0]), np.array([lam, a0, -math.pi / 2])), (-19.0, 19.0),
                                start))
    return out


def rail_irregularity(site: Site, bundle: Bundle) -> list[Proposal]:
    from tz3d.layout import build_layout

    lay = build_layout(site)
    xs = [lay.sleeper_position(s) for s in sensor_sleepers(bundle)]
    lo = max(lay.x_start + 3.0, min(xs) - 2.4)
    hi = min(lay.x_end - 8.0, max(xs) + 2.4)
    out = []
    def build(th: np.ndarray) -> Effect:
        return Effect("rail_irregularity", {"center_x_m": float(th[0]), "length_m": float(th[1]),
                                            "depth_m": float(th[2]) * 1e-3})

    for xc in np.arange(lo, hi + 1e-9, site.layout.sleeper_spacing_m):
        for length in (0.6, 1.8):  # short (weld) and long dips excite different frequencies
            th0 = np.array([xc, length, 1.0])
            out.append(Proposal(f"x {xc:.1f} m, {length:g} m long", build, th0, np.array([xc - 1.0, 0.3, -10.0]),
                                np.array([xc + 1.0, 6.0, 10.0]), (th0,), (-6.0, 6.0), scaled(th0, 2),
                                family=f"x {xc:.1f}"))
    return out


PROPOSERS: dict[str, Callable[[Site, Bundle], list[Proposal]]] = {
    "voided_sleepers": voided_sleepers,
    "ballast_shear_coupling": ballast_shear_coupling,
    "support_stiffness_variation": support_stiffness_variation,
    "under_sleeper_pads": under_sleeper_pads,
    "wheel_out_of_roundness": wheel_out_of_roundness,
    "rail_irregularity": rail_irregularity,
}
