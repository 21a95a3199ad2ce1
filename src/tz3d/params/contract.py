"""The effect contract: what an effect kind is, the per-element property tables of both models
that a kind may change, and the registry that holds the kinds. This module imports no other
tz3d code, so that every layer (the parameters, the models, the diagnosis, a user's plug-in)
can stand on it.

A kind is an :class:`EffectKind` passed to :func:`register`. The built-in kinds are the modules
of ``tz3d.effects.kinds``; a user's kinds come from a file of their own (``--effects PATH.py``
on the command line, or ``TZ3D_EFFECTS=PATH.py[:PATH2.py]`` in the environment, which the
diagnosis's worker processes inherit) or from an installed package's ``tz3d.effects`` entry
point. docs/effects.md, "Adding an effect", and ``examples/add_your_own_effect.py`` show one.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import pkgutil
import sys
import types
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import numpy as np

BUILTIN_KINDS = "tz3d.effects.kinds"  # the package whose modules register the catalogue's kinds
ENTRY_POINT_GROUP = "tz3d.effects"  # an installed package's kinds: a module (or callable) per entry
ENV_VAR = "TZ3D_EFFECTS"  # user kind files, os.pathsep-separated


@dataclass(frozen=True)
class KeySpec:
    """One key of an effect table: unit, bounds (SI), type and meaning."""

    unit: str
    low: float
    high: float
    kind: str = "float"  # float | int | int_list | float_list
    doc: str = ""


# ---------------------------------------------------------------------------------------------
# The property tables: every per-element property of both models that a kind may change.


@dataclass(frozen=True)
class Property:
    """One row of the documented property table (docs/effects.md, "What a kind may change")."""

    model: str  # "2d" | "3d"
    table: str  # the table's attribute on Track2D / Solid3D
    name: str
    unit: str
    per: str  # what one entry belongs to
    level: str  # where in the structure it acts (LEVELS)
    doc: str


# where in the structure a property acts, top to bottom; the "unexplained" report speaks of these
LEVELS = {
    "vehicle": "the vehicle and the wheel-rail contact (periodic in a wheel's passage)",
    "rail": "the rail itself (its level: dips and bumps; its bending stiffness and mass)",
    "rail_sleeper": "between rail and sleeper (rail pads, fastenings)",
    "sleeper": "the sleeper itself (its mass)",
    "under_sleeper": "under the sleeper (ballast, subgrade, their coupling, under-sleeper pads, voids)",
    "slab": "the slab's layers (top blocks, block pads, base slab, bed)",
    "measurement": "the measurement (a sensor's offset, scale or time shift)",
}

PROPERTIES: tuple[Property, ...] = (
    Property("2d", "sleeper", "k_rp", "N/m", "ballasted sleeper", "rail_sleeper", "rail pad stiffness"),
    Property("2d", "sleeper", "c_rp", "N s/m", "ballasted sleeper", "rail_sleeper", "rail pad damping"),
    Property("2d", "sleeper", "m_s", "kg", "ballasted sleeper", "sleeper", "sleeper mass (half track)"),
    Property("2d", "sleeper", "k_usp", "N/m", "ballasted sleeper", "under_sleeper",
             "under-sleeper pad stiffness (0: no pad)"),
    Property("2d", "sleeper", "c_usp", "N s/m", "ballasted sleeper", "under_sleeper", "under-sleeper pad damping"),
    Property("2d", "sleeper", "k_b", "N/m", "ballasted sleeper", "under_sleeper", "ballast stiffness (bilinear)"),
    Property("2d", "sleeper", "c_b", "N s/m", "ballasted sleeper", "under_sleeper", "ballast damping"),
    Property("2d", "sleeper", "gap", "m", "ballasted sleeper", "under_sleeper",
             "initial gap between sleeper and ballast (a void)"),
    Property("2d", "sleeper", "m_b", "kg", "ballasted sleeper", "under_sleeper", "ballast mass"),
    Property("2d", "sleeper", "k_sb", "N/m", "ballasted sleeper", "under_sleeper", "subgrade stiffness"),
    Property("2d", "sleeper", "c_sb", "N s/m", "ballasted sleeper", "under_sleeper", "subgrade damping"),
    Property("2d", "bay", "k_w", "N/m", "bay between ballasted sleepers i and i + 1", "under_sleeper",
             "shear spring between ballast masses"),
    Property("2d", "bay", "c_w", "N s/m", "bay between ballasted sleepers i and i + 1", "under_sleeper",
             "shear damper between ballast masses"),
    Property("2d", "railseat", "k_rp", "N/m", "slab rail seat", "rail_sleeper", "rail pad stiffness"),
    Property("2d", "railseat", "c_rp", "N s/m", "slab rail seat", "rail_sleeper", "rail pad damping"),
    Property("2d", "block", "ei", "N m^2", "top block", "slab", "top-block bending stiffness"),
    Property("2d", "block", "m", "kg/m", "top block", "slab", "top-block mass per length"),
    Property("2d", "block", "k_bp", "N/m^3", "top block", "slab", "block pad bed modulus"),
    Property("2d", "block", "c_bp", "N s/m^2", "top block", "slab", "block pad damping per length"),
    Property("2d", "base", "ei", "N m^2", "base-slab beam element", "slab", "base-slab bending stiffness"),
    Property("2d", "base", "m", "kg/m", "base-slab beam element", "slab", "base-slab mass per length"),
    Property("2d", "bed", "k_f", "N/m^3", "base-slab node", "slab", "foundation (Winkler) bed modulus"),
    Property("2d", "bed", "c_f", "N s/m^2", "base-slab node", "slab", "foundation damping per length"),
    Property("2d", "bed", "m_f", "kg/m", "base-slab node", "slab",
             "soil mass moving with the base slab per length (inertia only)"),
    Property("3d", "elements", "modulus_factor", "-", "hexahedron", "under_sleeper",
             "factor on the element's Young's modulus (every layer; the slab's concrete too)"),
    Property("3d", "contact", "k", "N/m", "sleeper-bottom node", "under_sleeper", "contact normal stiffness"),
    Property("3d", "contact", "c", "N s/m", "sleeper-bottom node", "under_sleeper", "contact normal damping"),
    Property("3d", "contact", "gap", "m", "sleeper-bottom node", "under_sleeper", "initial contact gap (a void)"),
    Property("3d", "rail_pads", "k", "N/m", "rail seat (ballasted and slab)", "rail_sleeper", "rail pad stiffness"),
    Property("3d", "rail_pads", "c", "N s/m", "rail seat (ballasted and slab)", "rail_sleeper", "rail pad damping"),
)


class PropertyTable(Mapping):
    """Named arrays of one length (one entry per element of a kind), changed in place by a kind.

    Reading or writing a name the table does not have raises a KeyError that names it and the
    table's names (a kind reaching a property the models do not expose); an array may be
    changed in place or replaced by one of the same shape.
    """

    def __init__(self, where: str, arrays: dict[str, np.ndarray], x: np.ndarray | None = None):
        self._where = where
        self._arrays = {k: np.asarray(v, dtype=float).copy() for k, v in arrays.items()}
        self.x = x  # where each entry sits along the track [m] (distance from the transition), if it has a place

    def _unknown(self, name: str) -> KeyError:
        return KeyError(f"{self._where} has no property {name!r}; it has: {', '.join(self._arrays)} "
                        "(docs/effects.md, 'What a kind may change')")

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._arrays:
            raise self._unknown(name)
        return self._arrays[name]

    def __setitem__(self, name: str, value) -> None:
        if name not in self._arrays:
            raise self._unknown(name)
        value = np.broadcast_to(np.asarray(value, dtype=float), self._arrays[name].shape)
        self._arrays[name] = value.copy()

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)


def property_table(model: str, table: str, arrays: dict[str, np.ndarray], x=None) -> PropertyTable:
    """A model's table ``table`` with the arrays of its documented properties, in PROPERTIES order."""
    names = [p.name for p in PROPERTIES if p.model == model and p.table == table]
    assert list(arrays) == names, (model, table, list(arrays), names)  # the documented table is the table
    return PropertyTable(f"the {model.upper()} table {table!r}", arrays, x)


