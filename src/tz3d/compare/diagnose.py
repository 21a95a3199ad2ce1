"""Which physical effect is the model missing? Fit every effect of the catalogue, keep the
significant ones.

1. Baseline: the uncertain nominal parameters (nuisance factors) are fitted on their own, so a
   mis-calibrated baseline is not taken for a missing effect.
2. Each candidate kind (independently, in parallel on Dask): screen its possible locations with
   one or two runs each (linear in the effect's magnitude), then refine its parameters jointly
   with the nuisance factors the data is most sensitive to (bounded least squares).
3. Significance: the candidate must explain a real share of the baseline's misfit above the
   noise floor, after a penalty per fitted parameter (docs/diagnosis.md).
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.optimize import least_squares

from tz3d.compare.candidates import PROPOSERS, Proposal
from tz3d.compare.objective import NUISANCE_BOUNDS, Nuisance, Objective, nuisance_keys, prior_residual
from tz3d.compare.predict import Fidelity, site_for_bundle
from tz3d.measurements import Bundle, read_bundle
from tz3d.params import Effect, Site

TOP_NUISANCE = 2  # nuisance factors refitted alongside each candidate: the most sensitive ...
TOP_MOVED = 2  # ... and those the baseline fit moved furthest from nominal
PENALTY_PER_PARAMETER = 0.25  # J (noise variances) charged per fitted effect parameter
MIN_EXCESS_SHARE = 0.3  # share of the baseline's misfit above the noise floor a candidate must explain
MIN_DELTA_J = 2.0  # ... and at least this much misfit (two channels' worth of noise variance)
NOISE_FLOOR = 1.0  # J per channel of a model exact to the noise
DIAGNOSIS_FIDELITY = Fidelity(dt=2e-3, max_frequencies=80, settlement=False)
TIME_ONLY = ("wheel_out_of_roundness", "rail_irregularity")  # effects invisible in a hammer test


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class Fit:
    kind: str
    parameters: dict
    J: float
    per_channel: dict[str, float]
    nuisance: dict[str, float]
    n_parameters: int
    evaluations: int
    wall_time_s: float
    location: str = ""
    message: str = ""
    J_data: float = float("nan")  # data misfit alone (J includes the nuisance prior)
    error: float = float("nan")
    significant: bool = False
    explains: list[str] = field(default_factory=list)
    alternative_to: str | None = None  # a better-ranked significant effect explaining the same channels


class _NuisanceResidual:
    """Picklable residual of the nuisance factors (for parallel Jacobian columns)."""

    def __init__(self, site: Site, obj: Objective, keys: tuple[str, ...]) -> None:
        self.site, self.obj, self.keys = site, obj, keys

    def __call__(self, v: np.ndarray) -> np.ndarray:
        return np.concatenate([self.obj.residual(Nuisance(self.keys, v).apply(self.site)), prior_residual(v)])


def fit_baseline(site: Site, obj: Objective, client=None) -> tuple[Nuisance, Fit, np.ndarray]:
    """Nuisance factors alone: first on the receptances (cheap, no pass-by), then on all channels
    (its finite-difference Jacobian columns in parallel)."""
    from tz3d.compare.parallel import forward_difference_jacobian

    t0 = time.perf_counter()
    keys = nuisance_keys(site)
    lo, hi = math.log(NUISANCE_BOUNDS[0]), math.log(NUISANCE_BOUNDS[1])
    bounds = (np.full(len(keys), lo), np.full(len(keys), hi))
    x = np.zeros(len(keys))
    rec = Objective(obj.bundle, obj.fidelity, obj.model, kinds=("receptance",))
    if rec.n_channels:
        res = least_squares(_NuisanceResidual(site, rec, keys), x, bounds=bounds, diff_step=0.03, max_nfev=12,
                            x_scale=0.2)
        x = res.x
    fun = _NuisanceResidual(site, obj, keys)
    runs = {"n": 0}

    def jac(v: np.ndarray) -> np.ndarray:
        runs["n"] += v.size
        return forward_difference_jacobian(fun, v, fun(v), 0.03, bounds[1], client)

    res = least_squares(fun, x, jac=jac, bounds=bounds, max_nfev=4, x_scale=0.2)
    nuis = Nuisance(keys, res.x)
    sens = np.linalg.norm(res.jac, axis=0)
    r = fun(res.x)
    J = float(r @ r)  # data misfit plus the nuisance prior
    fit = Fit("baseline", {}, J, obj.split(r[:-len(keys)]), nuis.factors(), len(keys),
              obj.evaluations + rec.evaluations + runs["n"], time.perf_counter() - t0,
              message=f"least squares: {res.message}", J_data=float(r[:-len(keys)] @ r[:-len(keys)]))
    return nuis, fit, sens


def _screen(obj: Objective, site: Site, r_base: np.ndarray, prop: Proposal) -> tuple[float, np.ndarray]:
    """Estimated J and a start theta for one proposal."""
    if not prop.basis:
        r = obj.residual(site.with_effects(prop.build(prop.theta0)), fixed_shift=True)
        return float(r @ r), prop.theta0
    deltas = np.stack([obj.residual(site.with_effects(prop.build(th)), fixed_shift=True) - r_base
                       for th in prop.basis], axis=1)
    from scipy.optimize import lsq_linear

    lo, hi = prop.coef_bounds
    sol = lsq_linear(deltas, -r_base, bounds=(np.full(deltas.shape[1], lo), np.full(deltas.shape[1], hi)))
    J = float(np.sum((r_base + deltas @ sol.x) ** 2))
    return J, prop.start_from(sol.x)


def periodic_wavelengths(obj: Objective, site: Site, n: int = 3) -> list[float]:
    """Wavelengths v / f of the strongest periodic content (5-150 Hz) of the time-history
    residuals: where a wheel defect would put its frequency."""
    r = obj.residual(site)
    k = 0
    f_grid = np.arange(5.0, 150.0, 0.25)
    power = np.zeros(f_grid.size)
    for c in obj.channels:
        m = obj._size(c)
        if c.kind == "time_history":
            res = r[k:k + m]
            dt = float(np.median(np.diff(c.x)))
            spec = np.abs(np.fft.rfft((res - res.mean()) * np.hanning(res.size))) ** 2
            f = np.fft.rfftfreq(res.size, dt)
            power += np.interp(f_grid, f, spec / (spec.sum() or 1.0))
        k += m
    v = site.vehicle.speed_m_per_s
    peaks = []
    for i in np.argsort(-power):
        if all(abs(f_grid[i] - p) > 2.0 for p in peaks):
            peaks.append(float(f_grid[i]))
        if len(peaks) == n:
            break
    return [v / p for p in peaks]


def fit_candidate(kind: str, site: Site, bundle: Bundle, baseline: Nuisance, sensitivity: np.ndarray,
                  fidelity: Fidelity, max_nfev: int = 8, n_refine: int = 2) -> Fit:
    """Fit one effect kind (with nuisance) to the bundle."""
    t0 = time.perf_counter()
    obj = Objective(bundle, fidelity)
    base_site = baseline.apply(site)
    props = PROPOSERS[kind](site, bundle)
    if kind == "wheel_out_of_roundness":
        from tz3d.compare.candidates import wheel_out_of_roundness

        props = wheel_out_of_roundness(site, bundle, periodic_wavelengths(obj, base_site))
    if not props:
        return Fit(kind, {}, float("inf"), {}, {}, 0, 0, 0.0, message="already part of the model")
    # screening: effects a hammer test cannot see are screened on the time histories alone
    scr = Objective(bundle, fidelity, kinds=("time_history",)) if kind in TIME_ONLY else obj
    r_base = scr.residual(base_site)  # also fixes the alignment shifts for the screening
    screened = sorted(((*_screen(scr, base_site, r_base, p), k) for k, p in enumerate(props)),
                      key=lambda t: t[0])
    # refit the factors the data is most sensitive to and those the baseline moved most (they
    # may be compensating for the very effect fitted here)
    moved = np.argsort(-np.abs(baseline.log_factors))[:TOP_MOVED]
    top = np.unique(np.concatenate([np.argsort(-sensitivity)[:TOP_NUISANCE], moved]))
    keys = baseline.keys
    best: Fit | None = None
    chosen = [screened[0]]
    family = props[screened[0][2]].family
    for cand in screened[1:]:
        if len(chosen) >= n_refine:
            break
        same_family = family is not None and props[cand[2]].family == family
        close = cand[0] <= screened[0][0] + 0.2 * (r_base @ r_base - screened[0][0]) + 1.0
        if same_family or (close and family is None):
            chosen.append(cand)  # another variant at the same place (e.g. the spot's extent)
    for _j_est, theta0, k in chosen:
        prop = props[k]
        theta0 = np.clip(theta0, prop.lower, prop.upper)
        n_th = theta0.size
        lo = np.concatenate([prop.lower, np.full(top.size, math.log(NUISANCE_BOUNDS[0]))])
        hi = np.concatenate([prop.upper, np.full(top.size, math.log(NUISANCE_BOUNDS[1]))])
        x0 = np.concatenate([theta0, baseline.log_factors[top]])
        x0 = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))

        def site_of(x: np.ndarray, prop=prop, n_th=n_th) -> Site:
            lf = baseline.log_factors.copy()
            lf[top] = x[n_th:]
            return Nuisance(keys, lf).apply(site).with_effects(prop.build(x[:n_th]))

        def fun(x: np.ndarray, site_of=site_of, n_th=n_th) -> np.ndarray:
            lf = baseline.log_factors.copy()
            lf[top] = x[n_th:]
            return np.concatenate([obj.residual(site_of(x)), prior_residual(lf)])

        span = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
        res = least_squares(fun, x0, bounds=(lo, hi), diff_step=0.01, max_nfev=max_nfev, x_scale=0.1 * span)
        r = fun(res.x)
        J = float(r @ r)
        if best is None or J < best.J:
            eff = prop.build(res.x[:n_th])
            lf = baseline.log_factors.copy()
            lf[top] = res.x[n_th:]
            best = Fit(kind, eff.to_dict(), J, obj.split(r[:-len(keys)]), Nuisance(keys, lf).factors(), n_th,
                       obj.evaluations, 0.0, location=prop.label,
                       message=f"screened {len(props)} proposals; refined {prop.label}: {res.message}",
                       J_data=float(r[:-len(keys)] @ r[:-len(keys)]))
    best.wall_time_s = time.perf_counter() - t0
    best.evaluations = obj.evaluations + (scr.evaluations if scr is not obj else 0)
    best.parameters.pop("kind", None)
    return best


def judge(baseline: Fit, fits: list[Fit], n_channels: int) -> list[Fit]:
    """Errors, significance and the channels each fit explains; ranked best first.

    Significant: the fit, charged PENALTY_PER_PARAMETER per effect parameter, removes at least
    MIN_DELTA_J of misfit and at least MIN_EXCESS_SHARE of the baseline's misfit above the noise
    floor (J = n_channels for a model exact to the noise).
    """
    excess = baseline.J_data - NOISE_FLOOR * n_channels  # misfit above the noise (data alone)
    for f in fits:
        f.error = math.sqrt(f.J_data / n_channels) if np.isfinite(f.J) else float("inf")
        gain = baseline.J - f.J - PENALTY_PER_PARAMETER * f.n_parameters
        f.significant = bool(np.isfinite(f.J) and gain >= MIN_DELTA_J and gain >= MIN_EXCESS_SHARE * excess)
        f.explains = sorted(c for c, j in f.per_channel.items()
                            if j < 0.6 * baseline.per_channel.get(c, 0.0) and baseline.per_channel.get(c, 0.0) - j > 0.5)
    ranked = sorted(fits, key=lambda f: f.J + PENALTY_PER_PARAMETER * f.n_parameters)
    kept: list[Fit] = []
    for f in ranked:
        if not f.significant:
            continue
        for g in kept:
            shared = set(f.explains) & set(g.explains)
            if f.explains and len(shared) >= 0.5 * len(f.explains):
                f.alternative_to = g.kind
                break
        else:
            kept.append(f)
    return ranked


@dataclass
class Diagnosis:
    baseline: Fit
    fits: list[Fit]
    n_channels: int
    wall_time_s: float
    fidelity: Fidelity

    @property
    def significant(self) -> list[Fit]:
        return [f for f in self.fits if f.significant]

    def to_json(self) -> dict:
        return {"baseline_error": self.baseline.error,
                "effects": [{"kind": f.kind, "parameters": f.parameters, "error": f.error,
                             "significant": f.significant, "explains": f.explains,
                             "alternative_to": f.alternative_to} for f in self.fits],
                "baseline": asdict(self.baseline),
                "fits": [asdict(f) for f in self.fits],
                "n_channels": self.n_channels, "wall_time_s": self.wall_time_s}


def diagnose(site: Site, bundle: Bundle | str, *, kinds: tuple[str, ...] | None = None,
             fidelity: Fidelity = DIAGNOSIS_FIDELITY, scheduler: str | None = None,
             parallel: bool = True) -> Diagnosis:
    """Fit every effect kind (or ``kinds``) and judge which are significant."""
    t0 = time.perf_counter()
    bundle = read_bundle(bundle) if not isinstance(bundle, Bundle) else bundle
    site = site_for_bundle(site, bundle)
    obj = Objective(bundle, fidelity)
    kinds = tuple(PROPOSERS) if kinds is None else kinds
    from tz3d.compare.parallel import dask_client, map_parallel

    with (dask_client(scheduler) if parallel else contextlib.nullcontext()) as client:
        log(f"diagnose: {obj.n_channels} channels fitted; baseline nuisance fit ...")
        nuis, base, sens = fit_baseline(site, obj, client)
        base.error = math.sqrt(base.J_data / obj.n_channels)
        log(f"diagnose: baseline error {base.error:.2f} (noise units) after {base.evaluations} runs, "
            f"{base.wall_time_s:.0f} s")
        fits = map_parallel(fit_candidate, [(k, site, bundle, nuis, sens, fidelity) for k in kinds], client)
    for f in fits:
        log(f"diagnose: {f.kind}: J {f.J:.1f} ({f.location}) in {f.evaluations} runs, {f.wall_time_s:.0f} s")
    ranked = judge(base, fits, obj.n_channels)
    return Diagnosis(base, ranked, obj.n_channels, time.perf_counter() - t0, fidelity)


def apply_diagnosis(site: Site, diag: Diagnosis, bundle: Bundle) -> Site:
    """The site with the significant effects and the nuisance values fitted with them.

    One significant effect: its fit is taken as it is. Several: their effects are combined and
    the nuisance factors of the best one are used.
    """
    sig = [f for f in diag.significant if f.alternative_to is None]
    if not sig:
        return site
    best = sig[0]
    changes: dict[str, dict] = {}
    for key, f in best.nuisance.items():
        section, name = key.split(".")
        changes.setdefault(section, {})[name] = getattr(getattr(site, section), name) * f
    new = site.replace(**changes) if changes else site
    effects = [Effect(f.kind, _typed(f.kind, f.parameters)) for f in sig]
    names = ", ".join(f.kind for f in sig)
    import dataclasses

    return dataclasses.replace(new.with_effects(*effects), name=f"{site.name} + {names}")


def _typed(kind: str, params: dict) -> dict:
    from tz3d.params import parse_effect

    return parse_effect({"kind": kind, **params}, "diagnosis").parameters
