"""The 3D stage of a diagnosis (``tz3d diagnose --model 3d``).

The 2D diagnosis ranks the candidates (hundreds of runs: only the 2D model can afford them).
The best ones are then refitted in the 3D model, one at a time on the site as given: their
magnitude (the kind's ``magnitude_key``, every entry scaled alike) and the nuisance factors their
2D fit is confounded with (the ones its refinement refitted that have a 3D counterpart, at most
N_NUISANCE_3D: the rail pads themselves, the layer moduli for the 2D ballast and subgrade
springs, the slab's support for its bed). A local candidate's place is screened first in 3D
(``locate_in_3d``: its 2D place and the neighbours, a sleeper or half a spacing apart, at the 2D
magnitude), and the refit runs at the best.
The refit is an output space mapping (Bandler et al. 2004; the 2D model as the coarse model):
one 3D run at the 2D magnitude and the nominal nuisance, then the 3D prediction at any other
point (scale, factors) is taken as that run plus the 2D model's change between the two points
(times its ratio for receptances; the 2D change from its runs on a grid of scales and its
nuisance sensitivities). The point that minimises this mapped error (the scale grid, then a
bounded search over scale and factors with the nuisance prior) is run in 3D; with two runs the
3D-minus-2D correction is interpolated along the line through them and the mapping made once
more. So a candidate costs two or three 3D runs, and the 2D model's form difference enters only
through a difference of its own responses. A candidate whose first run leaves the site's 3D error
within UNSEEN_SHARE is not seen by the 3D model: that one run is all it costs. The 3D model's total error (``tz3d compare --model
3d``'s score, at 16 receptance frequencies per channel: FIDELITY_3D) is reported before and
after each. The 2D nuisance values themselves are not carried over (they compensate the 2D
model's form; the refit starts from the site as given, whose 3D materials ``tz3d calibrate
--model 3d`` calibrates).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from tz3d.compare.diagnose import NUISANCE_INTERVAL_PREFIX, Diagnosis, _typed, log
from tz3d.compare.metrics import compare_prediction
from tz3d.compare.objective import NUISANCE_BOUNDS, NUISANCE_PRIOR_SIGMA, full_comparison
from tz3d.compare.predict import Fidelity, Prediction, predict
from tz3d.fe3d.model import COUNTERPARTS_3D
from tz3d.fe3d.reduction import reuse_only
from tz3d.measurements import Bundle
from tz3d.params import Effect, Site
from tz3d.params.contract import get
from tz3d.params.models import model as model_entry
from tz3d.params.site import check_site

N_CANDIDATES_3D = 2  # the 2D ranking's best kinds refitted in 3D, at most
RUNNER_UP_SHARE = 0.5  # a kind the 2D stage did not select is refitted if it removes this share of the best's 2D error
SCALE_BOUNDS = (0.25, 4.0)  # the refitted magnitude, times the 2D value, stays within these
MAPPED_GRID = np.geomspace(*SCALE_BOUNDS, 25)  # scales the mapped error is evaluated at (2D runs)
MAPPING_STEPS = 2  # 3D runs after the first, at most; fewer when the mapping lands on a scale already run
SAME_SCALE = 0.1  # |ln(s / s_run)| below this: a scale already run in 3D
# the 3D stage's receptances at 16 log-spaced frequencies per channel: each frequency is a complex
# factorisation (9.4 s at the default mesh), so the 80 of a comparison cost about 700 s per 3D run
# against 190 s for the pass-by (20 frequencies: 188 s); ``compare --model 3d`` scores at 80
FIDELITY_3D = Fidelity(settlement=False, max_frequencies=16)
N_NUISANCE_3D = 2  # nuisance factors refitted with a candidate in 3D, at most: the ones its 2D fit moved most
NUISANCE_STEP = math.log(1.1)  # the 2D model's nuisance sensitivities: forward differences in ln(factor)


@dataclass
class Refit3D:
    kind: str
    parameters_2d: dict
    parameters: dict  # after the 3D refit of its magnitude
    error_before: float  # the 3D model's total error without it (noise units)
    error_after: float
    # (scale of the 2D magnitude, 3D error, nuisance factors {2D key: factor}) of each 3D run
    runs: list[tuple[float, float, dict]] = field(default_factory=list)
    mapped: list[tuple[float, float]] = field(default_factory=list)  # (scale, its mapped error) before each 3D run
    wall_time_s: float = 0.0
    nuisance: dict = field(default_factory=dict)  # the best run's nuisance factors (2D keys; COUNTERPARTS_3D in 3D)
    # (places moved from the 2D one, 3D error at the 2D magnitude) of each run of the place screening
    places: list[tuple[int, float]] = field(default_factory=list)
    place_step: int = 0  # the place kept, in places moved from the 2D one

    @property
    def scale(self) -> float:
        return min(self.runs, key=lambda r: r[1])[0] if self.runs else 1.0

    @property
    def error_nominal(self) -> float:
        """The least 3D error of its runs at the site's own nuisance values (the magnitude alone)."""
        nominal = [e for _, e, f in self.runs if all(abs(v - 1.0) < 1e-12 for v in f.values())]
        return min(nominal) if nominal else self.error_after


