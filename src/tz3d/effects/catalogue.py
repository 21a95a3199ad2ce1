"""What each effect is physically and how it shows in data (its signature)."""

from __future__ import annotations

from dataclasses import dataclass

from tz3d.params.effects import EFFECT_KEYS


@dataclass(frozen=True)
class EffectInfo:
    kind: str
    meaning: str
    receptance: str
    time_history: str
    settlement: str


CATALOGUE: dict[str, EffectInfo] = {e.kind: e for e in [
    EffectInfo("voided_sleepers",
               "a gap between sleeper and ballast (hanging sleeper): the support carries nothing until the gap closes",
               "unloaded track: that sleeper hangs from the rail, the track is softer there, the rail-pad peak shifts down",
               "larger sleeper displacement at the sleeper (about the gap) with a flat-topped shape; load goes to the neighbours",
               "the neighbours settle faster; the voided sleeper itself settles less until the gap closes"),
    EffectInfo("ballast_shear_coupling",
               "shear spring and damper between adjacent ballast masses (interlocking of ballast granules)",
               "higher k_w lowers the point receptance below ~400 Hz and damps the 105 Hz substructure mode",
               "smaller sleeper displacement, about the same sleeper-ballast force",
               "more differential settlement near the transition"),
    EffectInfo("support_stiffness_variation",
               "a soft (factor < 1) or hard (factor > 1) spot: ballast and subgrade stiffness scaled at some sleepers",
               "lower (soft) or higher (hard) track resonance near the spot",
               "locally larger (soft) or smaller (hard) sleeper and rail displacement, higher rail moment over a soft spot",
               "faster settlement next to a hard spot, load shed from a soft one"),
    EffectInfo("under_sleeper_pads",
               "elastic pads in series with the ballast spring under every sleeper",
               "softer track: the track resonance moves down, sleeper-ballast transmissibility falls at high frequency",
               "larger sleeper displacement, lower and wider sleeper-ballast force peaks",
               "lower forces, less settlement"),
    EffectInfo("wheel_out_of_roundness",
               "a periodic radial irregularity (polygon) of one wheel",
               "none (the hammer test has no wheel)",
               "a periodic wheel-rail force at speed / wavelength, strongest under that wheel, felt in the rail moment",
               "more settlement where the force peaks fall"),
    EffectInfo("rail_irregularity",
               "a smooth (cosine-shaped) dip in the rail level, positive depth downward",
               "none (a geometry defect, the unloaded track is unchanged)",
               "a wheel-rail force excursion (unloading then impact) as each wheel crosses the dip, larger moments and "
               "sleeper forces right after it",
               "a local settlement peak behind the dip that deepens it"),
]}


def describe_effects() -> str:
    lines = []
    for kind, info in CATALOGUE.items():
        lines.append(f"{kind}: {info.meaning}")
        for key, spec in EFFECT_KEYS[kind].items():
            lines.append(f"    {key} [{spec.unit}] in [{spec.low:g}, {spec.high:g}]: {spec.doc}")
        lines.append(f"    receptance: {info.receptance}")
        lines.append(f"    time histories: {info.time_history}")
        lines.append(f"    settlement: {info.settlement}")
    return "\n".join(lines)
