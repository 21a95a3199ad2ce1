"""The threshold law (Eqs. 7-9) and the loop's integration of it, against hand calculations."""

import numpy as np
import pytest
from scipy.integrate import quad

from tz3d.params import SiteError, default_site
from tz3d.settlement import TrackResponse, accumulate_settlement, settlement_per_passage, threshold_force


def constant_force_model(force, n_sleepers=48, n_wheels=4):
    def respond(delta):
        return TrackResponse(np.full((n_wheels, n_sleepers), force), delta.copy(), np.zeros(n_sleepers))

    return respond


def site_with(**settlement):
    return default_site().replace(settlement=settlement)


def test_closed_form_hardening_beta_1():
    """beta = 1: d Delta/dN = a (F - F_inf + B exp(-gamma Delta)) has the closed form
    exp(gamma Delta) = (1 + B/c) exp(a gamma c N) - B/c, c = F - F_inf, B = F_inf - F_th0."""
    alpha = 4e-9
    site = site_with(alpha_m_per_cycle=[alpha], beta=[1.0], max_increment_m=2e-6)
    F = 60e3
    law = site.settlement
    ds = accumulate_settlement(site, 0.5, force_model=constant_force_model(F))
    N = ds.traffic_cycles.values[-1]
    a = alpha / law.reference_force_n  # per cycle: the N_w wheels of a passage are N_w cycles
    c = F - law.threshold_final_n
    B = law.threshold_final_n - law.threshold_initial_n
    y = (1 + B / c) * np.exp(a * law.hardening_rate_per_m * c * N) - B / c
    exact = np.log(y) / law.hardening_rate_per_m
    got = ds.ballast_settlement.isel(traffic_mgt=-1).values
    np.testing.assert_allclose(got, exact, rtol=0.01)
    assert exact > 1e-3  # a real amount of settlement was integrated


def test_calibrated_law_against_quadrature():
    """beta = 2.8 (calibrated): traffic needed to reach the computed Delta, by quadrature of
    dN = dDelta / rate(Delta), equals the traffic the loop ran (within 1 %)."""
    site = site_with(max_increment_m=5e-6)
    law = site.settlement
    F = 60e3
    ds = accumulate_settlement(site, 0.3, force_model=constant_force_model(F))
    delta = float(ds.ballast_settlement.isel(traffic_mgt=-1, sleeper=0))

    def rate(d):
        return law.alpha_m_per_cycle[0] * ((F - threshold_force(d, law)) / law.reference_force_n) ** law.beta[0]

    n_needed, _ = quad(lambda d: 1.0 / rate(d), 0.0, delta)
    assert n_needed == pytest.approx(ds.traffic_cycles.values[-1], rel=0.01)


def test_shakedown_limit_and_threshold():
    """With F < F_th,inf settlement stops at Delta* = ln(B / (F_inf - F)) / gamma, where F = F_th."""
    site = site_with(alpha_m_per_cycle=[1e-8])
    law = site.settlement
    F = 60e3
    ds = accumulate_settlement(site, 12.0, force_model=constant_force_model(F))
    limit = np.log((law.threshold_final_n - law.threshold_initial_n) / (law.threshold_final_n - F)) / law.hardening_rate_per_m
    final = float(ds.ballast_settlement.isel(traffic_mgt=-1, sleeper=0))
    assert final == pytest.approx(limit, rel=0.01)
    assert final <= limit * 1.0 + law.max_increment_m
    assert float(ds.threshold_force.isel(traffic_mgt=-1, sleeper=0)) == pytest.approx(F, rel=0.01)


def test_no_settlement_below_threshold():
    ds = accumulate_settlement(default_site(), 5.0, force_model=constant_force_model(30e3))
    assert float(ds.ballast_settlement.max()) == 0.0
    # full steps of max_cycles_per_step when nothing settles
    assert ds.attrs["steps"] == int(np.ceil(5.0 * default_site().cycles_per_mgt / 1e5))


def test_polynomial_terms_add():
    law = site_with(alpha_m_per_cycle=[1e-10, 3e-12], beta=[2.0, 3.0]).settlement
    fmax = np.array([[50e3, 40e3], [45e3, 30e3]])
    got = settlement_per_passage(fmax, np.array([35e3, 35e3]), law)
    x = np.array([[15.0, 5.0], [10.0, 0.0]])
    expect = (1e-10 * x**2 + 3e-12 * x**3).sum(axis=0)
    np.testing.assert_allclose(got, expect)


def test_step_cap_is_respected():
    site = site_with(max_increment_m=0.1e-3)
    ds = accumulate_settlement(site, 0.2, force_model=constant_force_model(70e3))
    steps = np.diff(ds.ballast_settlement.values, axis=0)
    assert steps.max() <= 0.1e-3 * (1 + 1e-9)


