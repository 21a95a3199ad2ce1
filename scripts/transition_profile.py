"""How the two models' sleepers move next to the slab (docs/diagnosis.md, THREED_FORM_3): the
peak train-induced sleeper displacement of sleepers 1-12 over its far-field value (the median
of sleepers 14-20), in the 2D model and in the 3D model at ``--mesh-size`` (default 0.6 m, the
3D form's), on the default site. Prints one row per model; about 80 s on 2 cores.

    .venv/bin/python scripts/transition_profile.py [--mesh-size 0.6]
"""

import argparse

import numpy as np

from tz3d.params import default_site
from tz3d.simulate import simulate_passby, train_induced


def profile(site, model: str) -> tuple[float, dict[int, float]]:
    """The far-field peak [m] and each of sleepers 1-12's peak over it."""
    w = train_induced(simulate_passby(site, model), "sleeper_displacement")
    peak = np.abs(w).max(dim="time").values
    sleepers = w["sleeper"].values
    far = float(np.median(peak[(sleepers >= 14) & (sleepers <= 20)]))
    return far, {int(s): float(p / far) for s, p in zip(sleepers, peak, strict=True) if 1 <= s <= 12}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh-size", type=float, default=0.6)
    ap.add_argument("--bed-factor", type=float, default=1.0)
    ap.add_argument("--2d-only", dest="only_2d", action="store_true")
    args = ap.parse_args()
    site = default_site()
    bed = {"foundation_bed_modulus_n_per_m3": args.bed_factor * site.slab.foundation_bed_modulus_n_per_m3}
    runs = [("2d", site.replace(slab=bed))]
    if not args.only_2d:
        runs.append(("3d", site.replace(solid3d={"mesh_size_m": args.mesh_size})))
    for model, s in runs:
        far, rel = profile(s, model)
        print(f"{model}: far field {far * 1e3:.3f} mm; " + ", ".join(f"{k}: {v:.3f}" for k, v in rel.items()))
