"""3D solid-FE model: element and boundary verification, assembly checks (small meshes)."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("skfem")

from tz3d.fe3d.assemble import lame, solid_matrices, wave_speeds  # noqa: E402
from tz3d.fe3d.geometry import graded_fractions  # noqa: E402
from tz3d.params import default_site  # noqa: E402
from tz3d.params.solid import MATERIALS, SOURCE_3D  # noqa: E402
from tz3d.solvers.linear import factorize  # noqa: E402


def block_model(x, y, z, material="soil_1", mats=None, perturb=0.0, seed=0):
    """A box mesh of one material as the assembly expects it (boundaries by plane)."""
    from skfem import MeshHex

    m = MeshHex.init_tensor(np.asarray(x, float), np.asarray(y, float), np.asarray(z, float))
    if perturb:
        inner = np.setdiff1d(np.arange(m.p.shape[1]), m.boundary_nodes())
        p = m.p.copy()
        p[:, inner] += perturb * np.random.default_rng(seed).uniform(-1, 1, (3, inner.size))
        m = MeshHex(p, m.t)
    f = m.facets_satisfying
    lo, hi = m.p.min(axis=1), m.p.max(axis=1)
    bnd = {"x0": f(lambda q: np.isclose(q[0], lo[0])), "x1": f(lambda q: np.isclose(q[0], hi[0])),
           "y0": f(lambda q: np.isclose(q[1], lo[1])), "y1": f(lambda q: np.isclose(q[1], hi[1])),
           "top": f(lambda q: np.isclose(q[2], lo[2])), "bottom": f(lambda q: np.isclose(q[2], hi[2]))}
    mats = default_site().materials3d if mats is None else mats
    tm = SimpleNamespace(mesh=m, material_of_element=np.full(m.t.shape[1], MATERIALS.index(material)), boundaries=bnd)
    return tm, mats


def facet_nodes(tm, *names):
    return np.unique(tm.mesh.facets[:, np.concatenate([tm.boundaries[n] for n in names])])


def _damped_block_matrices():
    """K, M, C of a small soil block with Lysmer dashpots on its sides and bottom, the bottom
    fixed: a damped system for the complex sweeps' tests."""
    tm, mats = block_model([0, 1, 2], [0, 1], np.linspace(0, 3, 7))
    nodal, K, M, C, *_ = solid_matrices(tm, mats, absorbing=("x0", "x1", "y0", "y1", "bottom"))
    free = np.setdiff1d(np.arange(K.shape[0]), nodal[:, facet_nodes(tm, "bottom")].ravel())
    return tuple(A.tocsr()[free][:, free] for A in (K, M, C))


def test_patch_test_uniform_strain_is_exact():
    tm, mats = block_model(np.linspace(0, 1, 4), np.linspace(0, 1.5, 4), np.linspace(0, 2, 4), perturb=0.08)
    nodal, K, M, C, f, _ = solid_matrices(tm, mats, absorbing=())
    A = np.array([[1.0, 0.3, -0.2], [0.1, -0.5, 0.4], [0.25, 0.0, 0.7]]) * 1e-3  # strain + rotation
    u_exact = (A @ tm.mesh.p).T  # (nodes, 3)
    u = np.zeros(K.shape[0])
    u[nodal] = u_exact.T
    bdofs = nodal[:, tm.mesh.boundary_nodes()].ravel()
    idofs = np.setdiff1d(np.arange(K.shape[0]), bdofs)
    K = K.tocsr()
    ui = factorize(K[idofs][:, idofs], "superlu").solve(-K[idofs][:, bdofs] @ u[bdofs])
    assert np.max(np.abs(ui - u[idofs])) < 1e-12 * np.max(np.abs(u))


def _column_top_settlement(spring_bottom: float | None = None) -> tuple[np.ndarray, float, float]:
    """A 4 m sub-ballast column on rollers under 50 kPa on its top: the top's settlement (per
    top node), its confined modulus lambda + 2 mu and the pressure. The bottom is fixed, or with
    ``spring_bottom`` = R on the viscous-spring boundary (no fixed dofs below)."""
    from skfem import ElementHex1, ElementVector, FacetBasis, LinearForm, asm

    H, q = 4.0, 50e3
    tm, mats = block_model([0, 0.5], [0, 0.5], np.linspace(0, H, 17), material="sub_ballast")
    spring = None if spring_bottom is None else ("bottom", spring_bottom)
    nodal, K, *_ = solid_matrices(tm, mats, absorbing=(), spring_boundary=spring)
    fixed = [nodal[0, facet_nodes(tm, "x0", "x1")], nodal[1, facet_nodes(tm, "y0", "y1")]]
    if spring_bottom is None:
        fixed.append(nodal[2, facet_nodes(tm, "bottom")])

    @LinearForm
    def pressure(v, w):
        return q * v[2]  # downward (+z) pressure on the top face

    f = asm(pressure, FacetBasis(tm.mesh, ElementVector(ElementHex1()), facets=tm.boundaries["top"]))
    free = np.setdiff1d(np.arange(K.shape[0]), np.unique(np.concatenate(fixed)))
    u = np.zeros(K.shape[0])
    u[free] = factorize(K.tocsr()[free][:, free], "superlu").solve(f[free])
    lam, mu = lame(mats.sub_ballast_youngs_modulus_pa, mats.sub_ballast_poisson_ratio)
    return u[nodal[2, facet_nodes(tm, "top")]], lam + 2 * mu, q


def test_oedometric_column_matches_confined_modulus():
    top, e_oed, q = _column_top_settlement()
    assert top == pytest.approx(np.full(top.size, q * 4.0 / e_oed), rel=0.01)


