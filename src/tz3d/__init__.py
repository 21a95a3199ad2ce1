"""tz3d: railway track transition zones, their dynamics and their differential settlement.

``import tz3d`` is light: it never imports gmsh or pyvista.
"""

from tz3d._version import __version__
from tz3d.params import Site, default_site, load_site

__all__ = ["Site", "default_site", "load_site", "__version__"]
