"""The effect registry's contract (issue 14): every registered kind, applied in both models,
changes the response where its entry says it acts (the channel kinds it declares visible, the
place it names) and nowhere it says it does not. Adding a kind is adding one module in
tz3d/effects/kinds/ and passing this file.

Each kind is applied at its bounds' midpoint (float keys), except where the midpoint is no
effect or no place: location keys (sleepers, the dip's centre, a wheel) come from
``LOCATIONS``, and a signed range's midpoint (a dip of depth 0) is replaced by ``MAGNITUDES``.
"""

import functools

import numpy as np
import pytest

from tests.test_fe3d_passby import SMALL as SMALL3D
from tz3d.params import Effect, default_site, parse_effect
from tz3d.params.contract import kinds
from tz3d.simulate import assemble, compute_receptance, compute_static, simulate_passby

SLEEPER = 5  # where local kinds are put: a sensor sleeper of the default bundles
FAR = 14  # a sleeper far from it on the ballasted side (9 bays away)
LOCATIONS = {"sleepers": (SLEEPER,), "gaps_m": (0.005,), "center_x_m": (SLEEPER - 0.5) * 0.6, "wheel": 1}
MAGNITUDES = {"depth_m": 0.003, "length_m": 1.0}  # rail dip: a 0 mm dip is none; a 25 m one is not local
FREQS = np.array([20.0, 60.0, 150.0, 400.0])


def example(name: str) -> Effect:
    kind = kinds()[name]
    p = {}
    for key, ks in kind.keys.items():
        if key in LOCATIONS and (ks.kind.startswith("int") or key in ("center_x_m", "gaps_m")):
            p[key] = LOCATIONS[key]
        elif name == "rail_irregularity" and key in MAGNITUDES:
            p[key] = MAGNITUDES[key]
        else:
            p[key] = 0.5 * (ks.low + ks.high)
    p = {k: list(v) if isinstance(v, tuple) else v for k, v in p.items()}
    return parse_effect({"kind": name, **p}, f"contract example of {name}")  # within its own bounds


def test_every_kind_has_an_example_within_its_bounds_and_the_catalogue_text():
    for name, kind in kinds().items():
        example(name)
        assert kind.meaning and kind.receptance and kind.time_history and kind.settlement and kind.in_3d, name
        assert kind.describe(example(name).parameters), name
        assert kind.propose is not None or kind.scan is not None, f"{name}: the diagnosis cannot look for it"
        assert set(kind.channels) <= {"receptance", "time_history"}, name


def _rel(a, b) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


@functools.cache
def _2d(name: str | None):
    site = default_site()
    if name is not None:
        site = site.with_effects(example(name))
    rec = compute_receptance(site, SLEEPER, freqs=FREQS)
    pb = simulate_passby(site, dt=2e-3)
    return rec, pb


@pytest.mark.parametrize("name", list(kinds()))
def test_the_2d_model_changes_where_the_kind_says(name):
    kind = kinds()[name]
    rec0, pb0 = _2d(None)
    rec, pb = _2d(name)
    d_rec = _rel(rec.receptance_magnitude, rec0.receptance_magnitude)
    if "receptance" in kind.channels:
        assert d_rec > 1e-3, f"{name} declares receptances can see it, but they change by {d_rec:.1e}"
    else:
        assert d_rec < 1e-12, f"{name} declares receptances cannot see it, but they change by {d_rec:.1e}"
    # time histories see every kind: the train-induced sleeper displacement or wheel-rail force
    dw = np.abs((pb.sleeper_displacement - pb0.sleeper_displacement).values).max(axis=0)
    df = _rel(pb.wheel_rail_force, pb0.wheel_rail_force)
    assert max(float(dw.max()) / float(np.abs(pb0.sleeper_displacement.values).max()), df) > 1e-3, name
    if "sleepers" in example(name).parameters:  # local: the change is at its sleeper, not 9 bays away
        s = list(pb.sleeper.values)
        assert dw[s.index(SLEEPER)] > 5 * dw[s.index(FAR)], (name, dw[s.index(SLEEPER)], dw[s.index(FAR)])


MESH3D = 0.6


