"""3D calibration on receptances (issue 12, item 3): exact gradient, and recovery of perturbed inputs."""

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("skfem")

from tz3d.measurements.bundle import Bundle, Channel  # noqa: E402
from tz3d.params import default_site  # noqa: E402

SMALL = dict(layout={"ballasted_length_m": 6.0, "slab_length_m": 2.4}, analysis={"lead_in_m": 0.5, "lead_out_m": 0.5},
             solid3d={"lateral_extent_m": 3.0, "soil_1_thickness_m": 1.0, "soil_2_thickness_m": 1.0})
FIT = ("materials3d.ballast_youngs_modulus_pa", "ballasted.rail_pad_stiffness_n_per_m",
       "slab.rail_pad_stiffness_n_per_m")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    import os

    os.environ["TZ3D_MESH_CACHE"] = str(tmp_path_factory.mktemp("meshes"))
    return default_site().replace(**SMALL)


def _truth(site):
    return {"materials3d": {"ballast_youngs_modulus_pa": 0.7 * 50e6},
            "ballasted": {"rail_pad_stiffness_n_per_m": 1.3 * site.ballasted.rail_pad_stiffness_n_per_m},
            "slab": {"rail_pad_stiffness_n_per_m": 0.7 * site.slab.rail_pad_stiffness_n_per_m}}


@pytest.fixture(scope="module")
def bundle(small):
    """The fitted frequencies only (30 log-spaced over 20-500 Hz): the data cost 60 solves."""
    return _bundle(small.replace(**_truth(small)), np.geomspace(20, 500, 30))


def _bundle(site, freqs):
    """Point and cross receptances on both sides, from the 3D model of ``site`` (mesh 0.6 m)."""
    from tz3d.simulate import assemble, compute_receptance

    system = assemble(site.replace(solid3d={"mesh_size_m": 0.6}), "3d")
    channels = []
    for side, s in (("ballasted", 5), ("slab", -2)):
        ds = compute_receptance(site, s, "3d", system=system, freqs=freqs, method="direct")
        exc = {"sleeper": s, "at": "midspan"}
        for resp, name, where in (("point", "point", exc), ("cross_railseat", "cross", {"sleeper": s, "at": "railseat"})):
            channels.append(Channel(f"rec-{side}-{name}", "receptance", Path(f"{side}-{name}.csv"), freqs,
                                    ds.receptance_magnitude.sel(response=resp).values, excitation=exc, response=where,
                                    valid_hz=(20.0, 500.0)))
    return Bundle(Path("in-memory"), {}, None, tuple(channels))


def test_receptance_error_gradient_matches_finite_differences(small, bundle):
    from tz3d.compare.calibrate3d import Calibration3D, parameters_for, receptance_data
    from tz3d.fe3d import assemble_track_3d, transition_mesh
    from tz3d.solvers import solve_static

    # linear (pad damping, slab support, block pads) and nonlinear (the ballast modulus also sets the
    # contact penalty in series with the pads and the Lysmer dashpots; the pads) dependences
    names = ("materials3d.ballast_youngs_modulus_pa", "ballasted.rail_pad_damping_ns_per_m",
             "solid3d.under_sleeper_pad_stiffness_n_per_m", "solid3d.slab_support_modulus_factor",
             "materials3d.block_pad_youngs_modulus_pa")
    params = parameters_for(bundle, names)
    # double-precision factors: the central differences below (step 1e-5) need residuals to 1e-10,
    # and mixed precision refines them to 1e-6 only (its own test follows)
    small = small.replace(solid3d={"mesh_size_m": 0.6, "factor_precision": "double"})
    tmesh = transition_mesh(small)
    state = solve_static(assemble_track_3d(small, tmesh=tmesh))
    cal = Calibration3D(small, bundle, params, tmesh, receptance_data(small, bundle, 4), state)
    x = np.array([math.log(p.value(small)) for p in params])
    J = cal.jacobian(x)
    h = 1e-5
    for k in range(len(params)):
        e = np.zeros_like(x)
        e[k] = h
        phi = [float(r @ r) for r in (cal.residual(x + e), cal.residual(x - e))]
        fd = (phi[0] - phi[1]) / (2 * h)
        r = cal.residual(x)
        exact = 2 * float(r @ J[:, k])
        assert exact == pytest.approx(fd, rel=1e-4, abs=1e-9 * abs(float(r @ r))), params[k].name


