import pytest

from tz3d.params import SiteError, default_site, load_site, save_site


def write(tmp_path, text):
    p = tmp_path / "site.toml"
    p.write_text(text)
    return p


def test_default_site_is_the_source_data(site):
    assert site.ballasted.ballast_stiffness_n_per_m == 50e6
    assert site.ballasted.shear_stiffness_n_per_m == 120e6
    assert site.n_sleepers == 48 and site.n_railseats == 32
    assert site.wheel_load_n == pytest.approx(31500 / 2 * 9.81)
    assert site.cycles_per_mgt == pytest.approx(1e9 / 31500)


def test_roundtrip(tmp_path, site):
    p = save_site(site.replace(vehicle={"axle_load_kg": 32500.0}), tmp_path / "s.toml")
    again = load_site(p)
    assert again.vehicle.axle_load_kg == 32500.0
    assert again.digest() == site.replace(vehicle={"axle_load_kg": 32500.0}).digest()


@pytest.mark.parametrize("text, words", [
    ("[ballasted]\nballast_stiffness_n_per_m = -5e6\n", ["ballasted.ballast_stiffness_n_per_m", "allowed range", "(0, inf]"]),
    ("[ballasted]\nbalast_stiffness = 5e6\n", ["unknown key", "balast_stiffness"]),
    ("[layout]\nsleeper_spacing_m = 0.65\n", ["layout.ballasted_length_m", "whole number"]),
    ("[vehicle]\nspeed_m_per_s = 0.0\n", ["vehicle.speed_m_per_s", "(0, 100]"]),
    ("[settlement]\nthreshold_final_n = 1e3\n", ["threshold_final_n", "threshold_initial_n"]),
    ("[[effects]]\nkind = 'voided_sleepers'\nsleepers = [3]\ngaps_m = [0.5]\n", ["gaps_m", "[0, 0.01]"]),
    ("[[effects]]\nkind = 'teleport'\n", ["unknown", "teleport", "voided_sleepers"]),
    ("[[effects]]\nkind = 'voided_sleepers'\nsleepers = [300]\ngaps_m = [0.001]\n", ["sleepers", "1..48"]),
    ("nonsense = = 1", ["not valid TOML"]),
    ("[settlement3d]\nsoil_2_m = 3.5\n", ["settlement3d.soil_2_m", "[0, 3]"]),  # sin phi = 3 m / (6 + m) <= 1
    ("[settlement3d]\ninitial_stress_state = 'k0'\n", ["initial_stress_state", "at_rest_k0, jaky_k0, elastic"]),
])
def test_invalid_input_names_file_key_range(tmp_path, text, words):
    p = write(tmp_path, text)
    with pytest.raises(SiteError) as err:
        load_site(p)
    msg = str(err.value)
    assert str(p) in msg
    for w in words:
        assert w in msg


def test_effects_parse(tmp_path):
    p = write(tmp_path, "[[effects]]\nkind = 'voided_sleepers'\nsleepers = [5, 6]\ngaps_m = [0.001, 0.0005]\n")
    s = load_site(p)
    assert s.effects[0].parameters["sleepers"] == (5, 6)
    assert default_site().digest() != s.digest()


def test_the_source_3d_site_file_gives_back_table_2_and_a_fixed_bottom():
    """The default 3D trackbed is calibrated; examples/sites/source_3d.toml (and SOURCE_3D) is
    the source's as printed: Table 2's moduli, a fixed bottom, the 2D site's 157 MN/m pads."""
    from pathlib import Path

    from tz3d.params import load_site
    from tz3d.params.solid import CALIBRATED_MODULI, SOURCE_3D

    src = load_site(Path(__file__).parent.parent / "examples" / "sites" / "source_3d.toml")
    assert src.materials3d == default_site().replace(**SOURCE_3D).materials3d
    assert src.solid3d.bottom_boundary == "fixed" and src.solid3d.under_sleeper_pad_stiffness_n_per_m == 157e6
    assert src.materials3d.soil_1_youngs_modulus_pa == 472.5e6 and src.materials3d.sub_ballast_youngs_modulus_pa == 120e6
    d = default_site()
    assert d.solid3d.bottom_boundary == "viscous_spring"
    assert all(getattr(d.materials3d, f"{m}_youngs_modulus_pa") == v for m, v in CALIBRATED_MODULI.items())
