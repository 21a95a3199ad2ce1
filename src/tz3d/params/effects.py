"""Effect tables of a site file (vocabulary ``tz-effects/1``, see docs/effects.md).

An effect is a piece of physics a baseline model may lack. Here each kind declares its
keys, units and bounds; :mod:`tz3d.effects` explains each kind and applies it to a model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from tz3d.params.fields import SiteError


@dataclass(frozen=True)
class KeySpec:
    unit: str
    low: float
    high: float
    kind: str = "float"  # float | int | int_list | float_list
    doc: str = ""


# kind -> {key: KeySpec}. Bounds are the physically meaningful ranges the diagnosis fits within.
EFFECT_KEYS: dict[str, dict[str, KeySpec]] = {
    "voided_sleepers": {
        "sleepers": KeySpec("-", 1, 10_000, "int_list", "ballasted sleeper numbers (i >= 1)"),
        "gaps_m": KeySpec("m", 0.0, 0.01, "float_list", "gap between sleeper and ballast, one per sleeper"),
    },
    "ballast_shear_coupling": {
        "k_w_n_per_m": KeySpec("N/m", 0.0, 1e9, "float", "shear spring between adjacent ballast masses"),
        "c_w_ns_per_m": KeySpec("N s/m", 0.0, 1e6, "float", "shear damper between adjacent ballast masses"),
    },
    "support_stiffness_variation": {
        "sleepers": KeySpec("-", 1, 10_000, "int_list", "ballasted sleeper numbers (i >= 1)"),
        "factor": KeySpec("-", 0.05, 20.0, "float", "multiplies ballast and subgrade stiffness there"),
    },
    "under_sleeper_pads": {
        "k_n_per_m": KeySpec("N/m", 1e6, 1e10, "float", "pad stiffness per sleeper (half track), in series with k_b"),
        "c_ns_per_m": KeySpec("N s/m", 0.0, 1e7, "float", "pad damping per sleeper"),
    },
    "wheel_out_of_roundness": {
        "wheel": KeySpec("-", 1, 4, "int", "wheel number, 1 = leading wheel"),
        "wavelength_m": KeySpec("m", 0.05, 3.2, "float", "wavelength along the tread (<= circumference)"),
        "amplitude_m": KeySpec("m", 0.0, 0.002, "float", "radial amplitude"),
        "phase_rad": KeySpec("rad", -2 * math.pi, 2 * math.pi, "float", "phase at the start of the run"),
    },
    "rail_irregularity": {
        "center_x_m": KeySpec("m", -1e4, 1e4, "float", "centre of the dip along the track"),
        "length_m": KeySpec("m", 0.05, 50.0, "float", "length of the cosine-shaped dip"),
        "depth_m": KeySpec("m", -0.01, 0.01, "float", "depth of the dip, positive downward"),
    },
}


@dataclass(frozen=True)
class Effect:
    """One ``[[effects]]`` table: a kind and its parameters (SI units)."""

    kind: str
    parameters: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, **{k: (list(v) if isinstance(v, tuple) else v)
                                      for k, v in self.parameters.items()}}


def parse_effect(table: dict, where: str) -> Effect:
    """Validate one effect table against :data:`EFFECT_KEYS`."""
    if not isinstance(table, dict) or "kind" not in table:
        raise SiteError(f"{where} needs a 'kind'; allowed kinds: {', '.join(EFFECT_KEYS)}")
    kind = table["kind"]
    if kind not in EFFECT_KEYS:
        raise SiteError(f"{where}.kind = {kind!r} is unknown; allowed kinds: {', '.join(EFFECT_KEYS)}")
    spec = EFFECT_KEYS[kind]
    given = {k: v for k, v in table.items() if k != "kind"}
    unknown = sorted(set(given) - set(spec))
    if unknown:
        raise SiteError(f"{where} ({kind}): unknown key {unknown[0]!r}; allowed keys: {', '.join(spec)}")
    missing = sorted(set(spec) - set(given))
    if missing:
        raise SiteError(f"{where} ({kind}): missing key {missing[0]!r}")
    params: dict[str, Any] = {}
    for key, ks in spec.items():
        value = given[key]
        items = value if ks.kind.endswith("list") else [value]
        if ks.kind.endswith("list") and (not isinstance(value, list) or not value):
            raise SiteError(f"{where}.{key} ({kind}) must be a non-empty list")
        for v in items:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise SiteError(f"{where}.{key} ({kind}) must hold numbers, got {v!r}")
            if ks.kind.startswith("int") and int(v) != v:
                raise SiteError(f"{where}.{key} ({kind}) must hold integers, got {v!r}")
            if not (ks.low <= v <= ks.high):
                raise SiteError(
                    f"{where}.{key} ({kind}) = {v!r} is outside the allowed range "
                    f"[{ks.low:g}, {ks.high:g}] {ks.unit}"
                )
        if ks.kind == "int_list":
            params[key] = tuple(int(v) for v in value)
        elif ks.kind == "float_list":
            params[key] = tuple(float(v) for v in value)
        elif ks.kind == "int":
            params[key] = int(value)
        else:
            params[key] = float(value)
    if kind == "voided_sleepers" and len(params["sleepers"]) != len(params["gaps_m"]):
        raise SiteError(f"{where} (voided_sleepers): 'gaps_m' needs one value per sleeper "
                        f"({len(params['sleepers'])} sleepers, {len(params['gaps_m'])} gaps)")
    return Effect(kind, params)
