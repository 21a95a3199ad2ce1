"""The installed version of tz3d (the bottom of the layers: results, reports and the CLI read it)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("tz3d")
except PackageNotFoundError:  # pragma: no cover - source tree without install
    __version__ = "0.0.0"
