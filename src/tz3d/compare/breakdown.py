"""Where a model fails: the error split by channel, location, frequency band and time window
around each wheel passage, with the residual's character."""

from __future__ import annotations

import numpy as np

from tz3d.compare.metrics import Comparison
from tz3d.params import Site
from tz3d.params.channels import channel_kind
from tz3d.simulate import passby_span
from tz3d.vehicle import build_vehicle

BANDS_HZ = ((20, 50), (50, 100), (100, 200), (200, 500), (500, 2000))
MIN_BAND_POINTS = 3


def wheel_passage_times(site: Site, x: float) -> np.ndarray:
    """Model times at which each wheel is above position x."""
    v = build_vehicle(site)
    x0 = passby_span(site)[0]
    return (x0 + v.offsets - x) / site.vehicle.speed_m_per_s


def describe_character(ch) -> str:
    c = ch.character
    parts = []
    if c.get("offset_share", 0) > 0.3:
        parts.append(f"offset {c['offset'] * 100:+.0f} % of range")
    if c.get("scale_share", 0) > 0.3:
        parts.append(f"scale {c['scale'] * 100:+.0f} %")
    if c.get("shift_share", 0) > 0.3:
        parts.append(f"time shift {c['shift_s'] * 1e3:+.1f} ms")
    if c.get("periodic_share", 0) > 0.3:
        parts.append(f"periodic at {c['periodic_hz']:.1f} Hz")
    return ", ".join(parts) or "broadband"


def breakdown(cmp: Comparison, site: Site, lay) -> dict:
    total_j = sum(c.normalised**2 for c in cmp.channels) or 1.0
    channels = sorted(({"id": c.id, "kind": c.kind, "quantity": c.quantity, "sleeper": c.sleeper,
                        "normalised": c.normalised, "share": c.normalised**2 / total_j,
                        "metric": c.metric, "metric_name": c.metric_name, "peak_error": c.peak_error,
                        "shift_s": c.shift_s, "character": describe_character(c)} for c in cmp.channels),
                      key=lambda d: -d["share"])
    by_sleeper: dict[int, list[float]] = {}
    for c in cmp.channels:
        if c.sleeper is not None and not channel_kind(c.kind).spectral:
            by_sleeper.setdefault(c.sleeper, []).append(c.normalised**2)
    location = [{"sleeper": s, "normalised": float(np.sqrt(np.mean(v)))} for s, v in sorted(by_sleeper.items())]
    bands = []
    for c in cmp.channels:
        if not channel_kind(c.kind).spectral:
            continue
        e = np.log10(c.data) - np.log10(c.model)
        for lo, hi in BANDS_HZ:
            m = (c.x >= lo) & (c.x < hi)
            if np.count_nonzero(m) >= MIN_BAND_POINTS:  # a band of one or two points says nothing
                bands.append({"id": c.id, "band_hz": [lo, hi], "log10_rms": float(np.sqrt(np.mean(e[m] ** 2))),
                              "bias_decades": float(np.mean(e[m]))})
    windows = []
    for c in cmp.channels:
        if not channel_kind(c.kind).time_aligned or c.sleeper is None:
            continue
        times = wheel_passage_times(site, lay.sleeper_position(c.sleeper)) - c.shift_s
        edges = np.concatenate([[times[0] + 0.5 * (times[0] - times[1])], 0.5 * (times[1:] + times[:-1]),
                                [times[-1] + 0.5 * (times[-1] - times[-2])]])
        res = c.model - c.data
        for n in range(times.size):
            lo, hi = sorted((edges[n], edges[n + 1]))
            m = (c.x >= lo) & (c.x <= hi)
            if m.any():
                windows.append({"id": c.id, "wheel": n + 1, "t_s": [float(lo), float(hi)],
                                "normalised": float(np.sqrt(np.mean(res[m] ** 2)) / c.noise)})
    return {"total": cmp.total, "channels": channels, "location": location, "bands": bands, "windows": windows}
