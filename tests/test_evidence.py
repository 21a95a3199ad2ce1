"""The evidence rule and the intervals of compare/evidence.py on cases with known answers."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from tz3d.compare import evidence as ev
from tz3d.workflows.synth import coloured_noise


def fit(per_channel, J_data=None, prior=0.0, n=1):
    J_data = sum(per_channel.values()) if J_data is None else J_data
    return SimpleNamespace(per_channel=per_channel, J=J_data + prior, J_data=J_data, n_parameters=n, per_cell={})


def test_a_channel_no_effect_improves_does_not_dilute_the_evidence():
    """The same gain in the sensor channel counts the same with or without a slab receptance
    that keeps a misfit of 150 (model-form error)."""
    base = fit({"disp": 10.0, "slab": 150.0})
    effect = fit({"disp": 1.5, "slab": 149.0})
    other = fit({"disp": 9.5, "slab": 151.0})
    levels = ev.discrepancy_levels(base.per_channel, [effect, other])
    assert levels == {"disp": 1.5, "slab": 149.0}
    e = ev.evidence(base, effect, levels)
    alone = ev.evidence(fit({"disp": 10.0}), fit({"disp": 1.5}), {"disp": 1.5})
    assert e == pytest.approx(alone + 1 / 149, rel=1e-9) and e > 5
    assert ev.evidence(base, other, levels) < 0.5


def _cells_fit(residual: np.ndarray, n_parameters: int = 1):
    """A Fit-like object of one time-history channel's residual (in noise units), with the
    channel's J and its cell misfits as the objective makes them."""
    ch = SimpleNamespace(id="disp", kind="time_history")
    r = residual / math.sqrt(residual.size)
    J = float(r @ r)
    return SimpleNamespace(per_channel={"disp": J}, J=J, J_data=J, n_parameters=n_parameters,
                           per_cell=ev.cell_misfits([ch], r, lambda c: r.size))


def test_a_local_gain_counts_in_its_time_window():
    """A model-form residual over the whole record (misfit 2, smooth) and a local defect's
    signature in one window (energy 1 over the record, as the second void of voids-5+12).
    Counted over the whole record the defect's fit earns 1/2 - 1/4, below the threshold; in its
    window it earns that window's gain over the window's level. A fit that shaves 20 % off the
    form error everywhere is counted once (its best window), not once per window, and stays
    below the threshold; one that gains in the defect's window what it loses in the others
    earns nothing. The channel's J is the mean of its windows."""
    t = np.linspace(0.0, 1.0, 2000)
    wave = np.sin(2 * np.pi * 25 * t)  # two periods per window: nearly orthogonal to the bump
    form = math.sqrt(2.0 / np.mean(wave ** 2)) * wave
    in_window = (t > 0.40) & (t < 0.48)  # inside window 3 of 8
    bump = np.where(in_window, np.sin(np.pi * (t - 0.40) / 0.08), 0.0)
    bump *= math.sqrt(1.0 / np.mean(bump ** 2))
    base, found, shaved = _cells_fit(form + bump), _cells_fit(form), _cells_fit(0.8 * form + bump)
    moved = _cells_fit(np.where(in_window | (t < 0.375), 1.0, 1.4) * form)  # the bump's gain spent elsewhere
    assert np.mean(list(base.per_cell.values())) == pytest.approx(base.J, rel=1e-12)
    fits = [found, shaved, moved]
    levels = ev.discrepancy_levels(base.per_channel, fits)
    windows = ev.cell_levels(base, fits)
    whole = {id(f): ev.evidence(base, f, levels) for f in fits}
    local = {id(f): ev.evidence(base, f, levels, windows) for f in fits}
    assert base.J == pytest.approx(3.0, abs=0.05)
    assert whole[id(found)] < 0.5 and local[id(found)] > 3.0
    assert whole[id(shaved)] < 1.0 and local[id(shaved)] < 1.0
    assert local[id(moved)] < 0.5
    assert ev.cell_levels(base, [*fits, fit({"disp": 1.0})]) is None  # a record without windows


