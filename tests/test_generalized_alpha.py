"""Generalised-alpha time integration (Chung and Hulbert 1993; issue 34, item 2): its constants,
its spectral radius at infinity and its accuracy on a slow mode, on one degree of freedom
stepped with the constants the pass-by's Stepper uses; and the pass-by itself: both loops
agree, rho_inf = 1 is Newmark to the bit, rho_inf < 1 changes the 2D pass-by little."""

import math

import numpy as np
import pytest

import tz3d.solvers.newmark as nm
from tz3d.params import Effect, default_site
from tz3d.simulate import assemble, passby_span
from tz3d.vehicle import Irregularity, build_vehicle


def sdof_steps(nc: nm.NewmarkConstants, omega: float, steps: int) -> np.ndarray:
    """(u, v) of m u'' + k u = 0 (m = 1, k = omega^2, u0 = 1) stepped as Stepper steps: the effective
    stiffness and the predictor with NewmarkConstants.am, the kinematics with .a, the history
    load g = kappa m a - rho_f g."""
    a0, a1, a2, a3, a4, a5 = nc.a
    m0, _, m2, m3, _, _ = nc.am
    kappa, rho_f = nc.history or (0.0, 0.0)
    k = omega**2
    u, v, acc, g = 1.0, 0.0, -k, 0.0
    g = (nc.alpha_f * (-k * u) - nc.alpha_m * acc) / (1 - nc.alpha_f)  # g_0 from the equation at rest
    out = [(u, v)]
    for _ in range(steps):
        u_new = (g + m0 * u + m2 * v + m3 * acc) / (k + m0)
        acc_new = a0 * (u_new - u) - a2 * v - a3 * acc
        v = v + nc.dt * ((1 - nc.gamma) * acc + nc.gamma * acc_new)
        u, acc = u_new, acc_new
        g = kappa * acc - rho_f * g
        out.append((u, v))
    return np.asarray(out)


def test_the_constants():
    assert nm.NewmarkConstants.generalized_alpha(1e-3, 1.0) == nm.NewmarkConstants(1e-3)
    nc = nm.NewmarkConstants.generalized_alpha(1e-3, 0.8)
    assert (nc.alpha_m, nc.alpha_f) == pytest.approx((0.6 / 1.8, 0.8 / 1.8))
    assert nc.gamma == pytest.approx(0.5 - nc.alpha_m + nc.alpha_f)
    assert nc.beta == pytest.approx(0.25 * (1 - nc.alpha_m + nc.alpha_f) ** 2)
    assert nm.NewmarkConstants(1e-3).history is None
    with pytest.raises(ValueError, match="spectral radius at infinity lies in"):
        nm.NewmarkConstants.generalized_alpha(1e-3, 1.2)
    with pytest.raises(ValueError, match="leave analysis.newmark_beta"):
        nm.time_integration(1e-3, 0.3, 0.5, 0.8)


@pytest.mark.parametrize("rho_inf", [0.0, 0.5, 0.8, 0.9])
def test_a_mode_far_above_the_step_decays_by_rho_inf_per_step(rho_inf):
    """At omega dt -> infinity the three eigenvalues of the step are all -rho_inf (a Jordan
    block: u_n ~ n^2 rho_inf^n), so the decay over the last 100 of 400 steps is rho_inf to
    within (4/3)^(1/50) - 1 = 0.6 %; rho_inf = 0 annihilates the mode in two steps."""
    nc = nm.NewmarkConstants.generalized_alpha(1e-3, rho_inf)
    u = sdof_steps(nc, omega=1e6 / nc.dt, steps=400)[:, 0]  # omega dt = 1e6
    if rho_inf == 0.0:
        assert np.max(np.abs(u[3:])) < 1e-5
        return
    rate = abs(u[-1] / u[-101]) ** (1 / 100)
    assert rate == pytest.approx(rho_inf, rel=0.01)


def test_a_slow_mode_keeps_its_energy():
    """The energy after ten periods: average acceleration keeps it to roundoff; generalised-alpha
    at rho_inf = 0.8 loses a little of it at 40 steps per period, and eight times less at 80
    (its damping of a slow mode is of third order in omega dt)."""
    dt, T = 1e-3, 0.04
    omega = 2 * math.pi / T

    def energy(uv):
        return 0.5 * (uv[:, 1] ** 2 + omega**2 * uv[:, 0] ** 2)
    newmark = energy(sdof_steps(nm.NewmarkConstants(dt), omega, steps=400))
    assert newmark[-1] / newmark[0] == pytest.approx(1.0, abs=1e-12)
    loss = []
    for n in (40, 80):  # steps per period
        e = energy(sdof_steps(nm.NewmarkConstants.generalized_alpha(T / n, 0.8), omega, steps=10 * n))
        loss.append(1 - e[-1] / e[0])
    assert 0 < loss[0] < 1e-3  # measured 3.3e-4
    assert 6 < loss[0] / loss[1] < 10  # halving the step: the damping of a slow mode falls by 2^3


@pytest.fixture(scope="module")
def voided():
    site = default_site().with_effects(Effect("voided_sleepers", {"sleepers": (11,), "gaps_m": (0.002,)}))
    x0, x1 = passby_span(site)
    return assemble(site, "2d"), build_vehicle(site), x0, x1


def _passby(voided, **kw):
    system, vehicle, x0, x1 = voided
    return nm.simulate_passby_system(system, vehicle, Irregularity(), x_lead_start=x0, x_lead_end=x1, dt=5e-4, **kw)


def test_both_loops_agree_with_generalised_alpha_and_it_changes_the_passby_little(voided):
    compiled = _passby(voided, rho_inf=0.8, loop="compiled")
    python = _passby(voided, rho_inf=0.8, loop="python")
    F = compiled.wheel_rail_force
    assert np.max(np.abs(F - python.wheel_rail_force)) < 1e-9 * np.max(np.abs(F))
    newmark = _passby(voided, loop="compiled")
    assert np.array_equal(newmark.wheel_rail_force, _passby(voided, rho_inf=1.0, loop="compiled").wheel_rail_force)
    # the pass-by's low-frequency response hardly changes; the wheel force's high content a little
    d, d0 = compiled.unilateral_d, newmark.unilateral_d
    assert np.max(np.abs(d - d0)) < 1e-3 * np.max(np.abs(d0))
    assert 0 < np.max(np.abs(F - newmark.wheel_rail_force)) < 0.01 * np.max(np.abs(F))
