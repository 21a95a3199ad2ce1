"""Effect tables of a site file (vocabulary ``tz-effects/1``, see docs/effects.md).

An effect is a piece of physics a baseline model may lack. Each kind declares its keys,
units and bounds in its module of :mod:`tz3d.effects.kinds` (the registry); here a site
file's tables are validated against them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tz3d.params.contract import KeysByKind, KeySpec, get
from tz3d.params.fields import SiteError

__all__ = ["EFFECT_KEYS", "Effect", "KeySpec", "parse_effect"]


# kind -> {key: KeySpec}, from the effect registry (one module per kind in tz3d/effects/kinds/).
# Bounds are the physically meaningful ranges the diagnosis fits within.
EFFECT_KEYS = KeysByKind()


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
    check = get(kind).validate
    if check is not None and (msg := check(params, where)) is not None:
        raise SiteError(msg)
    return Effect(kind, params)
