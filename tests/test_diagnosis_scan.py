"""Cheap checks of the diagnosis's search and selection steps (the full acceptance cases, with
noise and perturbed parameters, are slow: tests/test_diagnosis_catalogue.py)."""

import math

import numpy as np
import pytest

from tz3d.compare.diagnose import DIAGNOSIS_FIDELITY
from tz3d.compare.objective import Objective
from tz3d.effects.kinds.wheel_out_of_roundness import scan_wheel_defect
from tz3d.layout import build_layout
from tz3d.measurements import read_bundle
from tz3d.params import Effect, default_site
from tz3d.simulate import passby_span
from tz3d.vehicle import build_vehicle
from tz3d.workflows.synth import default_channels, synthesize

TH = [c for c in default_channels(sensor_sleepers=(5, 11)) if c.kind == "time_history"]


def test_wheel_defect_scan_finds_wheel_wavelength_and_amplitude_off_its_basis(tmp_path):
    """The basis runs are at 1.1 x and 0.85 x the true wavelength: the scan must still land on it
    (the phase has to hold over the whole record) and pick the right wheel."""
    truth = {"wheel": 3, "wavelength_m": 0.42, "amplitude_m": 0.0003, "phase_rad": -1.0}
    path = synthesize(default_site(), [Effect("wheel_out_of_roundness", truth)], tmp_path / "b", noise=0.01,
                      channels=TH, parameter_spread=0.0, dt=DIAGNOSIS_FIDELITY.dt, sample_dt=DIAGNOSIS_FIDELITY.dt)
    obj = Objective(read_bundle(path), DIAGNOSIS_FIDELITY, kinds=("time_history",))
    r_base = obj.residual(default_site())
    scanned = scan_wheel_defect(obj, default_site(), r_base, [0.42 * 1.1, 0.42 * 0.85])
    J, best = min(scanned, key=lambda t: t[0])
    lam, amp_mm, phase = best.theta0
    assert best.label.startswith("wheel 3,"), [(round(j, 3), p.label) for j, p in scanned]
    assert lam == pytest.approx(0.42, rel=5e-3)  # the refinement corrects what is left
    assert amp_mm == pytest.approx(0.3, rel=0.25)
    # in phase where the sensors see the wheel (rolled distance s = x_start + offset - x_sensor)
    site = default_site()
    lay, x_start = build_layout(site), passby_span(site)[0]
    for sensor in (5, 11):
        s = x_start + build_vehicle(site).offsets[2] - lay.sleeper_position(sensor)
        err = 2 * math.pi * s * (1 / lam - 1 / 0.42) + phase - truth["phase_rad"]
        assert abs(math.remainder(err, 2 * math.pi)) < 0.5, (sensor, err)
    assert J < 1.3 * obj.n_channels < 0.5 * float(r_base @ r_base)  # down to the noise (J = 1 per channel)
    # the other wheels explain much less
    others = [j for j, p in scanned if not p.label.startswith("wheel 3,")]
    base = float(r_base @ r_base)
    assert base - min(others) < 0.3 * (base - J)


def _fit(kind, parameters, J, per_channel, factor, n_parameters=1):
    from tz3d.compare.diagnose import Fit

    return Fit(kind, parameters, J, per_channel, {"ballasted.ballast_stiffness_n_per_m": factor}, n_parameters, 0,
               0.0, J_data=J)


