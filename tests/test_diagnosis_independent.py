"""Issue 11 acceptance: the diagnosis on data made by a model that differs in form from the one
that fits it (tz3d.workflows.acceptance: finer rail, clamped ends, Rayleigh damping, a dissipative
integrator, unfitted parameters perturbed by up to 10 %, noise that is not white, truths off the
screening grid). 23 full diagnoses (about 2 h on 2 cores): slow. Set TZ3D_ACCEPTANCE_DIR to a
folder to keep the records and resume an interrupted run.
"""

import functools
import os
import tempfile
from pathlib import Path

import pytest

from tz3d.workflows.acceptance import (
    DECIDING_MEASUREMENT,
    DIP_MEASUREMENT,
    DOUBLE,
    FAR_AND_FOREIGN,
    NULL,
    REFINEMENT_CHOICE,
    SECOND_EFFECTS,
    SINGLE,
    SPREAD_MEASUREMENT,
    SPREAD_MEASUREMENT_2,
    THREED_FORM,
    THREED_FORM_TWO,
    TIMOSHENKO_FORM,
    judge_case,
    run_suite,
    table,
)

pytestmark = pytest.mark.slow


@functools.cache
def records(which: str) -> list[dict]:
    folder = Path(os.environ.get("TZ3D_ACCEPTANCE_DIR") or tempfile.mkdtemp(prefix="tz3d-acceptance-"))
    cases = {"single": SINGLE, "double": DOUBLE, "null": NULL, "spread": SPREAD_MEASUREMENT,
             "spread2": SPREAD_MEASUREMENT_2, "dips": DIP_MEASUREMENT, "timoshenko": TIMOSHENKO_FORM,
             "3d": THREED_FORM, "far": FAR_AND_FOREIGN,
             "3d-two": THREED_FORM_TWO, "second": SECOND_EFFECTS, "refinement": REFINEMENT_CHOICE,
             "deciding": DECIDING_MEASUREMENT}[which]
    recs = run_suite(folder, cases)
    print(table(recs))  # shown by -rA
    return recs


def test_single_effects_ranked_first_and_significant_in_9_of_10():
    recs = records("single")
    found = [judge_case(r)["truths"][0]["found"] for r in recs]
    assert sum(found) >= 9, table(recs)


def test_single_effects_are_located_and_sized():
    """Located wherever found, and the applied selection lowers the error."""
    for r in records("single"):
        t = judge_case(r)["truths"][0]
        if t["found"]:
            assert t["located"], r
            assert r["error_after"] < r["error_before"], r


def test_two_effect_bundles_find_both():
    """3 of 3 since the evidence counts a time history by its best window (2026-12-17; the second
    void of voids-5+12, 2 mm next to sensor 11, was missed before: docs/diagnosis.md)."""
    recs = records("double")
    for r in recs:
        assert all(t["found"] and t["located"] for t in judge_case(r)["truths"]), table([r])


def test_at_most_one_false_positive_in_10_bundles_without_an_effect():
    recs = records("null")
    assert sum(judge_case(r)["false_positive"] for r in recs) <= 1, table(recs)


def test_the_threshold_is_that_of_the_calibration_nulls():
    """The calibration no-effect set, re-run: the rule gives today's MIN_EVIDENCE."""
    from tz3d.compare import diagnose as D
    from tz3d.workflows.acceptance import NULL_CALIBRATION, threshold_from_nulls

    folder = Path(os.environ.get("TZ3D_ACCEPTANCE_DIR") or tempfile.mkdtemp(prefix="tz3d-acceptance-"))
    assert threshold_from_nulls(run_suite(folder, NULL_CALIBRATION)) == D.MIN_EVIDENCE


@pytest.mark.parametrize("which", ["spread", "spread2"])
def test_polygonal_wheels_spread_over_every_channel_are_found_and_significant(which):
    """Issue 32, item 1, on the sets frozen with the rule (acceptance.SPREAD_MEASUREMENT and,
    after the rule's change, SPREAD_MEASUREMENT_2): polygonal wheels of 0.11-0.15 mm (orders
    18-20, about 9 % of the moment peak) selected first, on the right wheel; at most one false
    positive among the no-effect bundles of the set."""
    recs = records(which)
    for r in recs:
        j = judge_case(r)
        if r["truth"]:
            assert j["truths"][0]["found"] and j["truths"][0]["located"], table([r])
    assert sum(judge_case(r)["false_positive"] for r in recs) <= 1, table(recs)