@dataclass
class Diagnosis3D:
    diagnosis: Diagnosis  # the 2D stage
    mesh_size_m: float
    baseline_error: float  # the 3D model of the site as given
    refits: list[Refit3D]
    wall_time_s: float

    @property
    def best(self) -> Refit3D | None:
        """Of the refits that lower the 3D error, the kind that lowers it most with the site's
        own nuisance values (``error_nominal``): every kind is ranked on the same footing,
        while the nuisance factors refitted with a kind (which differ from kind to kind, and
        can absorb the model's form error for a wrong one) only improve the applied site."""
        gains = [r for r in self.refits if r.error_after < self.baseline_error]
        return min(gains, key=lambda r: (r.error_nominal, r.error_after)) if gains else None

    def to_json(self) -> dict:
        return {"model": "3d", "mesh_size_m": self.mesh_size_m, "baseline_error_3d": self.baseline_error,
                "refits_3d": [asdict(r) | {"scale": r.scale, "error_nominal": r.error_nominal} for r in self.refits],
                "best_3d": None if self.best is None else self.best.kind, "wall_time_s": self.wall_time_s,
                "diagnosis_2d": self.diagnosis.to_json()}


def scaled_effect(kind: str, parameters: dict, scale: float) -> Effect:
    """The effect with its magnitude (every entry of a list) times ``scale``, within its bounds."""
    entry = get(kind)
    key, spec = entry.magnitude_key, entry.keys[entry.magnitude_key]
    p = dict(parameters)
    v = p[key]
    new = [min(max(x * scale, spec.low), spec.high) for x in (v if isinstance(v, list | tuple) else [v])]
    p[key] = new if isinstance(v, list | tuple) else new[0]
    return Effect(kind, _typed(kind, p))


def with_nuisance(site: Site, factors: dict[str, float], model: str) -> Site:
    """``site`` with nuisance factors ({"section.key": factor}, 2D keys) applied: in the 2D model
    to the keys themselves, in the 3D model to their counterparts (COUNTERPARTS_3D)."""
    changes: dict[str, dict] = {}
    for key, f in factors.items():
        for target in model_entry(model).counterparts(key):
            section, name = target.split(".")
            changes.setdefault(section, {})[name] = getattr(getattr(site, section), name) * f
    return site.replace(**changes) if changes else site


