"""Calibration of the 3D model on receptances (the source's Section 4 for the 3D model).

The uncertain 3D inputs (log parameters, bounds in CALIBRATION_3D) are fitted to the bundle's
receptance channels with the Eq. 17-18 error, Phi = sum over channels of e^T Q e with
e = log10|H_data| - log10|H_model| and Q the extrema weights, by bounded least squares
(trust-region reflective) on the residual sqrt(Q) e with its exact Jacobian:
    A(w) u = f,  H = o^T u,  dH/dtheta = -(A^-1 o)^T (dK/dtheta + i w dC/dtheta) u

(A complex symmetric), so each frequency costs one factorisation for the residual and its
gradient together: the excitations and the observations are one multi-RHS solve. The matrix
derivatives dK/dtheta, dC/dtheta (theta = ln of the parameter) come from forward differences of
the assembled matrices on the same mesh, one assembly per parameter (exact up to rounding where
K is linear in the parameter, as for the moduli and the rail pads; first order in the step
1e-5 where it is not, as for the contact penalty in series with the pads and the Lysmer
dashpots ~ sqrt(E)).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from tz3d.compare import evidence as ev
from tz3d.compare.metrics import extrema_weights
from tz3d.fe3d import assemble_track_3d, transition_mesh
from tz3d.fe3d.mesh import build_geometry
from tz3d.fe3d.resolution import describe_resolution, resolved_band_hz, resolved_frequencies
from tz3d.layout import build_layout
from tz3d.measurements import Bundle
from tz3d.params import Site
from tz3d.solvers import solve_static
from tz3d.solvers.harmonic import linearised_matrices
from tz3d.solvers.linear import DynamicStiffness

# (section, key, lower, upper): the uncertain inputs of the 3D model (docs/model3d.md, calibration)
CALIBRATION_3D = (
    ("materials3d", "ballast_youngs_modulus_pa", 10e6, 500e6),
    ("materials3d", "sub_ballast_youngs_modulus_pa", 20e6, 1000e6),
    # fitted only when named (SOIL): the soil sets how far a wheel load spreads along the track
    # (the influence line that a bogie's loads add up on), but the receptances pin it weakly (two
    # bench runs on the viscous-spring bottom: 255 / 213 and 370 / 709 MPa for nearly the same
    # fit; over a fixed bottom a softer soil rings and the fit left it stiff; docs/model3d.md)
    ("materials3d", "soil_1_youngs_modulus_pa", 20e6, 2000e6),
    ("materials3d", "soil_2_youngs_modulus_pa", 30e6, 3000e6),
    ("solid3d", "under_sleeper_pad_stiffness_n_per_m", 10e6, 2000e6),
    ("ballasted", "rail_pad_stiffness_n_per_m", 10e6, 1000e6),  # source Table 4
    ("ballasted", "rail_pad_damping_ns_per_m", 5e3, 1000e3),  # source Table 4
    ("slab", "rail_pad_stiffness_n_per_m", 5e6, 1000e6),
    ("slab", "rail_pad_damping_ns_per_m", 2e3, 1000e3),
    ("solid3d", "slab_support_modulus_factor", 0.05, 20.0),
    # the top blocks ring on their pads (the slab receptance's second peak moves as the square root
    # of this modulus; Table 2's 0.25 MPa puts it at 62 Hz against the measured 90; docs/model3d.md)
    ("materials3d", "block_pad_youngs_modulus_pa", 0.025e6, 2.5e6),
)
SLAB_ONLY = {("slab", "rail_pad_stiffness_n_per_m"), ("slab", "rail_pad_damping_ns_per_m"),
             ("solid3d", "slab_support_modulus_factor"), ("materials3d", "block_pad_youngs_modulus_pa")}
SOIL = {("materials3d", "soil_1_youngs_modulus_pa"), ("materials3d", "soil_2_youngs_modulus_pa")}
BALLASTED_ONLY = {("ballasted", "rail_pad_stiffness_n_per_m"), ("ballasted", "rail_pad_damping_ns_per_m"),
                  ("solid3d", "under_sleeper_pad_stiffness_n_per_m")}
CALIBRATION_BAND_HZ = (20.0, 500.0)
CALIBRATION_FREQUENCIES_3D = 30  # log-spaced per channel inside the band and the channel's valid_hz
MATRIX_STEP = 1e-5  # forward-difference step in ln(parameter) of the matrix derivatives
# a fitted parameter is pinned by the data when its 95 % interval lies within this factor of
# the fitted value on both sides (rule set 2026-12-24, before any calibration was judged by it)
PINNED_FACTOR = 2.0
# the source's layer order (Table 2): the moduli grow with depth
LAYER_ORDER = ("ballast", "sub_ballast", "soil_1", "soil_2")


@dataclass(frozen=True)
class Parameter:
    section: str
    key: str
    lower: float
    upper: float
    tied: tuple[str, ...] = ()  # further inputs ("section.key") set to the same value (tie_layers)

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}"

    def value(self, site: Site) -> float:
        return float(getattr(getattr(site, self.section), self.key))

    def keys(self) -> tuple[tuple[str, str], ...]:
        """(section, key) of every input this parameter sets: its own, then the tied ones."""
        return ((self.section, self.key), *(tuple(t.split(".")) for t in self.tied))


def parameters_for(bundle: Bundle, names: tuple[str, ...] | None = None) -> list[Parameter]:
    """The parameters the bundle's receptances can inform (slab ones only with a slab-side
    channel, ballasted ones only with a ballasted one; the soil's only when named), or exactly
    ``names``."""
    all_ = [Parameter(*p) for p in CALIBRATION_3D]
    if names is not None:
        known = {p.name: p for p in all_}
        unknown = [n for n in names if n not in known]
        if unknown:
            raise ValueError(f"unknown 3D calibration parameter(s) {unknown}; allowed: {', '.join(known)}")
        return [known[n] for n in names]
    sides = {("slab" if c.excitation.get("sleeper", 1) < 0 else "ballasted")
             for c in bundle.of_kind("receptance") if "sleeper" in (c.excitation or {})}
    out = []
    for p in all_:
        if (p.section, p.key) in SOIL:
            continue
        if (p.section, p.key) in SLAB_ONLY and "slab" not in sides:
            continue
        if (p.section, p.key) in BALLASTED_ONLY and "ballasted" not in sides:
            continue
        out.append(p)
    return out


def site_with(site: Site, params: list[Parameter], x: np.ndarray) -> Site:
    """The site with parameter k set to exp(x[k])."""
    changes: dict[str, dict] = {}
    for p, v in zip(params, x, strict=True):
        for section, key in p.keys():
            changes.setdefault(section, {})[key] = float(math.exp(v))
    return site.replace(**changes)


@dataclass
class ReceptanceData:
    """The receptance channels on the rail points and frequencies the fit uses."""
    ids: list[str]
    exc_x: list[float]
    resp_x: list[float]
    pairs: list[tuple[int, int]]  # (response index, excitation index) per channel
    freqs: np.ndarray  # all frequencies fitted (union over channels)
    rows: list[np.ndarray]  # per channel: indices into freqs
    log_data: list[np.ndarray]
    weights: list[np.ndarray]  # sqrt of Eq. 18's Q


def receptance_data(site: Site, bundle: Bundle, n_freq: int = CALIBRATION_FREQUENCIES_3D,
                    band: tuple[float, float] = CALIBRATION_BAND_HZ) -> ReceptanceData:

    lay = build_layout(site)
    rec = bundle.of_kind("receptance")
    if not rec:
        raise ValueError(f"{bundle.path}: calibration needs receptance channels; the bundle has none")
    exc = sorted({lay.point_x(c.excitation) for c in rec})
    resp = sorted({lay.point_x(c.response) for c in rec})
    picks = []
    for c in rec:
        lo, hi = c.valid_hz if c.valid_hz else (c.x[0], c.x[-1])
        lo, hi = max(lo, band[0]), min(hi, band[1])
        inside = np.flatnonzero((c.x >= lo) & (c.x <= hi))
        if inside.size == 0:
            raise ValueError(f"{bundle.path}: channel {c.id!r} has no frequency in {lo:g}-{hi:g} Hz")
        k = np.unique(np.round(np.geomspace(1, inside.size, min(n_freq, inside.size))).astype(int) - 1)
        picks.append(inside[k])
    freqs = np.unique(np.concatenate([c.x[i] for c, i in zip(rec, picks, strict=True)]))
    out = ReceptanceData([c.id for c in rec], exc, resp, [], freqs, [], [], [])
    for c, i in zip(rec, picks, strict=True):
        out.pairs.append((resp.index(lay.point_x(c.response)), exc.index(lay.point_x(c.excitation))))
        out.rows.append(np.searchsorted(freqs, c.x[i]))
        logd = np.log10(c.y[i])
        out.log_data.append(logd)
        out.weights.append(np.sqrt(extrema_weights(logd)))
    return out


class Calibration3D:
    """Residual and exact Jacobian of the 3D receptance error on one mesh (``tmesh``)."""
    def __init__(self, site: Site, bundle: Bundle, params: list[Parameter], tmesh, data: ReceptanceData,
                 state=None) -> None:
        self.site, self.bundle, self.params, self.tmesh, self.data = site, bundle, params, tmesh, data
        self.state = state  # the gravity contact state (which elements are open): kept from the start
        self.factorisations = 0
        self.assemblies = 0
        self._last: tuple | None = None
        self._sweep: DynamicStiffness | None = None  # the last sweep: its pattern and analysis serve the next
        self.evaluated: dict[bytes, np.ndarray] = {}  # H at every x evaluated (x.tobytes())

    def system(self, x: np.ndarray):
        self.assemblies += 1
        return assemble_track_3d(site_with(self.site, self.params, x), tmesh=self.tmesh, geostatic=False)

    def _matrices(self, system):
        K, C, M = linearised_matrices(system, self.state)
        return K, C, M

    def solve(self, x: np.ndarray) -> tuple[np.ndarray, list, tuple]:
        """Complex H (response, frequency, excitation), per frequency the solutions u (n, n_exc)
        and adjoints lam (n, n_resp), and the matrices (K, C)."""

        system = self.system(x)
        K, C, M = self._matrices(system)
        n = system.n_dof
        F = system.rail.shape_matrix(self.data.exc_x, n).T.toarray()
        obs = system.rail.shape_matrix(self.data.resp_x, n)
        # the adjoint of a response point that is also an excitation point is that point's
        # solution (A is complex symmetric): only the other response points are solved for
        own = [self.data.exc_x.index(p) if p in self.data.exc_x else None for p in self.data.resp_x]
        extra = [r for r, e in enumerate(own) if e is None]
        rhs = np.hstack([F, obs[extra].T.toarray()]).astype(complex)
        H = np.empty((len(self.data.resp_x), self.data.freqs.size, F.shape[1]), dtype=complex)
        sols = []
        sweep = self._sweep = DynamicStiffness(K, C, M, system.backend, system.factor_precision, like=self._sweep)
        for k, f in enumerate(self.data.freqs):
            sol = sweep.factor(2 * math.pi * f).solve(rhs)
            self.factorisations += 1
            u = sol[:, :F.shape[1]]
            lam = np.stack([u[:, e] if e is not None else sol[:, F.shape[1] + extra.index(r)]
                            for r, e in enumerate(own)], axis=1)
            H[:, k, :] = obs @ u
            sols.append((u, lam))
        return H, sols, (K, C)

    def residual_of(self, H: np.ndarray) -> np.ndarray:
        parts = []
        d = self.data
        for (r, e), rows, logd, sw in zip(d.pairs, d.rows, d.log_data, d.weights, strict=True):
            parts.append(sw * (logd - np.log10(np.abs(H[r, rows, e]))))
        return np.concatenate(parts)

    def residual(self, x: np.ndarray) -> np.ndarray:
        H, sols, KC = self.solve(x)
        self._last = (x.copy(), H, sols, KC)
        self.evaluated[np.asarray(x, dtype=float).tobytes()] = H
        return self.residual_of(H)

    def matrix_derivatives(self, x: np.ndarray, K: sp.spmatrix, C: sp.spmatrix) -> list[tuple[sp.spmatrix, sp.spmatrix]]:
        """(dK/dtheta_k, dC/dtheta_k) per parameter, by forward differences of the assembly
        from (K, C) at ``x``."""
        out = []
        for k in range(len(self.params)):
            step = np.zeros_like(x)
            step[k] = MATRIX_STEP
            Kp, Cp, _ = self._matrices(self.system(x + step))
            out.append(((Kp - K) / MATRIX_STEP, (Cp - C) / MATRIX_STEP))
        return out

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        if self._last is None or not np.array_equal(self._last[0], x):
            self.residual(x)
        _, H, sols, (K, C) = self._last
        dA = self.matrix_derivatives(x, K, C)
        d = self.data
        n_p = len(self.params)
        dH = np.empty((n_p, *H.shape), dtype=complex)
        for k, f in enumerate(d.freqs):
            w = 2 * math.pi * f
            u, lam = sols[k]
            for j, (dK, dC) in enumerate(dA):
                dH[j, :, k, :] = -(lam.T @ (dK @ u + 1j * w * (dC @ u)))
        cols = []
        for j in range(n_p):
            parts = []
            for (r, e), rows, sw in zip(d.pairs, d.rows, d.weights, strict=True):
                h = H[r, rows, e]
                # d log10|H| = Re(dH / H) / ln 10; the residual is minus that, weighted
                parts.append(-sw * np.real(dH[j, r, rows, e] / h) / math.log(10))
            cols.append(np.concatenate(parts))
        return np.stack(cols, axis=1)


COARSE_MESH_M = 0.6  # the coarse-to-fine start: calibrate on this mesh first when the target is finer ...
FINE_ITERATIONS = 4  # ... then at most this many evaluations on the target mesh
FTOL = 1e-5  # least squares stops when a step lowers Phi by less than this share ...
# ... and the coarse stage at 1e-3: its optimum only starts the target mesh's fit, whose Phi
# differs from the coarse one's by far more (8.5 against 10.3 at the same parameters, the
# calibrate3d bench), so the coarse fit's last 0.1 % are not worth its evaluations
COARSE_FTOL = 1e-3


def calibrate_3d(site: Site, bundle: Bundle, *, names: tuple[str, ...] | None = None,
                 max_iterations: int = 12, n_freq: int = CALIBRATION_FREQUENCIES_3D, progress=None,
                 coarse_mesh_size: float | None = COARSE_MESH_M, fine_iterations: int = FINE_ITERATIONS,
                 band: tuple[float, float] | None = None) -> dict:
    """Fit the 3D inputs to the bundle's receptances; returns the summary (parameters and error
    before and after, iterations, runs, wall time) with the calibrated site under "site".

    Coarse to fine: when the target mesh (solid3d.mesh_size_m) is finer than ``coarse_mesh_size``
    (None: off), the
    fit runs there first (``max_iterations``; an evaluation costs about a sixth), and the
    target mesh refines from its optimum in at most ``fine_iterations`` evaluations (the
    parameters move little between the meshes: the receptances differ by a few per cent). The
    summary's ``coarse`` entry records the first stage. ``band``: the fitted frequencies (Hz;
    the source's 20-500 Hz of a hammer test; data from a model, such as the 2D model's
    receptances, may go lower, where the quasi-static stiffness shows). None: from 20 Hz up to
    what each stage's mesh resolves (fe3d/resolution.py), and a ValueError naming the layers
    when that is nothing; a band given is fitted as given, and the summary says when it goes
    beyond the mesh (``band_beyond_mesh``)."""
    target = build_geometry(site).mesh_size
    if coarse_mesh_size is None or target >= coarse_mesh_size - 1e-9:
        return _calibrate_on_mesh(site, bundle, names, max_iterations, n_freq, progress, band=band)
    t0 = time.perf_counter()
    coarse = _calibrate_on_mesh(site.replace(solid3d={"mesh_size_m": coarse_mesh_size}), bundle, names,
                                max_iterations, n_freq, progress, band=band, ftol=COARSE_FTOL)
    fine = _calibrate_on_mesh(site, bundle, names, fine_iterations, n_freq, progress,
                              start=coarse["site"], band=band)
    fine["parameters_before"] = coarse["parameters_before"]
    fine["coarse"] = {k: coarse[k] for k in ("mesh_size_m", "objective_before", "objective_after", "iterations",
                                             "factorisations", "parameters", "wall_time_s")}
    # "before" is the nominal site, evaluated on the coarse mesh only (the target mesh starts from
    # the coarse optimum: its error there is "objective_start_on_target_mesh")
    fine["objective_start_on_target_mesh"] = fine["objective_before"]
    for cid, c in fine["curves"].items():
        c["start_on_target_mesh"] = c["before"]
        c["before"] = coarse["curves"][cid]["before"]
    fine["objective_before"] = coarse["objective_before"]
    fine["iterations"] += coarse["iterations"]
    fine["jacobians"] += coarse["jacobians"]
    fine["factorisations"] += coarse["factorisations"]
    fine["assemblies"] += coarse["assemblies"]
    fine["wall_time_s"] = time.perf_counter() - t0
    return fine


def mesh_band(site: Site, tmesh, band: tuple[float, float] | None) -> tuple[tuple[float, float], float]:
    """The band a calibration on ``tmesh`` fits (``calibrate_3d``) and the highest frequency the
    mesh resolves."""
    resolved = resolved_band_hz(site, tmesh)
    if band is not None:
        return band, resolved
    lo, hi = CALIBRATION_BAND_HZ[0], min(CALIBRATION_BAND_HZ[1], resolved)
    if hi <= lo:
        raise ValueError(f"calibrate --model 3d: the {describe_resolution(site, tmesh)}; nothing of the "
                         f"{lo:g}-{CALIBRATION_BAND_HZ[1]:g} Hz band is resolved. Refine the mesh where it is coarsest "
                         "(solid3d.mesh_size_m, solid3d.mesh_max_size_m for the deep and lateral elements) or give "
                         "--band LO HI to fit beyond what the mesh resolves")
    return (lo, hi), resolved


def fitted_intervals(jac: np.ndarray, r: np.ndarray, data: ReceptanceData, params: list[Parameter],
                     x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[dict, list[str]]:
    """95 % intervals of the fitted parameters, from the Gauss-Newton covariance with each
    receptance channel counted as one observation at its own misfit (as the diagnosis counts a
    channel, compare/evidence.py: a model-form residual is smooth, its frequencies are not
    independent; here without the diagnosis's noise floor, the residual being in weighted log10
    units, not noise units), clipped to the bounds; and the parameters the data do not pin
    (interval beyond PINNED_FACTOR on either side). A direction the data do not see at all
    (a zero eigenvalue) has an unbounded variance, not the pseudo-inverse's zero."""
    sizes = [rows.size for rows in data.rows]
    starts = np.concatenate([[0], np.cumsum(sizes)])
    Jw = np.array(jac, dtype=float, copy=True)
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        rc = r[a:b]
        Jw[a:b] /= math.sqrt(max(float(rc @ rc), 1e-30))
    lam, V = np.linalg.eigh(Jw.T @ Jw)
    seen = lam > 1e-12 * max(float(lam.max()), 1e-300)
    var = (V[:, seen] ** 2) @ (1.0 / lam[seen]) + np.where((V[:, ~seen] ** 2).sum(axis=1) > 1e-12, np.inf, 0.0)
    sigma = np.sqrt(var)
    a, b = np.maximum(lo, x - ev.Z95 * sigma), np.minimum(hi, x + ev.Z95 * sigma)
    intervals = {p.name: [float(math.exp(u)), float(math.exp(v))] for p, u, v in zip(params, a, b, strict=True)}
    loose = [p.name for p, u, v, c in zip(params, a, b, x, strict=True)
             if c - u > math.log(PINNED_FACTOR) + 1e-12 or v - c > math.log(PINNED_FACTOR) + 1e-12]
    return intervals, loose