def _3d_response(site):
    """The gravity state's sleeper displacements, receptances at sleeper SLEEPER and a short
    pass-by over sleepers 6-4 (the wheel-rail force, for the wheel-rail path's kinds)."""
    from tz3d.solvers.newmark import simulate_passby_system
    from tz3d.vehicle import build_irregularity, build_vehicle

    system = assemble(site.replace(solid3d={"mesh_size_m": MESH3D}), "3d")
    st = compute_static(site, "3d", system=system)
    rec = compute_receptance(site, SLEEPER, "3d", system=system, freqs=FREQS[:2], method="direct")
    x0 = (SLEEPER + 1) * 0.6
    h = simulate_passby_system(system, build_vehicle(site), build_irregularity(site), x_lead_start=x0,
                               x_lead_end=x0 - 1.2, dt=2e-3)
    return st.static_sleeper_displacement, rec.receptance_magnitude, h.wheel_rail_force


@pytest.fixture(scope="module")
def base3d(mesh_cache):
    return _3d_response(default_site().replace(**SMALL3D))


@pytest.mark.parametrize("name", list(kinds()))
def test_the_3d_model_changes_where_the_kind_says(name, base3d):
    kind = kinds()[name]
    site = default_site().replace(**SMALL3D).with_effects(example(name))
    if kind.refused_in_3d:
        with pytest.raises(ValueError, match=name):
            assemble(site.replace(solid3d={"mesh_size_m": MESH3D}), "3d")
        return
    st0, rec0, F0 = base3d
    st, rec, F = _3d_response(site)
    d_rec = _rel(rec, rec0)
    if "receptance" in kind.channels:
        assert d_rec > 1e-3, f"{name}: 3D receptances change by {d_rec:.1e} only"
        dst = np.abs((st - st0).values)
        s = list(st.sleeper.values)
        assert dst.max() > 1e-3 * np.abs(st0.values).max(), name  # the track under its own weight changes
        if "sleepers" in example(name).parameters:
            assert dst[s.index(SLEEPER)] > 5 * dst[s.index(FAR)], (name, dst[s.index(SLEEPER)], dst[s.index(FAR)])
    else:  # the wheel-rail path: the track is unchanged, the contact force is not
        assert d_rec < 1e-12 and _rel(st, st0) < 1e-12, name
        assert _rel(F, F0) > 1e-3, name


@pytest.mark.slow
def test_the_2d_diagnosis_finds_a_transition_wedge_in_data_it_did_not_make(tmp_path):
    """A stiff wedge (x 2.6 at the transition, graded over 4.7 m: off the screened lengths 1.8,
    3.6 and 7.2 m) in a bundle of the independent form (finer rail, clamped ends, Rayleigh
    damping, unfitted parameters perturbed, coloured noise): the diagnosis, asked for the wedge
    beside the kinds that could mimic it (spots over 1-7 sleepers, pads), ranks it first,
    significant, with its length within two bays."""
    from tz3d.compare.diagnose import diagnose
    from tz3d.workflows.synth import default_channels, synthesize

    truth = {"factor": 2.6, "length_m": 4.7}
    path = synthesize(default_site(), [Effect("stiffness_transition_wedge", truth)], tmp_path / "b", seed=31,
                      channels=[c for c in default_channels() if c.kind != "settlement"], form="independent",
                      noise=0.03)
    diag = diagnose(default_site(), path, kinds=("stiffness_transition_wedge", "support_stiffness_variation",
                                                 "under_sleeper_pads"), parallel=False, max_effects=1)
    assert diag.selected, [(f.kind, round(f.evidence, 2)) for f in diag.fits]
    best = diag.selected[0]
    assert best.kind == "stiffness_transition_wedge", [(f.kind, round(f.evidence, 2)) for f in diag.fits]
    assert abs(best.parameters["length_m"] - truth["length_m"]) <= 1.2, best.parameters
    assert best.parameters["factor"] > 1.5, best.parameters