def confounded_3d(fit, baseline) -> list[str]:
    """The nuisance factors the 2D refinement refitted with ``fit`` (those it is confounded with)
    that have a 3D counterpart, the ones it moved most from ``baseline``'s first, N_NUISANCE_3D at
    most."""
    refitted = [k.removeprefix(NUISANCE_INTERVAL_PREFIX) for k in fit.intervals if k.startswith(NUISANCE_INTERVAL_PREFIX)]
    keys = [k for k in refitted if k in fit.nuisance and k in COUNTERPARTS_3D]
    moved = {k: abs(math.log(fit.nuisance[k] / baseline.nuisance.get(k, 1.0))) for k in keys}
    return sorted(keys, key=lambda k: -moved[k])[:N_NUISANCE_3D]


def _on_axis(p: Prediction, ref: Prediction, cid: str) -> np.ndarray:
    """Channel ``cid`` of ``p`` on the axis (model time or frequency) of ``ref``."""
    if cid in ref.t:
        return np.interp(ref.t[cid], p.t[cid], p.y[cid])
    return np.interp(ref.x[cid], p.x[cid], p.y[cid])


class Mapping:
    """Output space mapping (Bandler et al. 2004) of the 3D model on the 2D one, over the point
    x = (ln scale, ln factor of each refitted nuisance key).

    The coarse (2D) model at x: its runs on the scale grid (at the nominal nuisance), linear in
    ln(scale) between them, plus its nuisance sensitivities (forward differences at the 2D
    magnitude) times the log factors. The mapped 3D prediction: the coarse one plus the
    3D-minus-coarse correction of the 3D runs made so far (``anchors``), constant with one,
    linear along the line through the two nearest with more. Receptances are mapped in log (so
    corrected by their ratio), time histories as they are; everything on the first 3D run's
    axis."""

    def __init__(self, ref: Prediction, grid: list[float], p2_grid: list[Prediction],
                 sensitivities: list[Prediction], p2_nominal: Prediction) -> None:
        self.ref = ref
        self.logs = {cid for cid in ref.y if cid not in ref.t}
        self.ln_grid = np.log(grid)
        self.grid = np.array([self._vector(p) for p in p2_grid])  # (n_grid, n_out)
        nominal = self._vector(p2_nominal)
        self.sens = [(self._vector(p) - nominal) / NUISANCE_STEP for p in sensitivities]
        self.anchors: list[tuple[np.ndarray, np.ndarray]] = []  # (x, 3D minus coarse)

    def _vector(self, p: Prediction) -> np.ndarray:
        parts = [_on_axis(p, self.ref, cid) for cid in self.ref.y]
        return np.concatenate([np.log(np.maximum(v, 1e-300)) if cid in self.logs else v
                               for cid, v in zip(self.ref.y, parts, strict=True)])

    def _prediction(self, v: np.ndarray) -> Prediction:
        out, i = Prediction(), 0
        for cid, y in self.ref.y.items():
            part = v[i:i + y.size]
            i += y.size
            if cid in self.ref.t:
                out.t[cid] = self.ref.t[cid]
            else:
                out.x[cid] = self.ref.x[cid]
            out.y[cid] = np.exp(part) if cid in self.logs else part
        return out

    def coarse(self, x: np.ndarray) -> np.ndarray:
        j = int(np.clip(np.searchsorted(self.ln_grid, x[0]) - 1, 0, self.ln_grid.size - 2))
        w = (x[0] - self.ln_grid[j]) / (self.ln_grid[j + 1] - self.ln_grid[j])
        v = (1 - w) * self.grid[j] + w * self.grid[j + 1]
        return v + sum((s * xi for s, xi in zip(self.sens, x[1:], strict=True)), np.zeros_like(v))

    def add(self, x: np.ndarray, p3: Prediction) -> None:
        self.anchors.append((np.array(x, float), self._vector(p3) - self.coarse(x)))

    def __call__(self, x: np.ndarray) -> Prediction:
        near = sorted(self.anchors, key=lambda a: float(np.linalg.norm(x - a[0])))[:2]
        c = near[0][1]
        if len(near) == 2:
            d = near[1][0] - near[0][0]
            w = float((x - near[0][0]) @ d / (d @ d))
            c = near[0][1] + w * (near[1][1] - near[0][1])
        return self._prediction(self.coarse(x) + c)