def layer_order(parameters: dict[str, float], intervals: dict[str, list[float]]) -> list[dict]:
    """Where the fitted moduli invert the source's order of the layers (a deeper layer softer
    than the one above it), and whether the data demand it (the two intervals do not overlap)."""
    out = []
    fitted = [m for m in LAYER_ORDER if f"materials3d.{m}_youngs_modulus_pa" in parameters]
    for upper, lower in zip(fitted[:-1], fitted[1:], strict=True):
        ku, kl = f"materials3d.{upper}_youngs_modulus_pa", f"materials3d.{lower}_youngs_modulus_pa"
        if parameters[kl] < parameters[ku]:
            out.append({"upper": upper, "lower": lower, "upper_pa": parameters[ku], "lower_pa": parameters[kl],
                        "demanded_by_data": bool(intervals[kl][1] < intervals[ku][0])})
    return out


def tie_layers(params: list[Parameter], inversions: list[dict]) -> list[Parameter]:
    """``params`` with each lower layer of ``inversions`` (layer_order's) tied to the layer above
    it: one modulus for both, the boundary of the source's order (a least-squares optimum outside
    the ordered set lies on it). The lower layer's parameter goes; the upper one sets both."""
    name = {m: f"materials3d.{m}_youngs_modulus_pa" for m in LAYER_ORDER}
    into = {name[i["lower"]]: name[i["upper"]] for i in inversions}
    for low in list(into):  # a chain (three layers inverted in a row): tie all to the top one
        while into[low] in into:
            into[low] = into[into[low]]
    out = []
    for p in params:
        if p.name in into:
            continue
        extra = tuple(t for q in params if into.get(q.name) == p.name for t in (q.name, *q.tied))
        out.append(dataclasses.replace(p, tied=p.tied + extra) if extra else p)
    return out


