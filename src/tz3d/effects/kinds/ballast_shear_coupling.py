"""Shear springs and dampers between adjacent ballast masses (a 2D-model device)."""

from __future__ import annotations

import math

import numpy as np

from tz3d.effects.proposals import Proposal
from tz3d.params import Effect
from tz3d.params.contract import EffectKind, KeySpec, Track2D, register

SHEAR_DAMPING_RATIO = 90e3 / 120e6  # c_w/k_w of the calibrated data (s)
SHEAR_DAMPING_LOG10 = (3.7, 6.0)  # c_w bounds (5 kN s/m to 1 MN s/m, source Table 4)


def track_2d(p: dict, t: Track2D) -> None:
    t.bay["k_w"][:] = p["k_w_n_per_m"]
    t.bay["c_w"][:] = p["c_w_ns_per_m"]


def propose(site, bundle):
    """k_w and c_w both fitted (log10): the screening starts c_w at the calibrated c_w/k_w, the
    refinement frees it (a shear damping ratio is a property of the site, not of the model)."""
    if site.ballasted.shear_stiffness_n_per_m > 0:
        return []  # already in the model (its stiffness is a nuisance parameter)

    def build(th: np.ndarray):
        return Effect("ballast_shear_coupling", {"k_w_n_per_m": 10 ** float(th[0]), "c_w_ns_per_m": 10 ** float(th[1])})

    out = []
    for v in (7.2, 7.6, 8.0, 8.4, 8.8):
        c = float(np.clip(v + math.log10(SHEAR_DAMPING_RATIO), *SHEAR_DAMPING_LOG10))
        out.append(Proposal(f"k_w {10**v / 1e6:.0f} MN/m", build, np.array([v, c]),
                            np.array([6.0, SHEAR_DAMPING_LOG10[0]]), np.array([9.0, SHEAR_DAMPING_LOG10[1]])))
    return out


KIND = register(EffectKind(
    name="ballast_shear_coupling",
    keys={"k_w_n_per_m": KeySpec("N/m", 0.0, 1e9, "float", "shear spring between adjacent ballast masses"),
          "c_w_ns_per_m": KeySpec("N s/m", 0.0, 1e6, "float", "shear damper between adjacent ballast masses")},
    meaning="shear spring and damper between adjacent ballast masses (interlocking of ballast granules)",
    receptance="higher k_w lowers the point receptance below ~400 Hz and damps the 105 Hz substructure mode",
    time_history="smaller sleeper displacement, about the same sleeper-ballast force",
    settlement="more differential settlement near the transition",
    describe=lambda p: f"k_w = {p['k_w_n_per_m'] / 1e6:.0f} MN/m, c_w = {p['c_w_ns_per_m'] / 1e3:.0f} kNs/m",
    magnitude_key="k_w_n_per_m",
    track_2d=track_2d,
    refused_in_3d=True,
    in_3d="a 2D-model device (springs between the ballast masses); in the 3D continuum the ballast's shear "
          "stiffness (G = E / 2(1 + nu) of materials3d) couples neighbouring sleepers already: fit the ballast "
          "modulus instead",
    propose=propose, cost_rank=6,
))