MAX_PLACE_STEPS = 3  # the 3D stage moves a local candidate at most this many places either way
PLACE_GAIN = 1e-3  # ... and on only while each move lowers the 3D error by this share at least
# a candidate that changes the site's 3D error by less than this share at its 2D place and
# magnitude is not seen by the 3D model: it is neither moved nor refitted (one 3D run)
UNSEEN_SHARE = 1e-3


def unseen_in_3d(error: float, error_before: float) -> bool:
    return abs(error - error_before) < UNSEEN_SHARE * error_before


def locate_in_3d(site: Site, bundle: Bundle, kind: str, parameters: dict, error_before: float = math.inf
                 ) -> tuple[int, dict, Prediction | None, list[tuple[int, float]]]:
    """The place of a local candidate (a kind with ``moved``) screened with the 3D model itself,
    at its 2D magnitude: the 2D place and one place either side, then on in the better direction
    while each move lowers the 3D error by PLACE_GAIN at least, MAX_PLACE_STEPS at most (a
    candidate the 3D model barely sees is not walked along the track; one that changes the 3D
    error ``error_before`` of the site without it by less than that share at its 2D place is
    not moved at all). Returns the best place (places moved; the 2D place unless a move gains
    that share), its parameters and 3D prediction, and (places moved, 3D error) of each run; a
    kind without ``moved`` keeps its 2D place, unrun (step 0, no prediction)."""
    entry = get(kind)
    if entry.moved is None:
        return 0, dict(parameters), None, []
    runs: dict[int, tuple[float, dict, Prediction] | None] = {}

    def at(step: int) -> float:
        if step not in runs:
            p = entry.moved(dict(parameters), step, site.layout.sleeper_spacing_m) if step else dict(parameters)
            try:
                model_site = None if p is None else check_site(site.with_effects(Effect(kind, _typed(kind, p))),
                                                               "diagnose --model 3d")
            except ValueError:  # moved off the track (past the last sleeper: the site's check)
                model_site = None
            runs[step] = None
            if model_site is not None:
                pred = predict(model_site, bundle, FIDELITY_3D, "3d")
                e = compare_prediction(bundle, pred).total
                log(f"diagnose --model 3d: {kind} at {entry.location(p)} (moved {step:+d}): 3D error {e:.3f}")
                runs[step] = (e, p, pred)
        return math.inf if runs[step] is None else runs[step][0]

    def better(a: int, b: int) -> bool:  # at() runs each place once; the walk reads them again
        return at(a) < (1.0 - PLACE_GAIN) * at(b)

    e0 = at(0)
    if runs[0] is not None and unseen_in_3d(e0, error_before):
        return 0, runs[0][1], runs[0][2], [(0, e0)]  # no place is better
    direction = min((-1, 1), key=at)
    step = direction
    while better(step, step - direction) and abs(step) < MAX_PLACE_STEPS:
        step += direction
    best = min((s for s in runs if runs[s] is not None), key=lambda s: runs[s][0])
    best = best if runs[0] is None or better(best, 0) else 0  # a move must gain, or the 2D place stays
    return best, runs[best][1], runs[best][2], sorted((s, r[0]) for s, r in runs.items() if r is not None)


