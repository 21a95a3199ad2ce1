"""Evidence for an effect when no model explains the data down to its noise.

Field data differ from any model in form (discretisation, damping, boundaries, parameters
nobody fits), so after the best fit every channel keeps a misfit of its own: its
**discrepancy level** D_c (mean squared residual in noise variances, at least 1), the lowest
misfit that the baseline or any fitted candidate reaches in the channel: what stays
unexplained by every explanation tried is taken as model-form discrepancy (or physics outside
the catalogue, reported by :func:`unexplained`). An effect is judged by the misfit it removes
in each channel in units of that level, each channel counted as one observation:

    E = sum_c e_c  +  (prior_baseline - prior_effect)  -  PENALTY_PER_PARAMETER * n_parameters
    e_c = (J_c,baseline - J_c,effect) / D_c                          (the whole record), or
    e_c = max_w g_c,w + sum_(v != w) min(0, g_c,v)    (its best time window), or
    e_c = max_b g_c,b + sum_(a != b) min(0, g_c,a)    (its best frequency band; a periodic
                                                      kind only), the largest,

with g_c,w = (J_c,w,baseline - J_c,w,effect) / D_c,w the gain in time window w of a time
history (EVIDENCE_WINDOWS equal windows, each with its own level, found like D_c), and g_c,b
the same in frequency band b of its residual (EVIDENCE_BANDS equal bands of the residual's
spectrum up to the Nyquist frequency, by Parseval). A channel that no catalogue effect
improves (D_c ~ J_c,baseline) adds almost nothing, so it cannot dilute the evidence of the
channels an effect does explain.

Why a window: a local defect (a void next to a sensor) changes a time history only while the
wheels are near it. Counted over the whole record its gain is weighed against the model-form
misfit of the whole record, most of it far from the defect: the second void of voids-5+12
took one window of disp-s11 from 6.1 to 1.7 noise variances, 0.5 in units of the whole
channel's level (docs/diagnosis.md). The channel is still one observation (its best window,
charged with what the fit loses in its other windows), so an effect that shaves a little off
the form error everywhere is counted once, not once per window; the look-elsewhere of
choosing the best of eight windows is in the no-effect bundles that calibrate the threshold.

Why a band (2026-12-23): a periodic defect (a polygonal wheel) is local in frequency as a void
is local in time. A 0.13 mm polygon of order 18 leaves 0.06-0.17 noise variances in each time
history, spread over the record, but nearly all of it within 31 Hz of its 104 Hz, where the
model-form error (quasi-static, below 20 Hz) is small. Only a kind whose signature is periodic
(EffectKind.periodic) is given its bands (diagnose.judge passes the cells): counted by bands
too, a void took worn rail pads' place in the plug-in example.

Uncertainty: the Gauss-Newton covariance of a fit, each channel counted as one observation at
its discrepancy level (a model-form residual is smooth, far from white).
"""

from __future__ import annotations

import math

import numpy as np

from tz3d.params.channels import channel_kind
from tz3d.params.contract import LEVELS, PROPERTIES, kinds

NOISE_FLOOR = 1.0  # J per channel of a model exact to the noise
PENALTY_PER_PARAMETER = 0.25  # evidence charged per fitted effect parameter
EVIDENCE_WINDOWS = 8  # equal time windows per time history
EVIDENCE_BANDS = 16  # equal frequency bands per time history (31 Hz at 1 kHz sampling)
BAND_TAG = "f"  # a band cell is "id|f<b>", a time window "id|<w>"
Z95 = 1.96


def discrepancy_levels(baseline_per_channel: dict[str, float], fits, attr: str = "per_channel") -> dict[str, float]:
    """D: the lowest misfit of each channel (or cell, ``attr="per_cell"``) over the baseline and
    every finite fit (>= 1)."""
    out = {}
    for c, j0 in baseline_per_channel.items():
        js = [getattr(f, attr)[c] for f in fits if np.isfinite(f.J) and c in getattr(f, attr)]
        out[c] = max(NOISE_FLOOR, min([j0, *js]))
    return out


