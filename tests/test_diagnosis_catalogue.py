"""Issue 6 acceptance: every effect kind hidden in a synthetic bundle is found (full catalogue).

Each bundle differs from the diagnosing model like field data does: nominal parameters
perturbed by up to +-20 %, a 4x finer time step, an arbitrary time origin, spread bands and
3 % noise. Each case is a full diagnosis (all kinds, ~2-3 minutes): marked slow.
"""

import functools
import tempfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from tz3d.compare.diagnose import apply_diagnosis, diagnose
from tz3d.compare.objective import full_comparison
from tz3d.measurements import read_bundle
from tz3d.measurements.synth import default_channels, synthesize
from tz3d.params import Effect, default_site

pytestmark = pytest.mark.slow

CHANNELS = [c for c in default_channels() if c.kind != "settlement"]
KW0 = {"ballasted": {"shear_stiffness_n_per_m": 0.0, "shear_damping_ns_per_m": 0.0}}


def located(kind, fitted, truth):
    if kind in ("voided_sleepers", "support_stiffness_variation"):
        return abs(np.mean(fitted["sleepers"]) - np.mean(truth["sleepers"])) <= 1.0
    if kind == "wheel_out_of_roundness":
        return fitted["wheel"] == truth["wheel"]
    if kind == "rail_irregularity":
        return abs(fitted["center_x_m"] - truth["center_x_m"]) <= default_site().layout.sleeper_spacing_m
    return True


def magnitude(kind, p):
    return {"voided_sleepers": lambda: p["gaps_m"][0], "ballast_shear_coupling": lambda: p["k_w_n_per_m"],
            "support_stiffness_variation": lambda: p["factor"], "under_sleeper_pads": lambda: p["k_n_per_m"],
            "wheel_out_of_roundness": lambda: p["amplitude_m"], "rail_irregularity": lambda: p["depth_m"]}[kind]()


CASES = {
    "voided_sleepers": ({"sleepers": (5,), "gaps_m": (0.001,)}, None),
    "ballast_shear_coupling": ({"k_w_n_per_m": 120e6, "c_w_ns_per_m": 90e3}, KW0),
    "support_stiffness_variation": ({"sleepers": (10, 11, 12), "factor": 0.5}, None),
    "under_sleeper_pads": ({"k_n_per_m": 40e6, "c_ns_per_m": 30e3}, None),
    # 0.35 m: 48 Hz at 60 km/h (0.6 m would coincide with the sleeper-passing frequency)
    "wheel_out_of_roundness": ({"wheel": 2, "wavelength_m": 0.35, "amplitude_m": 0.0005, "phase_rad": 0.5}, None),
    # a dipped weld, 2.5 mm over 0.6 m (1.5 mm stays within 1.15 x the noise of these sensors)
    "rail_irregularity": ({"center_x_m": 6.0, "length_m": 0.6, "depth_m": 0.0025}, None),
}


@functools.cache
def diagnosed(kind):
    """One full diagnosis per hidden effect, shared by the tests below."""
    params, base = CASES[kind]
    site = default_site() if base is None else default_site().replace(**base)
    path = synthesize(site, [Effect(kind, params)], Path(tempfile.mkdtemp()) / kind, noise=0.03,
                      seed=zlib.crc32(kind.encode()) % 1000, channels=CHANNELS)
    return site, path, diagnose(site, path)


@pytest.mark.parametrize("kind", CASES)
def test_hidden_effect_is_found(kind):
    """Ranked first, significant, at the right place, and applying it halves the error."""
    site, path, diag = diagnosed(kind)
    first = diag.fits[0]
    report = [(f.kind, round(f.error, 2), f.significant, f.parameters) for f in diag.fits]
    print(f"{kind}: baseline {diag.baseline.error:.2f}, {diag.wall_time_s:.0f} s:", report)  # shown by -rA
    assert first.kind == kind, report
    assert first.significant, report
    assert located(kind, first.parameters, CASES[kind][0]), report
    bundle = read_bundle(path)
    before = full_comparison(site, bundle).total
    after = full_comparison(apply_diagnosis(site, diag, bundle), bundle).total
    print(f"total error {before:.2f} -> {after:.2f}")
    assert after <= 0.5 * before, (before, after)


# k_w is not identifiable to 25 % from these channels: 77 MN/m is fitted for the true 120, and at
# 120 MN/m (nuisance refitted) the misfit is only 0.7 higher (16.99 vs 17.70 noise variances,
# 2026-12-14), within the noise, with 13 nominal parameters uncertain by +-20 %
SHEAR = pytest.mark.xfail(reason="issue 6: k_w fitted within a factor 1.6 only (see the comment)", strict=False)


@pytest.mark.parametrize("kind", [pytest.param(k, marks=SHEAR) if k == "ballast_shear_coupling" else k
                                  for k in CASES])
def test_hidden_effect_magnitude_within_25_percent(kind):
    first = diagnosed(kind)[2].fits[0]
    assert first.kind == kind
    assert magnitude(kind, first.parameters) == pytest.approx(magnitude(kind, CASES[kind][0]), rel=0.25), \
        first.parameters


def test_two_hidden_effects_are_both_significant(tmp_path):
    site = default_site()
    effects = [Effect("voided_sleepers", {"sleepers": (5,), "gaps_m": (0.001,)}),
               Effect("rail_irregularity", {"center_x_m": 11.5, "length_m": 0.6, "depth_m": 0.0025})]
    path = synthesize(site, effects, tmp_path / "two", noise=0.03, seed=21, channels=CHANNELS)
    diag = diagnose(site, path)
    report = [(f.kind, round(f.error, 2), f.significant, f.given, f.parameters) for f in diag.fits]
    print(f"two effects: baseline {diag.baseline.error:.2f}, {diag.wall_time_s:.0f} s:", report)
    assert {"voided_sleepers", "rail_irregularity"} <= {f.kind for f in diag.selected}, report


def test_no_hidden_effect_nothing_significant(tmp_path):
    path = synthesize(default_site(), [], tmp_path / "none", noise=0.03, seed=31, channels=CHANNELS)
    diag = diagnose(default_site(), path)
    print(f"none: baseline {diag.baseline.error:.2f}, {diag.wall_time_s:.0f} s:",
          [(f.kind, round(f.error, 2), f.parameters) for f in diag.fits])
    assert diag.significant == [], [(f.kind, f.error, diag.baseline.error) for f in diag.fits]