@dataclass
class Track2D:
    """The 2D model's per-element properties (PROPERTIES, model "2d"), changed in place by a
    kind's ``track_2d``. ``sleeper``: ballasted sleepers 1..Ns (x: distance of each from the
    transition); ``bay``: the Ns - 1 bays between them; ``railseat``: slab rail seats -Nr..-1;
    ``block``: slab top blocks from the slab end to the transition; ``base``: base-slab beam
    elements, ``bed``: base-slab nodes (the same order; x < 0 on the slab side)."""

    sleeper: PropertyTable
    bay: PropertyTable
    railseat: PropertyTable
    block: PropertyTable
    base: PropertyTable
    bed: PropertyTable

    @classmethod
    def from_arrays(cls, tables: dict[str, tuple[dict[str, np.ndarray], np.ndarray | None]]) -> Track2D:
        return cls(**{name: property_table("2d", name, arrays, x) for name, (arrays, x) in tables.items()})


@dataclass
class Solid3D:
    """The 3D model's per-element properties (PROPERTIES, model "3d"), changed in place by a
    kind's ``solid_3d``, with what a kind needs to choose elements: each hexahedron's centre
    (3, ne) and material name, which of them lie in the support layers under the sleepers
    (``support``: ballast, sub-ballast and the first soil layer within half a sleeper length of
    the track's centre line), the contact nodes' tributary areas and sleeper numbers, the rail
    seats' sleeper numbers, and the sleeper spacing."""

    elements: PropertyTable
    contact: PropertyTable
    rail_pads: PropertyTable
    centre: np.ndarray
    material: np.ndarray
    support: np.ndarray
    contact_area: np.ndarray
    contact_sleeper: np.ndarray
    rail_pad_sleeper: np.ndarray
    spacing: float


