"""Soft or hard spots: the support stiffness scaled under some sleepers."""

from __future__ import annotations

import math

import numpy as np

from tz3d.effects.proposals import Proposal, sensed_sleepers
from tz3d.params import Effect
from tz3d.params.contract import EffectKind, KeySpec, Solid3D, Track2D, register, sleepers_location, sleepers_moved

SPOT_LENGTHS = tuple(range(1, 8))  # soft or hard spots over 1-7 sleepers
SPOT_BASIS_FACTOR = 0.5  # the per-sleeper basis runs halve one sleeper's support
SPOT_FACTOR_BOUNDS = (0.05, 20.0)


def track_2d(p: dict, t: Track2D) -> None:
    idx = np.asarray(p["sleepers"]) - 1
    t.sleeper["k_b"][idx] *= p["factor"]
    t.sleeper["k_sb"][idx] *= p["factor"]


def solid_3d(p: dict, s: Solid3D) -> None:
    """The support layers' elements in the bays of the spot's sleepers (x within half a
    spacing of each sleeper) and under the sleeper."""
    L = s.spacing
    factor = s.elements["modulus_factor"]
    for sleeper in p["sleepers"]:
        factor[s.support & (np.abs(s.centre[0] - (sleeper - 0.5) * L) <= L / 2 + 1e-9)] *= p["factor"]


def spot(sleepers: tuple[int, ...], factor: float):
    return Effect("support_stiffness_variation", {"sleepers": tuple(sleepers), "factor": float(factor)})


def spot_proposal(sleepers: tuple[int, ...], factor: float):
    """A spot found by the scan; theta = (ln factor)."""
    lo, hi = SPOT_FACTOR_BOUNDS
    f0 = float(np.clip(factor, lo * 1.01, hi / 1.01))
    return Proposal(f"sleepers {sleepers[0]}-{sleepers[-1]}", lambda th, sl=sleepers: spot(sl, math.exp(th[0])),
                    np.array([math.log(f0)]), np.array([math.log(lo)]), np.array([math.log(hi)]), family="spot")


def support_blocks(sensed: list[int]) -> list[tuple[int, ...]]:
    """Every run of 1-7 adjacent sleepers within the sensed span."""
    return [tuple(range(a, a + n)) for n in SPOT_LENGTHS for a in sensed if a + n - 1 <= sensed[-1]]


def scan(ctx) -> list:
    """Soft or hard spots of any extent from one run per sleeper.

    Halving one sleeper's support gives its response column; to first order a spot over
    sleepers a..b with factor f responds as (1 - f) / (1 - SPOT_BASIS_FACTOR) times the sum of
    their columns, so every run of 1-7 sleepers is screened by a linear fit (the nuisance
    factors profiled) without a run of its own. Returns (J, nuisance moves, proposal) per run,
    the factor from the fitted coefficient.
    """
    sl = sensed_sleepers(ctx.site, ctx.bundle)
    cols = {i: ctx.obj.residual(ctx.site.with_effects(spot((i,), SPOT_BASIS_FACTOR)), fixed_shift=True) - ctx.r_base
            for i in sl}
    out = []
    for block in support_blocks(sl):
        col = np.sum([cols[i] for i in block], axis=0)[:, None]
        J, coef, moves = ctx.columns(col, ctx.r_base, (-38.0, 1.9))  # factor in [0.05, 20]
        factor = 1.0 - (1.0 - SPOT_BASIS_FACTOR) * float(coef[0])
        out.append((J, moves, spot_proposal(block, factor)))
    return out


def _describe(p: dict) -> str:
    s = p["sleepers"]
    what = "soft" if p["factor"] < 1 else "hard"
    return f"{what} spot at sleepers {s[0]}-{s[-1]}: stiffness x {p['factor']:.2f}"


KIND = register(EffectKind(
    name="support_stiffness_variation",
    keys={"sleepers": KeySpec("-", 1, 10_000, "int_list", "ballasted sleeper numbers (i >= 1)"),
          "factor": KeySpec("-", 0.05, 20.0, "float", "multiplies ballast and subgrade stiffness there")},
    meaning="a soft (factor < 1) or hard (factor > 1) spot: ballast and subgrade stiffness scaled at some sleepers",
    receptance="lower (soft) or higher (hard) track resonance near the spot",
    time_history="locally larger (soft) or smaller (hard) sleeper and rail displacement, higher rail moment over "
                 "a soft spot",
    settlement="faster settlement next to a hard spot, load shed from a soft one",
    describe=_describe, magnitude_key="factor", location=sleepers_location,
    track_2d=track_2d, solid_3d=solid_3d,
    in_3d="the Young's moduli of the ballast, sub-ballast and first soil layer under those sleepers' bays",
    # extents differ little in the linear screening: refine three
    scan=scan, refine_n=3, repeatable=True, moved=sleepers_moved, cost_rank=2,
    near=lambda f, t, L: abs(float(np.mean(f["sleepers"])) - float(np.mean(t["sleepers"]))) <= 1.0,
))
