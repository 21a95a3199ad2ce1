"""Elastic pads glued under every sleeper, in series with the ballast."""

from __future__ import annotations

import numpy as np

from tz3d.effects.proposals import stiffness_proposals
from tz3d.params.contract import EffectKind, KeySpec, Solid3D, Track2D, register

USP_DAMPING_RATIO = 120e3 / 157e6  # c/k of the source's USP (s); the pad damping follows its stiffness


def track_2d(p: dict, t: Track2D) -> None:
    t.sleeper["k_usp"][:] = p["k_n_per_m"]
    t.sleeper["c_usp"][:] = p["c_ns_per_m"]


def pads_in_series(k: np.ndarray, c: np.ndarray, k_pad: float, c_pad: float, area: np.ndarray,
                   sleeper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Contact springs (k, c per sleeper-bottom node) with an under-sleeper pad of k_pad, c_pad
    per half sleeper in series, the pad spread over each sleeper's nodes by tributary area.

    The series stiffness is exact; the pad's damper, in series too, is represented by the
    parallel damper that dissipates the same at low frequency: c_pad (k_series / k_pad_node)^2
    (a Kelvin pad in series with a stiffer spring; docs/model3d.md)."""
    share = area / np.bincount(sleeper, area)[sleeper]
    kp, cp = k_pad * share, c_pad * share
    k_new = 1.0 / (1.0 / k + 1.0 / kp)
    return k_new, c + cp * (k_new / kp) ** 2


def solid_3d(p: dict, s: Solid3D) -> None:
    s.contact["k"], s.contact["c"] = pads_in_series(s.contact["k"], s.contact["c"], p["k_n_per_m"],
                                                    p["c_ns_per_m"], s.contact_area, s.contact_sleeper)


def propose(site, bundle):
    return stiffness_proposals("under_sleeper_pads", "k_n_per_m", "c_ns_per_m", USP_DAMPING_RATIO,
                               (7.2, 7.5, 7.8, 8.1, 8.5), (7.0, 9.5))


KIND = register(EffectKind(
    name="under_sleeper_pads",
    keys={"k_n_per_m": KeySpec("N/m", 1e6, 1e10, "float", "pad stiffness per sleeper (half track), in series with k_b"),
          "c_ns_per_m": KeySpec("N s/m", 0.0, 1e7, "float", "pad damping per sleeper")},
    meaning="elastic pads in series with the ballast spring under every sleeper",
    receptance="softer track: the track resonance moves down, sleeper-ballast transmissibility falls at high frequency",
    time_history="larger sleeper displacement, lower and wider sleeper-ballast force peaks",
    settlement="lower forces, less settlement",
    describe=lambda p: f"pads of {p['k_n_per_m'] / 1e6:.0f} MN/m per sleeper",
    magnitude_key="k_n_per_m",
    track_2d=track_2d, solid_3d=solid_3d,
    in_3d="a pad in series with every sleeper-ballast contact element, spread over the sleeper by tributary area",
    propose=propose, cost_rank=5,
))
