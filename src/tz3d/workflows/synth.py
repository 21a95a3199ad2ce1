"""Synthetic measurement bundles, made to differ from the diagnosing model the way field data
does (no "inverse crime"): nominal parameters perturbed within their uncertainty, a finer time
step, an arbitrary time origin, spread bands and noise. The hidden effects and the
perturbations go to ``truth.toml`` (for tests only).

The forms of the generating model:

- ``form="same"``: tz3d's 2D model itself, white noise (quick checks of the machinery);
- ``form="independent"`` (the acceptance suite): a 2D model that differs in *form* from the one
  that fits it: rail beams twice as fine, clamped rail ends, stiffness-proportional Rayleigh
  damping on top of the discrete dampers, a numerically dissipative Newmark integrator, the
  parameters a diagnosis does not fit (rail, sleeper, slab beams and block pads, vehicle
  masses and suspension) perturbed by up to 10 %, and noise that is not white: low-pass
  coloured noise, a slow drift, a sensor zero offset and a few outliers in time histories;
  frequency-correlated errors, more scatter where the coherence is low, and outliers in
  receptances;
- ``form="timoshenko"``: the independent form with a model that differs further: a Timoshenko
  rail (shear-flexible, kappa G A of a UIC60 rail) and the slab's top blocks joined into one
  continuous slab beam;
- ``form="3d"``: the 3D solid-FE model (mesh ``solid3d.mesh_size_m``, its own time step) with
  the independent form's noise: data for the 3D stage of a diagnosis (``diagnose --model 3d``)
  and a 2D diagnosis that must work across model forms (settlement channels, if asked for,
  still come from the 2D loop).
"""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w

from tz3d.compare.predict import model_time_history
from tz3d.layout import build_layout
from tz3d.measurements.bundle import SCHEMA
from tz3d.params import Effect, Site
from tz3d.params.site import NUISANCE
from tz3d.results.io import atomic_write_bytes
from tz3d.settlement import accumulate_settlement
from tz3d.simulate import assemble, compute_receptance, simulate_passby
from tz3d.track2d import assemble_track_2d

LOGGER = logging.getLogger("tz3d.synth")

# parameters no diagnosis fits (perturbed by the independent form, never fitted back)
UNFITTED = (
    ("rail", "bending_stiffness_n_m2"), ("rail", "mass_per_length_kg_per_m"), ("ballasted", "sleeper_mass_kg"),
    ("slab", "top_block_bending_stiffness_n_m2"), ("slab", "top_block_mass_per_length_kg_per_m"),
    ("slab", "block_pad_bed_modulus_n_per_m3"), ("slab", "base_slab_bending_stiffness_n_m2"),
    ("slab", "base_slab_mass_per_length_kg_per_m"), ("vehicle", "wheel_mass_kg"), ("vehicle", "bogie_mass_kg"),
    ("vehicle", "primary_stiffness_n_per_m"), ("vehicle", "primary_damping_ns_per_m"),
)
UNFITTED_SPREAD = 0.1
# the independent form's discretisation, boundary, damping and integrator
INDEPENDENT_FORM = {"layout": {"elements_per_bay": 8, "rail_end_condition": "clamped"},
                    "analysis": {"newmark_beta": 0.3025, "newmark_gamma": 0.6}}
RAYLEIGH_BETA_S = 2e-5  # stiffness-proportional damping added to C (zeta = pi f beta: 0.6 % at 100 Hz)
# the Timoshenko form's rail: kappa G A of a UIC60 rail (A 7.69e-3 m^2, G 80.8 GPa, kappa 0.4)
RAIL_SHEAR_STIFFNESS_N = 0.4 * 80.8e9 * 7.69e-3
FORMS = ("same", "independent", "timoshenko", "3d")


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


def hammer_test(sleeper: int) -> ChannelSpec:
    """A point receptance over a ballasted sleeper's rail seat (unloaded track): what
    compare/decide.py names when it would separate two explanations there."""
    point = {"sleeper": sleeper, "at": "railseat"}
    return ChannelSpec(f"rec-s{sleeper}-point", "receptance", excitation=point, response=point)


