"""The diagnosis report: ranking, significance, and each significant effect in plain words."""

from __future__ import annotations

import html
from pathlib import Path

from tz3d.compare.diagnose import MIN_EVIDENCE as min_evidence
from tz3d.compare.diagnose import SPREAD_EVIDENCE, spread_threshold
from tz3d.compare.objective import NUISANCE_BOUNDS
from tz3d.fe3d.model import COUNTERPARTS_3D
from tz3d.params.contract import get, kinds
from tz3d.reports.compare_report import provenance
from tz3d.results import atomic_write_bytes, atomic_write_json


def describe_parameters(kind: str, p: dict) -> str:
    return get(kind).describe(p) if kind in kinds() else str(p)


def explanation(fit, diag) -> str:
    info = get(fit.kind)
    gained = {c: diag.baseline.per_channel.get(c, 0) - fit.per_channel.get(c, 0) for c in fit.explains}
    where = ", ".join(f"{c} (misfit {diag.baseline.per_channel[c]:.1f} -> {fit.per_channel[c]:.1f})"
                      for c in sorted(gained, key=lambda c: -gained[c]))
    return (f"<p><b>{html.escape(fit.kind)}</b>: {html.escape(describe_parameters(fit.kind, fit.parameters))}. "
            f"Physically: {html.escape(info.meaning)}. In the data it shows as: "
            f"{html.escape(info.time_history)}; in receptances: {html.escape(info.receptance)}. "
            f"What points to it here: it explains {html.escape(where or 'the misfit spread over many channels')}; "
            f"the total error falls from {diag.baseline.error:.2f} to {fit.error:.2f} times the noise "
            f"(evidence {fit.evidence:.1f}). 95 % intervals: {html.escape(describe_intervals(fit) or 'none')}.</p>")


def describe_intervals(f) -> str:
    """95 % intervals in words; keys the data cannot pin down are said to be so."""
    parts = []
    for key, (lo, hi) in f.intervals.items():
        if isinstance(lo, list):
            continue
        text = f"{key} {lo:.3g} to {hi:.3g}"
        if not f.pinned.get(key, True):
            text += " (spans its bounds: the data cannot pin it down)"
        parts.append(text)
    return "; ".join(parts)


def describe_places(alike: dict) -> str:
    """The places a fit cannot be told from, in words (Fit.places_alike)."""
    if "sleepers" in alike:
        where = f"the sleepers {', '.join(str(i) for i in alike['sleepers'])}"
    elif "x_m" in alike:
        where = f"x {alike['x_m'][0]:.2f}-{alike['x_m'][1]:.2f} m"
    else:
        where = "; ".join(alike["labels"])
    n = alike.get("n_places", len(alike["labels"]))
    return f"{where} ({n} places within {alike['within']:g} noise variances)"


def ranking_row(k: int, f) -> str:
    fitted = describe_parameters(f.kind, f.parameters) if f.parameters else f.message
    verdict = ("yes" if f.significant else "no") + (" (spread over many channels)" if f.spread else "") \
        + (f" (alternative to {f.alternative_to})" if f.alternative_to else "")
    if f.given:
        verdict += f" (fitted with {', '.join(f.given)} in the model)"
    if f.places_alike:
        fitted += f"; the data cannot tell it from {describe_places(f.places_alike)}"
    cells = [str(k + 1), f.kind, fitted, describe_intervals(f), f"{f.error:.2f}", f"{f.evidence:.1f}", verdict,
             ", ".join(f.explains), str(f.evaluations)]
    return "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>"


def unexplained_section(diag) -> str:
    if not diag.unexplained:
        return "<p>Every fitted channel is explained to within twice its noise variance.</p>"
    items = "".join(f"<li>{html.escape(u['text'])} (misfit {u['misfit']:.1f} noise variances)</li>"
                    for u in diag.unexplained)
    levels = "".join(f"<li>{html.escape(lv['text'])}</li>" for lv in diag.unexplained_levels)
    return ("<p>After the selected effects these channels keep a misfit that no effect of the catalogue "
            f"removes; the physics that could lie behind each:</p><ul>{items}</ul>"
            "<p>Where in the structure the residual points, from which quantities carry it at which sensors "
            "(docs/diagnosis.md, 'Where in the structure'):</p>"
            f"<ul>{levels}</ul>")


def describe_nuisance_3d(factors: dict) -> str:
    """The 3D refit's nuisance factors on the 3D parameters they scale."""
    return "; ".join(f"{', '.join(COUNTERPARTS_3D[k])} x {f:.2f}" for k, f in factors.items()) or "none"


def describe_places_3d(r) -> str:
    """The 3D place screening of one refit: each place's 3D error, the kept one marked."""
    if not r.places:
        return "kept from 2D"
    return ", ".join(f"{'*' if step == r.place_step else ''}{step:+d}: {e:.3f}" for step, e in r.places)