def test_viscous_spring_bottom_adds_the_half_space_compliance():
    """The same column on the viscous-spring bottom: its top settles by q H / E_oed plus q / k_n,
    k_n = 4/3 G / R the half-space's spring at distance R."""
    from tz3d.fe3d.assemble import viscous_spring_coefficients

    R = 7.0
    top, e_oed, q = _column_top_settlement(spring_bottom=R)
    mats = default_site().materials3d
    E, nu = mats.sub_ballast_youngs_modulus_pa, mats.sub_ballast_poisson_ratio
    mu = lame(E, nu)[1]
    k_n, k_t = viscous_spring_coefficients(E, nu, R)
    assert (k_n, k_t) == pytest.approx((4 / 3 * mu / R, 2 / 3 * mu / R))
    assert top == pytest.approx(np.full(top.size, q * 4.0 / e_oed + q / k_n), rel=0.01)


def test_square_load_on_half_space_matches_boussinesq():
    """Centre settlement of a flexible square (side B) on a deep half-space: 1.122 q B (1 - nu^2) / E."""
    a, R, q = 0.5, 25.0, 100e3  # half side, domain size (quarter model), pressure
    near = np.linspace(0, a, 5)
    far = a + R * graded_fractions(R - a, a / 4, 1.3, 4.0) * (R - a) / R
    xs = np.concatenate([near, far])
    tm, mats = block_model(xs, xs, np.concatenate([[0.0], R * graded_fractions(R, a / 4, 1.3, 4.0)]))
    nodal, K, *_ = solid_matrices(tm, mats, absorbing=())
    fixed = np.concatenate([nodal[0, facet_nodes(tm, "x0", "x1")], nodal[1, facet_nodes(tm, "y0", "y1")],
                            nodal[:, facet_nodes(tm, "bottom")].ravel()])
    from skfem import ElementHex1, ElementVector, FacetBasis, LinearForm, asm

    @LinearForm
    def pressure(v, w):
        inside = (w.x[0] < a + 1e-9) & (w.x[1] < a + 1e-9)
        return q * inside * v[2]

    loaded = tm.boundaries["top"][np.all(tm.mesh.p[:2, tm.mesh.facets[:, tm.boundaries["top"]]].max(axis=1) <= a + 1e-9,
                                         axis=0)]
    f = asm(pressure, FacetBasis(tm.mesh, ElementVector(ElementHex1()), facets=loaded, intorder=4))
    free = np.setdiff1d(np.arange(K.shape[0]), np.unique(fixed))
    u = np.zeros(K.shape[0])
    u[free] = factorize(K.tocsr()[free][:, free], "auto").solve(f[free])
    centre = int(np.argmin(np.linalg.norm(tm.mesh.p, axis=0)))
    E, nu = mats.soil_1_youngs_modulus_pa, mats.soil_1_poisson_ratio
    expected = 1.122 * q * 2 * a * (1 - nu**2) / E
    print(f"Boussinesq square: FE {u[nodal[2, centre]]:.4e} m, closed form {expected:.4e} m")
    assert u[nodal[2, centre]] == pytest.approx(expected, rel=0.05)


def _pulse_energy_ratio(absorbing: bool, spring: bool = False) -> float:
    """Energy left in a soil column after a vertical pulse has had time to cross it twice."""
    H = 40.0
    site = default_site()
    mats = dataclasses.replace(site.materials3d, soil_1_rayleigh_alpha_per_s=0.0, soil_1_rayleigh_beta_s=0.0)
    tm, mats = block_model([0, 1], [0, 1], np.linspace(0, H, 161), mats=mats)
    nodal, K, M, C, *_ = solid_matrices(tm, mats, absorbing=("bottom",) if absorbing else (),
                                        spring_boundary=("bottom", H) if spring else None)
    fixed = [nodal[0, facet_nodes(tm, "x0", "x1")], nodal[1, facet_nodes(tm, "y0", "y1")]]
    if not absorbing:
        fixed.append(nodal[2, facet_nodes(tm, "bottom")])
    free = np.setdiff1d(np.arange(K.shape[0]), np.unique(np.concatenate(fixed)))
    K, M, C = (A.tocsr()[free][:, free] for A in (K, M, C))
    top = np.flatnonzero(np.isin(free, nodal[2, facet_nodes(tm, "top")]))
    cp, _ = wave_speeds(mats.soil_1_youngs_modulus_pa, mats.soil_1_poisson_ratio, mats.soil_1_density_kg_per_m3)
    dt, T0 = 2e-4, 0.01  # pulse: half sine of 10 ms (wavelength ~ 6 m >> element 0.25 m)
    t_end = 2.2 * H / cp
    a0, a1 = 4 / dt**2, 2 / dt
    lu = factorize(K + a0 * M + a1 * C, "superlu")
    n = K.shape[0]
    u, v, acc = np.zeros(n), np.zeros(n), np.zeros(n)
    e_max = 0.0
    energy = 0.0
    for k in range(1, int(t_end / dt) + 1):
        t = k * dt
        f = np.zeros(n)
        if t < T0:
            f[top] = 1e4 * np.sin(np.pi * t / T0) / top.size
        rhs = f + M @ (a0 * u + 4 / dt * v + acc) + C @ (a1 * u + v)
        u_new = lu.solve(rhs)
        acc_new = a0 * (u_new - u) - 4 / dt * v - acc
        v = v + dt / 2 * (acc + acc_new)
        u, acc = u_new, acc_new
        energy = 0.5 * v @ (M @ v) + 0.5 * u @ (K @ u)
        if t <= 1.5 * T0:
            e_max = max(e_max, energy)
    return energy / e_max


