"""A polygonal wheel: a periodic radial irregularity of one wheel."""

from __future__ import annotations

import math

import numpy as np

from tz3d.effects.proposals import Proposal
from tz3d.params import Effect
from tz3d.params.contract import EffectKind, KeySpec, register

WHEEL_BASIS_AMPLITUDE_M = 1e-4  # defect amplitude of the basis runs (the response is linear in it)
WHEEL_SCAN = 0.15  # each basis wavelength is scanned over +-15 % (envelope approximation below)
WHEEL_SCAN_STEP = 2e-4  # relative step of that scan (the phase must hold over ~30 wavelengths between the sensors)
WHEEL_REFINE = 0.01  # the least-squares refinement moves the wavelength by at most +-1 %


def irregularity(p: dict) -> tuple[str, tuple]:
    return "wheel_oor", (p["wheel"] - 1, p["wavelength_m"], p["amplitude_m"], p["phase_rad"])


def wheel_defect(wheel: int, wavelength: float, amplitude: float, phase: float):
    return Effect("wheel_out_of_roundness", {"wheel": int(wheel), "wavelength_m": float(wavelength),
                                             "amplitude_m": float(amplitude), "phase_rad": float(phase)})


def wheel_proposal(wheel: int, wavelength: float, amplitude_mm: float, phase: float):
    """A wheel and a wavelength found by the scan; theta = (wavelength [m], amplitude [mm], phase)."""
    def build(th: np.ndarray):
        return wheel_defect(wheel, th[0], th[1] * 1e-3, th[2])

    lo, hi = wavelength * (1 - WHEEL_REFINE), wavelength * (1 + WHEEL_REFINE)
    return Proposal(f"wheel {wheel}, wavelength {wavelength:.3f} m", build,
                    np.array([wavelength, min(amplitude_mm, 1.99), phase]),
                    np.array([lo, 0.0, -2 * math.pi]), np.array([hi, 2.0, 2 * math.pi]),
                    diff_step=np.array([2e-5, 1e-2, 1e-2]))


def scan_wheel_defect(obj, site, r_base: np.ndarray, wavelengths: list[float]) -> list[tuple[float, object]]:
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


def scan(ctx) -> list:
    """The wavelength scan at the residuals' strongest periodic content (the nuisance factors
    are not moved by it)."""
    scanned = scan_wheel_defect(ctx.obj, ctx.site, ctx.r_base, ctx.periodic_wavelengths())
    return [(J + ctx.prior0, np.zeros(ctx.n_nuisance), p) for J, p in scanned]


KIND = register(EffectKind(
    name="wheel_out_of_roundness",
    keys={"wheel": KeySpec("-", 1, 4, "int", "wheel number, 1 = leading wheel"),
          "wavelength_m": KeySpec("m", 0.05, 3.2, "float", "wavelength along the tread (<= circumference)"),
          "amplitude_m": KeySpec("m", 0.0, 0.002, "float", "radial amplitude"),
          "phase_rad": KeySpec("rad", -2 * math.pi, 2 * math.pi, "float", "phase at the start of the run")},
    meaning="a periodic radial irregularity (polygon) of one wheel",
    receptance="none (the hammer test has no wheel)",
    time_history="a periodic wheel-rail force at speed / wavelength, strongest under that wheel, felt in the rail "
                 "moment",
    settlement="more settlement where the force peaks fall",
    describe=lambda p: (f"wheel {p['wheel']}: wavelength {p['wavelength_m']:.2f} m, amplitude "
                        f"{p['amplitude_m'] * 1e3:.2f} mm"),
    magnitude_key="amplitude_m",
    location=lambda p: f"wheel {p['wheel']}, {p['wavelength_m']:.3f} m",
    irregularity=irregularity, level="vehicle",
    in_3d="the wheel-rail contact penetration, as in 2D (the vehicle and contact code is shared)",
    channels=("time_history",), scan=scan, cost_rank=1, periodic=True,
    near=lambda f, t, L: f["wheel"] == t["wheel"],
))
