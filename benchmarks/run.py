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


def bench_diagnosis() -> list[tuple[str, float, str, str]]:
    import tempfile
    from pathlib import Path

    from tz3d.compare.diagnose import diagnose
    from tz3d.measurements.synth import synthesize
    from tz3d.params import Effect

    site = default_site()
    with tempfile.TemporaryDirectory() as tmp:
        path = synthesize(site, [Effect("voided_sleepers", {"sleepers": (5,), "gaps_m": (0.001,)})],
                          Path(tmp) / "bundle", noise=0.03, seed=5)
        t, diag = timed(lambda: diagnose(site, path), repeat=1)
    first = diag.fits[0]
    return [("diagnosis, whole catalogue (4 rec + 8 th + 2 settlement)", t, "< 300 s",
             f"{diag.baseline.evaluations + sum(f.evaluations for f in diag.fits)} model runs; first: "
             f"{first.kind} significant={first.significant}")]


CASES = {"passby": bench_passby, "receptance": bench_receptance, "settlement": bench_settlement,
         "diagnosis": bench_diagnosis}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("cases", nargs="*", default=list(CASES), help=f"subset of {list(CASES)}")
    args = parser.parse_args()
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