def test_gauss_newton_intervals_cover_a_model_form_error():
    """y = a t + a smooth discrepancy (a slow sine the model lacks) + coloured noise, one
    channel normalised like Objective: the fitted a is biased by the discrepancy, and the 95 %
    interval (the channel one observation at its discrepancy level) still holds the truth in
    at least 90 % of 200 draws."""
    rng = np.random.default_rng(3)
    t = np.linspace(0, 1, 2000)
    hits = 0
    for _ in range(200):
        form = 0.3 * np.sin(2 * np.pi * rng.uniform(0.5, 2) * t + rng.uniform(0, 2 * np.pi))
        y = 2.0 * t + form + 0.05 * coloured_noise(rng, t.size, 1e-3, 30.0)
        sigma_noise = 0.05
        a = float(t @ y / (t @ t))
        r = (a * t - y) / sigma_noise / math.sqrt(t.size)
        jac = (t / sigma_noise / math.sqrt(t.size))[:, None]
        sigma = math.sqrt(ev.gauss_newton_covariance(jac, r, [np.arange(t.size)])[0, 0])
        hits += abs(a - 2.0) <= ev.Z95 * sigma
    assert hits >= 180, hits


def test_intervals_spanning_the_bounds_are_not_pinned():
    from tz3d.params import Effect

    def build(th):
        return Effect("under_sleeper_pads", {"k_n_per_m": 10 ** th[0], "c_ns_per_m": 3e4})

    iv, pinned = ev.parameter_intervals(build, np.array([8.0]), np.array([5.0]), np.array([7.0]), np.array([9.5]))
    assert iv["k_n_per_m"] == pytest.approx([1e7, 10**9.5]) and pinned == {"k_n_per_m": False}
    iv, pinned = ev.parameter_intervals(build, np.array([8.0]), np.array([0.01]), np.array([7.0]), np.array([9.5]))
    assert iv["k_n_per_m"][0] < 1e8 < iv["k_n_per_m"][1] and pinned == {"k_n_per_m": True}


def test_a_parameter_the_data_do_not_see_is_not_pinned():
    """A saturated void (its sleeper hangs free at every gap near the fit) gives a Jacobian column
    of zeros. The pseudo-inverse gave it zero variance: a zero-width interval, reported as
    pinned (void-u1 of acceptance.FAR_AND_FOREIGN, 2026-12-24). Now it spans its bounds; the
    parameter the data see keeps its variance."""
    rng = np.random.default_rng(0)
    jac = np.column_stack([rng.standard_normal(50), np.zeros(50)])
    r = rng.standard_normal(50)
    cov = ev.gauss_newton_covariance(jac, r, [np.arange(50)])
    assert np.isinf(cov[1, 1]) and cov[0, 1] == 0.0
    assert cov[0, 0] == pytest.approx(float(r @ r) / float(jac[:, 0] @ jac[:, 0]))
    from tz3d.params import Effect

    def build(th):
        return Effect("voided_sleepers", {"sleepers": (8,), "gaps_m": (math.exp(th[0]),)})

    sigma = np.sqrt(np.diag(cov))[1:]
    iv, pinned = ev.parameter_intervals(build, np.array([math.log(3.4e-3)]), sigma, np.array([math.log(1e-4)]),
                                        np.array([math.log(1e-2)]))
    assert iv["gaps_m"] == pytest.approx([1e-4, 1e-2]) and pinned == {"gaps_m": False}


