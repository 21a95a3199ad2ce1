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


def voided_sleepers(site: Site, bundle: Bundle) -> list[Proposal]:
    cands = set()
    for s in sensor_sleepers(bundle):
        cands |= {s - 1, s, s + 1}
    cands = sorted(c for c in cands if 1 <= c <= site.n_sleepers)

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


def ballast_shear_coupling(site: Site, bundle: Bundle) -> list[Proposal]:
    if site.ballasted.shear_stiffness_n_per_m > 0:
        return []  # already in the model (its stiffness is a nuisance parameter)
    return stiffness_proposals("ballast_shear_coupling", "k_w_n_per_m", "c_w_ns_per_m", SHEAR_DAMPING_RATIO,
                               (7.2, 7.6, 8.0, 8.4, 8.8), (6.0, 9.0))


def support_stiffness_variation(site: Site, bundle: Bundle) -> list[Proposal]:
    out = []
    for s in sensor_sleepers(bundle):
        for half in (0, 1):
            sl = tuple(i for i in range(s - half, s + half + 1) if 1 <= i <= site.n_sleepers)

            def build(th: np.ndarray, sl=sl) -> Effect:
                return Effect("support_stiffness_variation", {"sleepers": sl, "factor": float(np.exp(th[0]))})

            for f0 in (0.4, 2.5):
                out.append(Proposal(f"sleepers {sl[0]}-{sl[-1]} x{f0}", build, np.array([math.log(f0)]),
                                    np.array([math.log(0.05)]), np.array([math.log(20.0)]),
                                    family=f"sleeper {s} {'soft' if f0 < 1 else 'hard'}"))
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


# kinds proposed from a list of locations; wheel defects are proposed by scan_wheel_defect
PROPOSERS: dict[str, Callable[[Site, Bundle], list[Proposal]]] = {
    "voided_sleepers": voided_sleepers,
    "ballast_shear_coupling": ballast_shear_coupling,
    "support_stiffness_variation": support_stiffness_variation,
    "under_sleeper_pads": under_sleeper_pads,
    "rail_irregularity": rail_irregularity,
}
