"""A smooth dip in the rail level."""

from __future__ import annotations

import numpy as np

from tz3d.effects.proposals import Proposal, sensor_sleepers
from tz3d.layout import build_layout
from tz3d.params import Effect
from tz3d.params.contract import EffectKind, KeySpec, register
from tz3d.vehicle.irregularity import dip_profile

# the screened dips: every centre DIP_CENTRE_STEP_M apart over the sensed span, lengths from
# 0.3 to 3 m (both signs: the depth is a free linear coefficient)
DIP_LENGTHS_M = tuple(float(v) for v in np.geomspace(0.3, 3.0, 17))  # ratios of 1.155
DIP_CENTRE_STEP_M = 0.05
DIP_LENGTH_BOUNDS_M = (0.3, 6.0)  # the refinement's
DIP_SPAN_MARGIN_M = 2.4  # dips centred this far before the first and after the last sensor
# the basis every screened dip is made of: short cosine dips (BASIS_LENGTH_M long) every
# BASIS_SPACING_M, each run once at BASIS_DEPTH_M, small enough for the response to be linear
# (a 1 um dip of 0.4 m: within 5e-6 of the 0.1 um one's response per metre; 10 um: 2.5e-3)
BASIS_SPACING_M = 0.1
BASIS_LENGTH_M = 0.4
BASIS_DEPTH_M = 1e-6
DIP_UNIT_M = 1e-3  # a screened dip's coefficient is its depth in mm


def irregularity(p: dict) -> tuple[str, tuple]:
    return "rail_dips", (p["center_x_m"], p["length_m"], p["depth_m"])


def dip(center: float, length: float, depth: float) -> Effect:
    return Effect("rail_irregularity", {"center_x_m": float(center), "length_m": float(length),
                                        "depth_m": float(depth)})


def sensed_span(site, bundle) -> tuple[float, float]:
    """Where dips are centred: the sensors' span and DIP_SPAN_MARGIN_M beyond, inside the track."""
    lay = build_layout(site)
    xs = [lay.sleeper_position(s) for s in sensor_sleepers(bundle)]
    return (max(lay.x_start + 3.0, min(xs) - DIP_SPAN_MARGIN_M),
            min(lay.x_end - 8.0, max(xs) + DIP_SPAN_MARGIN_M))


def basis_nodes(lo: float, hi: float) -> np.ndarray:
    """Centres of the basis dips: covering every screened dip from end to end."""
    reach = max(DIP_LENGTHS_M) / 2 + BASIS_LENGTH_M / 2
    return np.arange(lo - reach, hi + reach + 1e-9, BASIS_SPACING_M)


def basis_weights(nodes: np.ndarray, centers: np.ndarray, length: float) -> np.ndarray:
    """Least-squares weights (n_nodes x n_centers) of the basis dips that make each unit dip of
    ``length`` centred at ``centers`` (on a 1 cm grid). Made of 0.4 m dips every 0.1 m, a dip of
    0.3-3 m keeps at least 0.98 of its response's energy (correlation squared, measured on the
    default site: 0.983 at 0.3 m, 0.994 at 3 m, 0.999 between)."""
    x = np.arange(nodes[0] - BASIS_LENGTH_M, nodes[-1] + BASIS_LENGTH_M, 0.01)
    B = dip_profile(x[:, None], nodes[None, :], BASIS_LENGTH_M)
    return np.linalg.lstsq(B, dip_profile(x[:, None], centers[None, :], length), rcond=None)[0]


def dip_proposal(center: float, length: float, depth_mm: float) -> Proposal:
    """A screened dip to refine; theta = (centre [m], length [m], depth [mm])."""
    th0 = np.array([center, length, depth_mm])
    reach = max(0.3, length / 4)
    lo, hi = DIP_LENGTH_BOUNDS_M
    return Proposal(f"x {center:.2f} m, {length:.2f} m long",
                    lambda th: dip(th[0], th[1], th[2] * DIP_UNIT_M), th0,
                    np.array([center - reach, lo, -10.0]), np.array([center + reach, hi, 10.0]))


def scan(ctx) -> list:
    """Every dip of 0.3-3 m centred anywhere in the sensed span, from one run per basis dip.

    The response is linear in the rail profile to first order, so a dip's response is the
    combination of the basis dips' responses whose profiles make it (``basis_weights``): some
    190 runs screen over 5 000 dips (centres 5 cm apart, lengths 15 % apart, either sign) by
    linear fits, the nuisance factors profiled (``ctx.combinations``: one QR of the columns,
    then each fit in the columns' span)."""
    lo, hi = sensed_span(ctx.site, ctx.bundle)
    nodes = basis_nodes(lo, hi)
    cols = np.stack([ctx.obj.residual(ctx.site.with_effects(dip(x, BASIS_LENGTH_M, BASIS_DEPTH_M)),
                                      fixed_shift=True) - ctx.r_base for x in nodes], axis=1)
    screen = ctx.combinations(cols * (DIP_UNIT_M / BASIS_DEPTH_M))  # a column per mm of basis dip
    centers = np.arange(lo, hi + 1e-9, DIP_CENTRE_STEP_M)
    out = []
    for length in DIP_LENGTHS_M:
        W = basis_weights(nodes, centers, length)
        for j, xc in enumerate(centers):
            J, coef, moves = screen(W[:, j], (-6.0, 6.0))
            out.append((J, moves, dip_proposal(float(xc), length, float(coef[0]))))
    return out


def distinct(a: dict, b: dict) -> bool:
    """Two screened dips are different modes of the misfit: opposite signs, or centres more
    than half the longer dip apart."""
    return (np.sign(a["depth_m"]) != np.sign(b["depth_m"])
            or abs(a["center_x_m"] - b["center_x_m"]) > max(a["length_m"], b["length_m"]) / 2)


KIND = register(EffectKind(
    name="rail_irregularity",
    keys={"center_x_m": KeySpec("m", -1e4, 1e4, "float", "centre of the dip along the track"),
          "length_m": KeySpec("m", 0.05, 50.0, "float", "length of the cosine-shaped dip"),
          "depth_m": KeySpec("m", -0.01, 0.01, "float", "depth of the dip, positive downward")},
    meaning="a smooth (cosine-shaped) dip in the rail level, positive depth downward",
    receptance="none (a geometry defect, the unloaded track is unchanged)",
    time_history="a wheel-rail force excursion (unloading then impact) as each wheel crosses the dip, larger "
                  "moments and sleeper forces right after it",
    settlement="a local settlement peak behind the dip that deepens it",
    describe=lambda p: (f"dip of {p['depth_m'] * 1e3:.2f} mm over {p['length_m']:.2f} m centred at "
                        f"x = {p['center_x_m']:.2f} m"),
    magnitude_key="depth_m",
    location=lambda p: f"x {p['center_x_m']:.2f} m, {p['length_m']:.2f} m long",
    irregularity=irregularity, level="rail",
    in_3d="the wheel-rail contact penetration, as in 2D (the vehicle and contact code is shared)",
    channels=("time_history",), scan=scan, refine_n=3, distinct=distinct, repeatable=True, cost_rank=0,
    moved=lambda p, step, spacing: {**p, "center_x_m": p["center_x_m"] + 0.5 * step * spacing},
    # within one bay, and a dip for a dip, a bump for a bump (judged so from 2026-12-24, SECOND_EFFECTS)
    near=lambda f, t, L: abs(f["center_x_m"] - t["center_x_m"]) <= L and f["depth_m"] * t["depth_m"] > 0,
))
