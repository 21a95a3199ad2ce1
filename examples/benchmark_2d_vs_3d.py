"""The 2D and the 3D model on the same site, side by side (also `tz3d bench`, run by `make demo`).

Both models run the same two bogies over the default transition; the report puts their
receptances, rail bending moments, sleeper displacements and sleeper-ballast forces at
sleepers 5 and 11, their settlement (threshold law in 2D, stress-based law in 3D) and their
cost next to each other. ``--fast`` uses a shortened transition and a coarse mesh.
"""

from __future__ import annotations

import sys
from pathlib import Path

from tz3d.params import default_site
from tz3d.workflows.bench import BenchSettings, run_benchmark


def main(fast: bool = False, out: Path = Path("out/examples/benchmark_2d_vs_3d")) -> dict:
    site = default_site()
    settings = BenchSettings()
    if fast:
        site = site.replace(layout={"ballasted_length_m": 9.6, "slab_length_m": 2.4},
                            analysis={"lead_in_m": 0.5, "lead_out_m": 0.5},
                            solid3d={"lateral_extent_m": 3.0, "soil_1_thickness_m": 1.0, "soil_2_thickness_m": 1.0,
                                     "mesh_size_m": 0.4})
        settings = BenchSettings(dt_3d=4e-3, receptance_points_3d=6, traffic_mgt=2.0)
    result = run_benchmark(site, Path(out), settings)
    print(f"report: {Path(out) / 'report.md'}; 3D/2D pass-by time {result['passby_time_ratio']:.0f}x, "
          f"dofs {result['dofs']['3d']} vs {result['dofs']['2d']}")
    for key, v in result["peaks"].items():
        print(f"{key}: 2D {v['2d']:.4g}, 3D {v['3d']:.4g} ({v['difference'] * 100:+.0f} %)")
    return result


if __name__ == "__main__":
    main(fast="--fast" in sys.argv)
    sys.exit(0)