def perturbed(site: Site, rng: np.random.Generator, spread: float,
              keys: tuple[tuple[str, str], ...] = NUISANCE) -> tuple[Site, dict[str, float]]:
    """Nominal parameters times independent factors uniform in [1 - spread, 1 + spread]."""
    factors: dict[str, float] = {}
    changes: dict[str, dict] = {}
    for section, key in keys:
        nominal = getattr(getattr(site, section), key)
        if nominal == 0:
            continue
        f = float(rng.uniform(1 - spread, 1 + spread))
        factors[f"{section}.{key}"] = f
        changes.setdefault(section, {})[key] = nominal * f
    return site.replace(**changes), factors


def independent_system(site: Site, timoshenko: bool = False):
    """The independent form's 2D track system: finer rail, clamped ends (from the site) and
    stiffness-proportional Rayleigh damping added to the discrete dampers; ``timoshenko``: a
    Timoshenko rail and a continuous top slab as well (the Timoshenko form)."""
    import dataclasses

    system = assemble_track_2d(site, rail_shear_stiffness_n=RAIL_SHEAR_STIFFNESS_N if timoshenko else None,
                               continuous_top_slab=timoshenko)
    return dataclasses.replace(system, C=(system.C + RAYLEIGH_BETA_S * system.K).tocsc())


def coloured_noise(rng: np.random.Generator, n: int, dt: float, corner_hz: float) -> np.ndarray:
    """Unit-variance noise low-passed by a first-order filter at ``corner_hz`` (AR(1))."""
    rho = float(np.exp(-2 * np.pi * corner_hz * dt))
    e = rng.standard_normal(n)
    out = np.empty(n)
    out[0] = e[0]
    for i in range(1, n):
        out[i] = rho * out[i - 1] + np.sqrt(1 - rho**2) * e[i]
    return out


