"""The measured acceptance table (issue 32, item 7) from the committed records: cheap, no diagnosis."""

from tz3d.workflows.acceptance import MEASURED, case_class, measured_summary, summary_table


def test_the_summary_counts_each_class_and_form_from_the_records():
    sets = tuple(m for m in MEASURED if m.name in ("DIP_MEASUREMENT", "THREED_FORM", "FAR_AND_FOREIGN"))
    s = measured_summary(sets)
    assert s["sets"] == ["DIP_MEASUREMENT", "THREED_FORM", "FAR_AND_FOREIGN"]
    c = s["classes"]
    assert (c["null"]["2d"]["n"], c["null"]["2d"]["passed"]) == (5, 5)
    assert (c["null"]["3d"]["n"], c["null"]["3d"]["passed"]) == (2, 1) and c["null"]["3d"]["failed"] == [
        "THREED_FORM:none-d2"]
    assert (c["single"]["2d"]["n"], c["single"]["2d"]["passed"]) == (6, 6)  # five dips and the far void
    assert (c["single"]["3d"]["n"], c["single"]["3d"]["passed"]) == (5, 2)
    assert (c["foreign"]["2d"]["n"], c["foreign"]["2d"]["passed"]) == (2, 2)
    assert c["two"]["2d"]["n"] == 3 and c["two"]["2d"]["passed"] == 0  # as recorded, before the second-effect rules
    assert "| two-effect bundles, both found and located | 2d | 0 of 3 |" in summary_table(s)


def test_case_classes():
    far = {c.name: c for c in next(m for m in MEASURED if m.name == "FAR_AND_FOREIGN").cases}
    assert [case_class(far[n]) for n in ("none-u1", "void-u1", "pads-u3", "void-u5+dip-u5")] == [
        "null", "single", "foreign", "two"]


def test_a_case_fits_with_its_fit_config_over_the_generating_site():
    from tz3d.params import default_site
    from tz3d.workflows.acceptance import THREED_FORM_3, THREED_FORM_4, fit_site

    site = default_site().replace(solid3d={"mesh_size_m": 0.6})
    derived = fit_site(THREED_FORM_4[0], site)
    assert derived.slab.foundation_mass_kg_per_m == 315.0
    assert derived.slab.foundation_bed_modulus_n_per_m3 == 1.34e8
    assert derived.solid3d.mesh_size_m == 0.6 and derived.ballasted == site.ballasted  # only the file's keys
    assert fit_site(THREED_FORM_3[0], site) is site


def test_a_bad_fit_config_is_named(tmp_path, monkeypatch):
    import dataclasses

    import pytest

    from tz3d.params import SiteError
    from tz3d.workflows import acceptance
    from tz3d.workflows.acceptance import THREED_FORM_4, fit_site

    (tmp_path / "docs").mkdir()
    (tmp_path / "bad.toml").write_text("[slab]\nfoundation_mass_kg_per_m = -1.0\n")
    monkeypatch.setattr(acceptance, "ACCEPTANCE_RECORDS", tmp_path / "docs" / "acceptance")
    with pytest.raises(SiteError, match="bad.toml.*foundation_mass_kg_per_m"):
        fit_site(dataclasses.replace(THREED_FORM_4[0], fit_config="bad.toml"), acceptance.default_site())