def test_lysmer_boundary_absorbs_a_vertical_pulse():
    fixed = _pulse_energy_ratio(absorbing=False)
    lysmer = _pulse_energy_ratio(absorbing=True)
    assert fixed > 0.9  # a fixed bottom sends (nearly) all of it back
    assert lysmer < 0.10
    # the viscous-spring bottom (dashpots and the half-space's springs) lets it out too (measured 0.014)
    assert _pulse_energy_ratio(absorbing=True, spring=True) < 0.05


@pytest.fixture(scope="module")
def small_3d(tmp_path_factory):
    import os

    os.environ["TZ3D_MESH_CACHE"] = str(tmp_path_factory.mktemp("meshes"))
    from tz3d.simulate import assemble

    site = default_site().replace(
        layout={"ballasted_length_m": 9.6, "slab_length_m": 2.4}, analysis={"lead_in_m": 0.5, "lead_out_m": 0.5},
        solid3d={"lateral_extent_m": 4.0, "soil_1_thickness_m": 1.5, "soil_2_thickness_m": 1.5, **SOURCE_3D["solid3d"]},
        materials3d=SOURCE_3D["materials3d"])  # the source's trackbed, on which these checks were measured
    return site, assemble(site.replace(solid3d={"mesh_size_m": 0.3}), "3d")


def test_total_mass_equals_sum_of_volume_times_density(small_3d):
    site, system = small_3d
    tmesh = system.solid.tmesh
    mats = site.materials3d
    nodal, K, M, *_ = solid_matrices(tmesh, mats)
    ez = np.zeros(K.shape[0])
    ez[nodal[2]] = 1.0
    g, so = tmesh.geometry, site.solid3d
    Lx, W = 12.0, so.lateral_extent_m
    vol = {"sub_ballast": Lx * W * so.sub_ballast_thickness_m, "soil_1": Lx * W * so.soil_1_thickness_m,
           "soil_2": Lx * W * so.soil_2_thickness_m,
           "base_slab": 2.4 * so.base_slab_half_width_m * so.ballast_thickness_m,
           "sleeper": 16 * so.sleeper_length_m / 2 * so.sleeper_width_m * so.sleeper_height_m,
           "block_pad": sum((f.x1 - f.x0) * (f.y1 - f.y0) for f in g.blocks) * so.block_pad_thickness_m,
           "top_block": sum((f.x1 - f.x0) * (f.y1 - f.y0) for f in g.blocks) * so.top_block_height_m}
    vol["ballast"] = Lx * W * so.ballast_thickness_m - vol["base_slab"]
    expected = sum(v * getattr(mats, f"{k}_density_kg_per_m3") for k, v in vol.items())
    assert ez @ (M @ ez) == pytest.approx(expected, rel=1e-10)


def test_geostatic_state_and_contact(small_3d):
    from tz3d.fe3d.stress import centre_kinematics, centre_stresses, element_centres, voigt_p_q
    from tz3d.solvers import solve_static

    site, system = small_3d
    st = solve_static(system)
    assert st.closed.all()
    # every half sleeper carries its own weight and its share of the rail
    numbers, S = system.unilateral.per_sleeper()
    so = site.solid3d
    w = (so.sleeper_length_m / 2 * so.sleeper_width_m * so.sleeper_height_m * 2500 + 60 * 0.6) * 9.81
    assert np.median(S @ st.force) == pytest.approx(w, rel=0.05)
    # far from the track the soil is in the K0 state: sigma_v = sum rho g h, p = sigma_v (1 + 2 K0) / 3
    p, q = voigt_p_q(centre_stresses(centre_kinematics(system), st.u))  # the elastic state, no K0 raise
    c = element_centres(system)
    pick = np.flatnonzero((np.abs(c[:, 0] - 6.0) < 0.3) & (c[:, 1] > 3.0) & (c[:, 2] > 1.5))
    e = pick[np.argmin(np.abs(c[pick, 2] - 2.5))]
    z = c[e, 2]
    mats = site.materials3d
    sv = 9.81 * (0.3 * mats.ballast_density_kg_per_m3 + 0.5 * mats.sub_ballast_density_kg_per_m3
                 + (z - 0.8) * mats.soil_1_density_kg_per_m3)
    nu = mats.soil_1_poisson_ratio
    k0 = nu / (1 - nu)
    assert p[e] == pytest.approx(sv * (1 + 2 * k0) / 3, rel=0.05)
    assert q[e] == pytest.approx(sv * (1 - k0), rel=0.05)


def test_a_prescribed_void_opens_the_contact(small_3d):
    from tz3d.params import Effect
    from tz3d.simulate import assemble
    from tz3d.solvers import solve_static

    site, _ = small_3d
    voided = site.with_effects(Effect("voided_sleepers", {"sleepers": [6], "gaps_m": [2e-3]}))
    system = assemble(voided.replace(solid3d={"mesh_size_m": 0.3}), "3d")
    st = solve_static(system)
    numbers, S = system.unilateral.per_sleeper()
    force = S @ st.force
    assert force[numbers == 6][0] == 0.0  # hangs in its void: no contact force
    assert np.all(force[(numbers == 5) | (numbers == 7)] > 1.2 * np.median(force))  # neighbours carry it
    assert np.all(st.force >= 0)  # never tensile


def test_import_tz3d_fe3d_does_not_import_gmsh_or_pyvista():
    import subprocess
    import sys

    code = "import sys, tz3d, tz3d.fe3d; print('gmsh' in sys.modules, 'pyvista' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


