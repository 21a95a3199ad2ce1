"""Threshold settlement model of the 2D track (paper Sec. 2.1.4, Eqs. 7-9).

Rates are per load cycle (one axle passage): a step of N cycles is N / N_w passages of the
simulated vehicle with N_w = 4 wheels, so the increment of Eq. 7 over N cycles is
(N / N_w) * sum_n sum_k alpha_k < (F_max,n - F_th) / F0 >^beta_k.
"""

from __future__ import annotations

import numpy as np

from tz3d.params import Settlement


def threshold_force(ballast_settlement: np.ndarray, law: Settlement) -> np.ndarray:
    """F_th,i = F_th,inf - (F_th,inf - F_th,0) exp(-gamma Delta_i)   (Eq. 9) [N]."""
    f0, finf = law.threshold_initial_n, law.threshold_final_n
    return finf - (finf - f0) * np.exp(-law.hardening_rate_per_m * np.asarray(ballast_settlement))


def settlement_per_passage(max_force: np.ndarray, threshold: np.ndarray, law: Settlement) -> np.ndarray:
    """delta_i = sum_n sum_k alpha_k <(Fmax_n,i - F_th,i) / F0>^beta_k   (Eq. 7) [m per passage].

    ``max_force`` is (n_wheels, n_sleepers); NaN (a sleeper no wheel passed) gives zero.
    """
    excess = np.maximum((np.nan_to_num(max_force, nan=-np.inf) - threshold) / law.reference_force_n, 0.0)
    total = np.zeros(excess.shape[1])
    for alpha, beta in zip(law.alpha_m_per_cycle, law.beta, strict=True):
        total += alpha * (excess**beta).sum(axis=0)
    return total


def settlement_rate(max_force: np.ndarray, threshold: np.ndarray, law: Settlement) -> np.ndarray:
    """Settlement per load cycle [m/cycle]: Eq. 7 divided by the N_w wheels of one passage."""
    return settlement_per_passage(max_force, threshold, law) / max_force.shape[0]


def step_cycles(rate: np.ndarray, law: Settlement, remaining_cycles: float) -> float:
    """Adaptive step: up to max_cycles_per_step, no sleeper settling more than max_increment_m."""
    peak = float(np.max(rate, initial=0.0))
    n = law.max_cycles_per_step if peak <= 0 else min(law.max_cycles_per_step, law.max_increment_m / peak)
    return float(min(n, remaining_cycles))