def _calibrate_on_mesh(site: Site, bundle: Bundle, names: tuple[str, ...] | None,
                       max_iterations: int, n_freq: int, progress, start: Site | None = None,
                       band: tuple[float, float] | None = None, ftol: float = FTOL) -> dict:
    """One least-squares fit on the site's mesh, from the parameters of ``start`` (default
    ``site``). Where it inverts the source's layer order and the data do not demand it (the
    two intervals overlap), the order is kept: the fit runs again with those layers tied
    (tie_layers), from its optimum, and the summary's ``layer_order_untied`` keeps the first fit."""
    t0 = time.perf_counter()
    tmesh = transition_mesh(site)
    band, resolved = mesh_band(site, tmesh, band)
    if progress:
        progress(f"calibrate 3D: {describe_resolution(site, tmesh)}; fitting {band[0]:g}-{band[1]:.0f} Hz")
    params = parameters_for(bundle, names)
    state = solve_static(assemble_track_3d(site, tmesh=tmesh))
    data = receptance_data(site, bundle, n_freq, band)
    out = _fit(site, bundle, params, tmesh, data, state, site if start is None else start, max_iterations, progress,
               ftol)
    loose = [i for i in out["layer_order_inverted"] if not i["demanded_by_data"]]
    if loose:
        if progress:
            progress("calibrate 3D: " + "; ".join(f"{i['lower']} fitted softer than {i['upper']}" for i in loose)
                     + ", which the data do not demand: fitting again with the order kept (the layers tied)")
        kept = _fit(site, bundle, tie_layers(params, loose), tmesh, data, state, out["site"], max_iterations, progress,
                    ftol)
        kept["layer_order_untied"] = {k: out[k] for k in ("objective_after", "parameters", "intervals",
                                                          "not_pinned", "layer_order_inverted", "iterations")}
        kept["objective_before"], kept["parameters_before"] = out["objective_before"], out["parameters_before"]
        for cid, c in kept["curves"].items():
            c["before"] = out["curves"][cid]["before"]
        for k in ("iterations", "jacobians", "factorisations", "assemblies"):
            kept[k] += out[k]
        out = kept
    out.update(mesh_size_m=tmesh.geometry.mesh_size, band_hz=list(band), resolved_hz=resolved,
               band_beyond_mesh=bool(band[1] > resolved * (1 + 1e-9)), resolution=resolved_frequencies(site, tmesh),
               wall_time_s=time.perf_counter() - t0)
    return out