def test_3d_inputs_are_validated():
    from tz3d.params import SiteError, site_from_dict

    with pytest.raises(SiteError, match="solid3d.sleeper_width_m"):
        site_from_dict({"solid3d": {"sleeper_width_m": 0.0}}, "site.toml")
    with pytest.raises(SiteError, match="site.toml: solid3d.rail_offset_m"):
        site_from_dict({"solid3d": {"rail_offset_m": 1.2, "sleeper_length_m": 2.0}}, "site.toml")


def test_the_base_slab_rests_on_the_sub_ballast_through_unilateral_contact(small_3d):
    """A void under the slab end (solid3d.slab_end_gap_m) carries no force until it closes."""
    from tz3d.simulate import assemble
    from tz3d.solvers import solve_static
    from tz3d.solvers.static import rail_point_load

    site, system = small_3d
    uni = system.unilateral
    slab = np.flatnonzero(uni.sleeper == 0)
    assert slab.size > 0  # the slab's bottom nodes, in contact with the sub-ballast
    x = system.solid.mesh.p[0, _slab_node(system, slab)]
    load = rail_point_load(system, np.array([-0.3]), np.array([200e3]))  # the slab seat next to the transition
    closed = solve_static(system, load)
    # resting on it: the slab carries its weight and the load through the contact alone
    so, mats = site.solid3d, site.materials3d
    slab_weight = 2.4 * so.base_slab_half_width_m * so.ballast_thickness_m * mats.base_slab_density_kg_per_m3 * 9.81
    assert closed.force[slab].sum() > slab_weight
    # a wide void under the last 0.6 m: no force there, the slab end hangs deeper
    void = x >= -0.6 - 1e-9
    gap = uni.gap.copy()
    gap[slab[void]] = 5e-3
    wide = solve_static(system.with_gap(gap), load)
    assert np.all(wide.force[slab[void]] == 0.0)
    d = (uni.selector(system.n_dof).T @ wide.u)[slab]
    seat = system.probes.sleeper_dof[system.probes.sleeper == -1][0]
    assert wide.u[seat] > 1.08 * closed.u[seat]  # measured: 2.32 against 2.07 mm (+12 %)
    # a void of half the opening that wide void left: the nodes that reach it carry force, the others none
    g = 0.5 * d[void].max()
    gap[slab[void]] = g
    half = solve_static(system.with_gap(gap), load)
    d_half = (uni.selector(system.n_dof).T @ half.u)[slab[void]]
    f_half = half.force[slab[void]]
    assert np.any(f_half > 0) and np.any(f_half == 0)
    assert np.all(f_half[d_half <= g] == 0.0) and np.all(f_half[d_half > g] > 0)
    # the same void from the site file
    voided = assemble(site.replace(solid3d={"slab_end_gap_m": 5e-3, "slab_end_gap_length_m": 0.6, "mesh_size_m": 0.3}),
                      "3d")
    assert np.array_equal(voided.unilateral.gap, np.where(np.isin(np.arange(uni.size), slab[void]), 5e-3, uni.gap))
    # bonded (shared nodes) differs from the closed contact by the penalty's compliance only
    bonded = assemble(site.replace(solid3d={"slab_support": "bonded", "mesh_size_m": 0.3}), "3d")
    assert not np.any(bonded.unilateral.sleeper == 0)
    b = solve_static(bonded, rail_point_load(bonded, np.array([-0.3]), np.array([200e3])))
    seat_b = bonded.probes.sleeper_dof[bonded.probes.sleeper == -1][0]
    assert closed.u[seat] == pytest.approx(b.u[seat_b], rel=0.03)


def _slab_node(system, slab):
    """Mesh node of each slab contact element (its top dof, scikit-fem's numbering 3 node + component)."""
    return system.solid.free[system.unilateral.dof_top[slab]] // 3


def _wheel_deflection(system, site, sleeper):
    from tz3d.solvers import solve_static
    from tz3d.solvers.static import rail_point_load

    x = system.layout.sleeper_position(sleeper)
    u0 = solve_static(system).u
    u1 = solve_static(system, rail_point_load(system, np.array([x]), np.array([site.wheel_load_n]))).u
    return float((system.rail.shape_matrix([x], system.n_dof) @ (u1 - u0))[0])


def test_soft_spots_and_pads_in_3d_change_the_track_where_they_are(small_3d):
    """support_stiffness_variation scales the moduli of the ballast, sub-ballast and first soil
    layer under its sleepers; under_sleeper_pads adds pads in series with the contact."""
    from tz3d.params import Effect
    from tz3d.simulate import assemble

    site, system = small_3d
    spot = site.with_effects(Effect("support_stiffness_variation", {"sleepers": [6, 7, 8], "factor": 0.5}))
    soft = assemble(spot.replace(solid3d={"mesh_size_m": 0.3}), "3d")
    f = soft.solid.modulus_factor
    assert set(np.unique(f)) == {0.5, 1.0}
    same = assemble(site.with_effects(Effect("support_stiffness_variation", {"sleepers": [6, 7, 8], "factor": 1.0}))
                    .replace(solid3d={"mesh_size_m": 0.3}), "3d")
    assert abs(same.K - system.K).max() == 0.0
    w = {s: (_wheel_deflection(soft, site, s), _wheel_deflection(system, site, s)) for s in (7, 14)}
    print({s: f"{a * 1e3:.3f} vs {b * 1e3:.3f} mm" for s, (a, b) in w.items()})
    assert w[7][0] > 1.05 * w[7][1]  # softer over the spot
    assert w[14][0] == pytest.approx(w[14][1], rel=0.01)  # and not six sleepers away
    pads = assemble(site.with_effects(Effect("under_sleeper_pads", {"k_n_per_m": 30e6, "c_ns_per_m": 20e3}))
                    .replace(solid3d={"mesh_size_m": 0.3}), "3d")
    sl = pads.unilateral.sleeper > 0
    assert np.all(pads.unilateral.stiffness[sl] < system.unilateral.stiffness[sl])
    assert np.all(pads.unilateral.damping[sl] > 0)
    k_sleeper = np.bincount(pads.unilateral.sleeper[sl], pads.unilateral.stiffness[sl])[1:]
    assert np.all(k_sleeper < 30e6)  # in series with 30 MN/m per half sleeper
    assert _wheel_deflection(pads, site, 7) > 1.1 * w[7][1]
    with pytest.raises(ValueError, match="shear stiffness"):
        assemble(site.with_effects(Effect("ballast_shear_coupling", {"k_w_n_per_m": 1e8, "c_w_ns_per_m": 1e5}))
                 .replace(solid3d={"mesh_size_m": 0.3}), "3d")


