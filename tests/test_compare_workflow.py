"""synth -> compare -> diagnose -> apply -> compare again: the error falls."""

import dataclasses
import json

import numpy as np
import pytest

from tz3d.cli import main
from tz3d.compare.diagnose import DIAGNOSIS_FIDELITY, diagnose
from tz3d.measurements import read_bundle
from tz3d.params import Effect, default_site, load_site
from tz3d.workflows.compare import run_compare
from tz3d.workflows.synth import default_channels, synthesize

NO_SETTLEMENT = [c for c in default_channels() if c.kind != "settlement"]
# the CLI contract needs a diagnosis, not all twelve channels: the sensors at 5 and 11 (a
# shorter sensed span, fewer void proposals) with the ballasted and slab point receptances
NEAR_11 = [c for c in NO_SETTLEMENT if c.id in ("rec-ballasted-point", "rec-ballasted-cross", "rec-slab-point",
                                                 "disp-s5", "moment-s5", "disp-s11", "moment-s11")]
FAST = dataclasses.replace(DIAGNOSIS_FIDELITY, dt=4e-3)  # a 4 ms pass-by: twice as fast as the default


# the bundles differ in form from the diagnosing model (the default suite's subset of the
# acceptance suite tests/test_diagnosis_independent.py)
@pytest.fixture(scope="module")
def void_bundle(tmp_path_factory):
    out = tmp_path_factory.mktemp("bundles") / "void"
    return synthesize(default_site(), [Effect("voided_sleepers", {"sleepers": (11,), "gaps_m": (0.0012,)})],
                      out, noise=0.03, seed=11, channels=NO_SETTLEMENT, form="independent")


@pytest.fixture(scope="module")
def null_bundle(tmp_path_factory):
    out = tmp_path_factory.mktemp("bundles") / "none"
    return synthesize(default_site(), [], out, noise=0.03, seed=12, channels=NO_SETTLEMENT, form="independent")


def folder_digest(folder):
    import hashlib

    return hashlib.sha256(b"".join(p.name.encode() + p.read_bytes() for p in sorted(folder.iterdir()))).hexdigest()


def test_synth_differs_from_the_model_like_field_data(void_bundle):
    import tomllib

    truth = tomllib.loads((void_bundle / "truth.toml").read_text())
    factors = np.array(list(truth["parameter_factors"].values()))
    assert len(factors) == 13 and np.all(np.abs(factors - 1) <= 0.2) and np.std(factors) > 0.05
    unfitted = np.array(list(truth["unfitted_factors"].values()))
    assert truth["form"] == "independent" and len(unfitted) >= 10 and np.all(np.abs(unfitted - 1) <= 0.1)
    b = read_bundle(void_bundle)
    disp = b.channel("disp-s11")
    assert disp.low is not None and (disp.high > disp.low).all()
    assert abs(disp.x[0]) > 1e-6  # arbitrary time origin
    assert truth["time_step_s"] < default_site().analysis.time_step_s


def test_compare_report_and_history(void_bundle, tmp_path):
    before = folder_digest(void_bundle)
    cmp, bd = run_compare(default_site(), void_bundle, tmp_path / "r0", revision="baseline")
    assert (tmp_path / "r0" / "report.html").stat().st_size > 2000
    data = json.loads((tmp_path / "r0" / "comparison.json").read_text())
    assert {c["id"] for c in data["channels"]} == {c.id for c in read_bundle(void_bundle).channels}
    assert data["breakdown"]["bands"] and data["breakdown"]["windows"] and data["breakdown"]["location"]
    # the void is local: sleeper 11 is the worst location
    worst = max(bd["location"], key=lambda d: d["normalised"])
    assert worst["sleeper"] == 11
    history = json.loads((tmp_path / "history.json").read_text())
    assert history[-1]["revision"] == "baseline" and history[-1]["total_error"] == pytest.approx(cmp.total)
    assert history[-1]["bundle"] == str(void_bundle.resolve()) and len(history[-1]["bundle_digest"]) == 16
    run_compare(default_site(), void_bundle, tmp_path / "r0b", revision="baseline")  # a re-run replaces
    assert len(json.loads((tmp_path / "history.json").read_text())) == 1
    assert folder_digest(void_bundle) == before


