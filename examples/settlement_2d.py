"""Differential settlement of the transition over the traffic of a year or so.

The threshold model (paper Eqs. 7-9) turns the maximum sleeper-ballast force of every wheel
into a settlement rate; the loop extrapolates it over up to 1e5 axle passages per step, caps
any sleeper's step at 0.2 mm, turns the settlement into voids under the sleepers, and runs the
vehicle again. Near the transition the dynamic load grows and a local maximum of settlement
forms a few sleepers into the ballasted track. Compare shear coupling on and off.
"""

from __future__ import annotations

import sys
from pathlib import Path

from tz3d.params import default_site
from tz3d.reports.plots import plot_profile
from tz3d.settlement import accumulate_settlement, differential_settlement


def main(fast: bool = False, out: Path = Path("out/examples/settlement_2d")) -> dict:
    site = default_site()
    mgt = 12.0
    if fast:  # coarser steps and a shorter horizon: a few seconds
        site = site.replace(analysis={"settlement_time_step_s": 2e-3}, settlement={"max_increment_m": 0.5e-3})
        mgt = 2.0
    with_kw = accumulate_settlement(site, mgt)
    no_kw = accumulate_settlement(site.replace(ballasted={"shear_stiffness_n_per_m": 0.0,
                                                          "shear_damping_ns_per_m": 0.0}), mgt)
    out.mkdir(parents=True, exist_ok=True)
    plot_profile(with_kw.sleeper.values, [
        ("k_w = 120 MN/m", with_kw.settlement.isel(traffic_mgt=-1).values * 1e3),
        ("k_w = 0", no_kw.settlement.isel(traffic_mgt=-1).values * 1e3)],
        out / "profiles.png", "settlement [mm]", title=f"longitudinal level after {mgt:g} MGT")
    result = {
        "steps": with_kw.attrs["steps"],
        "peak_sleeper": int(with_kw.settlement.isel(traffic_mgt=-1).sel(sleeper=slice(1, 20)).idxmax()),
        "differential_kw120_m": float(differential_settlement(with_kw)[-1]),
        "differential_kw0_m": float(differential_settlement(no_kw)[-1]),
    }
    for key, value in result.items():
        print(f"{key}: {value:.4g}")
    return result


if __name__ == "__main__":
    main(fast="--fast" in sys.argv)
