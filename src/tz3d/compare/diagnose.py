"""Which physical effect is the model missing? Fit every effect of the catalogue, keep the
significant ones.

1. Baseline: the uncertain nominal parameters (nuisance factors) are fitted on their own, so a
   mis-calibrated baseline is not taken for a missing effect.
2. Each candidate kind (independently, in parallel on Dask): screen its possible locations with
   one or two runs each (linear in the effect's magnitude; the nuisance factors profiled out
   linearly; a wavelength scan for wheel defects), then refine its parameters jointly with the
   nuisance factors it is confounded with (bounded least squares).
3. Significance: the misfit a candidate removes in each channel (over the whole record, or in
   the time window where it gains most), in units of the discrepancy level there (what no
   explanation removes: model-form error), after a penalty per fitted parameter
   (compare/evidence.py, docs/diagnosis.md).
4. Forward selection: with the best significant effect in the model, the kinds that showed
   evidence are refitted (every local kind again too, past a screening gate: a second void
   elsewhere), and the best is the next effect if significant against that model. When the
   first effect had a near tie in the first round and a second effect was accepted, the
   selection runs again from the tie, and the chain with the greater evidence is kept.
5. What stays unexplained after the selected effects: channel, band or window, size, and the
   physics outside the catalogue that could lie behind it.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import logging
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.optimize import least_squares

from tz3d.compare import evidence as ev
from tz3d.compare.decide import decide_between
from tz3d.compare.metrics import compare_prediction
from tz3d.compare.objective import NUISANCE_BOUNDS, NUISANCE_PRIOR_SIGMA, Nuisance, Objective, nuisance_keys, prior_residual
from tz3d.compare.parallel import dask_client, forward_difference_jacobian
from tz3d.compare.predict import Fidelity, predict, site_for_bundle
from tz3d.effects.proposals import Proposal
from tz3d.measurements import Bundle, read_bundle
from tz3d.params import Effect, Site, parse_effect
from tz3d.params.channels import channel_kind
from tz3d.params.contract import get
from tz3d.params.contract import kinds as registered_kinds

TOP_CONFOUNDED = 3  # nuisance factors refitted with each candidate: those its screening moved most ...
TOP_NUISANCE = 1  # ... and the one the data is most sensitive to
NUISANCE_INTERVAL_PREFIX = "factor "  # a refitted nuisance factor's name in Fit.intervals and Fit.pinned
MIN_EVIDENCE = 1.0  # evidence (compare/evidence.py) a significant effect must reach (from the calibration nulls) ...
MIN_CHANNEL_SHARE = 0.5  # ... removing at least this share of one channel's misfit above its discrepancy level
HINT_EVIDENCE = 0.5 * MIN_EVIDENCE  # a candidate below significance with this evidence (and the share) is a hint
# An effect spread thin over many channels (a polygonal wheel, felt a little in every moment
# channel) removes half of no channel's excess. It is significant all the same when its evidence
# clears what its own kind reaches on no-effect bundles: SPREAD_MARGIN times the kind's largest
# evidence on the spread-calibration nulls, rounded up to SPREAD_STEP, at least MIN_EVIDENCE
# (workflows/acceptance.py::spread_thresholds_from_nulls on the 20 no-effect records of
# docs/acceptance/2026-12-23-bands; tests/test_evidence.py holds this table to it). First frozen
# on 2026-12-23 (beb4d33) before SPREAD_MEASUREMENT was diagnosed; changed the same day after a
# seen case (a void took worn pads' place through the bands) so that only a periodic kind counts
# by its frequency band, and frozen again before SPREAD_MEASUREMENT_2 (docs/diagnosis.md).
SPREAD_MARGIN = 1.5
SPREAD_STEP = 0.25
SPREAD_MIN_NULLS = 10  # a kind fitted on fewer calibration nulls (a new kind, a user's) gets the largest threshold
SPREAD_EVIDENCE = {
    "voided_sleepers": 2.5,
    "under_sleeper_pads": 3.75,
    "rail_irregularity": 1.0,
    "wheel_out_of_roundness": 1.0,
    "support_stiffness_variation": 2.75,
}
NOISE_FLOOR = ev.NOISE_FLOOR
MAX_EFFECTS = 3  # forward selection stops after this many effects
# a baseline nuisance factor within this share (in ln factor) of NUISANCE_BOUNDS sits at its bound
AT_BOUND_SHARE = 0.02
DIAGNOSIS_FIDELITY = Fidelity(dt=2e-3, max_frequencies=80, settlement=False)


LOGGER = logging.getLogger("tz3d.diagnose")


def log(msg: str) -> None:
    """Progress of a diagnosis (INFO on the 'tz3d' logger: the CLI shows it unless --quiet)."""
    LOGGER.info(msg)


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
    evidence: float = float("nan")  # misfit removed per channel in units of its discrepancy level, summed
    intervals: dict = field(default_factory=dict)  # 95 % intervals of the fitted keys and nuisance factors
    pinned: dict = field(default_factory=dict)  # per key: False when the interval spans the bounds
    best_share: tuple[str, float] = ("", 0.0)  # the channel whose excess misfit it removes most, and the share
    hint: bool = False  # below significance, but the best candidate removes half of one channel's excess
    spread: bool = False  # significant by the spread-out path (spread_threshold), not by one channel's share
    per_cell: dict[str, float] = field(default_factory=dict)  # misfit per time window of a time history ("id|w")
    places_alike: dict = field(default_factory=dict)  # the places the data cannot tell from the best (places_alike)
    refinements: list = field(default_factory=list)  # the kind's other refined proposals (choose_refinements)


class _NuisanceResidual:
    """Picklable residual of the nuisance factors (for parallel Jacobian columns)."""
    def __init__(self, site: Site, obj: Objective, keys: tuple[str, ...]) -> None:
        self.site, self.obj, self.keys = site, obj, keys
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def __call__(self, v: np.ndarray) -> np.ndarray:
        # least squares asks for the Jacobian at the point it has just evaluated: remember it
        if self._last is not None and np.array_equal(self._last[0], v):
            return self._last[1].copy()
        r = np.concatenate([self.obj.residual(Nuisance(self.keys, v).apply(self.site)), prior_residual(v)])
        self._last = (np.array(v, dtype=float, copy=True), r.copy())
        return r


def factors_at_bounds(factors: dict[str, float]) -> dict[str, str]:
    """The nuisance factors that sit at a bound of NUISANCE_BOUNDS ("lower" or "upper"):
    the data ask more of them than an uncertain nominal value allows, so the site's nominal
    values do not match these data, and the model-form error left is what effects then
    compete with (docs/diagnosis.md, "A site that does not match the data")."""
    lo, hi = (math.log(b) for b in NUISANCE_BOUNDS)
    tol = AT_BOUND_SHARE * (hi - lo)
    out = {}
    for k, v in factors.items():
        x = math.log(v)
        if x <= lo + tol:
            out[k] = "lower"
        elif x >= hi - tol:
            out[k] = "upper"
    return out


def fit_baseline(site: Site, obj: Objective, client=None) -> tuple[Nuisance, Fit, np.ndarray]:
    """Nuisance factors alone: first on the receptances (cheap, no pass-by), then on all channels
    (its finite-difference Jacobian columns in parallel). Returns the factors, the fit and the
    Jacobian of the data residual in the log factors (rows: ``obj``'s residual entries)."""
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
    r = res.fun  # the residual at res.x (the objective is deterministic: no run to repeat it)
    J = float(r @ r)  # data misfit plus the nuisance prior
    fit = Fit("baseline", {}, J, obj.split(r[:-len(keys)]), nuis.factors(), len(keys),
              obj.evaluations + rec.evaluations + runs["n"], time.perf_counter() - t0,
              message=f"least squares: {res.message}", J_data=float(r[:-len(keys)] @ r[:-len(keys)]),
              per_cell=obj.cells(r[:-len(keys)]))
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
    if prop.basis:
        cols = np.stack([obj.residual(site.with_effects(prop.build(th)), fixed_shift=True) - r_base
                         for th in prop.basis], axis=1)
        J, coef, moves = _screen_columns(cols, r_base, jac, log_factors, prop.coef_bounds)
        return J, prop.start_from(coef), moves
    r0 = obj.residual(site.with_effects(prop.build(prop.theta0)), fixed_shift=True)
    J, _, moves = _screen_columns(np.zeros((r_base.size, 0)), r0, jac, log_factors, (-np.inf, np.inf))
    return J, prop.theta0, moves


def _screen_columns(cols: np.ndarray, r0: np.ndarray, jac: np.ndarray, log_factors: np.ndarray,
                    coef_bounds: tuple[float, float]) -> tuple[float, np.ndarray, np.ndarray]:
    """min ||r0 + cols c + jac dl||^2 + prior(log_factors + dl): J, the coefficients c (within
    ``coef_bounds``) and the nuisance moves dl (within the factor bounds)."""
    from scipy.optimize import lsq_linear

    m, n = cols.shape[1], log_factors.size
    prior = np.eye(n) / NUISANCE_PRIOR_SIGMA
    A = np.block([[cols, jac], [np.zeros((n, m)), prior]])
    b = -np.concatenate([r0, prior @ log_factors])
    lower = np.concatenate([np.full(m, coef_bounds[0]), math.log(NUISANCE_BOUNDS[0]) - log_factors])
    upper = np.concatenate([np.full(m, coef_bounds[1]), math.log(NUISANCE_BOUNDS[1]) - log_factors])
    sol = lsq_linear(A, b, bounds=(lower, np.maximum(upper, lower + 1e-12)))
    J = float(np.sum((A @ sol.x - b) ** 2))
    return J, sol.x[:m], sol.x[m:]


def periodic_wavelengths(obj: Objective, site: Site, r: np.ndarray, n: int = 3) -> list[float]:
    """Wavelengths v / f of the strongest periodic content (5-150 Hz) of the time-history
    residuals: where a wheel defect would put its frequency. The peaks are at least 25 % apart
    (a short record's spectral peak is broad; the scan searches +-15 % around each)."""
    k = 0
    f_grid = np.arange(5.0, 150.0, 0.25)
    power = np.zeros(f_grid.size)
    for c in obj.channels:
        m = obj._size(c)
        if channel_kind(c.kind).time_aligned:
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


def _combinations(basis: np.ndarray, r0: np.ndarray, jac: np.ndarray, log_factors: np.ndarray):
    """A screener of linear combinations of ``basis``'s columns: ``screen(w, bounds)`` gives
    what ``_screen_columns(basis @ w[:, None], r0, ...)`` gives, from one QR of [basis, jac,
    r0]: every fit lies in their span, so it is solved on R's rows (thousands of fits of a
    few hundred columns' combinations in seconds)."""
    nb, nj = basis.shape[1], jac.shape[1]
    R = np.linalg.qr(np.column_stack([basis, jac, r0]), mode="r")
    Rb, Rj, Rr = R[:, :nb], R[:, nb:nb + nj], R[:, -1]

    def screen(w: np.ndarray, bounds: tuple[float, float]):
        return _screen_columns((Rb @ w)[:, None], Rr, Rj, log_factors, bounds)

    return screen


@dataclass(frozen=True)
class ScreenContext:
    """What a kind's own screening (its registry entry's ``scan``) works with: the screening
    objective and the baseline model, the bundle, the baseline residual, ``columns(cols, r0,
    bounds)`` (the least misfit of r0 plus a bounded combination of response columns, the
    nuisance factors profiled: J, coefficients, nuisance moves), ``combinations(basis)`` (a
    screener ``screen(w, bounds)`` of the single column ``basis @ w`` against r_base, the
    same fit solved in the span of the basis), the prior's share of J and the number of
    nuisance factors."""
    obj: Objective
    site: Site
    bundle: Bundle
    r_base: np.ndarray
    columns: object
    prior0: float
    n_nuisance: int
    combinations: object = None

    def periodic_wavelengths(self) -> list[float]:
        return periodic_wavelengths(self.obj, self.site, self.r_base)


@dataclass
class Screening:
    """What the screening of one kind found: the proposals, the (estimated J, start theta,
    nuisance moves, proposal index) of each screened one, sorted best first, and what it cost."""
    kind: str
    props: list
    screened: list
    J_ref: float
    evaluations: int
    wall_time_s: float
    empty: Fit | None = None  # the kind cannot be fitted here (already in the model, invisible)


SCREEN_CHUNK = 48  # proposals per screening task of a kind proposed by a list (a user's kind may propose many)


def _screen_setup(kind: str, site: Site, bundle: Bundle, baseline: Nuisance, jacobian: np.ndarray,
                  fidelity: Fidelity):
    obj = Objective(bundle, fidelity)
    scr = Objective(bundle, fidelity, kinds=("time_history",)) if get(kind).time_only else obj
    jac = jacobian[obj.rows([c.id for c in scr.channels])] if scr.channels else None
    return obj, scr, jac


def screen_kind(kind: str, site: Site, bundle: Bundle, baseline: Nuisance, jacobian: np.ndarray,
                fidelity: Fidelity, part: tuple[int, int] = (0, 1)) -> Screening:
    """Screen the proposals of one kind (``part`` = (i, n): only every n-th list proposal from
    the i-th, so that a long list is screened by several workers; scans are not split)."""
    t0 = time.perf_counter()
    base_site = baseline.apply(site)
    entry = get(kind)
    props = entry.propose(site, bundle) if entry.scan is None else None  # None: proposed by the kind's scan
    if props == []:
        return Screening(kind, [], [], 0.0, 0, 0.0, Fit(kind, {}, float("inf"), {}, {}, 0, 0, 0.0,
                                                         message="already part of the model"))
    # screening: effects a hammer test cannot see are screened on the time histories alone
    obj, scr, jac = _screen_setup(kind, site, bundle, baseline, jacobian, fidelity)
    if not scr.channels:
        return Screening(kind, [], [], 0.0, 0, 0.0, Fit(kind, {}, float("inf"), {}, {}, 0, 0, 0.0,
                                                         message="invisible in these channels"))
    r_base = scr.residual(base_site)  # also fixes the alignment shifts for the screening
    lf0 = baseline.log_factors
    if entry.scan is not None:
        def columns(cols, r0, bounds):
            return _screen_columns(cols, r0, jac, lf0, bounds)

        ctx = ScreenContext(scr, base_site, bundle, r_base, columns, float(np.sum(prior_residual(lf0) ** 2)),
                            lf0.size, lambda basis: _combinations(basis, r_base, jac, lf0))
        scanned = entry.scan(ctx)
        props = [p for _, _, p in scanned]
        screened = [(J, p.theta0, moves, k) for k, (J, moves, p) in enumerate(scanned)]
    else:
        i, n = part
        screened = [(*_screen(scr, base_site, r_base, props[k], jac, lf0), k) for k in range(i, len(props), n)]
    J_ref = float(r_base @ r_base + np.sum(prior_residual(lf0) ** 2))
    return Screening(kind, props, screened, J_ref, scr.evaluations, time.perf_counter() - t0)


def merge_screenings(parts: list[Screening]) -> Screening:
    """One kind's screening from its parts, sorted by estimated J (ties: proposal order)."""
    first = parts[0]
    screened = sorted((c for p in parts for c in p.screened), key=lambda c: (c[0], c[3]))
    return Screening(first.kind, first.props, screened, first.J_ref, sum(p.evaluations for p in parts),
                     sum(p.wall_time_s for p in parts), first.empty)


def chosen_proposals(sc: Screening, n_refine: int = 2) -> list[tuple]:
    """The screened proposals to refine: the best, its variants (the same family: a spot's
    extents, a dip's lengths), or others close to it when it has no family."""
    props, screened = sc.props, sc.screened
    n_refine = max(n_refine, get(sc.kind).refine_n)  # e.g. a spot's extents: three
    if (distinct := get(sc.kind).distinct) is not None:
        return distinct_modes(sc, n_refine, distinct)
    chosen = [screened[0]]
    family = props[screened[0][3]].family
    for cand in screened[1:]:
        if len(chosen) >= n_refine:
            break
        same_family = family is not None and props[cand[3]].family == family
        close = cand[0] <= screened[0][0] + 0.2 * (sc.J_ref - screened[0][0]) + 1.0
        if same_family or (close and family is None):
            chosen.append(cand)  # another variant at the same place (e.g. the spot's extent)
    return chosen


MODE_GAIN_SHARE = 0.5  # a further mode is refined when its screening gain is at least this share of the best's


def distinct_modes(sc: Screening, n: int, distinct) -> list[tuple]:
    """The best screened proposal and, in order, the next ones that are a different mode from
    every one chosen (the kind's ``distinct``: for a dip, the other sign or another place) and
    gain at least MODE_GAIN_SHARE of the best's screening gain; at most ``n``. A refinement
    from one mode ends in that mode: a dip centred past a sensor was refined into a bump
    0.44 m away, the nearest minimum of the screening's best."""
    def params(cand):
        prop = sc.props[cand[3]]
        return prop.build(np.clip(cand[1], prop.lower, prop.upper)).parameters

    best = sc.screened[0]
    chosen, chosen_params = [best], [params(best)]
    floor = sc.J_ref - MODE_GAIN_SHARE * (sc.J_ref - best[0])
    for cand in sc.screened[1:]:
        if len(chosen) >= n or cand[0] > floor:
            break
        p = params(cand)
        if all(distinct(p, q) for q in chosen_params):
            chosen.append(cand)
            chosen_params.append(p)
    return chosen


def refine_proposal(kind: str, site: Site, bundle: Bundle, baseline: Nuisance, jacobian: np.ndarray,
                    fidelity: Fidelity, prop: Proposal, theta0: np.ndarray, moves: np.ndarray,
                    max_nfev: int = 8) -> Fit:
    """Refine one screened proposal jointly with the nuisance factors it is confounded with."""
    t0 = time.perf_counter()
    obj = Objective(bundle, fidelity)
    keys = baseline.keys
    by_sensitivity = np.argsort(-np.linalg.norm(jacobian, axis=0))
    # refit the factors the screening moved most (the effect is confounded with them: the
    # baseline may have used them to mimic it) and the one the data is most sensitive to
    confounded = np.argsort(-np.abs(moves))[:TOP_CONFOUNDED] if np.any(moves) else \
        by_sensitivity[TOP_NUISANCE:TOP_NUISANCE + TOP_CONFOUNDED]
    top = np.unique(np.concatenate([by_sensitivity[:TOP_NUISANCE], confounded]))
    theta0 = np.clip(theta0, prop.lower, prop.upper)
    n_th = theta0.size
    lf0 = baseline.log_factors
    lo = np.concatenate([prop.lower, np.full(top.size, math.log(NUISANCE_BOUNDS[0]))])
    hi = np.concatenate([prop.upper, np.full(top.size, math.log(NUISANCE_BOUNDS[1]))])
    x0 = np.concatenate([theta0, (lf0 + moves)[top]])
    x0 = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))

    def factors_of(x: np.ndarray) -> np.ndarray:
        lf = lf0.copy()
        lf[top] = x[n_th:]
        return lf

    def fun(x: np.ndarray) -> np.ndarray:
        lf = factors_of(x)
        model = Nuisance(keys, lf).apply(site).with_effects(prop.build(x[:n_th]))
        return np.concatenate([obj.residual(model), prior_residual(lf)])

    span = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
    steps = np.concatenate([np.broadcast_to(prop.diff_step, (n_th,)), np.full(top.size, 0.01)])
    res = least_squares(fun, x0, bounds=(lo, hi), diff_step=steps, max_nfev=max_nfev, x_scale=0.1 * span)
    r = res.fun
    eff = prop.build(res.x[:n_th])
    fit = Fit(kind, eff.to_dict(), float(r @ r), obj.split(r[:-len(keys)]), Nuisance(keys, factors_of(res.x)).factors(),
              n_th, obj.evaluations, 0.0, location=prop.label, message=f"refined {prop.label}: {res.message}",
              J_data=float(r[:-len(keys)] @ r[:-len(keys)]), per_cell=obj.cells(r[:-len(keys)]))
    fit.intervals, fit.pinned = fit_intervals(obj, res.jac, r, prop, res.x, lo, hi, n_th, [keys[i] for i in top])
    fit.parameters.pop("kind", None)
    fit.wall_time_s = time.perf_counter() - t0
    return fit


