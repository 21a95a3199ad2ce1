"""Where the data cannot decide between two explanations, and which measurement would.

Two significant fits that explain the same channels are alternatives (diagnose.judge). Their
evidence gap says which one the data favour. It does not say whether these data can tell the
two apart at all. From the four sensors of the default bundles, a 1.5 mm void under a sensor
sleeper and a soft spot x 0.34 under the same sleeper differ by 1.0 noise variance in all the
noise-free pass-by channels together, far under the model-form error of 5-8 that real (or
independent-form) data leave (docs/diagnosis.md, "What would decide"). Their evidence gap
(0.04-0.1 in four bundles) is then a coin.

The *separation* of fits a and b is the evidence that a model exactly like one of them would
have against the other, on these channels: per channel, the squared difference of the two
fits' residuals (noise units, J per channel), over the channel's discrepancy level, summed.
Below ``within`` (the significance threshold) the pair is *undecided*: no evidence gap between
them can be more than model-form shaving.

For an undecided pair the same separation is computed for measurements that the bundle lacks:
each time-history quantity of the bundle at every sleeper of the sensed span, and a hammer
point receptance over each such sleeper when the bundle holds receptances. Each candidate gets
the median noise and discrepancy level of the bundle's channels of its quantity. For each
quantity, the place that separates the two most is what would decide. Tried on four such
bundles with the named hammer test added (acceptance.DECIDING_MEASUREMENT): the realised
separations were 1.4-2.5 times below the forecast (the new channel's own discrepancy level is
higher than the median it borrows), and still 8-36 times the threshold.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from tz3d.compare.objective import Objective
from tz3d.compare.predict import Fidelity, predict
from tz3d.effects.proposals import sensed_sleepers
from tz3d.measurements import Bundle, Channel
from tz3d.params import Site
from tz3d.params.channels import channel_kind

MEASUREMENTS_SHOWN = 3  # the best place of each candidate quantity, at most this many quantities
RECEPTANCE = "receptance"  # the candidates' label for a hammer point receptance


def channel_separation(obj: Objective, r_a: np.ndarray, r_b: np.ndarray, levels: dict[str, float]) -> dict[str, float]:
    """Per channel of the bundle: sum of (r_a - r_b)^2 over its entries (J units), over its
    discrepancy level."""
    d = r_a - r_b
    return {c.id: float(np.sum(d[obj.rows([c.id])] ** 2)) / levels.get(c.id, 1.0) for c in obj.channels}


def _quantity(c: Channel) -> str:
    return RECEPTANCE if channel_kind(c.kind).spectral else str(c.quantity)


def candidate_channels(site: Site, bundle: Bundle) -> list[Channel]:
    """Measurements the bundle lacks: its time-history quantities at every sleeper of the
    sensed span (on the time axis of its first channel of that quantity), and a point receptance
    over each of those sleepers (on the frequencies of its first receptance) if it has any. Their
    values are that channel's, placeholders that predict() checks for plausible units only."""
    have = {(_quantity(c), c.sleeper) for c in bundle.channels}
    out: list[Channel] = []
    refs: dict[str, Channel] = {}
    for c in bundle.channels:
        if (channel_kind(c.kind).time_aligned and c.location and "sleeper" in c.location) or channel_kind(c.kind).spectral:
            refs.setdefault(_quantity(c), c)
    for q, ref in refs.items():
        for s in sensed_sleepers(site, bundle):
            if (q, s) in have:
                continue
            if q == RECEPTANCE:
                point = {"sleeper": s, "at": "railseat"}
                out.append(Channel(f"candidate-receptance-s{s}", ref.kind, Path(""), ref.x, ref.y,
                                   excitation=point, response=point, valid_hz=ref.valid_hz))
            else:
                loc = {**ref.location, "sleeper": s}
                out.append(Channel(f"candidate-{q}-s{s}", ref.kind, Path(""), ref.x, ref.y,
                                   quantity=q, location=loc))
    return out