# slow since 2026-12-24 (126-140 s; the default suite went past 10 minutes): the 3D stage's logic
# is checked by the cheaper tests below, this one runs it end to end in make test-slow
@pytest.mark.slow
def test_diagnose_model_3d_finds_a_soft_spot_in_3d_data_and_its_3d_error_falls(tmp_path, mesh_cache):
    """A bundle made by the 3D model in another form than the one that refits it (small site,
    0.6 m mesh; the data on the viscous-spring bottom and with the 2D nuisance parameters spread
    by 10 %, the refit on the fixed bottom; a soft spot under sleepers 6-7 at x 0.45, the
    independent form's noise): ``tz3d diagnose --model 3d --apply`` refits the 2D ranking's
    best in 3D, picks the spot there (near sleepers 6-7), and the applied site's 3D error
    (``compare --model 3d``) is at most half of the site's without it."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from tz3d.compare.objective import full_comparison
    from tz3d.compare.predict import Fidelity
    from tz3d.measurements import read_bundle
    from tz3d.params import load_site, save_site
    from tz3d.workflows.synth import default_channels, synthesize

    site = default_site().replace(**{**SMALL3D, "solid3d": {**SMALL3D["solid3d"], "mesh_size_m": MESH3D}})
    cfg = save_site(site, tmp_path / "site.toml")
    channels = default_channels(sensor_sleepers=(3, 6, 9), settlement_sleepers=(), ballasted_hammer=12, slab_hammer=-3)
    spot = Effect("support_stiffness_variation", {"sleepers": (6, 7), "factor": 0.45})
    truth = site.replace(solid3d={"bottom_boundary": "viscous_spring"})
    path = synthesize(truth, [spot], tmp_path / "b", seed=5, channels=channels, form="3d", noise=0.03,
                      parameter_spread=0.1)
    out = tmp_path / "d"
    r = subprocess.run([str(Path(sys.executable).parent / "tz3d"), "diagnose", "--config", str(cfg), "--data", str(path),
                        "--out", str(out), "--model", "3d", "--apply", "--json", "--quiet",
                        "--kinds", "support_stiffness_variation,voided_sleepers,under_sleeper_pads"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads(r.stdout.strip().splitlines()[-1])
    # the 3D stage picks the spot (on same-form data the 2D ranking once put a void at sleeper 1
    # first, a 2D-versus-3D form difference at the transition, and the spot second)
    assert doc["best_3d"] == "support_stiffness_variation", doc["refits_3d"]
    spot_3d = next(r for r in doc["refits_3d"] if r["kind"] == "support_stiffness_variation")
    assert set(spot_3d["parameters"]["sleepers"]) <= {5, 6, 7, 8}, spot_3d
    fid = Fidelity(settlement=False)
    bundle = read_bundle(path)
    before = full_comparison(site, bundle, fid, "3d").total
    after = full_comparison(load_site(out / "site.toml"), bundle, fid, "3d").total
    print(f"3D error {before:.3f} -> {after:.3f};", [(r["kind"], r["parameters"], round(r["error_after"], 3))
                                                      for r in doc["refits_3d"]])
    assert after <= 0.5 * before, (before, after, doc["refits_3d"])


def test_the_3d_refit_by_space_mapping_lands_near_the_3d_optimum(monkeypatch):
    """``refit_in_3d`` on stand-in models: the "3D" one responds 1.4 times as strongly as the
    "2D" one and differs in form (a drift), and its data were made at 1.7 times the 2D
    magnitude, off the mapping's grid. Two mapped steps land within 10 % of it (the first
    overshoots, to 2.0: the 2D model's sensitivity is the smaller), in at most three 3D runs."""
    from types import SimpleNamespace

    import tz3d.compare.diagnose3d as d3
    from tz3d.compare.predict import Prediction

    t = np.linspace(0.0, 1.0, 80)
    freq = np.geomspace(20.0, 500.0, 30)
    base = {"sleepers": [6, 7], "factor": 0.5}

    def response(model: str, scale: float) -> Prediction:
        g = np.sin(3 * t) * scale**0.8
        p = Prediction()
        p.t["th"], p.y["th"] = t, (1.4 * g + 0.2 * t) if model == "3d" else g
        gain, power = (1.3, 0.45) if model == "3d" else (1.0, 0.3)
        p.x["rec"], p.y["rec"] = freq, 1e-9 * gain * freq**-0.2 * scale**power
        return p

    data = response("3d", 1.7)
    calls = []

    def fake_predict(site, bundle, fidelity, model):
        scale = site.effects[-1].parameters["factor"] / base["factor"]
        calls.append(model)
        return response(model, scale)

    def fake_compare(bundle, p):
        th = np.interp(data.t["th"], p.t["th"], p.y["th"]) - data.y["th"]
        rec = np.log10(np.interp(data.x["rec"], p.x["rec"], p.y["rec"]) / data.y["rec"])
        return SimpleNamespace(total=float(th @ th / 0.01 + rec @ rec / 1e-4))

    monkeypatch.setattr(d3, "predict", fake_predict)
    monkeypatch.setattr(d3, "compare_prediction", fake_compare)
    site = default_site()
    e0 = fake_compare(None, response("3d", 1.0)).total
    without = 2 * e0  # the site's 3D error without the candidate (a stand-in: the candidate is seen)
    r = d3.refit_in_3d(site, None, "support_stiffness_variation", base, without)
    print(r.runs, r.mapped)
    assert calls.count("3d") == len(r.runs) <= 3
    assert abs(np.log(r.scale / 1.7)) < 0.1, r.runs
    assert r.error_after < 0.05 * e0
    assert r.parameters["factor"] == pytest.approx(base["factor"] * r.scale)


