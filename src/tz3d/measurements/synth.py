"""Synthetic measurement bundles from tz3d's own model, made to differ from the diagnosing
model the way field data does (no "inverse crime"): nominal parameters perturbed within their
uncertainty, a finer time step, an arbitrary time origin, spread bands and noise. The hidden
effects and the perturbations go to ``truth.toml`` (for tests only).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w

from tz3d.measurements.bundle import SCHEMA
from tz3d.params import Effect, Site
from tz3d.results.io import atomic_write_bytes

# the uncertain nominal parameters (source Table 4 and the slab's pad and foundation data)
NUISANCE = (
    ("ballasted", "rail_pad_stiffness_n_per_m"), ("ballasted", "rail_pad_damping_ns_per_m"),
    ("ballasted", "ballast_stiffness_n_per_m"), ("ballasted", "ballast_damping_ns_per_m"),
    ("ballasted", "ballast_mass_kg"), ("ballasted", "subgrade_stiffness_n_per_m"),
    ("ballasted", "subgrade_damping_ns_per_m"), ("ballasted", "shear_stiffness_n_per_m"),
    ("ballasted", "shear_damping_ns_per_m"), ("slab", "rail_pad_stiffness_n_per_m"),
    ("slab", "rail_pad_damping_ns_per_m"), ("slab", "foundation_bed_modulus_n_per_m3"),
    ("slab", "foundation_damping_ns_per_m2"),
)


@dataclass(frozen=True)
class ChannelSpec:
    id: str
    kind: str
    quantity: str | None = None
    location: dict | None = None
    excitation: dict | None = None
    response: dict | None = None


def default_channels(sensor_sleepers=(2, 5, 11, 20), settlement_sleepers=(5, 11),
                     ballasted_hammer: int = 25, slab_hammer: int = -16) -> list[ChannelSpec]:
    """Four receptances, displacement and bending moment at the sensor sleepers, settlement."""
    out = []
    for name, s in (("ballasted", ballasted_hammer), ("slab", slab_hammer)):
        exc = {"sleeper": s, "at": "midspan"}
        out.append(ChannelSpec(f"rec-{name}-point", "receptance", excitation=exc, response=exc))
        out.append(ChannelSpec(f"rec-{name}-cross", "receptance", excitation=exc,
                               response={"sleeper": s, "at": "railseat"}))
    for s in sensor_sleepers:
        out.append(ChannelSpec(f"disp-s{s}", "time_history", "sleeper_displacement", {"sleeper": s}))
        out.append(ChannelSpec(f"moment-s{s}", "time_history", "rail_bending_moment", {"sleeper": s, "at": "railseat"}))
    for s in settlement_sleepers:
        out.append(ChannelSpec(f"settle-s{s}", "settlement", location={"sleeper": s}))
    return out


def perturbed(site: Site, rng: np.random.Generator, spread: float) -> tuple[Site, dict[str, float]]:
    """Nominal parameters times independent factors uniform in [1 - spread, 1 + spread]."""
    factors: dict[str, float] = {}
    changes: dict[str, dict] = {}
    for section, key in NUISANCE:
        nominal = getattr(getattr(site, section), key)
        if nominal == 0:
            continue
        f = float(rng.uniform(1 - spread, 1 + spread))
        factors[f"{section}.{key}"] = f
        changes.setdefault(section, {})[key] = nominal * f
    return site.replace(**changes), factors


def _csv(header: list[str], cols: list[np.ndarray]) -> bytes:
    buf = io.StringIO()
    buf.write(",".join(header) + "\n")
    for row in zip(*cols, strict=True):
        buf.write(",".join(f"{v:.10g}" for v in row) + "\n")
    return buf.getvalue().encode()


def synthesize(site: Site, effects: list[Effect], out: Path, *, noise: float = 0.03, seed: int = 0,
               channels: list[ChannelSpec] | None = None, parameter_spread: float = 0.2,
               dt: float = 2.5e-4, sample_dt: float = 1e-3, settlement_mgt=(0.5, 1, 2, 4, 8, 12),
               name: str = "synthetic transition") -> Path:
    """Write a bundle folder ``out`` (bundle.toml, one CSV per channel, truth.toml)."""
    from tz3d.settlement import accumulate_settlement
    from tz3d.simulate import compute_receptance, simulate_passby

    rng = np.random.default_rng(seed)
    channels = default_channels() if channels is None else channels
    truth_site, factors = perturbed(site, rng, parameter_spread)
    truth_site = truth_site.with_effects(*effects)
    out = Path(out)
    files: dict[str, bytes] = {}
    tables = []

    # receptances: hammer tests on the unloaded track, 1-500 Hz, multiplicative noise
    rec = [c for c in channels if c.kind == "receptance"]
    recs: dict[tuple, object] = {}
    for c in rec:
        key = (c.excitation["sleeper"], c.excitation["at"])
        if key not in recs:
            recs[key] = compute_receptance(truth_site, c.excitation["sleeper"], excitation=c.excitation["at"])
        ds = recs[key]
        resp = "point" if c.response == c.excitation else (
            "cross_railseat" if c.response["at"] == "railseat" else "midspan")
        f = ds.frequency.values
        mag = ds.receptance_magnitude.sel(response=resp).values * np.exp(noise * rng.standard_normal(f.size))
        coh = np.clip(1 - 0.5 * np.exp(-f / 10.0), 0, 1)
        files[f"{c.id}.csv"] = _csv(["frequency_hz", "magnitude_m_per_n", "coherence"], [f, mag, coh])
        tables.append({"id": c.id, "kind": "receptance", "file": f"{c.id}.csv", "excitation": c.excitation,
                       "response": c.response, "valid_hz": [20.0, 500.0]})

    # time histories: one passage at a finer step, decimated, shifted origin, spread and noise
    th = [c for c in channels if c.kind == "time_history"]
    if th:
        from tz3d.compare.predict import model_time_history

        ds = simulate_passby(truth_site, dt=dt)
        step = max(1, round(sample_dt / dt))
        t = ds.time.values[::step]
        origin = float(rng.uniform(-0.5, 0.5))
        for c in th:
            y = model_time_history(ds, c, _layout(truth_site))[::step]
            span = float(np.ptp(y)) or 1.0
            value = y + noise * span * rng.standard_normal(y.size)
            spread = 0.05 * span + 0.05 * np.abs(y - y[0])  # wagon-to-wagon variability
            files[f"{c.id}.csv"] = _csv(["time_s", "value", "low", "high"],
                                        [t - origin, value, value - spread, value + spread])
            tables.append({"id": c.id, "kind": "time_history", "quantity": c.quantity,
                           "location": c.location, "file": f"{c.id}.csv"})

    st = [c for c in channels if c.kind == "settlement"]
    if st:
        traffic = np.asarray(settlement_mgt, dtype=float)
        sds = accumulate_settlement(truth_site, float(traffic.max()))
        for c in st:
            y = sds.settlement.sel(sleeper=c.location["sleeper"]).interp(traffic_mgt=traffic).values
            y = y + noise * float(np.max(np.abs(y)) or 1e-3) * rng.standard_normal(y.size)
            files[f"{c.id}.csv"] = _csv(["traffic_mgt", "settlement_m"], [traffic, y])
            tables.append({"id": c.id, "kind": "settlement", "location": c.location, "file": f"{c.id}.csv"})

    manifest = {"schema": SCHEMA,
                "site": {"name": name, "sleeper_spacing_m": site.layout.sleeper_spacing_m,
                         "notes": "synthetic bundle made by tz3d synth"},
                "train": {"speed_m_per_s": site.vehicle.speed_m_per_s, "axle_load_kg": site.vehicle.axle_load_kg},
                "channels": tables}
    truth = {"effects": [e.to_dict() for e in effects], "noise": noise, "seed": seed,
             "parameter_factors": factors, "time_step_s": dt, "sample_step_s": sample_dt}
    for fname, data in files.items():
        atomic_write_bytes(out / fname, data)
    atomic_write_bytes(out / "truth.toml", tomli_w.dumps(truth).encode())
    atomic_write_bytes(out / "bundle.toml", tomli_w.dumps(manifest).encode())
    return out


def _layout(site: Site):
    from tz3d.layout import build_layout

    return build_layout(site)
