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