# ---------------------------------------------------------------------------------------------
# The effect kind


@dataclass(frozen=True)
class EffectKind:
    """One effect kind. Hooks left None mean the kind does not act there.

    ``track_2d(parameters, Track2D)`` and ``solid_3d(parameters, Solid3D)`` change the models'
    property tables in place; ``irregularity(parameters)`` returns ("rail_dips" | "wheel_oor",
    entry) for the wheel-rail path, which both models share.
    """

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
    track_2d: Callable[[dict, Track2D], None] | None = None
    solid_3d: Callable[[dict, Solid3D], None] | None = None
    irregularity: Callable[[dict], tuple[str, tuple]] | None = None
    in_3d: str = ""  # how the 3D model represents it; for a 2D device, why the 3D model refuses it
    refused_in_3d: bool = False
    level: str = "under_sleeper"  # where in the structure it acts (LEVELS)
    # the diagnosis
    channels: tuple[str, ...] = ("receptance", "time_history")  # the channel kinds that can see it
    propose: Callable | None = None  # (site, bundle) -> [Proposal]: screened one by one
    scan: Callable | None = None  # (ScreenContext) -> [(J, nuisance moves, Proposal)]: a kind's own screening
    refine_n: int = 2  # screened proposals refined
    # (parameters, parameters) -> bool: two screened proposals are different modes of the misfit;
    # given, the refinement starts from the best of up to refine_n modes, not the best's neighbours
    distinct: Callable[[dict, dict], bool] | None = None
    repeatable: bool = False  # local: may occur twice (a second void elsewhere)
    # (parameters, step, sleeper spacing [m]) -> the parameters moved ``step`` places along the
    # track (a sleeper each, or half a spacing for a kind placed by x), or None where that leaves
    # the track: the 3D stage of a diagnosis screens a candidate's place with it
    moved: Callable[[dict, int, float], dict | None] | None = None
    periodic: bool = False  # its signature is periodic: a time history may count by its best frequency band
    cost_rank: int = 99  # lower: costlier, scheduled first on Dask
    screened_by_default: bool = True  # in diagnose() without --kinds
    near: Callable[[dict, dict, float], bool] = lambda fitted, truth, spacing: True  # acceptance: at the truth's place
    source: str = "tz3d"  # where it was registered from (a user's file, a package)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def time_only(self) -> bool:
        return "receptance" not in self.channels

    @property
    def acts_in_3d(self) -> bool:
        return not self.refused_in_3d and (self.solid_3d is not None or self.irregularity is not None)

    def magnitude(self, p: dict) -> float:
        v = p[self.magnitude_key]
        return float(v[0] if isinstance(v, list | tuple) else v)


def sleepers_location(p: dict) -> str:
    """Where a kind located by ``sleepers`` is, for tables: "sleeper 5", "sleepers 6-8"."""
    s = p["sleepers"]
    return f"sleepers {s[0]}-{s[-1]}" if len(s) > 1 else f"sleeper {s[0]}"


def sleepers_moved(p: dict, step: int, spacing: float) -> dict | None:
    """A kind placed by ``sleepers`` moved ``step`` sleepers along the track (None before sleeper 1;
    past the last one the site's validation refuses it)."""
    s = [int(i) + step for i in p["sleepers"]]
    return None if min(s) < 1 else {**p, "sleepers": s}


# ---------------------------------------------------------------------------------------------
# The registry


class EffectsFileError(ValueError):
    """A user's effect file cannot be loaded (names the file and why)."""


_REGISTRY: dict[str, EffectKind] = {}
_ordered: dict[str, EffectKind] | None = None
_loading_from: list[str] = []  # the file or package whose import is registering kinds now
_loaded_files: set[str] = set()