PLACES_LISTED = 12  # places_alike lists the labels of at most this many (the best first)


def places_alike(sc: Screening, within: float = MIN_EVIDENCE) -> dict:
    """Where the data cannot tell the places of a local kind apart: the screened proposals
    whose screening misfit lies within ``within`` (noise variances, summed over channels) of
    the best one's. A fit's evidence cannot exceed the misfit it removes, so no place in the
    set could be preferred to another with significance. Gives the proposals' labels and,
    from their effects, the set of sleepers (kinds placed by ``sleepers``) or the x-interval
    of their centres (``center_x_m``); empty for a kind with one place (or none)."""
    if not sc.screened:
        return {}
    best = sc.screened[0][0]
    near = [(sc.props[k], theta) for J, theta, _, k in sc.screened if J <= best + within]
    labels = list(dict.fromkeys(prop.label for prop, _ in near))
    if len(labels) < 2:
        return {}
    out: dict = {"labels": labels[:PLACES_LISTED], "n_places": len(labels), "within": float(within)}
    effects = [prop.build(np.clip(theta, prop.lower, prop.upper)).parameters for prop, theta in near]
    if all("sleepers" in e for e in effects):
        out["sleepers"] = sorted({int(i) for e in effects for i in e["sleepers"]})
    elif all("center_x_m" in e for e in effects):
        xs = [float(e["center_x_m"]) for e in effects]
        out["x_m"] = [min(xs), max(xs)]
    return out


