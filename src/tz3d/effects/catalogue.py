"""What each effect is physically and how it shows in data (its signature), as text."""

from __future__ import annotations

from tz3d.params.contract import kinds


def describe_effects() -> str:
    lines = []
    for kind in kinds().values():
        lines.append(f"{kind.name}: {kind.meaning}")
        for key, spec in kind.keys.items():
            lines.append(f"    {key} [{spec.unit}] in [{spec.low:g}, {spec.high:g}]: {spec.doc}")
        lines.append(f"    receptance: {kind.receptance}")
        lines.append(f"    time histories: {kind.time_history}")
        lines.append(f"    settlement: {kind.settlement}")
        lines.append(f"    3D model: {kind.in_3d}")
    return "\n".join(lines)
