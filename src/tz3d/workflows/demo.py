"""The main job (``make demo``): the default site's pass-by, receptances and a short report."""

from __future__ import annotations

import time
from pathlib import Path

from tz3d.params import Site
from tz3d.reports.plots import plot_receptances, plot_time_histories
from tz3d.reports.runs import (
    receptance_peaks,
    write_markdown,
    write_passby,
    write_receptance,
    write_settlement,
)
from tz3d.settlement import accumulate_settlement
from tz3d.simulate import compute_receptance, simulate_passby
from tz3d.workflows.progress import Progress


def run_demo(site: Site, out: Path, quiet: bool = False) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bar = Progress(quiet, "2d pass-by")
    ds = simulate_passby(site, "2d", progress=bar)
    bar.close()
    summary = write_passby(ds, out / "passby", plots=True)
    rec_b = compute_receptance(site, 25)
    rec_s = compute_receptance(site, -16)
    write_receptance(rec_b, out / "receptance_ballasted", plots=False)
    write_receptance(rec_s, out / "receptance_slab", plots=False)
    f = rec_b.frequency.values
    plot_receptances([
        ("ballasted, point (midspan 25)", f, rec_b.receptance_magnitude.sel(response="point").values),
        ("ballasted, cross (rail seat 25)", f, rec_b.receptance_magnitude.sel(response="cross_railseat").values),
        ("slab, point (midspan -16)", f, rec_s.receptance_magnitude.sel(response="point").values),
        ("slab, cross (rail seat -16)", f, rec_s.receptance_magnitude.sel(response="cross_railseat").values),
    ], out / "receptances.png", title="2D model, unloaded track")
    plot_time_histories(ds, out / "passby_sleepers_5_11.png", title="2D pass-by at sleepers 5 and 11")
    bar = Progress(quiet, "2d settlement", unit="MGT")
    settle = accumulate_settlement(site, 12.0, out=out / "settlement", progress=bar)
    bar.close()
    ssum = write_settlement(settle, out / "settlement", sleepers=[5, 11], at_mgt=[1, 4, 8, 12])
    peaks = summary["peaks"]
    pb = receptance_peaks(f, rec_b.receptance_magnitude.sel(response="point").values)
    ps = receptance_peaks(f, rec_s.receptance_magnitude.sel(response="point").values)

    def pk(name: str, s: int, scale: float) -> str:
        return f"{peaks[name][f'max_abs_sleeper_{s}'] * scale:.2f}"

    lines = [
        f"# tz3d demo: {site.name}", "",
        f"Site digest `{site.digest()}`, tz3d {ds.attrs['tz3d_version']}.", "",
        "## Pass-by (2D model)", "",
        f"Two bogies, {site.vehicle.speed_m_per_s * 3.6:.0f} km/h, axle load {site.vehicle.axle_load_kg / 1e3:.1f} t, "
        f"{summary['steps']} Newmark steps of {summary['dt_s'] * 1e3:.2f} ms over {summary['travel_m']:.1f} m, "
        f"{summary['dofs']} dofs, {summary['wall_time_s']:.2f} s wall time.", "",
        "| quantity | sleeper 5 | sleeper 11 |", "| --- | --- | --- |",
        f"| peak rail_bending_moment [kN m] | {pk('rail_bending_moment', 5, 1e-3)} | {pk('rail_bending_moment', 11, 1e-3)} |",
        f"| peak sleeper_displacement [mm] | {pk('sleeper_displacement', 5, 1e3)} | {pk('sleeper_displacement', 11, 1e3)} |",
        f"| peak sleeper_ballast_force [kN] | {pk('sleeper_ballast_force', 5, 1e-3)} | {pk('sleeper_ballast_force', 11, 1e-3)} |",
        "",
        f"Peak wheel_rail_force: {peaks['wheel_rail_force']['max_abs'] / 1e3:.1f} kN "
        f"(static wheel load {site.wheel_load_n / 1e3:.1f} kN).", "",
        "![pass-by](passby_sleepers_5_11.png)", "",
        "## Receptances (unloaded track)", "",
        f"Ballasted point receptance peaks: {', '.join(f'{p:.0f}' for p in pb)} Hz; "
        f"slab: {', '.join(f'{p:.0f}' for p in ps)} Hz "
        "(measured in the source: about 30, 290 Hz ballasted; 20 and 90 Hz slab).", "",
        "![receptances](receptances.png)", "",
        "## Long-term settlement (threshold model, Eqs. 7-9)", "",
        f"{ssum['steps']} steps to {ssum['traffic_mgt']:g} MGT (source: 46): settlement "
        f"{ssum['settlement_sleeper_5_m'] * 1e3:.2f} mm at sleeper 5 and {ssum['settlement_sleeper_11_m'] * 1e3:.2f} mm "
        f"at sleeper 11; largest {ssum['max_settlement_m'] * 1e3:.2f} mm at sleeper {ssum['max_settlement_sleeper']}; "
        f"differential settlement {ssum['differential_settlement_m'] * 1e3:.2f} mm.", "",
        "![settlement](settlement/settlement_vs_traffic.png)", "",
        "![longitudinal level](settlement/longitudinal_level.png)", "",
        f"Total demo time {time.perf_counter() - t0:.1f} s. Results: `passby/result.nc`, "
        "`receptance_ballasted/result.nc`, `receptance_slab/result.nc`, `settlement/result.nc` "
        "(schema in docs/results.md).",
    ]
    return write_markdown(out / "report.md", lines)
