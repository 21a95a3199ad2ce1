"""A smooth dip in the rail level."""

from __future__ import annotations

import numpy as np

from tz3d.effects.proposals import Proposal, scaled, sensor_sleepers
from tz3d.layout import build_layout
from tz3d.params import Effect
from tz3d.params.contract import EffectKind, KeySpec, register


def irregularity(p: dict) -> tuple[str, tuple]:
    return "rail_dips", (p["center_x_m"], p["length_m"], p["depth_m"])


def propose(site, bundle):
    """Short (weld) and long dips over the sensors' span; theta = (centre [m], length [m],
    depth [mm])."""
    lay = build_layout(site)
    xs = [lay.sleeper_position(s) for s in sensor_sleepers(bundle)]
    lo = max(lay.x_start + 3.0, min(xs) - 2.4)
    hi = min(lay.x_end - 8.0, max(xs) + 2.4)

    def build(th: np.ndarray):
        return Effect("rail_irregularity", {"center_x_m": float(th[0]), "length_m": float(th[1]),
                                            "depth_m": float(th[2]) * 1e-3})

    # short (weld) and long dips excite different frequencies; a short dip's signature changes
    # character within half a bay (unloading or impact over the sensor), so its positions are a
    # quarter bay apart, a long one's half a bay
    out = []
    bay = site.layout.sleeper_spacing_m
    for length, step in ((0.6, bay / 4), (1.8, bay / 2)):
        for xc in np.arange(lo, hi + 1e-9, step):
            th0 = np.array([xc, length, 1.0])
            out.append(Proposal(f"x {xc:.2f} m, {length:g} m long", build, th0,
                                np.array([xc - step, 0.3, -10.0]), np.array([xc + step, 6.0, 10.0]),
                                (th0,), (-6.0, 6.0), scaled(th0, 2), family=f"x {xc:.2f}"))
    return out


KIND = register(EffectKind(
    name="rail_irregularity",
    keys={"center_x_m": KeySpec("m", -1e4, 1e4, "float", "centre of the dip along the track"),
          "length_m": KeySpec("m", 0.05, 50.0, "float", "length of the cosine-shaped dip"),
          "depth_m": KeySpec("m", -0.01, 0.01, "float", "depth of the dip, positive downward")},
    meaning="a smooth (cosine-shaped) dip in the rail level, positive depth downward",
    receptance="none (a geometry defect, the unloaded track is unchanged)",
    time_history="a wheel-rail force excursion (unloading then impact) as each wheel crosses the dip, larger "
                  "moments and sleeper forces right after it",
    settlement="a local settlement peak behind the dip that deepens it",
    describe=lambda p: (f"dip of {p['depth_m'] * 1e3:.2f} mm over {p['length_m']:.2f} m centred at "
                        f"x = {p['center_x_m']:.2f} m"),
    magnitude_key="depth_m",
    location=lambda p: f"x {p['center_x_m']:.2f} m, {p['length_m']:.2f} m long",
    irregularity=irregularity, level="rail",
    in_3d="the wheel-rail contact penetration, as in 2D (the vehicle and contact code is shared)",
    channels=("time_history",), propose=propose, repeatable=True, cost_rank=0,
    near=lambda f, t, L: abs(f["center_x_m"] - t["center_x_m"]) <= L,
))