def test_forward_selection_adds_a_second_effect_only_when_significant(monkeypatch):
    """next_effect refits the other kinds with the accepted effect and its nuisance values in the
    model, and takes the best only when it is significant against that model (fits faked: this
    checks the selection logic, the physics is in the slow acceptance cases)."""
    from tz3d.compare import diagnose as D

    void = _fit("voided_sleepers", {"sleepers": [5], "gaps_m": [0.001]}, 20.0, {"a": 1.0, "b": 11.0, "c": 4.0,
                                                                               "d": 4.0}, 1.1)
    calls = []

    def fake_fit(kind, model, bundle, nuis, jac, fidelity, gated=False):
        calls.append(kind)
        assert len(model.effects) == 1  # the accepted effect
        assert nuis.factors()["ballasted.ballast_stiffness_n_per_m"] == pytest.approx(1.1)
        if kind == "rail_irregularity":
            return _fit(kind, {"center_x_m": 11.5, "length_m": 0.6, "depth_m": 0.0025}, 9.0,
                        {"a": 1.0, "b": 1.5, "c": 3.5, "d": 3.0}, 1.05, n_parameters=3)
        return _fit(kind, {"k_n_per_m": 4e7, "c_ns_per_m": 3e4}, 19.5, {"a": 1.0, "b": 10.5, "c": 4.0, "d": 4.0}, 1.1)

    monkeypatch.setattr(D, "fit_candidate", fake_fit)
    kinds = ("voided_sleepers", "rail_irregularity", "under_sleeper_pads")
    nxt = D.next_effect(default_site(), None, [void], kinds, None, None, 4)
    assert calls == ["voided_sleepers", "rail_irregularity", "under_sleeper_pads"]  # a local kind again
    assert nxt.kind == "rail_irregularity" and nxt.significant and nxt.given == ["voided_sleepers"]
    # a global kind is not refitted once accepted
    calls.clear()
    accepted = _fit("under_sleeper_pads", {"k_n_per_m": 4e7, "c_ns_per_m": 3e4}, 20.0, dict(void.per_channel), 1.1)
    assert D.next_effect(default_site(), None, [accepted], kinds, None, None, 4).kind == "rail_irregularity"
    assert calls == ["voided_sleepers", "rail_irregularity"]

    # the chain, and the site it applies: both effects, the nuisance values of the last fit
    pads = _fit("under_sleeper_pads", {"k_n_per_m": 4e7, "c_ns_per_m": 3e4}, 19.0, {}, 1.0)
    void.significant = True
    diag = D.Diagnosis(void, [void, nxt, pads], 4, 0.0, D.DIAGNOSIS_FIDELITY)
    assert [f.kind for f in diag.selected] == ["voided_sleepers", "rail_irregularity"]
    site = D.apply_diagnosis(default_site(), diag, None)
    assert [e.kind for e in site.effects] == ["voided_sleepers", "rail_irregularity"]
    assert site.ballasted.ballast_stiffness_n_per_m == pytest.approx(1.05 * default_site().ballasted.ballast_stiffness_n_per_m)

    # an insignificant best refit ends the chain; nothing is refitted once the model is at the noise
    monkeypatch.setattr(D, "fit_candidate", lambda kind, *a, **kw: _fit(kind, {}, 19.5, {}, 1.1))
    assert D.next_effect(default_site(), None, [void], kinds, None, None, 4) is None
    done = _fit("voided_sleepers", {"sleepers": [5], "gaps_m": [0.001]}, 4.2, {}, 1.1)
    monkeypatch.setattr(D, "fit_candidate", lambda *a, **kw: pytest.fail("refitted although at the noise"))
    assert D.next_effect(default_site(), None, [done], kinds, None, None, 4) is None


def test_the_forward_round_refits_only_kinds_that_can_explain_what_is_left():
    """After a void explaining disp-s5, a dip that gained in moment-s11 is refitted, a spot that
    explained the same channel is not; voids again only while another channel keeps misfit."""
    from tz3d.compare import diagnose as D

    base = _fit("baseline", {}, 30.0, {"disp-s5": 20.0, "moment-s11": 6.0, "disp-s20": 2.0}, 1.0)
    void = _fit("voided_sleepers", {}, 14.0, {"disp-s5": 1.5, "moment-s11": 6.0, "disp-s20": 2.0}, 1.0)
    void.explains = ["disp-s5"]
    spot = _fit("support_stiffness_variation", {}, 14.5, {"disp-s5": 2.0, "moment-s11": 6.0, "disp-s20": 2.0}, 1.0)
    dip = _fit("rail_irregularity", {}, 27.0, {"disp-s5": 20.0, "moment-s11": 2.5, "disp-s20": 2.0}, 1.0)
    assert D.promising_kinds(base, [void, spot, dip], [void]) == ("rail_irregularity", "voided_sleepers")
    explained_all = _fit("voided_sleepers", {}, 5.5, {"disp-s5": 1.5, "moment-s11": 2.5, "disp-s20": 2.0}, 1.0)
    explained_all.explains = ["disp-s5", "moment-s11"]
    assert D.promising_kinds(base, [explained_all, spot, dip], [explained_all]) == ()


