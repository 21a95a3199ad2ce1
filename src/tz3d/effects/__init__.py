"""The effects (``tz-effects/1``): one module per kind in :mod:`tz3d.effects.kinds`, each
registering an :class:`~tz3d.effects.registry.EffectKind` with its keys and bounds, its
meaning and signature, how it changes the 2D and the 3D model, and how the diagnosis looks
for it. The assemblers, the diagnosis and the reports read the registry
(:func:`tz3d.effects.registry.kinds`)."""

from tz3d.effects.registry import EffectKind, KeySpec

__all__ = ["EffectKind", "KeySpec", "describe_effects"]


def describe_effects() -> str:
    from tz3d.effects.catalogue import describe_effects as describe

    return describe()