def test_one_channel_largely_explained_is_found_or_a_hint():
    """The void next to one sensor of the acceptance case void-s21 (per-channel misfits as
    measured): it removes all of disp-s20's excess, 1 <= E < 2: significant at the calibrated
    threshold (it was a hint below the guessed threshold 2). The same share of a smaller
    excess is a hint (below significance, worth a look), never selected; a candidate that
    removes little is neither."""
    from tz3d.compare.diagnose import HINT_EVIDENCE, MIN_EVIDENCE, Diagnosis, Fit, judge

    def make(kind, per_channel):
        return Fit(kind, {}, sum(per_channel.values()), per_channel, {}, 1, 0, 0.0,
                   J_data=sum(per_channel.values()))

    base = make("baseline", {"disp-s20": 4.62, "disp-s11": 1.88, "moment-s20": 2.25, "rec-point": 8.38})
    void = make("voided_sleepers", {"disp-s20": 1.78, "disp-s11": 1.88, "moment-s20": 2.09, "rec-point": 8.05})
    pads = make("under_sleeper_pads", {"disp-s20": 4.60, "disp-s11": 1.88, "moment-s20": 2.25, "rec-point": 8.40})
    ranked = judge(base, [pads, void], 4)
    assert ranked[0] is void and void.significant and MIN_EVIDENCE <= void.evidence < 2.0
    assert not pads.hint and not pads.significant
    assert Diagnosis(base, ranked, 4, 0.0, None).selected == [void]

    base = make("baseline", {"disp-s20": 6.0, "disp-s11": 1.88, "moment-s20": 2.25, "rec-point": 8.38})
    weak = make("voided_sleepers", {"disp-s20": 3.6, "disp-s11": 1.88, "moment-s20": 2.09, "rec-point": 8.05})
    pads = make("under_sleeper_pads", {"disp-s20": 5.98, "disp-s11": 1.88, "moment-s20": 2.25, "rec-point": 8.40})
    ranked = judge(base, [pads, weak], 4)
    assert ranked[0] is weak and not weak.significant and HINT_EVIDENCE <= weak.evidence < MIN_EVIDENCE
    assert weak.hint and weak.best_share[0] == "disp-s20" and weak.best_share[1] > 0.9
    diag = Diagnosis(base, ranked, 4, 0.0, None)
    assert diag.selected == [] and [h["kind"] for h in diag.to_json()["hints"]] == ["voided_sleepers"]


def test_significance_threshold_follows_from_the_calibration_nulls():
    """MIN_EVIDENCE is threshold_from_nulls of the recorded calibration no-effect diagnoses
    (docs/acceptance/2026-12-16-calibration, independent-form bundles of seeds used nowhere
    else), and the hint level is half of it."""
    import json
    from pathlib import Path

    from tz3d.compare import diagnose as D
    from tz3d.workflows.acceptance import NULL_CALIBRATION, null_statistic, threshold_from_nulls

    folder = Path(__file__).parents[1] / "docs" / "acceptance" / "2026-12-16-calibration"
    recs = [json.loads((folder / f"{c.name}.json").read_text()) for c in NULL_CALIBRATION]
    assert all(not r["truth"] and not r["selected"] for r in recs)
    assert D.MIN_EVIDENCE == threshold_from_nulls(recs)
    assert D.HINT_EVIDENCE == 0.5 * D.MIN_EVIDENCE
    assert all(null_statistic(r) < D.MIN_EVIDENCE for r in recs)


def test_the_level_an_unexplained_residual_points_at():
    """The frozen rule of compare/evidence.py, case by case: the quantities at one sensor decide
    between the rail pads and the support; receptance bands by frequency; a residual that is
    an offset or a periodic signal points at the measurement or the vehicle."""
    from types import SimpleNamespace as NS

    moment = NS(id="m11", kind="time_history", quantity="rail_bending_moment", sleeper=11)
    disp = NS(id="d11", kind="time_history", quantity="sleeper_displacement", sleeper=11)
    alone = NS(id="m5", kind="time_history", quantity="rail_bending_moment", sleeper=5)
    rec = NS(id="rec11", kind="receptance", quantity=None, sleeper=11)
    slab = NS(id="rec-slab", kind="receptance", quantity=None, sleeper=-3)
    cmp = NS(channels=[moment, disp, alone, rec, slab])
    mixed = {"character": "mixed"}

    def level(ch, per_channel, entry=mixed, excitation=None):
        return ev.channel_level(ch, entry, per_channel, cmp, excitation or {})

    assert level(moment, {"m11": 9.0, "d11": 4.0}) == "rail_sleeper"  # the moment carries it: above the sleeper
    assert level(moment, {"m11": 9.0, "d11": 5.0}) == "under_sleeper"  # 9 < 2 x 5: the support
    assert level(alone, {"m5": 3.0}) == "rail_sleeper"  # no sleeper channel at that sensor
    assert level(disp, {"m11": 9.0, "d11": 5.0}) == "under_sleeper"
    assert level(moment, {"m11": 9.0}, {"character": "offset"}) == "measurement"
    assert level(moment, {"m11": 9.0}, {"character": "periodic"}) == "vehicle"
    assert level(rec, {}, {"band_hz": [200.0, 400.0]}) == "rail_sleeper"  # centred at 283 Hz > 150 Hz
    assert level(rec, {}, {"band_hz": [20.0, 100.0]}) == "under_sleeper"
    assert level(slab, {}, {"band_hz": [20.0, 100.0]}, {"rec-slab": -3}) == "slab"

    entries = [{"channel": "m11", "misfit": 9.0, "level": "rail_sleeper"},
               {"channel": "m5", "misfit": 3.0, "level": "rail_sleeper"},
               {"channel": "d11", "misfit": 5.0, "level": "under_sleeper"}]
    grouped = ev.structure_levels(entries, screened={"voided_sleepers"})
    assert [g["level"] for g in grouped] == ["rail_sleeper", "under_sleeper"]  # the larger summed misfit first
    assert grouped[0]["channels"] == ["m11", "m5"] and grouped[0]["misfit"] == 12.0
    assert "2d sleeper.k_rp" in grouped[0]["properties"] and "3d rail_pads.k" in grouped[0]["properties"]
    under = grouped[1]
    assert "voided_sleepers" in under["kinds"] and "voided_sleepers (not screened)" not in under["text"]
    assert "under_sleeper_pads (not screened)" in under["text"]