def best_refinement(sc: Screening, fits: list[Fit]) -> Fit:
    """The kind's fit: its refined proposal of least misfit, the others kept as its
    ``refinements`` (choose_refinements may take one of them instead), each with the whole
    kind's runs and time and the places the screening could not tell apart."""
    alike = places_alike(sc)
    evaluations = sc.evaluations + sum(f.evaluations for f in fits)
    wall = sc.wall_time_s + sum(f.wall_time_s for f in fits)
    for f in fits:
        f.places_alike, f.evaluations, f.wall_time_s = alike, evaluations, wall
        f.message = f"screened {len(sc.props)} proposals; {f.message}"
    best = min(fits, key=lambda f: f.J)  # the first of equals, as the refinements' order
    best.refinements = [f for f in fits if f is not best]
    return best


def choose_refinements(baseline: Fit, fits: list[Fit]) -> None:
    """Each kind's fit becomes its refinement of greatest evidence (in place in ``fits``; ties:
    the lower misfit), all judged against the discrepancy levels of the kinds' least-misfit
    refinements, the levels the thresholds were calibrated with (so the choice is the same
    whichever refinement is in front). A kind's refinements start at different places or
    extents; the least misfit is not the most evidence where a refinement buys its misfit in a
    channel of large model-form error: next to the transition a one-sleeper spot lowered the
    slab receptances' 335 noise variances by 28 and lost 12 in the sleeper displacements
    (evidence -5.2), while the spot's refinement at the true place had evidence (docs/diagnosis.md)."""
    pools = [[f, *f.refinements] for f in fits]
    least = [min(pool, key=lambda g: g.J) for pool in pools]
    levels = ev.discrepancy_levels(baseline.per_channel, least)
    cells = ev.cell_levels(baseline, least)
    windows = None if cells is None else {k: v for k, v in cells.items() if not ev.is_band(k)}
    every = registered_kinds()
    for i, pool in enumerate(pools):
        if len(pool) < 2:
            continue
        periodic = pool[0].kind in every and every[pool[0].kind].periodic
        best = max(pool, key=lambda g: (ev.evidence(baseline, g, levels, cells if periodic else windows), -g.J))
        if best is not fits[i]:
            best.given = fits[i].given
            log(f"diagnose: {best.kind}: {best.location} (J {best.J:.1f}) chosen by evidence over "
                f"{fits[i].location} (J {fits[i].J:.1f})")
        best.refinements = [g for g in pool if g is not best]
        for g in best.refinements:
            g.refinements = []
        fits[i] = best