def register(kind: EffectKind) -> EffectKind:
    """Add a kind to the catalogue (a module's top level calls it once)."""
    global _ordered
    if not isinstance(kind, EffectKind):
        raise TypeError(f"register() takes an EffectKind, got {type(kind).__name__}")
    if _loading_from and kind.source == "tz3d":
        kind = replace(kind, source=_loading_from[-1])
    old = _REGISTRY.get(kind.name)
    if old is not None and old is not kind and (old.source != kind.source or kind.source == "tz3d"):
        raise ValueError(f"effect kind {kind.name!r} is registered twice ({old.source} and {kind.source})")
    if kind.level not in LEVELS:
        raise ValueError(f"effect kind {kind.name!r}: level {kind.level!r} is not one of {', '.join(LEVELS)}")
    _REGISTRY[kind.name] = kind
    _ordered = None  # a kind registered later (a plug-in) joins the catalogue
    return kind


def load_effects_file(path: str | os.PathLike) -> list[str]:
    """Import a user's effect file (it calls :func:`register`); returns the kinds it added.
    Loading the same file twice is a no-op."""
    p = Path(path).expanduser().resolve()
    if str(p) in _loaded_files:
        return []
    if not p.is_file():
        raise EffectsFileError(f"--effects {path}: no such file")
    if p.suffix != ".py":
        raise EffectsFileError(f"--effects {path}: an effect file is a Python module (.py)")
    _load_builtin()  # a user's kind may not take a built-in name
    before = dict(_REGISTRY)
    # one module name per file in every process (Dask's workers load the same files by TZ3D_EFFECTS)
    digest = hashlib.sha1(str(p).encode()).hexdigest()[:12]
    spec = importlib.util.spec_from_file_location(f"tz3d_user_effects_{p.stem}_{digest}", p)
    module = importlib.util.module_from_spec(spec)
    _loading_from.append(str(p))
    try:
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)
    except Exception as exc:
        sys.modules.pop(spec.name, None)
        raise EffectsFileError(f"--effects {path}: loading it failed: {type(exc).__name__}: {exc}") from exc
    finally:
        _loading_from.pop()
    _loaded_files.add(str(p))
    added = sorted(n for n, k in _REGISTRY.items() if k is not before.get(n))  # new, or re-registered by it
    if not added:
        raise EffectsFileError(f"--effects {path}: the file registered no effect kind "
                               "(call tz3d.effects.register(EffectKind(...)) at its top level)")
    return added


def use_effects_files(paths) -> list[str]:
    """Load user effect files and add them to ``TZ3D_EFFECTS`` so that worker processes load them
    too; returns the kinds added."""
    paths = [str(Path(p).expanduser().resolve()) for p in paths]
    added = [name for p in paths for name in load_effects_file(p)]
    known = [p for p in os.environ.get(ENV_VAR, "").split(os.pathsep) if p]
    os.environ[ENV_VAR] = os.pathsep.join(dict.fromkeys(known + paths))
    return added


_builtin_loaded = False


def _load_builtin() -> None:
    global _builtin_loaded
    if _builtin_loaded:
        return
    _builtin_loaded = True
    pkg = importlib.import_module(BUILTIN_KINDS)
    for mod in pkgutil.iter_modules(pkg.__path__):
        importlib.import_module(f"{pkg.__name__}.{mod.name}")


def _load() -> dict[str, EffectKind]:
    """The built-in kinds, then the installed packages' entry points, then the files named in
    TZ3D_EFFECTS, once; the kinds in the built-in package's ORDER first, then the others by name."""
    global _ordered
    if _ordered is None:
        _load_builtin()
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            _loading_from.append(f"entry point {ep.name} ({ep.value})")
            try:
                loaded = ep.load()
                if callable(loaded) and not isinstance(loaded, types.ModuleType):
                    loaded()
            finally:
                _loading_from.pop()
        for p in os.environ.get(ENV_VAR, "").split(os.pathsep):
            if p:
                load_effects_file(p)
        order = list(getattr(importlib.import_module(BUILTIN_KINDS), "ORDER", ()))
        names = sorted(_REGISTRY, key=lambda n: (order.index(n) if n in order else len(order), n))
        _ordered = {n: _REGISTRY[n] for n in names}
    return _ordered


def kinds() -> dict[str, EffectKind]:
    """Every registered kind, in catalogue order."""
    return _load()


def get(name: str) -> EffectKind:
    ks = kinds()
    if name not in ks:
        raise KeyError(f"unknown effect kind {name!r}; allowed kinds: {', '.join(ks)} (a kind of your own: "
                       f"--effects PATH.py or {ENV_VAR})")
    return ks[name]


class KeysByKind(Mapping):
    """kind -> {key: KeySpec}, read from the registry when first used."""

    def __getitem__(self, name: str) -> dict[str, KeySpec]:
        return kinds()[name].keys

    def __iter__(self) -> Iterator[str]:
        return iter(kinds())

    def __len__(self) -> int:
        return len(kinds())