def test_mixed_precision_residual_and_jacobian_are_double_precisions(small, bundle):
    """solid3d.factor_precision = mixed (single-precision factors, solves refined in double)
    against double: the receptance residual and its Jacobian agree to a few 1e-6 of their
    largest entries, and the mixed solves were refined (not fallen back to double)."""
    from tz3d.compare.calibrate3d import Calibration3D, parameters_for, receptance_data
    from tz3d.fe3d import assemble_track_3d, transition_mesh
    from tz3d.solvers import linear, solve_static

    params = parameters_for(bundle, FIT)
    out = {}
    made = []
    original = linear.MixedPrecisionFactor.__init__

    def spy(self, *a, **k):
        original(self, *a, **k)
        made.append(self)

    for precision in ("double", "mixed"):
        site = small.replace(solid3d={"mesh_size_m": 0.6, "factor_precision": precision})
        tmesh = transition_mesh(site)
        state = solve_static(assemble_track_3d(site, tmesh=tmesh))
        cal = Calibration3D(site, bundle, params, tmesh, receptance_data(site, bundle, 6), state)
        x = np.array([math.log(p.value(site)) for p in params])
        linear.MixedPrecisionFactor.__init__ = spy
        try:
            out[precision] = (cal.residual(x), cal.jacobian(x))
        finally:
            linear.MixedPrecisionFactor.__init__ = original
    (r_d, J_d), (r_m, J_m) = out["double"], out["mixed"]
    assert np.abs(r_m - r_d).max() <= 1e-5 * np.abs(r_d).max()
    assert np.abs(J_m - J_d).max() <= 1e-4 * np.abs(J_d).max()
    assert made and sum(f.refinements for f in made) > 0 and sum(f.fallbacks for f in made) == 0
    assert np.abs(r_m - r_d).max() > 0  # the mixed path did run: not double's numbers


def test_calibration_recovers_three_perturbed_inputs(small, bundle):
    """Three inputs perturbed by -30 / +30 / -30 % from the nominal start come back within 5 %
    (a test of the optimiser and its gradient: the data are this model's own, by design; with
    12 frequencies instead of 30 the fit stops in a local minimum, Phi 0.22)."""
    from tz3d.compare.calibrate3d import CALIBRATION_BAND_HZ, calibrate_3d

    truth = _truth(small)
    out = calibrate_3d(small.replace(solid3d={"mesh_size_m": 0.6}), bundle, names=FIT, band=CALIBRATION_BAND_HZ)
    assert out["band_beyond_mesh"] and out["resolved_hz"] < 100  # fitted as asked, and said to go beyond the mesh
    print({k: (v, out["parameters_before"][k]) for k, v in out["parameters"].items()}, out["iterations"],
          out["objective_before"], out["objective_after"])
    for name in FIT:
        section, key = name.split(".")
        assert out["parameters"][name] == pytest.approx(truth[section][key], rel=0.05), name
    assert out["objective_after"] < 1e-3 * out["objective_before"]
    for name in FIT:  # the intervals hold the fit, and on this model's own data every input is pinned
        lo, hi = out["intervals"][name]
        assert lo <= out["parameters"][name] <= hi
    assert out["not_pinned"] == [], out["intervals"]


def test_a_parameter_the_data_cannot_see_is_flagged_and_an_inverted_layer_order_reported():
    """fitted_intervals: a parameter whose column is zero (the receptances do not depend on it)
    is not pinned, one well determined is; layer_order reports a deeper layer fitted softer, and
    whether its interval says the data demand it."""
    from tz3d.compare.calibrate3d import Parameter, ReceptanceData, fitted_intervals, layer_order

    rng = np.random.default_rng(3)
    data = ReceptanceData(["a", "b", "c"], [], [], [], np.arange(20.0), [np.arange(10), np.arange(5), np.arange(5)],
                          [], [])
    r = 0.01 * rng.standard_normal(20)
    jac = np.zeros((20, 2))
    jac[:, 0] = 1.0 + rng.standard_normal(20)  # every channel sees parameter 0
    params = [Parameter("materials3d", "soil_1_youngs_modulus_pa", 20e6, 2000e6),
              Parameter("materials3d", "soil_2_youngs_modulus_pa", 30e6, 3000e6)]
    x = np.log([300e6, 200e6])
    lo, hi = np.log([20e6, 30e6]), np.log([2000e6, 3000e6])
    intervals, loose = fitted_intervals(jac, r, data, params, x, lo, hi)
    assert loose == ["materials3d.soil_2_youngs_modulus_pa"]
    assert intervals["materials3d.soil_2_youngs_modulus_pa"] == pytest.approx([30e6, 3000e6])
    assert intervals["materials3d.soil_1_youngs_modulus_pa"][0] > 150e6
    (inv,) = layer_order({p.name: float(math.exp(v)) for p, v in zip(params, x, strict=True)}, intervals)
    assert (inv["upper"], inv["lower"], inv["demanded_by_data"]) == ("soil_1", "soil_2", False)
    assert layer_order({q.name: v for q, v in zip(params, (200e6, 300e6), strict=True)}, intervals) == []


