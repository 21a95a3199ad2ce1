"""The reduced-order 3D pass-by (fe3d/reduction.py, issue 35) against the full model it reduces,
on a small mesh: the basis keeps the contacts and the pads' seats exact, the static state is the
full model's, and the pass-by's quantities agree with the full pass-by's in the same run."""

import numpy as np
import pytest

pytest.importorskip("skfem")

from tz3d.fe3d import reduction  # noqa: E402
from tz3d.fe3d.reduction import CHECK_TOLERANCE, reduce_system  # noqa: E402
from tz3d.params import default_site  # noqa: E402
from tz3d.simulate import assemble, simulate_passby, train_induced  # noqa: E402
from tz3d.solvers import solve_static  # noqa: E402

# 9.6 m of ballasted track and 2.4 m of slab on the default (calibrated) trackbed, 0.3 m elements:
# 22 048 dofs, 372 contact elements
SMALL = dict(layout={"ballasted_length_m": 9.6, "slab_length_m": 2.4}, analysis={"lead_in_m": 0.5, "lead_out_m": 0.5},
             solid3d={"lateral_extent_m": 3.0, "soil_1_thickness_m": 1.0, "soil_2_thickness_m": 1.5,
                      "mesh_size_m": 0.3})
CHANNELS = ("sleeper_displacement", "sleeper_ballast_force", "rail_bending_moment", "sleeper_displacement_centre")


@pytest.fixture(scope="module")
def runs(mesh_cache):
    site = default_site().replace(**SMALL)
    full = assemble(site, "3d")
    reduced_site = site.replace(solid3d={"reduction": "constraint_modes"})
    return {"site": reduced_site, "full": full, "reference": simulate_passby(site, "3d", system=full),
            "reduced": simulate_passby(reduced_site, "3d", system=full)}


def peak_and_rms_errors(ref, red, name):
    """Per channel (those whose train-induced peak is at least a fifth of the largest): the
    relative error of the peak, and the RMS of the difference over the peak."""
    a, b = train_induced(ref, name).values, train_induced(red, name).values
    keep = np.isfinite(a).all(axis=0)
    a, b = a[:, keep], b[:, keep]
    peak = np.abs(a).max(axis=0)
    big = peak >= 0.2 * peak.max()
    return (np.abs(np.abs(b).max(axis=0) - peak)[big] / peak[big],
            np.sqrt(np.mean((a - b) ** 2, axis=0))[big] / peak[big])


def test_the_basis_keeps_every_contact_and_seat_exact(runs):
    """E^T V = [I 0]: the first coordinates are the contact elements' relative displacements
    and the seats' and probes' displacements, the others leave them at zero."""
    reduced = reduce_system(runs["full"], 20)
    basis = reduced.reduction
    ETV = basis.E.T @ basis.V
    nc = basis.n_constraints
    assert np.abs(ETV[:, :nc] - np.eye(nc)).max() < 1e-9
    assert np.abs(ETV[:, nc:]).max() < 1e-9
    assert reduced.unilateral.size == runs["full"].unilateral.size


def test_the_static_state_is_the_full_models(runs):
    """Every static load enters through an exact coordinate or is the gravity vector of the
    basis, so the gravity state (with its contact state) is the full model's."""
    full = runs["full"]
    reduced = reduce_system(full, 20)
    u_full = solve_static(full).u
    u_red = reduced.reduction.expand(solve_static(reduced).u)
    assert np.abs(u_red - u_full).max() < 1e-8 * np.abs(u_full).max()


@pytest.mark.parametrize("name", CHANNELS)
def test_the_reduced_passby_agrees_with_the_full_one(runs, name):
    """Issue 35, item 4, on a small mesh: peaks within 2 %, histories within 2 % RMS of the peak."""
    peak, rms = peak_and_rms_errors(runs["reference"], runs["reduced"], name)
    assert peak.max() < 0.02, f"{name}: peak error {peak.max():.2%}"
    assert rms.max() < 0.02, f"{name}: RMS error {rms.max():.2%} of the peak"


def test_the_settlement_stresses_agree(runs):
    """p_am and q_am of the geomaterial elements (those above a tenth of the largest): 95 % of
    them within 3 %, none beyond 15 % (the elements beside the contact, where the basis is
    coarsest)."""
    for name in ("p_am", "q_am"):
        a, b = runs["reference"][name].values, runs["reduced"][name].values
        big = a >= 0.1 * a.max()
        err = np.abs(b[big] - a[big]) / a[big]
        assert np.percentile(err, 95) < 0.03, f"{name}: 95th percentile {np.percentile(err, 95):.2%}"
        assert err.max() < 0.15, f"{name}: largest error {err.max():.2%}"


def test_the_pass_by_passed_its_a_posteriori_check(runs):
    """The estimate of the full model's residual that the basis misses is in the result, within
    the tolerance."""
    attrs = runs["reduced"].attrs
    assert 0 < attrs["reduction_check_estimate"] <= CHECK_TOLERANCE, attrs["reduction_check_estimate"]


