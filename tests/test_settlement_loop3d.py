"""The iterative 3D settlement loop (the source's Fig. 4) on a small mesh: the strain law under
changing stresses, the cycle count's shakedown, voids, monotone growth, kill-and-resume."""

import numpy as np
import pytest

pytest.importorskip("skfem")

from tz3d.params import Effect, SiteError, default_site  # noqa: E402
from tz3d.params.solid import SOURCE_3D  # noqa: E402
from tz3d.settlement.loop3d import settle_3d_loop, step_length, strain_step  # noqa: E402
from tz3d.settlement.stress_based import permanent_strain  # noqa: E402

TINY = dict(layout={"ballasted_length_m": 6.0, "slab_length_m": 1.8}, analysis={"lead_in_m": 0.5, "lead_out_m": 0.5},
            solid3d={"lateral_extent_m": 3.0, "soil_1_thickness_m": 1.0, "soil_2_thickness_m": 1.0,
                     **SOURCE_3D["solid3d"]}, materials3d=SOURCE_3D["materials3d"],
            vehicle={"speed_m_per_s": 30.0}, settlement3d={"max_increment_m": 1.5e-3})
VOID = 3  # the sleeper with a prescribed void


def test_strain_law_continues_eq14_and_never_decreases():
    law = dict(m=2.057, s=1.726e3, eps1p0=0.004, b=0.2, a=0.65)
    p, q, p0, q0 = np.array([20e3]), np.array([30e3]), np.array([10e3]), np.array([8e3])
    E = permanent_strain(p, q, p0, q0, cycles=[np.inf], **law)[0][0]
    eps = np.zeros(1)
    for dn in (0.7, 2.0, 5.0):  # three steps at constant stresses = Eq. 14 at their sum
        eps = strain_step(eps, E, 0.2, dn)
    assert eps[0] == pytest.approx(permanent_strain(p, q, p0, q0, cycles=[7.7], **law)[0][0, 0], rel=1e-12)
    # lower stresses later (a void opened above the element): the strain stays, it does not fall back
    assert strain_step(eps, 0.5 * E, 0.2, 3.0)[0] == eps[0]
    # the step length puts the largest sleeper increment at the cap
    W = np.array([[1.0]])
    dn = step_length(np.zeros(1), E, np.array([0.2]), W, 0.5 * E[0], 100.0)
    assert strain_step(np.zeros(1), E, 0.2, dn)[0] == pytest.approx(0.5 * E[0], rel=1e-9)
    assert step_length(np.zeros(1), E, np.array([0.2]), W, 2 * E[0], 100.0) == 100.0  # never reaches the cap


def test_default_cycle_count_settles_fast_to_1_mgt_then_shakes_down():
    """Eq. 14's growth at the default site, N counting vehicle passages (4 axles each) in
    thousands: the trend the source measured, most of it by about 1 MGT and little after 2 MGT;
    single passages would saturate within 0.003 MGT. A site file with the retired cycles_scale
    is told what replaced it."""
    site = default_site()
    p3 = site.settlement3d
    assert site.vehicle_passages_per_mgt == pytest.approx(1e9 / 31500 / 4)
    per_mgt = site.vehicle_passages_per_mgt / p3.passage_unit

    def growth(mgt, unit=1.0):
        return 1 - np.exp(-p3.ballast_b * per_mgt * mgt / unit)

    assert 0.75 <= growth(1.0) / growth(12.0) <= 0.85 and growth(2.0) / growth(12.0) >= 0.95
    assert growth(0.003, 1e-3) > 0.99  # in single passages
    with pytest.raises(SiteError, match="cycles_scale.*passage_unit = 1250"):
        site.replace(settlement3d={"cycles_scale": 5000.0})


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    import os

    from tz3d.simulate import assemble

    os.environ["TZ3D_MESH_CACHE"] = str(tmp_path_factory.mktemp("meshes"))
    site = default_site().replace(**TINY).with_effects(Effect("voided_sleepers", {"sleepers": (VOID,),
                                                                                  "gaps_m": (0.5e-3,)}))
    return site, assemble(site.replace(solid3d={"mesh_size_m": 0.6}), "3d")


@pytest.fixture(scope="module")
def reference(tiny, tmp_path_factory):
    site, system = tiny
    return settle_3d_loop(site, 0.4, tmp_path_factory.mktemp("ref"), system=system, dt=8e-3, log=lambda m: None)


def test_loop_settles_monotonically_and_the_void_grows(reference):
    ds = reference
    s = ds.settlement.values
    assert ds.sizes["traffic_mgt"] >= 3  # at least two steps, each capped
    assert np.all(np.diff(s, axis=0) >= 0) and float(s[-1].max()) > 1e-3
    assert float(np.max(np.diff(s, axis=0))) <= 1.5e-3 * (1 + 1e-6)
    gap = ds.contact_gap.sel(sleeper=VOID).values
    assert gap[0] == pytest.approx(0.5e-3) and np.all(np.diff(gap) > 0)  # the void's gap grows with the settlement
    assert float(ds.layer_share.sum()) == pytest.approx(1.0)
    assert np.all(np.isfinite(ds.peak_sleeper_ballast_force.values[:-1]))


