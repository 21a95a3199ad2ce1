"""Outputs of the CLI's run commands: result files, summaries, plots and the demo report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xarray as xr

from tz3d.params import default_site
from tz3d.params.fields import section_to_dict
from tz3d.params.site import SECTIONS
from tz3d.reports.plots import plot_profile, plot_receptances, plot_time_histories
from tz3d.results import atomic_write_bytes, atomic_write_json, peak_summary, write_netcdf
from tz3d.settlement import differential_settlement
from tz3d.simulate import passby_span, train_induced
from tz3d.solvers.newmark import MAX_STATE_SWEEPS


def passby_summary(ds: xr.Dataset) -> dict:
    a = ds.attrs
    return {"model": a["model"], "wall_time_s": a["wall_time_s"], "dofs": a["dofs"], "steps": a["steps"],
            "dt_s": a["dt_s"], "travel_m": a["travel_m"], "parameter_digest": a["parameter_digest"],
            "speed_m_per_s": a["speed_m_per_s"], "axle_load_kg": a["axle_load_kg"],
            "tz3d_version": a["tz3d_version"], "peaks": peak_summary(ds)}


MAX_SLEEPER_DISPLACEMENT_M = 0.05  # a train-induced sleeper displacement past this is no track
MAX_CONTACT_LOSS_S = 0.01  # a wheel off the rail for longer than this: the run is not a pass-by
MAX_UNSETTLED_SHARE = 0.01  # steps whose contact state was kept unsettled (none in the default 2D pass-by)
# a sleeper moving faster than this is no track under a train: measured 0.05-0.07 m/s in the 2D
# pass-bys (default, voids of 2 and 5 mm), 0.074 m/s for the fastest dof of the 3D soft-slab pass-by
# at rho_inf 0.6, against 7.4 m/s one step before the run at rho_inf 0.7 diverged (its largest
# displacement then 1.1 cm)
MAX_SLEEPER_VELOCITY_M_PER_S = 1.0


def likely_cause(site) -> str:
    """The site parameter furthest (in ratio) from the default site's: the usual culprit of an
    implausible run (a unit slip, a stiffness typed in the wrong unit)."""
    import math

    ref = default_site()
    worst, text = 0.0, "no parameter differs from the default site by more than a factor 10"
    for name in SECTIONS:
        mine, theirs = section_to_dict(getattr(site, name)), section_to_dict(getattr(ref, name))
        for key, v in mine.items():
            v0 = theirs.get(key)
            if isinstance(v, int | float) and isinstance(v0, int | float) and v > 0 and v0 > 0:
                r = abs(math.log10(v / v0))
                if r > worst and r > 1:
                    side = "above" if v > v0 else "below"
                    worst, text = r, f"{name}.{key} = {v:g} is {10**r:.3g} times {side} the default {v0:g}"
    return text


def plausibility(ds: xr.Dataset, site) -> list[str]:
    """Warnings for a pass-by that cannot describe a track: sleepers moving more than
    MAX_SLEEPER_DISPLACEMENT_M under the train, a wheel off the rail for longer than
    MAX_CONTACT_LOSS_S (each naming the likely cause), sleepers faster than
    MAX_SLEEPER_VELOCITY_M_PER_S (stiff modes growing before the displacements show it), more
    than MAX_UNSETTLED_SHARE of the steps with their contact state kept unsettled, a reduced-order
    pass-by whose a-posteriori check still failed."""
    out = []
    disp = float(np.nanmax(np.abs(train_induced(ds, "sleeper_displacement").values)))
    if disp > MAX_SLEEPER_DISPLACEMENT_M:
        out.append(f"train-induced sleeper displacement up to {disp * 1e3:.1f} mm (plausible: below "
                   f"{MAX_SLEEPER_DISPLACEMENT_M * 1e3:.0f} mm); likely cause: {likely_cause(site)}")
    d, t = ds.sleeper_displacement.values, ds.time.values
    speed = float(np.nanmax(np.abs(np.diff(d, axis=0)) / np.diff(t)[:, None])) if t.size > 1 else 0.0
    if speed > MAX_SLEEPER_VELOCITY_M_PER_S:
        out.append(f"sleeper velocity up to {speed:.3g} m/s (plausible: below {MAX_SLEEPER_VELOCITY_M_PER_S:g} m/s): "
                   "modes growing step by step, likely contact chatter; a spectral radius at infinity below 1 damps "
                   "them (analysis.spectral_radius_infinity for the 2D model, solid3d.spectral_radius_infinity for the 3D)")
    unsettled, steps = int(ds.attrs.get("unsettled_contact_steps", 0)), int(ds.attrs.get("steps", 0)) or 1
    if unsettled > MAX_UNSETTLED_SHARE * steps:  # one or two steps cycling between neighbouring states is usual
        out.append(f"the contact state did not settle within {2 * MAX_STATE_SWEEPS} sweeps in {unsettled} of "
                   f"{steps} steps and was kept as it was (contact chatter; "
                   "a spectral radius at infinity below 1 damps the modes that feed it: "
                   "analysis.spectral_radius_infinity for the 2D model, solid3d.spectral_radius_infinity for the 3D)")
    estimate = float(ds.attrs.get("reduction_check_estimate", 0.0))
    tolerance = float(ds.attrs.get("reduction_check_tolerance", np.inf))
    if estimate > tolerance:  # the reduced model's check still failed after its enrichments
        out.append(f"the reduced-order model's a-posteriori check estimates {estimate:.2%} of the largest displacement "
                   f"change missed by its basis (accepted: {tolerance:.1%}) after "
                   f"{int(ds.attrs.get('reduction_enrichments', 0))} enrichments; raise solid3d.reduction_modes or run "
                   "the full model (solid3d.reduction = none, --reduction none)")
    dt = float(ds.attrs.get("dt_s", 0.0)) or 1.0
    for w in ds.wheel.values:
        off = ds.wheel_rail_force.sel(wheel=w).values <= 0
        run = longest_run(off) * dt
        if run > MAX_CONTACT_LOSS_S:
            out.append(f"wheel {int(w)} left the rail for {run * 1e3:.0f} ms; likely cause: {likely_cause(site)}")
    return out


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True in ``mask`` (vectorised: starts and ends of the runs)."""
    edges = np.diff(np.concatenate([[0], np.asarray(mask, dtype=np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return int((ends - starts).max()) if starts.size else 0


def write_passby(ds: xr.Dataset, out: Path, plots: bool, site=None) -> dict:
    write_netcdf(ds, out / "result.nc", quantize=True)
    summary = passby_summary(ds)
    if site is not None:
        summary["warnings"] = plausibility(ds, site)
    atomic_write_json(out / "summary.json", summary)
    if plots:
        plot_time_histories(ds, out / "passby_sleepers_5_11.png",
                            title=f"{ds.attrs['model']} pass-by, {ds.attrs['speed_m_per_s'] * 3.6:.0f} km/h")
    return summary


def receptance_peaks(f: np.ndarray, mag: np.ndarray) -> list[float]:
    from scipy.signal import find_peaks

    idx, _ = find_peaks(np.log(mag), prominence=0.05)
    return [float(f[i]) for i in idx]


def write_receptance(ds: xr.Dataset, out: Path, plots: bool) -> dict:
    write_netcdf(ds, out / "result.nc")
    f = ds.frequency.values
    summary = {"model": ds.attrs["model"], "at_sleeper": ds.attrs["at_sleeper"],
               "wall_time_s": ds.attrs["wall_time_s"], "dofs": ds.attrs["dofs"],
               "frequencies": int(f.size),
               "point_peaks_hz": receptance_peaks(f, ds.receptance_magnitude.sel(response="point").values)}
    if "resolved_hz" in ds.attrs:  # the 3D mesh: peaks above this are the mesh's as much as the track's
        summary["resolved_hz"] = float(ds.attrs["resolved_hz"])
        summary["resolution"] = ds.attrs["resolution"]
    atomic_write_json(out / "summary.json", summary)
    if plots:
        curves = [(f"{r} ({ds.attrs['model']})", f, ds.receptance_magnitude.sel(response=r).values)
                  for r in ("point", "cross_railseat")]
        plot_receptances(curves, out / "receptance.png", title=f"rail receptance at sleeper {ds.attrs['at_sleeper']}")
    return summary


def write_markdown(path: Path, lines: list[str]) -> Path:
    return atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())


def settlement_summary(ds: xr.Dataset) -> dict:
    last = ds.isel(traffic_mgt=-1)
    out = {"model": ds.attrs["model"], "steps": ds.attrs["steps"], "traffic_mgt": float(ds.traffic_mgt[-1]),
           "wall_time_s": ds.attrs["wall_time_s"], "parameter_digest": ds.attrs["parameter_digest"],
           "max_settlement_m": float(last.settlement.max()),
           "max_settlement_sleeper": int(last.settlement.idxmax()),
           "differential_settlement_m": float(differential_settlement(ds)[-1])}
    for s in (5, 11):
        if s in ds.sleeper:
            out[f"settlement_sleeper_{s}_m"] = float(last.settlement.sel(sleeper=s))
    if "capped_share" in ds:  # 3D: how much of each layer's settlement rests on the denominator floor
        out["elements_at_limit"] = int(ds.attrs.get("elements_at_limit", 0))
        out["share_from_capped_elements"] = float((ds.layer_share * ds.capped_share).sum())
        if "plastic_share" in ds:  # ... and on the plastic zone, where the elastic stresses cross the limit line
            out["plastic_zone"] = {"elements": int(ds.attrs["plastic_elements"]),
                                   "elements_under_gravity": int(ds.attrs["plastic_elements_under_gravity"]),
                                   "x_m": json.loads(ds.attrs["plastic_zone_x_m"]),
                                   "share_of_settlement": float((ds.layer_share * ds.plastic_share).sum())}
        out["layers"] = {str(k): {"share": float(ds.layer_share.sel(layer=k)),
                                  "share_from_capped_elements": float(ds.capped_share.sel(layer=k)),
                                  **({"share_from_plastic_zone": float(ds.plastic_share.sel(layer=k))}
                                     if "plastic_share" in ds else {})}
                         for k in ds.layer.values}
    return out


def write_settlement(ds: xr.Dataset, out: Path, sleepers: list[int], at_mgt: list[float], site=None) -> dict:
    summary = settlement_summary(ds)
    atomic_write_json(out / "summary.json", summary)
    mgt = ds.traffic_mgt.values
    plot_profile(mgt, [(f"sleeper {s}", ds.settlement.sel(sleeper=s).values * 1e3) for s in sleepers],
                 out / "settlement_vs_traffic.png", "Settlement [mm]", title="settlement versus traffic",
                 xlabel="Traffic [MGT]", transition=False)
    points = [t for t in at_mgt if t <= mgt[-1] + 1e-9] or [float(mgt[-1])]
    x = ds.x.values if "x" in ds.coords else ds.sleeper.values
    note, shade = "", None
    if site is not None:
        x_lead_start = passby_span(site)[0]  # past this x the leading wheels never roll
        shade = (x_lead_start, float(np.max(x)))
        note = (f"shaded, x > {x_lead_start:.1f} m: not rolled over by every wheel of the modelled pass-by "
                "(the run starts there), so the settlement falls off: an artefact, not the track")
    plot_profile(x, [(f"{t:g} MGT", ds.settlement.interp(traffic_mgt=t).values * 1e3) for t in points],
                 out / "longitudinal_level.png", "Settlement [mm]", title="longitudinal level along the track",
                 note=note, shade=shade)
    return summary