@pytest.mark.parametrize("backend, precision", [("pardiso", "double"), ("pardiso", "mixed"), ("superlu", "mixed")])
def test_dynamic_stiffness_sweep_solves_as_fresh_factors(backend, precision):
    """A frequency sweep on one analysed pattern (PARDISO refactorises numerically) gives the
    direct solution of K + i w C - w^2 M at every frequency (to 1e-9 in double; in mixed
    precision to the refinement's 1e-6 of the right-hand side, which superlu ignores); a factor
    replaced by a later one of the same sweep refuses to solve, one made with keep=True does not."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from tz3d.solvers.linear import DynamicStiffness, pardiso_available

    if backend == "pardiso" and not pardiso_available():
        pytest.skip("PARDISO (pypardiso) is not installed")
    K, M, C = _damped_block_matrices()
    b = np.random.default_rng(0).standard_normal((K.shape[0], 2))
    sweep = DynamicStiffness(K, C, M, backend, precision)
    tol = 1e-5 if (backend, precision) == ("pardiso", "mixed") else 1e-9
    kept = sweep.factor(2 * np.pi * 35.0, keep=True)
    first = sweep.factor(2 * np.pi * 5.0)
    for f in (5.0, 80.0, 400.0):
        w = 2 * np.pi * f
        fac = first if f == 5.0 else sweep.factor(w)
        x = fac.solve(b)
        ref = spla.spsolve(sp.csc_matrix(K + 1j * w * C - w * w * M), b.astype(complex))
        assert np.linalg.norm(x - ref) < tol * np.linalg.norm(ref)
    w = 2 * np.pi * 35.0
    ref = spla.spsolve(sp.csc_matrix(K + 1j * w * C - w * w * M), b.astype(complex))
    assert np.linalg.norm(kept.solve(b) - ref) < tol * np.linalg.norm(ref)
    if backend == "pardiso":
        with pytest.raises(RuntimeError, match="replaced by a later one"):
            first.solve(b)


@pytest.mark.parametrize("precision", ["mixed", "double"])
def test_a_sweep_like_an_earlier_one_takes_over_its_pattern_and_analysis(precision):
    """A sweep made ``like`` an earlier one on matrices of the same patterns (a calibration's new
    moduli) shares its pattern and PARDISO analysis, solves its own matrices, and leaves the
    earlier sweep without a factor; matrices of another pattern get a sweep of their own."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from tz3d.solvers.linear import DynamicStiffness, pardiso_available

    if not pardiso_available():
        pytest.skip("PARDISO (pypardiso) is not installed")
    K, M, C = _damped_block_matrices()
    b = np.random.default_rng(1).standard_normal((K.shape[0], 2))
    w = 2 * np.pi * 60.0
    tol = 1e-5 if precision == "mixed" else 1e-9
    first = DynamicStiffness(K, C, M, "pardiso", precision)
    old = first.factor(w)
    K2, C2 = 1.3 * K, 0.7 * C
    second = DynamicStiffness(K2, C2, M, "pardiso", precision, like=first)
    assert second._pattern is first._pattern and second._pardiso is not None
    with pytest.raises(RuntimeError, match="replaced by a later one"):
        old.solve(b)
    ref = spla.spsolve(sp.csc_matrix(K2 + 1j * w * C2 - w * w * M), b.astype(complex))
    assert np.linalg.norm(second.factor(w).solve(b) - ref) < tol * np.linalg.norm(ref)
    # one more coupling entry: another pattern, a sweep of its own
    n = K.shape[0]
    assert K[0, n - 1] == 0
    extra = sp.csr_matrix(([1e3, 1e3], ([0, n - 1], [n - 1, 0])), shape=K.shape)
    third = DynamicStiffness(K2 + extra, C2, M, "pardiso", precision, like=second)
    assert third._pattern is not second._pattern and second._pardiso is not None
    ref = spla.spsolve(sp.csc_matrix(K2 + extra + 1j * w * C2 - w * w * M), b.astype(complex))
    assert np.linalg.norm(third.factor(w).solve(b) - ref) < tol * np.linalg.norm(ref)