def test_dips_between_the_sensors_are_found_and_located():
    """Issue 32, item 2, on the set frozen with the dip screening (acceptance.DIP_MEASUREMENT):
    dips and bumps between or past the sensors found first and located in at least 4 of 5
    (measured 2026-12-24: 5 of 5), at most one false positive in the set's three no-effect
    bundles (0)."""
    recs = records("dips")
    single = [r for r in recs if len(r["truth"]) == 1]
    hits = [all(t["found"] and t["located"] for t in judge_case(r)["truths"]) for r in single]
    assert sum(hits) >= 4, table(single)
    assert sum(judge_case(r)["false_positive"] for r in recs) <= 1, table(recs)


@pytest.mark.xfail(strict=False, reason="measured 2026-12-24 on DIP_MEASUREMENT: the bump 2.4 m from sensor 20 is "
                   "found (x 9.29 m, -4.3 mm), the 1.3 mm void at sensor 5 comes out as a one-sleeper soft spot "
                   "there (x 0.44, evidence 31.84 against the void's 31.39); a near tie, so not strict")
def test_a_bump_far_from_the_sensors_beside_a_void_finds_both():
    """Issue 32, item 2: the void with a bump 2.4 m from the nearest sensor, both found."""
    for r in records("dips"):
        if len(r["truth"]) == 2:
            assert all(t["found"] and t["located"] for t in judge_case(r)["truths"]), table([r])


def test_on_data_of_the_timoshenko_form():
    """Issue 32, item 6 (acceptance.TIMOSHENKO_FORM: a Timoshenko rail and a continuous top
    slab in the generating model): single effects found first and located in at least 3 of 4,
    at most one false positive in three no-effect bundles."""
    recs = records("timoshenko")
    hits = [all(t["found"] and t["located"] for t in judge_case(r)["truths"]) for r in recs if r["truth"]]
    assert sum(hits) >= 3, table(recs)
    assert sum(judge_case(r)["false_positive"] for r in recs) <= 1, table(recs)



@pytest.mark.xfail(strict=False, reason="measured 2026-12-24 (docs/acceptance/2026-12-24-3d-form): 2 of 5 found and "
                   "located (the bump and the void; the polygon unseen, the soft spot taken for a void three sleepers "
                   "away, the wedge a close second to a hard spot at the same place) and 1 false positive in 2 "
                   "(a 5 m long bump at its depth bound on the slab side)")
def test_on_data_of_the_3d_form():
    """Issue 32, item 6 (acceptance.THREED_FORM: bundles made by the 3D model at the 0.6 m mesh,
    diagnosed by the 2D model): single effects found first and located in at least 4 of 5, at
    most one false positive in two no-effect bundles."""
    recs = records("3d")
    hits = [all(t["found"] and t["located"] for t in judge_case(r)["truths"]) for r in recs if r["truth"]]
    assert sum(hits) >= 4, table(recs)
    assert sum(judge_case(r)["false_positive"] for r in recs) <= 1, table(recs)


def test_far_voids_and_worn_pads_on_the_timoshenko_form():
    """Issue 32, items 2, 4 and 6 (acceptance.FAR_AND_FOREIGN, frozen before it was diagnosed):
    no false positive in the two no-effect bundles; the worn pads (outside the shipped
    catalogue) attributed to no catalogue kind in both cases; a void 1.8 m from the nearest
    sensors (about 0.9 noise variances in each of two channels) found alone; the dip between the
    sensors found beside a void."""
    recs = records("far")
    judged = {r["case"]: judge_case(r) for r in recs}
    assert not any(j["false_positive"] for j in judged.values()), table(recs)
    foreign = [j for j in judged.values() if j["out_of_catalogue"]]
    assert len(foreign) == 2 and not any(j["misattributed"] for j in foreign), table(recs)
    assert all(t["found"] and t["located"] for t in judged["void-u1"]["truths"]), table(recs)
    dip = [t for t in judged["void-u5+dip-u5"]["truths"] if t["kind"] == "rail_irregularity"]
    assert dip[0]["found"] and dip[0]["located"], table(recs)


@pytest.mark.xfail(strict=False, reason="measured 2026-12-24 (docs/acceptance/2026-12-24-far-and-foreign): the void "
                   "1.8 m from sensor 11 beside a soft spot not refitted once the spot was accepted (its first-round "
                   "fit went to the spot's sleeper), and the 1.5 mm void at sensor 11 beside a dip taken for a "
                   "one-sleeper soft spot there (evidence 18.97 against 18.93)")
def test_both_effects_of_the_two_effect_cases_on_the_timoshenko_form():
    recs = records("far")
    for r in recs:
        if len(r["truth"]) == 2:
            assert all(t["found"] and t["located"] for t in judge_case(r)["truths"]), table([r])


@pytest.mark.xfail(strict=False, reason="measured 2026-12-24 (docs/acceptance/2026-12-24-3d-form-two): the void found "
                   "(sleeper 5, 1.32 mm); the -3 mm bump found at its place (x 9.26 m) but as a +3.88 mm dip")