def test_the_3d_refit_moves_a_confounded_nuisance_factor_with_the_magnitude(monkeypatch):
    """``refit_in_3d`` with a nuisance key on stand-in models: the rail pad stiffness (a key both
    models have) lowers the receptance and changes the time history's shape, in the "3D" model
    more strongly than in the "2D" one (x 1.5), and the "3D" data were made at 1.7 times the 2D
    magnitude and pads 1.25 times as stiff (both off the mapping's grid). In at most three 3D
    runs (the first mapped step moves the magnitude alone, the second both) the refit lands
    within 10 % of the magnitude, moves the pads towards 1.25 (the 2D model's weaker pad
    sensitivity makes it overshoot, to 1.39 when written) and ends below the magnitude refit's
    error alone; the applied site carries the pads' factor."""
    from types import SimpleNamespace

    import tz3d.compare.diagnose3d as d3
    from tz3d.compare.diagnose import Diagnosis, Fit
    from tz3d.compare.predict import Fidelity, Prediction

    t = np.linspace(0.0, 1.0, 80)
    freq = np.geomspace(20.0, 500.0, 30)
    base = {"sleepers": [6, 7], "factor": 0.5}
    key = "ballasted.rail_pad_stiffness_n_per_m"
    k0 = default_site().ballasted.rail_pad_stiffness_n_per_m

    def response(model: str, scale: float, pad: float) -> Prediction:
        strength = 1.5 if model == "3d" else 1.0
        g = np.sin(3 * t) * scale**0.8 + strength * 0.6 * np.log(pad) * np.cos(5 * t)
        p = Prediction()
        p.t["th"], p.y["th"] = t, (1.4 * g + 0.2 * t) if model == "3d" else g
        gain, power = (1.3, 0.45) if model == "3d" else (1.0, 0.3)
        p.x["rec"], p.y["rec"] = freq, 1e-9 * gain * freq**-0.2 * scale**power * pad ** (-0.5 * strength)
        return p

    data = response("3d", 1.7, 1.25)
    calls = []

    def fake_predict(site, bundle, fidelity, model):
        calls.append(model)
        return response(model, site.effects[-1].parameters["factor"] / base["factor"],
                        site.ballasted.rail_pad_stiffness_n_per_m / k0)

    def fake_compare(bundle, p):
        th = np.interp(data.t["th"], p.t["th"], p.y["th"]) - data.y["th"]
        rec = np.log10(np.interp(data.x["rec"], p.x["rec"], p.y["rec"]) / data.y["rec"])
        return SimpleNamespace(total=float(np.sqrt(th @ th / 0.01 + rec @ rec / 1e-4)))

    monkeypatch.setattr(d3, "predict", fake_predict)
    monkeypatch.setattr(d3, "compare_prediction", fake_compare)
    site = default_site()
    e0 = fake_compare(None, response("3d", 1.0, 1.0)).total
    without = 2 * e0  # the site's 3D error without the candidate (a stand-in: the candidate is seen)
    alone = d3.refit_in_3d(site, None, "support_stiffness_variation", base, without)
    calls.clear()
    r = d3.refit_in_3d(site, None, "support_stiffness_variation", base, without, (key,))
    print(alone.runs, r.runs, r.mapped)
    assert calls.count("3d") == len(r.runs) <= 3
    assert abs(np.log(r.scale / 1.7)) < 0.1, r.runs
    assert 1.1 < r.nuisance[key] < 1.5, r.runs
    assert r.error_after < 0.95 * alone.error_after, (alone.runs, r.runs)
    # the 2D fit's refitted nuisance keys with a 3D counterpart, the most moved first
    fit = Fit("support_stiffness_variation", base, J=1.0, per_channel={}, nuisance={key: 1.3, "x.y": 0.7},
              n_parameters=2, evaluations=1, wall_time_s=0.0,
              intervals={f"factor {key}": (1, 2), "factor x.y": (0, 1), "factor": (0, 1)})
    baseline = Fit("", {}, J=2.0, per_channel={}, nuisance={key: 1.1}, n_parameters=0, evaluations=1, wall_time_s=0.0)
    assert d3.confounded_3d(fit, baseline) == [key]
    # kinds are ranked by their error at the nominal nuisance: a kind whose nuisance refit
    # gains more (the 1.76 of a void on the default-mesh bench) does not pass one that is
    # better with its magnitude alone
    wrong = d3.Refit3D("voided_sleepers", {}, {}, 2.24, 1.76, [(1.0, 2.24, {key: 1.0}), (0.9, 2.20, {key: 1.0}),
                                                              (0.86, 1.76, {key: 0.7})])
    right = d3.Refit3D("support_stiffness_variation", {}, {}, 2.24, 1.87, [(1.0, 2.24, {key: 1.0}),
                                                                          (1.3, 2.10, {key: 1.0}), (1.0, 1.87, {key: 1.2})])
    assert (wrong.error_nominal, right.error_nominal) == (2.20, 2.10)
    assert d3.Diagnosis3D(None, 0.3, 2.24, [wrong, right], 0.0).best is right
    applied = d3.apply_diagnosis_3d(site, d3.Diagnosis3D(Diagnosis(baseline, [fit], 2, 0.0, Fidelity()), 0.6, e0, [r], 0.0))
    assert applied.ballasted.rail_pad_stiffness_n_per_m == pytest.approx(k0 * r.nuisance[key])
    assert applied.effects[-1].parameters["factor"] == pytest.approx(base["factor"] * r.scale)


