"""A 2D pass-by over the transition, and what a voided sleeper does to it.

The default site is the source's calibrated ballasted-to-3MB-slab transition. We run the two
bogies over it at 60 km/h, then hide a 1.5 mm void under sleeper 11 and run again: the
hanging sleeper moves down by roughly the gap before it finds the ballast, and its
neighbours take the load it cannot carry.
"""

from __future__ import annotations

import sys
from pathlib import Path

from tz3d.params import Effect, default_site
from tz3d.reports.plots import plot_time_histories
from tz3d.simulate import simulate_passby


def main(fast: bool = False, out: Path = Path("out/examples/passby_2d")) -> dict:
    site = default_site()
    dt = 2e-3 if fast else None  # fast: a coarse step (the time-step test shows it still converges)
    base = simulate_passby(site, dt=dt)
    voided = simulate_passby(site.with_effects(
        Effect("voided_sleepers", {"sleepers": (11,), "gaps_m": (0.0015,)})), dt=dt)
    out.mkdir(parents=True, exist_ok=True)
    plot_time_histories(base, out / "baseline.png", title="baseline")
    plot_time_histories(voided, out / "voided_11.png", title="1.5 mm void under sleeper 11")
    result = {
        "baseline_peak_displacement_s11_m": float(base.sleeper_displacement.sel(sleeper=11).max()),
        "voided_peak_displacement_s11_m": float(voided.sleeper_displacement.sel(sleeper=11).max()),
        "baseline_peak_force_s10_n": float(base.sleeper_ballast_force.sel(sleeper=10).max()),
        "voided_peak_force_s10_n": float(voided.sleeper_ballast_force.sel(sleeper=10).max()),
    }
    for key, value in result.items():
        print(f"{key}: {value:.4g}")
    return result


if __name__ == "__main__":
    main(fast="--fast" in sys.argv)
    sys.exit(0)