def test_the_band_stops_where_the_mesh_stops_resolving(small):
    """Issue 34, item 6: per layer c_s / (8 h), h the longest element edge under the track (and
    beside it, the far field); the band is set by the coarsest element within a wavelength of
    the ballast top. A calibration without a band fits from 20 Hz up to there, and refuses with
    the layers named when nothing is left."""
    from tz3d.compare.calibrate3d import mesh_band
    from tz3d.fe3d import transition_mesh
    from tz3d.fe3d.resolution import ELEMENTS_PER_WAVELENGTH, element_edges, resolved_band_hz, resolved_frequencies

    site = small.replace(solid3d={"mesh_size_m": 0.6})
    tmesh = transition_mesh(site)
    res = resolved_frequencies(site, tmesh)
    m = site.materials3d
    c = math.sqrt(m.ballast_youngs_modulus_pa / (2 * (1 + m.ballast_poisson_ratio)) / m.ballast_density_kg_per_m3)
    b = res["ballast"]
    assert b["shear_wave_speed_m_per_s"] == pytest.approx(c)
    assert b["resolved_hz"] == pytest.approx(c / (ELEMENTS_PER_WAVELENGTH * b["element_under_track_m"]))
    assert b["element_far_field_m"] >= b["element_under_track_m"] and b["element_under_track_m"] <= element_edges(tmesh).max()
    f = resolved_band_hz(site, tmesh)
    assert f <= b["resolved_hz"] + 1e-9  # the ballast lies within a wavelength of its own top
    assert f == pytest.approx(min(v["resolved_hz"] for v in res.values()))  # this mesh: its deepest layer decides
    if f > 20.0:
        assert mesh_band(site, tmesh, None) == ((20.0, min(500.0, f)), f)
    else:
        with pytest.raises(ValueError, match="resolves .* soil|resolves .* ballast"):
            mesh_band(site, tmesh, None)
    assert mesh_band(site, tmesh, (5.0, 300.0)) == ((5.0, 300.0), f)


def test_a_finer_mesh_is_calibrated_coarse_to_fine(monkeypatch):
    """At the default mesh the fit runs on the 0.6 m mesh first, then refines from that optimum on
    the target mesh in at most FINE_ITERATIONS evaluations; the summary keeps both stages, and
    'before' stays the nominal site's."""
    from tz3d.compare import calibrate3d as C

    calls = []

    def fake(site, bundle, names, max_iterations, n_freq, progress, start=None, band=None, ftol=C.FTOL):
        mesh_size = site.solid3d.mesh_size_m
        calls.append((mesh_size, max_iterations, start, ftol))
        coarse = start is None
        return {"site": f"optimum on {mesh_size}", "mesh_size_m": mesh_size, "objective_before": 12.0 if coarse else 9.6,
                "objective_after": 9.5 if coarse else 9.3, "iterations": 12 if coarse else 3, "jacobians": 10 if coarse else 3,
                "factorisations": 300 if coarse else 90, "assemblies": 90 if coarse else 25,
                "parameters_before": {"a": 1.0} if coarse else {"a": 2.0}, "parameters": {"a": 2.0 if coarse else 2.1},
                "wall_time_s": 700.0 if coarse else 900.0,
                "curves": {"c": {"before": [1.0] if coarse else [2.0], "after": [2.0] if coarse else [2.1]}}}

    monkeypatch.setattr(C, "_calibrate_on_mesh", fake)
    out = C.calibrate_3d(default_site(), None)  # the default mesh, 0.3 m
    # the coarse stage stops sooner: its optimum only starts the target mesh's fit
    assert calls == [(C.COARSE_MESH_M, 12, None, C.COARSE_FTOL), (0.3, C.FINE_ITERATIONS, "optimum on 0.6", C.FTOL)]
    assert out["site"] == "optimum on 0.3" and out["coarse"]["mesh_size_m"] == C.COARSE_MESH_M
    assert out["objective_before"] == 12.0 and out["objective_start_on_target_mesh"] == 9.6
    assert out["objective_after"] == 9.3 and out["iterations"] == 15 and out["factorisations"] == 390
    assert out["parameters_before"] == {"a": 1.0} and out["curves"]["c"]["before"] == [1.0]
    calls.clear()
    C.calibrate_3d(default_site().replace(solid3d={"mesh_size_m": 0.6}), None)  # not finer than the coarse mesh: one stage
    assert calls == [(0.6, 12, None, C.FTOL)]