def test_places_the_data_cannot_tell_apart():
    """A local kind's screened places within MIN_EVIDENCE of the best are reported: as the union
    of their sleepers, or the interval of their dips' centres; one place alone is not."""
    import numpy as np

    from tz3d.compare.diagnose import MIN_EVIDENCE, Screening, places_alike
    from tz3d.effects.proposals import Proposal
    from tz3d.params import Effect

    def spot(a, b):
        return Proposal(f"sleepers {a}-{b}", lambda th, a=a, b=b: Effect(
            "support_stiffness_variation", {"sleepers": tuple(range(a, b + 1)), "factor": float(th[0])}),
            np.array([0.5]), np.array([0.05]), np.array([20.0]))

    def dip(x):
        return Proposal(f"x {x} m", lambda th, x=x: Effect(
            "rail_irregularity", {"center_x_m": x, "length_m": 0.7, "depth_m": float(th[0])}),
            np.array([1e-3]), np.array([-0.01]), np.array([0.01]))

    props = [spot(9, 11), spot(10, 12), spot(4, 5)]
    J = [100.0, 100.0 + 0.9 * MIN_EVIDENCE, 100.0 + 1.1 * MIN_EVIDENCE]
    sc = Screening("support_stiffness_variation", props, [(J[k], props[k].theta0, None, k) for k in (0, 1, 2)],
                   200.0, 3, 0.0)
    alike = places_alike(sc)
    assert alike["labels"] == ["sleepers 9-11", "sleepers 10-12"] and alike["sleepers"] == [9, 10, 11, 12]
    props = [dip(4.1), dip(3.5), dip(6.0)]
    sc = Screening("rail_irregularity", props, [(50.0 + d, props[k].theta0, None, k) for k, d in ((0, 0.0), (1, 0.5), (2, 0.7))],
                   200.0, 3, 0.0)
    assert places_alike(sc)["x_m"] == [3.5, 6.0]
    assert places_alike(sc, within=0.1) == {}  # one place alone