def judge_round(baseline: Fit, fits: list[Fit], n_channels: int) -> list[Fit]:
    """One round's fits judged: each kind's refinement chosen (choose_refinements), then judge."""
    choose_refinements(baseline, fits)
    return judge(baseline, fits, n_channels)


def gated_out(sc: Screening) -> Fit | None:
    """A kind screened again only to look for a second occurrence is refined only when its
    screening gains at least MIN_EVIDENCE (in noise variances, summed over channels): with every
    discrepancy level at least 1 the evidence of a fit cannot exceed the misfit it removes, so
    a screening below that rarely refines to a significant effect, and its refinements (half
    to two thirds of a kind's cost) are saved."""
    gain = sc.J_ref - sc.screened[0][0] if sc.screened else 0.0
    if gain >= MIN_EVIDENCE:
        return None
    return Fit(sc.kind, {}, float("inf"), {}, {}, 0, sc.evaluations, sc.wall_time_s,
               message=f"screened again for a second occurrence: best screening gain {gain:.2f} "
                       f"< {MIN_EVIDENCE:g}, not refined")


def fit_candidate(kind: str, site: Site, bundle: Bundle, baseline: Nuisance, jacobian: np.ndarray,
                  fidelity: Fidelity, max_nfev: int = 8, n_refine: int = 2, gated: bool = False) -> Fit:
    """Fit one effect kind (with nuisance) to the bundle, in this process; ``jacobian`` is the
    baseline fit's; ``gated``: refine only past the screening gate (:func:`gated_out`).
    (fit_kinds does the same for several kinds with its steps spread over Dask.)"""
    sc = merge_screenings([screen_kind(kind, site, bundle, baseline, jacobian, fidelity)])  # sorted, best first
    if sc.empty is not None:
        return sc.empty
    if gated and (out := gated_out(sc)) is not None:
        return out
    fits = [refine_proposal(kind, site, bundle, baseline, jacobian, fidelity, sc.props[k], theta0, moves, max_nfev)
            for _j, theta0, moves, k in chosen_proposals(sc, n_refine)]
    return best_refinement(sc, fits)


