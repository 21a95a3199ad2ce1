"""From a pass-by to the settlement model's input: max sleeper-ballast force per wheel."""

from __future__ import annotations

import numpy as np
import xarray as xr


def max_force_per_wheel(ds: xr.Dataset) -> np.ndarray:
    """(n_wheels, n_ballasted_sleepers) maximum sleeper-ballast force while each wheel is the
    nearest one to the sleeper (gravity included). Sleepers that some wheel did not roll over
    (behind the vehicle's start position) get NaN: they do not settle in this model.
    """
    bal = ds.sleeper.values > 0
    force = ds.sleeper_ballast_force.values[:, bal]  # (nt, ns)
    xs = ds.x.values[bal]
    wx = ds.wheel_position.values  # (nt, nw)
    dist = np.abs(wx[:, :, None] - xs[None, None, :])  # (nt, nw, ns)
    nearest = np.argmin(dist, axis=1)  # (nt, ns)
    nw = wx.shape[1]
    out = np.full((nw, xs.size), np.nan)
    bay = float(np.median(np.diff(xs))) if xs.size > 1 else 0.0
    # rolled over: started at least one bay before the sleeper and ended beyond it
    passed = (wx.max(axis=0)[:, None] >= xs[None, :] + bay) & (wx.min(axis=0)[:, None] < xs[None, :])
    for n in range(nw):
        f = np.where(nearest == n, force, -np.inf)
        m = f.max(axis=0)
        out[n] = np.where(passed[n] & np.isfinite(m), m, np.nan)
    return out