def test_mixed_precision_factor_refines_to_its_tolerance_and_falls_back_to_double():
    """A single-precision factor leaves a residual of about 1e-7 to 1e-4 of the right-hand side; the mixed
    factor refines each column until it is within rtol, and where rtol cannot be reached
    (below double's own rounding) it solves with a double factor instead and counts it."""
    import scipy.sparse as sp

    from tz3d.solvers.linear import MixedPrecisionFactor, PardisoFactor, pardiso_available

    if not pardiso_available():
        pytest.skip("PARDISO (pypardiso) is not installed")
    n = 12
    lap = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n))
    eye = sp.identity(n)
    L = (sp.kron(sp.kron(lap, eye), eye) + sp.kron(sp.kron(eye, lap), eye) + sp.kron(sp.kron(eye, eye), lap)).tocsr()
    rng = np.random.default_rng(5)
    for A in (L + 1e-3 * sp.identity(n**3), L - 0.3 * sp.identity(n**3) + 0.02j * sp.identity(n**3)):
        A = sp.csr_matrix(A)
        b = rng.standard_normal((n**3, 3))
        single = PardisoFactor(A, single=True).solve(b)
        raw = np.linalg.norm(A @ single - b, axis=0) / np.linalg.norm(b, axis=0)
        assert np.all(raw > 1e-9)  # the single factor alone is not double-accurate
        f = MixedPrecisionFactor(A, rtol=1e-10)
        x = f.solve(b)
        assert np.all(np.linalg.norm(A @ x - b, axis=0) <= 1e-10 * np.linalg.norm(b, axis=0))
        assert f.refinements >= 1 and f.fallbacks == 0
        z = b[:, 1] + 2j * b[:, 2]  # a complex right-hand side: on a real factor, its two parts apart
        assert np.linalg.norm(A @ f.solve(z) - z) <= 1e-9 * np.linalg.norm(z)
        strict = MixedPrecisionFactor(A, rtol=1e-30)
        x = strict.solve(b[:, 0])
        assert strict.fallbacks == 1
        assert np.linalg.norm(A @ x - b[:, 0]) < 1e-12 * np.linalg.norm(b[:, 0])


def test_solid_matrices_scaled_from_unit_blocks_equal_a_fresh_integration(small_3d):
    """Each material's box-element K and M are made once per mesh at E = 1 Pa, rho = 1 and
    scaled (fe3d/assemble.py, _unit_box_blocks): after one material's modulus and another's
    modulus and density change, with incompatible modes in one of them, the solid's K and M
    equal the sums of every material's elements integrated at the new values, to rounding."""
    from tz3d.fe3d import assemble as A
    from tz3d.fe3d import transition_mesh
    from tz3d.params.solid import MATERIALS

    site, _ = small_3d
    site = site.replace(solid3d={"mesh_size_m": 0.6})
    tm = transition_mesh(site)
    inc = ("sleeper",)
    A.solid_matrices(tm, site.materials3d, incompatible=inc)  # remembers the unit blocks
    m3 = site.materials3d
    changed = site.replace(materials3d={"ballast_youngs_modulus_pa": 0.37 * m3.ballast_youngs_modulus_pa,
                                        "sleeper_density_kg_per_m3": 1.9 * m3.sleeper_density_kg_per_m3,
                                        "sleeper_youngs_modulus_pa": 0.6 * m3.sleeper_youngs_modulus_pa}).materials3d
    nodal, K, M, *_ = A.solid_matrices(tm, changed, incompatible=inc)
    K_ref, M_ref = 0 * K, 0 * M
    for k, name in enumerate(MATERIALS):
        elems = np.flatnonzero(tm.material_of_element == k)
        if elems.size:
            p = A.material(changed, name)
            Ke, Me = A._box_assembly(tm.mesh, nodal, elems, *A.lame(p["youngs_modulus_pa"], p["poisson_ratio"]),
                                     p["density_kg_per_m3"], K.shape[0], incompatible=name in inc)
            K_ref, M_ref = K_ref + Ke, M_ref + Me
    assert abs(K - K_ref).max() <= 1e-13 * abs(K_ref).max()
    assert abs(M - M_ref).max() <= 1e-13 * abs(M_ref).max()


def test_pardiso_solves_without_refinement_to_the_residual_of_a_direct_solve():
    """PARDISO's defaults refined every solve twice (two more back-substitutions,
    docs/solvers.md); with iparm(8) = 0 it makes no refinement step on an SPD matrix and the
    residual stays that of a direct solve, for one right-hand side and a block of them."""
    import scipy.sparse as sp

    from tz3d.solvers.linear import PardisoFactor

    n = 14
    lap = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n))
    eye = sp.identity(n)
    A = (sp.kron(sp.kron(lap, eye), eye) + sp.kron(sp.kron(eye, lap), eye) + sp.kron(sp.kron(eye, eye), lap)
         + 1e-3 * sp.identity(n**3)).tocsr()
    f = PardisoFactor(A)
    rng = np.random.default_rng(3)
    for b in (rng.standard_normal(n**3), rng.standard_normal((n**3, 3))):
        x = f.solve(b)
        assert np.linalg.norm(A @ x - b) / np.linalg.norm(b) < 1e-12
        assert f._ps.get_iparm(7) == 0  # iterative refinement steps performed by that solve


