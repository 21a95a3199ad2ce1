"""A hanging sleeper: a gap between sleeper and ballast."""

from __future__ import annotations

import numpy as np

from tz3d.effects.proposals import Proposal, scaled, sensed_sleepers
from tz3d.params import Effect
from tz3d.params.contract import EffectKind, KeySpec, Solid3D, Track2D, register, sleepers_location, sleepers_moved


def track_2d(p: dict, t: Track2D) -> None:
    for sleeper, gap in zip(p["sleepers"], p["gaps_m"], strict=True):
        t.sleeper["gap"][sleeper - 1] += gap


def solid_3d(p: dict, s: Solid3D) -> None:
    for sleeper, gap in zip(p["sleepers"], p["gaps_m"], strict=True):
        s.contact["gap"][s.contact_sleeper == sleeper] += gap  # every contact node under that sleeper


def propose(site, bundle):
    """One proposal per sleeper of the sensed span; theta = (gap [mm])."""
    def make(s: int):
        return lambda th: Effect("voided_sleepers", {"sleepers": (s,), "gaps_m": (float(th[0]) * 1e-3,)})

    th0 = np.array([1.0])
    return [Proposal(f"sleeper {s}", make(s), th0, np.array([0.01]), np.array([10.0]), (th0,), (0.05, 8.0),
                     scaled(th0, 0)) for s in sensed_sleepers(site, bundle)]


def validate(p: dict, where: str) -> str | None:
    if len(p["sleepers"]) != len(p["gaps_m"]):
        return (f"{where} (voided_sleepers): 'gaps_m' needs one value per sleeper "
                f"({len(p['sleepers'])} sleepers, {len(p['gaps_m'])} gaps)")
    return None


KIND = register(EffectKind(
    name="voided_sleepers",
    keys={"sleepers": KeySpec("-", 1, 10_000, "int_list", "ballasted sleeper numbers (i >= 1)"),
          "gaps_m": KeySpec("m", 0.0, 0.01, "float_list", "gap between sleeper and ballast, one per sleeper")},
    meaning="a gap between sleeper and ballast (hanging sleeper): the support carries nothing until the gap closes",
    receptance="unloaded track: that sleeper hangs from the rail, the track is softer there, the rail-pad peak "
               "shifts down",
    time_history="larger sleeper displacement at the sleeper (about the gap) with a flat-topped shape; load goes "
                 "to the neighbours",
    settlement="the neighbours settle faster; the voided sleeper itself settles less until the gap closes",
    describe=lambda p: ", ".join(f"sleeper {s}: gap {g * 1e3:.2f} mm" for s, g in zip(p["sleepers"], p["gaps_m"],
                                                                                    strict=True)),
    magnitude_key="gaps_m", location=sleepers_location, validate=validate,
    track_2d=track_2d, solid_3d=solid_3d,
    in_3d="the initial gap of every contact element under the sleeper",
    propose=propose, repeatable=True, moved=sleepers_moved, cost_rank=3,
    near=lambda f, t, L: abs(float(np.mean(f["sleepers"])) - float(np.mean(t["sleepers"]))) <= 1.0,
))
