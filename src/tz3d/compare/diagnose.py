"""Which physical effect is the model missing? Fit every effect of the catalogue, keep the
significant ones.

1. Baseline: the uncertain nominal parameters (nuisance factors) are fitted on their own, so a
   mis-calibrated baseline is not taken for a missing effect.
2. Each candidate kind (independently, in parallel on Dask): screen its possible locations with
   one or two runs each (linear in the effect's magnitude; the nuisance factors profiled out
   linearly; a wavelength scan for wheel defects), then refine its parameters jointly with the
   nuisance factors it is confounded with (bounded least squares).
3. Significance: the candidate must explain a real share of the baseline's misfit above the
   noise floor, after a penalty per fitted parameter (docs/diagnosis.md).
4. Forward selection: with the best significant effect in the model, the other kinds are
   refitted, and the best is the next effect if significant against that model.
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
from tz3d.compare.objective import NUISANCE_BOUNDS, NUISANCE_PRIOR_SIGMA, Nuisance, Objective, nuisance_keys, prior_residual
from tz3d.compare.predict import Fidelity, site_for_bundle
from tz3d.measurements import Bundle, read_bundle
from tz3d.params import EFFECT_KEYS, Effect, Site

TOP_CONFOUNDED = 3  # nuisance factors refitted with each candidate: those its screening moved most ...
TOP_NUISANCE = 1  # ... and the one the data is most sensitive to
PENALTY_PER_PARAMETER = 0.25  # J (noise variances) charged per fitted effect parameter
MIN_EXCESS_SHARE = 0.3  # share of the baseline's misfit above the noise floor a candidate must explain
MIN_DELTA_J = 2.0  # ... and at least this much misfit (two channels' worth of noise variance)
NOISE_FLOOR = 1.0  # J per channel of a model exact to the noise
MAX_EFFECTS = 3  # forward selection stops after this many effects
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
    given: list[str] = field(default_factory=list)  # effects already in the model when this was fitted


class _NuisanceResidual:
    """Picklable residual of the nuisance factors (for parallel Jacobian columns)."""

    def __init__(self, site: Site, obj: Objective, keys: tuple[str, ...]) -> None:
        self.site, self.obj, self.keys = site, obj, keys

    def __call__(self, v: np.ndarray) -> np.ndarray:
        return np.concatenate([self.obj.residual(Nuisance(self.keys, v).apply(self.site)), prior_residual(v)])


def fit_baseline(site: Site, obj: Objective, client=None) -> tuple[Nuisance, Fit, np.ndarray]:
    """Nuisance factors alone: first on the receptances (cheap, no pass-by), then on all channels
    (its finite-difference Jacobian columns in parallel). Returns the factors, the fit and the
    Jacobian of the data residual in the log factors (rows: ``obj``'s residual entries)."""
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
    r = fun(res.x)
    J = float(r @ r)  # data misfit plus the nuisance prior
    fit = Fit("baseline", {}, J, obj.split(r[:-len(keys)]), nuis.factors(), len(keys),
              obj.evaluations + rec.evaluations + runs["n"], time.perf_counter() - t0,
              message=f"least squares: {res.message}", J_data=float(r[:-len(keys)] @ r[:-len(keys)]))
    return nuis, fit, np.asarray(res.jac)[:-len(keys)]


def _screen(obj: Objective, site: Site, r_base: np.ndarray, prop: Proposal, jac: np.ndarray,
            log_factors: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Estimated J (with the prior), a start theta and nuisance moves for one proposal.

    The nuisance factors are profiled out linearly: the effect's response (linear in its
    magnitude when it has a basis) and the baseline's Jacobian columns are fitted together,
    with the prior. An effect that the baseline fit partly absorbed (a global stiffness the
    factors mimicked) is then screened against the factors moved back, and the moves say which
    factors it is confounded with.
    """
    from scipy.optimize import lsq_linear

    if prop.basis:
        cols = np.stack([obj.residual(site.with_effects(prop.build(th)), fixed_shift=True) - r_base
                         for th in prop.basis], axis=1)
        r0 = r_base
        lo, hi = prop.coef_bounds
    else:
        cols = np.zeros((r_base.size, 0))
        r0 = obj.residual(site.with_effects(prop.build(prop.theta0)), fixed_shift=True)
        lo, hi = -np.inf, np.inf
    m, n = cols.shape[1], log_factors.size
    prior = np.eye(n) / NUISANCE_PRIOR_SIGMA
    A = np.block([[cols, jac], [np.zeros((n, m)), prior]])
    b = -np.concatenate([r0, prior @ log_factors])
    lower = np.concatenate([np.full(m, lo), math.log(NUISANCE_BOUNDS[0]) - log_factors])
    upper = np.concatenate([np.full(m, hi), math.log(NUISANCE_BOUNDS[1]) - log_factors])
    sol = lsq_linear(A, b, bounds=(lower, np.maximum(upper, lower + 1e-12)))
    J = float(np.sum((A @ sol.x - b) ** 2))
    theta = prop.start_from(sol.x[:m]) if prop.basis else prop.theta0
    return J, theta, sol.x[m:]


def periodic_wavelengths(obj: Objective, site: Site, r: np.ndarray, n: int = 3) -> list[float]:
    """Wavelengths v / f of the strongest periodic content (5-150 Hz) of the time-history
    residuals: where a wheel defect would put its frequency. The peaks are at least 25 % apart
    (a short record's spectral peak is broad; the scan searches +-15 % around each)."""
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
    maxima = np.flatnonzero((power[1:-1] >= power[:-2]) & (power[1:-1] >= power[2:])) + 1
    for i in maxima[np.argsort(-power[maxima])]:
        if all(abs(f_grid[i] - p) > 0.25 * p for p in peaks):
            peaks.append(float(f_grid[i]))
        if len(peaks) == n:
            break
    return [v / p for p in peaks]


def fit_candidate(kind: str, site: Site, bundle: Bundle, baseline: Nuisance, jacobian: np.ndarray,
                  fidelity: Fidelity, max_nfev: int = 8, n_refine: int = 2) -> Fit:
    """Fit one effect kind (with nuisance) to the bundle; ``jacobian`` is the baseline fit's."""
    t0 = time.perf_counter()
    obj = Objective(bundle, fidelity)
    base_site = baseline.apply(site)
    props = PROPOSERS[kind](site, bundle) if kind in PROPOSERS else None  # None: proposed by a scan below
    if props == []:
        return Fit(kind, {}, float("inf"), {}, {}, 0, 0, 0.0, message="already part of the model")
    # screening: effects a hammer test cannot see are screened on the time histories alone
    scr = Objective(bundle, fidelity, kinds=("time_history",)) if kind in TIME_ONLY else obj
    if not scr.channels:
        return Fit(kind, {}, float("inf"), {}, {}, 0, 0, 0.0, message="invisible in these channels")
    r_base = scr.residual(base_site)  # also fixes the alignment shifts for the screening
    jac = jacobian[obj.rows([c.id for c in scr.channels])]
    lf0 = baseline.log_factors
    if kind == "wheel_out_of_roundness":
        from tz3d.compare.candidates import scan_wheel_defect

        scanned = scan_wheel_defect(scr, base_site, r_base, periodic_wavelengths(scr, base_site, r_base))
        props = [p for _, p in scanned]
        prior0 = float(np.sum(prior_residual(lf0) ** 2))
        screened = sorted(((J + prior0, p.theta0, np.zeros(lf0.size), k) for k, (J, p) in enumerate(scanned)),
                          key=lambda t: t[0])
    else:
        screened = sorted(((*_screen(scr, base_site, r_base, p, jac, lf0), k) for k, p in enumerate(props)),
                          key=lambda t: t[0])
    J_ref = float(r_base @ r_base + np.sum(prior_residual(lf0) ** 2))
    keys = baseline.keys
    best: Fit | None = None
    chosen = [screened[0]]
    family = props[screened[0][3]].family
    for cand in screened[1:]:
        if len(chosen) >= n_refine:
            break
        same_family = family is not None and props[cand[3]].family == family
        close = cand[0] <= screened[0][0] + 0.2 * (J_ref - screened[0][0]) + 1.0
        if same_family or (close and family is None):
            chosen.append(cand)  # another variant at the same place (e.g. the spot's extent)
    by_sensitivity = np.argsort(-np.linalg.norm(jacobian, axis=0))
    for _j_est, theta0, moves, k in chosen:
        prop = props[k]
        # refit the factors the screening moved most (the effect is confounded with them: the
        # baseline may have used them to mimic it) and the one the data is most sensitive to
        confounded = np.argsort(-np.abs(moves))[:TOP_CONFOUNDED] if np.any(moves) else \
            by_sensitivity[TOP_NUISANCE:TOP_NUISANCE + TOP_CONFOUNDED]
        top = np.unique(np.concatenate([by_sensitivity[:TOP_NUISANCE], confounded]))
        theta0 = np.clip(theta0, prop.lower, prop.upper)
        n_th = theta0.size
        lo = np.concatenate([prop.lower, np.full(top.size, math.log(NUISANCE_BOUNDS[0]))])
        hi = np.concatenate([prop.upper, np.full(top.size, math.log(NUISANCE_BOUNDS[1]))])
        x0 = np.concatenate([theta0, (lf0 + moves)[top]])
        x0 = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))

        def factors_of(x: np.ndarray, n_th=n_th, top=top) -> np.ndarray:
            lf = baseline.log_factors.copy()
            lf[top] = x[n_th:]
            return lf

        def fun(x: np.ndarray, prop=prop, n_th=n_th, factors_of=factors_of) -> np.ndarray:
            lf = factors_of(x)
            model = Nuisance(keys, lf).apply(site).with_effects(prop.build(x[:n_th]))
            return np.concatenate([obj.residual(model), prior_residual(lf)])

        span = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
        steps = np.concatenate([np.broadcast_to(prop.diff_step, (n_th,)), np.full(top.size, 0.01)])
        res = least_squares(fun, x0, bounds=(lo, hi), diff_step=steps, max_nfev=max_nfev, x_scale=0.1 * span)
        r = fun(res.x)
        J = float(r @ r)
        if best is None or J < best.J:
            eff = prop.build(res.x[:n_th])
            best = Fit(kind, eff.to_dict(), J, obj.split(r[:-len(keys)]), Nuisance(keys, factors_of(res.x)).factors(), n_th,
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

    @property
    def selected(self) -> list[Fit]:
        """The forward selection's chain: the first fit if significant, then each fit made with
        the ones before it in the model."""
        chain = [f for f in self.fits[:1] if f.significant and f.alternative_to is None]
        for f in self.fits[1:]:
            if chain and f.significant and f.given == [g.kind for g in chain]:
                chain.append(f)
        return chain

    def to_json(self) -> dict:
        return {"baseline_error": self.baseline.error,
                "effects": [{"kind": f.kind, "parameters": f.parameters, "error": f.error,
                             "significant": f.significant, "explains": f.explains,
                             "alternative_to": f.alternative_to, "given": f.given} for f in self.fits],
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
    kinds = tuple(EFFECT_KEYS) if kinds is None else kinds
    unknown = [k for k in kinds if k not in EFFECT_KEYS]
    if unknown:
        raise ValueError(f"unknown effect kind(s) {unknown}; allowed: {', '.join(EFFECT_KEYS)}")
    from tz3d.compare.parallel import dask_client, map_parallel

    with (dask_client(scheduler) if parallel else contextlib.nullcontext()) as client:
        log(f"diagnose: {obj.n_channels} channels fitted; baseline nuisance fit ...")
        nuis, base, jac = fit_baseline(site, obj, client)
        base.error = math.sqrt(base.J_data / obj.n_channels)
        log(f"diagnose: baseline error {base.error:.2f} (noise units) after {base.evaluations} runs, "
            f"{base.wall_time_s:.0f} s")
        fits = map_parallel(fit_candidate, [(k, site, bundle, nuis, jac, fidelity) for k in kinds], client)
        for f in fits:
            log(f"diagnose: {f.kind}: J {f.J:.1f} ({f.location}) in {f.evaluations} runs, {f.wall_time_s:.0f} s")
        ranked = judge(base, fits, obj.n_channels)
        accepted = [f for f in ranked[:1] if f.significant]
        # refitted with the accepted effects: the kinds that removed misfit on their own
        promising = tuple(f.kind for f in ranked if np.isfinite(f.J) and base.J - f.J >= MIN_DELTA_J)
        while accepted and len(accepted) < MAX_EFFECTS:
            nxt = next_effect(site, bundle, accepted, promising, jac, fidelity, obj.n_channels, client)
            if nxt is None:
                break
            accepted.append(nxt)
    taken = {f.kind for f in accepted}
    rest = [f for f in ranked if f.kind not in taken]
    return Diagnosis(base, accepted + rest, obj.n_channels, time.perf_counter() - t0, fidelity)


def next_effect(site: Site, bundle: Bundle, accepted: list[Fit], kinds: tuple[str, ...], jacobian: np.ndarray,
                fidelity: Fidelity, n_channels: int, client=None) -> Fit | None:
    """Forward selection: with the accepted effects (and their nuisance values) in the model,
    refit the other kinds; the best is the next effect if it is significant against that model.
    Nothing is refitted when the accepted effects leave less than MIN_DELTA_J above the noise."""
    last = accepted[-1]
    if last.J_data - NOISE_FLOOR * n_channels < MIN_DELTA_J:
        return None
    given = [f.kind for f in accepted]
    todo = [k for k in kinds if k not in given]
    if not todo:
        return None
    keys = tuple(last.nuisance)
    nuis = Nuisance(keys, np.log([last.nuisance[k] for k in keys]))
    model = site.with_effects(*[Effect(f.kind, _typed(f.kind, f.parameters)) for f in accepted])
    log(f"diagnose: with {', '.join(given)} in the model (error {last.error:.2f}), refitting {', '.join(todo)} ...")
    from tz3d.compare.parallel import map_parallel

    fits = map_parallel(fit_candidate, [(k, model, bundle, nuis, jacobian, fidelity) for k in todo], client)
    for f in fits:
        f.given = given
        log(f"diagnose: + {f.kind}: J {f.J:.1f} ({f.location}) in {f.evaluations} runs, {f.wall_time_s:.0f} s")
    best = judge(last, fits, n_channels)[0]
    return best if best.significant else None


def apply_diagnosis(site: Site, diag: Diagnosis, bundle: Bundle) -> Site:
    """The site with the selected effects and the nuisance values fitted with them.

    The selected effects are the forward selection's chain (the best significant effect, then
    each one significant given those before it); the nuisance values are those of the chain's
    last fit, made with all of them in the model. Alternatives are left out.
    """
    sig = diag.selected
    if not sig:
        return site
    changes: dict[str, dict] = {}
    for key, f in sig[-1].nuisance.items():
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