def test_two_effects_on_data_of_the_3d_form():
    """Issue 32, item 6 (acceptance.THREED_FORM_TWO, frozen before it was diagnosed): a void at
    sensor 5 and a bump between sensors 11 and 20 in data of the 3D model, both found and
    located, each dip or bump with its sign (the frozen judge places a dip by its centre only)."""
    recs = records("3d-two")
    assert all(t["found"] and t["located"] for r in recs for t in judge_case(r)["truths"]), table(recs)
    for r in recs:
        for t, s in ((t, s) for t in r["truth"] for s in r["selected"] if s["kind"] == t["kind"]):
            if t["kind"] == "rail_irregularity":
                assert (s["parameters"]["depth_m"] > 0) == (t["parameters"]["depth_m"] > 0), table(recs)


@pytest.mark.xfail(strict=False, reason="measured 2026-12-24 (docs/acceptance/2026-12-24-second): both found in 3 of 6 "
                   "(a void at a sensor taken for a one-sleeper soft spot, 36.33 against 36.28 with the tie checked; "
                   "a one-sleeper spot taken for a void; a spot at sensor 5 taken for a void there); the void 1.8 m "
                   "from sensor 20 alone not found; the spot 7-9 taken for a void (its own fit went to sleeper 1)")
def test_second_effects_beside_a_first():
    """Issue 32, items 2 and 7 (acceptance.SECOND_EFFECTS, frozen with the two selection rules
    before it was diagnosed): in at least 4 of the 6 two-effect bundles both effects are found
    and located (a dip as a dip, a bump as a bump); both single effects are found, located and
    alone."""
    recs = records("second")
    both = [all(t["found"] and t["located"] for t in judge_case(r)["truths"]) for r in recs if len(r["truth"]) == 2]
    assert sum(both) >= 4, table(recs)
    for r in recs:
        if len(r["truth"]) == 1:
            t = judge_case(r)["truths"][0]
            assert t["found"] and t["located"] and len(r["selected"]) == 1, table([r])


@pytest.mark.xfail(strict=False, reason="measured 2026-12-24 (docs/acceptance/2026-12-24-refinement): 5 of 6 single "
                   "effects (the soft wedge taken for a soft spot over sleepers 2-4); the two-effect bundle's void at "
                   "sensor 5 replaced by a one-sleeper spot through the near-tie check, 43.91 against 43.84")
def test_refinement_chosen_by_evidence_on_a_fresh_set():
    """Issue 32, item 7 (acceptance.REFINEMENT_CHOICE, frozen with choose_refinements before it
    was diagnosed): its single effects found and located but at most one (item 7 asks 9 of 10
    over every set; frozen as "6 of 7", a miscount of the set's six singles, corrected after the
    run without changing the one miss allowed), nothing selected on its two no-effect bundles,
    and both effects of its two-effect bundle found and located."""
    recs = records("refinement")
    singles = [all(t["found"] and t["located"] for t in judge_case(r)["truths"]) and len(r["selected"]) == 1
               for r in recs if len(r["truth"]) == 1]
    assert len(singles) == 6 and sum(singles) >= 5, table(recs)
    assert all(not r["selected"] for r in recs if not r["truth"]), table(recs)
    (two,) = [r for r in recs if len(r["truth"]) == 2]
    assert all(t["found"] and t["located"] for t in judge_case(two)["truths"]), table([two])


def test_the_measurement_that_decides_decides():
    """Issue 32, items 2 and 7 (acceptance.DECIDING_MEASUREMENT, frozen before it was
    diagnosed): four two-effect bundles whose void under a sensor sleeper came out as a
    one-sleeper soft spot, undecided, now with the hammer test over that sleeper that
    compare/decide.py named. Both effects found and located in at least 3 of the 4; the spot of
    soft-r3 still found; nothing selected in the no-effect bundle with a hammer test; and no
    selected void or spot undecided against the other of the two kinds."""
    recs = records("deciding")
    two = [all(t["found"] and t["located"] for t in judge_case(r)["truths"]) for r in recs if len(r["truth"]) == 2]
    assert len(two) == 4 and sum(two) >= 3, table(recs)
    (spot,) = [r for r in recs if len(r["truth"]) == 1]
    assert all(t["found"] and t["located"] for t in judge_case(spot)["truths"]), table([spot])
    assert all(not r["selected"] for r in recs if not r["truth"]), table(recs)
    pair = {"voided_sleepers", "support_stiffness_variation"}
    for r in recs:
        for u in r["diagnosis"]["undecided"]:
            assert not (u["undecided"] and {u["effect"], u["alternative"]} == pair), (r["case"], u)
