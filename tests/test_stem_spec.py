"""The tz3d side of the STEM comparison (benchmarks/stem/compare_stem.py; STEM itself runs in
its own venv, make bench-stem): the spec STEM models is the tz3d site's, in STEM's axes, and the
agreement measure is what its table says."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

PATH = Path(__file__).parents[1] / "benchmarks" / "stem" / "compare_stem.py"


@pytest.fixture(scope="module")
def cmp():
    spec = importlib.util.spec_from_file_location("compare_stem", PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_spec_is_the_site_in_stem_axes(cmp, tmp_path):
    from tz3d.vehicle import build_vehicle

    site = cmp.comparison_site(0.6, 40)
    assert site.n_railseats == 0 and site.solid3d.bottom_boundary == "fixed"
    assert site.solid3d.under_sleeper_pad_stiffness_n_per_m == 0.0
    spec = cmp.stem_spec(site, 0.8, 2, 2)
    so, mat = site.solid3d, site.materials3d
    assert [la["name"] for la in spec["layers"]] == list(cmp.GEOMATERIALS)
    assert sum(la["thickness_m"] for la in spec["layers"]) == pytest.approx(
        so.ballast_thickness_m + so.sub_ballast_thickness_m + so.soil_1_thickness_m + so.soil_2_thickness_m)
    assert spec["layers"][2]["youngs_modulus_pa"] == mat.soil_1_youngs_modulus_pa
    assert spec["rayleigh_alpha_per_s"] == mat.soil_2_rayleigh_alpha_per_s == mat.sleeper_rayleigh_alpha_per_s
    assert spec["length_m"] == pytest.approx(40 * site.layout.sleeper_spacing_m)
    # tz3d's train runs towards -x from x_start, STEM's loads towards +z: z = L - x, wheel by wheel
    veh = build_vehicle(site)
    x_start, x_end, sensed = cmp.run_span(site)
    assert spec["vehicle"]["start_z_m"] == pytest.approx(spec["length_m"] - (x_start + veh.offsets))
    assert spec["end_time_s"] * veh.speed == pytest.approx(x_start - x_end)
    assert spec["points"][0]["stem_xyz"][2] == pytest.approx(spec["length_m"] - (sensed - 0.5) * 0.6)
    assert x_end < (sensed - 0.5) * 0.6 < x_start  # the whole vehicle passes the sensed sleeper
    assert cmp.passes_the_sensor(site) and not cmp.passes_the_sensor(cmp.comparison_site(0.6, 20))
    with pytest.raises(SystemExit, match="--sleepers 20: the vehicle would not pass the sensed sleeper"):
        cmp.main(["--sleepers", "20", "--out", str(tmp_path / "stem")])
    assert not (tmp_path / "stem").exists()  # refused before anything is written


def test_agreement_measures_peak_and_shape(cmp):
    t = np.linspace(0, 1, 501)
    y = np.exp(-((t - 0.5) / 0.1) ** 2)
    same = cmp.agreement(t, y, t, y, 0.1)
    assert same["peak_difference"] == 0 and same["shape_rms_difference"] == 0
    r = cmp.agreement(t, 1.05 * y, t[::2], y[::2], 0.1)
    assert r["peak_difference"] == pytest.approx(0.05, rel=1e-6)
    assert 0 < r["shape_rms_difference"] < 0.05