def cell_misfits(channels, r: np.ndarray, size, windows: int = EVIDENCE_WINDOWS,
                 bands: int = EVIDENCE_BANDS) -> dict[str, float]:
    """Misfit per time window and per frequency band of a data residual ``r`` (entries of
    ``channels`` in order, ``size(c)`` each, normalised so that a channel's entries sum to its
    J): each time history gives ``windows`` cells "id|w" and ``bands`` cells "id|f<b>", so that
    the channel's J is the mean of its windows' cells and the mean of its bands'. Receptances
    have none (they count by the whole channel)."""
    out, k = {}, 0
    for c in channels:
        n = size(c)
        rc = r[k:k + n]
        k += n
        if channel_kind(c.kind).time_aligned and n >= windows:
            for w, part in enumerate(np.array_split(rc * rc, windows)):
                out[f"{c.id}|{w}"] = float(np.sum(part)) * windows
        if channel_kind(c.kind).time_aligned and n >= 4 * bands:
            for b, part in enumerate(np.array_split(band_energy(rc), bands)):
                out[f"{c.id}|{BAND_TAG}{b}"] = float(np.sum(part)) * bands
    return out


def is_band(cell: str) -> bool:
    """Whether a cell key ("id|f<b>" or "id|<w>") is a frequency band's."""
    return cell.partition("|")[2].startswith(BAND_TAG)


