"""The model registry's interface: what a model (the reduced 2D model, the 3D solid-FE model)
tells the layers above it, so that they ask the registry instead of testing model names.

Each model package registers one :class:`ModelEntry` (``tz3d/track2d/model.py``,
``tz3d/fe3d/model.py``); :func:`model` returns it by name and :func:`model_names` lists them.
This module imports no other tz3d code; the built-in models are found by name, as the effect
kinds are.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field

BUILTIN_MODELS = ("tz3d.track2d.model", "tz3d.fe3d.model")  # modules that register the built-in models


@dataclass(frozen=True)
class ModelEntry:
    """One model: how to build it and what it can do.

    - ``assemble(site, progress)``: the site's TrackSystem;
    - ``frequencies(site)``: its receptance sweep; ``reduced_sweep_from``: above this many
      frequencies the sweep uses the reduced-order model (None: always direct solves);
    - ``own_time_step``: a pass-by runs at the model's own time step (the site's), not at a
      caller's coarser one (the diagnosis's fidelity);
    - ``receptance_limit(site)``: at most this many frequencies per receptance channel in a
      comparison (None: the caller's);
    - ``settlement_law``: "threshold" (Eqs. 7-9, the 2D loop) or "stress_based" (Eqs. 14-15);
    - ``calibration``: "nelder_mead" (the source's, on model runs) or "exact_gradient";
    - ``refits_ranking``: the diagnosis ranks with the 2D model and refits its best candidates
      in this one;
    - ``nuisance_counterparts``: a 2D nuisance key ("section.key") -> this model's keys
      (None: the same keys);
    - ``passby_frames``, ``always_plots``, ``renders``: what a run writes by default;
    - ``revision_label``: added to the site's name in the comparison history;
    - ``static_fields(system, u)``: (variables, coordinates, attributes) the gravity state adds
      (the 3D model: every node's displacement, every element's p_ini, q_ini; None: nothing);
    - ``outputs``: result variables beyond the shared schema;
    - ``resolution(site, system)``: the highest frequency the discretisation resolves (Hz) and
      a line saying why (the 3D mesh: elements per shear wavelength; None: not limited);
    - ``passby_system(site, system)``: the system a pass-by runs on (the 3D model: its
      reduced-order model when solid3d.reduction asks for it; None: the system itself), and
      ``passby_check(system, observer, dt)``, run after each pass-by: None, or a system to run
      that pass-by again on (the reduced model's a-posteriori check enriched its basis);
    - ``refuses``: what it refuses, in words (the effects it does not model are refused by
      ``assemble`` with a message naming them).
    """

    name: str
    title: str
    assemble: Callable
    frequencies: Callable
    reduced_sweep_from: int | None = None
    own_time_step: bool = False
    receptance_limit: Callable | None = None
    settlement_law: str = "threshold"
    calibration: str = "nelder_mead"
    refits_ranking: bool = False
    nuisance_counterparts: dict[str, tuple[str, ...]] | None = None
    passby_frames: int = 0
    always_plots: bool = False
    renders: bool = False
    revision_label: str = ""
    static_fields: Callable | None = None
    resolution: Callable | None = None
    outputs: tuple[str, ...] = ()
    passby_system: Callable | None = None
    passby_check: Callable | None = None
    refuses: str = ""
    extra: dict = field(default_factory=dict)

    def counterparts(self, key: str) -> tuple[str, ...]:
        """This model's site keys for a 2D nuisance key."""
        return (key,) if self.nuisance_counterparts is None else self.nuisance_counterparts[key]


_MODELS: dict[str, ModelEntry] = {}
_loaded = False


def register_model(entry: ModelEntry) -> ModelEntry:
    if entry.name in _MODELS and _MODELS[entry.name] is not entry:
        raise ValueError(f"model {entry.name!r} is registered twice")
    _MODELS[entry.name] = entry
    return entry


def _load() -> dict[str, ModelEntry]:
    global _loaded
    if not _loaded:
        _loaded = True
        for name in BUILTIN_MODELS:
            importlib.import_module(name)
    return _MODELS


def model_names() -> tuple[str, ...]:
    return tuple(_load())


def model(name: str) -> ModelEntry:
    """The registered model ``name``; a ValueError names the allowed ones."""
    models = _load()
    if name not in models:
        raise ValueError(f"unknown model {name!r}; available: {', '.join(models)}")
    return models[name]