@pytest.mark.parametrize("table, words", [
    ({"max_increment_m": 0.0}, ["settlement.max_increment_m", "(0, 0.01]"]),
    ({"threshold_initial_n": 95e3}, ["threshold_final_n", "threshold_initial_n"]),
])
def test_invalid_settlement_inputs(tmp_path, table, words):
    from tz3d.params import load_site

    lines = "\n".join(f"{k} = {v}" for k, v in table.items())
    p = tmp_path / "s.toml"
    p.write_text(f"[settlement]\n{lines}\n")
    with pytest.raises(SiteError) as err:
        load_site(p)
    for w in words:
        assert w in str(err.value)


def test_negative_traffic_is_refused():
    with pytest.raises(SiteError, match="traffic_mgt"):
        accumulate_settlement(default_site(), -1.0, force_model=constant_force_model(60e3))


def test_a_run_that_would_take_forever_stops_naming_the_rate():
    """alpha in the wrong unit with forces above the consolidated threshold: every step settles
    the cap in a sliver of a cycle; the run stops at step 100 instead of running 5000 pass-bys."""
    from tz3d.params import SiteError

    site = site_with(alpha_m_per_cycle=[1.0])
    with pytest.raises(SiteError, match="alpha_m_per_cycle = \\[1.0\\]"):
        accumulate_settlement(site, 1.0, force_model=constant_force_model(100e3))


def test_layer_shares_and_the_capped_part():
    """Two ballast elements (one capped) and one sub-ballast element under one sleeper."""
    from tz3d.params.solid import MATERIALS
    from tz3d.settlement.stress_based import layer_shares

    eps = np.array([1e-3, 3e-3, 2e-3])
    W = np.array([[0.1, 0.1, 0.2]])  # element heights x plan shares under the one sleeper
    mat = np.array([MATERIALS.index("ballast"), MATERIALS.index("ballast"), MATERIALS.index("sub_ballast")])
    layer, capped = layer_shares(eps, W, mat, np.array([False, True, False]))
    total = 1e-4 + 3e-4 + 4e-4
    assert layer[:2] == pytest.approx([4e-4 / total, 4e-4 / total]) and layer[2:].sum() == 0
    assert capped[0] == pytest.approx(0.75) and capped[1] == 0.0


def test_the_nonlocal_average_keeps_fields_and_layers_and_does_not_follow_the_mesh():
    """Eq. 14's stresses averaged over the internal length (stress_based.nonlocal_average): a
    constant stays, layers do not mix, length 0 gives the local values. A stress concentration
    like the one under a rigid sleeper's edge, 1/sqrt(distance), sampled at the edge element of
    grids of 0.15 m down to 0.019 m: the local value grows by sqrt(2) with every halving, without
    bound; the averaged one converges like sqrt(h), to the integral's value Gamma(1/4) / sqrt(pi length)."""
    from tz3d.settlement.stress_based import nonlocal_average

    x = np.arange(0.0, 6.0, 0.3) + 0.15
    c = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    vol = np.full(x.size, 0.3)
    groups = (x > 3.0).astype(int)
    out = nonlocal_average(np.where(groups == 1, 5.0, 2.0), c, vol, groups, 0.25)
    assert np.allclose(out, np.where(groups == 1, 5.0, 2.0))
    assert np.array_equal(nonlocal_average(x, c, vol, groups, 0.0)[0], x)

    def edge(h):
        xs = np.arange(h / 2, 3.0, h)
        cs = np.column_stack([xs, np.zeros_like(xs), np.zeros_like(xs)])
        raw = 1.0 / np.sqrt(xs)
        return raw[0], nonlocal_average(raw, cs, np.full(xs.size, h), np.zeros(xs.size, int), 0.25)[0, 0]

    # chunked (the memory bound of fine meshes) as in one block
    import tz3d.settlement.stress_based as sb

    rng = np.random.default_rng(1)
    cloud, vols, grp, f = rng.uniform(0, 3, (3000, 3)), rng.uniform(0.5, 1.5, 3000), rng.integers(0, 3, 3000), \
        rng.normal(size=(2, 3000))
    whole = nonlocal_average(f, cloud, vols, grp, 0.25)
    chunk, sb.NONLOCAL_CHUNK = sb.NONLOCAL_CHUNK, 333
    try:
        assert np.allclose(nonlocal_average(f, cloud, vols, grp, 0.25), whole, rtol=1e-13, atol=0)
    finally:
        sb.NONLOCAL_CHUNK = chunk

    from scipy.special import gamma

    raw, avg = np.array([edge(h) for h in (0.15, 0.075, 0.0375, 0.01875)]).T
    assert np.allclose(raw[1:] / raw[:-1], np.sqrt(2.0))
    steps = np.diff(avg)
    assert np.all(steps > 0) and np.all(steps[1:] / steps[:-1] < 0.8)  # like sqrt(h): a convergent series
    r = 2 ** -0.5
    assert avg[-1] + steps[-1] * r / (1 - r) == pytest.approx(gamma(0.25) / np.sqrt(np.pi * 0.25), rel=0.03)