def section_3d(d3) -> str:
    """The 3D stage of ``diagnose --model 3d``: the 3D model's error before and after each refit."""
    if d3 is None:
        return ""
    rows = "".join(
        f"<tr><td>{html.escape(r.kind)}</td><td>{html.escape(describe_parameters(r.kind, r.parameters_2d))}</td>"
        f"<td>{html.escape(describe_parameters(r.kind, r.parameters))} (x {r.scale:.2f})</td>"
        f"<td>{html.escape(describe_nuisance_3d(r.nuisance))}</td><td>{r.error_before:.3f}</td>"
        f"<td>{html.escape(describe_places_3d(r))}</td>"
        f"<td>{r.error_nominal:.3f}</td><td>{r.error_after:.3f}</td><td>{len(r.runs) + max(len(r.places) - 1, 0)}</td>"
        f"<td>{r.wall_time_s:.0f} s</td></tr>"
        for r in d3.refits)
    best = d3.best
    verdict = (f"<p>In the 3D model <b>{html.escape(best.kind)}</b> lowers the total error from "
               f"{d3.baseline_error:.3f} to {best.error_after:.3f} ({1 - best.error_after / d3.baseline_error:.0%}); "
               "<code>--apply</code> writes the site with it.</p>" if best is not None else
               f"<p>No refitted candidate lowers the 3D model's error ({d3.baseline_error:.3f}).</p>")
    return (f"<h2>3D model (mesh {d3.mesh_size_m:g} m)</h2>{verdict}<p>Each candidate's magnitude refitted by 3D "
            "runs (one at the 2D value, then where the 2D model's change from there, added to that run, puts the "
            "least error: output space mapping), with the nuisance factors its 2D fit is confounded with (on their "
            "3D counterparts, from the site as given). A local candidate's place is screened first in 3D at its 2D "
            "magnitude: the 2D place, one either side, then on while the 3D error falls (places moved: a sleeper, or "
            "half a spacing for a rail dip). The kinds are ranked by their "
            "error with the magnitude alone (the same nuisance for every kind). Error: "
            "<code>tz3d compare --model 3d</code>'s total.</p>"
            "<table><tr><th>effect</th><th>2D fit</th><th>3D refit</th><th>nuisance refitted in 3D</th>"
            "<th>3D error without</th><th>places screened in 3D (moved: error)</th>"
            "<th>with (magnitude alone)</th><th>with (and nuisance)</th>"
            f"<th>3D runs</th><th>time</th></tr>{rows}</table>")


def tie_sentence(tie: dict) -> str:
    """The report's line on the first effect's near tie (Diagnosis.tie_check)."""
    gap = tie["evidence_first_round"][0] - tie["evidence_first_round"][1]
    kept = tie["tie"] if tie["kept"] == "tie" else tie["first"]
    return (f"<p><i>Near tie checked:</i> the first round put {html.escape(tie['tie'])} within {gap:.2f} evidence "
            f"units of {html.escape(tie['first'])}. Selected again from it, the chain "
            f"{html.escape(' + '.join(tie['chains'][1]))} reached evidence {tie['chain_evidence'][1]:.2f}, against "
            f"{tie['chain_evidence'][0]:.2f} for {html.escape(' + '.join(tie['chains'][0]))}; {html.escape(kept)} is "
            "kept.</p>")


def describe_measurement(m: dict) -> str:
    """A candidate measurement of decide.py in words."""
    if m["quantity"] == "receptance":
        return f"a hammer test over sleeper {m['sleeper']} (point receptance, unloaded track)"
    return f"{m['quantity'].replace('_', ' ')} at sleeper {m['sleeper']} under the passing train"


def undecided_sentence(u: dict) -> str:
    """What the data cannot decide between (Diagnosis.undecided, one undecided pair), and what
    would decide, in plain words."""
    text = (f"{u['effect']} ({u['location']}) and {u['alternative']} ({u['alternative_location']}) cannot be told "
            f"apart from these data: their predictions differ by {u['separation']:.2f} evidence units on the "
            f"bundle's channels, under the {min_evidence:g} that significance asks, so the evidence gap between "
            f"them ({u['evidence_gap']:+.2f}) is no more than model-form error.")
    ms = [m for m in u["measurements"] if m["separation"] >= min_evidence]
    if ms:
        text += " What would decide: " + "; ".join(
            f"{describe_measurement(m)} ({m['separation']:.1f} units)" for m in ms) + "."
    else:
        text += " No single added sensor of the bundle's kinds would decide either (best " \
                f"{max((m['separation'] for m in u['measurements']), default=0.0):.2f} units)."
    return text


