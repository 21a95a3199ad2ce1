import numpy as np
import pytest

from tz3d.results import QUANTITIES
from tz3d.simulate import simulate_passby

from .conftest import uniform_ballasted_site


def test_time_step_convergence(site):
    """Halving the time step changes the peak sleeper-ballast force by less than 1 %."""
    dt = site.analysis.time_step_s
    coarse = simulate_passby(site, dt=2 * dt)
    fine = simulate_passby(site, dt=dt)
    for s in (5, 11, 25):
        a = coarse.sleeper_ballast_force.sel(sleeper=s).max()
        b = fine.sleeper_ballast_force.sel(sleeper=s).max()
        assert abs(float(a / b) - 1) < 0.01
    assert abs(float(coarse.wheel_rail_force.max() / fine.wheel_rail_force.max()) - 1) < 0.01


def test_schema_outputs_at_sensor_sleepers(passby):
    for name in ("sleeper_displacement", "sleeper_ballast_force", "rail_displacement",
                 "rail_bending_moment", "sleeper_acceleration", "rail_displacement_midspan",
                 "rail_bending_moment_midspan"):
        var = passby[name]
        assert var.dims == ("time", "sleeper")
        assert var.attrs["units"] == QUANTITIES[name][0]
        for s in (5, 11):
            assert np.isfinite(var.sel(sleeper=s).values).all()
    assert passby.wheel_rail_force.dims == ("time", "wheel")
    assert np.isnan(passby.sleeper_ballast_force.sel(sleeper=-5)).all()
    for key in ("model", "parameter_digest", "wall_time_s", "dofs", "steps", "tz3d_version"):
        assert key in passby.attrs
    # signs: sleeper moves down and ballast is compressed under the wheels; sagging under a wheel
    assert passby.sleeper_displacement.sel(sleeper=11).max() > 1e-3
    assert passby.sleeper_ballast_force.sel(sleeper=11).max() > 30e3
    assert passby.rail_bending_moment.sel(sleeper=11).max() > 10e3


def test_static_wheel_load_recovered_on_uniform_track():
    s = uniform_ballasted_site()
    ds = simulate_passby(s)
    P = s.wheel_load_n
    mean = ds.wheel_rail_force.isel(time=slice(len(ds.time) // 10, None)).mean("time")
    np.testing.assert_allclose(mean.values, P, rtol=0.01)
    # total vertical equilibrium at rest: the initial state carries the vehicle exactly
    np.testing.assert_allclose(ds.wheel_rail_force.isel(time=0).values, P, rtol=1e-6)


def test_void_carries_no_force_and_no_tension(site):
    from tz3d.params import Effect

    voided = site.with_effects(Effect("voided_sleepers", {"sleepers": (11,), "gaps_m": (0.0015,)}))
    ds = simulate_passby(voided)
    f = ds.sleeper_ballast_force.sel(sleeper=11).values
    d = ds.sleeper_displacement.sel(sleeper=11).values
    assert (f >= 0).all()
    assert f[0] == 0.0  # hanging at rest
    assert f.max() > 10e3  # closes under the wheels
    base = simulate_passby(site)
    assert d.max() > base.sleeper_displacement.sel(sleeper=11).max() + 0.5e-3
    # load goes to the neighbours
    assert ds.sleeper_ballast_force.sel(sleeper=10).max() > base.sleeper_ballast_force.sel(sleeper=10).max()


@pytest.mark.parametrize("kind, params", [
    ("rail_irregularity", {"center_x_m": 12.0, "length_m": 1.2, "depth_m": 0.002}),
    ("wheel_out_of_roundness", {"wheel": 2, "wavelength_m": 0.5, "amplitude_m": 0.0002, "phase_rad": 0.0}),
])
def test_irregularities_raise_dynamic_force(site, kind, params):
    from tz3d.params import Effect

    base = simulate_passby(site)
    ds = simulate_passby(site.with_effects(Effect(kind, params)))
    assert ds.wheel_rail_force.max() > base.wheel_rail_force.max() + 5e3


def test_linearised_contact_law_option(site):
    """vehicle.contact_law = 'linear' (k_H = 1.07e3 kN/mm, the 3D source's) against Hertz."""
    hertz = simulate_passby(site, dt=1e-3)
    linear = simulate_passby(site.replace(vehicle={"contact_law": "linear"}), dt=1e-3)
    assert linear.wheel_rail_force.isel(time=0).values == pytest.approx(np.full(4, site.wheel_load_n), rel=1e-6)
    for q in ("wheel_rail_force", "sleeper_ballast_force"):
        a, b = float(hertz[q].max()), float(linear[q].max())
        assert b == pytest.approx(a, rel=0.05)


@pytest.mark.parametrize("changes, effects", [
    ({}, (("voided_sleepers", {"sleepers": (5, 6), "gaps_m": (0.0015, 0.0004)}),
          ("rail_irregularity", {"center_x_m": 8.0, "length_m": 0.8, "depth_m": 0.002}))),
    ({"vehicle": {"contact_law": "linear"}},
     (("wheel_out_of_roundness", {"wheel": 3, "wavelength_m": 0.4, "amplitude_m": 0.0004, "phase_rad": 1.0}),)),
])
def test_compiled_steps_match_the_interpreted_loop(site, changes, effects):
    """The 2D pass-by's compiled step loop (newmark_kernel) gives the interpreted loop's
    histories: voids opening and closing, a rail dip, a wheel flat-free out-of-roundness, both
    contact laws. The same Newton iteration count says the same contact states were taken."""
    import scipy.sparse as sp

    from tz3d.params import Effect
    from tz3d.simulate import assemble, build_irregularity, build_vehicle
    from tz3d.solvers.newmark import simulate_passby_system

    s = (site.replace(**changes) if changes else site).with_effects(*[Effect(k, p) for k, p in effects])
    system = assemble(s, "2d")
    obs = sp.random(6, system.n_dof, density=0.05, random_state=1, format="csr")
    runs = {loop: simulate_passby_system(system, build_vehicle(s), build_irregularity(s), x_lead_start=16.0,
                                         x_lead_end=-2.0, dt=1e-3, observe=obs, observe_acc=obs, loop=loop)
            for loop in ("python", "compiled")}
    a, b = runs["python"], runs["compiled"]
    assert a.newton_iterations == b.newton_iterations
    assert (a.unilateral_d <= system.unilateral.gap).any()  # elements open: the contact-state sweeps are exercised
    for f in ("observed", "accel_observed", "unilateral_d", "unilateral_v", "wheel_rail_force", "vehicle"):
        x, y = getattr(a, f), getattr(b, f)
        assert np.abs(x - y).max() <= 1e-9 * np.abs(x).max(), f
    with pytest.raises(ValueError, match="loop"):
        simulate_passby_system(system, build_vehicle(s), build_irregularity(s), x_lead_start=16.0, x_lead_end=15.0,
                               dt=1e-3, loop="numba")
