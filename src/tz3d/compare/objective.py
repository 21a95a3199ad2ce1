"""The objective of fits: residuals of the model against a bundle, in noise units.

r = concat over channels of (model - data) / sigma_ch / sqrt(n_ch), so ||r||^2 = J is the sum
over channels of the mean squared normalised residual (J ~ number of channels when the model
explains the data down to the noise). Settlement channels are scored, not fitted (a settlement
loop per evaluation would cost ~50 pass-bys).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tz3d.compare.evidence import cell_misfits
from tz3d.compare.metrics import Comparison, align, compare_prediction, noise_level, sensor_offset
from tz3d.compare.predict import Fidelity, predict, receptance_frequencies
from tz3d.measurements import Bundle
from tz3d.params import Site
from tz3d.params.channels import channel_kind, kinds_where
from tz3d.params.site import NUISANCE, SECTIONS
from tz3d.solvers.newmark import PassbyDiverged

FIT_KINDS = kinds_where(fitted=True)
DIVERGED_RESIDUAL = 1e3  # per entry (in noise units): a candidate whose pass-by diverged
NUISANCE_BOUNDS = (0.65, 1.5)  # nuisance factors: nominal parameters uncertain by about +-20 %
NUISANCE_PRIOR_SIGMA = 0.12  # log-factor std of that uncertainty (uniform +-20 % has std 0.115)


def prior_residual(log_factors: np.ndarray) -> np.ndarray:
    """Prior on the nuisance factors: a fit may move a nominal parameter, at a price."""
    return np.asarray(log_factors) / NUISANCE_PRIOR_SIGMA


@dataclass(frozen=True)
class Nuisance:
    """Multiplicative factors on the uncertain nominal parameters (log space)."""
    keys: tuple[str, ...]  # "section.key"
    log_factors: np.ndarray

    def apply(self, site: Site) -> Site:
        changes: dict[str, dict] = {}
        for key, lf in zip(self.keys, self.log_factors, strict=True):
            section, name = key.split(".")
            changes.setdefault(section, {})[name] = getattr(getattr(site, section), name) * float(np.exp(lf))
        return site.replace(**changes) if changes else site

    def factors(self) -> dict[str, float]:
        return {k: float(np.exp(v)) for k, v in zip(self.keys, self.log_factors, strict=True)}


def nuisance_keys(site: Site) -> tuple[str, ...]:
    return tuple(f"{s}.{k}" for s, k in NUISANCE if getattr(getattr(site, s), k) != 0)


class Objective:
    """Residual vector of a site against a bundle (fit channels only)."""
    def __init__(self, bundle: Bundle, fidelity: Fidelity = Fidelity(settlement=False), model: str = "2d",
                 kinds: tuple[str, ...] = FIT_KINDS) -> None:
        import dataclasses

        bundle = dataclasses.replace(bundle, channels=tuple(c for c in bundle.channels if c.kind in kinds))
        self.bundle = bundle
        self.fidelity = fidelity
        self.model = model
        self.channels = list(bundle.channels)
        self.sigma = {}
        for c in self.channels:
            self.sigma[c.id] = noise_level(np.log10(c.y) if channel_kind(c.kind).spectral else c.y)
        self.evaluations = 0
        self.shifts: dict[str, float] = {}

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    def residual(self, site: Site, fixed_shift: bool = False) -> np.ndarray:
        self.evaluations += 1
        try:
            pred = predict(site, self.bundle, self.fidelity, self.model)
        except PassbyDiverged:  # a candidate no track could be: as far from the data as a fit can be
            return np.full(sum(self._size(c) for c in self.channels), DIVERGED_RESIDUAL)
        parts = []
        for c in self.channels:
            if channel_kind(c.kind).spectral:
                idx = np.searchsorted(c.x, pred.x[c.id])
                res = np.log10(pred.y[c.id]) - np.log10(c.y[idx])
            else:
                t, y = pred.t[c.id], pred.y[c.id]
                if fixed_shift and c.id in self.shifts:
                    ym = np.interp(c.x + self.shifts[c.id], t, y)
                else:
                    shift, ym = align(t, y, c.x, c.y)
                    if not fixed_shift:
                        self.shifts[c.id] = shift
                res = ym + sensor_offset(c, ym) - c.y
            parts.append(res / self.sigma[c.id] / np.sqrt(res.size))
        return np.concatenate(parts)

    def rows(self, ids: list[str]) -> np.ndarray:
        """Indices of the residual entries of the channels ``ids`` (in that order)."""
        start, k = {}, 0
        for c in self.channels:
            start[c.id] = (k, self._size(c))
            k += self._size(c)
        return np.concatenate([np.arange(start[i][0], start[i][0] + start[i][1]) for i in ids])

    def model_times(self) -> np.ndarray:
        """Model time of each residual entry of the last aligned ``residual`` (NaN for receptances)."""
        parts = []
        for c in self.channels:
            if not channel_kind(c.kind).time_aligned:
                parts.append(np.full(self._size(c), np.nan))
            else:
                parts.append(c.x + self.shifts[c.id])
        return np.concatenate(parts)

    def split(self, r: np.ndarray) -> dict[str, float]:
        """Per-channel J contributions (mean squared normalised residual) of a residual vector."""
        out, k = {}, 0
        for c in self.channels:
            n = self._size(c)
            out[c.id] = float(np.sum(r[k:k + n] ** 2))
            k += n
        return out

    def cells(self, r: np.ndarray) -> dict[str, float]:
        """Misfit per time window of the time histories of a data residual (compare/evidence.py)."""

        return cell_misfits(self.channels, r, self._size)

    def _size(self, c) -> int:
        if channel_kind(c.kind).spectral:
            return receptance_frequencies(c, self.fidelity.max_frequencies).size
        return c.x.size

    def score(self, J: float) -> float:
        """Total error in noise units (1 = down to the noise)."""
        return float(np.sqrt(J / max(self.n_channels, 1)))


def full_comparison(site: Site, bundle: Bundle, fidelity: Fidelity = Fidelity(), model: str = "2d") -> Comparison:
    return compare_prediction(bundle, predict(site, bundle, fidelity, model))


__all__ = ["Objective", "Nuisance", "nuisance_keys", "full_comparison", "NUISANCE_BOUNDS", "SECTIONS"]