def test_a_sensor_at_twice_its_peers_level_refits_the_local_kind_again():
    """Two voids at sensed sleepers: the first explains disp-s11; disp-s20 (the second void)
    stays at 2.4 times the other displacement sensors' level, which no first-round candidate
    lowered, so its own discrepancy level hides it: the peers' level sends voids round again."""
    from tz3d.compare import diagnose as D

    others = {"disp-s2": 1.9, "disp-s5": 1.8, "moment-s2": 2.0, "moment-s5": 1.7, "moment-s11": 2.1}
    base = _fit("baseline", {}, 30.0, {**others, "disp-s11": 6.0, "disp-s20": 4.6}, 1.0)
    void = _fit("voided_sleepers", {}, 20.0, {**others, "disp-s11": 1.9, "disp-s20": 4.6}, 1.0)
    void.explains = ["disp-s11"]
    groups = {c: ("sleeper_displacement" if c.startswith("disp") else "rail_bending_moment") for c in base.per_channel}
    assert D.promising_kinds(base, [void], [void]) == ()  # disp-s20 at its own level: nothing left
    assert D.promising_kinds(base, [void], [void], groups) == ("voided_sleepers",)
    calm = _fit("voided_sleepers", {}, 20.0, {**others, "disp-s11": 1.9, "disp-s20": 2.5}, 1.0)
    calm.explains = ["disp-s11"]
    assert D.promising_kinds(base, [calm], [calm], groups) == ()  # 1.3 times its peers: form error


def test_an_accepted_local_kind_is_screened_again_and_refined_only_past_the_gate(monkeypatch):
    """A second void next to a sensor leaves no channel misfit beyond the null range, so the
    accepted local kind is always screened again; its refinements run only when the screening
    gains at least MIN_EVIDENCE (noise variances), which bounds the evidence from above."""
    from tz3d.compare import diagnose as D

    def screening(gain):
        return D.Screening("voided_sleepers", [None], [(50.0 - gain, None, None, 0)], 50.0, 25, 3.0)

    assert D.gated_out(screening(D.MIN_EVIDENCE + 0.1)) is None
    out = D.gated_out(screening(0.4))
    assert out is not None and not np.isfinite(out.J) and out.evaluations == 25 and "not refined" in out.message

    void = _fit("voided_sleepers", {"sleepers": [5], "gaps_m": [0.001]}, 20.0, {"a": 1.0, "b": 11.0}, 1.1)
    calls = []

    def fake_fit(kind, model, bundle, nuis, jac, fidelity, gated=False):
        calls.append((kind, gated))
        return _fit(kind, {"sleepers": [12], "gaps_m": [0.002]}, 10.0, {"a": 1.0, "b": 1.0}, 1.1)

    monkeypatch.setattr(D, "fit_candidate", fake_fit)
    nxt = D.next_effect(default_site(), None, [void], (), None, None, 2)  # nothing promising on its own
    assert calls == [("voided_sleepers", True)] and nxt.kind == "voided_sleepers" and nxt.significant
    calls.clear()
    pads = _fit("under_sleeper_pads", {"k_n_per_m": 4e7, "c_ns_per_m": 3e4}, 20.0, {"a": 1.0, "b": 11.0}, 1.1)
    assert D.next_effect(default_site(), None, [pads], (), None, None, 2) is None and calls == []


