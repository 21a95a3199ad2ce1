"""compare / history / calibrate (2D and 3D): the user-facing steps around the diagnosis, each
running the models and writing its folder through the report writers."""

from __future__ import annotations

import hashlib
import math
import time
from pathlib import Path

import numpy as np

from tz3d.compare.breakdown import breakdown
from tz3d.compare.calibrate3d import calibrate_3d
from tz3d.compare.metrics import Comparison, compare_prediction, extrema_weights
from tz3d.compare.predict import PREDICTION_CONVENTION, Fidelity, Prediction, predict, site_for_bundle
from tz3d.layout import build_layout
from tz3d.measurements import Bundle, read_bundle
from tz3d.params import Site, save_site
from tz3d.params.models import model as model_entry
from tz3d.reports.compare_report import append_history, write_comparison
from tz3d.reports.plots import plot_receptances
from tz3d.results import atomic_write_bytes, atomic_write_json

TABLE4_BOUNDS = {  # source Table 4: calibration bounds of the 2D ballasted track
    "rail_pad_stiffness_n_per_m": (10e6, 1000e6), "rail_pad_damping_ns_per_m": (5e3, 1000e3),
    "ballast_stiffness_n_per_m": (10e6, 1000e6), "ballast_damping_ns_per_m": (5e3, 1000e3),
    "ballast_mass_kg": (10.0, 1000.0), "subgrade_stiffness_n_per_m": (10e6, 1000e6),
    "subgrade_damping_ns_per_m": (5e3, 1000e3), "shear_stiffness_n_per_m": (10e6, 1000e6),
    "shear_damping_ns_per_m": (5e3, 1000e3),
}


def bundle_digest(bundle: Bundle) -> str:
    return bundle.digest()


def cached_predict(site: Site, bundle: Bundle, fidelity: Fidelity, cache: Path | None,
                   model: str = "2d") -> Prediction:
    """Predictions cached by the digest of the site (the 3D mesh size with it), the bundle's
    channels, the fidelity and the model."""
    if cache is None:
        return predict(site, bundle, fidelity, model)
    what = f"{PREDICTION_CONVENTION}|{site.digest()}|{bundle_digest(bundle)}|{fidelity}"
    what += f"|{model}"
    key = hashlib.sha256(what.encode()).hexdigest()[:20]
    path = cache / f"{key}.npz"
    if path.exists():
        with np.load(path) as z:
            pred = Prediction()
            for name in z.files:
                part, cid = name.split(":", 1)
                getattr(pred, part)[cid] = z[name]
            return pred
    pred = predict(site, bundle, fidelity, model)
    import io

    buf = io.BytesIO()
    np.savez(buf, **{f"{part}:{cid}": v for part in ("x", "y", "t") for cid, v in getattr(pred, part).items()})
    atomic_write_bytes(path, buf.getvalue())
    return pred


