"""Energy balance of a contact-switching pass-by (issue 34, item 2): the work of gravity and of
the drive that moves the wheels over the deflected rail equals the change of kinetic and
strain energy (track, vehicle, Hertz contact, closed sleeper-ballast elements) plus what the
dampers dissipate. The sums are the trapezoidal rule's, which average acceleration makes exact
for a linear system, so what is left measures what the contact treatment (and a numerically
dissipative integrator) adds or loses."""

import numpy as np
import pytest
import scipy.sparse as sp

import tz3d.solvers.newmark as nm
from tz3d.params import Effect, default_site
from tz3d.simulate import assemble, passby_span
from tz3d.vehicle import Irregularity, build_vehicle


def energy_balance(system, vehicle, x0: float, x1: float, dt: float, rho_inf: float = 1.0) -> dict:
    """Step the interpreted loop (Stepper) and sum the energy terms step by step (J)."""
    st = nm.Stepper(system, vehicle, Irregularity(), nm.time_integration(dt, 0.25, 0.5, rho_inf), {},
                    system.step_backend, False, x0, x1)
    uni = system.unilateral
    B = uni.selector(system.n_dof)
    k, c, gap = uni.stiffness, uni.damping, uni.gap
    K0 = (system.K - B @ sp.diags(k) @ B.T).tocsr()  # K holds every unilateral element as closed
    C0 = (system.C - B @ sp.diags(c) @ B.T).tocsr()
    M = system.M.tocsr()

    def state(step: int) -> dict:
        closed = np.ones(uni.size, dtype=bool)
        closed[st.active] = False
        return {"u": st.u.copy(), "v": st.v.copy(), "q": st.q.copy(), "qd": st.qd.copy(), "F": st.F.copy(),
                "d": B.T @ st.u, "dv": B.T @ st.v, "closed": closed,
                "N": system.rail.shape_matrix(st.wx[step], system.n_dof)}

    def energy(s: dict) -> float:
        hertz = 0.4 * vehicle.hertz_constant * np.maximum(s["F"] / vehicle.hertz_constant, 0) ** (5 / 3)
        return (0.5 * s["v"] @ (M @ s["v"]) + 0.5 * s["u"] @ (K0 @ s["u"])
                + np.sum(0.5 * k * (s["d"] - gap) ** 2 * s["closed"])
                + 0.5 * s["qd"] @ vehicle.M @ s["qd"] + 0.5 * s["q"] @ vehicle.K @ s["q"] + np.sum(hertz))

    first = prev = state(0)
    gravity = drive = dissipated = 0.0
    for step in range(1, st.n_steps + 1):
        st.step(step)
        s = state(step)
        du, dq = s["u"] - prev["u"], s["q"] - prev["q"]
        gravity += system.f_gravity @ du + vehicle.f_static @ dq
        # the wheels moving over the deflected rail change the contact's penetration at a frozen rail
        drive -= 0.5 * (s["F"] + prev["F"]) @ ((s["N"] - prev["N"]) @ (0.5 * (s["u"] + prev["u"])))
        dissipated += du @ (C0 @ (0.5 * (s["v"] + prev["v"]))) + dq @ vehicle.C @ (0.5 * (s["qd"] + prev["qd"]))
        dissipated += np.sum(c * (s["d"] - prev["d"]) * 0.5 * (s["dv"] * s["closed"] + prev["dv"] * prev["closed"]))
        prev = s
    stored = energy(prev) - energy(first)
    return {"input": gravity + drive, "stored": stored, "dissipated": dissipated,
            "residual": gravity + drive - stored - dissipated, "switches": int(st.switches.sum())}


@pytest.fixture(scope="module")
def balances():
    """Two voided sleepers (11, 12 at x 6.3, 6.9 m), the pass-by ending once the last wheel is
    a metre past them; Newmark and generalised-alpha (rho_inf 0.8)."""
    site = default_site().with_effects(Effect("voided_sleepers", {"sleepers": (11, 12), "gaps_m": (0.002, 0.002)}))
    x0, _ = passby_span(site)
    v = site.vehicle
    x1 = 6.9 - 1.0 - (2 * v.wheelbase_m + v.bogie_gap_m)
    system, vehicle = assemble(site, "2d"), build_vehicle(site)
    return {rho: energy_balance(system, vehicle, x0, x1, dt=1e-3, rho_inf=rho) for rho in (1.0, 0.8)}


def test_input_work_is_stored_or_dissipated_within_one_percent(balances):
    """The voided sleepers open and close under every wheel (125 switches). Measured at 1 ms:
    input 200.62 J, stored 86.59 J, dissipated 114.02 J, left over 0.0080 J (4e-5 of the input,
    7e-5 of the dissipation; at 0.5 ms 0.0061 J, over the whole pass-by 0.012 J of 2 512.6 J).
    What an element held at its gap absorbs (Stepper.sweep: a plastic impact) is in it."""
    r = balances[1.0]
    assert r["switches"] > 50
    assert abs(r["residual"]) < 0.01 * abs(r["input"])
    assert abs(r["residual"]) < 1e-3 * r["dissipated"]


def test_generalised_alpha_loses_a_little_more_and_never_gains(balances):
    """rho_inf = 0.8 dissipates the stiff modes numerically: the energy left over grows (measured
    0.0080 -> 0.0131 J at 1 ms) and stays far below the dampers' share."""
    newmark, alpha = balances[1.0], balances[0.8]
    assert alpha["residual"] > newmark["residual"] > 0
    assert alpha["residual"] < 1e-3 * alpha["dissipated"]


@pytest.mark.slow
def test_the_soft_slab_3d_passby_balances_at_the_3d_default(tmp_path):
    """The 3D soft-slab pass-by of tests/test_divergence.py (0.6 m mesh), stepped at the 3D
    default rho_inf = 0.5: the slab's contact elements switch all along, and what is left over
    is a small loss (generalised-alpha's numerical dissipation), never a gain. Measured
    2026-12-24 over 1 100 steps: input 1 116 J, stored 1 083 J, dissipated 32.1 J, left over
    0.22 J (2e-4 of the input). At rho_inf = 1 the same sums show where the divergence comes
    from: the energy the contact switching makes (the trapezoidal work against the change of
    the elements' stored energy) was 0.57 J by step 350, 53.7 J by step 400 and 11 670 J by
    step 450, equal to the balance's deficit each time (docs/solvers.md)."""
    from tests.test_divergence import SOFT_SLAB
    from tz3d.params import load_site

    cfg = tmp_path / "site.toml"
    cfg.write_text(SOFT_SLAB.format(rho=""))
    site = load_site(cfg)
    system, vehicle = assemble(site, "3d"), build_vehicle(site)
    x0, x1 = passby_span(site)
    r = energy_balance(system, vehicle, x0, x1, dt=system.time_step_s, rho_inf=system.spectral_radius_infinity)
    assert system.spectral_radius_infinity == 0.5
    assert r["switches"] > 1000
    assert 0 < r["residual"] < 0.01 * abs(r["input"])
