"""What the data cannot decide, and which measurement would (compare/decide.py), on a bundle of
the independent form with a void under sensor sleeper 11."""

from types import SimpleNamespace

import numpy as np
import pytest

from tz3d.compare.decide import decide_between
from tz3d.compare.diagnose import DIAGNOSIS_FIDELITY, MIN_EVIDENCE
from tz3d.compare.objective import Objective
from tz3d.compare.predict import site_for_bundle
from tz3d.measurements import read_bundle
from tz3d.params import Effect, default_site
from tz3d.params.channels import channel_kind
from tz3d.reports.diagnosis_report import describe_measurement, undecided_sentence
from tz3d.workflows.synth import default_channels, synthesize

VOID = Effect("voided_sleepers", {"sleepers": (11,), "gaps_m": (0.0015,)})


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    chans = [c for c in default_channels() if channel_kind(c.kind).fitted]
    path = synthesize(default_site(), [VOID], tmp_path_factory.mktemp("decide") / "void-11", noise=0.03, seed=31,
                      channels=chans, form="independent")
    bundle = read_bundle(path)
    site = site_for_bundle(default_site(), bundle)
    obj = Objective(bundle, DIAGNOSIS_FIDELITY)
    # discrepancy levels as the diagnosis makes them: the lower misfit of the nominal and of the truth
    r0, r1 = obj.residual(site), obj.residual(site.with_effects(VOID))
    levels = {c.id: max(1.0, min(float(np.sum(r[obj.rows([c.id])] ** 2)) for r in (r0, r1))) for c in obj.channels}
    return site, bundle, levels


def fit(kind, location, **parameters):
    return SimpleNamespace(kind=kind, location=location, parameters=parameters, evidence=0.0)


def test_a_void_and_a_one_sleeper_spot_at_a_sensor_are_undecided_and_a_hammer_test_decides(case):
    """The void that made the data against a soft spot under the same sleeper (x 0.34, the
    fitted near tie of void-u5+dip-u5): they differ by less than the significance threshold on
    the bundle's channels. Among the measurements the bundle lacks, the best separates them by
    more than the threshold and sits at sleeper 11 or a neighbour."""
    site, bundle, levels = case
    void, spot = fit("voided_sleepers", "sleeper 11"), fit("support_stiffness_variation", "sleepers 11-11")
    spot_site = site.with_effects(Effect("support_stiffness_variation", {"sleepers": (11,), "factor": 0.34}))
    (u,) = decide_between(site, bundle, levels, DIAGNOSIS_FIDELITY, [(void, site.with_effects(VOID), spot, spot_site)],
                          MIN_EVIDENCE)
    assert u["undecided"] and u["separation"] < MIN_EVIDENCE
    best = u["measurements"][0]
    assert best["separation"] >= MIN_EVIDENCE and abs(best["sleeper"] - 11) <= 1
    assert all(m["sleeper"] not in (2, 5, 11, 20) or m["quantity"] == "receptance" for m in u["measurements"])
    words = undecided_sentence(u)  # the report's and the CLI's line
    assert "cannot be told apart" in words and describe_measurement(best) in words


def test_voids_at_two_sensors_are_decided(case):
    """The void against the same void at sensor 5: the data tell them apart (the separation is
    many times the threshold), and nothing more is proposed."""
    site, bundle, levels = case
    here, there = fit("voided_sleepers", "sleeper 11"), fit("voided_sleepers", "sleeper 5")
    other = site.with_effects(Effect("voided_sleepers", {"sleepers": (5,), "gaps_m": (0.0015,)}))
    (u,) = decide_between(site, bundle, levels, DIAGNOSIS_FIDELITY, [(here, site.with_effects(VOID), there, other)],
                          MIN_EVIDENCE)
    assert not u["undecided"] and u["separation"] > 5 * MIN_EVIDENCE and u["measurements"] == []
    assert max(u["per_channel"], key=u["per_channel"].get).endswith(("-s11", "-s5"))


def test_a_measured_record_reads_back_its_undecided_void(tmp_path):
    """scripts/acceptance_undecided.py's reading of void-u5+dip-u5 (FAR_AND_FOREIGN, its bundle
    made again from the case's seed): the selected one-sleeper spot at 11 is undecided against
    the void there (separation 0.37 in docs/diagnosis.md), and a hammer test over sleeper 11
    decides (31.0)."""
    import json

    from tz3d.workflows.acceptance import ACCEPTANCE_RECORDS, FAR_AND_FOREIGN, undecided_of_record

    case = next(c for c in FAR_AND_FOREIGN if c.name == "void-u5+dip-u5")
    record = json.loads((ACCEPTANCE_RECORDS / "2026-12-24-far-and-foreign" / f"{case.name}.json").read_text())
    (u,) = [u for u in undecided_of_record(case, record, tmp_path) if u["undecided"]]
    assert (u["effect"], u["alternative"], u["alternative_location"]) == \
        ("support_stiffness_variation", "voided_sleepers", "sleeper 11")
    assert u["separation"] == pytest.approx(0.37, abs=0.01)
    best = u["measurements"][0]
    assert (best["quantity"], best["sleeper"]) == ("receptance", 11) and best["separation"] == pytest.approx(31.0, abs=0.1)