def _candidate_noise(obj: Objective, levels: dict[str, float]) -> dict[str, tuple[float, float, float]]:
    """Per quantity: median noise sigma, discrepancy level and alignment shift of the bundle's
    channels of that quantity on the ballasted side (where every candidate is: a slab
    receptance's model-form error says nothing of a hammer test on the ballast), or on either
    side if it has none there."""
    groups: dict[str, list[Channel]] = {}
    for c in obj.channels:
        groups.setdefault(_quantity(c), []).append(c)
    for q, cs in groups.items():
        ballasted = [c for c in cs if (c.sleeper or 0) >= 1]
        groups[q] = ballasted or cs
    return {q: (float(np.median([obj.sigma[c.id] for c in cs])),
                float(np.median([levels.get(c.id, 1.0) for c in cs])),
                float(np.median([obj.shifts.get(c.id, 0.0) for c in cs])))
            for q, cs in groups.items()}


def measurement_separations(site_a: Site, site_b: Site, bundle: Bundle, obj: Objective, levels: dict[str, float],
                            fidelity: Fidelity, candidates: list[Channel]) -> list[dict]:
    """Each candidate measurement's separation of the two sites (evidence units, as
    channel_separation), best first."""
    if not candidates:
        return []
    probe = dataclasses.replace(bundle, channels=tuple(candidates))
    pa, pb = predict(site_a, probe, fidelity), predict(site_b, probe, fidelity)
    noise = _candidate_noise(obj, levels)
    out = []
    for c in candidates:
        if _quantity(c) not in noise:  # a quantity the fit does not use: no noise or level to borrow
            continue
        sigma, level, shift = noise[_quantity(c)]
        if channel_kind(c.kind).spectral:
            d = np.log10(pa.y[c.id]) - np.log10(pb.y[c.id])
            where = {"excitation": c.excitation, "response": c.response}
        else:
            t = pa.t[c.id]
            window = (t >= c.x[0] + shift) & (t <= c.x[-1] + shift)
            d = (pa.y[c.id] - pb.y[c.id])[window if window.any() else slice(None)]
            where = {"location": c.location}
        out.append({"quantity": _quantity(c), "sleeper": c.sleeper, **where,
                    "separation": float(np.mean((d / sigma) ** 2)) / level})
    return sorted(out, key=lambda m: -m["separation"])


def best_per_quantity(measurements: list[dict], n: int = MEASUREMENTS_SHOWN) -> list[dict]:
    """The place of greatest separation for each quantity, best quantity first, at most ``n``."""
    seen: dict[str, dict] = {}
    for m in measurements:
        seen.setdefault(m["quantity"], m)
    return sorted(seen.values(), key=lambda m: -m["separation"])[:n]


def decide_between(site: Site, bundle: Bundle, levels: dict[str, float], fidelity: Fidelity,
                   pairs: list[tuple], within: float) -> list[dict]:
    """For each pair (fit a, its site, fit b, its site): the separation on the bundle's fitted
    channels and whether it is undecided (below ``within``); for an undecided pair the
    measurements that would decide (best_per_quantity). ``site`` is the diagnosed site (for the
    candidates' span)."""
    obj = Objective(bundle, fidelity)  # its own: the alignment shifts are the candidates' windows
    out = []
    done: dict[int, tuple[np.ndarray, dict]] = {}
    candidates = None
    for a, site_a, b, site_b in pairs:
        if id(a) not in done:
            done[id(a)] = (obj.residual(site_a), dict(obj.shifts))
        r_a, shifts_a = done[id(a)]
        per = channel_separation(obj, r_a, obj.residual(site_b), levels)
        total = float(sum(per.values()))
        entry = {"effect": a.kind, "location": a.location, "alternative": b.kind, "alternative_location": b.location,
                 "alternative_parameters": b.parameters, "evidence_gap": float(a.evidence - b.evidence),
                 "separation": total, "per_channel": per, "undecided": total < within, "measurements": []}
        if entry["undecided"]:
            obj.shifts = dict(shifts_a)
            if candidates is None:
                candidates = candidate_channels(site, bundle)
            entry["measurements"] = best_per_quantity(
                measurement_separations(site_a, site_b, bundle, obj, levels, fidelity, candidates))
        out.append(entry)
    return out