def refit_in_3d(site: Site, bundle: Bundle, kind: str, parameters: dict, error_before: float,
                nuisance_keys: tuple[str, ...] = (), first: Prediction | None = None) -> Refit3D:
    """The kind's magnitude and the nuisance factors it is confounded with (``nuisance_keys``,
    2D keys with COUNTERPARTS_3D) refitted by two or three 3D runs, by output space mapping on
    the 2D model (module docstring). ``first``: the 3D prediction at ``parameters`` and the
    nominal nuisance, when the place screening already made it."""
    t0 = time.perf_counter()
    keys = tuple(nuisance_keys)

    def run(x: np.ndarray, model: str) -> Prediction:
        factors = {k: float(math.exp(v)) for k, v in zip(keys, x[1:], strict=True)}
        model_site = with_nuisance(site, factors, model).with_effects(scaled_effect(kind, parameters, math.exp(x[0])))
        return predict(model_site, bundle, FIDELITY_3D, model)

    def point(scale: float, lnf=None) -> np.ndarray:
        return np.array([math.log(scale), *(np.zeros(len(keys)) if lnf is None else lnf)])

    grid = sorted({1.0, *(float(s) for s in MAPPED_GRID)})
    lo = np.array([math.log(SCALE_BOUNDS[0]), *[math.log(NUISANCE_BOUNDS[0])] * len(keys)])
    hi = np.array([math.log(SCALE_BOUNDS[1]), *[math.log(NUISANCE_BOUNDS[1])] * len(keys)])
    runs, mapped_log, mapping = [], [], None
    x = point(1.0)
    for step in range(1 + MAPPING_STEPS):
        p3 = first if step == 0 and first is not None else run(x, "3d")
        e = compare_prediction(bundle, p3).total
        factors = {k: float(math.exp(v)) for k, v in zip(keys, x[1:], strict=True)}
        log(f"diagnose --model 3d: {kind} x {math.exp(x[0]):.3g}"
            + "".join(f", {k} x {f:.3g}" for k, f in factors.items()) + f": 3D error {e:.3f}")
        runs.append((float(math.exp(x[0])), e, factors))
        if step == 0 and unseen_in_3d(e, error_before):
            log(f"diagnose --model 3d: {kind} changes the 3D error by less than {UNSEEN_SHARE:.1%} at its 2D "
                "magnitude: not seen by the 3D model, not refitted")
            break
        if mapping is None:  # the 2D model's runs of the mapping, made once the 3D model sees the candidate
            p2_grid = [run(point(s), "2d") for s in grid]
            sens = [run(point(1.0, NUISANCE_STEP * np.eye(len(keys))[i]), "2d") for i in range(len(keys))]
            mapping = Mapping(p3, grid, p2_grid, sens, p2_grid[grid.index(1.0)])
        mapping.add(x, p3)
        if step == MAPPING_STEPS:
            break
        # the first mapped step moves the magnitude alone (the 2D model's nuisance sensitivities
        # need not be the 3D one's: a joint step is tried after it, and the best run is kept)
        proposals = [_mapped_optimum(mapping, bundle, grid, lo, hi, joint) for joint in
                     ((False, True) if step == 0 and keys else (bool(keys),))]
        fresh = [(x, value) for x, value in proposals
                 if all(np.linalg.norm(x - point(s, np.log(list(f.values())) if f else None)) >= SAME_SCALE
                        for s, _, f in runs)]
        if not fresh:
            break
        x, value = fresh[0]
        mapped_log.append((float(math.exp(x[0])), value))
    s_best, e_best, f_best = min(runs, key=lambda r: r[1])
    eff = scaled_effect(kind, parameters, s_best)
    return Refit3D(kind, dict(parameters), eff.to_dict(), error_before, e_best, runs, mapped_log,
                   time.perf_counter() - t0, nuisance=f_best)


