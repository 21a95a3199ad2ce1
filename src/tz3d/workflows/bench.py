"""The 2D-versus-3D benchmark (``tz3d bench``, ``make demo``): both models on one site, one report.

Side by side: receptances, rail bending moment, sleeper displacement and sleeper-ballast force
at sleepers 5 and 11, settlement at sleepers 5 and 11, and the run time and dofs of each model.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tz3d.params import Site
from tz3d.reports.plots import pyplot, save_figure
from tz3d.reports.runs import receptance_peaks, write_markdown
from tz3d.results import atomic_write_json
from tz3d.settlement import accumulate_settlement
from tz3d.settlement.stress_based import settlement_3d
from tz3d.simulate import assemble, compute_receptance, frequencies, simulate_passby, train_induced

QUANTITIES = ("rail_bending_moment", "sleeper_displacement", "sleeper_ballast_force")
SCALES = {"rail_bending_moment": (1e-3, "kN m"), "sleeper_displacement": (1e3, "mm"),
          "sleeper_ballast_force": (1e-3, "kN")}


@dataclass
class BenchSettings:
    dt_3d: float | None = None  # 3D pass-by step (default: solid3d.time_step_s)
    receptance_points_3d: int | None = None  # default: solid3d.receptance_points (a dense, reduced-order sweep)
    traffic_mgt: float = 12.0
    sleepers: tuple = (5, 11)
    timings: dict = field(default_factory=dict)


def _timed(settings: BenchSettings, key: str, fn):
    t0 = time.perf_counter()
    out = fn()
    settings.timings[key] = time.perf_counter() - t0
    return out


def receptance_points(site: Site) -> tuple[int, int]:
    """A ballasted sleeper and a slab rail seat in the middle of their sides."""
    return max(1, site.n_sleepers // 2), -max(1, site.n_railseats // 2) if site.n_railseats else 0


def run_benchmark(site: Site, out: Path, settings: BenchSettings | None = None, log=print, progress=None) -> dict:
    s = BenchSettings() if settings is None else settings
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    at_b, at_s = receptance_points(site)
    f3 = np.geomspace(max(site.analysis.receptance_min_hz, 5.0), site.analysis.receptance_max_hz,
                      s.receptance_points_3d or site.solid3d.receptance_points)

    log("2D model: pass-by, receptances, settlement")
    sys2 = _timed(s, "2d_assembly", lambda: assemble(site, "2d"))
    pb2 = _timed(s, "2d_passby", lambda: simulate_passby(site, "2d", system=sys2))
    rec2 = {at: compute_receptance(site, at, "2d", system=sys2, freqs=frequencies(site)) for at in (at_b, at_s) if at}
    s.timings["2d_receptance"] = sum(r.attrs["wall_time_s"] for r in rec2.values())
    set2 = _timed(s, "2d_settlement", lambda: accumulate_settlement(site, s.traffic_mgt))

    log("3D model: mesh and assembly")
    sys3 = _timed(s, "3d_assembly", lambda: assemble(site, "3d", progress=log))
    log(f"3D pass-by ({sys3.n_dof} dofs)")
    pb3 = _timed(s, "3d_passby", lambda: simulate_passby(site, "3d", system=sys3, dt=s.dt_3d, progress=progress))
    log(f"3D receptances ({f3.size} frequencies each)")
    rec3 = {at: compute_receptance(site, at, "3d", system=sys3, freqs=f3) for at in (at_b, at_s) if at}
    s.timings["3d_receptance"] = sum(r.attrs["wall_time_s"] for r in rec3.values())
    set3 = _timed(s, "3d_settlement", lambda: settlement_3d(site, pb3, sys3.solid.tmesh,
                                                            np.linspace(0, s.traffic_mgt, 13)))

    figs = {"receptance": _plot_receptances(rec2, rec3, out / "receptances.png"),
            "passby": _plot_passby(pb2, pb3, s.sleepers, out / "passby_2d_vs_3d.png"),
            "settlement": _plot_settlement(set2, set3, s.sleepers, out / "settlement_2d_vs_3d.png")}
    peaks = {}
    for q in QUANTITIES:
        for sl in s.sleepers:
            # like with like: the train-induced change (what a field sensor records), the totals
            # with each model's own gravity state beside it
            a = float(np.nanmax(np.abs(train_induced(pb2, q).sel(sleeper=sl).values)))
            b = float(np.nanmax(np.abs(train_induced(pb3, q).sel(sleeper=sl).values)))
            a_tot = float(np.nanmax(np.abs(pb2[q].sel(sleeper=sl).values)))
            b_tot = float(np.nanmax(np.abs(pb3[q].sel(sleeper=sl).values)))
            peaks[f"{q}_s{sl}"] = {"2d": a, "3d": b, "difference": b / a - 1, "2d_total": a_tot, "3d_total": b_tot}
    settle = {}
    for sl in s.sleepers:
        settle[f"s{sl}"] = {"2d": float(set2.settlement.sel(sleeper=sl).isel(traffic_mgt=-1)),
                            "3d": float(set3.settlement.sel(sleeper=sl).isel(traffic_mgt=-1))}
    rec_peaks = {f"{m}_{at}": receptance_peaks(r.frequency.values, r.receptance_magnitude.sel(response="point").values)
                 for m, recs in (("2d", rec2), ("3d", rec3)) for at, r in recs.items()}
    t = s.timings
    result = {
        "dofs": {"2d": sys2.n_dof, "3d": sys3.n_dof},
        "steps": {"2d": pb2.attrs["steps"], "3d": pb3.attrs["steps"]},
        "dt_s": {"2d": pb2.attrs["dt_s"], "3d": pb3.attrs["dt_s"]},
        "timings_s": dict(t),
        "passby_time_ratio": t["3d_passby"] / t["2d_passby"],
        "per_step_time_ratio": (t["3d_passby"] / pb3.attrs["steps"]) / (t["2d_passby"] / pb2.attrs["steps"]),
        "peaks": peaks, "settlement_m": settle, "receptance_peaks_hz": rec_peaks,
        "mesh_size_m": sys3.solid.tmesh.geometry.mesh_size, "total_s": time.perf_counter() - t_all,
    }
    _report(site, result, figs, out, s)

    atomic_write_json(out / "summary.json", result)
    return result


def _plot_receptances(rec2, rec3, path):
    fig, ax = pyplot().subplots(figsize=(8, 4.5))
    for (name, recs), style in zip((("2D", rec2), ("3D", rec3)), ("-", "--"), strict=True):
        for at, r in recs.items():
            side = "ballasted" if at > 0 else "slab"
            ax.loglog(r.frequency.values, r.receptance_magnitude.sel(response="point").values, style, ms=3,
                      label=f"{name}, {side} midspan {at}")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("receptance_magnitude [m/N]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("rail point receptance, unloaded track: 2D and 3D models")
    return save_figure(fig, path)


def _plot_passby(pb2, pb3, sleepers, path):
    fig, axes = pyplot().subplots(len(QUANTITIES), len(sleepers), figsize=(11, 8), sharex=True, squeeze=False)
    for i, q in enumerate(QUANTITIES):
        scale, unit = SCALES[q]
        for j, sl in enumerate(sleepers):
            ax = axes[i, j]
            for name, ds, style in (("2D", pb2, "-"), ("3D", pb3, "--")):
                ax.plot(ds.time.values, train_induced(ds, q).sel(sleeper=sl).values * scale, style, label=name)
            ax.set_ylabel(f"{q.replace('_', ' ')}\n(train-induced) [{unit}]", fontsize=8)
            ax.set_title(f"sleeper {sl}", fontsize=9)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    return save_figure(fig, path)


def _plot_settlement(set2, set3, sleepers, path):
    fig, ax = pyplot().subplots(figsize=(8, 4.5))
    for sl in sleepers:
        ax.plot(set2.traffic_mgt.values, set2.settlement.sel(sleeper=sl).values * 1e3, "-",
                label=f"2D threshold model (Eqs. 7-9), sleeper {sl}")
        ax.plot(set3.traffic_mgt.values, set3.settlement.sel(sleeper=sl).values * 1e3, "o--", ms=3,
                label=f"3D stress-based model (Eqs. 14-15), sleeper {sl}")
    ax.set_xlabel("traffic_mgt [MGT]")
    ax.set_ylabel("settlement [mm]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def _report(site: Site, r: dict, figs: dict, out: Path, s: BenchSettings) -> Path:
    t = r["timings_s"]
    lines = [f"# tz3d benchmark: 2D versus 3D model, {site.name}", "",
             f"Site digest `{site.digest()}`; 3D mesh size {r['mesh_size_m']:g} m; traffic {s.traffic_mgt:g} MGT.", "",
             "## Cost", "",
             "| | 2D | 3D | 3D / 2D |", "| --- | --- | --- | --- |",
             f"| dofs | {r['dofs']['2d']} | {r['dofs']['3d']} | {r['dofs']['3d'] / r['dofs']['2d']:.0f} |",
             f"| assembly [s] | {t['2d_assembly']:.2f} | {t['3d_assembly']:.1f} | |",
             f"| pass-by [s] (steps x dt) | {t['2d_passby']:.2f} ({r['steps']['2d']} x {r['dt_s']['2d'] * 1e3:g} ms) | "
             f"{t['3d_passby']:.1f} ({r['steps']['3d']} x {r['dt_s']['3d'] * 1e3:g} ms) | {r['passby_time_ratio']:.0f} "
             f"(per step {r['per_step_time_ratio']:.0f}) |",
             f"| receptances [s] | {t['2d_receptance']:.2f} | {t['3d_receptance']:.1f} | |",
             f"| settlement [s] | {t['2d_settlement']:.1f} (iterative loop) | {t['3d_settlement']:.2f} "
             "(from the pass-by stresses) | |", "",
             "## Pass-by peaks", "",
             "Train-induced peaks (the change from each model's gravity state, as a field sensor records "
             "it); the totals, with each model's own weight, beside them.", "",
             "| quantity | sleeper | 2D | 3D | 3D vs 2D | 2D total | 3D total |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for key, v in r["peaks"].items():
        q, sl = key.rsplit("_s", 1)
        scale, unit = SCALES[q]
        lines.append(f"| {q} [{unit}] | {sl} | {v['2d'] * scale:.2f} | {v['3d'] * scale:.2f} | "
                     f"{v['difference'] * 100:+.0f} % | {v['2d_total'] * scale:.2f} | {v['3d_total'] * scale:.2f} |")
    lines += ["", f"![pass-by]({figs['passby'].name})", "", "## Receptances", ""]
    for key, peaks in r["receptance_peaks_hz"].items():
        lines.append(f"- {key}: peaks at {', '.join(f'{p:.0f}' for p in peaks) or '-'} Hz")
    lines += ["", "Measured in the source: about 30 and 290 Hz (ballasted), 20 and 90 Hz (slab).", "",
              f"![receptances]({figs['receptance'].name})", "", "## Settlement", "",
              "| sleeper | 2D (threshold) [mm] | 3D (stress-based) [mm] |", "| --- | --- | --- |"]
    for key, v in r["settlement_m"].items():
        lines.append(f"| {key[1:]} | {v['2d'] * 1e3:.2f} | {v['3d'] * 1e3:.2f} |")
    lines += ["", f"![settlement]({figs['settlement'].name})", "",
              f"Total {r['total_s']:.0f} s. Everything above is in `summary.json`."]
    return write_markdown(out / "report.md", lines)