def test_a_repeated_diagnosis_reuses_the_baseline_and_the_kinds_fitted_before(monkeypatch, tmp_path):
    """diagnose(reuse=): the same inputs take over the baseline and the first-round fits of the
    kinds fitted before (fits faked); new kinds are fitted, and other data reuse nothing."""
    import dataclasses

    from tz3d.compare import diagnose as D

    rec = [c for c in default_channels(sensor_sleepers=(5,)) if c.kind == "receptance"][:1]
    path = synthesize(default_site(), [], tmp_path / "b", noise=0.01, channels=rec, parameter_spread=0.0)
    bundle = read_bundle(path)
    calls = {"baseline": 0, "kinds": []}

    def fake_baseline(site, obj, client=None):
        calls["baseline"] += 1
        return D.Nuisance.__new__(D.Nuisance), _fit("baseline", {}, 30.0, {"a": 30.0}, 1.0), np.zeros((1, 1))

    def fake_kinds(kinds, *a, **kw):
        calls["kinds"].append(kinds)
        return [_fit(k, {}, 20.0 + i, {"a": 20.0 + i}, 1.0) for i, k in enumerate(kinds)]

    def fake_selection(site, bundle, obj, base, fits, jac, fidelity, client=None, max_effects=D.MAX_EFFECTS):
        fits[0].significant = True  # judgement mutates the fits: the kept copies must not see it
        return D.Diagnosis(base, fits, obj.n_channels, 0.0, fidelity)

    monkeypatch.setattr(D, "fit_baseline", fake_baseline)
    monkeypatch.setattr(D, "fit_kinds", fake_kinds)
    monkeypatch.setattr(D, "forward_selection", fake_selection)
    monkeypatch.setattr(D, "what_remains", lambda *a: None)
    first = D.diagnose(default_site(), bundle, kinds=("voided_sleepers",), parallel=False)
    again = D.diagnose(default_site(), bundle, kinds=("voided_sleepers", "under_sleeper_pads"), parallel=False,
                       reuse=first)
    assert calls == {"baseline": 1, "kinds": [("voided_sleepers",), ("under_sleeper_pads",)]}
    assert [f.kind for f in again.fits] == ["voided_sleepers", "under_sleeper_pads"]
    assert not first.reusable[4]["voided_sleepers"].significant  # kept as fitted, before judgement
    # other values (the same channels): nothing reused
    other = dataclasses.replace(bundle, channels=tuple(dataclasses.replace(c, y=c.y * 1.01) for c in bundle.channels))
    D.diagnose(default_site(), other, kinds=("voided_sleepers",), parallel=False, reuse=first)
    assert calls["baseline"] == 2 and calls["kinds"][-1] == ("voided_sleepers",)
    # another fidelity: nothing reused
    D.diagnose(default_site(), bundle, kinds=("voided_sleepers",), parallel=False, reuse=first,
               fidelity=dataclasses.replace(D.DIAGNOSIS_FIDELITY, dt=4e-3))
    assert calls["baseline"] == 3


def test_every_local_kind_of_the_first_round_is_screened_again_past_the_gate(monkeypatch):
    """A second local effect beside an accepted one of another kind (a void 1.8 m from a sensor
    beside a soft spot): the first round's void went to the spot's sleeper and gained nothing
    elsewhere, so it is not promising; it is screened again all the same, refined past the gate."""
    from tz3d.compare import diagnose as D

    spot = _fit("support_stiffness_variation", {"sleepers": [19, 20, 21], "factor": 0.5}, 20.0, {"a": 1.0, "b": 9.0}, 1.0)
    void = _fit("voided_sleepers", {"sleepers": [20], "gaps_m": [0.002]}, 21.0, {"a": 1.2, "b": 9.0}, 1.0)
    pads = _fit("under_sleeper_pads", {"k_n_per_m": 4e7, "c_ns_per_m": 3e4}, 28.0, {"a": 8.0, "b": 9.0}, 1.0)
    off = _fit("voided_sleepers", {}, float("inf"), {}, 1.0)
    assert D.local_kinds([spot, void, pads]) == ("support_stiffness_variation", "voided_sleepers")
    assert D.local_kinds([off, pads]) == ()  # a kind that could not be fitted is not screened again
    calls = []

    def fake_fit(kind, model, bundle, nuis, jac, fidelity, gated=False):
        calls.append((kind, gated))
        return _fit(kind, {"sleepers": [14], "gaps_m": [0.003]}, 12.0, {"a": 1.0, "b": 1.5}, 1.0)

    monkeypatch.setattr(D, "fit_candidate", fake_fit)
    D.next_effect(default_site(), None, [spot], (), None, None, 2, local=D.local_kinds([spot, void, pads]))
    assert calls == [("support_stiffness_variation", True), ("voided_sleepers", True)]


