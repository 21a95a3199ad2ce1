"""The 3D track against the 2D one and the source's receptance bands."""

import numpy as np
import pytest

pytest.importorskip("skfem")

from tz3d.params import default_site  # noqa: E402
from tz3d.reports.runs import receptance_peaks  # noqa: E402
from tz3d.simulate import assemble, compute_receptance  # noqa: E402
from tz3d.solvers import rail_point_load, solve_static  # noqa: E402


def wheel_deflection(system, site, at):
    """Rail deflection under one static wheel load above sleeper ``at`` (gravity state removed)."""
    x = system.layout.sleeper_position(at)
    u0 = solve_static(system).u
    u1 = solve_static(system, rail_point_load(system, [x], [site.wheel_load_n])).u
    return float((system.rail.shape_matrix([x], system.n_dof) @ (u1 - u0))[0])


@pytest.mark.slow  # 26 s at the default mesh; the default suite's 3D checks use small meshes
def test_3d_static_rail_deflection_within_30_percent_of_2d(mesh_cache):
    site = default_site()
    w3 = wheel_deflection(assemble(site, "3d"), site, 24)
    w2 = wheel_deflection(assemble(site, "2d"), site, 24)
    print(f"rail deflection under a {site.wheel_load_n / 1e3:.1f} kN wheel at sleeper 24: "
          f"3D {w3 * 1e3:.3f} mm, 2D {w2 * 1e3:.3f} mm ({(w3 / w2 - 1) * 100:+.1f} %)")
    assert w3 == pytest.approx(w2, rel=0.30)


def _ballasted_peaks(site, at, mesh_size, freqs):
    """``mesh_size``: None for the site's own mesh."""
    meshed = site if mesh_size is None else site.replace(solid3d={"mesh_size_m": mesh_size})
    ds = compute_receptance(site, at, "3d", system=assemble(meshed, "3d"), freqs=freqs)
    mag = ds.receptance_magnitude.sel(response="point").values
    return receptance_peaks(freqs, mag), mag


# slow (33 s): 45 complex factorisations; make test-slow
@pytest.mark.slow
def test_3d_ballasted_receptance_peaks_in_the_source_bands(mesh_cache):
    """Track-on-foundation resonance 20-80 Hz and rail-on-pad resonance 250-350 Hz (physics page:
    measured 30 and 290 Hz, 2D model 40 and 290 Hz), on a shortened transition."""
    site = default_site().replace(
        layout={"ballasted_length_m": 14.4, "slab_length_m": 2.4},
        analysis={"lead_in_m": 0.5, "lead_out_m": 0.5},
        solid3d={"lateral_extent_m": 4.0, "soil_1_thickness_m": 1.5, "soil_2_thickness_m": 2.5})
    freqs = np.unique(np.round(np.geomspace(15, 450, 22)))
    peaks, mag = _ballasted_peaks(site, 12, 0.3, freqs)
    print("3D ballasted receptance peaks [Hz]:", peaks)
    assert any(20 <= p <= 80 for p in peaks)
    assert any(250 <= p <= 350 for p in peaks)
    band = (freqs >= 250) & (freqs <= 350)
    assert mag[band].max() > 2 * mag[(freqs > 150) & (freqs < 200)].min()  # a real resonance, not a ripple


@pytest.mark.slow
def test_3d_receptance_on_the_default_transition(mesh_cache):
    site = default_site()
    freqs = np.unique(np.round(np.geomspace(5, 500, 45)))
    peaks, _ = _ballasted_peaks(site, 24, None, freqs)
    print("3D default-mesh ballasted receptance peaks [Hz]:", peaks)
    assert any(20 <= p <= 80 for p in peaks)
    assert any(250 <= p <= 350 for p in peaks)


def test_dense_3d_receptance_by_reduced_order_matches_direct_solves(mesh_cache):
    """200 frequencies from a few factorisations (solvers/harmonic.py) against direct solves at
    frequencies the reduced model did not use: below 2 % in magnitude (issue 12, item 2)."""
    site = default_site().replace(
        layout={"ballasted_length_m": 7.2, "slab_length_m": 2.4}, analysis={"lead_in_m": 0.5, "lead_out_m": 0.5},
        solid3d={"lateral_extent_m": 3.0, "soil_1_thickness_m": 1.0, "soil_2_thickness_m": 1.0})
    system = assemble(site.replace(solid3d={"mesh_size_m": 0.6}), "3d")
    freqs = np.geomspace(5.0, 500.0, 200)
    ds = compute_receptance(site, 6, "3d", system=system, freqs=freqs)
    assert ds.attrs["sweep"] == "reduced-order model" and ds.attrs["factorisations"] < 60
    used = set(ds.attrs["rom_expansion_hz"]) | set(ds.attrs["rom_check_hz"])
    check = [f for f in freqs[7::40] if f not in used]
    direct = compute_receptance(site, 6, "3d", system=system, freqs=np.array(check), method="direct")
    for resp in ("point", "cross_railseat"):
        a = ds.receptance_magnitude.sel(response=resp).sel(frequency=check).values
        b = direct.receptance_magnitude.sel(response=resp).values
        assert np.max(np.abs(a / b - 1)) < 0.02, (resp, check, a / b - 1)
    assert ds.attrs["rom_check_error"] < 0.01


def test_hysteretic_soil_damping_in_the_harmonic_solves(mesh_cache):
    """solid3d.soil_hysteretic_damping_ratio: A(w) = K + i H + i w C - w^2 M with H = 2 xi K of
    the geomaterials. At one frequency w0 it equals a viscous damper H / w0 (direct solves, to
    1e-9); it damps the track resonance; the reduced-order sweep carries it (against direct
    solves, 2 %); and at 0 the system is the one without it."""
    import dataclasses

    from tz3d.solvers.harmonic import harmonic_response

    site = default_site().replace(
        layout={"ballasted_length_m": 7.2, "slab_length_m": 2.4}, analysis={"lead_in_m": 0.5, "lead_out_m": 0.5},
        solid3d={"lateral_extent_m": 3.0, "soil_1_thickness_m": 1.0, "soil_2_thickness_m": 1.0, "mesh_size_m": 0.6})
    plain = assemble(site, "3d")
    assert plain.H is None
    hyst = assemble(site.replace(solid3d={"soil_hysteretic_damping_ratio": 0.04}), "3d")
    w0 = 2 * np.pi * 40.0
    lay = hyst.layout
    force = np.asarray(hyst.rail.shape_matrix([lay.midspan_position(6)], hyst.n_dof).todense()).ravel()
    observe = hyst.rail.shape_matrix([lay.midspan_position(6)], hyst.n_dof)
    a = harmonic_response(hyst, [40.0], force, observe)
    b = harmonic_response(dataclasses.replace(plain, C=plain.C + hyst.H / w0), [40.0], force, observe)
    assert np.allclose(a, b, rtol=1e-9, atol=0)
    freqs = np.geomspace(10.0, 200.0, 48)
    with_h = compute_receptance(site, 6, "3d", system=hyst, freqs=freqs)
    without = compute_receptance(site, 6, "3d", system=plain, freqs=freqs)
    mh, m0 = (d.receptance_magnitude.sel(response="point").values for d in (with_h, without))
    assert mh.max() < 0.95 * m0.max()  # the resonance damped
    check = freqs[[7, 25, 40]]
    direct = compute_receptance(site, 6, "3d", system=hyst, freqs=check, method="direct")
    assert np.max(np.abs(with_h.receptance_magnitude.sel(response="point").sel(frequency=check).values
                         / direct.receptance_magnitude.sel(response="point").values - 1)) < 0.02