def fit_kinds(kinds: tuple[str, ...], site: Site, bundle: Bundle, baseline: Nuisance, jacobian: np.ndarray,
              fidelity: Fidelity, client=None, gated: tuple[str, ...] = ()) -> list[Fit]:
    """fit_candidate for every kind (results in ``kinds``' order; those in ``gated`` refined
    only past the screening gate). On Dask the work is split finer than one task per kind, so
    that the two workers stay busy: the screening of a long proposal list in parts, then every
    chosen proposal's refinement as its own task, submitted as soon as its kind's screening is
    in (costly kinds first)."""
    if client is None:
        return [fit_candidate(k, site, bundle, baseline, jacobian, fidelity, gated=k in gated) for k in kinds]
    from dask.distributed import as_completed

    common = (site, bundle, baseline, jacobian, fidelity)
    # the kinds' typical cost, longest first (cost_rank; measured: dips ~130-150 s, wheel ~105-125 s,
    # spots ~100 s, voids ~50-80 s, pads ~35-60 s); tasks go to the workers in this order
    order = sorted(kinds, key=lambda k: get(k).cost_rank)
    futures, parts_of, pending = {}, {}, {}
    for k in order:
        n = 1 if get(k).scan is not None else max(1, math.ceil(len(get(k).propose(site, bundle)) / SCREEN_CHUNK))
        parts_of[k] = [None] * n
        for i in range(n):
            fut = client.submit(screen_kind, k, *common, (i, n), pure=False)
            futures[fut] = ("screen", k, i)
    screens: dict[str, Screening] = {}
    refined: dict[str, list] = {}
    done: dict[str, Fit] = {}
    queue = as_completed(list(futures))
    for fut in queue:
        what, k, i = futures.pop(fut)
        result = fut.result()
        if what == "screen":
            parts_of[k][i] = result
            if any(p is None for p in parts_of[k]):
                continue
            sc = merge_screenings(parts_of[k])
            if sc.empty is not None:
                done[k] = sc.empty
                continue
            if k in gated and (out := gated_out(sc)) is not None:
                done[k] = out
                continue
            screens[k] = sc
            chosen = chosen_proposals(sc)
            refined[k] = [None] * len(chosen)
            pending[k] = len(chosen)
            for j, (_j, theta0, moves, idx) in enumerate(chosen):
                nf = client.submit(refine_proposal, k, *common, sc.props[idx], theta0, moves, pure=False)
                futures[nf] = ("refine", k, j)
                queue.add(nf)
        else:
            refined[k][i] = result
            pending[k] -= 1
            if pending[k] == 0:
                done[k] = best_refinement(screens[k], refined[k])
    return [done[k] for k in kinds]


def fit_intervals(obj: Objective, jac: np.ndarray, r: np.ndarray, prop: Proposal, x: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray, n_th: int, free_keys: list[str]) -> tuple[dict, dict]:
    """95 % intervals of the effect's keys and of the nuisance factors refitted with it, from
    the Gauss-Newton covariance with each channel weighted by its effective samples over its
    discrepancy level (compare/evidence.py)."""
    cov = ev.gauss_newton_covariance(jac, r, [obj.rows([c.id]) for c in obj.channels])
    sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    intervals, pinned = ev.parameter_intervals(prop.build, x[:n_th], sigma[:n_th], lo[:n_th], hi[:n_th])
    for j, key in enumerate(free_keys):
        i = n_th + j
        a, b = max(lo[i], x[i] - ev.Z95 * sigma[i]), min(hi[i], x[i] + ev.Z95 * sigma[i])
        intervals[NUISANCE_INTERVAL_PREFIX + key] = [math.exp(a), math.exp(b)]
        pinned[NUISANCE_INTERVAL_PREFIX + key] = bool((b - a) / (hi[i] - lo[i]) < ev.UNPINNED_SHARE)
    return intervals, pinned


def spread_threshold(kind: str) -> float:
    """The evidence an effect of ``kind`` needs when no channel's excess is half removed
    (SPREAD_EVIDENCE; the largest of the table for a kind not calibrated)."""
    return SPREAD_EVIDENCE.get(kind, max(SPREAD_EVIDENCE.values()))


def judge(baseline: Fit, fits: list[Fit], n_channels: int) -> list[Fit]:
    """Errors, evidence, significance and the channels each fit explains; ranked best first.

    Significant: the evidence (misfit removed per channel, over its whole record or in its best
    time window, in units of the discrepancy level there, less PENALTY_PER_PARAMETER per
    effect parameter; compare/evidence.py) reaches MIN_EVIDENCE, and in at least one channel
    the fit removes MIN_CHANNEL_SHARE of the misfit above that channel's discrepancy level: an
    effect must explain something, not shave a little off every channel's model-form error.
    Or, spread out: the evidence reaches the kind's spread_threshold, above what the kind's
    shaving reaches on no-effect bundles.
    """
    levels = ev.discrepancy_levels(baseline.per_channel, fits)
    cells = ev.cell_levels(baseline, fits)
    windows = None if cells is None else {k: v for k, v in cells.items() if not ev.is_band(k)}
    every = registered_kinds()
    for f in fits:
        f.error = math.sqrt(f.J_data / n_channels) if np.isfinite(f.J) else float("inf")
        periodic = f.kind in every and every[f.kind].periodic  # only a periodic signature counts by its band
        f.evidence = ev.evidence(baseline, f, levels, cells if periodic else windows)
        shares = {c: (j0 - f.per_channel[c]) / (j0 - levels[c]) for c, j0 in baseline.per_channel.items()
                  if c in f.per_channel and j0 - levels[c] > NOISE_FLOOR}
        f.best_share = max(shares.items(), key=lambda cs: cs[1], default=("", 0.0))
        local = f.best_share[1] >= MIN_CHANNEL_SHARE
        f.spread = bool(np.isfinite(f.J) and not local and f.evidence >= max(MIN_EVIDENCE, spread_threshold(f.kind)))
        f.significant = bool(np.isfinite(f.J) and f.evidence >= MIN_EVIDENCE and local) or f.spread
        gains = ev.channel_gains(baseline.per_channel, f.per_channel, levels) if np.isfinite(f.J) else {}
        f.explains = sorted(c for c, g in gains.items()
                            if g >= 0.5 and f.per_channel[c] < 0.6 * baseline.per_channel[c])
    ranked = sorted(fits, key=lambda f: -f.evidence)
    top = ranked[0] if ranked else None
    if top is not None and not top.significant and np.isfinite(top.J):
        # what a careful analyst would still look at: one channel's excess largely removed, too
        # little evidence in all to claim it (typically one sensor next to a local defect)
        top.hint = bool(top.evidence >= HINT_EVIDENCE and top.best_share[1] >= MIN_CHANNEL_SHARE)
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
    discrepancy: dict[str, float] = field(default_factory=dict)  # per channel, after the selected effects
    unexplained: list[dict] = field(default_factory=list)  # what no selected effect explains
    unexplained_levels: list[dict] = field(default_factory=list)  # the same grouped by structural level
    later_rounds: list[Fit] = field(default_factory=list)  # every fit of the forward selection's later rounds
    tie_check: dict | None = None  # the first effect's near tie selected again (forward_selection), if it had one
    undecided: list[dict] = field(default_factory=list)  # each selected effect against its alternatives (decide.py)
    # what a later diagnosis of the same inputs may reuse (diagnose(reuse=)): their key, the
    # baseline's nuisance fit and Jacobian, and each kind's first-round fit, before judgement
    reusable: tuple | None = field(default=None, repr=False)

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

    @property
    def at_bounds(self) -> dict[str, str]:
        """The baseline's nuisance factors at their bounds (factors_at_bounds)."""
        return factors_at_bounds(self.baseline.nuisance)

    @property
    def hints(self) -> list[Fit]:
        """Below significance but worth a look (Fit.hint); never applied."""
        return [f for f in self.fits if f.hint and not f.significant]

    def to_json(self) -> dict:
        return {"baseline_error": self.baseline.error,
                "effects": [{"kind": f.kind, "parameters": f.parameters, "error": f.error,
                             "evidence": f.evidence, "significant": f.significant, "explains": f.explains,
                             "spread": f.spread, "intervals": f.intervals, "pinned": f.pinned,
                             "alternative_to": f.alternative_to, "given": f.given,
                             "places_alike": f.places_alike} for f in self.fits],
                "selected": [f.kind for f in self.selected],
                "hints": [{"kind": f.kind, "location": f.location, "parameters": f.parameters, "evidence": f.evidence,
                           "channel": f.best_share[0], "share": f.best_share[1]} for f in self.hints],
                "unexplained": self.unexplained,
                "nuisance_at_bounds": self.at_bounds,
                "unexplained_levels": self.unexplained_levels,
                "discrepancy_levels": self.discrepancy,
                "baseline": asdict(self.baseline),
                "fits": [asdict(f) for f in self.fits],
                "later_rounds": [asdict(f) for f in self.later_rounds],
                "tie_check": self.tie_check,
                "undecided": self.undecided,
                "n_channels": self.n_channels, "wall_time_s": self.wall_time_s}