def run_compare(site: Site, bundle_path: str | Path, out: Path, *, history: Path | None = None,
                revision: str | None = None, fidelity: Fidelity = Fidelity(),
                model: str = "2d") -> tuple[Comparison, dict]:

    t0 = time.perf_counter()
    bundle = read_bundle(bundle_path)
    site = site_for_bundle(site, bundle)
    out = Path(out)
    history = out.resolve().parent if history is None else Path(history)
    import logging

    logging.getLogger("tz3d.compare").info(
        f"compare: {model} model for {len(bundle.channels)} channels of {bundle.path} (cached predictions reused) ...")
    pred = cached_predict(site, bundle, fidelity, history / ".tz3d-cache", model)
    cmp = compare_prediction(bundle, pred)
    bd = breakdown(cmp, site, build_layout(site))
    meta = {"site_name": site.name, "site_digest": site.digest(), "bundle": str(bundle.path),
            "bundle_site": bundle.site.get("name"), "model": model, "wall_time_s": time.perf_counter() - t0}
    write_comparison(cmp, bd, out, f"{site.name} versus {bundle.site.get('name')}", meta)
    default = site.name + model_entry(model).revision_label
    append_history(history, {"revision": revision or default, "site_digest": site.digest(), "model": model,
                             "bundle": str(Path(bundle.path).resolve()), "bundle_digest": bundle_digest(bundle),
                             "total_error": cmp.total, "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                             "channels": {c.id: c.normalised for c in cmp.channels}, "out": str(out)})
    return cmp, bd


CALIBRATION_FREQUENCIES = 120  # per channel, log-spaced in valid_hz


def receptance_objective(site: Site, bundle: Bundle) -> float:
    """Sum over the receptance channels of Phi = e^T Q e (Eqs. 17-18) inside valid_hz."""
    pred = predict(site, bundle, Fidelity(max_frequencies=CALIBRATION_FREQUENCIES, settlement=False))
    total = 0.0
    for c in bundle.of_kind("receptance"):
        idx = np.searchsorted(c.x, pred.x[c.id])
        logd = np.log10(c.y[idx])
        e = logd - np.log10(pred.y[c.id])
        total += float(e @ (extrema_weights(logd) * e))
    return total


def calibrate(site: Site, bundle_path: str | Path, out: Path, max_evaluations: int = 400,
              only: tuple[str, ...] | None = None) -> tuple[Site, dict]:
    """The source's procedure: Nelder-Mead in the bounds of its Table 4 (ballasted track), and
    the slab's pad and foundation within a factor 5, on the receptance error. ``only``: the
    parameters fitted ("section.key" of that list, or a section's name for all of its ones);
    the others keep the site's values."""
    import dataclasses

    from scipy.optimize import minimize

    bundle = read_bundle(bundle_path)
    rec = dataclasses.replace(bundle, channels=tuple(bundle.of_kind("receptance")))
    if not rec.channels:
        raise ValueError(f"{bundle.path}: calibration needs receptance channels; the bundle has none")
    slab_rec = any((c.excitation.get("sleeper", 1) < 0) for c in rec.channels if "sleeper" in c.excitation)
    params = [("ballasted", k, lo, hi) for k, (lo, hi) in TABLE4_BOUNDS.items()]
    if slab_rec:
        for key in ("rail_pad_stiffness_n_per_m", "rail_pad_damping_ns_per_m",
                    "foundation_bed_modulus_n_per_m3", "foundation_damping_ns_per_m2"):
            v = getattr(site.slab, key)
            params.append(("slab", key, v / 5, v * 5))
    if only is not None:
        names = [f"{s}.{k}" for s, k, *_ in params]
        sections = sorted({s for s, *_ in params})  # the slab's only when the bundle has a slab receptance
        unknown = [n for n in only if n not in names and n not in sections]
        if unknown:
            raise ValueError(f"calibrate --only: unknown parameter(s) {unknown} for {bundle.path}; allowed: "
                             f"{', '.join(names)}, or a section ({', '.join(sections)})")
        params = [p for p, n in zip(params, names, strict=True) if n in only or p[0] in only]
        if not params:
            raise ValueError(f"calibrate --only: no parameter selected; allowed: {', '.join(names)}")
    x0 = np.array([math.log(max(getattr(getattr(site, s), k), lo)) for s, k, lo, _ in params])
    bounds = [(math.log(lo), math.log(hi)) for *_, lo, hi in params]

    def site_of(x: np.ndarray) -> Site:
        ch: dict[str, dict] = {}
        for (s, k, *_), v in zip(params, x, strict=True):
            ch.setdefault(s, {})[k] = float(math.exp(v))
        return site.replace(**ch)

    before = receptance_objective(site, rec)
    res = minimize(lambda x: receptance_objective(site_of(x), rec), x0, method="Nelder-Mead", bounds=bounds,
                   options={"maxfev": max_evaluations, "xatol": 1e-3, "fatol": 1e-4 * before})
    new = dataclasses.replace(site_of(res.x), name=f"{site.name} (calibrated)")
    after = receptance_objective(new, rec)
    out = Path(out)

    save_site(new, out / "calibrated_site.toml")
    p0, p1 = predict(site, rec, Fidelity(max_frequencies=10_000)), predict(new, rec, Fidelity(max_frequencies=10_000))
    curves = []
    for c in rec.channels:
        curves += [(f"{c.id} data", c.x, c.y), (f"{c.id} before", p0.x[c.id], p0.y[c.id]),
                   (f"{c.id} after", p1.x[c.id], p1.y[c.id])]
    plot_receptances(curves, out / "calibration.png", title=f"calibration: Phi {before:.3g} -> {after:.3g}")
    summary = {"objective_before": before, "objective_after": after, "evaluations": int(res.nfev),
               "message": str(res.message),
               "parameters": {f"{s}.{k}": float(math.exp(v)) for (s, k, *_), v in zip(params, res.x, strict=True)}}

    atomic_write_json(out / "calibration.json", summary)
    return new, summary


def calibrate_3d_to(site: Site, bundle_path, out, *, max_iterations: int = 12,
                    progress=None, band: tuple[float, float] | None = None) -> dict:
    """``tz3d calibrate --model 3d``: calibrate and write calibrated_site.toml, calibration.json
    and calibration.png (data, model before and after) into ``out`` (each file atomically)."""
    bundle = read_bundle(bundle_path)
    site = site_for_bundle(site, bundle)
    summary = calibrate_3d(site, bundle, max_iterations=max_iterations, progress=progress, band=band)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_site(summary.pop("site"), out / "calibrated_site.toml")
    curves = []
    for c in bundle.of_kind("receptance"):
        m = summary["curves"][c.id]
        curves += [(f"{c.id} data", c.x, c.y), (f"{c.id} before", np.array(m["frequency_hz"]), np.array(m["before"])),
                   (f"{c.id} after", np.array(m["frequency_hz"]), np.array(m["after"]))]
    plot_receptances(curves, out / "calibration.png",
                     title=f"3D calibration: Phi {summary['objective_before']:.3g} -> {summary['objective_after']:.3g}")
    summary["bundle"] = str(bundle.path)
    atomic_write_json(out / "calibration.json", summary)
    return summary