def test_centre_stresses_of_a_uniform_strain_and_their_compiled_maxima(small_3d):
    """fe3d/stress.py: a displacement field u = A x gives every element whose dofs are all free
    Hooke's stress of sym(A) with its own Lame parameters (closed form); solvers/fused.py: the
    compiled running maxima of p, q over three random steps equal voigt_p_q of the NumPy centre
    stresses."""
    from tz3d.fe3d.assemble import lame
    from tz3d.fe3d.stress import centre_kinematics, centre_stresses, voigt_p_q
    from tz3d.params.solid import GEOMATERIALS, MATERIALS
    from tz3d.solvers.fused import StressMaxima

    _, system = small_3d
    solid = system.solid
    A = np.array([[1.0, 0.3, -0.2], [0.1, -0.5, 0.4], [0.25, 0.0, 0.7]]) * 1e-4
    full = np.zeros(solid.index.size)
    full[solid.nodal_dofs] = A @ solid.mesh.p
    u = full[solid.free]
    kin = centre_kinematics(system)
    inner = np.flatnonzero((kin[0] >= 0).all(axis=(1, 2)))
    eps = 0.5 * (A + A.T)
    voigt = [(0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (2, 0)]
    mat = solid.tmesh.material_of_element[inner]
    ref = np.zeros((inner.size, 6))
    for k, name in enumerate(MATERIALS):
        sel = mat == k
        if sel.any():
            lk, mk = lame(solid.material_properties[name]["youngs_modulus_pa"], solid.material_properties[name]["poisson_ratio"])
            ref[sel] = [2 * mk * eps[i, j] + (lk * np.trace(eps) if i == j else 0.0) for i, j in voigt]
    got = centre_stresses(kin, u)[inner]
    assert inner.size > 1000 and np.allclose(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())

    geo = np.flatnonzero(np.isin(solid.tmesh.material_of_element, [MATERIALS.index(m) for m in GEOMATERIALS]))
    kin = centre_kinematics(system, geo)
    rng = np.random.default_rng(3)
    s0 = centre_stresses(kin, rng.normal(size=system.n_dof))
    s_ini = centre_stresses(kin, rng.normal(size=system.n_dof))
    tracker = StressMaxima(*kin, s0, s_ini)
    p_am, q_am, q_max = np.zeros(geo.size), np.zeros(geo.size), voigt_p_q(s_ini)[1]
    p_ref, q_ref, qmax_ref = np.zeros(geo.size), np.zeros(geo.size), q_max.copy()
    for _ in range(3):
        u = rng.normal(size=system.n_dof)
        tracker.update(u, p_am, q_am, q_max)
        p, q = voigt_p_q(centre_stresses(kin, u) - s0)
        p_ref, q_ref = np.maximum(p_ref, p), np.maximum(q_ref, q)
        qmax_ref = np.maximum(qmax_ref, voigt_p_q(centre_stresses(kin, u) - s0 + s_ini)[1])
    scale = np.abs(s0).max()
    assert np.allclose(p_am, p_ref, rtol=1e-10, atol=1e-12 * scale) and np.allclose(q_am, q_ref, rtol=1e-10, atol=1e-12 * scale)
    assert np.allclose(q_max, qmax_ref, rtol=1e-10, atol=1e-12 * scale)
    assert (p_am > 0).any() and (q_am > 0).all()
    # the combined state's q is not the sum of the parts' (the triangle inequality, strict here)
    assert np.all(q_max <= voigt_p_q(s_ini)[1] + q_am + 1e-9 * scale) and np.any(q_max < voigt_p_q(s_ini)[1] + q_am)


def test_the_mass_product_through_the_scalar_node_mass_equals_m_x(small_3d):
    """solvers/fused.py NodalMass: M x with the solids' mass as M_scalar (x) I3 and the rest of M
    (the rail's) sparse equals SciPy's M x; the rest is a small part of M (else M itself)."""
    from tz3d.solvers.newmark import mass_product

    _, system = small_3d
    M = system.M.tocsr()
    product = mass_product(system, M)
    assert product.__self__.rest.nnz < 0.01 * M.nnz
    rng = np.random.default_rng(5)
    for _ in range(2):
        x = rng.normal(size=system.n_dof)
        assert np.allclose(product(x), M @ x, rtol=0, atol=1e-13 * np.abs(M @ x).max())


def test_the_compiled_newmark_advance_and_predictor_vectors_equal_their_numpy_form():
    """solvers/fused.py: the step's update (u_lin plus rows of two column sets, over more than one
    tile, then Newmark's v and a) and the predictor's vectors, against NumPy expressions."""
    from tz3d.solvers.fused import TILE, newmark_advance, predictor_vectors
    from tz3d.solvers.newmark import NewmarkConstants

    rng = np.random.default_rng(5)
    n = 2 * TILE + 37
    u, v, acc, u_lin = (rng.normal(size=n) for _ in range(4))
    ra, rb = rng.normal(size=(20, n)), rng.normal(size=(9, n))
    wa, wb = np.array([3, 3, 17, 0]), np.array([8, 1])  # a repeated row adds twice
    ca, cb = rng.normal(size=4), rng.normal(size=2)
    nc = NewmarkConstants(2e-3, 0.3, 0.6)
    a0, a1, a2, a3, a4, a5 = nc.a
    x, yd, y = predictor_vectors(u, v, acc, nc.a, 0.7, 0.9)
    y_ref = a1 * u + a4 * v + a5 * acc
    assert np.allclose(y, y_ref, rtol=1e-14) and np.allclose(yd, 0.9 * y_ref, rtol=1e-14)
    assert np.allclose(x, a0 * u + a2 * v + a3 * acc + 0.7 * y_ref, rtol=1e-13)
    u_new = u_lin + ca @ ra[wa] + cb @ rb[wb]
    acc_new = a0 * (u_new - u) - a2 * v - a3 * acc
    v_new = v + nc.dt * ((1 - nc.gamma) * acc + nc.gamma * acc_new)
    newmark_advance(u, v, acc, u_lin, (ra, wa, ca), (rb, wb, cb), a0=a0, a2=a2, a3=a3, dt=nc.dt, gamma=nc.gamma)
    assert np.allclose(u, u_new, rtol=1e-13, atol=1e-13)
    assert np.allclose(acc, acc_new, rtol=1e-10, atol=1e-6) and np.allclose(v, v_new, rtol=1e-10, atol=1e-9)
    none = (ra, np.zeros(0, dtype=np.int64), np.zeros(0))
    newmark_advance(u, v, acc, u_new, none, none, a0=a0, a2=a2, a3=a3, dt=nc.dt, gamma=nc.gamma)  # no rows: u stays
    assert np.allclose(u, u_new, rtol=1e-13, atol=1e-13) and np.allclose(acc, -a2 * v_new - a3 * acc_new)


def test_prefetched_contact_columns_equal_the_lazy_ones_and_respect_the_memory_share(monkeypatch):
    """solvers/columns.py: columns prefetched into one block of rows give the same products as
    columns computed when asked for; a block that would exceed PREFETCH_MEMORY_SHARE of the
    available memory is not made (the columns come lazily)."""
    import scipy.sparse as sp

    from tz3d.solvers import columns
    from tz3d.solvers.linear import factorize

    rng = np.random.default_rng(7)
    n, nb = 400, 30
    A = sp.random(n, n, 0.02, random_state=8)
    A = (A @ A.T + 5 * sp.eye(n)).tocsc()
    top, bot = rng.choice(n, nb, replace=False), rng.choice(n, nb, replace=False)
    B = sp.csc_matrix((np.r_[np.ones(nb), -np.ones(nb)], (np.r_[top, bot], np.r_[np.arange(nb), np.arange(nb)])),
                      shape=(n, nb))
    lu = factorize(A, "superlu")
    active, r = np.array([2, 5, 11, 29]), rng.normal(size=4)
    lazy = columns.ContactColumns(lu, B, eager=False)
    pre = columns.ContactColumns(lu, B, eager=False, prefetch=np.arange(12))
    assert pre.block.shape == (12, n) and lazy.block.shape == (0, n)
    rows, r_in, rest, r_rest = pre.split_block(active, r)
    assert list(rows) == [2, 5, 11] and list(rest) == [29]
    out = np.zeros(n)
    pre.subtract_into(rest, r_rest, out)
    out -= r_in @ pre.block[rows]
    ref = -lazy.G_dot(active, r)
    assert np.allclose(out, ref, rtol=1e-12, atol=1e-14) and np.allclose(ref, -lu.solve(B[:, active] @ r))
    assert np.allclose(pre.S_block(active), lazy.S_block(active), rtol=1e-12)
    S = B.T @ lu.solve(B.toarray())  # S = B^T A^-1 B; S_dot: its active columns times r
    every = columns.ContactColumns(lu, B, eager=False)
    every.S_block(np.arange(nb)[::-1])  # all columns computed, in reverse: slot j holds element nb - 1 - j
    assert every.used == nb and every.slot[0] == nb - 1 and 4 * active.size < nb  # a few of them: gathered
    assert np.allclose(every.S_dot(active, r), S[:, active] @ r, rtol=1e-12, atol=1e-14)
    many = np.arange(20)  # most of them: one product over all computed columns
    r_many = rng.normal(size=many.size)
    assert 4 * many.size >= nb and np.allclose(every.S_dot(many, r_many), S[:, many] @ r_many, rtol=1e-12, atol=1e-14)
    monkeypatch.setattr(columns, "PREFETCH_MEMORY_SHARE", 1e-12)
    assert columns.ContactColumns(lu, B, eager=False, prefetch=np.arange(12)).block.shape == (0, n)


def test_the_free_restriction_is_scipys_embedding_sum_and_slicing():
    """restrict_to_free (an assembly's K, M, C on the free dofs, the places found once per
    pattern) gives SciPy's block_diag + triplets + [free][:, free]: the same pattern and values,
    for repeated triplets, entries on constrained dofs and triplets that cancel; new values on
    the remembered pattern, and another pattern, are right too."""
    import scipy.sparse as sp

    from tz3d.fe3d.assemble import restrict_to_free

    rng = np.random.default_rng(4)
    n_solid, n_full = 40, 46
    A = sp.random(n_solid, n_solid, density=0.15, random_state=5, format="csr")
    A = A + A.T
    rows = rng.integers(0, n_full, 60)
    cols = rng.integers(0, n_full, 60)
    rows[:2], cols[:2] = [44, 44], [45, 45]  # two triplets that cancel
    fixed = np.array([0, 7, 41])
    index = -np.ones(n_full, dtype=int)
    free = np.setdiff1d(np.arange(n_full), fixed)
    index[free] = np.arange(free.size)

    def scipy_way(A, vals):
        extra = sp.csr_matrix((vals, (rows, cols)), shape=(n_full, n_full))
        B = sp.block_diag([A, sp.csr_matrix((n_full - n_solid, n_full - n_solid))], format="csr") + extra
        out = B[free][:, free].tocsc()
        out.sort_indices()
        return out

    for scale in (1.0, 2.5):  # the second: new values on the remembered pattern
        vals = scale * rng.standard_normal(60)
        vals[1] = -vals[0]
        A_s = scale * A
        got = restrict_to_free(A_s, [(rows[:30], cols[:30], vals[:30]), (rows[30:], cols[30:], vals[30:])],
                               index)
        ref = scipy_way(A_s, vals)
        assert got.format == "csc" and got.shape == ref.shape
        assert np.array_equal(got.indptr, ref.indptr) and np.array_equal(got.indices, ref.indices)
        np.testing.assert_allclose(got.data, ref.data, rtol=1e-14, atol=1e-14)
    other = sp.csr_matrix(sp.eye(n_solid))  # another pattern, no triplets
    got = restrict_to_free(other, [], index)
    ref = sp.block_diag([other, sp.csr_matrix((n_full - n_solid, n_full - n_solid))], format="csr")[free][:, free]
    assert got.nnz == n_solid - 2 and abs(got - ref).max() == 0