def test_the_soil_moduli_are_fitted_only_when_named(bundle):
    from tz3d.compare.calibrate3d import SOIL, parameters_for

    soil = {f"{sec}.{key}" for sec, key in SOIL}
    default = {p.name for p in parameters_for(bundle)}
    assert default and not default & soil
    named = parameters_for(bundle, (*sorted(default), *sorted(soil)))
    assert {p.name for p in named} == default | soil


def test_an_inverted_layer_order_the_data_do_not_demand_is_fitted_again_with_the_layers_tied(small, bundle,
                                                                                           monkeypatch):
    """Issue 34, item 4: the source's layer order is kept unless the data demand otherwise. A
    fit that leaves soil 2 softer than soil 1 with overlapping intervals runs again with the two
    tied (one modulus for both, set on both inputs); the first fit stays in the summary. A
    demanded inversion (intervals apart) is kept as fitted. tie_layers ties a chain of
    inversions to its top layer."""
    from tz3d.compare import calibrate3d as c3
    from tz3d.compare.calibrate3d import Parameter, site_with, tie_layers

    soil = ("materials3d.soil_1_youngs_modulus_pa", "materials3d.soil_2_youngs_modulus_pa")
    calls = []

    def fake_fit(site, bundle, params, tmesh, data, state, begin, max_iterations, progress, ftol=None, demanded=False):
        calls.append([(p.name, p.tied) for p in params])
        fitted = {n: 300e6 if len(calls) == 1 else 260e6 for p in params for n in (p.name, *p.tied)}
        if len(calls) == 1:
            fitted[soil[1]] = 200e6
        intervals = ({soil[0]: [250e6, 350e6], soil[1]: [150e6, 260e6]} if not demanded else
                     {soil[0]: [290e6, 310e6], soil[1]: [190e6, 210e6]})
        return {"site": site_with(site, params, np.log([fitted[p.name] for p in params])), "objective_before": 2.0,
                "objective_after": 1.0 if len(calls) == 1 else 1.1, "parameters_before": {}, "parameters": fitted,
                "intervals": intervals, "not_pinned": [], "layer_order_inverted": c3.layer_order(fitted, intervals),
                "iterations": 3, "jacobians": 3, "factorisations": 10, "assemblies": 4, "curves": {}}

    site = small.replace(solid3d={"mesh_size_m": 0.6})
    monkeypatch.setattr(c3, "_fit", fake_fit)
    out = c3._calibrate_on_mesh(site, bundle, soil, 4, 4, None, band=(20.0, 500.0))
    assert calls == [[(soil[0], ()), (soil[1], ())], [(soil[0], (soil[1],))]]
    assert out["layer_order_untied"]["parameters"][soil[1]] == 200e6 and out["layer_order_inverted"] == []
    assert out["parameters"][soil[0]] == out["parameters"][soil[1]] == 260e6
    assert out["site"].materials3d.soil_2_youngs_modulus_pa == out["site"].materials3d.soil_1_youngs_modulus_pa
    assert out["iterations"] == 6 and out["objective_before"] == 2.0

    calls.clear()
    monkeypatch.setattr(c3, "_fit", lambda *a: fake_fit(*a, demanded=True))
    out = c3._calibrate_on_mesh(site, bundle, soil, 4, 4, None, band=(20.0, 500.0))
    assert len(calls) == 1 and out["layer_order_inverted"][0]["demanded_by_data"] and "layer_order_untied" not in out

    names = ("ballast", "sub_ballast", "soil_1")
    params = [Parameter("materials3d", f"{m}_youngs_modulus_pa", 1e6, 1e9) for m in names]
    inv = [{"upper": "ballast", "lower": "sub_ballast"}, {"upper": "sub_ballast", "lower": "soil_1"}]
    (top,) = tie_layers(params, inv)
    assert top.name == "materials3d.ballast_youngs_modulus_pa"
    assert set(top.tied) == {"materials3d.sub_ballast_youngs_modulus_pa", "materials3d.soil_1_youngs_modulus_pa"}
