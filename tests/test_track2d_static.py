"""Static verification of the 2D model: load sharing and the beam-on-elastic-foundation limit."""

import numpy as np
import pytest

from tz3d.solvers import rail_point_load, solve_static
from tz3d.track2d import assemble_track_2d


def static_increment(ts, x, P):
    """Linear response to a small load P on top of the gravity state (every support stays
    closed: without the gravity preload the far sleepers would lift off, as they should)."""
    g = solve_static(ts)
    st = solve_static(ts, rail_point_load(ts, [x], [P]))
    assert st.closed.all()
    return st.u - g.u, (st.force - g.force) / P


def load_shares(site, sleeper=25):
    ts = assemble_track_2d(site)
    return static_increment(ts, ts.layout.sleeper_position(sleeper), 1e3)[1]  # index = sleeper - 1


def test_static_load_sharing_kw0(site):
    """Source (Fig. 7e): 31 % below the load, 23 % on each neighbour, 11 % on the next ones."""
    f = load_shares(site.replace(ballasted={"shear_stiffness_n_per_m": 0.0, "shear_damping_ns_per_m": 0.0}))
    share = 100 * f[[24, 23, 25, 22, 26]]
    assert share[0] == pytest.approx(31, abs=3)
    assert share[1] == pytest.approx(23, abs=3) and share[2] == pytest.approx(23, abs=3)
    assert share[3] == pytest.approx(11, abs=3) and share[4] == pytest.approx(11, abs=3)
    assert f.sum() == pytest.approx(1.0, rel=1e-5)  # the whole load reaches the ballast


def test_shear_coupling_concentrates_load(site):
    f0 = load_shares(site.replace(ballasted={"shear_stiffness_n_per_m": 0.0}))
    f1 = load_shares(site)  # k_w = 120 MN/m
    assert f1[24] > f0[24] + 0.02


def test_beam_on_elastic_foundation_limit(site):
    """Closely spaced identical supports -> Winkler beam: w0 = P beta / (2 k)."""
    s = site.replace(
        layout={"sleeper_spacing_m": 0.3, "slab_length_m": 0.0, "ballasted_length_m": 60.0},
        ballasted={"rail_pad_stiffness_n_per_m": 10e6, "ballast_stiffness_n_per_m": 1e12,
                   "subgrade_stiffness_n_per_m": 1e12, "shear_stiffness_n_per_m": 0.0},
    )
    ts = assemble_track_2d(s)
    x = ts.layout.sleeper_position(100)
    P = 1e3
    du, _ = static_increment(ts, x, P)
    w = (ts.rail.shape_matrix([x], ts.n_dof) @ du)[0]
    k = 10e6 / 0.3
    beta = (k / (4 * s.rail.bending_stiffness_n_m2)) ** 0.25
    w0 = P * beta / (2 * k)
    assert w == pytest.approx(w0, rel=0.02)
    # and the shape 1 m away: w0 exp(-beta x) (cos beta x + sin beta x)
    x1 = x + 1.0
    w1 = (ts.rail.shape_matrix([x1], ts.n_dof) @ du)[0]
    eta = np.exp(-beta) * (np.cos(beta) + np.sin(beta))
    assert w1 == pytest.approx(w0 * eta, rel=0.03)


def test_gravity_state_and_void_opens(site):
    from tz3d.params import Effect

    ts = assemble_track_2d(site)
    st = solve_static(ts)
    assert st.closed.all()
    per_sleeper = (site.ballasted.sleeper_mass_kg + site.rail.mass_per_length_kg_per_m * 0.6) * 9.81
    assert np.median(st.force) == pytest.approx(per_sleeper, rel=0.02)
    voided = site.with_effects(Effect("voided_sleepers", {"sleepers": (10,), "gaps_m": (0.002,)}))
    st2 = solve_static(assemble_track_2d(voided))
    assert not st2.closed[9] and st2.force[9] == 0.0
    assert st2.closed[[8, 10]].all() and st2.force[8] > st.force[8]