def at_bounds_sentence(diag) -> str:
    """The warning that the site does not match the data (Diagnosis.at_bounds), or nothing."""
    at = diag.at_bounds
    if not at:
        return ""
    names = ", ".join(f"{html.escape(k)} ({'lowest' if b == 'lower' else 'highest'})" for k, b in at.items())
    lo, hi = NUISANCE_BOUNDS
    slab = [k for k in at if k.startswith("slab.")]
    near = (" Where they are the slab's, a fit next to the transition (the first sleepers, a dip over the slab) "
            "may shave that mismatch rather than show an effect." if slab else "")
    return (f"<p><b>The site does not match these data.</b> {len(at)} of the baseline's nuisance factors sit at "
            f"the bound of what an uncertain nominal value may be (x {lo:g}-{hi:g}): {names}. The model-form error "
            f"that remains is what every effect competes with, so small effects may hide in it and a global kind "
            f"may shave it.{near} Check the site file's values for these parameters. A calibration on these data "
            "(<code>tz3d calibrate</code>, <code>--only slab</code> for the slab's) lowers the baseline error but "
            "leaves the mismatch's form: on data of the 3D model it made a no-effect bundle's false positive "
            "stronger (docs/diagnosis.md). A factor of the ballasted track at its bound can also be a missing "
            "effect's doing (under-sleeper pads, in series with the ballast, pull its stiffness down).</p>")


def write_diagnosis(diag, bundle, out: Path, site_name: str = "", d3=None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "diagnosis.json", diag.to_json() if d3 is None else d3.to_json())
    rows = "".join(ranking_row(k, f) for k, f in enumerate(diag.fits))
    spread = ", ".join(f"{k} {v:g}" for k, v in SPREAD_EVIDENCE.items()) + f"; any other kind {spread_threshold(''):g}"
    sig = diag.selected
    alts = [f for f in diag.significant if f.alternative_to is not None]
    if sig:
        words = "".join(explanation(f, diag) for f in sig)
        undecided = {(u["effect"], u["alternative"]) for u in diag.undecided if u["undecided"]}
        words += "".join(
            f"<p><i>Alternative:</i> {html.escape(f.kind)} ({html.escape(describe_parameters(f.kind, f.parameters))}) "
            f"explains the same channels as {html.escape(f.alternative_to)} almost as well (error {f.error:.2f}); "
            "the data favour the latter.</p>"
            for f in alts if (f.alternative_to, f.kind) not in undecided)
        words += "".join(f"<p><i>Undecided:</i> {html.escape(undecided_sentence(u))}</p>"
                         for u in diag.undecided if u["undecided"])
        if diag.tie_check is not None:
            words += tie_sentence(diag.tie_check)
    else:
        words = ("<p><b>No effect is significant.</b> After the uncertain nominal parameters were fitted, no "
                 "effect of the catalogue removes enough misfit above the noise to be told apart from it: "
                 f"the baseline model explains the data to {diag.baseline.error:.2f} times its noise.</p>")
    words += "".join(
        f"<p><i>Below significance, worth a look:</i> {html.escape(f.kind)} "
        f"({html.escape(describe_parameters(f.kind, f.parameters))}) removes {f.best_share[1]:.0%} of "
        f"{html.escape(f.best_share[0])}'s misfit above its discrepancy level, but its evidence ({f.evidence:.2f}) "
        "is below significance: the data hold it in too few channels to claim it. A sensor at the neighbouring "
        "sleepers, or a second pass-by, would decide.</p>" for f in diag.hints)

    words += at_bounds_sentence(diag)
    nuis = "".join(f"<tr><td>{html.escape(k)}</td><td>{v:.3f}</td></tr>" for k, v in diag.baseline.nuisance.items())
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>diagnosis</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 6px;font-size:13px}}</style></head><body>
<h1>Which physical effect is missing? ({html.escape(str(bundle.site.get('name')))})</h1>
<p>{provenance({"model": "2d", "site_name": site_name, "bundle": str(bundle.path)})}</p>
<p>Baseline error {diag.baseline.error:.2f} times the noise ({diag.n_channels} channels fitted; settlement
channels are scored by <code>tz3d compare</code>, not fitted). Diagnosis time {diag.wall_time_s:.0f} s.</p>
<h2>Verdict</h2>{words}
{section_3d(d3)}
<h2>Unexplained</h2>{unexplained_section(diag)}
<h2>Ranking</h2><p>Evidence: the misfit an effect removes in each channel (over the whole record, or in
the time window or the frequency band of a time history where it gains most, less what it loses in the
others), in units of the discrepancy level there (the misfit no explanation removes), summed; significant
from {min_evidence:g} when it also removes half of one channel's misfit above its discrepancy level, or,
spread over many channels, from what its kind reaches on no-effect data ({spread}).</p>
<table><tr><th>#</th><th>effect</th><th>fitted</th><th>95 % intervals</th><th>error [x noise]</th>
<th>evidence</th><th>significant</th><th>explains</th><th>model runs</th></tr>{rows}</table>
<h2>Nuisance factors of the baseline fit</h2><table><tr><th>parameter</th><th>factor</th></tr>{nuis}</table>
</body></html>"""
    atomic_write_bytes(out / "report.html", page.encode())
