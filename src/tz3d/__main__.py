"""The ``tz3d`` program (``python -m tz3d``, and the ``tz3d`` command): ``cli.main`` on the command
line's arguments, with Dask hidden from the commands that never use it.

xarray imports dask.array when it makes its first variable, and dask.distributed when it writes
netCDF, only to ask whether an array is one of Dask's: 0.4 s of a 2.4 s ``tz3d run --model 2d``
(issue 33, item 6). It decides whether Dask is installed when it is imported, so Dask is hidden
here, before anything imports xarray: this module imports no other tz3d code at module level, and
``import tz3d`` does not import xarray (its names are loaded on first use).
"""

from __future__ import annotations

import sys

# the commands whose work never uses Dask (only the diagnosis does, for its worker processes)
WITHOUT_DASK = ("run", "receptance", "settle", "static", "mesh", "effects", "site")


def hide_dask(command: str | None) -> bool:
    """Before a command of WITHOUT_DASK, in a process that has not imported Dask or xarray, make
    Dask unimportable (``sys.modules[name] = None``, Python's own way), so that xarray finds it
    not installed. ``cli.main`` called from Python leaves the process as it is. Returns whether
    Dask was hidden."""
    if command not in WITHOUT_DASK or any(m in sys.modules for m in ("dask", "distributed", "xarray")):
        return False
    for name in ("dask", "distributed"):
        sys.modules[name] = None
    return True


def console() -> int:
    """The ``tz3d`` command: Dask hidden (``hide_dask``), then the command line (imported here,
    after hiding: xarray must not have been imported before)."""
    hide_dask(next((a for a in sys.argv[1:] if not a.startswith("-")), None))
    from tz3d.cli import main

    return main()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(console())