def test_the_3d_stage_refits_a_runner_up_only_when_the_2d_ranking_is_close():
    """``candidates_3d``: the 2D selection is always refitted; the next kind only when it removes
    at least half the 2D error the best one removes; a kind the 3D model refuses never."""
    from tz3d.compare.diagnose import Diagnosis, Fit
    from tz3d.compare.diagnose3d import candidates_3d
    from tz3d.compare.predict import Fidelity

    def fit(kind, error, significant=False):
        f = Fit(kind, {"sleepers": [5]}, J=error**2, per_channel={}, nuisance={}, n_parameters=2, evaluations=1,
                wall_time_s=0.0, error=error, significant=significant)
        return f

    base = fit("", 10.0)

    def kinds(*fits):
        return [f.kind for f in candidates_3d(Diagnosis(base, list(fits), 4, 0.0, Fidelity()))]

    clear = kinds(fit("voided_sleepers", 2.0, True), fit("support_stiffness_variation", 8.0),
                  fit("under_sleeper_pads", 9.0))
    assert clear == ["voided_sleepers"]  # removes 8; the runner-up 2 < 0.5 x 8
    close = kinds(fit("voided_sleepers", 2.0, True), fit("support_stiffness_variation", 5.0),
                  fit("under_sleeper_pads", 6.0))
    assert close == ["voided_sleepers", "support_stiffness_variation"]  # 5 >= 4; at most two
    refused = kinds(fit("ballast_shear_coupling", 1.0, True), fit("voided_sleepers", 3.0))
    assert refused == ["voided_sleepers"]  # shear coupling is refused in 3D; the next kind leads
    assert kinds() == []


