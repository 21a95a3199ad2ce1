"""HTML report of a comparison (model over data with the spread band, residual under it) and
the error history over model revisions."""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from tz3d._version import __version__
from tz3d.params.channels import channel_kind
from tz3d.reports.plots import pyplot, readable_log_axes, save_figure, words
from tz3d.results import atomic_write_bytes, atomic_write_json

UNIT_SCALE = {"sleeper_displacement": (1e3, "mm"), "rail_displacement": (1e3, "mm"),
              "rail_bending_moment": (1e-3, "kN m"), "sleeper_ballast_force": (1e-3, "kN"),
              "wheel_rail_force": (1e-3, "kN"), "sleeper_acceleration": (1.0, "m/s^2")}


def channel_figure(c, path: Path) -> Path:
    fig, (ax, axr) = pyplot().subplots(2, 1, figsize=(7, 4.2), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    kind = channel_kind(c.kind)
    if kind.spectral:
        ax.loglog(c.x, c.data, ".", ms=3, label="data")
        ax.loglog(c.x, c.model, "-", label="model")
        axr.semilogx(c.x, np.log10(c.model) - np.log10(c.data), "-")
        ax.set_ylabel("Receptance magnitude [m/N]")
        axr.set_ylabel("model - data\n[decades]")
        axr.set_xlabel(kind.x_label)
        readable_log_axes(ax)
        readable_log_axes(axr, y=False)
    else:
        scale, unit = UNIT_SCALE.get(c.quantity or "", (1e3, "mm"))
        if c.low is not None:
            ax.fill_between(c.x, c.low * scale, c.high * scale, color="0.85", label="spread")
        ax.plot(c.x, c.data * scale, ".", ms=2, label="data")
        ax.plot(c.x, c.model * scale, "-", label="model")
        axr.plot(c.x, (c.model - c.data) * scale, "-")
        ax.set_ylabel(f"{words(c.quantity or 'settlement')} [{unit}]")
        axr.set_ylabel(f"model - data\n[{unit}]")
        axr.set_xlabel(kind.x_label)
    ax.set_title(f"{c.id}: {c.metric_name} {c.metric:.3g}, {c.normalised:.2f} x noise")
    ax.legend(fontsize=7)
    for a in (ax, axr):
        a.grid(alpha=0.3)
    return save_figure(fig, path)


def provenance(meta: dict) -> str:
    """Which model, site, bundle, tz3d version and date a report is about (one HTML line)."""
    import time

    parts = [f"model {meta.get('model', '2d')}", f"site {meta.get('site_name', '')} (digest {meta.get('site_digest', '')})",
             f"bundle {meta.get('bundle', '')}", f"tz3d {__version__}", time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())]
    return html.escape("; ".join(parts))


def channel_row(d: dict) -> str:
    peak = "" if d["peak_error"] is None else f"{d['peak_error'] * 100:+.0f} %"
    shift = "" if d["shift_s"] is None else f"{d['shift_s']:.3f} s"
    cells = [html.escape(d["id"]), d["kind"], str(d["sleeper"] or ""), f"{d['normalised']:.2f}",
             f"{d['share'] * 100:.0f} %", f"{d['metric_name']} {d['metric']:.3g}", peak, shift,
             html.escape(d["character"])]
    return "<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>"


def write_comparison(cmp, bd: dict, out: Path, title: str, meta: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    figs = {c.id: channel_figure(c, out / f"{c.id}.png").name for c in cmp.channels}
    if bd["location"]:
        fig, ax = pyplot().subplots(figsize=(6, 3))
        ax.bar([d["sleeper"] for d in bd["location"]], [d["normalised"] for d in bd["location"]])
        ax.set_xticks(sorted({d["sleeper"] for d in bd["location"]}))  # whole sleepers, no fractions
        ax.set_xlabel("Sleeper (1 = next to the transition)")
        ax.set_ylabel("Error [x noise]")
        ax.grid(alpha=0.3)
        save_figure(fig, out / "error_by_sleeper.png")
    data = {**meta, "total_error": cmp.total, "channels": [c.to_json() for c in cmp.channels], "breakdown": bd}
    atomic_write_json(out / "comparison.json", data)
    rows = "".join(channel_row(d) for d in bd["channels"])
    bands = "".join(f"<tr><td>{html.escape(b['id'])}</td><td>{b['band_hz'][0]}-{b['band_hz'][1]} Hz</td>"
                    f"<td>{b['log10_rms']:.3f}</td><td>{b['bias_decades']:+.3f}</td></tr>" for b in bd["bands"])
    worst = sorted(bd["windows"], key=lambda w: -w["normalised"])[:12]
    wins = "".join(f"<tr><td>{html.escape(w['id'])}</td><td>{w['wheel']}</td><td>{w['t_s'][0]:.2f}-{w['t_s'][1]:.2f} s</td>"
                   f"<td>{w['normalised']:.2f}</td></tr>" for w in worst)
    imgs = "".join(f"<figure><img src='{figs[c.id]}' width='600'></figure>" for c in cmp.channels)
    loc = "<img src='error_by_sleeper.png'>" if bd["location"] else ""
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 6px;font-size:13px}}figure{{display:inline-block;margin:4px}}</style></head><body>
<h1>{html.escape(title)}</h1>
<p>{provenance(meta)}</p>
<p>Total error <b>{cmp.total:.2f}</b> (RMS over channels of the error in units of each channel's noise;
1 means the model explains the data down to its noise).</p>
<h2>Where it fails: channels, worst first</h2>
<table><tr><th>channel</th><th>kind</th><th>sleeper</th><th>error [x noise]</th><th>share of total</th>
<th>metric</th><th>peak error</th><th>time shift</th><th>residual character</th></tr>{rows}</table>
<h2>By location</h2>{loc}
<h2>By frequency band (receptances)</h2>
<table><tr><th>channel</th><th>band</th><th>log10 RMS</th><th>bias (data - model) [decades]</th></tr>{bands}</table>
<h2>By time window around each wheel passage (worst 12)</h2>
<table><tr><th>channel</th><th>wheel</th><th>window (data clock)</th><th>error [x noise]</th></tr>{wins}</table>
<h2>Model over data</h2>{imgs}</body></html>"""
    atomic_write_bytes(out / "report.html", page.encode())


def append_history(history_dir: Path, entry: dict) -> Path:
    """Add a comparison to history.json; a re-run of the same revision against the same bundle
    (and model) replaces its earlier entry in place."""
    path = history_dir / "history.json"
    items = json.loads(path.read_text()) if path.exists() else []
    same = [k for k, i in enumerate(items) if (i.get("revision"), i.get("bundle_digest"), i.get("model"))
            == (entry["revision"], entry.get("bundle_digest"), entry.get("model"))]
    if same:
        items[same[0]] = entry
    else:
        items.append(entry)
    return atomic_write_json(path, items)


def plot_history(history_dir: Path, out: Path) -> Path:
    items = json.loads((history_dir / "history.json").read_text())
    fig, ax = pyplot().subplots(figsize=(8, 4))
    x = np.arange(len(items))
    ax.plot(x, [i["total_error"] for i in items], "k-o", lw=2, label="total")
    ids = sorted({k for i in items for k in i["channels"]})
    for cid in ids:
        ax.plot(x, [i["channels"].get(cid, np.nan) for i in items], "-", lw=0.8, alpha=0.7, label=cid)
    ax.set_xticks(x, [i["revision"] for i in items], rotation=20, ha="right", fontsize=7)
    ax.set_ylabel("error [x noise]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=3)
    ax.set_title("error over model revisions")
    return save_figure(fig, out)
