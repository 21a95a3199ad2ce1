"""The 2D slab's foundation fitted to the 3D model (docs/model3d.md, 'Next to the transition').

The source's 2D slab rests on a massless Winkler bed. Tuned to the slab receptance's first
resonance, that bed is about five times softer than the continuum under a passing train: the 2D
slab's rail seats move 2.4-3.5 times the ballasted far field's peak, the 3D model's 1.0-1.15,
and the first ballasted sleepers 1.54 / 1.20 / 1.06 times against 1.13 / 1.04 / 0.99. A soil
mass moving with the base slab (slab.foundation_mass_kg_per_m: the added mass of a lumped
half-space model) lets the bed be stiff and still resonate low. This script fits the bed
modulus, its damping, that mass and the block pads' bed modulus and damping (the 3D slab's
first peak, near 60 Hz, is its top blocks on their pads) so that the 2D model gives the 3D model's slab point
receptance (sleeper -16, midspan, 20-500 Hz: the band a bundle's slab receptance is valid in)
and its peak sleeper displacements over the far field at the slab's seats -6..-1 and sleepers
1..4. It writes the site with the fitted values (TOML) and prints the fit.

    .venv/bin/python scripts/slab_foundation_from_3d.py [--config SITE.toml] [--mesh-size 0.6]
        [--out slab_on_continuum.toml] [--cache DIR]

The 3D runs (one receptance, one pass-by: about 1.5 min at 0.6 m and 4.6 min at 0.3 m on 2 cores)
are kept in --cache.
"""

import argparse
import math
from pathlib import Path

import numpy as np
import xarray as xr
from scipy.optimize import least_squares

from tz3d.params import default_site, load_site
from tz3d.simulate import compute_receptance, simulate_passby, train_induced

SLAB_SENSOR = -16  # the slab receptance's sleeper (bundle default)
PROFILE = (-6, -5, -4, -3, -2, -1, 1, 2, 3, 4)  # the seats and sleepers whose relative peaks are matched
FAR = (14, 20)  # the ballasted far field: the median peak of these sleepers
BAND_HZ = (20.0, 500.0)
LOG_SIGMA = 0.05  # receptance: log10 misfit of this size counts one (12 %)
RATIO_SIGMA = 0.02  # profile: 2 % of the far field counts one
KEYS = ("foundation_bed_modulus_n_per_m3", "foundation_damping_ns_per_m2", "foundation_mass_kg_per_m",
        "block_pad_bed_modulus_n_per_m3", "block_pad_damping_ns_per_m2")


def relative_peaks(ds: xr.Dataset) -> np.ndarray:
    """Peak train-induced sleeper displacement at PROFILE over the far field's."""
    w = train_induced(ds, "sleeper_displacement")
    peak = np.abs(w).max(dim="time")
    s = w["sleeper"].values
    far = float(np.median(peak.values[(s >= FAR[0]) & (s <= FAR[1])]))
    return np.array([float(peak.sel(sleeper=k)) / far for k in PROFILE])


def point_receptance(ds: xr.Dataset, f: np.ndarray) -> np.ndarray:
    h = ds.receptance_magnitude.sel(response="point")
    return np.interp(f, h.frequency.values, h.values)


def targets_3d(site, mesh: float, cache: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 3D model's slab receptance (frequencies, magnitude) and relative peaks, run once."""
    cache.mkdir(parents=True, exist_ok=True)
    s3 = site.replace(solid3d={"mesh_size_m": mesh})
    rec_path, run_path = cache / f"receptance_{mesh:g}.nc", cache / f"passby_{mesh:g}.nc"
    for path, make in ((rec_path, lambda: compute_receptance(s3, SLAB_SENSOR, "3d")),
                       (run_path, lambda: simulate_passby(s3, "3d"))):
        if not path.exists():
            tmp = path.with_suffix(".part")
            make().to_netcdf(tmp)
            tmp.replace(path)
    rec = xr.load_dataset(rec_path)
    f = rec.frequency.values
    f = f[(f >= BAND_HZ[0]) & (f <= BAND_HZ[1])]
    return f, point_receptance(rec, f), relative_peaks(xr.load_dataset(run_path))


def with_foundation(site, x: np.ndarray):
    return site.replace(slab={k: float(math.exp(v)) for k, v in zip(KEYS, x, strict=True)})


def residual(site, x, f, h3, p3) -> np.ndarray:
    s = with_foundation(site, x)
    h2 = point_receptance(compute_receptance(s, SLAB_SENSOR, freqs=f), f)
    p2 = relative_peaks(simulate_passby(s))
    return np.concatenate([(np.log10(h2) - np.log10(h3)) / LOG_SIGMA / math.sqrt(f.size), (p2 - p3) / RATIO_SIGMA])


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path)
    ap.add_argument("--mesh-size", type=float, default=0.6)
    ap.add_argument("--out", type=Path, default=Path("slab_on_continuum.toml"))
    ap.add_argument("--cache", type=Path, default=Path(".tz3d-cache/slab-from-3d"))
    args = ap.parse_args()
    site = load_site(args.config) if args.config else default_site()
    f, h3, p3 = targets_3d(site, args.mesh_size, args.cache)
    s = site.slab
    m_slab = s.top_block_mass_per_length_kg_per_m + s.base_slab_mass_per_length_kg_per_m
    x0 = np.log([s.foundation_bed_modulus_n_per_m3 * 5, s.foundation_damping_ns_per_m2 * 5,
                 max(s.foundation_mass_kg_per_m, 4 * m_slab), s.block_pad_bed_modulus_n_per_m3,
                 s.block_pad_damping_ns_per_m2])
    before = residual(site, np.log([s.foundation_bed_modulus_n_per_m3, s.foundation_damping_ns_per_m2,
                                    max(s.foundation_mass_kg_per_m, 1e-6), s.block_pad_bed_modulus_n_per_m3,
                                    s.block_pad_damping_ns_per_m2]), f, h3, p3)
    fit = least_squares(lambda x: residual(site, x, f, h3, p3), x0, x_scale=1.0, diff_step=1e-3, max_nfev=60,
                        bounds=(np.log([1e6, 1e2, 1.0, 1e7, 1e2]), np.log([2e9, 1e7, 1e5, 1e11, 1e7])))
    print(f"least squares: {fit.nfev} evaluations, {fit.message}")
    new = with_foundation(site, fit.x)
    nr = f.size
    for name, r in (("source's Winkler bed", before), ("fitted", fit.fun)):
        print(f"{name}: receptance RMS {math.sqrt(float(r[:nr] @ r[:nr])) * LOG_SIGMA:.3f} (log10), "
              f"profile largest {np.abs(r[nr:]).max() * RATIO_SIGMA:.3f} of the far field")
    p2 = relative_peaks(simulate_passby(new))
    pairs = zip(PROFILE, p3, p2, strict=True)
    print("profile (seat/sleeper: 3D, 2D fitted): " + ", ".join(f"{k}: {a:.3f}/{b:.3f}" for k, a, b in pairs))
    print("fitted: " + ", ".join(f"slab.{k} = {getattr(new.slab, k):.4g}" for k in KEYS))
    text = "# the 2D slab's foundation fitted to the 3D model (scripts/slab_foundation_from_3d.py)\n[slab]\n" + \
        "".join(f"{k} = {getattr(new.slab, k):.6g}\n" for k in KEYS)
    tmp = args.out.with_suffix(".part")
    tmp.write_text(text)
    tmp.replace(args.out)
    print(f"wrote {args.out}")