def diagnose(site: Site, bundle: Bundle | str, *, kinds: tuple[str, ...] | None = None,
             fidelity: Fidelity = DIAGNOSIS_FIDELITY, scheduler: str | None = None,
             parallel: bool = True, reuse: Diagnosis | None = None,
             max_effects: int = MAX_EFFECTS) -> Diagnosis:
    """Fit every effect kind (or ``kinds``) and judge which are significant.

    ``max_effects``: the forward selection stops after this many accepted effects (1: only
    the best single explanation, without the later rounds' search for a second one).

    ``reuse``: an earlier diagnosis of the same site, bundle (values included) and fidelity,
    made in this process; its baseline fit and the first-round fits of the kinds it fitted
    are taken over (they depend on nothing else), so a diagnosis repeated with a new kind
    fits only that kind and the rounds after. Given for other inputs it is ignored, and the
    log says so."""
    t0 = time.perf_counter()
    if not 1 <= max_effects <= MAX_EFFECTS:
        raise ValueError(f"max_effects = {max_effects!r}: allowed 1..{MAX_EFFECTS}")
    bundle = read_bundle(bundle) if not isinstance(bundle, Bundle) else bundle
    site = site_for_bundle(site, bundle)
    obj = Objective(bundle, fidelity)
    every = registered_kinds()
    kinds = tuple(k for k, e in every.items() if e.screened_by_default) if kinds is None else kinds
    unknown = [k for k in kinds if k not in every]
    if unknown:
        raise ValueError(f"unknown effect kind(s) {unknown}; allowed: {', '.join(every)}")
    key = (site.digest(), bundle.digest(values=True), fidelity)
    kept: dict[str, Fit] = {}
    if reuse is not None and reuse.reusable is not None and reuse.reusable[0] == key:
        _, nuis, base, jac, earlier = reuse.reusable
        base = copy.deepcopy(base)
        kept = {k: earlier[k] for k in kinds if k in earlier}
        log(f"diagnose: baseline and {len(kept)} kind(s) reused from the earlier diagnosis")
    elif reuse is not None:
        log("diagnose: the earlier diagnosis had other inputs (site, bundle or fidelity); nothing reused")
        reuse = None

    with (dask_client(scheduler) if parallel else contextlib.nullcontext()) as client:
        if reuse is None:
            log(f"diagnose: {obj.n_channels} channels fitted; baseline nuisance fit ...")
            nuis, base, jac = fit_baseline(site, obj, client)
            base.error = math.sqrt(base.J_data / obj.n_channels)
            log(f"diagnose: baseline error {base.error:.2f} (noise units) after {base.evaluations} runs, "
                f"{base.wall_time_s:.0f} s")
            if at := factors_at_bounds(base.nuisance):
                log(f"diagnose: warning: {len(at)} nuisance factor(s) at their bounds {NUISANCE_BOUNDS} "
                    f"({', '.join(f'{k} {b}' for k, b in at.items())}): the site does not match these data "
                    "(docs/diagnosis.md, 'A site that does not match the data')")
        todo = tuple(k for k in kinds if k not in kept)
        new = dict(zip(todo, fit_kinds(todo, site, bundle, nuis, jac, fidelity, client), strict=True))
        for f in new.values():
            log(f"diagnose: {f.kind}: J {f.J:.1f} ({f.location}) in {f.evaluations} runs, {f.wall_time_s:.0f} s")
        first = {**kept, **new}
        fits = [copy.deepcopy(first[k]) for k in kinds]  # judged below; the kept ones stay as fitted
        diag = forward_selection(site, bundle, obj, base, fits, jac, fidelity, client, max_effects)
    # the fits in ``first`` are never judged (the selection got copies), so they are kept as they are
    diag.reusable = (key, nuis, copy.deepcopy(base), jac, first)
    what_remains(site, bundle, diag)
    diag.wall_time_s = time.perf_counter() - t0
    return diag


