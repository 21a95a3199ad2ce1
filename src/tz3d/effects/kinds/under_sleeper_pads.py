"""Elastic pads glued under every sleeper, in series with the ballast."""

from __future__ import annotations

from tz3d.effects.registry import EffectKind, KeySpec, SolidContact, Support2D, register

USP_DAMPING_RATIO = 120e3 / 157e6  # c/k of the source's USP (s); the pad damping follows its stiffness


def support_2d(p: dict, s: Support2D) -> None:
    s.props["k_usp"][:] = p["k_n_per_m"]
    s.props["c_usp"][:] = p["c_ns_per_m"]


def solid_contact(p: dict, c: SolidContact) -> None:
    from tz3d.fe3d.assemble import pads_in_series

    c.k, c.c = pads_in_series(c.k, c.c, p["k_n_per_m"], p["c_ns_per_m"], c.area, c.sleeper)


def propose(site, bundle):
    from tz3d.compare.candidates import stiffness_proposals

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
    support_2d=support_2d, solid_contact=solid_contact,
    in_3d="a pad in series with every sleeper-ballast contact element, spread over the sleeper by tributary area",
    propose=propose, cost_rank=5,
))
