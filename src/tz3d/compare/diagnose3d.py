"""The 3D stage of a diagnosis (``tz3d diagnose --model 3d``).

The 2D diagnosis ranks the candidates (hundreds of runs: only the 2D model can afford them).
The best ones are then refitted in the 3D model, one at a time on the site as given: their
magnitude (the kind's ``magnitude_key``, every entry scaled alike) by a few 3D runs (the 2D
value, half and twice it, and the minimum of a parabola through the three in log scale), the
location kept from 2D. The 3D model's total error (``tz3d compare --model 3d``'s score) is
reported before and after each. The 2D nuisance factors are not carried over: they are
factors on 2D springs, which the 3D model does not have (its materials are calibrated on their
own: ``tz3d calibrate --model 3d``).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from tz3d.compare.diagnose import Diagnosis, _typed, log
from tz3d.compare.objective import full_comparison
from tz3d.compare.predict import Fidelity
from tz3d.effects.registry import get
from tz3d.measurements import Bundle
from tz3d.params import Effect, Site

N_CANDIDATES_3D = 2  # the 2D ranking's best kinds refitted in 3D
SCALES = (1.0, 0.5, 2.0)  # the magnitude's first 3D runs, times the 2D value
SCALE_BOUNDS = (0.25, 4.0)  # the parabola's minimum is kept within these
FIDELITY_3D = Fidelity(settlement=False)


@dataclass
class Refit3D:
    kind: str
    parameters_2d: dict
    parameters: dict  # after the 3D refit of its magnitude
    error_before: float  # the 3D model's total error without it (noise units)
    error_after: float
    runs: list[tuple[float, float]] = field(default_factory=list)  # (scale of the 2D magnitude, 3D error)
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


def parabola_minimum(runs: list[tuple[float, float]]) -> float | None:
    """The minimum in log scale of the parabola through three (scale, error) runs, within
    SCALE_BOUNDS; None when the three do not curve upward."""
    x = np.log([r[0] for r in runs[:3]])
    y = np.array([r[1] for r in runs[:3]])
    a, b, _ = np.polyfit(x, y, 2)
    if a <= 0:
        return None
    return float(np.clip(math.exp(-b / (2 * a)), *SCALE_BOUNDS))


def refit_in_3d(site: Site, bundle: Bundle, kind: str, parameters: dict, error_before: float) -> Refit3D:
    """The kind's magnitude refitted by 3D runs (SCALES, then the parabola's minimum)."""
    t0 = time.perf_counter()

    def error(scale: float) -> float:
        e = full_comparison(site.with_effects(scaled_effect(kind, parameters, scale)), bundle, FIDELITY_3D, "3d").total
        log(f"diagnose --model 3d: {kind} x {scale:.3g}: 3D error {e:.3f}")
        return e

    runs = [(s, error(s)) for s in SCALES]
    s_min = parabola_minimum(runs)
    if s_min is not None and all(abs(math.log(s_min / s)) > 0.05 for s, _ in runs):
        runs.append((s_min, error(s_min)))
    s_best, e_best = min(runs, key=lambda r: r[1])
    eff = scaled_effect(kind, parameters, s_best)
    return Refit3D(kind, dict(parameters), eff.to_dict(), error_before, e_best, runs,
                   time.perf_counter() - t0)


def diagnose_3d(site: Site, bundle: Bundle, diag: Diagnosis, *, n_candidates: int = N_CANDIDATES_3D) -> Diagnosis3D:
    """Refit the 2D diagnosis's best candidates (its selection, then the ranking) in the 3D
    model of ``site`` (mesh: ``solid3d.mesh_size_m``)."""
    t0 = time.perf_counter()
    base = full_comparison(site, bundle, FIDELITY_3D, "3d").total
    log(f"diagnose --model 3d: 3D error of the site as given {base:.3f}")
    chosen, seen = [], set()
    for f in [*diag.selected, *diag.fits]:
        if f.parameters and np.isfinite(f.J) and f.kind not in seen and not get(f.kind).refused_in_3d:
            chosen.append(f)
            seen.add(f.kind)
        if len(chosen) >= n_candidates:
            break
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