def test_the_3d_stage_screens_a_local_candidates_place_with_the_3d_model(monkeypatch):
    """``locate_in_3d`` on a stand-in "3D" model whose error is least with the spot two sleepers
    past the 2D place (the 2D stage's 9-11 for a spot at 10-12, one further): it runs the 2D
    place and both neighbours, walks on while the error falls, stops at the first rise, and the
    magnitude refit starts from the best place's run instead of running it again. A dip moves by
    half a sleeper spacing; a place off the track (before sleeper 1) is skipped; a candidate the
    model does not see stays where it is after three runs, and one that leaves the site's 3D error
    as it was is neither moved nor refitted; a kind without ``moved`` keeps its 2D place unrun."""
    import tz3d.compare.diagnose3d as d3
    from tz3d.compare.predict import Prediction
    from tz3d.params.contract import get

    t = np.linspace(0.0, 1.0, 40)
    calls = []

    def fake_predict(site, bundle, fidelity, model):
        calls.append(model)
        eff = site.effects[-1]
        place = np.mean(eff.parameters["sleepers"]) if "sleepers" in eff.parameters else eff.parameters["center_x_m"]
        strength = eff.parameters.get("factor", 0.5)
        p = Prediction()
        p.t["th"], p.y["th"] = t, np.full(t.size, place + strength)
        return p

    class Scored:
        def __init__(self, total):
            self.total = total

    truth = {"support_stiffness_variation": 12.0 + 0.5, "rail_irregularity": 4.05 + 0.5}
    kind_of = {}

    def fake_compare(bundle, p):
        return Scored(abs(p.y["th"][0] - truth[kind_of["k"]]) + 0.1)

    monkeypatch.setattr(d3, "predict", fake_predict)
    monkeypatch.setattr(d3, "compare_prediction", fake_compare)
    site = default_site()
    kind_of["k"] = "support_stiffness_variation"
    step, placed, first, places = d3.locate_in_3d(site, None, "support_stiffness_variation",
                                                  {"sleepers": [9, 10, 11], "factor": 0.5})
    assert (step, placed["sleepers"]) == (2, [11, 12, 13])  # the stand-in's optimum: centre 12
    assert [s for s, _ in places] == [-1, 0, 1, 2, 3] and calls.count("3d") == 5
    assert first.y["th"][0] == pytest.approx(12.5)
    spot = (step, places)
    calls.clear()
    r = d3.refit_in_3d(site, None, "support_stiffness_variation", placed, places[3][1], first=first)
    assert r.runs[0][1] == pytest.approx(0.1) and calls.count("3d") == len(r.runs) - 1
    # at sleeper 1 the move towards the slab leaves the track: the other way only
    calls.clear()
    step, placed, _, places = d3.locate_in_3d(site, None, "support_stiffness_variation", {"sleepers": [1, 2],
                                                                                           "factor": 0.5})
    assert [s for s, _ in places] == [0, 1, 2, 3] and step == 3 and placed["sleepers"] == [4, 5]
    # ... and past the last sleeper (48 on the default site) the site's check refuses the move
    n = site.n_sleepers
    truth["support_stiffness_variation"] = n + 5.0
    step, placed, _, places = d3.locate_in_3d(site, None, "support_stiffness_variation", {"sleepers": [n - 1, n],
                                                                                           "factor": 0.5})
    assert [s for s, _ in places] == [-1, 0] and step == 0
    truth["support_stiffness_variation"] = 12.5
    # a dip moves by half a spacing (0.3 m): from 3.5 m to 4.1 m, the nearest to 4.05
    kind_of["k"] = "rail_irregularity"
    step, placed, _, _ = d3.locate_in_3d(site, None, "rail_irregularity",
                                         {"center_x_m": 3.5, "length_m": 0.6, "depth_m": 0.002})
    assert step == 2 and placed["center_x_m"] == pytest.approx(4.1)
    # a candidate the "3D" model does not see (a flat error) is not walked along the track
    monkeypatch.setattr(d3, "compare_prediction", lambda bundle, p: Scored(2.162 + 1e-9 * p.y["th"][0]))
    calls.clear()
    step, _, _, places = d3.locate_in_3d(site, None, "rail_irregularity",
                                         {"center_x_m": 3.5, "length_m": 0.6, "depth_m": 0.002})
    assert step == 0 and [s for s, _ in places] == [-1, 0, 1] and calls.count("3d") == 3
    calls.clear()  # ... and not moved at all where it leaves the error of the site without it as it was
    assert d3.locate_in_3d(site, None, "rail_irregularity", {"center_x_m": 3.5, "length_m": 0.6, "depth_m": 0.002},
                           2.162)[::3] == (0, [(0, pytest.approx(2.162))]) and calls == ["3d"]
    # ... nor refitted: that run is all the 3D stage spends on it, with no 2D run for a mapping
    _, placed, first, _ = d3.locate_in_3d(site, None, "rail_irregularity",
                                          {"center_x_m": 3.5, "length_m": 0.6, "depth_m": 0.002}, 2.162)
    calls.clear()
    unseen = d3.refit_in_3d(site, None, "rail_irregularity", placed, 2.162, first=first)
    assert calls == [] and len(unseen.runs) == 1 and unseen.mapped == []
    assert get("stiffness_transition_wedge").moved is None
    calls.clear()
    assert d3.locate_in_3d(site, None, "stiffness_transition_wedge", {"factor": 2.0, "length_m": 3.6})[::3] == (0, [])
    assert calls == []
    # the report's 3D section lists each place's error and marks the kept one
    from tz3d.reports.diagnosis_report import section_3d

    r.place_step, r.places = spot
    html_text = section_3d(d3.Diagnosis3D(None, 0.6, 2.0, [r], 0.0))
    assert "-1: 3.100, +0: 2.100, +1: 1.100, *+2: 0.100, +3: 1.100" in html_text