def test_a_periodic_gain_counts_in_its_frequency_band():
    """A polygonal wheel's signature is spread over the record but narrow in frequency: a
    100 Hz tone of energy 0.3 over a smooth model-form residual (misfit 2, below 20 Hz). Over
    the whole record or in any time window its fit earns little; in its band (16 equal bands of
    the spectrum, Parseval) it earns the band's gain over the band's level. Shaving 20 % off
    the form error is still counted once, in its own band, and stays below the threshold."""
    t = np.arange(2000) * 1e-3  # 1 kHz, 2 s
    rng = np.random.default_rng(5)
    form = np.sin(2 * np.pi * 3 * t) + 0.6 * np.sin(2 * np.pi * 11 * t + 1.0)
    form *= math.sqrt(2.0 / np.mean(form ** 2))
    tone = np.sin(2 * np.pi * 100 * t) * np.hanning(t.size) ** 0.25
    tone *= math.sqrt(0.3 / np.mean(tone ** 2))
    noise = rng.normal(size=t.size)
    assert np.sum(ev.band_energy(noise)) == pytest.approx(np.sum(noise ** 2), rel=1e-12)
    base, found, shaved = _cells_fit(form + tone + noise), _cells_fit(form + noise), _cells_fit(0.8 * form + tone + noise)
    assert np.mean([v for k, v in base.per_cell.items() if "|f" in k]) == pytest.approx(base.J, rel=1e-12)
    assert np.mean([v for k, v in base.per_cell.items() if "|f" not in k]) == pytest.approx(base.J, rel=1e-12)
    fits = [found, shaved]
    levels = ev.discrepancy_levels(base.per_channel, fits)
    cells = ev.cell_levels(base, fits)
    time_only = {k: v for k, v in cells.items() if "|f" not in k}
    assert ev.evidence(base, found, levels) < 0.5 and ev.evidence(base, found, levels, time_only) < 1.0
    assert ev.evidence(base, found, levels, cells) > 2.0
    assert ev.evidence(base, shaved, levels, cells) < 1.0


def test_spread_thresholds_follow_from_the_no_effect_records():
    """diagnose.SPREAD_EVIDENCE is spread_thresholds_from_nulls of the 20 no-effect diagnoses
    with their time windows and frequency bands (docs/acceptance/2026-12-23-bands: the records
    of 2026-12-17 re-evaluated at their fitted values), MIN_EVIDENCE still follows from them,
    and a kind not calibrated gets the largest threshold."""
    import json
    from pathlib import Path

    from tz3d.compare import diagnose as D
    from tz3d.workflows.acceptance import CASES, NULL_CALIBRATION, spread_thresholds_from_nulls, threshold_from_nulls

    folder = Path(__file__).parents[1] / "docs" / "acceptance" / "2026-12-23-bands"
    nulls = [c.name for c in CASES + NULL_CALIBRATION if not c.effects]
    recs = [json.loads((folder / f"{n}.json").read_text()) for n in nulls]
    assert len(recs) == 20 and all(any("|f" in k for k in r["diagnosis"]["baseline"]["per_cell"]) for r in recs)
    assert D.SPREAD_EVIDENCE == spread_thresholds_from_nulls(recs)
    assert D.MIN_EVIDENCE == threshold_from_nulls(recs)
    assert D.spread_threshold("stiffness_transition_wedge") == max(D.SPREAD_EVIDENCE.values())


