"""tz3d: railway track transition zones, their dynamics and their differential settlement.

``import tz3d`` is light: it never imports gmsh or pyvista.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("tz3d")
except PackageNotFoundError:  # pragma: no cover - source tree without install
    __version__ = "0.0.0"

from tz3d.params import Site, default_site, load_site  # noqa: E402

__all__ = ["Site", "default_site", "load_site", "__version__"]
