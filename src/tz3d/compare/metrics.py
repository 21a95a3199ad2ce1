"""Errors between a model prediction and measured channels.

Two views of every channel:

- the engineering metric: the source's log-receptance error (Eqs. 17-18, weight 4 at the
  measured resonances and antiresonances), normalised RMS and peak error of time histories,
  RMS of settlement;
- the statistical one: the residual in units of the channel's own noise (estimated from the
  data's roughness), whose mean square is ~1 for a model that explains the data down to its
  noise. The diagnosis works on the latter.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from tz3d.measurements import Bundle, Channel
from tz3d.params.channels import channel_kind

PERIODIC_MIN_HZ = 5.0  # periodic residual content is looked for above this frequency
SHIFT_FRACTION = 1.0  # bound on the alignment shift, as a fraction of the model run's duration


# displacement transducers are zeroed before the train, but that zero may carry a small unknown
# offset (measurement spec): a bounded per-channel offset is a nuisance of these quantities
OFFSET_QUANTITIES = ("sleeper_displacement", "rail_displacement")
OFFSET_BOUND = 0.1  # |offset| at most this fraction of the channel's range


def sensor_offset(ch: Channel, y_model: np.ndarray) -> float:
    """The channel's zero offset (added to the model) that best fits the data, within
    +-OFFSET_BOUND of its range; 0 for quantities without one."""
    if ch.quantity not in OFFSET_QUANTITIES:
        return 0.0
    bound = OFFSET_BOUND * (float(np.ptp(ch.y)) or 1.0)
    return float(np.clip(np.mean(ch.y - y_model), -bound, bound))


def noise_level(y: np.ndarray) -> float:
    """Robust noise estimate of a smoothly varying signal: MAD of its second differences / sqrt(6)."""
    d2 = np.diff(y, 2)
    if d2.size < 3:
        return float(np.std(y)) or 1.0
    sigma = 1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0)
    span = float(np.ptp(y)) or 1.0
    return float(max(sigma, 2e-3 * span))


def extrema_weights(logy: np.ndarray, weight: float = 4.0) -> np.ndarray:
    """Q of Eq. 18: ``weight`` at the local maxima and minima of the (smoothed) data, and the
    neighbouring bin, 1 elsewhere."""
    k = max(3, logy.size // 60)
    smooth = np.convolve(logy, np.ones(k) / k, mode="same")
    q = np.ones(logy.size)
    d = np.diff(smooth)
    ext = np.flatnonzero(np.sign(d[:-1]) != np.sign(d[1:])) + 1
    ext = ext[(ext > k) & (ext < logy.size - k)]
    for e in ext:
        q[max(e - 1, 0):e + 2] = weight
    return q


def align(t_model: np.ndarray, y_model: np.ndarray, t_data: np.ndarray, y_data: np.ndarray) -> tuple[float, np.ndarray]:
    """Shift s (model time = data time + s) minimising the squared difference; the model is
    held at its end values outside its run. Returns s and the model on the data's times."""
    dt = float(t_model[1] - t_model[0])
    nd = int(np.floor((t_data[-1] - t_data[0]) / dt)) + 1
    td = t_data[0] + dt * np.arange(nd)
    d = np.interp(td, t_data, y_data)
    pad = nd
    m = np.concatenate([np.full(pad, y_model[0]), y_model, np.full(pad, y_model[-1])])
    cross = np.correlate(m, d, mode="valid")  # sum_j d_j m_{j+k}
    c2 = np.concatenate([[0.0], np.cumsum(m * m)])
    win = c2[nd:] - c2[:-nd]
    sse = win - 2 * cross
    max_k = int(SHIFT_FRACTION * (t_model[-1] - t_model[0]) / dt) + pad
    sse[max_k + 1:] = np.inf
    k = int(np.argmin(sse))
    frac = 0.0
    if 0 < k < sse.size - 1 and np.isfinite(sse[k - 1]) and np.isfinite(sse[k + 1]):
        den = sse[k - 1] - 2 * sse[k] + sse[k + 1]
        frac = 0.5 * (sse[k - 1] - sse[k + 1]) / den if den > 0 else 0.0
    t_model_of_j0 = t_model[0] + (k + frac - pad) * dt
    shift = t_model_of_j0 - t_data[0]
    y_on_data = np.interp(t_data + shift, t_model, y_model)
    return float(shift), y_on_data


@dataclass
class ChannelError:
    id: str
    kind: str
    quantity: str | None
    sleeper: int | None
    metric: float  # engineering metric (log10 RMS for receptance, NRMS, RMS [m])
    metric_name: str
    peak_error: float | None  # relative peak error of time histories
    normalised: float  # RMS residual in noise units
    noise: float
    n: int
    shift_s: float | None = None
    offset: float | None = None  # sensor zero offset fitted (displacement channels), in the channel's unit
    character: dict = field(default_factory=dict)
    # arrays for plots and breakdowns (not serialised)
    x: np.ndarray | None = None
    data: np.ndarray | None = None
    model: np.ndarray | None = None
    low: np.ndarray | None = None
    high: np.ndarray | None = None

    def to_json(self) -> dict:
        out = {k: v for k, v in asdict(self).items() if k not in ("x", "data", "model", "low", "high")}
        return out


