"""The shared result schema (``tz-results/1``): one xarray layout for every model.

Names are those of the measurement spec; every variable carries ``units`` and
``long_name``. docs/results.md is the human version of :data:`QUANTITIES`.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import xarray as xr

from tz3d._version import __version__

SCHEMA = "tz-results/1"

# The precision a pass-by's time histories and element fields are stored with (write_netcdf's
# quantize): an absolute step per unit, far below what any sensor resolves (a displacement
# transducer ~1 um, a strain-gauge moment ~10 N m, a load cell ~10 N), then float32 with shuffle
# and zlib. A stored value is within half the step plus float32's rounding (6e-8 of the value)
# of the computed one; checkpoints and every other file keep float64.
STORED_DECIMALS: dict[str, int] = {"m": 8, "N m": 0, "N": 0, "m/s^2": 4, "Pa": 0, "-": 6}


def stored_precision(units: str, magnitude: float) -> float:
    """The largest difference between a quantized stored value of size ``magnitude`` and the
    computed one (inf: the unit is not quantized)."""
    if units not in STORED_DECIMALS:
        return float("inf")
    return 0.5 * 10.0 ** -STORED_DECIMALS[units] + 6e-8 * abs(magnitude)


# name -> (units, long name)
QUANTITIES: dict[str, tuple[str, str]] = {
    "sleeper_displacement": ("m", "vertical sleeper displacement (top block under the rail seat on the slab side), downward"),
    "sleeper_acceleration": ("m/s^2", "vertical sleeper acceleration, downward"),
    "sleeper_ballast_force": ("N", "sleeper-ballast contact force, compression positive (NaN on the slab side)"),
    "rail_displacement": ("m", "rail vertical displacement above the sleeper / rail seat, downward"),
    "rail_displacement_midspan": ("m", "rail vertical displacement at the midspan next to the sleeper, downward"),
    "rail_bending_moment": ("N m", "rail bending moment above the sleeper / rail seat, sagging positive"),
    "rail_bending_moment_midspan": ("N m", "rail bending moment at the midspan next to the sleeper, sagging positive"),
    "wheel_rail_force": ("N", "wheel-rail contact force, compression positive"),
    "wheel_position": ("m", "x of the wheel-rail contact point"),
    "receptance_magnitude": ("m/N", "rail receptance magnitude |u/F|"),
    "receptance_phase": ("rad", "rail receptance phase"),
    "force_transmissibility": ("-", "|sleeper-ballast force / rail force|"),
    "static_sleeper_displacement": ("m", "sleeper displacement under gravity (initial state), downward"),
    "settlement": ("m", "permanent unloaded sleeper position relative to the virgin track, downward"),
    "ballast_settlement": ("m", "accumulated ballast/subgrade settlement Delta_i (Eq. 8)"),
    "threshold_force": ("N", "settlement threshold F_th,i (Eq. 9)"),
    "max_sleeper_ballast_force": ("N", "maximum sleeper-ballast force during the passage of each wheel"),
    "void_gap": ("m", "gap between sleeper and ballast in the unloaded track"),
    "traffic_cycles": ("cycles", "accumulated load cycles (axle passages)"),
    "static_rail_displacement": ("m", "rail displacement above the sleeper under gravity (initial state), downward"),
    "static_rail_displacement_midspan": ("m", "rail displacement at the midspan under gravity (initial state), downward"),
    "static_rail_bending_moment": ("N m", "rail bending moment above the sleeper under gravity (initial state)"),
    "static_rail_bending_moment_midspan": ("N m", "rail bending moment at the midspan under gravity (initial state)"),
    "rail_displacement_at_point": ("m", "rail vertical displacement at a point given by x (point_x), downward"),
    "rail_bending_moment_at_point": ("N m", "rail bending moment at a point given by x (point_x), sagging positive"),
    "static_rail_displacement_at_point": ("m", "rail displacement at point_x under gravity (initial state)"),
    "static_rail_bending_moment_at_point": ("N m", "rail bending moment at point_x under gravity (initial state)"),
    "static_sleeper_ballast_force": ("N", "sleeper-ballast force under gravity (initial state), compression positive"),
    "displacement": ("m", "displacement of each mesh node (x along the track, y lateral, z downward)"),
    "p_ini": ("Pa", "initial (gravity) mean stress, compression positive"),
    "q_ini": ("Pa", "initial (gravity) deviatoric stress sqrt(3/2 s:s)"),
    "von_mises_stress": ("Pa", "von Mises stress of the static state (= q)"),
    "material": ("-", "material index per element (attribute 'materials' lists the names)"),
    "sleeper_displacement_centre": ("m", "3D: vertical sleeper displacement at the track centre, downward"),
    "p_am": ("Pa", "train-induced mean stress: maximum over the pass-by of p(sigma - sigma_ini)"),
    "q_am": ("Pa", "train-induced deviatoric stress: maximum over the pass-by of q(sigma - sigma_ini)"),
    "q_max": ("Pa", "deviatoric stress of the combined state: maximum over the pass-by of q(sigma_ini + sigma - sigma_gravity)"),
    "element_volume": ("m^3", "element volume (its bounding box: the nonlocal average's weight)"),
    "displacement_frames": ("m", "3D: nodal displacement increment over the gravity state at a few instants"),
    "permanent_strain": ("-", "permanent vertical strain eps1p per element (Eq. 14)"),
    "layer_share": ("-", "3D: share of the settlement (summed over the sleepers) from each geomaterial layer"),
    "capped_share": ("-", "3D: share of a layer's settlement from its elements at the Eq. 14 denominator floor"),
    "plastic_share": ("-", "3D: share of a layer's settlement from its plastic zone (stress path at or beyond the "
                           "limit line q = s + m p in the pass-by)"),
    "contact_gap": ("m", "3D loop: sleeper-ballast contact gap under each sleeper (prescribed void + settlement)"),
    "peak_sleeper_ballast_force": ("N", "3D loop: largest sleeper-ballast force of the step's pass-by "
                                        "(NaN at the last traffic level: no pass-by there)"),
}

COORDS: dict[str, tuple[str, str]] = {
    "time": ("s", "time"),
    "sleeper": ("-", "sleeper number (ballasted i > 0 from the transition, slab rail seats i < 0)"),
    "x": ("m", "position along the track, 0 at the transition, ballasted side x > 0"),
    "wheel": ("-", "wheel number, 1 = leading"),
    "frequency": ("Hz", "frequency"),
    "traffic_mgt": ("MGT", "accumulated traffic"),
    "response": ("-", "receptance response point"),
    "node": ("-", "mesh node of the 3D model"),
    "element": ("-", "hexahedron of the 3D model"),
    "component": ("-", "displacement component (x, y, z)"),
    "node_x": ("m", "node x"), "node_y": ("m", "node y (lateral, 0 = track centre)"),
    "node_z": ("m", "node depth z (0 = sleeper bottom / top of ballast, downward)"),
    "element_x": ("m", "element centre x"), "element_y": ("m", "element centre y"),
    "element_z": ("m", "element centre depth z"),
    "frame": ("-", "snapshot number of the pass-by"), "frame_time": ("s", "time of the snapshot"),
    "point": ("-", "rail point given by x"), "point_x": ("m", "x of the rail point"),
    "layer": ("-", "geomaterial layer of the 3D model"),
}


def annotate(ds: xr.Dataset) -> xr.Dataset:
    """Attach units and long names of the schema to every known variable and coordinate."""
    for name, var in list(ds.variables.items()):
        table = QUANTITIES if name in QUANTITIES else COORDS
        if name in table:
            var.attrs.setdefault("units", table[name][0])
            var.attrs.setdefault("long_name", table[name][1])
    return ds


def run_metadata(model: str, site_digest: str, wall_time_s: float, dofs: int, steps: int,
                 **extra: Any) -> dict[str, Any]:
    return {"schema": SCHEMA, "model": model, "parameter_digest": site_digest,
            "wall_time_s": float(wall_time_s), "dofs": int(dofs), "steps": int(steps),
            "tz3d_version": __version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **extra}


START_UP_S = 0.1  # summary peaks leave out the first 0.1 s of a pass-by (the start-up of the vehicle model)


def peak_summary(ds: xr.Dataset) -> dict[str, dict[str, float]]:
    """Peak absolute value of each time-history variable, overall and at sleepers 5 and 11,
    after the first START_UP_S of the run: the vehicle starts in static equilibrium, but its
    wheel-rail force overshoots by about 1.6 % in the first steps (157.0 kN at 0.5 ms against
    156.0 kN at most afterwards on the default site), far from every sensor."""
    out: dict[str, dict[str, float]] = {}
    if "time" in ds.dims and ds.time.size > 1:
        ds = ds.sel(time=ds.time >= float(ds.time[0]) + START_UP_S)
    for name in ds.data_vars:
        var = ds[name]
        if "time" not in var.dims or name == "wheel_position":
            continue
        entry = {"max_abs": float(np.nanmax(np.abs(var.values))) if np.isfinite(var.values).any() else float("nan")}
        if "sleeper" in var.dims:
            for s in (5, 11):
                if s in ds.sleeper:
                    vals = var.sel(sleeper=s).values
                    entry[f"max_abs_sleeper_{s}"] = float(np.nanmax(np.abs(vals))) if np.isfinite(vals).any() else float("nan")
        out[name] = entry
    return out
