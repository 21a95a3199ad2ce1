"""A stiffness transition wedge: the support stiffness graded over a length next to the
transition (an approach slab or a graded backfill), the kind added through the registry alone
(docs/effects.md, "Adding an effect")."""

from __future__ import annotations

import numpy as np

from tz3d.effects.proposals import Proposal, scaled
from tz3d.params import Effect
from tz3d.params.contract import EffectKind, KeySpec, Solid3D, Track2D, register

WEDGE_LENGTHS_M = (1.8, 3.6, 7.2)  # screened lengths (3, 6 and 12 bays of 0.6 m)
WEDGE_BASIS_SOFTENING = 0.5  # the basis runs halve the stiffness at the transition


def wedge_factor(x: np.ndarray, factor: float, length: float) -> np.ndarray:
    """The stiffness factor at distance x from the transition: ``factor`` at x = 0, graded
    linearly to 1 at x = length, 1 beyond (and on the slab side, x < 0)."""
    x = np.asarray(x, dtype=float)
    ramp = np.clip(1.0 - x / length, 0.0, 1.0)
    return np.where(x >= 0, 1.0 + (factor - 1.0) * ramp, 1.0)


def track_2d(p: dict, t: Track2D) -> None:
    f = wedge_factor(t.sleeper.x, p["factor"], p["length_m"])
    t.sleeper["k_b"] *= f
    t.sleeper["k_sb"] *= f


def solid_3d(p: dict, s: Solid3D) -> None:
    """The support layers' elements under the sleepers, graded by their centre's x."""
    f = wedge_factor(s.centre[0], p["factor"], p["length_m"])
    s.elements["modulus_factor"][s.support] *= f[s.support]


def propose(site, bundle):
    """One proposal per screened length; theta = (softening 1 - factor at the transition,
    length [m]), linear in the softening for the screening."""
    def build(th: np.ndarray):
        return Effect("stiffness_transition_wedge", {"factor": 1.0 - float(th[0]), "length_m": float(th[1])})

    out = []
    for length in WEDGE_LENGTHS_M:
        th0 = np.array([WEDGE_BASIS_SOFTENING, length])
        out.append(Proposal(f"{length:g} m long", build, th0, np.array([-19.0, 0.6]), np.array([0.95, 15.0]),
                            (th0,), (-38.0, 1.9), scaled(th0, 0), family="wedge"))
    return out


def _describe(p: dict) -> str:
    what = "softer" if p["factor"] < 1 else "stiffer"
    return (f"support {what} at the transition (stiffness x {p['factor']:.2f}), graded to the nominal over "
            f"{p['length_m']:.2f} m")


KIND = register(EffectKind(
    name="stiffness_transition_wedge",
    keys={"factor": KeySpec("-", 0.05, 20.0, "float", "multiplies ballast and subgrade stiffness at the transition"),
          "length_m": KeySpec("m", 0.3, 30.0, "float", "length over which the factor grades linearly to 1")},
    meaning="a stiffness transition wedge (approach slab, graded backfill): the ballast and subgrade stiffness "
            "graded linearly from a factor at the transition to the nominal over a length",
    receptance="the track resonance shifts at the sleepers next to the transition, less and less further away",
    time_history="sleeper displacements next to the transition changed (smaller for a stiff wedge), grading to "
                 "the nominal over the wedge's length",
    settlement="a stiff wedge spreads the stiffness step over its length and evens out the differential settlement",
    describe=_describe, magnitude_key="factor",
    location=lambda p: f"x 0-{p['length_m']:.2f} m",
    track_2d=track_2d, solid_3d=solid_3d,
    in_3d="the Young's moduli of the ballast, sub-ballast and first soil layer under the sleepers, graded by each "
          "element's distance from the transition",
    propose=propose, cost_rank=4,
    near=lambda f, t, L: abs(f["length_m"] - t["length_m"]) <= max(2 * L, 0.3 * t["length_m"]),
))