def forward_selection(site: Site, bundle: Bundle, obj: Objective, base: Fit, fits: list[Fit], jac: np.ndarray,
                      fidelity: Fidelity, client=None, max_effects: int = MAX_EFFECTS) -> Diagnosis:
    """Judge the first round's ``fits`` against the baseline, then add effects one at a time
    (docs/diagnosis.md, step 5): the best significant one, then the best significant fit made
    with those before it in the model, at most ``max_effects``. If the first effect had a near
    tie (tied_alternative) and a second was accepted, the later rounds run again from the tie,
    refitting the kinds the first chain accepted after it; the chain whose last fit has the
    greater evidence against the baseline is kept (``Diagnosis.tie_check`` says which). The
    first round's fits do not depend on the judgement, so a record's first round can be judged
    again by this alone (acceptance.rejudge_case)."""
    ranked = judge_round(base, fits, obj.n_channels)
    accepted = [f for f in ranked[:1] if f.significant]
    # refitted with the accepted effects: the kinds that showed evidence on their own, and every
    # local kind of the first round again, past the screening gate (a second void elsewhere)
    groups = {c.id: c.quantity for c in obj.channels if channel_kind(c.kind).time_aligned}
    promising = promising_kinds(base, ranked, accepted, groups)
    local = local_kinds(ranked)
    later: list[Fit] = []
    accepted = selection_chain(site, bundle, accepted, promising, local, jac, fidelity, obj.n_channels, client, later,
                               max_effects)
    tie = tied_alternative(ranked, accepted)
    swap = None
    if tie is not None:  # the first effect had a near tie: select again from it, keep the better chain
        other = selection_chain(site, bundle, [tie], tuple(f.kind for f in accepted[1:]), (), jac, fidelity,
                                obj.n_channels, client, later, len(accepted))
        ends = [copy.copy(accepted[-1]), copy.copy(other[-1])]  # copies: judged against the baseline afresh
        judge(base, ends, obj.n_channels)
        e_kept, e_tie = ends[0].evidence, ends[1].evidence
        won = len(other) == len(accepted) and e_tie > e_kept
        swap = {"first": accepted[0].kind, "tie": tie.kind, "evidence_first_round": [accepted[0].evidence, tie.evidence],
                "chain_evidence": [e_kept, e_tie], "kept": "tie" if won else "first",
                "chains": [[f.kind for f in accepted], [f.kind for f in other]]}
        log(f"diagnose: the first effect's near tie {tie.kind} selected again: chain evidence {e_tie:.2f} against "
            f"{e_kept:.2f}; {'it replaces' if won else 'it does not replace'} {accepted[0].kind}")
        if won:
            tie.alternative_to, accepted[0].alternative_to = None, tie.kind
            accepted = other
    rest = [f for f in ranked if all(f is not a for a in accepted)]
    diag = Diagnosis(base, accepted + rest, obj.n_channels, 0.0, fidelity)
    diag.later_rounds = later
    diag.tie_check = swap
    return diag


def selection_chain(site: Site, bundle: Bundle, accepted: list[Fit], promising: tuple[str, ...],
                    local: tuple[str, ...], jac: np.ndarray, fidelity: Fidelity, n_channels: int, client,
                    later: list[Fit], max_effects: int) -> list[Fit]:
    """The forward selection's later rounds from ``accepted`` (the first effect): next_effect until
    it finds nothing significant or ``max_effects`` are in the model; every fit of every round is
    added to ``later``."""
    accepted = list(accepted)
    while accepted and len(accepted) < max_effects and (promising or local or get(accepted[-1].kind).repeatable):
        nxt = next_effect(site, bundle, accepted, promising, jac, fidelity, n_channels, client, later, local)
        if nxt is None:
            break
        accepted.append(nxt)
    return accepted


def local_kinds(fits: list[Fit]) -> tuple[str, ...]:
    """The first round's repeatable (local) kinds that were fitted: each may occur a second time
    elsewhere, so each is screened again in every later round (refined past the screening gate)."""
    every = registered_kinds()
    return tuple(f.kind for f in fits if f.kind in every and every[f.kind].repeatable and np.isfinite(f.J))


TIE_EVIDENCE = MIN_EVIDENCE  # a first-round fit this close in evidence to the first effect is its near tie


def tied_alternative(ranked: list[Fit], accepted: list[Fit]) -> Fit | None:
    """The first round's near tie of the first accepted effect, when a later effect was accepted
    too: a significant fit of another kind, an alternative to it (explaining the same channels),
    within TIE_EVIDENCE of its evidence. With one effect the data chose between the two; with two
    the first was chosen while the second's signature was still in the residual (a void at a
    sensor taken for a one-sleeper soft spot while a dip nearby was unexplained)."""
    if len(accepted) < 2:
        return None
    first = accepted[0]
    for f in ranked:
        if f is first or f.kind == first.kind or not f.significant or f.alternative_to != first.kind:
            continue
        if first.evidence - f.evidence < TIE_EVIDENCE:
            return f
    return None


def what_remains(site: Site, bundle: Bundle, diag: Diagnosis) -> None:
    """Fill ``diag.discrepancy`` and ``diag.unexplained`` from the model with the selected effects
    (the baseline when none is): one more run, at the diagnosis fidelity. Then
    ``diag.undecided``: what_would_decide."""
    last = diag.selected[-1] if diag.selected else diag.baseline
    model = apply_diagnosis(site, diag, bundle) if diag.selected else with_factors(site, diag.baseline.nuisance)
    fitted = Objective(bundle, diag.fidelity)
    kept = [c.id for c in fitted.channels]
    cmp = compare_prediction(dataclasses.replace(bundle, channels=tuple(fitted.channels)),
                             predict(model, bundle, diag.fidelity))
    diag.discrepancy = {c: max(NOISE_FLOOR, last.per_channel.get(c, NOISE_FLOOR)) for c in kept}
    excitation = {c.id: c.excitation["sleeper"] for c in fitted.channels
                  if channel_kind(c.kind).spectral and "sleeper" in (c.excitation or {})}
    diag.unexplained = ev.unexplained(cmp, last.per_channel, excitation)
    diag.unexplained_levels = ev.structure_levels(diag.unexplained, {f.kind for f in diag.fits})
    what_would_decide(site, bundle, diag)


MAX_ALTERNATIVES = 3  # per selected effect, the best alternatives of other kinds weighed against it


def alternatives(diag: Diagnosis) -> list[tuple[Fit, Fit]]:
    """Each selected effect with the significant fits of other kinds made with the same effects
    before it in the model (its round) that explain at least half the same channels (judge's
    test for an alternative), or where either explains no channel in particular (a fit
    significant by its spread competes for the whole bundle), whichever ranked first (a near
    tie's check may have kept the one behind); at most MAX_ALTERNATIVES each, by evidence."""
    pool = list({id(f): f for f in diag.fits + diag.later_rounds}.values())
    out = []
    for a in diag.selected:
        alts = sorted((f for f in pool if f.kind != a.kind and f.significant and f.given == a.given
                       and (not f.explains or not a.explains
                            or len(set(f.explains) & set(a.explains)) >= 0.5 * len(f.explains))),
                      key=lambda f: -f.evidence)
        best: dict[str, Fit] = {}
        for f in alts:
            best.setdefault(f.kind, f)
        out += [(a, f) for f in list(best.values())[:MAX_ALTERNATIVES]]
    return out


