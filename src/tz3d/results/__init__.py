"""Results: the shared schema, netCDF/JSON output (atomic)."""

from tz3d.results.io import atomic_write_bytes, atomic_write_json, write_netcdf
from tz3d.results.schema import COORDS, QUANTITIES, SCHEMA, annotate, peak_summary, run_metadata

__all__ = ["atomic_write_bytes", "atomic_write_json", "write_netcdf", "COORDS", "QUANTITIES",
           "SCHEMA", "annotate", "peak_summary", "run_metadata"]
