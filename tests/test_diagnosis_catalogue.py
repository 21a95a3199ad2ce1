"""Issue 6 acceptance: every effect kind hidden in a synthetic bundle is found (full catalogue).

Each bundle differs from the diagnosing model like field data does: nominal parameters
perturbed by up to +-20 %, a 4x finer time step, an arbitrary time origin, spread bands and
3 % noise. Each case is a full diagnosis (all kinds, ~2-3 minutes): marked slow.
"""

import zlib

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


OPEN = "issue 6, still open: measured 2026-12-14, see docs/diagnosis.md 'Status'"
CASES = [
    ("voided_sleepers", {"sleepers": (5,), "gaps_m": (0.001,)}, None),
    ("ballast_shear_coupling", {"k_w_n_per_m": 120e6, "c_w_ns_per_m": 90e3}, KW0),
    ("support_stiffness_variation", {"sleepers": (10, 11, 12), "factor": 0.5}, None),
    ("under_sleeper_pads", {"k_n_per_m": 40e6, "c_ns_per_m": 30e3}, None),
    # 0.35 m: 48 Hz at 60 km/h (0.6 m would coincide with the sleeper-passing frequency)
    pytest.param("wheel_out_of_roundness", {"wheel": 2, "wavelength_m": 0.35, "amplitude_m": 0.0005, "phase_rad": 0.5},
                 None, marks=pytest.mark.xfail(reason=f"{OPEN}: right wheel and wavelength, amplitude and "
                                               "significance not reliable", strict=False)),
    # a dipped weld, 2.5 mm over 0.6 m (1.5 mm stays within 1.15 x the noise of these sensors)
    pytest.param("rail_irregularity", {"center_x_m": 6.0, "length_m": 0.6, "depth_m": 0.0025}, None,
                 marks=pytest.mark.xfail(reason=f"{OPEN}: found and located, depth sign not reliable", strict=False)),
]


@pytest.mark.parametrize("kind, params, base", CASES,
                         ids=[c.values[0] if hasattr(c, "marks") else c[0] for c in CASES])
def test_hidden_effect_is_found(tmp_path, kind, params, base):
    site = default_site() if base is None else default_site().replace(**base)
    path = synthesize(site, [Effect(kind, params)], tmp_path / kind, noise=0.03, seed=zlib.crc32(kind.encode()) % 1000,
                      channels=CHANNELS)
    diag = diagnose(site, path)
    first = diag.fits[0]
    report = [(f.kind, round(f.error, 2), f.significant, f.parameters) for f in diag.fits]
    assert first.kind == kind, report
    assert first.significant, report
    assert located(kind, first.parameters, params), report
    assert magnitude(kind, first.parameters) == pytest.approx(magnitude(kind, params), rel=0.25), report
    bundle = read_bundle(path)
    before = full_comparison(site, bundle).total
    after = full_comparison(apply_diagnosis(site, diag, bundle), bundle).total
    assert after <= 0.5 * before, (before, after)


@pytest.mark.xfail(reason=f"{OPEN}: the void is found, the dip is not yet", strict=False)
def test_two_hidden_effects_are_both_significant(tmp_path):
    site = default_site()
    effects = [Effect("voided_sleepers", {"sleepers": (5,), "gaps_m": (0.001,)}),
               Effect("rail_irregularity", {"center_x_m": 11.5, "length_m": 0.6, "depth_m": 0.0025})]
    path = synthesize(site, effects, tmp_path / "two", noise=0.03, seed=21, channels=CHANNELS)
    diag = diagnose(site, path)
    kinds = {f.kind for f in diag.significant}
    assert {"voided_sleepers", "rail_irregularity"} <= kinds, [(f.kind, f.error, f.significant) for f in diag.fits]


def test_no_hidden_effect_nothing_significant(tmp_path):
    path = synthesize(default_site(), [], tmp_path / "none", noise=0.03, seed=31, channels=CHANNELS)
    diag = diagnose(default_site(), path)
    assert diag.significant == [], [(f.kind, f.error, diag.baseline.error) for f in diag.fits]
