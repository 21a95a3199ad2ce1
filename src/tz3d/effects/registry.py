"""The effect registry: everything about one effect kind in one object, one module per kind.

Each module in :mod:`tz3d.effects.kinds` calls :func:`register` with an :class:`EffectKind`:
its keys, units and bounds (``tz-effects/1``), its meaning and signature (the catalogue), how
it changes the 2D model (the per-sleeper support), the 3D model (element moduli, contact
elements) or both (the wheel-rail path), what the diagnosis proposes and refines, which
channels can see it, and how reports word it. The assemblers, the diagnosis and the reports
ask :func:`kinds` / :func:`get` and hold no per-kind branches; docs/effects.md says how to add
a kind.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class KeySpec:
    unit: str
    low: float
    high: float
    kind: str = "float"  # float | int | int_list | float_list
    doc: str = ""


@dataclass
class Support2D:
    """The 2D model's ballasted-side properties, one entry per sleeper (``k_w``, ``c_w``: per bay
    between sleepers i and i + 1), that a kind's ``support_2d`` changes in place; ``x`` is each
    sleeper's distance from the transition [m]."""

    props: dict[str, np.ndarray]
    x: np.ndarray


@dataclass
class SolidElements:
    """The 3D model's per-element Young's modulus factors that a kind's ``solid_elements``
    multiplies, with what it needs to choose elements: each element's centre (3, ne), whether
    it lies in the layers a support effect changes under the sleepers (``support``), and the
    sleeper spacing."""

    factor: np.ndarray
    centre: np.ndarray
    support: np.ndarray
    spacing: float


@dataclass
class SolidContact:
    """The 3D model's sleeper-ballast contact elements (one per sleeper-bottom node) that a
    kind's ``solid_contact`` changes: normal stiffness and damping, initial gap, the node's
    tributary area and sleeper number."""

    k: np.ndarray
    c: np.ndarray
    gap: np.ndarray
    area: np.ndarray
    sleeper: np.ndarray


@dataclass(frozen=True)
class EffectKind:
    """One effect kind. Hooks left None mean the kind does not act there."""

    name: str
    keys: dict[str, KeySpec]
    # the catalogue: what it is, and how it shows in each kind of data
    meaning: str
    receptance: str
    time_history: str
    settlement: str
    describe: Callable[[dict], str]  # fitted parameters in plain words (reports)
    magnitude_key: str  # the one number a user quotes (first entry of a list)
    location: Callable[[dict], str] = lambda p: "-"  # where it is, for tables
    validate: Callable[[dict, str], str | None] | None = None  # cross-key check: an error message or None
    # the models
    support_2d: Callable[[dict, Support2D], None] | None = None
    solid_elements: Callable[[dict, SolidElements], None] | None = None
    solid_contact: Callable[[dict, SolidContact], None] | None = None
    irregularity: Callable[[dict], tuple[str, tuple]] | None = None  # ("rail_dips" | "wheel_oor", entry): both models
    in_3d: str = ""  # how the 3D model represents it; for a 2D device, why the 3D model refuses it
    refused_in_3d: bool = False
    # the diagnosis
    channels: tuple[str, ...] = ("receptance", "time_history")  # the channel kinds that can see it
    propose: Callable | None = None  # (site, bundle) -> [Proposal]: screened one by one
    scan: Callable | None = None  # (ScreenContext) -> [(J, nuisance moves, Proposal)]: a kind's own screening
    refine_n: int = 2  # screened proposals refined
    repeatable: bool = False  # local: may occur twice (a second void elsewhere)
    cost_rank: int = 99  # lower: costlier, scheduled first on Dask
    screened_by_default: bool = True  # in diagnose() without --kinds
    near: Callable[[dict, dict, float], bool] = lambda fitted, truth, spacing: True  # acceptance: at the truth's place
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def time_only(self) -> bool:
        return "receptance" not in self.channels

    def magnitude(self, p: dict) -> float:
        v = p[self.magnitude_key]
        return float(v[0] if isinstance(v, list | tuple) else v)


def sleepers_location(p: dict) -> str:
    """Where a kind located by ``sleepers`` is, for tables: "sleeper 5", "sleepers 6-8"."""
    s = p["sleepers"]
    return f"sleepers {s[0]}-{s[-1]}" if len(s) > 1 else f"sleeper {s[0]}"


_REGISTRY: dict[str, EffectKind] = {}


def register(kind: EffectKind) -> EffectKind:
    if kind.name in _REGISTRY and _REGISTRY[kind.name] is not kind:
        raise ValueError(f"effect kind {kind.name!r} is registered twice")
    _REGISTRY[kind.name] = kind
    global _ordered
    _ordered = None  # a kind registered later (a plug-in module) joins the catalogue
    return kind


_ordered: dict[str, EffectKind] | None = None


def _load() -> dict[str, EffectKind]:
    """Import every module of tz3d.effects.kinds once (each registers its kind), lazily, so that
    the parameter layer can name the kinds without importing the models; the kinds in the
    package's ORDER, then the others by name (whichever module was imported first)."""
    global _ordered
    if _ordered is None:
        pkg = importlib.import_module("tz3d.effects.kinds")
        for mod in pkgutil.iter_modules(pkg.__path__):
            importlib.import_module(f"{pkg.__name__}.{mod.name}")
        order = list(getattr(pkg, "ORDER", ()))
        names = sorted(_REGISTRY, key=lambda n: (order.index(n) if n in order else len(order), n))
        _ordered = {n: _REGISTRY[n] for n in names}
    return _ordered


def kinds() -> dict[str, EffectKind]:
    """Every registered kind, in catalogue order."""
    return _load()


def get(name: str) -> EffectKind:
    ks = kinds()
    if name not in ks:
        raise KeyError(f"unknown effect kind {name!r}; allowed kinds: {', '.join(ks)}")
    return ks[name]


class KeysByKind(Mapping):
    """kind -> {key: KeySpec}, read from the registry when first used."""

    def __getitem__(self, name: str) -> dict[str, KeySpec]:
        return kinds()[name].keys

    def __iter__(self) -> Iterator[str]:
        return iter(kinds())

    def __len__(self) -> int:
        return len(kinds())