def test_a_failed_check_enriches_the_basis_and_runs_again(runs, monkeypatch):
    """With a tolerance no basis meets, the check enriches the basis once (CHECK_ROUNDS = 1),
    the pass-by runs again on it (and says so, once), and the estimate falls."""
    monkeypatch.setattr(reduction, "CHECK_TOLERANCE", 1e-9)
    monkeypatch.setattr(reduction, "CHECK_ROUNDS", 1)
    reduction._HELD.clear()
    site = runs["site"].replace(solid3d={"reduction_modes": 5})
    said = []
    ds = simulate_passby(site, "3d", system=runs["full"], log=said.append)
    assert ds.attrs["reduction_enrichments"] == 1
    assert len(said) == 1 and "enriched and the pass-by runs again" in said[0], said
    first = reduction._HELD["system"].reduction.checks[0]
    assert ds.attrs["reduction_check_estimate"] < 0.5 * first, (first, ds.attrs["reduction_check_estimate"])
    assert ds.attrs["reduced_coordinates"] > reduce_system(runs["full"], 5).n_dof
    reduction._HELD.clear()


def test_a_basis_truncated_too_far_is_caught(runs):
    """With the static modes and the gravity vector alone (no modes, no inertia vectors, no
    check) the sleeper displacement's peaks miss by more than the 2 % the agreement test allows,
    so that test fails on such a basis."""
    truncated = simulate_passby(runs["site"], "3d", system=reduce_system(runs["full"], 0, inertia=False))
    peak, _ = peak_and_rms_errors(runs["reference"], truncated, "sleeper_displacement")
    assert peak.max() > 0.02


def test_a_system_that_differs_only_in_its_gaps_shares_the_basis(runs):
    """A void candidate assembled anew (new matrices, equal to the first's; other gaps) finds the
    held basis by its content and runs with its own gaps; a soft spot (other matrices) does not."""
    from tz3d.fe3d.reduction import passby_system
    from tz3d.params import Effect

    site = runs["site"]
    first = passby_system(site, runs["full"])
    voided = site.with_effects(Effect("voided_sleepers", {"sleepers": [8], "gaps_m": [1e-3]}))
    other = assemble(voided, "3d")
    assert other.K is not runs["full"].K
    again = passby_system(voided, other)
    assert again.reduction is first.reduction
    assert np.array_equal(again.unilateral.gap, other.unilateral.gap) and again.unilateral.gap.max() == 1e-3
    soft = site.with_effects(Effect("support_stiffness_variation", {"sleepers": [8], "factor": 0.5}))
    soft_system = assemble(soft, "3d")
    with reduction.reuse_only():  # a one-off system (the 3D diagnosis's candidates): the full model, no basis
        assert passby_system(soft, soft_system) is soft_system
        assert passby_system(voided, other).reduction is first.reduction
    assert passby_system(soft, soft_system).reduction is not first.reduction


def test_a_gravity_load_equal_to_its_rounding_shares_the_basis(runs):
    """The gravity load's geostatic part varies at 1e-15 between assemblies (a threaded
    factorisation): within GRAVITY_RTOL the basis is shared, beyond it not."""
    import dataclasses

    from tz3d.fe3d.reduction import GRAVITY_RTOL, passby_system

    site, full = runs["site"], runs["full"]
    first = passby_system(site, full)
    f = full.f_gravity
    near = dataclasses.replace(full, f_gravity=f + 1e-3 * GRAVITY_RTOL * np.abs(f).max())
    far = dataclasses.replace(full, f_gravity=f + 1e3 * GRAVITY_RTOL * np.abs(f).max())
    with reduction.reuse_only():
        assert passby_system(site, near).reduction is first.reduction
        assert passby_system(site, far) is far


def test_the_reduction_refuses_a_backend_it_cannot_factorise_with(runs):
    import dataclasses

    from tz3d.fe3d.reduction import passby_system

    amg = dataclasses.replace(runs["full"], backend="amg")
    with pytest.raises(ValueError, match="solid3d.reduction.*amg backend.*--reduction none"):
        passby_system(runs["site"], amg)


def test_an_enriched_basis_projects_only_its_new_columns_to_the_same_matrices(runs):
    """The blocks of an enriched basis, grown from those of its first columns, are the blocks
    projected anew."""
    import dataclasses

    from tz3d.fe3d.reduction import reduced_system, solid_blocks

    first = reduce_system(runs["full"], 5).reduction
    extra = np.random.default_rng(0).standard_normal((first.solid.size, 3))
    grown = first.extended(extra, 0.0, 0.0)
    fresh = solid_blocks(runs["full"], dataclasses.replace(grown, blocks=None))
    for a, b in zip(reduced_system(runs["full"], grown).reduction.blocks, fresh, strict=True):
        assert np.abs(a - b).max() <= 1e-9 * np.abs(b).max()


