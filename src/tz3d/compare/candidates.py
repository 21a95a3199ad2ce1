"""How each effect kind is fitted: where it can be, its parameters in a fitting space, and
its bounds (within those of tz-effects/1).

A fitter turns a parameter vector theta into an Effect; the screening step proposes locations
(which sleepers, which wheel, which x) and a start for theta.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tz3d.measurements import Bundle
from tz3d.params import Effect, Site

USP_DAMPING_RATIO = 120e3 / 157e6  # c/k of the source's USP (s); the pad damping follows its stiffness
SHEAR_DAMPING_RATIO = 90e3 / 120e6  # c_w/k_w of the calibrated data (s)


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


def sensor_sleepers(bundle: Bundle) -> list[int]:
    out = sorted({c.sleeper for c in bundle.channels if c.sleeper is not None and c.sleeper > 0
                  and c.kind != "receptance"})
    return out or sorted({c.sleeper for c in bundle.channels if c.sleeper is not None and c.sleeper > 0})


SPAN_MARGIN = 3  # sleepers beyond the last sensor where local effects are still looked for


def sensed_sleepers(site: Site, bundle: Bundle) -> list[int]:
    """Every sleeper from the transition to SPAN_MARGIN past the last sensor: a local effect
    can sit between or next to the sensors, not only under one."""
    sensors = sensor_sleepers(bundle)
    last = max(sensors) + SPAN_MARGIN if sensors else site.n_sleepers
    return list(range(1, min(last, site.n_sleepers) + 1))


def voided_sleepers(site: Site, bundle: Bundle) -> list[Proposal]:
    cands = sensed_sleepers(site, bundle)

    def make(s: int) -> Callable[[np.ndarray], Effect]:
        return lambda th: Effect("voided_sleepers", {"sleepers": (s,), "gaps_m": (float(th[0]) * 1e-3,)})

    th0 = np.array([1.0])
    return [Proposal(f"sleeper {s}", make(s), th0, np.array([0.01]), np.array([10.0]), (th0,), (0.05, 8.0),
                     scaled(th0, 0)) for s in cands]


def stiffness_proposals(kind: str, k_key: str, c_key: str, ratio: float, starts_log10: tuple[float, ...],
                        bounds_log10: tuple[float, float]) -> list[Proposal]:
    """One stiffness (log10, fitted) with its damping following it (c = ratio * k)."""

    def build(th: np.ndarray) -> Effect:
        k = 10 ** float(th[0])
        return Effect(kind, {k_key: k, c_key: k * ratio})

    return [Proposal(f"k {10**v / 1e6:.0f} MN/m", build, np.array([v]), np.array([bounds_log10[0]]),
                     np.array([bounds_log10[1]])) for v in starts_log10]


SHEAR_DAMPING_LOG10 = (3.7, 6.0)  # c_w bounds (5 kN s/m to 1 MN s/m, source Table 4)


def ballast_shear_coupling(site: Site, bundle: Bundle) -> list[Proposal]:
    """k_w and c_w both fitted (log10): the screening starts c_w at the calibrated c_w/k_w, the
    refinement frees it (a shear damping ratio is a property of the site, not of the model)."""
    if site.ballasted.shear_stiffness_n_per_m > 0:
        return []  # already in the model (its stiffness is a nuisance parameter)

    def build(th: np.ndarray) -> Effect:
        return Effect("ballast_shear_coupling", {"k_w_n_per_m": 10 ** float(th[0]), "c_w_ns_per_m": 10 ** float(th[1])})

    out = []
    for v in (7.2, 7.6, 8.0, 8.4, 8.8):
        c = float(np.clip(v + math.log10(SHEAR_DAMPING_RATIO), *SHEAR_DAMPING_LOG10))
        out.append(Proposal(f"k_w {10**v / 1e6:.0f} MN/m", build, np.array([v, c]),
                            np.array([6.0, SHEAR_DAMPING_LOG10[0]]), np.array([9.0, SHEAR_DAMPING_LOG10[1]])))
    return out


SPOT_LENGTHS = tuple(range(1, 8))  # soft or hard spots over 1-7 sleepers
SPOT_BASIS_FACTOR = 0.5  # the per-sleeper basis runs halve one sleeper's support
SPOT_FACTOR_BOUNDS = (0.05, 20.0)


def spot(sleepers: tuple[int, ...], factor: float) -> Effect:
    return Effect("support_stiffness_variation", {"sleepers": tuple(sleepers), "factor": float(factor)})


def spot_proposal(sleepers: tuple[int, ...], factor: float) -> Proposal:
    """A spot found by the scan; theta = (ln factor)."""
    lo, hi = SPOT_FACTOR_BOUNDS
    f0 = float(np.clip(factor, lo * 1.01, hi / 1.01))
    return Proposal(f"sleepers {sleepers[0]}-{sleepers[-1]}", lambda th, sl=sleepers: spot(sl, math.exp(th[0])),
                    np.array([math.log(f0)]), np.array([math.log(lo)]), np.array([math.log(hi)]), family="spot")


def support_blocks(site: Site, bundle: Bundle) -> list[tuple[int, ...]]:
    """Every run of 1-7 adjacent sleepers within the sensed span."""
    sl = sensed_sleepers(site, bundle)
    return [tuple(range(a, a + n)) for n in SPOT_LENGTHS for a in sl if a + n - 1 <= sl[-1]]


def scan_support_blocks(obj, site: Site, bundle: Bundle, r_base: np.ndarray,
                        screen_columns: Callable) -> list[tuple[float, np.ndarray, Proposal]]:
    """Soft or hard spots of any extent from one run per sleeper.

    Halving one sleeper's support gives its response column; to first order a spot over
    sleepers a..b with factor f responds as (1 - f) / (1 - SPOT_BASIS_FACTOR) times the sum of
    their columns, so every run of 1-7 sleepers is screened by a linear fit (``screen_columns``,
    with the nuisance factors profiled) without a run of its own. Returns (J, nuisance moves,
    proposal) per run, the factor from the fitted coefficient.
    """
    sl = sensed_sleepers(site, bundle)
    cols = {i: obj.residual(site.with_effects(spot((i,), SPOT_BASIS_FACTOR)), fixed_shift=True) - r_base
            for i in sl}
    out = []
    for block in support_blocks(site, bundle):
        col = np.sum([cols[i] for i in block], axis=0)[:, None]
        J, coef, moves = screen_columns(col, r_base, (-38.0, 1.9))  # factor in [0.05, 20]
        factor = 1.0 - (1.0 - SPOT_BASIS_FACTOR) * float(coef[0])
        out.append((J, moves, spot_proposal(block, factor)))
    return out


def under_sleeper_pads(site: Site, bundle: Bundle) -> list[Proposal]:
    return stiffness_proposals("under_sleeper_pads", "k_n_per_m", "c_ns_per_m", USP_DAMPING_RATIO,
                               (7.2, 7.5, 7.8, 8.1, 8.5), (7.0, 9.5))


WHEEL_BASIS_AMPLITUDE_M = 1e-4  # defect amplitude of the basis runs (the response is linear in it)
WHEEL_SCAN = 0.15  # each basis wavelength is scanned over +-15 % (envelope approximation below)
WHEEL_SCAN_STEP = 2e-4  # relative step of that scan (the phase must hold over ~30 wavelengths between the sensors)
WHEEL_REFINE = 0.01  # the least-squares refinement moves the wavelength by at most +-1 %


def wheel_defect(wheel: int, wavelength: float, amplitude: float, phase: float) -> Effect:
    return Effect("wheel_out_of_roundness", {"wheel": int(wheel), "wavelength_m": float(wavelength),
                                             "amplitude_m": float(amplitude), "phase_rad": float(phase)})


def wheel_proposal(wheel: int, wavelength: float, amplitude_mm: float, phase: float) -> Proposal:
    """A wheel and a wavelength found by the scan; theta = (wavelength [m], amplitude [mm], phase)."""
    def build(th: np.ndarray) -> Effect:
        return wheel_defect(wheel, th[0], th[1] * 1e-3, th[2])

    lo, hi = wavelength * (1 - WHEEL_REFINE), wavelength * (1 + WHEEL_REFINE)
    return Proposal(f"wheel {wheel}, wavelength {wavelength:.3f} m", build,
                    np.array([wavelength, min(amplitude_mm, 1.99), phase]),
                    np.array([lo, 0.0, -2 * math.pi]), np.array([hi, 2.0, 2 * math.pi]),
                    diff_step=np.array([2e-5, 1e-2, 1e-2]))


def scan_wheel_defect(obj, site: Site, r_base: np.ndarray, wavelengths: list[float]) -> list[tuple[float, Proposal]]:
    """Every wheel, every wavelength within +-WHEEL_SCAN of each of ``wavelengths``: the misfit
    left by the best amplitude and phase, from two runs per wheel and basis wavelength.

    A defect A cos(2 pi s / lam + phi) of one wheel (s = v t rolled) drives the track linearly,
    so its response is Re[a g_lam(t)] with a = A e^{i phi} and g_lam the response to
    e^{i 2 pi v t / lam} (two runs: cos and sin). Near a basis wavelength lam0 the envelope
    g e^{-i w0 t} changes slowly with w (it is the moving wheel's transfer function), so
    g_lam(t) ~ g_lam0(t) e^{i (w - w0) t}: the phase, which must hold over the whole record,
    is exact, the amplitude approximate (the refinement corrects it). Returns (J, proposal) per
    wheel and basis wavelength, at the scan's best wavelength.
    """
    t = np.nan_to_num(obj.model_times())  # receptance entries carry no time (and no response)
    v = site.vehicle.speed_m_per_s
    a0 = WHEEL_BASIS_AMPLITUDE_M
    rr = float(r_base @ r_base)
    n = int(round(math.log1p(WHEEL_SCAN) / WHEEL_SCAN_STEP))
    out = []
    for wheel in (1, 2, 3, 4):
        for lam0 in wavelengths:
            rc = obj.residual(site.with_effects(wheel_defect(wheel, lam0, a0, 0.0)), fixed_shift=True) - r_base
            rs = obj.residual(site.with_effects(wheel_defect(wheel, lam0, a0, -math.pi / 2)), fixed_shift=True) - r_base
            g = rc + 1j * rs
            lams = lam0 * np.exp(WHEEL_SCAN_STEP * np.arange(-n, n + 1))
            lams = lams[(lams >= 0.05) & (lams <= 3.2)]
            best = (np.inf, lam0, 0j)
            for chunk in np.array_split(lams, max(1, lams.size // 64)):
                dw = 2 * math.pi * v * (1 / chunk - 1 / lam0)
                h = g[None, :] * np.exp(1j * np.outer(dw, t))  # (wavelength, residual entry)
                X = np.stack([h.real, -h.imag], axis=2)  # delta = Re(a) X0 + Im(a) X1
                XtX = np.einsum("lij,lik->ljk", X, X)
                Xtr = np.einsum("lij,i->lj", X, r_base)
                coef = -np.linalg.solve(XtX + 1e-12 * np.eye(2), Xtr[..., None])[..., 0]
                J = rr + np.einsum("lj,lj->l", coef, Xtr)
                k = int(np.argmin(J))
                if J[k] < best[0]:
                    best = (float(J[k]), float(chunk[k]), complex(coef[k, 0], coef[k, 1]))
            J, lam, a = best
            out.append((J, wheel_proposal(wheel, lam, abs(a) * a0 * 1e3, math.atan2(a.imag, a.real))))
    return out


def rail_irregularity(site: Site, bundle: Bundle) -> list[Proposal]:
    from tz3d.layout import build_layout

    lay = build_layout(site)
    xs = [lay.sleeper_position(s) for s in sensor_sleepers(bundle)]
    lo = max(lay.x_start + 3.0, min(xs) - 2.4)
    hi = min(lay.x_end - 8.0, max(xs) + 2.4)
    out = []
    def build(th: np.ndarray) -> Effect:
        return Effect("rail_irregularity", {"center_x_m": float(th[0]), "length_m": float(th[1]),
                                            "depth_m": float(th[2]) * 1e-3})

    # short (weld) and long dips excite different frequencies; a short dip's signature changes
    # character within half a bay (unloading or impact over the sensor), so its positions are a
    # quarter bay apart, a long one's half a bay
    bay = site.layout.sleeper_spacing_m
    for length, step in ((0.6, bay / 4), (1.8, bay / 2)):
        for xc in np.arange(lo, hi + 1e-9, step):
            th0 = np.array([xc, length, 1.0])
            out.append(Proposal(f"x {xc:.2f} m, {length:g} m long", build, th0,
                                np.array([xc - step, 0.3, -10.0]), np.array([xc + step, 6.0, 10.0]),
                                (th0,), (-6.0, 6.0), scaled(th0, 2), family=f"x {xc:.2f}"))
    return out


# kinds proposed from a list of locations; wheel defects and support spots are proposed by
# their scans (scan_wheel_defect, scan_support_blocks)
PROPOSERS: dict[str, Callable[[Site, Bundle], list[Proposal]]] = {
    "voided_sleepers": voided_sleepers,
    "ballast_shear_coupling": ballast_shear_coupling,
    "under_sleeper_pads": under_sleeper_pads,
    "rail_irregularity": rail_irregularity,
}