def _fit(site: Site, bundle: Bundle, params: list[Parameter], tmesh, data: ReceptanceData, state, begin: Site,
         max_iterations: int, progress, ftol: float = FTOL) -> dict:
    """Bounded least squares of ``params`` from their values in ``begin``; the summary's fit part."""
    from scipy.optimize import least_squares

    x0 = np.array([math.log(min(max(p.value(begin), p.lower), p.upper)) for p in params])
    lo = np.array([math.log(p.lower) for p in params])
    hi = np.array([math.log(p.upper) for p in params])
    cal = Calibration3D(site, bundle, params, tmesh, data, state)
    calls = {"n": 0}
    first: dict = {}

    def fun(x):
        calls["n"] += 1
        r = cal.residual(x)
        if not first:  # least squares starts at x0: the "before" of the summary
            first.update(r=r, H=cal._last[1])
        if progress:
            progress(f"calibrate 3D: run {calls['n']}, Phi {float(r @ r):.4g}")
        return r

    res = least_squares(fun, x0, jac=cal.jacobian, bounds=(lo, hi), method="trf", x_scale=1.0,
                        max_nfev=max_iterations, xtol=1e-4, ftol=ftol)
    r0, H0 = first["r"], first["H"]
    # least squares returns a point it evaluated (its last may have been a rejected trial)
    H1 = cal.evaluated.get(np.asarray(res.x, dtype=float).tobytes())
    if H1 is None:
        cal.residual(res.x)
        H1 = cal._last[1]
    r1 = cal.residual_of(H1)
    curves = {}
    for cid, (r, e), rows in zip(data.ids, data.pairs, data.rows, strict=True):
        curves[cid] = {"frequency_hz": data.freqs[rows].tolist(), "before": np.abs(H0[r, rows, e]).tolist(),
                       "after": np.abs(H1[r, rows, e]).tolist()}
    new = dataclasses.replace(site_with(site, params, res.x), name=f"{site.name} (3D calibrated)")
    at_bound = [p.name for p, v in zip(params, res.x, strict=True) if min(v - math.log(p.lower),
                                                                           math.log(p.upper) - v) < 1e-3]
    intervals, loose = fitted_intervals(res.jac, r1, data, params, res.x, lo, hi)
    fitted, bounds, before = {}, {}, {}
    for p, v in zip(params, res.x, strict=True):  # a tied input is reported with the value it shares
        for name in (p.name, *p.tied):
            fitted[name], bounds[name] = float(math.exp(v)), [p.lower, p.upper]
            intervals[name] = intervals[p.name]
            section, key = name.split(".")
            before[name] = float(getattr(getattr(site, section), key))
            if p.name in loose and name not in loose:
                loose.append(name)
    return {"site": new, "model": "3d", "objective_before": float(r0 @ r0), "objective_after": float(r1 @ r1),
            "parameters_before": before, "parameters": fitted, "intervals": intervals, "not_pinned": loose,
            "layer_order_inverted": layer_order(fitted, intervals), "tied": {p.name: list(p.tied) for p in params
                                                                             if p.tied},
            "bounds": bounds, "at_bounds": at_bound,
            "iterations": int(res.nfev), "jacobians": int(res.njev), "factorisations": cal.factorisations,
            "assemblies": cal.assemblies, "frequencies": data.freqs.tolist(), "message": str(res.message),
            "curves": curves}


__all__ = ["CALIBRATION_3D", "Calibration3D", "calibrate_3d", "parameters_for", "receptance_data", "tie_layers"]
