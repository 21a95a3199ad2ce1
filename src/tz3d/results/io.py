"""Atomic file output: nothing is ever written half-way."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from tz3d.results.schema import STORED_DECIMALS


def _umask_mode() -> int:
    """The mode a plain open() would give a new file (mkstemp makes 0600 whatever the umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_bytes(path: Path, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_json(path: Path, obj: Any) -> Path:
    return atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=_jsonable) + "\n").encode())


def _jsonable(v: Any) -> Any:
    import numpy as np

    if isinstance(v, np.generic):  # numpy floats, ints and bools
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON serialisable: {type(v)}")


NETCDF_COMPRESSION = {"zlib": True, "complevel": 4, "shuffle": True}


def write_netcdf(ds: Any, path: Path, *, quantize: bool = False) -> Path:
    """Write an xarray Dataset to netCDF (zlib-compressed, shuffled variables) via a temporary
    file and a rename. ``quantize``: the float variables along time or over elements and nodes
    stored at the schema's precision per unit (STORED_DECIMALS: float32, rounded to that many
    decimals), a result file for people; checkpoints keep float64."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".nc", dir=path.parent)
    os.close(fd)
    try:
        encoding = {name: dict(NETCDF_COMPRESSION) for name, v in ds.data_vars.items() if v.dtype.kind in "fiub"}
        if quantize:
            for name, v in ds.data_vars.items():
                units = v.attrs.get("units")
                if v.dtype.kind == "f" and units in STORED_DECIMALS and set(v.dims) & {"time", "element", "node"}:
                    encoding[name].update(dtype="float32", least_significant_digit=STORED_DECIMALS[units])
        ds.to_netcdf(tmp, engine="netcdf4", encoding=encoding)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
