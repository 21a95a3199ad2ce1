"""The effects (``tz-effects/1``): one module per kind in :mod:`tz3d.effects.kinds`, each
registering an :class:`EffectKind` with its keys and bounds, its meaning and signature, how it
changes the 2D and the 3D model's property tables, and how the diagnosis looks for it; and the
proposal machinery the diagnosis asks the kinds for (:mod:`tz3d.effects.proposals`).

What a user's own kind needs is here: ``from tz3d.effects import EffectKind, KeySpec, register``
(the contract itself lives at the bottom of the layers, in :mod:`tz3d.params.contract`).
"""

from tz3d.effects.catalogue import describe_effects
from tz3d.params.contract import (
    LEVELS,
    PROPERTIES,
    EffectKind,
    KeySpec,
    Solid3D,
    Track2D,
    get,
    load_effects_file,
    register,
    sleepers_location,
    use_effects_files,
)

# the registry's listing, named apart from the subpackage tz3d.effects.kinds (whose import
# would otherwise replace a function of that name on this package)
from tz3d.params.contract import kinds as registered_kinds

__all__ = ["LEVELS", "PROPERTIES", "EffectKind", "KeySpec", "Solid3D", "Track2D", "describe_effects", "get",
           "load_effects_file", "register", "registered_kinds", "sleepers_location", "use_effects_files"]
