"""Speed benchmarks (``make bench``): prints a table; targets are in docs/benchmarks.md.

Each case runs once after a warm-up (imports, first-call overheads); wall times vary
+-20 % on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable

import numpy as np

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

    from tz3d.compare.diagnose import diagnose
    from tz3d.workflows.acceptance import DOUBLE, SINGLE, case_bundle

    case = DOUBLE[1] if two else SINGLE[1]
    with tempfile.TemporaryDirectory() as tmp:
        site, path = case_bundle(case, tmp)
        t, diag = timed(lambda: diagnose(site, path), repeat=1)
    runs = diag.baseline.evaluations + sum(f.evaluations for f in diag.fits)
    return [(f"diagnosis, whole catalogue, {case.name} (independent form, 4 rec + 8 th)", t,
             "< 480 s" if two else "< 300 s",
             f"{runs} model runs; selected: {', '.join(f.kind for f in diag.selected) or 'none'}")]


def bench_acceptance() -> list[tuple[str, float, str, str]]:
    """Issue 32, item 7, from the committed records of every measured acceptance set (frozen
    before it was diagnosed, diagnosed once; docs/diagnosis.md): per class and form the count
    that passed today's judge and the longest diagnosis. Reads records, runs no diagnosis: the
    sets themselves run in make test-slow (tests/test_diagnosis_independent.py)."""
    from tz3d.workflows.acceptance import CASE_CLASSES, measured_summary

    target = {"single": "< 300 s; 9 of 10", "two": "< 480 s; 3 of 4", "null": "at most 1 of 10 wrong",
              "foreign": "none misattributed"}  # issue 32, item 7
    rows = []
    for cls, forms in measured_summary()["classes"].items():
        for form, e in sorted(forms.items()):
            rows.append((f"acceptance records: {CASE_CLASSES[cls]}, {form} form", max(e["times_s"]), target[cls],
                         f"{e['passed']} of {e['n']} passed"))
    return rows


def bench_diagnosis3d() -> list[tuple[str, float, str, str]]:
    """``tz3d diagnose --model 3d --apply`` at the default mesh (issue 14, item 3): a bundle made
    by the 3D model in another form than the one that fits it (a fixed bottom, the 2D nuisance
    parameters spread by 10 %, which the 3D refit does not fit; a soft spot under sleepers 10-11
    at factor 0.5, the default channels, the independent form's noise; not timed), the whole
    catalogue ranked in 2D, the best two refitted in 3D by output space mapping, and the applied
    site scored by ``compare --model 3d``. Target 30 min."""
    import tempfile
    from pathlib import Path

    from tz3d.compare.diagnose3d import FIDELITY_3D
    from tz3d.compare.objective import full_comparison
    from tz3d.measurements import read_bundle
    from tz3d.params import Effect, load_site
    from tz3d.workflows.diagnose import run_diagnose
    from tz3d.workflows.synth import synthesize

    site = default_site()
    spot = Effect("support_stiffness_variation", {"sleepers": [10, 11], "factor": 0.5})
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        truth = site.replace(solid3d={"bottom_boundary": "fixed"})
        path = synthesize(truth, [spot], Path(tmp) / "bundle", seed=7, form="3d", noise=0.03, parameter_spread=0.1)
        t_make = time.perf_counter() - t0
        t, res = timed(lambda: run_diagnose(site, path, Path(tmp) / "out", model="3d", apply=True), repeat=1)
        d3 = res.diagnosis_3d
        after = full_comparison(load_site(res.site_path), read_bundle(path), FIDELITY_3D, "3d").total
    def nuisance(r) -> str:
        return ", ".join(f"{k} x {f:.2f}" for k, f in r.nuisance.items()) or "no nuisance"

    refits = "; ".join(f"{r.kind} x {r.scale:.2f}: {r.error_before:.2f} -> {r.error_nominal:.2f} (magnitude alone) -> "
                       f"{r.error_after:.2f} (with {nuisance(r)}) in {len(r.runs)} 3D runs, {r.wall_time_s:.0f} s"
                       for r in d3.refits)
    return [("diagnose --model 3d --apply, default mesh, 3D-made bundle (soft spot s10-11 x 0.5)", t, "< 1800 s",
             f"2D stage {d3.diagnosis.wall_time_s:.0f} s, selected {', '.join(f.kind for f in d3.diagnosis.selected)}; "
             f"3D stage {d3.wall_time_s:.0f} s: baseline {d3.baseline_error:.2f}; {refits}; best "
             f"{d3.best.kind if d3.best else 'none'}; the applied site's 3D error, scored anew (not timed) {after:.2f}; "
             f"bundle made in {t_make:.0f} s (not timed)")]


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
    program = [str(Path(sys.executable).parent / "tz3d")]
    # the same command through cli.main, which leaves Dask visible to xarray (before 2026-12-25 the
    # program did too): the start-up that hiding it saves, measured in the same run
    with_dask = [sys.executable, "-c", "import sys; from tz3d.cli import main; sys.exit(main())"]
    walls: dict[str, list[float]] = {"program": [], "with_dask": []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(3):  # alternated, so that a slower minute hits both
            for name, cmd in (("program", program), ("with_dask", with_dask)):
                out = Path(tmp) / f"{name}{k}"
                t0 = time.perf_counter()
                subprocess.run([*cmd, "run", "--model", "2d", "--out", str(out), "--quiet"], check=True)
                walls[name].append(time.perf_counter() - t0)
        travel = json.loads((out / "summary.json").read_text())["travel_m"]
    wall, wall_dask = min(walls["program"]), min(walls["with_dask"])
    ratio = wall / travel / ref_per_m
    return [("reference 2D pass-by (SciPy splu, Newton on 4 contacts, dt 0.1 ms), time loop", ref["wall_time_s"],
             "baseline", f"{ref['travel_m']:g} m travel, {ref['steps']} steps, {ref['dofs']} dofs: "
                         f"{ref_per_m:.3f} s/m"),
            ("`tz3d run --model 2d` through cli.main, Dask visible to xarray", wall_dask, "baseline",
             f"{wall_dask / travel:.3f} s/m = {wall_dask / travel / ref_per_m:.2f}x the reference"),
            ("`tz3d run --model 2d`, whole process", wall, "<= 0.25x the reference per metre; 0.040 s/m",
             f"{travel:.1f} m travel: {wall / travel:.3f} s/m = {ratio:.2f}x the reference; best of 3 "
             f"({', '.join(f'{w:.2f}' for w in walls['program'])} s; through cli.main "
             f"{', '.join(f'{w:.2f}' for w in walls['with_dask'])} s)")]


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
    from tz3d.solvers.linear import factorize_system

    site = default_site().replace(solid3d={"linear_solver": backend, "mesh_size_m": mesh_size})
    out = {"mesh_size_m": mesh_size, "backend": backend}
    with tempfile.TemporaryDirectory() as cache:
        t0 = time.perf_counter()
        tmesh = transition_mesh(site, cache=cache)
        out["mesh_s"] = time.perf_counter() - t0
        out["nodes"] = int(tmesh.mesh.p.shape[1])
        out["hexahedra"] = int(tmesh.mesh.t.shape[1])
        t0 = time.perf_counter()
        system = assemble_track_3d(site, tmesh=tmesh)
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
            lu = factorize_system(system, A)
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


def bare_back_substitution(system, dt: float, repeat: int = 10) -> tuple[float, float]:
    """One back-substitution of the pass-by's Newmark matrix, alone (the floor of a step: issue
    15 item 1): the best and the median of ``repeat``."""
    import numpy as np

    from tz3d.solvers.linear import blas_beside, factorize_system

    lu = factorize_system(system, system.K + (4 / dt**2) * system.M + (2 / dt) * system.C)
    b = np.array(system.f_gravity)
    times = []
    with blas_beside(system.backend):
        for _ in range(repeat):
            t0 = time.perf_counter()
            lu.solve(b)
            times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


FLOOR_EVERY = 10  # steps between the bare back-substitutions timed inside a pass-by


class InterleavedFloor:
    """The floor of a step at the step's own moments. The pass-by's Newmark factor is wrapped:
    every FLOOR_EVERY-th step, just before its predictor solve, two more back-substitutions of
    the same factor are timed on a fixed right-hand side (the track's gravity load). The first
    follows the step's other work, as the predictor's own solve does ("after work"); the second
    follows the first, as in a loop of bare solves ("alone"), and is the floor of the ratio. The
    predictor solves are timed too. This machine's back-substitution drifts by 20-30 % within
    minutes (37-49 ms in one hour of the fifteenth session), so a floor measured only before or
    after the pass-by is not the one its steps ran against. The step time is the loop's time less
    the inserted solves. Benchmark instrumentation only: the product is not changed."""

    def __init__(self, rhs: np.ndarray, every: int = FLOOR_EVERY) -> None:
        self.rhs, self.every = rhs, every
        self.after_work: list[float] = []
        self.alone: list[float] = []
        self.predictor: list[float] = []

    def inserted_s(self) -> float:
        return float(np.sum(self.after_work) + np.sum(self.alone))

    def __enter__(self) -> InterleavedFloor:
        import tz3d.solvers.newmark as newmark

        self._module, self._factorize = newmark, newmark.factorize

        def factorize(*args, **kwargs):
            lu = self._factorize(*args, **kwargs)
            solve = lu.solve

            def timed_solve(b, *a, **k):
                if np.ndim(b) != 1:  # the rail and contact columns: multi-RHS blocks
                    return solve(b, *a, **k)
                if len(self.predictor) % self.every == 0:
                    t0 = time.perf_counter()
                    solve(self.rhs)
                    t1 = time.perf_counter()
                    solve(self.rhs)
                    self.after_work.append(t1 - t0)
                    self.alone.append(time.perf_counter() - t1)
                t0 = time.perf_counter()
                out = solve(b, *a, **k)
                self.predictor.append(time.perf_counter() - t0)
                return out

            lu.solve = timed_solve
            return lu

        newmark.factorize = factorize
        return self

    def __exit__(self, *exc) -> None:
        self._module.factorize = self._factorize


def passby3d_child(mesh_size: float, dt: float) -> dict:
    import resource

    from tz3d.simulate import assemble, simulate_passby

    site = default_site()
    t0 = time.perf_counter()
    system = assemble(site.replace(solid3d={"mesh_size_m": mesh_size}), "3d")
    t_asm = time.perf_counter() - t0
    # the floor as in earlier sessions too: the best of ten alone, before and after the pass-by
    bare_before, median_before = bare_back_substitution(system, dt)
    t0 = time.perf_counter()
    with InterleavedFloor(np.array(system.f_gravity)) as fl:
        ds = simulate_passby(site, "3d", system=system, dt=dt)
    t_run = time.perf_counter() - t0
    t0 = time.perf_counter()
    ds2 = simulate_passby(site, "2d", dt=dt)
    t_2d = time.perf_counter() - t0
    bare_after, median_after = bare_back_substitution(system, dt)
    steps = ds.attrs["steps"]
    inserted = fl.inserted_s()
    return {"mesh_size_m": mesh_size, "dofs": system.n_dof, "steps": steps, "dt_s": dt,
            "assembly_s": t_asm, "passby_s": t_run - inserted, "passby_2d_s": t_2d,
            "bare_solve_s": min(bare_before, bare_after), "bare_before_s": bare_before, "bare_after_s": bare_after,
            "bare_median_before_s": median_before, "bare_median_after_s": median_after,
            "step_s": (ds.attrs["step_loop_wall_time_s"] - inserted) / steps,
            "floor_mean_s": float(np.mean(fl.alone)), "floor_median_s": float(np.median(fl.alone)),
            "floor_p10_p90_s": np.percentile(fl.alone, [10, 90]).tolist(), "floor_samples": len(fl.alone),
            "after_work_mean_s": float(np.mean(fl.after_work)),
            "predictor_solve_mean_s": float(np.mean(fl.predictor)),
            "peak_s5_force_3d": float(ds.sleeper_ballast_force.sel(sleeper=5).max()),
            "peak_s5_force_2d": float(ds2.sleeper_ballast_force.sel(sleeper=5).max()),
            "peak_memory_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2}


CONVERGENCE_LEVELS = (0.6, 0.3, 0.15)  # mesh_size_m; ballast 2, 2, 4 and sub-ballast 1, 2, 4 elements thick
CONVERGENCE_SLEEPERS = (5, 11)
CONVERGENCE_QUANTITIES = ("sleeper_displacement", "sleeper_ballast_force", "rail_bending_moment")
CONVERGENCE_HZ = (24.0, 54.0, 119.0)  # the default mesh's point-receptance resonances at sleeper 24


def convergence_child(mesh_size: float) -> dict:
    """One mesh level in a fresh process: a pass-by over the sensed span (the leading wheel from
    5 m before sleeper 11 to the rear wheel 2 m past sleeper 5; dt 2 ms) and the point receptance
    at sleeper 24 by direct solves at CONVERGENCE_HZ."""
    import resource

    import numpy as np

    from tz3d.layout import build_layout
    from tz3d.simulate import assemble, compute_receptance, passby_span, simulate_passby, train_induced
    from tz3d.vehicle import build_vehicle

    site = default_site()
    lay = build_layout(site)
    span = float(np.ptp(build_vehicle(site).positions(0.0)))
    x11, x5 = lay.sleeper_position(11), lay.sleeper_position(5)
    x_start, _ = passby_span(site)
    short = site.replace(analysis={"lead_in_m": site.analysis.lead_in_m + x_start - (x11 + 5.0)})
    t0 = time.perf_counter()
    system = assemble(short.replace(solid3d={"mesh_size_m": mesh_size}), "3d")
    t_asm = time.perf_counter() - t0
    t0 = time.perf_counter()
    ds = simulate_passby(short, "3d", system=system, dt=2e-3, x_lead_end=x5 - 2.0 - span)
    t_run = time.perf_counter() - t0
    out = {"mesh_size_m": mesh_size, "dofs": system.n_dof, "steps": ds.attrs["steps"], "assembly_s": t_asm,
           "passby_s": t_run}
    for q in CONVERGENCE_QUANTITIES:
        for sl in CONVERGENCE_SLEEPERS:
            out[f"{q}_s{sl}"] = float(np.nanmax(np.abs(train_induced(ds, q).sel(sleeper=sl).values)))
    t0 = time.perf_counter()
    rec = compute_receptance(site, 24, "3d", system=system, freqs=np.array(CONVERGENCE_HZ), method="direct")
    out["receptance_s"] = time.perf_counter() - t0
    for f, m in zip(CONVERGENCE_HZ, rec.receptance_magnitude.sel(response="point").values, strict=True):
        out[f"receptance_{f:g}hz"] = float(m)
    out["peak_memory_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    return out


def richardson(values: list[float], ratio: float = 2.0) -> tuple[float, float]:
    """The extrapolated value and the observed order from three levels refined by ``ratio``
    (coarse first); (nan, nan) when the differences do not shrink (not in the asymptotic range)."""
    import math

    f1, f2, f3 = values
    d1, d2 = f2 - f1, f3 - f2
    if d1 == 0 or d2 == 0 or d2 / d1 <= 0 or abs(d2) >= abs(d1):
        return float("nan"), float("nan")
    p = math.log(d1 / d2) / math.log(ratio)
    return f3 + d2 / (ratio**p - 1), p


def bench_convergence3d() -> list[tuple[str, float, str, str]]:
    """Mesh convergence of the 3D model (issue 12, item 1): per level the dofs, the pass-by peaks
    (train-induced) at sleepers 5 and 11 and the receptance at the resonances; the Richardson
    value from the three levels and the default mesh's (0.3 m) error against it. The wall time
    is the three levels' total; the table goes to docs/model3d.md."""
    import json
    import subprocess

    levels = []
    t_all = time.perf_counter()
    for h in CONVERGENCE_LEVELS:
        r = subprocess.run([sys.executable, __file__, "--convergence-child", f"{h}"], capture_output=True, text=True)
        if r.returncode != 0:
            return [(f"3D mesh convergence h={h:g} m", float("nan"), "-", "failed: " + r.stderr.strip()[-300:])]
        levels.append(json.loads(r.stdout.strip().splitlines()[-1]))
    total = time.perf_counter() - t_all
    print(json.dumps(levels), file=sys.stderr)
    keys = [f"{q}_s{sl}" for q in CONVERGENCE_QUANTITIES for sl in CONVERGENCE_SLEEPERS] + \
        [f"receptance_{f:g}hz" for f in CONVERGENCE_HZ]
    default = CONVERGENCE_LEVELS.index(0.3)
    notes = []
    for k in keys:
        vals = [lv[k] for lv in levels]
        ext, p = richardson(vals)
        err = (vals[default] / ext - 1) * 100 if ext == ext else float("nan")
        last = (vals[default] / vals[-1] - 1) * 100
        notes.append(f"{k}: {' / '.join(f'{v:.4g}' for v in vals)}; Richardson {ext:.4g} (order {p:.2f}), "
                     f"0.3 m error {err:+.1f} % ({last:+.1f} % against 0.15 m)")
    dofs = " / ".join(str(lv["dofs"]) for lv in levels)
    times = " / ".join(f"{lv['assembly_s'] + lv['passby_s'] + lv['receptance_s']:.0f}" for lv in levels)
    return [(f"3D mesh convergence, h = {' / '.join(f'{h:g}' for h in CONVERGENCE_LEVELS)} m: {dofs} dofs", total,
             "-", f"per level {times} s; " + "; ".join(notes))]


CALIBRATION_BENCH_BAND_HZ = (2.0, 500.0)  # the 2D model's receptances exist below a hammer test's 20 Hz


def bench_calibrate3d() -> list[tuple[str, float, str, str]]:
    """``tz3d calibrate --model 3d`` at the default mesh (coarse to fine) against the default
    2D site's receptances (ballasted point and cross at sleeper 25, transfer from 25 to 28, slab point at -16;
    noise-free, so the remaining error is the models' difference in form) over 2-500 Hz: the
    model's data go below a hammer test's 20 Hz, where the quasi-static stiffness under a
    passing bogie shows. It starts from the source's 3D model (SOURCE_3D) on the viscous-spring
    bottom and fits the ballasted trackbed and the soil; the default site's 3D section holds its
    result (params/solid.py). Then the like-with-like pass-by peaks of the source's and the
    calibrated 3D model against the 2D model's at sleepers 5 and 11 (issue 12, items 3 and 4):
    targets 30 min, 20 %."""
    import dataclasses
    import json
    import tempfile
    from pathlib import Path

    import numpy as np

    from tz3d.compare.calibrate3d import SOIL, calibrate_3d, parameters_for
    from tz3d.measurements import read_bundle
    from tz3d.params.solid import SOURCE_3D
    from tz3d.simulate import simulate_passby, train_induced
    from tz3d.workflows.synth import ChannelSpec, default_channels, synthesize

    site = default_site()
    channels = [c for c in default_channels() if c.id in ("rec-ballasted-point", "rec-ballasted-cross",
                                                         "rec-slab-point")]
    # a transfer receptance 3 sleepers from the hammer (as a track-decay-rate test measures):
    # how far a wheel load spreads, which the soil moduli set and the point receptances do not pin
    channels.append(ChannelSpec("rec-ballasted-transfer", "receptance", excitation={"sleeper": 25, "at": "midspan"},
                                response={"sleeper": 28, "at": "railseat"}))
    with tempfile.TemporaryDirectory() as tmp:
        path = synthesize(site, [], Path(tmp) / "bundle", noise=0.0, parameter_spread=0.0, channels=channels)
        bundle = read_bundle(path)
        bundle = dataclasses.replace(bundle, channels=tuple(dataclasses.replace(c, valid_hz=CALIBRATION_BENCH_BAND_HZ)
                                                            for c in bundle.channels))
        # the ballasted trackbed (the 3D model's own inputs: the superstructure is the 2D model's, as
        # in the source), soil included, so that the result can be the default site's 3D section;
        # not the slab support: it chases the 2D slab's 20 Hz resonance, which the 3D slab does
        # not have, down to a factor 0.19, where the pass-by diverges (docs/model3d.md)
        names = tuple(p.name for p in parameters_for(bundle) if p.section in ("materials3d", "solid3d")
                      and p.key != "slab_support_modulus_factor") + tuple(f"{sec}.{key}" for sec, key in sorted(SOIL))
        # from the source's 3D model on the viscous-spring bottom (over a fixed bottom a softer
        # soil rings near 10 Hz)
        source = site.replace(**SOURCE_3D)
        start = source.replace(solid3d={"bottom_boundary": "viscous_spring"})
        t, summary = timed(lambda: calibrate_3d(start, bundle, names=names, progress=print,
                                                band=CALIBRATION_BENCH_BAND_HZ), repeat=1)
        calibrated = summary.pop("site")
        (Path(__file__).parent / "out").mkdir(exist_ok=True)
        from tz3d.params import save_site

        save_site(calibrated, Path(__file__).parent / "out" / "calibrated_3d_on_2d.toml")
    print(json.dumps({k: summary[k] for k in ("parameters_before", "parameters", "objective_before",
                                              "objective_after", "iterations", "factorisations")}), file=sys.stderr)
    pb2 = simulate_passby(site, "2d")
    pb3 = {name: simulate_passby(s, "3d") for name, s in (("source", source), ("calibrated", calibrated))}
    agree = []
    for q in ("sleeper_displacement", "sleeper_ballast_force", "rail_bending_moment"):
        for sl in (5, 11):
            a = float(np.nanmax(np.abs(train_induced(pb2, q).sel(sleeper=sl).values)))
            b = {n: float(np.nanmax(np.abs(train_induced(d, q).sel(sleeper=sl).values))) for n, d in pb3.items()}
            agree.append(f"{q} s{sl}: 3D/2D - 1 = {(b['source'] / a - 1) * 100:+.0f} % -> "
                         f"{(b['calibrated'] / a - 1) * 100:+.0f} %")
    params = ", ".join(f"{k.split('.')[-1]} {summary['parameters_before'][k]:.3g} -> {v:.3g}"
                       for k, v in summary["parameters"].items())
    coarse = summary.get("coarse", {})
    stages = (f"coarse {coarse['mesh_size_m']:g} m: {coarse['iterations']} iterations, {coarse['wall_time_s']:.0f} s, "
              f"Phi -> {coarse['objective_after']:.3g}; target mesh from {summary['objective_start_on_target_mesh']:.3g}; "
              if coarse else "")
    return [("3D calibration on the 2D site's receptances (2-500 Hz), default mesh", t, "< 1800 s",
             f"Phi {summary['objective_before']:.3g} -> {summary['objective_after']:.3g} in {summary['iterations']} "
             f"iterations, {summary['factorisations']} factorisations ({stages}); {params}; at bounds: "
             f"{', '.join(summary['at_bounds']) or 'none'}"),
            ("calibrated 3D against 2D, train-induced pass-by peaks", float("nan"), "within 20 %", "; ".join(agree))]


VALIDATION_MESH_M = 0.6  # the calibration-apart-from-validation bench's mesh (a calibration there: minutes)
VALIDATION_BAND_HZ = (20.0, 200.0)


def bench_validate3d(mesh_size_m: float = VALIDATION_MESH_M) -> list[tuple[str, float, str, str]]:
    """Issue 34, item 4: calibration kept apart from validation. A bundle of the independent
    2D form (finer rail, clamped ends, perturbed unfitted parameters, coloured noise: not the
    3D model's own output) holds four receptances and the pass-by's sleeper displacements and
    rail moments at sleepers 5 and 11. ``calibrate_3d`` fits the 3D inputs, soil included, to
    the receptances only (20-200 Hz, beyond what the 0.6 m mesh resolves, which the summary
    says); the pass-by channels, which the fit never saw, then validate it, per channel,
    against the same for the default site's 3D section. Each fitted input's 95 % interval and
    whether the data pin it are reported. ``mesh_size_m``: the 3D model's mesh for the fit and
    the validation (``validate3d_default_mesh``: the default site's 0.3 m)."""
    import dataclasses
    import tempfile
    from pathlib import Path

    from tz3d.compare.calibrate3d import SOIL, calibrate_3d, parameters_for
    from tz3d.compare.metrics import compare_prediction
    from tz3d.compare.predict import predict
    from tz3d.measurements import read_bundle
    from tz3d.workflows.synth import ChannelSpec, default_channels, synthesize

    site = default_site().replace(solid3d={"mesh_size_m": mesh_size_m})
    channels = [c for c in default_channels(sensor_sleepers=(5, 11)) if c.kind != "settlement"]
    channels.append(ChannelSpec("rec-ballasted-transfer", "receptance", excitation={"sleeper": 25, "at": "midspan"},
                                response={"sleeper": 28, "at": "railseat"}))
    with tempfile.TemporaryDirectory() as tmp:
        path = synthesize(default_site(), [], Path(tmp) / "bundle", noise=0.03, seed=34, channels=channels,
                          form="independent")
        bundle = read_bundle(path)
    receptances = dataclasses.replace(bundle, channels=tuple(c for c in bundle.channels if c.kind == "receptance"))
    passby = dataclasses.replace(bundle, channels=tuple(c for c in bundle.channels if c.kind == "time_history"))
    # not the slab support: as in bench_calibrate3d it chases the 2D slab's sharp 20 Hz resonance,
    # and on the first run of this bench (2026-12-24) the calibrated site's pass-by then diverged
    # (slab contact chatter at the slab end, 42 of 1 116 contact elements)
    names = tuple(p.name for p in parameters_for(receptances) if p.key != "slab_support_modulus_factor") + tuple(
        f"{sec}.{key}" for sec, key in sorted(SOIL))
    t, summary = timed(lambda: calibrate_3d(site, receptances, names=names, band=VALIDATION_BAND_HZ,
                                            progress=lambda m: print(m, file=sys.stderr)), repeat=1)
    calibrated = summary["site"]
    print(json.dumps({k: v for k, v in summary.items() if k not in ("site", "curves", "resolution")}, default=str),
          file=sys.stderr, flush=True)  # kept even if a validation run fails
    scores = {}
    for label, s in (("default", site), ("calibrated", calibrated)):
        comp = compare_prediction(passby, predict(s, passby, model="3d"))
        scores[label] = {c.id: (c.normalised, c.peak_error) for c in comp.channels}
        scores[label]["total"] = (comp.total, None)
    fitted = "; ".join(f"{k.split('.')[-1]} {v:.3g} ({summary['intervals'][k][0]:.3g}-{summary['intervals'][k][1]:.3g})"
                       + (" NOT PINNED" if k in summary["not_pinned"] else "") for k, v in summary["parameters"].items())
    order = "; ".join(f"{i['lower']} < {i['upper']} ({'demanded' if i['demanded_by_data'] else 'not demanded'} by the "
                      f"data)" for i in summary["layer_order_inverted"]) or "kept"
    if (untied := summary.get("layer_order_untied")) is not None:
        order += " by tying " + "; ".join(
            f"{i['lower']} to {i['upper']} (untied: {i['lower_pa'] / 1e6:.0f} < {i['upper_pa'] / 1e6:.0f} MPa, not demanded)"
            for i in untied["layer_order_inverted"]) + f", Phi {untied['objective_after']:.3g} untied"
    valid = "; ".join(f"{cid}: {scores['default'][cid][0]:.2f} -> {scores['calibrated'][cid][0]:.2f} noise units"
                      + (f" (peak {scores['default'][cid][1]:+.1%} -> {scores['calibrated'][cid][1]:+.1%})"
                         if scores["default"][cid][1] is not None else "") for cid in scores["default"])
    print(json.dumps({"validation": scores}, default=str), file=sys.stderr)
    return [(f"3D calibration on an independent-form bundle's receptances, {mesh_size_m:g} m mesh", t, "-",
             f"Phi {summary['objective_before']:.3g} -> {summary['objective_after']:.3g} in {summary['iterations']} "
             f"iterations (band {VALIDATION_BAND_HZ[0]:g}-{VALIDATION_BAND_HZ[1]:g} Hz; the mesh resolves "
             f"{summary['resolved_hz']:.0f} Hz); {fitted}; layer order {order}"),
            ("validation on the pass-by channels the fit never saw (default site -> calibrated)", float("nan"), "-",
             valid)]


def bench_passby3d() -> list[tuple[str, float, str, str]]:
    import json
    import subprocess

    rows = []
    for h, dt in ((0.3, 2e-3), (0.15, 2e-3)):
        r = subprocess.run([sys.executable, __file__, "--passby3d-child", f"{h}:{dt}"], capture_output=True, text=True)
        if r.returncode != 0:
            rows.append((f"3D pass-by h={h:g} m", float("nan"), "< 900 s at 0.15 m", "failed: " + r.stderr.strip()[-300:]))
            continue
        d = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append((f"3D pass-by, 48 m, h={h:g} m, {d['dofs']} dofs, dt {dt * 1e3:g} ms", d["passby_s"], "< 900 s at 0.15 m",
                     f"{d['steps']} steps: a step {d['step_s']:.4f} s ({d['passby_s'] / d['steps']:.4f} s with the "
                     f"set-up); the same factor's bare back-substitution, timed every {FLOOR_EVERY} steps among them: "
                     f"mean {d['floor_mean_s']:.4f} s (median {d['floor_median_s']:.4f}, 10-90 % "
                     f"{d['floor_p10_p90_s'][0]:.4f}-{d['floor_p10_p90_s'][1]:.4f}, {d['floor_samples']} solves; "
                     f"right after a step's work {d['after_work_mean_s']:.4f}, the predictor's own "
                     f"{d['predictor_solve_mean_s']:.4f}): a step {d['step_s'] / d['floor_mean_s']:.2f}x "
                     f"(target 1.3x), with the set-up {d['passby_s'] / d['steps'] / d['floor_mean_s']:.2f}x; against "
                     f"the best of ten alone ({d['bare_before_s']:.4f} before, {d['bare_after_s']:.4f} after; their medians "
                     f"{d['bare_median_before_s']:.4f}, {d['bare_median_after_s']:.4f}) "
                     f"{d['step_s'] / d['bare_solve_s']:.2f}x; assembly {d['assembly_s']:.0f} s; "
                     f"2D at the same dt {d['passby_2d_s']:.2f} s: 3D/2D = {d['passby_s'] / d['passby_2d_s']:.0f}; "
                     f"peak {d['peak_memory_gb']:.1f} GB"))
    return rows


def reduced3d_child(mesh_size: float) -> dict:
    """One full and one reduced-order 3D pass-by of the default site at ``mesh_size``, in this
    process one after the other (issue 35, items 4-5): times, and the reduced pass-by's errors
    against the full one (the agreement test's measures, tests/test_reduction.py)."""
    import time as _t

    import numpy as np

    from tz3d.simulate import assemble, simulate_passby, train_induced

    site = default_site().replace(solid3d={"mesh_size_m": mesh_size})
    system = assemble(site, "3d")
    t0 = _t.perf_counter()
    ref = simulate_passby(site, "3d", system=system)
    t_full = _t.perf_counter() - t0
    reduced_site = site.replace(solid3d={"reduction": "constraint_modes"})
    t0 = _t.perf_counter()
    red = simulate_passby(reduced_site, "3d", system=system)
    t_red = _t.perf_counter() - t0
    out = {"dofs": system.n_dof, "full_s": t_full, "reduced_s": t_red, "build_s": red.attrs["reduction_build_s"],
           "reduced_loop_s": red.attrs["step_loop_wall_time_s"], "full_loop_s": ref.attrs["step_loop_wall_time_s"],
           "coordinates": int(red.attrs["reduced_coordinates"]),
           "enrichments": int(red.attrs["reduction_enrichments"]),
           "check": float(red.attrs["reduction_check_estimate"])}
    for name in ("sleeper_displacement", "sleeper_ballast_force", "rail_bending_moment"):
        a, b = train_induced(ref, name).values, train_induced(red, name).values
        keep = np.isfinite(a).all(axis=0)
        a, b = a[:, keep], b[:, keep]
        peak = np.abs(a).max(axis=0)
        big = peak >= 0.2 * peak.max()
        out[name] = (float(np.max(np.abs(np.abs(b).max(axis=0) - peak)[big] / peak[big])),
                     float(np.max(np.sqrt(np.mean((a - b) ** 2, axis=0))[big] / peak[big])))
    for name in ("p_am", "q_am"):
        a, b = ref[name].values, red[name].values
        big = a >= 0.1 * a.max()
        err = np.abs(b[big] - a[big]) / a[big]
        out[name] = (float(np.percentile(err, 95)), float(err.max()))
    return out


def bench_reduced3d() -> list[tuple[str, float, str, str]]:
    import json
    import subprocess

    r = subprocess.run([sys.executable, __file__, "--reduced3d-child", "0.3"], capture_output=True, text=True)
    if r.returncode != 0:
        return [("3D pass-by, reduced-order model", float("nan"), "-", "failed: " + r.stderr.strip()[-300:])]
    d = json.loads(r.stdout.strip().splitlines()[-1])
    errors = "; ".join(f"{k} peak {d[k][0]:.2%}, RMS {d[k][1]:.2%}" for k in
                       ("sleeper_displacement", "sleeper_ballast_force", "rail_bending_moment"))
    return [(f"3D pass-by, 48 m, h=0.3 m, {d['dofs']} dofs: the full model (baseline)", d["full_s"], "-",
             f"its steps {d['full_loop_s']:.1f} s"),
            (f"the same pass-by on the reduced-order model ({d['coordinates']} coordinates)", d["reduced_s"],
             ">= 10x faster than the full, basis included",
             f"{d['full_s'] / d['reduced_s']:.2f}x; basis with its enrichments {d['build_s']:.0f} s, its steps "
             f"{d['reduced_loop_s']:.1f} s; {d['enrichments']} enrichment(s), check estimate {d['check']:.2%}; "
             f"{errors}; p_am 95 % within {d['p_am'][0]:.2%} (largest {d['p_am'][1]:.2%}), q_am "
             f"{d['q_am'][0]:.2%} ({d['q_am'][1]:.2%})")]


def petsc_child(mesh_size: float, methods: list[str], passby_m: float) -> dict:
    """One configuration of the PETSc backend (run under mpiexec by bench_petsc3d): the default
    site's closed-contact K u = f_gravity by each method, with setup, solve, Krylov iterations
    (a second solve from the first's solution beside it) and the difference from PARDISO's
    solution (kept in a file by the one-process run), then a short pass-by with the first
    method. Times are rank 0's; memory is rank 0's peak."""
    import resource
    import tempfile
    from pathlib import Path

    from tz3d.simulate import assemble, passby_span, simulate_passby
    from tz3d.solvers import mpi
    from tz3d.solvers.linear import factorize

    site = default_site().replace(solid3d={"linear_solver": "petsc", "petsc_method": methods[0]})
    t0 = time.perf_counter()
    system = assemble(site.replace(solid3d={"mesh_size_m": mesh_size}), "3d")
    out = {"dofs": system.n_dof, "ranks": mpi.size(), "assembly_s": time.perf_counter() - t0}
    K, f = system.K, system.f_gravity
    ref_path = Path(tempfile.gettempdir()) / f"tz3d-bench-pardiso-{mesh_size:g}.npy"
    if mpi.size() == 1:
        t0 = time.perf_counter()
        fac = factorize(K, "pardiso")
        t1 = time.perf_counter()
        ref = fac.solve(f)
        out["pardiso"] = {"setup_s": t1 - t0, "solve_s": time.perf_counter() - t1}
        np.save(ref_path, ref)
        del fac
    ref = np.load(ref_path)
    for m in methods:
        t0 = time.perf_counter()
        solver = factorize(K, "petsc", near_nullspace=system.solver_options["near_nullspace"], method=m)
        t1 = time.perf_counter()
        x = solver.solve(f)
        t2 = time.perf_counter()
        solver.solve(1.01 * f)
        out[m] = {"setup_s": t1 - t0, "solve_s": t2 - t1, "resolve_s": time.perf_counter() - t2,
                  "iterations": solver.iterations, "relative_difference": float(np.linalg.norm(x - ref) /
                                                                                 np.linalg.norm(ref))}
        del solver
    if passby_m > 0:
        x_start, _ = passby_span(site)
        t0 = time.perf_counter()
        ds = simulate_passby(site, "3d", system=system, dt=2e-3, x_lead_end=x_start - passby_m)
        out["passby"] = {"steps": int(ds.attrs["steps"]), "s_per_step": (time.perf_counter() - t0) / ds.attrs["steps"]}
        if mpi.size() == 1:  # the baseline in the same run: PARDISO's pass-by
            direct = assemble(default_site().replace(solid3d={"mesh_size_m": mesh_size}), "3d")
            t0 = time.perf_counter()
            ds = simulate_passby(default_site(), "3d", system=direct, dt=2e-3, x_lead_end=x_start - passby_m)
            out["passby_pardiso"] = {"steps": int(ds.attrs["steps"]),
                                     "s_per_step": (time.perf_counter() - t0) / ds.attrs["steps"]}
    out["peak_memory_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    return out


def bench_petsc3d() -> list[tuple[str, float, str, str]]:
    """The PETSc backend on the default mesh (issue 16): iterations of the AMG options, MUMPS on
    1 and 2 ranks against PARDISO, and a 2 m pass-by's time per step with each direct solver."""
    import json
    import shutil
    import subprocess

    env = {**os.environ, "OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1",
           "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    mpiexec = shutil.which("mpiexec")
    rows = []
    for ranks, methods, passby in ((1, "mumps,gamg,hypre", 2.0), (2, "mumps", 2.0)):
        cmd = [sys.executable, __file__, "--petsc-child", f"0.3:{methods}:{passby}"]
        if ranks > 1:
            if mpiexec is None:
                rows.append((f"PETSc on {ranks} ranks", float("nan"), "-", "skipped: no mpiexec"))
                continue
            cmd = [mpiexec, "-n", str(ranks), "--oversubscribe", *cmd]
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if r.returncode != 0:
            rows.append((f"PETSc on {ranks} ranks", float("nan"), "-", "failed: " + r.stderr.strip()[-300:]))
            continue
        d = json.loads(r.stdout.strip().splitlines()[-1])
        if "pardiso" in d:
            p = d["pardiso"]
            rows.append((f"static K u = f, {d['dofs']} dofs: PARDISO (1 process)", p["setup_s"] + p["solve_s"], "baseline",
                         f"factor {p['setup_s']:.1f} s, solve {p['solve_s']:.2f} s"))
        for m in methods.split(","):
            q = d[m]
            rows.append((f"static K u = f, {d['dofs']} dofs: PETSc {m}, {ranks} rank(s)", q["setup_s"] + q["solve_s"],
                         "-", f"setup {q['setup_s']:.1f} s, solve {q['solve_s']:.2f} s, iterations {q['iterations'][0]} "
                              f"(again from that solution: {q['iterations'][1]}, {q['resolve_s']:.2f} s); "
                              f"difference from PARDISO {q['relative_difference']:.1e}"))
        if "passby_pardiso" in d:
            rows.append((f"3D pass-by step, {d['dofs']} dofs: PARDISO (1 process)", d["passby_pardiso"]["s_per_step"],
                         "baseline", f"{d['passby_pardiso']['steps']} steps of 2 ms"))
        if "passby" in d:
            rows.append((f"3D pass-by step, {d['dofs']} dofs: PETSc {methods.split(',')[0]}, {ranks} rank(s)",
                         d["passby"]["s_per_step"], "-", f"{d['passby']['steps']} steps of 2 ms; assembly "
                         f"{d['assembly_s']:.0f} s; peak {d['peak_memory_gb']:.1f} GB per rank"))
    return rows


def static_child(argv: list[str]) -> dict:
    """One `tz3d` command in this process (bench_static1m): its wall time and peak memory."""
    import resource

    from tz3d.cli import main as tz3d_main
    from tz3d.solvers import mpi

    t0 = time.perf_counter()
    rc = tz3d_main(argv)
    return {"rc": rc, "wall_s": time.perf_counter() - t0, "rank": mpi.rank(),
            "peak_memory_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2}


def bench_static1m() -> list[tuple[str, float, str, str]]:
    """A static solve of over a million free dofs (issue 16, item 3): the default site at a
    0.105 m mesh (1 016 422 dofs), PARDISO (the baseline, same run) and PETSc MUMPS with its
    factors out of core (solid3d.petsc_out_of_core) on one rank and under `mpiexec -n 2`, each
    a whole `tz3d static` run from the mesh cache, which the first, timed apart, fills. Target
    10 min. Peak memory per rank; under mpiexec rank 0 holds the assembly, rank 1 its rows."""
    import json
    import subprocess
    import tempfile
    from pathlib import Path

    import xarray as xr

    from tz3d.params import save_site

    h = 0.105
    rows = []
    env = {**os.environ, "OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        env["MUMPS_OOC_TMPDIR"] = tmp
        site = Path(tmp) / "ooc.toml"
        save_site(default_site().replace(solid3d={"linear_solver": "petsc", "petsc_out_of_core": True}), site)
        runs = {"mesh": ["mesh", "--mesh-size", str(h), "--out", f"{tmp}/mesh"],
                "pardiso": ["static", "--model", "3d", "--mesh-size", str(h), "--solver", "pardiso", "--no-renders",
                            "--quiet", "--out", f"{tmp}/pardiso"],
                "petsc": ["static", "--model", "3d", "--mesh-size", str(h), "--config", str(site), "--no-renders",
                          "--quiet", "--out", f"{tmp}/petsc"],
                "petsc2": ["static", "--model", "3d", "--mesh-size", str(h), "--config", str(site), "--no-renders",
                           "--quiet", "--out", f"{tmp}/petsc2"]}
        ranks = {"petsc2": 2}
        res = {}
        for name, argv in runs.items():
            launch = [sys.executable]
            if name in ranks:  # one BLAS thread per rank: the ranks fill the cores
                launch = ["mpiexec", "-n", str(ranks[name]), "-x", "OMP_NUM_THREADS=1", "-x", "OPENBLAS_NUM_THREADS=1",
                          sys.executable]
            r = subprocess.run([*launch, __file__, "--static-child", json.dumps(argv)], capture_output=True, text=True,
                               env=env)
            lines = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
            # a crash, or an error tz3d reported (its message on stderr) with no result written
            if r.returncode != 0 or not lines or any(d["rc"] != 0 for d in lines):
                rows.append((f"static, h={h:g} m: {name}", float("nan"), "< 600 s", "failed: " + r.stderr.strip()[-300:]))
                return rows
            res[name] = {**next(d for d in lines if d["rank"] == 0),
                         "rank_memory_gb": [d["peak_memory_gb"] for d in sorted(lines, key=lambda d: d["rank"])]}
        ref = xr.open_dataset(f"{tmp}/pardiso/result.nc")["displacement"].values
        diff = {n: float(np.linalg.norm(xr.open_dataset(f"{tmp}/{n}/result.nc")["displacement"].values - ref)
                         / np.linalg.norm(ref)) for n in ranks.keys() | {"petsc"}}
        dofs = json.loads(Path(f"{tmp}/petsc/summary.json").read_text())["dofs"]
        solve = {n: json.loads(Path(f"{tmp}/{n}/summary.json").read_text())["wall_time_s"] for n in res if n != "mesh"}
    rows.append((f"mesh, h={h:g} m (fills the cache; not part of the target)", res["mesh"]["wall_s"], "-",
                 f"peak {res['mesh']['peak_memory_gb']:.1f} GB"))
    for name, label in (("pardiso", "PARDISO, one process (baseline)"), ("petsc", "PETSc MUMPS out of core, one rank"),
                        ("petsc2", "PETSc MUMPS out of core, `mpiexec -n 2`")):
        memory = " + ".join(f"{m:.1f}" for m in res[name]["rank_memory_gb"])
        rows.append((f"`tz3d static --model 3d`, {dofs} dofs: {label}", res[name]["wall_s"], "< 600 s",
                     f"static solve {solve[name]:.0f} s (the rest assembly and the geostatic tractions' solve); peak "
                     f"{memory} GB" + (f"; difference from PARDISO {diff[name]:.1e}" if name in diff else "")))
    return rows


def bench_settlement3d() -> list[tuple[str, float, str, str]]:
    """The iterative 3D settlement loop (issue 15, items 2-4) to 12 MGT at the default mesh beside the
    2D loop: steps, time per step, the settlement at sleepers 5 and 11 at 2, 8 and 12 MGT and the
    profile along the zone (benchmarks/out/settlement3d/: result.nc, the checkpoint, profile.png).
    Resumes from its checkpoint when interrupted."""
    from pathlib import Path

    from tz3d.reports.plots import plot_profile
    from tz3d.settlement import accumulate_settlement
    from tz3d.settlement.loop3d import settle_3d_loop

    site = default_site()
    out = Path(__file__).parent / "out" / "settlement3d"
    out.mkdir(parents=True, exist_ok=True)
    t3, ds3 = timed(lambda: settle_3d_loop(site, 12.0, out, log=lambda m: print(m, flush=True)), repeat=1)
    # baseline in the same run: the loop's first two steps with a set-up made anew for each pass-by
    t_base, base = timed(lambda: settle_3d_loop(site, 12.0, None, max_steps=2, reuse_setup=False,
                                                log=lambda m: print("baseline:", m, flush=True)), repeat=1)
    ds2 = accumulate_settlement(site, 12.0)
    rows = []
    steps = json.loads(ds3.attrs["passby_wall_times_s"])
    base_steps = json.loads(base.attrs["passby_wall_times_s"])
    same = float(np.max(np.abs(base.settlement.values - ds3.settlement.values[:3])))
    rows.append(("3D settlement loop to 12 MGT, default mesh", t3, "< 3600 s, >= 6 steps",
                 f"{ds3.attrs['steps']} steps at {', '.join(f'{v:.3g}' for v in ds3.traffic_mgt.values[1:])} MGT; "
                 f"pass-bys {', '.join(f'{v:.0f}' for v in steps)} s ({ds3.attrs['passbys_this_run']} in this run)"))
    rows.append(("baseline: its first 2 steps, each pass-by with its own set-up", t_base, "-",
                 f"pass-bys {', '.join(f'{v:.0f}' for v in base_steps)} s against {steps[0]:.0f}, {steps[1]:.0f} s "
                 f"with the set-up kept; the same settlement to {same:.1e} m"))
    for s in (5, 11):
        a3 = ds3.settlement.sel(sleeper=s).interp(traffic_mgt=[2.0, 8.0, 12.0]).values * 1e3
        a2 = ds2.settlement.sel(sleeper=s).interp(traffic_mgt=[2.0, 8.0, 12.0]).values * 1e3
        rows.append((f"settlement at sleeper {s}, 2/8/12 MGT: 3D vs 2D", float("nan"),
                     "3D(2) >= 3D(12)/2; 8, 12 MGT within 30 %",
                     f"3D {a3[0]:.2f}/{a3[1]:.2f}/{a3[2]:.2f} mm, 2D {a2[0]:.2f}/{a2[1]:.2f}/{a2[2]:.2f} mm: "
                     f"{100 * (a3[1] / a2[1] - 1):+.0f} % / {100 * (a3[2] / a2[2] - 1):+.0f} %"))
    shares = ", ".join(f"{k} {100 * float(ds3.layer_share.sel(layer=k)):.0f} % "
                       f"({100 * float(ds3.capped_share.sel(layer=k)):.0f} % capped)" for k in ds3.layer.values)
    rows.append(("3D settlement per layer (share from elements at the floor)", float("nan"), "-", shares))
    plot_profile(ds3.x.values, [("3D, 12 MGT", ds3.settlement.isel(traffic_mgt=-1).values * 1e3),
                                ("2D, 12 MGT", np.interp(ds3.x.values, ds2.x.values,
                                                         ds2.settlement.isel(traffic_mgt=-1).values) * 1e3)],
                 out / "profile.png", "Settlement [mm]", title="settlement along the zone at 12 MGT",
                 xlabel="x [m]", transition=False)
    return rows


def bench_settlement3d_reduced() -> list[tuple[str, float, str, str]]:
    """The 12 MGT 3D settlement loop at the default mesh on the full model (the baseline) and on
    the reduced-order model (issue 35, items 3-5), in this run: times and the settlement's
    difference."""
    from tz3d.settlement.loop3d import settle_3d_loop

    site = default_site()
    t_full, full = timed(lambda: settle_3d_loop(site, 12.0, None, log=lambda m: print("full:", m, flush=True)),
                         repeat=1)
    reduced_site = site.replace(solid3d={"reduction": "constraint_modes"})
    t_red, red = timed(lambda: settle_3d_loop(reduced_site, 12.0, None, log=lambda m: print("reduced:", m, flush=True)),
                       repeat=1)
    rows = []
    for name, t, ds in (("full model (baseline)", t_full, full), ("reduced-order model", t_red, red)):
        steps = json.loads(ds.attrs["passby_wall_times_s"])
        s12 = ds.settlement.isel(traffic_mgt=-1)
        rows.append((f"3D settlement loop to 12 MGT, default mesh, {name}", t, "reduced: < 180 s",
                     f"{ds.attrs['steps']} steps, pass-bys {', '.join(f'{v:.0f}' for v in steps)} s; 12 MGT: "
                     f"{float(s12.sel(sleeper=5)) * 1e3:.3f} / {float(s12.sel(sleeper=11)) * 1e3:.3f} mm at sleepers "
                     f"5 / 11"))
    a, b = full.settlement.isel(traffic_mgt=-1).values, red.settlement.isel(traffic_mgt=-1).values
    same_steps = full.traffic_mgt.size == red.traffic_mgt.size
    rows.append(("reduced against full at 12 MGT", float("nan"), "within 3 %",
                 f"largest difference {np.nanmax(np.abs(b - a)) * 1e3:.3f} mm, {np.nanmax(np.abs(b - a) / np.nanmax(a)):.2%} "
                 f"of the largest settlement; {t_full / t_red:.2f}x faster"
                 + ("" if same_steps else f" (steps differ: {full.traffic_mgt.size} against {red.traffic_mgt.size})")))
    return rows


CASES = {"startup": bench_startup, "passby": bench_passby, "receptance": bench_receptance,
         "receptance3d": bench_receptance3d, "settlement": bench_settlement,
         "diagnosis": bench_diagnosis, "diagnosis2": lambda: bench_diagnosis(two=True), "acceptance": bench_acceptance,
         "diagnosis3d": bench_diagnosis3d, "fe3d": bench_fe3d,
         "passby3d": bench_passby3d, "convergence3d": bench_convergence3d, "calibrate3d": bench_calibrate3d,
         "validate3d": bench_validate3d,
         "validate3d_default_mesh": lambda: bench_validate3d(default_site().solid3d.mesh_size_m),
         "settlement3d": bench_settlement3d, "petsc3d": bench_petsc3d, "static1m": bench_static1m,
         "reduced3d": bench_reduced3d, "settlement3d_reduced": bench_settlement3d_reduced}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("cases", nargs="*", default=list(CASES), help=f"subset of {list(CASES)}")
    parser.add_argument("--fe3d-child", help=argparse.SUPPRESS)
    parser.add_argument("--passby3d-child", help=argparse.SUPPRESS)
    parser.add_argument("--reduced3d-child", help=argparse.SUPPRESS)
    parser.add_argument("--convergence-child", help=argparse.SUPPRESS)
    parser.add_argument("--petsc-child", help=argparse.SUPPRESS)
    parser.add_argument("--static-child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.petsc_child:
        import json

        from tz3d.solvers import mpi

        if not mpi.lead():  # the other ranks serve rank 0's solves
            return 0
        h, methods, passby = args.petsc_child.split(":")
        print(json.dumps(petsc_child(float(h), methods.split(","), float(passby))))
        return 0
    if args.static_child:
        import json

        print(json.dumps(static_child(json.loads(args.static_child))))
        return 0
    if args.fe3d_child:
        import json

        h, backend = args.fe3d_child.split(":")
        print(json.dumps(fe3d_child(float(h), backend)))
        return 0
    if args.convergence_child:
        import json

        print(json.dumps(convergence_child(float(args.convergence_child))))
        return 0
    if args.passby3d_child:
        import json

        h, dt = args.passby3d_child.split(":")
        print(json.dumps(passby3d_child(float(h), float(dt))))
        return 0
    if args.reduced3d_child:
        import json

        print(json.dumps(reduced3d_child(float(args.reduced3d_child))))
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