def _judged_first_round():
    """A baseline and a first round in which a one-sleeper soft spot and a void at the same
    sensor tie (the void a little behind), both explaining channel a, and a dip explains b."""
    from tz3d.compare import diagnose as D

    base = _fit("baseline", {}, 64.0, {"a": 40.0, "b": 20.0, "c": 4.0}, 1.0)
    spot = _fit("support_stiffness_variation", {"sleepers": [5], "factor": 0.4}, 33.8, {"a": 10.0, "b": 20.0, "c": 3.8},
                1.0)
    void = _fit("voided_sleepers", {"sleepers": [5], "gaps_m": [0.0013]}, 34.0, {"a": 10.2, "b": 20.0, "c": 3.8}, 1.0)
    dip = _fit("rail_irregularity", {"center_x_m": 4.4, "length_m": 0.7, "depth_m": 0.003}, 49.0,
               {"a": 40.0, "b": 5.0, "c": 4.0}, 1.0, n_parameters=3)
    return D, base, D.judge(base, [spot, void, dip], 3)


def test_the_first_effects_near_tie_is_selected_again_and_the_better_chain_kept(monkeypatch):
    """The first round ranks the spot first and the void within TIE_EVIDENCE behind it, both
    explaining channel a; a dip (channel b) is accepted second. Selected again from the void,
    the dip fits better: that chain is kept, the spot becomes the void's alternative, and
    Diagnosis.tie_check says so. Fits faked: this checks the rule, not the physics."""
    import types

    D, base, ranked = _judged_first_round()
    spot, void = ranked[0], ranked[1]
    assert (spot.kind, void.kind) == ("support_stiffness_variation", "voided_sleepers")
    assert void.significant and void.alternative_to == spot.kind and spot.evidence - void.evidence < D.TIE_EVIDENCE
    assert D.tied_alternative(ranked, [spot]) is None  # one effect: the data chose

    def fake_fit(kind, model, bundle, nuis, jac, fidelity, gated=False):
        first = model.effects[0].kind
        if kind != "rail_irregularity":
            return _fit(kind, {}, float("inf"), {}, 1.0)
        better = 1.5 if first == "voided_sleepers" else 3.0  # with the void in the model the dip fits better
        return _fit(kind, {"center_x_m": 4.5, "length_m": 0.6, "depth_m": 0.0035}, 10.0 + better,
                    {"a": 4.0 + better, "b": 2.0, "c": 3.8}, 1.0, n_parameters=3)

    monkeypatch.setattr(D, "fit_candidate", fake_fit)
    obj = types.SimpleNamespace(n_channels=3, channels=[])
    fits = [copy_fit(f) for f in ranked]
    diag = D.forward_selection(default_site(), None, obj, base, fits, None, None)
    assert [f.kind for f in diag.selected] == ["voided_sleepers", "rail_irregularity"]
    tie = diag.tie_check
    assert tie["kept"] == "tie" and tie["first"] == "support_stiffness_variation" and tie["tie"] == "voided_sleepers"
    assert tie["chain_evidence"][1] > tie["chain_evidence"][0]
    spot_now = next(f for f in diag.fits if f.kind == "support_stiffness_variation")
    assert spot_now.alternative_to == "voided_sleepers" and diag.selected[0].alternative_to is None
    assert diag.to_json()["tie_check"] == tie
    from tz3d.reports.diagnosis_report import tie_sentence

    line = tie_sentence(tie)
    assert "voided_sleepers + rail_irregularity reached evidence" in line and "voided_sleepers is kept" in line

    # the other way round: with the spot in the model the dip fits better, and the first chain stays
    def fake_fit_spot(kind, model, bundle, nuis, jac, fidelity, gated=False):
        out = fake_fit(kind, model, bundle, nuis, jac, fidelity, gated)
        if kind == "rail_irregularity" and model.effects[0].kind == "support_stiffness_variation":
            out.J, out.J_data, out.per_channel["a"] = 10.5, 10.5, 4.5
        return out

    monkeypatch.setattr(D, "fit_candidate", fake_fit_spot)
    diag = D.forward_selection(default_site(), None, obj, base, [copy_fit(f) for f in ranked], None, None)
    assert [f.kind for f in diag.selected] == ["support_stiffness_variation", "rail_irregularity"]
    assert diag.tie_check["kept"] == "first"


def copy_fit(f):
    import copy

    g = copy.deepcopy(f)
    g.significant, g.alternative_to, g.evidence = False, None, float("nan")
    return g