def band_energy(x: np.ndarray) -> np.ndarray:
    """The energy of ``x`` per bin of its one-sided spectrum, summing to sum(x^2) (Parseval)."""
    X = np.fft.rfft(x)
    e = np.abs(X) ** 2 / x.size
    e[1:(x.size + 1) // 2] *= 2  # each bin but DC (and Nyquist, for even n) stands for two
    return e


def cell_levels(baseline, fits) -> dict[str, float] | None:
    """The time windows' discrepancy levels, or None when the baseline or a finite fit has no
    window misfits (a record made before windows existed: the evidence is then per channel)."""
    finite = [f for f in fits if np.isfinite(f.J)]
    if not baseline.per_cell or not all(f.per_cell for f in finite):
        return None
    windows = {k: v for k, v in baseline.per_cell.items() if "|" in k}  # records of 2026-12-17 also hold receptances
    return discrepancy_levels(windows, finite, "per_cell")


def channel_gains(baseline_per_channel: dict[str, float], per_channel: dict[str, float],
                  levels: dict[str, float]) -> dict[str, float]:
    """Misfit removed in each channel, in units of its discrepancy level."""
    return {c: (j0 - per_channel.get(c, j0)) / levels[c] for c, j0 in baseline_per_channel.items()}


def channel_evidence(baseline, fit, levels: dict[str, float], windows: dict[str, float] | None = None
                     ) -> dict[str, float]:
    """e_c of the module docstring for every channel: the gain over the whole record or, for a
    time history with cell levels ``windows``, in its best time window or its best frequency
    band less its losses in the others, whichever is largest."""
    out = channel_gains(baseline.per_channel, fit.per_channel, levels)
    if windows is None:
        return out
    by_split: dict[tuple[str, bool], list[float]] = {}  # (channel, band?) -> gains of its cells
    for k, level in windows.items():
        c = k.partition("|")[0]
        gain = (baseline.per_cell[k] - fit.per_cell.get(k, baseline.per_cell[k])) / level
        by_split.setdefault((c, is_band(k)), []).append(gain)
    for (c, _band), g in by_split.items():
        best = max(g)
        out[c] = max(out[c], best + sum(min(0.0, x) for x in g) - min(0.0, best))
    return out


def evidence(baseline, fit, levels: dict[str, float], windows: dict[str, float] | None = None) -> float:
    """E of the module docstring (baseline and fit are diagnose.Fit)."""
    if not np.isfinite(fit.J):
        return -math.inf
    prior_gain = (baseline.J - baseline.J_data) - (fit.J - fit.J_data)
    return float(sum(channel_evidence(baseline, fit, levels, windows).values()) + prior_gain
                 - PENALTY_PER_PARAMETER * fit.n_parameters)


def gauss_newton_covariance(jac: np.ndarray, r: np.ndarray, channel_rows: list[np.ndarray]) -> np.ndarray:
    """Covariance of the fitted vector from the least-squares Jacobian ``jac`` at the residual
    ``r`` (the channels' data rows, then the prior rows, left as they are).

    Each channel counts as one observation at its discrepancy level D (its rows divided by
    sqrt(D)): a model-form residual is smooth, so its samples are not independent, and
    treating the 2 000 samples of a time history as independent noise gave intervals that
    missed the truth by 4-6 of their half-widths on independent-form data (docs/diagnosis.md).
    A direction the data do not see (a curvature below 1e-12 of the largest: a void whose sleeper
    hangs free at every gap near the fit, a Jacobian column of zeros) gets an infinite variance
    in every parameter it involves, not the zero a pseudo-inverse gives it: such a parameter's
    interval then spans its bounds and it is reported as not pinned.
    """
    Jw = np.array(jac, dtype=float, copy=True)
    for rows in channel_rows:
        rc = r[rows]
        Jw[rows] /= math.sqrt(max(NOISE_FLOOR, float(rc @ rc)))
    lam, V = np.linalg.eigh(Jw.T @ Jw)
    seen = lam > 1e-12 * max(float(lam.max(initial=0.0)), 1e-300)
    cov = (V[:, seen] / lam[seen]) @ V[:, seen].T
    unseen = np.any(np.abs(V[:, ~seen]) > 1e-6, axis=1)  # parameters with a share in an unseen direction
    cov[unseen, :] = cov[:, unseen] = 0.0
    cov[unseen, unseen] = np.inf
    return cov


UNPINNED_SHARE = 0.9  # an interval covering this share of its fitting bounds says the data cannot pin it down


def parameter_intervals(build, theta: np.ndarray, sigma: np.ndarray, lower: np.ndarray,
                        upper: np.ndarray) -> tuple[dict, dict]:
    """95 % intervals of an effect's keys from the fitting-space theta +- 1.96 sigma (clipped
    to the bounds), and per key whether the data pin it down (False when the interval covers
    UNPINNED_SHARE of its fitting parameter's bounds)."""
    base = build(theta).parameters
    intervals: dict[str, list] = {}
    pinned: dict[str, bool] = {}
    for i in range(theta.size):
        lo_th, hi_th = theta.copy(), theta.copy()
        lo_th[i] = max(lower[i], theta[i] - Z95 * sigma[i])
        hi_th[i] = min(upper[i], theta[i] + Z95 * sigma[i])
        a, b = build(lo_th).parameters, build(hi_th).parameters
        covered = (hi_th[i] - lo_th[i]) / (upper[i] - lower[i]) if np.isfinite(upper[i] - lower[i]) else 0.0
        spans_bounds = bool(covered >= UNPINNED_SHARE)
        for key, v in base.items():
            if isinstance(v, (tuple, list)):
                if not all(isinstance(e, float) for e in v) or list(a[key]) == list(v) == list(b[key]):
                    continue
                lo = [min(p, q) for p, q in zip(a[key], b[key], strict=True)]
                hi = [max(p, q) for p, q in zip(a[key], b[key], strict=True)]
                intervals[key] = [float(lo[0]), float(hi[0])] if len(lo) == 1 else [lo, hi]
            elif isinstance(v, float) and (a[key] != v or b[key] != v):
                intervals[key] = [float(min(a[key], b[key])), float(max(a[key], b[key]))]
            else:
                continue
            pinned[key] = not spans_bounds
    return intervals, pinned


# --- what stays unexplained --------------------------------------------------------------

UNEXPLAINED_LEVEL = 3.0  # a channel is reported when its misfit stays above this (noise variances)

RECEPTANCE_HINTS = (  # (band upper edge Hz, ballasted side, slab side)
    (50.0, "the track-subgrade resonance: layered or frequency-dependent soil stiffness and wave radiation "
           "that one subgrade spring-damper per sleeper cannot hold",
     "the slab on its foundation: base-slab bending and the slab's support (voids or a stiff layer under "
     "the slab, foundation stiffness that varies along the slab)"),
    (200.0, "the sleeper-on-ballast resonance: ballast mass and stiffness distribution under the sleeper",
     "top-block and block-pad dynamics: block-pad stiffness, block length and joints"),
    (math.inf, "the rail-on-pad resonance: frequency-dependent pad stiffness, rail cross-section dynamics",
     "the rail-on-pad resonance on the slab: frequency-dependent pad stiffness"),
)


DISPLAY_UNITS = {"sleeper_displacement": (1e3, "mm"), "rail_displacement": (1e3, "mm"),
                 "rail_bending_moment": (1e-3, "kN m"), "sleeper_ballast_force": (1e-3, "kN"),
                 "wheel_rail_force": (1e-3, "kN"), "sleeper_acceleration": (1.0, "m/s^2")}


def receptance_hint(f_lo: float, f_hi: float, slab_side: bool) -> str:
    centre = math.sqrt(f_lo * f_hi)
    for edge, ballasted, slab in RECEPTANCE_HINTS:
        if centre < edge:
            return slab if slab_side else ballasted
    return ""


def worst_band(x: np.ndarray, r: np.ndarray) -> tuple[int, int]:
    """The contiguous run of samples around the largest |r| (smoothed) where it stays above
    half its peak."""
    from scipy.ndimage import median_filter

    a = median_filter(np.abs(r), size=max(3, r.size // 16) | 1, mode="nearest")  # outliers are no band
    i = int(np.argmax(a))
    lo = i
    while lo > 0 and a[lo - 1] >= 0.5 * a[i]:
        lo -= 1
    hi = i
    while hi < a.size - 1 and a[hi + 1] >= 0.5 * a[i]:
        hi += 1
    return lo, hi


def receptance_unexplained(ch, sleeper_of_excitation: dict[str, int]) -> dict:
    """Where a receptance's residual is: its worst band, its size and direction, the physics."""
    e = np.log10(ch.data) - np.log10(ch.model)  # measured minus model (Eq. 17)
    lo, hi = worst_band(ch.x, e)
    band = e[lo:hi + 1]
    f_lo, f_hi = float(ch.x[lo]), float(ch.x[hi])
    slab = sleeper_of_excitation.get(ch.id, 1) < 0
    return {"where": f"{f_lo:.0f}-{f_hi:.0f} Hz", "band_hz": [f_lo, f_hi],
            "size": f"{float(np.max(np.abs(band))):.2f} decades",
            "direction": "model too stiff" if float(np.mean(band)) > 0 else "model too soft",
            "physics": receptance_hint(f_lo, f_hi, slab)}


def time_history_unexplained(ch, sleeper_of_excitation: dict[str, int]) -> dict:
    """Where a pass-by record's residual is: its worst window, its size, its character."""
    r = ch.model - ch.data
    lo, hi = worst_band(ch.x, r)
    char = ch.character
    shares = {k: char.get(f"{k}_share", 0.0) for k in ("offset", "scale", "shift", "periodic")}
    main = max(shares, key=shares.get)
    physics = {
        "offset": "a sensor zero or a static preload beyond the allowed offset",
        "scale": "load or sensor calibration (axle load, transducer gain) or a stiffness the "
                 "nuisance factors cannot reach",
        "shift": "train speed or sensor position",
        "periodic": f"periodic excitation at {char.get('periodic_hz', float('nan')):.0f} Hz outside the "
                    "catalogue (wheel or rail roughness harmonics, sleeper passing)",
    }[main] if shares[main] > 0.3 else "a local condition near this sensor that no catalogue effect reproduces"
    scale, unit = DISPLAY_UNITS.get(ch.quantity, (1.0, ""))
    rms = float(np.sqrt(np.mean(r[lo:hi + 1] ** 2))) * scale
    return {"where": f"t {ch.x[lo]:.2f}-{ch.x[hi]:.2f} s", "window_s": [float(ch.x[lo]), float(ch.x[hi])],
            "size": f"RMS {rms:.3g} {unit} in the window", "character": main if shares[main] > 0.3 else "mixed",
            "physics": physics}


#: where an unexplained channel's residual lies, per channel kind (settlement curves are not fitted)
UNEXPLAINED_WHERE = {"receptance": receptance_unexplained, "time_history": time_history_unexplained}


def unexplained(comparison, per_channel: dict[str, float], sleeper_of_excitation: dict[str, int]) -> list[dict]:
    """The channels whose misfit stays above UNEXPLAINED_LEVEL after the best explanation, each
    with where (frequency band or time window), how much, and the physics outside the
    catalogue that could lie behind it. ``comparison`` is the best model's Comparison."""
    out = []
    for ch in comparison.channels:
        J = per_channel.get(ch.id)
        if J is None or J < UNEXPLAINED_LEVEL or ch.x is None:
            continue
        where = UNEXPLAINED_WHERE.get(ch.kind)
        if where is None:
            continue
        entry = {"channel": ch.id, "misfit": float(J), **where(ch, sleeper_of_excitation)}
        entry["text"] = f"{ch.id} {entry['where']}, {entry['size']}"
        entry["text"] += f" ({entry['direction']}): " if "direction" in entry else ": "
        entry["text"] += entry["physics"]
        entry["level"] = channel_level(ch, entry, per_channel, comparison, sleeper_of_excitation)
        entry["text"] += f"; it points at {LEVELS[entry['level']]}"
        out.append(entry)
    return sorted(out, key=lambda e: -e["misfit"])


# --- where in the structure -----------------------------------------------------------------
# Frozen on 2026-12-20 before any bundle was diagnosed with it (docs/diagnosis.md).

ABOVE_SLEEPER_QUANTITIES = ("rail_bending_moment", "rail_displacement", "wheel_rail_force")
AT_SLEEPER_QUANTITIES = ("sleeper_displacement", "sleeper_acceleration", "sleeper_ballast_force")
ABOVE_RATIO = 2.0  # a rail quantity's misfit this many times the sleeper's at the same sensor: above the sleeper
PAD_BAND_HZ = 150.0  # a receptance band centred above this: the rail-on-pad resonance
MEASUREMENT_CHARACTERS = {"offset": "measurement", "shift": "measurement", "scale": "measurement",
                          "periodic": "vehicle"}


def channel_level(ch, entry: dict, per_channel: dict[str, float], comparison,
                  sleeper_of_excitation: dict[str, int]) -> str:
    """The structural level (contract.LEVELS) an unexplained channel's residual points at.

    Receptances: the slab side -> slab; a band centred above PAD_BAND_HZ -> rail_sleeper;
    lower -> under_sleeper. Time histories: a residual that is mostly an offset, scale or
    shift -> measurement, mostly periodic -> vehicle; a slab sensor -> slab; otherwise the
    quantities at the same sensor decide: a rail quantity (moment, rail displacement) whose
    misfit is ABOVE_RATIO times the sleeper's there (or whose sensor has no sleeper channel)
    -> rail_sleeper, else under_sleeper.
    """
    if channel_kind(ch.kind).spectral:
        if sleeper_of_excitation.get(ch.id, 1) < 0:
            return "slab"
        f_lo, f_hi = entry["band_hz"]
        return "rail_sleeper" if math.sqrt(f_lo * f_hi) > PAD_BAND_HZ else "under_sleeper"
    if entry.get("character") in MEASUREMENT_CHARACTERS:
        return MEASUREMENT_CHARACTERS[entry["character"]]
    if ch.sleeper is not None and ch.sleeper < 0:
        return "slab"
    if ch.quantity in ABOVE_SLEEPER_QUANTITIES:
        peers = [per_channel.get(c.id, 0.0) for c in comparison.channels
                 if channel_kind(c.kind).time_aligned and c.quantity in AT_SLEEPER_QUANTITIES and c.sleeper == ch.sleeper]
        own = per_channel.get(ch.id, 0.0)
        return "rail_sleeper" if not peers or own >= ABOVE_RATIO * max(peers) else "under_sleeper"
    return "under_sleeper"


def structure_levels(entries: list[dict], screened: set[str] | None = None) -> list[dict]:
    """The unexplained channels grouped by the level they point at, each with the catalogue kinds
    that act there and the properties (docs/effects.md, "What a kind may change") a kind of the
    user's own could change; the level with the largest summed misfit first. ``screened``: the
    kinds the diagnosis fitted (the others acting there are marked "not screened")."""
    by_level: dict[str, list[dict]] = {}
    for e in entries:
        by_level.setdefault(e["level"], []).append(e)
    out = []
    for level, group in by_level.items():
        acting = [k.name for k in kinds().values() if k.level == level]
        named = [n if screened is None or n in screened else f"{n} (not screened)" for n in acting]
        props = [f"{p.model} {p.table}.{p.name}" for p in PROPERTIES if p.level == level]
        channels = [e["channel"] for e in group]
        text = (f"{LEVELS[level]}: {', '.join(channels)} (misfit {sum(e['misfit'] for e in group):.1f}); "
                f"kinds acting there: {', '.join(named) or 'none'}"
                + (f"; a kind of your own could change {', '.join(props)}" if props else ""))
        out.append({"level": level, "meaning": LEVELS[level], "channels": channels,
                    "misfit": float(sum(e["misfit"] for e in group)), "kinds": acting, "properties": props,
                    "text": text})
    return sorted(out, key=lambda d: -d["misfit"])
