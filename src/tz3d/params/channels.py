"""The channel kinds' contract: what a measured channel of each kind is, in one entry per kind.

A bundle's channel has one of these kinds (``../shared/spec/measurements.md``). The entry says
what its CSV holds, how a model predicts it, how it is compared and what the reports call it;
the layers above ask the entry's properties rather than test the kind's name. The behaviour a
layer owns for a kind (the bundle reader's checks, the metric) sits in that layer, in a table
keyed by the kind (``measurements.bundle.MANIFEST_READERS``, ``compare.predict.PREDICTORS``,
``compare.metrics.CHANNEL_ERRORS``),
and ``tests/test_channels.py`` checks that every kind here has its entry in each.

This module imports no other tz3d code.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ChannelKind:
    """One kind of measured channel."""

    name: str
    #: the CSV's leading columns (x, then y) and the optional ones a reader keeps
    columns: tuple[str, str]
    optional: tuple[str, ...]
    #: what the x column is and its allowed lowest value
    x_label: str
    x_min: float
    #: compared over frequency, as log10 of the magnitude (Eq. 17), at the frequencies the model sweeps
    spectral: bool
    #: a pass-by record: the model is aligned in time (a shift) and a sensor offset is fitted
    time_aligned: bool
    #: needs the bundle's [train] (the pass-by's vehicle and speed)
    needs_train: bool
    #: fitted by the calibration and the diagnosis (settlement curves are compared, not fitted)
    fitted: bool
    #: the model run that predicts it
    predicted_by: str
    #: the metric's name in results and reports
    metric_name: str
    #: what the reports call it
    words: str


CHANNEL_KINDS: dict[str, ChannelKind] = {k.name: k for k in (
    ChannelKind("receptance", ("frequency_hz", "magnitude_m_per_n"), ("coherence",), "Frequency [Hz]", 0.0,
                spectral=True, time_aligned=False, needs_train=False, fitted=True,
                predicted_by="the harmonic sweep (receptance)", metric_name="log10_rms", words="rail receptance"),
    ChannelKind("time_history", ("time_s", "value"), ("low", "high"), "Time [s] (data clock)", float("-inf"),
                spectral=False, time_aligned=True, needs_train=True, fitted=True,
                predicted_by="the pass-by (Newmark-Newton, moving bogies)", metric_name="nrms",
                words="pass-by record"),
    ChannelKind("settlement", ("traffic_mgt", "settlement_m"), (), "Traffic [MGT]", 0.0,
                spectral=False, time_aligned=False, needs_train=True, fitted=False,
                predicted_by="the settlement loop", metric_name="rms_m", words="settlement curve"),
)}


def channel_kind(name: str) -> ChannelKind:
    """The entry of kind ``name``; a KeyError naming the allowed kinds otherwise."""
    try:
        return CHANNEL_KINDS[name]
    except KeyError:
        raise KeyError(f"unknown channel kind {name!r}; allowed: {', '.join(CHANNEL_KINDS)}") from None


def kinds_where(**props: bool) -> tuple[str, ...]:
    """The kinds whose properties have these values, e.g. ``kinds_where(fitted=True)``."""
    return tuple(k.name for k in CHANNEL_KINDS.values() if all(getattr(k, p) == v for p, v in props.items()))