def residual_character(res: np.ndarray, data: np.ndarray, model: np.ndarray, dt: float | None) -> dict:
    """Offset, scale, shift-like and periodic content of a residual (fractions of its energy)."""
    e = float(np.sum(res**2)) or 1e-300
    span = float(np.ptp(data)) or 1.0
    offset = float(np.mean(res))
    m0 = model - model.mean()
    scale = float(np.dot(res - offset, m0) / (np.dot(m0, m0) or 1e-300))
    out = {"offset": offset / span, "offset_share": res.size * offset**2 / e,
           "scale": scale, "scale_share": scale**2 * float(np.dot(m0, m0)) / e}
    if dt is not None and res.size > 16:
        dm = np.gradient(model, dt)
        dm0 = dm - dm.mean()
        c = float(np.dot(res - offset, dm0) / (np.dot(dm0, dm0) or 1e-300))
        out["shift_s"] = -c
        out["shift_share"] = c**2 * float(np.dot(dm0, dm0)) / e
        spec = np.abs(np.fft.rfft((res - offset) * np.hanning(res.size))) ** 2
        f = np.fft.rfftfreq(res.size, dt)
        hi = np.flatnonzero(f >= PERIODIC_MIN_HZ)  # below: the shape of the passage itself
        if hi.size > 3:
            k = int(hi[np.argmax(spec[hi])])
            band = spec[max(k - 2, 1):k + 3].sum()
            out["periodic_hz"] = float(f[k])
            out["periodic_share"] = float(band / (spec[1:].sum() or 1e-300))
    return out


def receptance_error(ch: Channel, x: np.ndarray, y: np.ndarray, t_model: np.ndarray | None = None) -> ChannelError:
    """A receptance against the model's magnitudes ``y`` at the frequencies ``x`` (Eqs. 17-18)."""
    idx = np.searchsorted(ch.x, x)
    logd = np.log10(ch.y[idx])
    logm = np.log10(y)
    e = logd - logm  # Eq. 17 (measured minus model, in decades)
    q = extrema_weights(logd)
    phi = float(e @ (q * e))  # Eq. 18
    sigma = noise_level(np.log10(ch.y[(ch.x >= x[0]) & (ch.x <= x[-1])]))
    return ChannelError(ch.id, ch.kind, None, ch.sleeper, float(np.sqrt(phi / q.sum())),
                        channel_kind(ch.kind).metric_name,
                        None, float(np.sqrt(np.mean(e**2))) / sigma, sigma, int(x.size),
                        x=x, data=ch.y[idx], model=y,
                        character=residual_character(-e, logd, logm, None))


def time_history_error(ch: Channel, x: np.ndarray, y: np.ndarray, t_model: np.ndarray | None = None) -> ChannelError:
    """A pass-by record against the model's series ``y`` on ``t_model``, aligned here (a shift
    and a sensor offset)."""
    shift, ym = align(t_model, y, ch.x, ch.y)
    offset = sensor_offset(ch, ym)
    ym = ym + offset
    res = ym - ch.y
    span = float(np.ptp(ch.y)) or 1.0
    sigma = noise_level(ch.y)
    peak_d = float(np.max(np.abs(ch.y)))
    peak = (float(np.max(np.abs(ym))) - peak_d) / (peak_d or 1.0)
    dt = float(np.median(np.diff(ch.x)))
    return ChannelError(ch.id, ch.kind, ch.quantity, ch.sleeper, float(np.sqrt(np.mean(res**2))) / span,
                        channel_kind(ch.kind).metric_name, peak, float(np.sqrt(np.mean(res**2))) / sigma, sigma,
                        int(ch.x.size),
                        shift_s=shift, offset=offset, x=ch.x, data=ch.y, model=ym, low=ch.low, high=ch.high,
                        character=residual_character(res, ch.y, ym, dt))


def settlement_error(ch: Channel, x: np.ndarray, y: np.ndarray, t_model: np.ndarray | None = None) -> ChannelError:
    """A settlement curve against the model's settlement ``y`` at the data's traffic."""
    res = y - ch.y
    sigma = max(noise_level(ch.y), 0.02 * (float(np.ptp(ch.y)) or 1e-3), 1e-5)
    return ChannelError(ch.id, ch.kind, None, ch.sleeper, float(np.sqrt(np.mean(res**2))),
                        channel_kind(ch.kind).metric_name, None,
                        float(np.sqrt(np.mean(res**2))) / sigma, sigma, int(ch.x.size), x=ch.x, data=ch.y,
                        model=y, character=residual_character(res, ch.y, y, None))


#: each channel kind's metric (one entry per kind of params/channels.py)
CHANNEL_ERRORS = {"receptance": receptance_error, "time_history": time_history_error,
                  "settlement": settlement_error}


def channel_error(ch: Channel, x: np.ndarray, y: np.ndarray, t_model: np.ndarray | None = None) -> ChannelError:
    """Compare one channel; ``y`` is the model on ``x`` (receptance/settlement) or a model
    time series on ``t_model`` (time histories, aligned here)."""
    return CHANNEL_ERRORS[ch.kind](ch, x, y, t_model)


@dataclass
class Comparison:
    channels: list[ChannelError]

    @property
    def total(self) -> float:
        """Total score: RMS over channels of the noise-normalised errors (1 = down to the noise)."""
        vals = [c.normalised for c in self.channels]
        return float(np.sqrt(np.mean(np.square(vals)))) if vals else float("nan")



def compare_prediction(bundle: Bundle, pred) -> Comparison:
    out = []
    for ch in bundle.channels:
        if ch.id not in pred.y:
            continue
        if channel_kind(ch.kind).time_aligned:
            out.append(channel_error(ch, ch.x, pred.y[ch.id], pred.t[ch.id]))
        else:
            out.append(channel_error(ch, pred.x[ch.id], pred.y[ch.id]))
    return Comparison(out)
