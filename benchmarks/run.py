"""Speed benchmarks (``make bench``): prints a table; targets are in docs/benchmarks.md.

Each case runs once after a warm-up (imports, first-call overheads); wall times vary
+-20 % on a shared machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable

from tz3d.params import default_site


def timed(fn: Callable[[], object], repeat: int = 3) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_passby() -> list[tuple[str, float, str, str]]:
    from tz3d.simulate import simulate_passby

    site = default_site()
    simulate_passby(site, dt=2e-3)  # warm-up
    t, ds = timed(lambda: simulate_passby(site))
    return [("2D pass-by (48 m, 2 bogies, 60 km/h)", t, "< 1 s",
             f"{ds.attrs['steps']} steps of {ds.attrs['dt_s'] * 1e3:g} ms, {ds.attrs['dofs']} dofs")]


def bench_receptance() -> list[tuple[str, float, str, str]]:
    from tz3d.simulate import compute_receptance

    site = default_site()
    t, ds = timed(lambda: compute_receptance(site, 25))
    return [("2D receptance sweep 1-500 Hz, 1 Hz", t, "< 1 s", f"{ds.frequency.size} frequencies")]


def bench_settlement() -> list[tuple[str, float, str, str]]:
    from tz3d.settlement import accumulate_settlement

    site = default_site()
    t, ds = timed(lambda: accumulate_settlement(site, traffic_mgt=12.0), repeat=1)
    s5 = float(ds.settlement.sel(sleeper=5).isel(traffic_mgt=-1)) * 1e3
    s11 = float(ds.settlement.sel(sleeper=11).isel(traffic_mgt=-1)) * 1e3
    return [("2D settlement to 12 MGT", t, "< 30 s",
             f"{ds.attrs['steps']} steps; settlement s5 {s5:.2f} mm, s11 {s11:.2f} mm")]


def bench_diagnosis(two: bool = False) -> list[tuple[str, float, str, str]]:
    """A full diagnosis of an independent-form bundle (the acceptance suite's void-s5 case, or
    with ``two`` its soft-10-12+dip-4.1 case, where a second round selects the dip): targets
    5 min for one effect, 8 min for two."""
    import tempfile
    from pathlib import Path

    from tz3d.compare.acceptance import DOUBLE, SINGLE
    from tz3d.compare.diagnose import diagnose
    from tz3d.measurements.synth import default_channels, synthesize
    from tz3d.params import Effect

    case = DOUBLE[1] if two else SINGLE[1]
    site = default_site()
    channels = [c for c in default_channels() if c.kind != "settlement"]
    with tempfile.TemporaryDirectory() as tmp:
        path = synthesize(site, [Effect(k, p) for k, p in case.effects], Path(tmp) / "bundle", noise=0.03,
                          seed=case.seed, channels=channels, form="independent")
        t, diag = timed(lambda: diagnose(site, path), repeat=1)
    runs = diag.baseline.evaluations + sum(f.evaluations for f in diag.fits)
    return [(f"diagnosis, whole catalogue, {case.name} (independent form, 4 rec + 8 th)", t,
             "< 480 s" if two else "< 300 s",
             f"{runs} model runs; selected: {', '.join(f.kind for f in diag.selected) or 'none'}")]


def bench_startup() -> list[tuple[str, float, str, str]]:
    """``tz3d run --model 2d`` as a whole process (import to exit, files written) per metre of
    travel, against the straightforward reference of benchmarks/reference2d.py (its time loop
    only) measured in the same run: target at most 0.25x (issue 13, item 7)."""
    import json
    import subprocess
    import tempfile
    from pathlib import Path

    here = Path(__file__).parent
    ref = min((json.loads(subprocess.run([sys.executable, str(here / "reference2d.py"), "30"], capture_output=True,
                                         text=True, check=True).stdout) for _ in range(2)),
              key=lambda r: r["wall_time_s"])
    ref_per_m = ref["wall_time_s"] / ref["travel_m"]
    walls = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(3):
            out = Path(tmp) / f"run{k}"
            t0 = time.perf_counter()
            subprocess.run([str(Path(sys.executable).parent / "tz3d"), "run", "--model", "2d", "--out", str(out),
                            "--quiet"], check=True)
            walls.append(time.perf_counter() - t0)
        travel = json.loads((out / "summary.json").read_text())["travel_m"]
    wall = min(walls)
    ratio = wall / travel / ref_per_m
    return [("reference 2D pass-by (SciPy splu, Newton on 4 contacts, dt 0.1 ms), time loop", ref["wall_time_s"],
             "baseline", f"{ref['travel_m']:g} m travel, {ref['steps']} steps, {ref['dofs']} dofs: "
                         f"{ref_per_m:.3f} s/m"),
            ("`tz3d run --model 2d`, whole process", wall, "<= 0.25x the reference per metre",
             f"{travel:.1f} m travel: {wall / travel:.3f} s/m = {ratio:.2f}x the reference")]


def bench_receptance3d() -> list[tuple[str, float, str, str]]:
    """The 3D point receptance at the default mesh (ballasted sleeper 24): 200 frequencies over
    1-500 Hz by the reduced-order model against today's 60-point direct sweep (the baseline,
    timed in the same run), and the reduced curve against direct solves at 5 frequencies the
    method did not use: target no slower than the baseline, error below 2 % (issue 12, item 2)."""
    import numpy as np

    from tz3d.reports.runs import receptance_peaks
    from tz3d.simulate import assemble, compute_receptance

    site = default_site()
    system = assemble(site, "3d")
    dense = np.geomspace(1.0, 500.0, 200)
    t_rom, rom = timed(lambda: compute_receptance(site, 24, "3d", system=system, freqs=dense), repeat=1)
    t_dir, _ = timed(lambda: compute_receptance(site, 24, "3d", system=system, freqs=np.geomspace(1.0, 500.0, 60),
                                                method="direct"), repeat=1)
    used = set(rom.attrs["rom_expansion_hz"]) | set(rom.attrs["rom_check_hz"])
    check = np.array([f for f in dense[10::40] if f not in used])
    ref = compute_receptance(site, 24, "3d", system=system, freqs=check, method="direct")
    err = max(float(np.max(np.abs(rom.receptance_magnitude.sel(response=r).sel(frequency=check).values
                                  / ref.receptance_magnitude.sel(response=r).values - 1)))
              for r in ("point", "cross_railseat"))
    peaks = receptance_peaks(dense, rom.receptance_magnitude.sel(response="point").values)
    return [("3D receptance, 60 frequencies, direct (baseline)", t_dir, "baseline", f"{system.n_dof} dofs, 60 factorisations"),
            ("3D receptance, 200 frequencies, reduced-order model", t_rom, "<= the baseline",
             f"{rom.attrs['factorisations']} factorisations, basis {rom.attrs['rom_basis_size']}; error against "
             f"direct solves at {', '.join(f'{f:.0f}' for f in check)} Hz: {err:.1e} (target < 2e-2); "
             f"point peaks {', '.join(f'{p:.0f}' for p in peaks)} Hz")]


def fe3d_child(mesh_size: float, backend: str) -> dict:
    """One 3D size in a fresh process (so that its peak memory is its own): mesh, assembly,
    factorisation of the Newmark matrix (dt = 2 ms) and one solve, or an AMG static solve."""
    import resource
    import tempfile

    from tz3d.fe3d import assemble_track_3d, transition_mesh
    from tz3d.solvers import solve_static

    site = default_site().replace(solid3d={"linear_solver": backend})
    out = {"mesh_size_m": mesh_size, "backend": backend}
    with tempfile.TemporaryDirectory() as cache:
        t0 = time.perf_counter()
        tmesh = transition_mesh(site, mesh_size, cache=cache)
        out["mesh_s"] = time.perf_counter() - t0
        out["nodes"] = int(tmesh.mesh.p.shape[1])
        out["hexahedra"] = int(tmesh.mesh.t.shape[1])
        t0 = time.perf_counter()
        system = assemble_track_3d(site, mesh_size, tmesh=tmesh)
        out["assembly_s"] = time.perf_counter() - t0  # includes the geostatic (roller) solve
        out["dofs"] = system.n_dof
        if backend == "amg":
            t0 = time.perf_counter()
            solve_static(system)
            out["static_s"] = time.perf_counter() - t0
        else:
            dt = 2e-3
            A = system.K + (4 / dt**2) * system.M + (2 / dt) * system.C
            t0 = time.perf_counter()
            lu = system.factorize(A)
            out["factor_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            lu.solve(system.f_gravity)
            out["solve_s"] = time.perf_counter() - t0
    out["peak_memory_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    return out


def bench_fe3d() -> list[tuple[str, float, str, str]]:
    import json
    import subprocess

    rows = []
    for h, backend, target in ((0.3, "pardiso", "-"), (0.15, "pardiso", "< 120 s (assembly + factor, ~340k dofs)"),
                               (0.3, "amg", "(>= 1e6 dofs: < 600 s; not met, docs/benchmarks.md)")):
        r = subprocess.run([sys.executable, __file__, "--fe3d-child", f"{h}:{backend}"], capture_output=True,
                           text=True)
        if r.returncode != 0:
            rows.append((f"3D mesh h={h:g} m", float("nan"), target, "failed: " + r.stderr.strip()[-300:]))
            continue
        d = json.loads(r.stdout.strip().splitlines()[-1])
        if backend == "amg":
            total = d["assembly_s"] + d["static_s"]
            notes = f"static (AMG-CG) {d['static_s']:.1f} s"
        else:
            total = d["assembly_s"] + d["factor_s"]
            notes = f"factor {d['factor_s']:.1f} s, solve {d['solve_s']:.2f} s"
        rows.append((f"3D mesh h={h:g} m: {d['dofs']} dofs, {d['hexahedra']} hex", total, target,
                     f"mesh {d['mesh_s']:.1f} s, assembly {d['assembly_s']:.1f} s, {notes}, "
                     f"peak {d['peak_memory_gb']:.1f} GB ({backend})"))
    return rows


def passby3d_child(mesh_size: float, dt: float) -> dict:
    import resource

    from tz3d.simulate import assemble, simulate_passby

    site = default_site()
    t0 = time.perf_counter()
    system = assemble(site, "3d", mesh_size=mesh_size)
    t_asm = time.perf_counter() - t0
    t0 = time.perf_counter()
    ds = simulate_passby(site, "3d", system=system, dt=dt)
    t_run = time.perf_counter() - t0
    t0 = time.perf_counter()
    ds2 = simulate_passby(site, "2d", dt=dt)
    t_2d = time.perf_counter() - t0
    return {"mesh_size_m": mesh_size, "dofs": system.n_dof, "steps": ds.attrs["steps"], "dt_s": dt,
            "assembly_s": t_asm, "passby_s": t_run, "passby_2d_s": t_2d,
            "peak_s5_force_3d": float(ds.sleeper_ballast_force.sel(sleeper=5).max()),
            "peak_s5_force_2d": float(ds2.sleeper_ballast_force.sel(sleeper=5).max()),
            "peak_memory_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2}


def bench_passby3d() -> list[tuple[str, float, str, str]]:
    import json
    import subprocess

    rows = []
    for h, dt in ((0.15, 2e-3),):
        r = subprocess.run([sys.executable, __file__, "--passby3d-child", f"{h}:{dt}"], capture_output=True, text=True)
        if r.returncode != 0:
            rows.append((f"3D pass-by h={h:g} m", float("nan"), "< 1200 s", "failed: " + r.stderr.strip()[-300:]))
            continue
        d = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append((f"3D pass-by, 48 m, h={h:g} m, {d['dofs']} dofs, dt {dt * 1e3:g} ms", d["passby_s"], "< 1200 s",
                     f"{d['steps']} steps, {d['passby_s'] / d['steps']:.2f} s/step; assembly {d['assembly_s']:.0f} s; "
                     f"2D at the same dt {d['passby_2d_s']:.2f} s: 3D/2D = {d['passby_s'] / d['passby_2d_s']:.0f}; "
                     f"peak {d['peak_memory_gb']:.1f} GB"))
    return rows


CASES = {"startup": bench_startup, "passby": bench_passby, "receptance": bench_receptance,
         "receptance3d": bench_receptance3d, "settlement": bench_settlement,
         "diagnosis": bench_diagnosis, "diagnosis2": lambda: bench_diagnosis(two=True), "fe3d": bench_fe3d,
         "passby3d": bench_passby3d}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("cases", nargs="*", default=list(CASES), help=f"subset of {list(CASES)}")
    parser.add_argument("--fe3d-child", help=argparse.SUPPRESS)
    parser.add_argument("--passby3d-child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.fe3d_child:
        import json

        h, backend = args.fe3d_child.split(":")
        print(json.dumps(fe3d_child(float(h), backend)))
        return 0
    if args.passby3d_child:
        import json

        h, dt = args.passby3d_child.split(":")
        print(json.dumps(passby3d_child(float(h), float(dt))))
        return 0
    rows = []
    for name in args.cases:
        try:
            rows += CASES[name]()
        except ImportError as exc:  # a case whose feature is not built yet
            rows.append((name, float("nan"), "-", f"skipped: {exc}"))
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}")
    print()
    print("| case | wall time [s] | target | notes |")
    print("| --- | --- | --- | --- |")
    for case, t, target, notes in rows:
        print(f"| {case} | {t:.2f} | {target} | {notes} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
