"""The effects catalogue (``tz-effects/1``): meaning, bounds and signature of each kind.

The keys and bounds are declared in :mod:`tz3d.params.effects`; the 2D model applies them in
:func:`tz3d.track2d.support_properties` (track) and :func:`tz3d.vehicle.build_irregularity`
(wheel and rail).
"""

from tz3d.effects.catalogue import CATALOGUE, EffectInfo, describe_effects

__all__ = ["CATALOGUE", "EffectInfo", "describe_effects"]