def _mapped_optimum(mapping: Mapping, bundle: Bundle, grid: list[float], lo: np.ndarray,
                    hi: np.ndarray, joint: bool = True) -> tuple[np.ndarray, float]:
    """The point of least mapped error: the scale grid at the nominal nuisance, then (``joint``,
    with nuisance keys) a bounded Powell search over scale and factors from the grid's best. The
    factors carry the 2D diagnosis's prior (NUISANCE_PRIOR_SIGMA in ln factor, weighted as one
    channel's squared error per factor)."""
    from scipy.optimize import minimize

    def objective(x: np.ndarray) -> float:
        prior = float(np.sum((x[1:] / NUISANCE_PRIOR_SIGMA) ** 2)) / len(mapping.ref.y)
        return compare_prediction(bundle, mapping(x)).total ** 2 + prior

    n = lo.size
    on_grid = {s: objective(np.array([math.log(s), *np.zeros(n - 1)])) for s in grid}
    s0 = min(on_grid, key=on_grid.get)
    x0 = np.array([math.log(s0), *np.zeros(n - 1)])
    if n == 1 or not joint:
        return x0, float(math.sqrt(on_grid[s0]))
    res = minimize(objective, x0, method="Powell", bounds=list(zip(lo, hi, strict=True)),
                   options={"xtol": 0.01, "ftol": 1e-4, "maxfev": 40 * n})
    x = res.x if res.fun < on_grid[s0] else x0
    return np.asarray(x, float), float(math.sqrt(min(res.fun, on_grid[s0])))


def candidates_3d(diag: Diagnosis, n_candidates: int = N_CANDIDATES_3D) -> list:
    """The 2D fits worth 3D runs: the 2D selection's kinds first, then the ranking's next ones
    while they remove at least RUNNER_UP_SHARE of the 2D error the best one removes (a 2D
    ranking that is close may be reversed by the 3D model's form; one that is clear is not worth
    three 3D runs), at most ``n_candidates``, kinds the 3D model refuses left out."""
    usable = [f for f in [*diag.selected, *diag.fits]
              if f.parameters and np.isfinite(f.J) and not get(f.kind).refused_in_3d]
    if not usable:
        return []
    selected = {f.kind for f in diag.selected}
    best_gain = max(diag.baseline.error - f.error for f in usable)
    chosen, seen = [], set()
    for f in usable:
        close = diag.baseline.error - f.error >= RUNNER_UP_SHARE * best_gain
        if f.kind not in seen and (f.kind in selected or close or not chosen):
            chosen.append(f)
            seen.add(f.kind)
        if len(chosen) >= n_candidates:
            break
    return chosen


def diagnose_3d(site: Site, bundle: Bundle, diag: Diagnosis, *, n_candidates: int = N_CANDIDATES_3D) -> Diagnosis3D:
    """Refit the 2D diagnosis's best candidates (its selection, then the ranking) in the 3D
    model of ``site`` (mesh: ``solid3d.mesh_size_m``)."""
    t0 = time.perf_counter()
    base = full_comparison(site, bundle, FIDELITY_3D, "3d").total
    log(f"diagnose --model 3d: 3D error of the site as given {base:.3f}")
    chosen = candidates_3d(diag, n_candidates)
    refits = []
    with reuse_only():  # with solid3d.reduction: the baseline's basis serves the candidates that change only gaps
        for f in chosen:
            t_place = time.perf_counter()
            step, placed, first, places = locate_in_3d(site, bundle, f.kind, f.parameters, base)
            r = refit_in_3d(site, bundle, f.kind, placed, base, tuple(confounded_3d(f, diag.baseline)), first)
            r.parameters.pop("kind", None)
            r.parameters_2d, r.places, r.place_step = dict(f.parameters), places, step
            r.wall_time_s = time.perf_counter() - t_place  # the place screening included
            refits.append(r)
    return Diagnosis3D(diag, site.solid3d.mesh_size_m, base, refits, time.perf_counter() - t0)


def apply_diagnosis_3d(site: Site, d3: Diagnosis3D) -> Site:
    """The site with the 3D stage's best refit (the one effect that lowers the 3D error most)."""
    import dataclasses

    best = d3.best
    if best is None:
        return site
    with_best = with_nuisance(site, best.nuisance, "3d").with_effects(Effect(best.kind, _typed(best.kind, best.parameters)))
    return dataclasses.replace(with_best,
                               name=f"{site.name} + {best.kind} (3D)")