def test_a_kind_keeps_its_refinement_of_most_evidence_not_of_least_misfit():
    """soft-w7 (docs/acceptance/2026-12-24-second): the spot kind's refinement at sleeper 1
    (next to the transition) had the least misfit, bought in the slab receptances' model-form
    error while the sleeper displacements got worse (per-channel misfits as recorded), and
    negative evidence. A refinement at the true place (7-9) with a little more misfit removes
    it where the sensors see the spot: choose_refinements keeps that one, whichever is in
    front, the other stays among the kind's refinements, and a record's round trip keeps
    the choice."""
    from dataclasses import asdict

    from tz3d.compare.diagnose import Fit, choose_refinements, judge_round
    from tz3d.workflows.acceptance import restored_fit

    def make(kind, per_channel, location=""):
        J = sum(per_channel.values())
        return Fit(kind, {}, J, per_channel, {}, 1, 0, 0.0, location=location, J_data=J)

    base = make("baseline", {"disp-s2": 2.44, "disp-s5": 2.07, "disp-s11": 2.35, "disp-s20": 2.25, "moment-s5": 5.11,
                             "moment-s11": 4.08, "rec-slab-cross": 188.36, "rec-slab-point": 146.40})
    edge = make("support_stiffness_variation", {"disp-s2": 9.91, "disp-s5": 4.82, "disp-s11": 2.06, "disp-s20": 3.06,
                                                "moment-s5": 6.57, "moment-s11": 4.13, "rec-slab-cross": 171.46,
                                                "rec-slab-point": 135.06}, "sleepers 1-1")
    place = make("support_stiffness_variation", {"disp-s2": 2.40, "disp-s5": 1.95, "disp-s11": 2.20, "disp-s20": 2.25,
                                                 "moment-s5": 2.30, "moment-s11": 2.10, "rec-slab-cross": 188.30,
                                                 "rec-slab-point": 146.45}, "sleepers 7-9")
    void = make("voided_sleepers", {"disp-s2": 2.34, "disp-s5": 1.94, "disp-s11": 2.14, "disp-s20": 2.15,
                                    "moment-s5": 2.20, "moment-s11": 1.89, "rec-slab-cross": 188.24,
                                    "rec-slab-point": 146.51}, "sleeper 8")
    assert edge.J < place.J
    edge.refinements = [place]
    fits = [edge, void]
    choose_refinements(base, fits)
    assert fits[0] is place and place.refinements == [edge] and edge.refinements == []
    again = [restored_fit(asdict(place)), void]  # a record's fit, judged again
    ranked = judge_round(base, again, 8)
    assert again[0].location == "sleepers 7-9" and [f.location for f in again[0].refinements] == ["sleepers 1-1"]
    assert ranked[0].evidence > 0 and any(f.location == "sleepers 7-9" for f in ranked)
    alone = [make("support_stiffness_variation", edge.per_channel, "sleepers 1-1")]  # no other refinement: kept
    choose_refinements(base, alone)
    assert alone[0].location == "sleepers 1-1"


def test_a_site_that_does_not_match_the_data_is_named_by_its_factors_at_the_bounds():
    """The baseline nuisance of the 3D-form no-effect record none-d2 (docs/acceptance/
    2026-12-24-3d-form): four factors at the bounds, the others inside. The diagnosis names
    exactly those four in its JSON and its report; a baseline inside its bounds gets no warning."""
    from tz3d.compare.diagnose import Diagnosis, Fit
    from tz3d.reports.diagnosis_report import at_bounds_sentence

    recorded = {"ballasted.ballast_damping_ns_per_m": 0.765, "ballasted.rail_pad_damping_ns_per_m": 1.5,
                "ballasted.rail_pad_stiffness_n_per_m": 0.65, "ballasted.subgrade_stiffness_n_per_m": 0.958,
                "slab.foundation_bed_modulus_n_per_m3": 0.6500001, "slab.foundation_damping_ns_per_m2": 1.4999,
                "ballasted.ballast_mass_kg": 1.098}
    base = Fit("baseline", {}, 1.0, {"a": 1.0}, recorded, len(recorded), 0, 0.0, J_data=1.0)
    diag = Diagnosis(base, [], 1, 0.0, None)
    assert diag.at_bounds == {"ballasted.rail_pad_damping_ns_per_m": "upper",
                              "ballasted.rail_pad_stiffness_n_per_m": "lower",
                              "slab.foundation_bed_modulus_n_per_m3": "lower",
                              "slab.foundation_damping_ns_per_m2": "upper"}
    assert diag.to_json()["nuisance_at_bounds"] == diag.at_bounds
    words = at_bounds_sentence(diag)
    assert "does not match these data" in words and "tz3d calibrate" in words
    assert all(k in words for k in diag.at_bounds) and "ballast_mass_kg" not in words
    assert "next to the transition" in words  # slab factors among them

    pads = Fit("baseline", {}, 1.0, {"a": 1.0}, {"ballasted.ballast_stiffness_n_per_m": 0.65}, 1, 0, 0.0, J_data=1.0)
    words = at_bounds_sentence(Diagnosis(pads, [], 1, 0.0, None))
    assert "ballast_stiffness_n_per_m (lowest)" in words and "next to the transition" not in words

    inside = Fit("baseline", {}, 1.0, {"a": 1.0}, {k: 1.2 for k in recorded}, len(recorded), 0, 0.0, J_data=1.0)
    quiet = Diagnosis(inside, [], 1, 0.0, None)
    assert quiet.at_bounds == {} and at_bounds_sentence(quiet) == ""