def test_settlement_applied_under_a_voided_sleeper_opens_its_gap_and_lowers_its_force(tiny):
    from tz3d.settlement.loop3d import settled_system
    from tz3d.simulate import simulate_passby

    site, system = tiny
    gap0 = system.unilateral.gap
    s = np.zeros(site.n_sleepers)
    s[VOID - 1] = 0.5e-3
    settled = settled_system(system, gap0, s)
    mine = system.unilateral.sleeper == VOID
    np.testing.assert_allclose(settled.unilateral.gap[mine], gap0[mine] + 0.5e-3)
    assert np.array_equal(settled.unilateral.gap[~mine], gap0[~mine])

    def peak(sys_):
        return float(simulate_passby(site, "3d", system=sys_, dt=8e-3).sleeper_ballast_force.sel(sleeper=VOID).max())

    assert peak(settled) < 0.8 * peak(system)


def test_interrupted_loop_resumes_to_the_same_result(tiny, reference, tmp_path):
    site, system = tiny
    calls = {"n": 0}

    def stop_in_the_second_passby(k, n):
        calls["n"] += 1
        if calls["n"] > 1 and k >= n // 2 and calls.get("passby", 0):
            raise KeyboardInterrupt
        if k == n:
            calls["passby"] = 1

    with pytest.raises(KeyboardInterrupt):
        settle_3d_loop(site, 0.4, tmp_path, system=system, dt=8e-3, log=lambda m: None,
                       progress=stop_in_the_second_passby)
    assert (tmp_path / "checkpoint3d.npz").exists() and not (tmp_path / "result.nc").exists()
    resumed = settle_3d_loop(site, 0.4, tmp_path, system=system, dt=8e-3, log=lambda m: None)
    assert resumed.attrs["passbys_this_run"] == reference.attrs["passbys_this_run"] - 1
    np.testing.assert_allclose(resumed.settlement.values, reference.settlement.values, rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(resumed.traffic_mgt.values, reference.traffic_mgt.values, rtol=1e-12)
    # another configuration in the same folder is refused, naming it
    from tz3d.params import SiteError

    with pytest.raises(SiteError, match="another configuration"):
        settle_3d_loop(site.replace(settlement3d={"max_increment_m": 1e-3}), 0.4, tmp_path, system=system, dt=8e-3,
                       log=lambda m: None)


# slow (16 min): the 12 MGT loop at the default site and mesh (issue 15, item 2; issue 34, item 3); make test-slow
@pytest.fixture(scope="module")
def default_loops(tmp_path_factory):
    from tz3d.settlement import accumulate_settlement

    site = default_site()
    return settle_3d_loop(site, 12.0, tmp_path_factory.mktemp("loop3d"), log=lambda m: None), \
        accumulate_settlement(site, 12.0)


@pytest.mark.slow
def test_default_site_3d_loop_shakes_down(default_loops):
    """At sleepers 5 and 11 the 3D loop reaches half its 12 MGT settlement by 2 MGT. The 3D / 2D
    ratio is printed, not asserted: the 3D law's constants are Table 5's, not tuned to the 2D
    model (2026-12-24, nonlocal stresses: 3.13 / 2.88 mm against 5.56 / 5.29 mm at 12 MGT)."""
    ds3, ds2 = default_loops
    assert ds3.attrs["steps"] >= 3
    for s in (5, 11):
        a3 = ds3.settlement.sel(sleeper=s).interp(traffic_mgt=[2.0, 8.0, 12.0]).values
        a2 = ds2.settlement.sel(sleeper=s).interp(traffic_mgt=[8.0, 12.0]).values
        print(f"sleeper {s}: 3D {a3 * 1e3} mm, 2D {a2 * 1e3} mm at 8 / 12 MGT")
        assert a3[0] >= 0.5 * a3[2]
    assert float(ds3.layer_share.sum()) == pytest.approx(1.0)


@pytest.mark.slow
def test_default_site_3d_loop_rests_little_on_the_floor(default_loops):
    """Less than 20 % of the settlement from elements at the Eq. 14 floor (issue 34, item 3):
    9.8 % on 2026-12-24 with the nonlocal stresses (settlement3d.nonlocal_length_m = 0.25 m),
    50.7 % before, with each element's own (docs/assumptions.md)."""
    from tz3d.reports.runs import settlement_summary

    assert settlement_summary(default_loops[0])["share_from_capped_elements"] < 0.2