def field_like_time_noise(rng: np.random.Generator, t: np.ndarray, span: float, noise: float) -> np.ndarray:
    """Non-white sensor error: half white, half coloured (40-120 Hz corner), a slow drift over the
    record (up to 2 % of the range), a zero offset (up to 3 %) and outliers (0.2 % of the
    samples, 6-10 times the noise)."""
    dt = float(np.median(np.diff(t)))
    n = t.size
    err = noise * span * (np.sqrt(0.5) * rng.standard_normal(n)
                          + np.sqrt(0.5) * coloured_noise(rng, n, dt, rng.uniform(40, 120)))
    tau = (t - t[0]) / max(t[-1] - t[0], dt)
    err += span * rng.uniform(-0.02, 0.02) * (tau + 0.5 * np.sin(2 * np.pi * rng.uniform(0.5, 2) * tau))
    err += span * rng.uniform(-0.03, 0.03)
    k = rng.choice(n, size=max(1, n // 500), replace=False)
    err[k] += noise * span * rng.uniform(6, 10, k.size) * rng.choice([-1, 1], k.size)
    return err


def field_like_receptance_factor(rng: np.random.Generator, f: np.ndarray, coherence: np.ndarray,
                                 noise: float) -> np.ndarray:
    """Multiplicative receptance error: white and frequency-correlated (over ~8 Hz) log errors,
    larger where the coherence is low, and two outliers."""
    from scipy.ndimage import gaussian_filter1d

    df = float(np.median(np.diff(f)))
    smooth = gaussian_filter1d(rng.standard_normal(f.size), 8.0 / df)
    smooth /= np.std(smooth) or 1.0
    scale = noise * (1 + 2 * (1 - coherence))
    loge = scale * (np.sqrt(0.5) * rng.standard_normal(f.size) + np.sqrt(0.5) * smooth)
    k = rng.choice(f.size, size=2, replace=False)
    loge[k] += noise * rng.uniform(6, 10, 2) * rng.choice([-1, 1], 2)
    return np.exp(loge)


def _csv(header: list[str], cols: list[np.ndarray]) -> bytes:
    buf = io.StringIO()
    buf.write(",".join(header) + "\n")
    for row in zip(*cols, strict=True):
        buf.write(",".join(f"{v:.10g}" for v in row) + "\n")
    return buf.getvalue().encode()


def synthesize(site: Site, effects: list[Effect], out: Path, *, noise: float = 0.03, seed: int = 0,
               channels: list[ChannelSpec] | None = None, parameter_spread: float = 0.2,
               dt: float = 2.5e-4, sample_dt: float = 1e-3, settlement_mgt=(0.5, 1, 2, 4, 8, 12),
               name: str = "synthetic transition", form: str = "same", replace: bool = False,
               added: list[ChannelSpec] | None = None) -> Path:
    """Write a bundle folder ``out`` (bundle.toml, one CSV per channel, truth.toml); with
    ``replace``, files of an earlier bundle there that this one does not write are removed.

    ``added``: measurements made later at the same site (receptances or time histories of the
    same passage), written after ``channels`` with noise drawn after theirs, so that the bundle
    of ``channels`` is the one the same seed gives without them, value for value."""
    if form not in FORMS:
        raise ValueError(f"form {form!r}: allowed {', '.join(FORMS)}")
    independent = form != "same"  # the other forms: the independent form's noise
    rng = np.random.default_rng(seed)
    channels = default_channels() if channels is None else channels
    truth_site, factors = perturbed(site, rng, parameter_spread)
    unfitted: dict[str, float] = {}
    if form in ("independent", "timoshenko"):
        truth_site, unfitted = perturbed(truth_site.replace(**INDEPENDENT_FORM), rng, UNFITTED_SPREAD, UNFITTED)
    truth_site = truth_site.with_effects(*effects)
    model = "3d" if form == "3d" else "2d"
    if form == "3d":
        system = assemble(truth_site, "3d")
        dt = truth_site.solid3d.time_step_s  # the 3D model's own step; sampled at least that coarsely
        sample_dt = max(sample_dt, dt)
    else:
        system = independent_system(truth_site, form == "timoshenko") if independent else None
    out = Path(out)
    files: dict[str, bytes] = {}
    tables = []

    # receptances: hammer tests on the unloaded track, 1-500 Hz, multiplicative noise
    added = list(added or [])
    rec = [c for c in channels if c.kind == "receptance"]
    recs: dict[tuple, object] = {}
    LOGGER.info(f"synth: {len(channels) + len(added)} channels, {form} form; receptances ...")
    def transfer_of(c) -> tuple[int, str] | None:  # a response at another sleeper than the hammer's
        return None if c.response["sleeper"] == c.excitation["sleeper"] else (c.response["sleeper"], c.response["at"])

    def receptance_channel(c, rec) -> None:
        key = (c.excitation["sleeper"], c.excitation["at"])
        if key not in recs:
            transfer = tuple(sorted({t for r in rec if (r.excitation["sleeper"], r.excitation["at"]) == key
                                     and (t := transfer_of(r)) is not None}))
            recs[key] = compute_receptance(truth_site, c.excitation["sleeper"], model, excitation=c.excitation["at"],
                                           system=system, transfer=transfer)
        ds = recs[key]
        far = transfer_of(c)
        resp = "point" if c.response == c.excitation else (
            f"{far[1]}_s{far[0]}" if far else "cross_railseat" if c.response["at"] == "railseat" else "midspan")
        f = ds.frequency.values
        coh = np.clip(1 - 0.5 * np.exp(-f / 10.0), 0, 1)
        error = field_like_receptance_factor(rng, f, coh, noise) if independent else \
            np.exp(noise * rng.standard_normal(f.size))
        mag = ds.receptance_magnitude.sel(response=resp).values * error
        files[f"{c.id}.csv"] = _csv(["frequency_hz", "magnitude_m_per_n", "coherence"], [f, mag, coh])
        tables.append({"id": c.id, "kind": "receptance", "file": f"{c.id}.csv", "excitation": c.excitation,
                       "response": c.response, "valid_hz": [20.0, 500.0]})

    for c in rec:
        receptance_channel(c, rec)

    # time histories: one passage at a finer step, decimated, shifted origin, spread and noise
    th = [c for c in channels if c.kind == "time_history"]
    th_added = [c for c in added if c.kind == "time_history"]
    origin = None  # the record's time origin: drawn with the first time histories written
    if th or th_added:
        LOGGER.info(f"synth: pass-by at {dt * 1e3:g} ms for {len(th) + len(th_added)} time histories ...")
        ds = simulate_passby(truth_site, model, dt=dt, system=system)
        step = max(1, round(sample_dt / dt))
        t = ds.time.values[::step]
        if th:
            origin = float(rng.uniform(-0.5, 0.5))

    def time_history_channel(c) -> None:
        y = model_time_history(ds, c, _layout(truth_site))[::step]
        span = float(np.ptp(y)) or 1.0
        value = y + (field_like_time_noise(rng, t, span, noise) if independent
                     else noise * span * rng.standard_normal(y.size))
        spread = 0.05 * span + 0.05 * np.abs(y - y[0])  # wagon-to-wagon variability
        files[f"{c.id}.csv"] = _csv(["time_s", "value", "low", "high"],
                                    [t - origin, value, value - spread, value + spread])
        tables.append({"id": c.id, "kind": "time_history", "quantity": c.quantity,
                       "location": c.location, "file": f"{c.id}.csv"})

    for c in th:
        time_history_channel(c)

    st = [c for c in channels if c.kind == "settlement"]
    if st:
        traffic = np.asarray(settlement_mgt, dtype=float)
        LOGGER.info(f"synth: settlement loop to {traffic.max():g} MGT for {len(st)} channels ...")
        sds = accumulate_settlement(truth_site, float(traffic.max()))
        for c in st:
            y = sds.settlement.sel(sleeper=c.location["sleeper"]).interp(traffic_mgt=traffic).values
            y = y + noise * float(np.max(np.abs(y)) or 1e-3) * rng.standard_normal(y.size)
            files[f"{c.id}.csv"] = _csv(["traffic_mgt", "settlement_m"], [traffic, y])
            tables.append({"id": c.id, "kind": "settlement", "location": c.location, "file": f"{c.id}.csv"})

    # measurements made later: after every channel above, so that their noise is drawn last
    rec_added = [c for c in added if c.kind == "receptance"]
    if th_added and origin is None:
        origin = float(rng.uniform(-0.5, 0.5))
    for c in added:
        if c.kind == "receptance":
            receptance_channel(c, rec_added)
        elif c.kind == "time_history":
            time_history_channel(c)
        else:
            raise ValueError(f"added channel {c.id!r}: kind {c.kind!r}; allowed: receptance, time_history")

    manifest = {"schema": SCHEMA,
                "site": {"name": name, "sleeper_spacing_m": site.layout.sleeper_spacing_m,
                         "notes": "synthetic bundle made by tz3d synth"},
                "train": {"speed_m_per_s": site.vehicle.speed_m_per_s, "axle_load_kg": site.vehicle.axle_load_kg},
                "channels": tables}
    truth = {"effects": [e.to_dict() for e in effects], "noise": noise, "seed": seed, "form": form,
             "parameter_factors": factors, "unfitted_factors": unfitted, "time_step_s": dt,
             "sample_step_s": sample_dt}
    if replace and out.is_dir():
        keep = {*files, "truth.toml", "bundle.toml"}
        for old in out.iterdir():
            if old.is_file() and old.name not in keep and old.suffix in (".csv", ".toml"):
                old.unlink()
    for fname, data in files.items():
        atomic_write_bytes(out / fname, data)
    atomic_write_bytes(out / "truth.toml", tomli_w.dumps(truth).encode())
    atomic_write_bytes(out / "bundle.toml", tomli_w.dumps(manifest).encode())
    return out


def _layout(site: Site):
    return build_layout(site)
