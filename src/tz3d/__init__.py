"""tz3d: railway track transition zones, their dynamics and their differential settlement.

``import tz3d`` is light: it imports neither gmsh, pyvista nor xarray; ``tz3d.Site``,
``tz3d.default_site`` and ``tz3d.load_site`` are loaded on first use (tz3d.params).
"""

from tz3d._version import __version__

__all__ = ["Site", "default_site", "load_site", "__version__"]


def __getattr__(name: str):
    if name in ("Site", "default_site", "load_site"):
        from tz3d import params

        return getattr(params, name)
    raise AttributeError(f"module 'tz3d' has no attribute {name!r}")