def test_a_check_still_failing_after_its_enrichments_is_warned_of(runs):
    from tz3d.reports.runs import plausibility

    ds = runs["reduced"].copy()
    assert not [w for w in plausibility(ds, runs["site"]) if "a-posteriori" in w]
    ds.attrs["reduction_check_estimate"] = 2 * ds.attrs["reduction_check_tolerance"]
    assert [w for w in plausibility(ds, runs["site"]) if "a-posteriori" in w and "--reduction none" in w]


def test_the_projection_and_the_orthonormal_basis_match_their_plain_forms():
    """_grown (the upper triangle in blocks, from a known leading block or none) is V^T A V;
    orthonormal (Cholesky QR twice, Householder QR for nearly dependent columns) spans W's
    columns with orthonormal ones."""
    import scipy.sparse as sp

    from tz3d.fe3d.reduction import PROJECTION_BLOCK, _grown, orthonormal

    rng = np.random.default_rng(3)
    n, r = 2000, PROJECTION_BLOCK + 150
    A = sp.random(n, n, 0.01, random_state=3)
    A = (A + A.T + sp.eye(n)).tocsr()
    V = rng.standard_normal((n, r))
    plain = V.T @ (A @ V)
    for old in (0, 100, PROJECTION_BLOCK + 20):
        known = plain[:old, :old] if old else None
        assert np.abs(_grown(known, V, A) - plain).max() <= 1e-12 * np.abs(plain).max()
    for W in (rng.standard_normal((n, 40)) * np.logspace(0, 6, 40),  # scaled columns: Cholesky QR
              np.hstack([V[:, :20], V[:, :20] + 1e-9 * V[:, 20:40]])):  # nearly dependent: Householder
        Q = orthonormal(W)
        assert np.abs(Q.T @ Q - np.eye(W.shape[1])).max() < 1e-10
        coef = np.linalg.lstsq(Q, W, rcond=None)[0]
        assert np.abs(Q @ coef - W).max() <= 1e-8 * np.abs(W).max()


def test_the_single_precision_predictor_keeps_the_start_in_double():
    """The reduced model's predictor (solvers/newmark.reduced_predictor): the change from the
    start in single precision, the start's part in double; against the double-precision
    products within 1e-5 of the change's own part (all in single precision, the static state's
    round-off alone is 2e-3 of it here)."""
    import scipy.sparse as sp

    from tz3d.solvers.newmark import reduced_predictor, single_precision_dense

    rng = np.random.default_rng(4)
    n = 300
    X = rng.standard_normal((n, n))
    M, C = sp.csr_matrix(X @ X.T / n + np.eye(n)), sp.csr_matrix(0.01 * np.eye(n))
    am = (4e6, 4e3, 4e3, 1.0, 1.0, 0.0)
    u_ref = 1e-3 * rng.standard_normal(n)  # the static state: far larger than its change
    du, v, acc = 1e-7 * rng.standard_normal(n), 1e-4 * rng.standard_normal(n), 1e-1 * rng.standard_normal(n)
    a0, a1, a2, a3, a4, a5 = am
    u = u_ref + du
    exact = M @ (a0 * u + a2 * v + a3 * acc) + C @ (a1 * u + a4 * v + a5 * acc)
    change = M @ (a0 * du + a2 * v + a3 * acc) + C @ (a1 * du + a4 * v + a5 * acc)
    rhs_ref = M @ (a0 * u_ref) + C @ (a1 * u_ref)
    got = reduced_predictor(*single_precision_dense(M, C), rhs_ref, du, v, acc, am)
    assert np.abs(got - exact).max() <= 1e-5 * np.abs(change).max()


def test_a_basis_too_large_for_the_machine_is_refused_before_it_is_made(runs, monkeypatch):
    """The basis's memory is estimated from its column count before any of it is made; above
    what is free the reduction refuses, naming the full model and a coarser mesh."""
    from tz3d.fe3d.reduction import basis_memory_bytes, reduced_basis
    from tz3d.solvers.linear import FactorMemoryError

    full = runs["full"]
    # at least V itself, in double and in single precision
    assert basis_memory_bytes(20000, 600, 150) >= 12.0 * 20000 * 750
    monkeypatch.setattr(reduction, "available_memory_bytes", lambda: 1e6)

    def no_factor(*args, **kwargs):
        raise AssertionError("factorised before the basis's memory was checked")

    monkeypatch.setattr(reduction, "factorize", no_factor)
    with pytest.raises(FactorMemoryError, match=r"solid3d.reduction.*GB.*--reduction none.*--mesh-size"):
        reduced_basis(full, 5)
    monkeypatch.setenv("TZ3D_MEMORY_CHECK", "off")
    reduction.check_basis_memory(20000, 600, 150)  # the override lets it through
