"""The 3D stage of a diagnosis (``tz3d diagnose --model 3d``).

The 2D diagnosis ranks the candidates (hundreds of runs: only the 2D model can afford them).
The best ones are then refitted in the 3D model, one at a time on the site as given: their
magnitude (the kind's ``magnitude_key``, every entry scaled alike), the location kept from 2D.
The refit is an output space mapping (Bandler et al. 2004; the 2D model as the coarse model):
one 3D run at the 2D magnitude, then the 3D prediction at any other scale is taken as that run
plus the 2D model's change between the two scales (times its ratio for receptances). The
scale that minimises this mapped error over a grid is run in 3D; with two runs the 3D-minus-2D
correction is interpolated in ln(scale) between them and the mapping made once more. So a
candidate costs two or three 3D runs (three or four with the parabola
through three scales of the first version), and the 2D model's form difference
enters only through a difference of its own responses. The 3D model's total error (``tz3d
compare --model 3d``'s score, at 16 receptance frequencies per channel: FIDELITY_3D) is
reported before and after each. The 2D nuisance factors are
not carried over: they are factors on 2D springs, which the 3D model does not have (its
materials are calibrated on their own: ``tz3d calibrate --model 3d``).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from tz3d.compare.diagnose import Diagnosis, _typed, log
from tz3d.compare.metrics import compare_prediction
from tz3d.compare.objective import full_comparison
from tz3d.compare.predict import Fidelity, Prediction, predict
from tz3d.effects.registry import get
from tz3d.measurements import Bundle
from tz3d.params import Effect, Site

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


@dataclass
class Refit3D:
    kind: str
    parameters_2d: dict
    parameters: dict  # after the 3D refit of its magnitude
    error_before: float  # the 3D model's total error without it (noise units)
    error_after: float
    runs: list[tuple[float, float]] = field(default_factory=list)  # (scale of the 2D magnitude, 3D error)
    mapped: list[tuple[float, float]] = field(default_factory=list)  # (scale, its mapped error) before each 3D run
    wall_time_s: float = 0.0

    @property
    def scale(self) -> float:
        return min(self.runs, key=lambda r: r[1])[0] if self.runs else 1.0


@dataclass
class Diagnosis3D:
    diagnosis: Diagnosis  # the 2D stage
    mesh_size_m: float
    baseline_error: float  # the 3D model of the site as given
    refits: list[Refit3D]
    wall_time_s: float

    @property
    def best(self) -> Refit3D | None:
        """The refit that lowers the 3D error most, if any does."""
        gains = [r for r in self.refits if r.error_after < self.baseline_error]
        return min(gains, key=lambda r: r.error_after) if gains else None

    def to_json(self) -> dict:
        return {"model": "3d", "mesh_size_m": self.mesh_size_m, "baseline_error_3d": self.baseline_error,
                "refits_3d": [asdict(r) | {"scale": r.scale} for r in self.refits],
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


def _on_axis(p: Prediction, ref: Prediction, cid: str) -> np.ndarray:
    """Channel ``cid`` of ``p`` on the axis (model time or frequency) of ``ref``."""
    if cid in ref.t:
        return np.interp(ref.t[cid], p.t[cid], p.y[cid])
    return np.interp(ref.x[cid], p.x[cid], p.y[cid])


def mapped_prediction(anchors: list[tuple[float, Prediction, Prediction]], scale: float, p2: Prediction) -> Prediction:
    """The 3D prediction at ``scale`` from the 2D one there (``p2``) and the 3D runs made so far,
    ``anchors`` = [(scale, 3D prediction, 2D prediction)]: the 2D prediction plus the 3D-minus-2D
    correction, constant with one anchor, linear in ln(scale) through the two nearest with more
    (output space mapping). Receptances are corrected by their ratio (in log), other channels by
    their difference; everything on the first 3D run's axis."""
    near = sorted(anchors, key=lambda a: abs(math.log(scale / a[0])))[:2]
    first = anchors[0][1]
    out = Prediction()
    for cid in first.y:
        ratio = cid not in first.t and all(np.all(a[1].y[cid] > 0) and np.all(a[2].y[cid] > 0) for a in near) \
            and np.all(p2.y[cid] > 0)
        fwd, inv = (np.log, np.exp) if ratio else ((lambda v: v), (lambda v: v))
        corr = [fwd(_on_axis(a[1], first, cid)) - fwd(_on_axis(a[2], first, cid)) for a in near]
        c = corr[0]
        if len(near) == 2:
            w = math.log(scale / near[0][0]) / math.log(near[1][0] / near[0][0])
            c = corr[0] + w * (corr[1] - corr[0])
        if cid in first.t:
            out.t[cid] = first.t[cid]
        else:
            out.x[cid] = first.x[cid]
        out.y[cid] = inv(fwd(_on_axis(p2, first, cid)) + c)
    return out


def refit_in_3d(site: Site, bundle: Bundle, kind: str, parameters: dict, error_before: float) -> Refit3D:
    """The kind's magnitude refitted by two or three 3D runs, by output space mapping on the
    2D model (module docstring)."""
    t0 = time.perf_counter()

    def run(scale: float, model: str) -> Prediction:
        return predict(site.with_effects(scaled_effect(kind, parameters, scale)), bundle, FIDELITY_3D, model)

    grid = sorted({1.0, *(float(s) for s in MAPPED_GRID)})
    p2 = {s: run(s, "2d") for s in grid}
    runs, anchors, mapped_log = [], [], []
    scale = 1.0
    for step in range(1 + MAPPING_STEPS):
        p3 = run(scale, "3d")
        e = compare_prediction(bundle, p3).total
        log(f"diagnose --model 3d: {kind} x {scale:.3g}: 3D error {e:.3f}")
        runs.append((scale, e))
        anchors.append((scale, p3, p2[scale]))
        if step == MAPPING_STEPS:
            break
        mapped = {s: compare_prediction(bundle, mapped_prediction(anchors, s, p2[s])).total for s in grid}
        scale = min(mapped, key=mapped.get)
        if any(abs(math.log(scale / s)) < SAME_SCALE for s, _ in runs):
            break
        mapped_log.append((scale, mapped[scale]))
    s_best, e_best = min(runs, key=lambda r: r[1])
    eff = scaled_effect(kind, parameters, s_best)
    return Refit3D(kind, dict(parameters), eff.to_dict(), error_before, e_best, runs, mapped_log,
                   time.perf_counter() - t0)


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
    for f in chosen:
        r = refit_in_3d(site, bundle, f.kind, f.parameters, base)
        r.parameters.pop("kind", None)
        refits.append(r)
    return Diagnosis3D(diag, site.solid3d.mesh_size_m, base, refits, time.perf_counter() - t0)


def apply_diagnosis_3d(site: Site, d3: Diagnosis3D) -> Site:
    """The site with the 3D stage's best refit (the one effect that lowers the 3D error most)."""
    import dataclasses

    best = d3.best
    if best is None:
        return site
    return dataclasses.replace(site.with_effects(Effect(best.kind, _typed(best.kind, best.parameters))),
                               name=f"{site.name} + {best.kind} (3D)")
