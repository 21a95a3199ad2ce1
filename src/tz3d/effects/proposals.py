"""The diagnosis's proposals: a location (or variant) of an effect kind, its parameters in a
fitting space and their bounds (within those of tz-effects/1), and the helpers the kinds'
proposers share. Each kind's own proposer or scan lives in its module of tz3d.effects.kinds
(``propose`` / ``scan`` of its entry); a user's kind uses the same helpers. The diagnosis
(tz3d.compare) asks the kinds for proposals; nothing here imports it.

A proposal's ``build`` turns a parameter vector theta into an Effect; the screening step
proposes locations (which sleepers, which wheel, which x) and a start for theta.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tz3d.params import Effect, Site
from tz3d.params.channels import channel_kind


@dataclass(frozen=True)
class Proposal:
    """A location (or variant) and a start vector with its bounds in fitting space."""

    label: str
    build: Callable[[np.ndarray], Effect]
    theta0: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    # linear screening: responses at these thetas are combined linearly (coefficients within
    # coef_bounds) and start_from turns the best coefficients into a start theta; without a
    # basis the proposal is screened by evaluating theta0 itself
    basis: tuple[np.ndarray, ...] = ()
    coef_bounds: tuple[float, float] = (-np.inf, np.inf)
    start_from: Callable[[np.ndarray], np.ndarray] | None = None
    family: str | None = None  # variants at one location (refined together when it wins the screening)
    diff_step: float | np.ndarray = 0.01  # relative finite-difference step of the refinement


def scaled(theta0: np.ndarray, index: int) -> Callable[[np.ndarray], np.ndarray]:
    def start(c: np.ndarray) -> np.ndarray:
        th = theta0.copy()
        th[index] *= float(c[0])
        return th

    return start


def sensor_sleepers(bundle) -> list[int]:
    """The sleepers under a bundle's time-history sensors (a measurements.Bundle; else its hammer points)."""
    out = sorted({c.sleeper for c in bundle.channels if c.sleeper is not None and c.sleeper > 0
                  and not channel_kind(c.kind).spectral})
    return out or sorted({c.sleeper for c in bundle.channels if c.sleeper is not None and c.sleeper > 0})


SPAN_MARGIN = 3  # sleepers beyond the last sensor where local effects are still looked for


def sensed_sleepers(site: Site, bundle) -> list[int]:
    """Every sleeper from the transition to SPAN_MARGIN past the last sensor: a local effect
    can sit between or next to the sensors, not only under one."""
    sensors = sensor_sleepers(bundle)
    last = max(sensors) + SPAN_MARGIN if sensors else site.n_sleepers
    return list(range(1, min(last, site.n_sleepers) + 1))


def stiffness_proposals(kind: str, k_key: str, c_key: str, ratio: float, starts_log10: tuple[float, ...],
                        bounds_log10: tuple[float, float]) -> list[Proposal]:
    """One stiffness (log10, fitted) with its damping following it (c = ratio * k)."""

    def build(th: np.ndarray) -> Effect:
        k = 10 ** float(th[0])
        return Effect(kind, {k_key: k, c_key: k * ratio})

    return [Proposal(f"k {10**v / 1e6:.0f} MN/m", build, np.array([v]), np.array([bounds_log10[0]]),
                     np.array([bounds_log10[1]])) for v in starts_log10]