def diagnose_cli(bundle, out, kinds, capsys):
    assert main(["diagnose", "--data", str(bundle), "--out", str(out), "--apply", "--json", "--quiet",
                 "--kinds", kinds, "--dt", "0.008", "--max-effects", "1"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed) == {"baseline_error", "effects", "selected", "hints", "unexplained", "unexplained_levels"}
    assert (out / "report.html").stat().st_size > 1000
    return printed


def test_diagnose_cli_json_apply_on_a_bundle_without_an_effect(tmp_path, capsys):
    """The CLI contract (--json on stdout, intervals around the estimates, --apply writes a
    site) on independent-form data with no hidden effect: pads (a global kind, the cheapest to
    fit) are fitted and not significant, and the written site has no effect. The physics of the
    diagnosis is checked by examples/diagnosis_tutorial.py and tests/test_diagnosis_catalogue.py."""
    bundle = synthesize(default_site(), [], tmp_path / "none", noise=0.03, seed=12, channels=NEAR_11,
                        form="independent")
    before = folder_digest(bundle)
    out = tmp_path / "diag"
    printed = diagnose_cli(bundle, out, "under_sleeper_pads", capsys)
    e = printed["effects"][0]
    assert {"kind", "parameters", "error", "evidence", "significant", "explains", "intervals", "pinned"} <= set(e)
    lo, hi = e["intervals"]["k_n_per_m"]
    assert lo <= e["parameters"]["k_n_per_m"] <= hi
    assert e["kind"] == "under_sleeper_pads" and not e["significant"] and printed["selected"] == []
    assert load_site(out / "site.toml").effects == ()
    assert folder_digest(bundle) == before


@pytest.mark.slow  # 90-160 s (a repeatable kind gets a second round)
def test_diagnose_cli_json_apply(tmp_path, capsys):
    """The same with a void hidden under sleeper 11: found, sized, applied."""
    bundle = synthesize(default_site(), [Effect("voided_sleepers", {"sleepers": (11,), "gaps_m": (0.0012,)})],
                        tmp_path / "void", noise=0.03, seed=11, channels=NEAR_11, form="independent")
    before = folder_digest(bundle)
    out = tmp_path / "diag"
    printed = diagnose_cli(bundle, out, "voided_sleepers", capsys)
    e = printed["effects"][0]
    lo, hi = e["intervals"]["gaps_m"]
    assert lo <= e["parameters"]["gaps_m"][0] <= hi
    assert e["kind"] == "voided_sleepers" and e["significant"] and e["parameters"]["sleepers"] == [11]
    assert load_site(out / "site.toml").effects[0].kind == "voided_sleepers"
    assert folder_digest(bundle) == before


@pytest.mark.slow  # 145 s; the default suite keeps the tutorial's void and its unexplained slab band
def test_nothing_significant_without_a_hidden_effect(null_bundle):
    """Model-form error is no effect: the baseline stays well above the noise (the slab
    receptance's antiresonance sits elsewhere in the data), nothing is significant, and the
    report names the slab receptance band as unexplained."""
    diag = diagnose(default_site(), null_bundle, kinds=("voided_sleepers", "under_sleeper_pads"), fidelity=FAST)
    assert diag.significant == [], [(f.kind, f.error, f.evidence, diag.baseline.error) for f in diag.fits]
    assert diag.baseline.error > 2.0
    slab = [u for u in diag.unexplained if u["channel"].startswith("rec-slab")]
    assert slab and slab[0]["band_hz"][1] < 100.0, diag.unexplained


def test_synth_cli(tmp_path):
    out = tmp_path / "b"
    assert main(["synth", "--effect", "rail_irregularity", "--set", "center_x_m=6.0", "--set", "length_m=1.2",
                 "--set", "depth_m=0.001", "--noise", "0.02", "--seed", "3", "--no-settlement", "--out", str(out),
                 "--quiet"]) == 0
    b = read_bundle(out)
    assert len(b.channels) == 12
    assert "rail_irregularity" in (out / "truth.toml").read_text()
    with pytest.raises(SystemExit):  # --set without an --effect is a usage error
        main(["synth", "--set", "x=1", "--out", str(tmp_path / "c"), "--quiet"])


def test_calibrate_lowers_the_receptance_error(tmp_path):
    from tz3d.workflows.compare import calibrate

    chans = [c for c in default_channels() if c.kind == "receptance"]
    path = synthesize(default_site(), [], tmp_path / "rec", noise=0.02, seed=4, channels=chans,
                      parameter_spread=0.4)
    new, summary = calibrate(default_site(), path, tmp_path / "cal", max_evaluations=60)
    assert summary["objective_after"] < 0.7 * summary["objective_before"], summary
    assert load_site(tmp_path / "cal" / "calibrated_site.toml").digest() == new.digest()
    assert (tmp_path / "cal" / "calibration.png").stat().st_size > 10_000
    for key, value in summary["parameters"].items():
        if key.startswith("ballasted."):
            from tz3d.workflows.compare import TABLE4_BOUNDS

            lo, hi = TABLE4_BOUNDS[key.split(".")[1]]
            assert lo * (1 - 1e-9) <= value <= hi * (1 + 1e-9)


def test_calibrate_only_fits_the_parameters_named(tmp_path):
    """--only slab: the slab's four parameters move, the ballasted track keeps the site's values;
    a name outside the list is refused with the allowed ones."""
    from tz3d.workflows.compare import calibrate

    chans = [c for c in default_channels() if c.kind == "receptance"]
    path = synthesize(default_site(), [], tmp_path / "rec", noise=0.02, seed=5, channels=chans,
                      parameter_spread=0.4)
    site = default_site()
    new, summary = calibrate(site, path, tmp_path / "cal", max_evaluations=40, only=("slab",))
    assert sorted(summary["parameters"]) == ["slab.foundation_bed_modulus_n_per_m3", "slab.foundation_damping_ns_per_m2",
                                             "slab.rail_pad_damping_ns_per_m", "slab.rail_pad_stiffness_n_per_m"]
    assert new.ballasted == site.ballasted and new.slab != site.slab
    assert summary["objective_after"] < summary["objective_before"]
    with pytest.raises(ValueError, match="unknown parameter.*ballasted.rail_pad_stiffness_n_per_m"):
        calibrate(site, path, tmp_path / "bad", only=("ballast.k",))
    assert main(["calibrate", "--data", str(path), "--out", str(tmp_path / "cli"), "--max-evaluations", "10",
                 "--only", "slab.rail_pad_stiffness_n_per_m", "--quiet"]) == 0
    assert list(json.loads((tmp_path / "cli" / "calibration.json").read_text())["parameters"]) == [
        "slab.rail_pad_stiffness_n_per_m"]
