"""Declarative parameter fields: unit, bounds and meaning live beside each value.

Every model quantity a user can set is a dataclass field built with :func:`quantity`.
One generic validator reads the metadata, so an error always names the file, the
key and the allowed range.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any


class SiteError(ValueError):
    """Invalid site input; the message names file, key and allowed range."""


def quantity(
    default: Any,
    unit: str,
    doc: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
) -> Any:
    """A validated scalar field (SI unit, closed range [low, high] unless ``low_open``)."""
    return dataclasses.field(
        default=default,
        metadata={"unit": unit, "doc": doc, "low": low, "high": high, "low_open": low_open},
    )


def choice(default: str, choices: tuple[str, ...], doc: str) -> Any:
    """A string field restricted to ``choices``."""
    return dataclasses.field(default=default, metadata={"unit": "-", "doc": doc, "choices": choices})


def describe_range(meta: dict) -> str:
    if meta.get("boolean"):
        return "{true, false}"
    if "choices" in meta:
        return "{" + ", ".join(meta["choices"]) + "}"
    low, high = meta.get("low"), meta.get("high")
    left = "(" if meta.get("low_open") else "["
    lo = "-inf" if low is None else f"{low:g}"
    hi = "inf" if high is None else f"{high:g}"
    return f"{left}{lo}, {hi}]"


def check_value(value: Any, meta: dict, where: str) -> None:
    """Raise :class:`SiteError` if ``value`` (scalar or list) is outside the field's range."""
    values = value if isinstance(value, list | tuple) else [value]
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | float):
            continue
        low, high = meta.get("low"), meta.get("high")
        bad = not math.isfinite(v)
        if low is not None:
            bad |= v <= low if meta.get("low_open") else v < low
        if high is not None:
            bad |= v > high
        if bad:
            raise SiteError(
                f"{where} = {v!r} is outside the allowed range {describe_range(meta)} "
                f"{meta.get('unit', '')}".rstrip()
            )


def build_section(cls: type, table: dict, where: str) -> Any:
    """Build dataclass ``cls`` from a TOML table, rejecting unknown keys and bad values."""
    if not isinstance(table, dict):
        raise SiteError(f"{where} must be a table")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(known))
    retired = [k for k in unknown if k in getattr(cls, "RETIRED", {})]
    if retired:
        raise SiteError(f"{where}: key {retired[0]!r} was {cls.RETIRED[retired[0]]}")
    if unknown:
        raise SiteError(f"{where}: unknown key {unknown[0]!r}; allowed keys: {', '.join(known)}")
    kwargs = {}
    for name, value in table.items():
        f = known[name]
        if isinstance(f.default, bool):
            if not isinstance(value, bool):
                raise SiteError(f"{where}.{name} must be true or false, got {value!r}")
        elif isinstance(f.default, float | int):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise SiteError(f"{where}.{name} must be a number, got {value!r}")
            value = float(value) if isinstance(f.default, float) else value
        elif "choices" in f.metadata:
            if value not in f.metadata["choices"]:
                raise SiteError(f"{where}.{name} = {value!r} is not one of {describe_range(f.metadata)}")
        elif isinstance(f.default, tuple) or f.default_factory is not dataclasses.MISSING:
            if not isinstance(value, list):
                raise SiteError(f"{where}.{name} must be a list, got {value!r}")
            value = tuple(value)
        check_value(value, f.metadata, f"{where}.{name}")
        kwargs[name] = value
    return cls(**kwargs)


def section_to_dict(obj: Any) -> dict:
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def section_docs(cls: type) -> list[tuple[str, Any, str, str, str]]:
    """(key, default, unit, range, meaning) rows for documentation."""
    rows = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        rows.append((f.name, default, f.metadata.get("unit", ""), describe_range(f.metadata),
                     f.metadata.get("doc", "")))
    return rows