def fit_site(site: Site, diag: Diagnosis, f: Fit) -> Site:
    """The model a fit was made with: the site with its nuisance values, the selected effects
    it was given, and its own effect."""
    given = [Effect(g.kind, _typed(g.kind, g.parameters)) for g in diag.selected[:len(f.given)]]
    return with_factors(site, f.nuisance).with_effects(*given, Effect(f.kind, _typed(f.kind, f.parameters)))


def what_would_decide(site: Site, bundle: Bundle, diag: Diagnosis) -> None:
    """``diag.undecided``: each selected effect against its alternatives (decide.py), undecided
    where the two differ by less than MIN_EVIDENCE on the bundle's channels, with the
    measurements that would decide. Two runs per alternative, two more per undecided pair."""
    pairs = [(a, fit_site(site, diag, a), b, fit_site(site, diag, b)) for a, b in alternatives(diag)]
    levels = ev.discrepancy_levels(diag.baseline.per_channel, diag.fits)
    diag.undecided = decide_between(site, bundle, levels, diag.fidelity, pairs, MIN_EVIDENCE)
    for u in diag.undecided:
        if u["undecided"]:
            log(f"diagnose: {u['effect']} ({u['location']}) and {u['alternative']} ({u['alternative_location']}) "
                f"differ by {u['separation']:.2f} evidence units on these channels: undecided")


def peer_levels(levels: dict[str, float], groups: dict[str, str]) -> dict[str, float]:
    """Each time-history channel's discrepancy level, or the median level of the channels of its
    quantity if lower: a sensor next to a defect that no fitted candidate explains (a second
    void) keeps a high level of its own, while its peers show what the data's form error is.
    Channels without a group (receptances: each side differs in form) keep their own level."""
    out = dict(levels)
    by_group: dict[str, list[float]] = {}
    for c, g in groups.items():
        if c in levels and g:
            by_group.setdefault(g, []).append(levels[c])
    for c, g in groups.items():
        if c in levels and g and len(by_group[g]) >= 3:
            out[c] = min(levels[c], float(np.median(by_group[g])))
    return out


def promising_kinds(baseline: Fit, fits: list[Fit], accepted: list[Fit],
                    groups: dict[str, str] | None = None) -> tuple[str, ...]:
    """The kinds worth refitting once ``accepted`` are in the model: those whose own fit gained
    at least 1 (evidence units) in channels the accepted effects do not explain, and the local
    kinds already accepted when such channels keep at least 1 of excess misfit over their
    discrepancy level in all, or one of them stays at twice its peers' level (``groups``: the
    time-history channels' quantities; a second void next to a sensor that no first-round
    candidate explained). Refitting nothing when no channel is left to explain saves the
    forward selection's round (some 250 s) after a single effect."""
    if not accepted:
        return ()
    levels = ev.discrepancy_levels(baseline.per_channel, fits)
    explained = set().union(*(f.explains for f in accepted))
    rest = [c for c in baseline.per_channel if c not in explained]
    out = []
    for f in fits:
        if not np.isfinite(f.J) or any(f is a for a in accepted):
            continue
        gains = ev.channel_gains(baseline.per_channel, f.per_channel, levels)
        if sum(gains[c] for c in rest) >= 1.0:
            out.append(f.kind)
    last = accepted[-1]
    excess = sum(max(0.0, last.per_channel.get(c, 0.0) / levels[c] - 1.0) for c in rest)
    peers = peer_levels(levels, groups or {})
    worst = max((last.per_channel.get(c, 0.0) / peers[c] - 1.0 for c in rest if (groups or {}).get(c)), default=0.0)
    again = excess >= 1.0 or worst >= 1.0
    out += [a.kind for a in accepted if get(a.kind).repeatable and again and a.kind not in out]
    return tuple(out)


def next_effect(site: Site, bundle: Bundle, accepted: list[Fit], kinds: tuple[str, ...], jacobian: np.ndarray,
                fidelity: Fidelity, n_channels: int, client=None, record: list | None = None,
                local: tuple[str, ...] = ()) -> Fit | None:
    """Forward selection: with the accepted effects (and their nuisance values) in the model,
    refit ``kinds`` (the other kinds, and the local kinds again: a second void or spot
    elsewhere); the best is the next effect if it is significant against that model. The last
    accepted kind, when local, and the first round's ``local`` kinds are always screened again,
    and refined past the screening gate
    (:func:`gated_out`): a second void next to a sensor leaves no channel misfit that tells it
    from model-form error (docs/diagnosis.md). Nothing is refitted when the accepted effects
    leave less than MIN_EVIDENCE above the noise."""
    last = accepted[-1]
    if last.J_data - NOISE_FLOOR * n_channels < MIN_EVIDENCE:
        return None
    given = [f.kind for f in accepted]
    todo = [k for k in kinds if k not in given or get(k).repeatable]
    again = [last.kind] if get(last.kind).repeatable else []
    gated = tuple(dict.fromkeys(k for k in again + list(local) if k not in todo))
    todo += list(gated)
    if not todo:
        return None
    keys = tuple(last.nuisance)
    nuis = Nuisance(keys, np.log([last.nuisance[k] for k in keys]))
    model = site.with_effects(*[Effect(f.kind, _typed(f.kind, f.parameters)) for f in accepted])
    log(f"diagnose: with {', '.join(given)} in the model (error {last.error:.2f}), refitting {', '.join(todo)} ...")
    fits = fit_kinds(tuple(todo), model, bundle, nuis, jacobian, fidelity, client, gated)
    for f in fits:
        f.given = given
        log(f"diagnose: + {f.kind}: J {f.J:.1f} ({f.location}) in {f.evaluations} runs, {f.wall_time_s:.0f} s")
    ranked = judge_round(last, fits, n_channels)
    if record is not None:  # every fit of the round, so that a rule can be re-judged from the record
        record.extend(ranked)
    best = ranked[0]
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
    new = with_factors(site, sig[-1].nuisance)
    effects = [Effect(f.kind, _typed(f.kind, f.parameters)) for f in sig]
    names = ", ".join(f.kind for f in sig)
    return dataclasses.replace(new.with_effects(*effects), name=f"{site.name} + {names}")


def with_factors(site: Site, factors: dict[str, float]) -> Site:
    """The site with its nominal parameters times the fitted nuisance ``factors`` ("section.key")."""
    changes: dict[str, dict] = {}
    for key, f in factors.items():
        section, name = key.split(".")
        changes.setdefault(section, {})[name] = getattr(getattr(site, section), name) * f
    return site.replace(**changes) if changes else site


def _typed(kind: str, params: dict) -> dict:
    return parse_effect({"kind": kind, **params}, "diagnosis").parameters
