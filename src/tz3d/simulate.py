"""The thin pipeline: site -> track system -> solver -> result schema.

``simulate_passby`` and ``compute_receptance`` are what the CLI, the settlement loop and the
comparison workflow call; they work for any model that assembles a TrackSystem.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
import xarray as xr

from tz3d.params import Site, default_site
from tz3d.params.models import model as model_entry
from tz3d.results.schema import annotate, run_metadata
from tz3d.solvers import harmonic_response, simulate_passby_system, solve_static, unilateral_dynamic_force
from tz3d.solvers.harmonic import reduced_harmonic_response
from tz3d.solvers.static import unilateral_static_force
from tz3d.system import TrackSystem
from tz3d.vehicle import build_irregularity, build_vehicle


def assemble(site: Site, model: str = "2d", *, progress=None) -> TrackSystem:
    """The site's TrackSystem from the model registry: "2d" (the reduced 2D model), "3d" (the 3D
    solid-FE model on the mesh solid3d.mesh_size_m)."""
    return model_entry(model).assemble(site, progress)


def midspan_x(system: TrackSystem) -> np.ndarray:
    lay = system.layout
    return np.array([lay.midspan_position(int(i)) for i in system.probes.sleeper])


def passby_span(site: Site) -> tuple[float, float]:
    """Leading-wheel x at the start and the end of a pass-by."""
    v = site.vehicle
    span = 2 * v.wheelbase_m + v.bogie_gap_m
    start = site.layout.ballasted_length_m - site.analysis.lead_in_m - span
    end = -site.layout.slab_length_m + site.analysis.lead_out_m
    return start, end


def simulate_passby(site: Site, model: str = "2d", *, system: TrackSystem | None = None,
                    dt: float | None = None, x_lead_end: float | None = None,
                    progress: Callable[[int, int], None] | None = None, frames: int = 0,
                    rail_points: tuple[float, ...] = (), reuse=None,
                    log: Callable[[str], None] | None = None) -> xr.Dataset:
    """One pass-by of the two bogies from the ballasted to the slab side; result schema Dataset.

    ``x_lead_end`` stops the run early (leading-wheel x); default: ``lead_out_m`` before the
    slab-side rail end. ``rail_points`` (x in m) adds the rail displacement and moment there
    (``rail_displacement_at_point``, ``rail_bending_moment_at_point``, coordinate ``point_x``),
    for sensors given by x rather than by sleeper. The 3D model adds the sleeper-centre
    displacement, the element stresses p_ini, q_ini, p_am, q_am of the geomaterials and, with
    ``frames`` > 0, that many snapshots of the nodal displacement increment (for renders).
    ``reuse`` (``newmark.PassbyReuse``) keeps the time integration's set-up for the next pass-by
    over the same matrices (the 3D settlement loop). With solid3d.reduction the 3D pass-by runs
    on the reduced-order model (fe3d/reduction.py), built once for the full ``system``; ``log``
    (a message callable) hears when its check asks for the pass-by again on a richer basis.
    """
    t0 = time.perf_counter()
    system = assemble(site, model) if system is None else system
    vehicle = build_vehicle(site)
    irr = build_irregularity(site)
    x_start, x_end = passby_span(site)
    x_end = x_end if x_lead_end is None else max(x_end, x_lead_end)
    a = site.analysis
    dt = system.time_step_s if dt is None else dt

    def integrate(s: TrackSystem, *, observe=None, observe_acc=None, progress=None, on_step=None, reuse=None):
        return simulate_passby_system(s, vehicle, irr, x_lead_start=x_start, x_lead_end=x_end, dt=dt,
                                      beta=a.newmark_beta, gamma=a.newmark_gamma,
                                      rho_inf=s.spectral_radius_infinity, observe=observe, observe_acc=observe_acc,
                                      progress=progress, on_step=on_step, reuse=reuse)

    entry = model_entry(model)
    if entry.passby_system is not None:  # the 3D model's reduced-order pass-by (solid3d.reduction)
        system = entry.passby_system(site, system)
    while True:  # once, unless a reduced model's check asks for the pass-by again on a richer basis
        observe, sel, at_points, observer, u_gravity = _observation(site, system, rail_points, frames, x_start - x_end,
                                                                    dt)
        h = integrate(system, observe=observe, observe_acc=sel, progress=progress, on_step=observer, reuse=reuse)
        if entry.passby_check is None or (richer := entry.passby_check(system, observer, dt)) is None:
            break
        if log is not None:
            estimate = observer.attrs.get("reduction_check_estimate", float("nan"))
            log(f"{model} pass-by: the reduced-order check estimates {estimate:.2%} of the largest displacement "
                f"change missed (tolerance {observer.attrs.get('reduction_check_tolerance', float('nan')):.2%}): "
                "the basis is enriched and the pass-by runs again")
        system = richer
    pr = system.probes
    n = system.n_dof
    ns = pr.sleeper.size
    points = np.asarray(rail_points, dtype=float)
    n_own = observe.shape[0] - (observer.rows.shape[0] if observer is not None else 0)
    o = h.observed
    parts = {name: o[:, k * ns:(k + 1) * ns] for k, name in enumerate(
        ["sleeper_displacement", "rail_displacement", "rail_displacement_midspan",
         "rail_bending_moment", "rail_bending_moment_midspan"])}
    uni = system.unilateral
    fsb = unilateral_dynamic_force(h.unilateral_d, h.unilateral_v, uni.stiffness, uni.damping, uni.gap)
    force = np.full((h.time.size, ns), np.nan)
    numbers, S = uni.per_sleeper()
    force[:, np.searchsorted(pr.sleeper, numbers)] = (S @ fsb.T).T
    dims = ("time", "sleeper")
    ds = xr.Dataset(
        {**{k: (dims, v) for k, v in parts.items()},
         "sleeper_acceleration": (dims, h.accel_observed),
         "sleeper_ballast_force": (dims, force),
         "wheel_rail_force": (("time", "wheel"), h.wheel_rail_force),
         "wheel_position": (("time", "wheel"), h.wheel_x),
         **_gravity_state(system, observe[:5 * ns], u_gravity, ns)},
        coords={"time": h.time, "sleeper": pr.sleeper, "wheel": np.arange(1, 5),
                "x": ("sleeper", pr.sleeper_x)},
    )
    npt = points.size
    if npt:
        g = at_points @ u_gravity
        ds = ds.assign({
            "rail_displacement_at_point": (("time", "point"), o[:, 5 * ns:5 * ns + npt]),
            "rail_bending_moment_at_point": (("time", "point"), o[:, 5 * ns + npt:5 * ns + 2 * npt]),
            "static_rail_displacement_at_point": (("point",), g[:npt]),
            "static_rail_bending_moment_at_point": (("point",), g[npt:])}).assign_coords(point_x=("point", points))
    if observer is not None:
        ds = ds.merge(observer.fields(h.time, o[:, n_own:]))
    ds.attrs.update(run_metadata(
        model, site.digest(), time.perf_counter() - t0, n + 8, h.time.size - 1, kind="passby",
        dt_s=dt, travel_m=x_start - x_end, speed_m_per_s=site.vehicle.speed_m_per_s,
        axle_load_kg=site.vehicle.axle_load_kg, site_name=site.name,
        newton_iterations=h.newton_iterations, unsettled_contact_steps=h.unsettled_contact_steps,
        held_contact_steps=h.held_contact_steps,
        solver_wall_time_s=h.wall_time_s,
        step_loop_wall_time_s=h.step_loop_wall_time_s,
        initial_state="static equilibrium under gravity with the vehicle at its start position",
        **(observer.attrs if observer is not None else {})))
    return annotate(ds)


def _observation(site: Site, system: TrackSystem, rail_points, frames: int, travel_m: float, dt: float):
    """A pass-by's observation rows over ``system``'s dofs (the sleepers, the rail at the sleepers
    and midspans, ``rail_points``, then the model's observer's rows), the sleepers' selector,
    the rail points' rows, the model's observer and the gravity state."""
    pr = system.probes
    n = system.n_dof
    ns = pr.sleeper.size
    rail = system.rail
    mid = midspan_x(system)
    sel = sp.csr_matrix((np.ones(ns), (np.arange(ns), pr.sleeper_dof)), shape=(ns, n))
    points = np.asarray(rail_points, dtype=float)
    at_points = sp.vstack([rail.shape_matrix(points, n), rail.moment_matrix(points, n)]).tocsr() if points.size \
        else sp.csr_matrix((0, n))
    observe = sp.vstack([sel, rail.shape_matrix(pr.sleeper_x, n), rail.shape_matrix(mid, n),
                         rail.moment_matrix(pr.sleeper_x, n), rail.moment_matrix(mid, n), at_points]).tocsr()
    u_gravity = solve_static(system).u
    observer = None
    if system.passby_observer is not None:  # the model's extra outputs (3D: stresses, frames)
        n_steps = int(np.ceil(travel_m / (site.vehicle.speed_m_per_s * dt) - 1e-9))
        observer = system.passby_observer(system, u_gravity, n_steps, frames)
        observe = sp.vstack([observe, observer.rows]).tocsr()
    return observe, sel, at_points, observer, u_gravity


GRAVITY_STATE_OF = ("sleeper_displacement", "rail_displacement", "rail_displacement_midspan",
                    "rail_bending_moment", "rail_bending_moment_midspan")


def _gravity_state(system: TrackSystem, observe: sp.csr_matrix, u_gravity: np.ndarray, ns: int) -> dict:
    """``static_<name>``: each observed quantity in the track loaded by its own weight, before the
    train (the zero of a field sensor); with the sleeper-ballast force of that state."""
    o = observe @ u_gravity
    out = {f"static_{name}": (("sleeper",), o[k * ns:(k + 1) * ns]) for k, name in enumerate(GRAVITY_STATE_OF)}
    uni = system.unilateral
    d = uni.selector(system.n_dof).T @ u_gravity
    numbers, S = uni.per_sleeper()
    force = np.full(ns, np.nan)
    force[np.searchsorted(system.probes.sleeper, numbers)] = S @ unilateral_static_force(d, uni.stiffness, uni.gap)
    out["static_sleeper_ballast_force"] = (("sleeper",), force)
    return out


def train_induced(ds: xr.Dataset, name: str) -> xr.DataArray:
    """A pass-by variable as field sensors record it: the change from the track loaded by its
    own weight just before the train (``static_<name>``); accelerations and wheel-rail forces
    are zero there and returned as they are."""
    static = f"static_{name}"
    return ds[name] - ds[static] if static in ds else ds[name]


def compute_static(site: Site, model: str = "2d", *, system: TrackSystem | None = None,
                   progress=None) -> xr.Dataset:
    """The gravity state (initial state of every run): sleeper and rail displacements; for the
    3D model also the displacement of every node and p_ini, q_ini of every element."""
    t0 = time.perf_counter()
    system = assemble(site, model, progress=progress) if system is None else system
    st = solve_static(system)
    pr = system.probes
    n = system.n_dof
    data = {"static_sleeper_displacement": (("sleeper",), st.u[pr.sleeper_dof]),
            "static_rail_displacement": (("sleeper",), system.rail.shape_matrix(pr.sleeper_x, n) @ st.u)}
    coords = {"sleeper": pr.sleeper, "x": ("sleeper", pr.sleeper_x)}
    extra = {}
    if (more := model_entry(model).static_fields) is not None:  # the 3D model: nodes and elements
        fields, more_coords, extra = more(system, st.u)
        data.update(fields)
        coords.update(more_coords)
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update(run_metadata(model, site.digest(), time.perf_counter() - t0, n, 0, kind="static",
                                 site_name=site.name, contact_iterations=st.iterations,
                                 open_contacts=int((~st.closed).sum()), **extra))
    return annotate(ds)


def frequencies(site: Site, model: str = "2d") -> np.ndarray:
    """The model's receptance sweep (its registry entry's): uniform steps for the 2D model,
    ``solid3d.receptance_points`` log-spaced frequencies for the 3D model."""
    return model_entry(model).frequencies(site)


def compute_receptance(site: Site, at: int, model: str = "2d", *, system: TrackSystem | None = None,
                       freqs: np.ndarray | None = None, excitation: str = "midspan",
                       progress: Callable[[int, int], None] | None = None, method: str = "auto",
                       transfer: tuple[tuple[int, str], ...] = ()) -> xr.Dataset:
    """Point receptance at the midspan next to sleeper ``at`` (or its rail seat), cross
    receptance at the rail seat, and force transmissibility to every sleeper-ballast spring.
    ``transfer``: more responses on the rail, (sleeper, "railseat" | "midspan") each, named
    "<at>_s<sleeper>" (a track-decay-rate test's transfer receptances).

    ``method``: "direct" (one factorisation per frequency), "reduced" (a reduced-order model
    from a few factorisations, checked against direct solves: solvers/harmonic.py), or "auto":
    reduced where the model's entry asks for it (the 3D model: above ``reduced_sweep_from``
    frequencies), direct otherwise."""
    t0 = time.perf_counter()
    system = assemble(site, model) if system is None else system
    freqs = frequencies(site, model) if freqs is None else np.asarray(freqs, dtype=float)
    lay = system.layout
    x_mid = lay.midspan_position(at)
    x_seat = lay.sleeper_position(at)
    x_exc = x_mid if excitation == "midspan" else x_seat
    n = system.n_dof
    rail = system.rail
    force = np.asarray(rail.shape_matrix([x_exc], n).todense()).ravel()
    uni = system.unilateral
    B = uni.selector(n)
    rail_x = [x_exc, x_seat, x_mid, *[lay.point_x({"sleeper": k, "at": where}) for k, where in transfer]]
    observe = sp.vstack([rail.shape_matrix(rail_x, n), B.T]).tocsr()
    state = solve_static(system)
    if method not in ("auto", "direct", "reduced"):
        raise ValueError(f"method = {method!r}; allowed: auto, direct, reduced")
    threshold = model_entry(model).reduced_sweep_from
    reduced = method == "reduced" or (method == "auto" and threshold is not None and freqs.size > threshold)
    rom_attrs = {}
    if reduced:
        H, info = reduced_harmonic_response(system, freqs, force, observe, state, check_rows=slice(0, len(rail_x)),
                                            progress=progress)
        rom_attrs = {"sweep": "reduced-order model", "rom_expansion_hz": info.expansion_hz,
                     "rom_check_hz": info.check_hz, "rom_check_error": info.check_error,
                     "rom_basis_size": info.basis_size, "factorisations": info.factorisations}
    else:
        H = harmonic_response(system, freqs, force, observe, state, progress=progress)
        rom_attrs = {"sweep": "direct", "factorisations": int(freqs.size)}
    w = 2 * np.pi * freqs
    kc = np.where(state.closed, 1.0, 0.0)[:, None]
    numbers, S = uni.per_sleeper()
    nr = len(rail_x)
    trans = S @ (kc * (uni.stiffness[:, None] + 1j * w[None, :] * uni.damping[:, None]) * H[nr:])  # Eq. 19
    names = ["point", "cross_railseat", "midspan", *[f"{where}_s{k}" for k, where in transfer]]
    ds = xr.Dataset(
        {"receptance_magnitude": (("response", "frequency"), np.abs(H[:nr])),
         "receptance_phase": (("response", "frequency"), np.angle(H[:nr])),
         "force_transmissibility": (("sleeper", "frequency"), np.abs(trans))},
        coords={"frequency": freqs, "response": names,
                "sleeper": numbers,
                "response_x": ("response", rail_x)},
    )
    ds.attrs.update(run_metadata(model, site.digest(), time.perf_counter() - t0, n, freqs.size,
                                 kind="receptance", at_sleeper=int(at), excitation=excitation,
                                 excitation_x_m=x_exc, site_name=site.name, **rom_attrs))
    if (resolution := model_entry(model).resolution) is not None:  # beyond it, the mesh's own dispersion
        ds.attrs["resolved_hz"], ds.attrs["resolution"] = resolution(site, system)
    return annotate(ds)


def compile_kernels() -> None:
    """Compile the 2D time-step kernel (solvers/newmark_kernel.py) and write its cache, with a
    few steps of the default site's pass-by; ``make`` runs it once at install."""
    site = default_site()
    simulate_passby(site, dt=2e-3, x_lead_end=passby_span(site)[0] - 0.05)
