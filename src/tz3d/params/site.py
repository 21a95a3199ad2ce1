"""The site: everything a tz3d model needs, as frozen, validated dataclasses.

Defaults are the source's calibrated data (docs/assumptions.md says where a choice was
made). SI units everywhere; the unit of each field is in its metadata and in docs/site.md.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tz3d.params.effects import Effect, parse_effect
from tz3d.params.fields import SiteError, build_section, choice, quantity, section_to_dict
from tz3d.params.solid import Materials3D, Settlement3D, Solid3D
from tz3d.results.io import atomic_write_bytes

G = 9.81
AXLES_PER_VEHICLE = 4  # the modelled vehicle: two bogies of two wheelsets (vehicle/bogies.py)


@dataclass(frozen=True)
class Layout:
    """Sleeper / rail-seat layout along the track (x = 0 at the transition)."""
    sleeper_spacing_m: float = quantity(0.6, "m", "uniform sleeper and rail-seat spacing", low=0.3, high=1.0)
    ballasted_length_m: float = quantity(28.8, "m", "ballasted track length (x > 0)", low=1.0, high=500.0)
    slab_length_m: float = quantity(19.2, "m", "slab track length (x < 0); 4 modules of 4.8 m", low=0.0, high=500.0)
    elements_per_bay: int = quantity(4, "-", "rail beam elements per sleeper bay", low=1, high=32)
    slab_module_length_m: float = quantity(4.8, "m", "3MB module length", low=0.6, high=20.0)
    blocks_per_module: int = quantity(4, "-", "precast top blocks per module and rail line", low=1, high=16)
    rail_end_condition: str = choice(
        "symmetric", ("symmetric", "clamped"),
        "rail ends (at midspan): 'symmetric' fixes the slope only (an infinite periodic track "
        "under gravity), 'clamped' also fixes w (hangs the end sleepers under gravity)")


@dataclass(frozen=True)
class Rail:
    """The rail (one rail line of the half track), Euler-Bernoulli beam."""
    bending_stiffness_n_m2: float = quantity(6.4e6, "N m^2", "EI of one rail", low=0, low_open=True)
    mass_per_length_kg_per_m: float = quantity(60.0, "kg/m", "rail mass per length", low=0, low_open=True)


@dataclass(frozen=True)
class Ballasted:
    """Ballasted side: rail pad, rigid sleeper and the seven-parameter substructure (per sleeper)."""
    rail_pad_stiffness_n_per_m: float = quantity(110e6, "N/m", "rail pad k_rp", low=0, low_open=True)
    rail_pad_damping_ns_per_m: float = quantity(15e3, "N s/m", "rail pad c_rp", low=0)
    sleeper_mass_kg: float = quantity(150.0, "kg", "half-sleeper mass m_s", low=0, low_open=True)
    ballast_stiffness_n_per_m: float = quantity(
        50e6, "N/m", "k_b, ballast spring (bilinear: zero while the void is open); 50 MN/m is "
        "ballast (75 MN/m) with the site's USP (157 MN/m) in series", low=0, low_open=True)
    ballast_damping_ns_per_m: float = quantity(30e3, "N s/m", "c_b", low=0)
    ballast_mass_kg: float = quantity(300.0, "kg", "m_b (may include part of the subgrade)", low=0, low_open=True)
    shear_stiffness_n_per_m: float = quantity(120e6, "N/m", "k_w between adjacent ballast masses", low=0)
    shear_damping_ns_per_m: float = quantity(90e3, "N s/m", "c_w between adjacent ballast masses", low=0)
    subgrade_stiffness_n_per_m: float = quantity(40e6, "N/m", "k_sb, ballast mass to ground", low=0, low_open=True)
    subgrade_damping_ns_per_m: float = quantity(160e3, "N s/m", "c_sb", low=0)


@dataclass(frozen=True)
class Slab:
    """3MB slab side: top blocks on block pads on a continuous base slab on a Winkler bed."""
    rail_pad_stiffness_n_per_m: float = quantity(30e6, "N/m", "rail pad on slab (tuned value)", low=0, low_open=True)
    rail_pad_damping_ns_per_m: float = quantity(15e3, "N s/m", "rail pad damping on slab (tuned)", low=0)
    top_block_bending_stiffness_n_m2: float = quantity(11e6, "N m^2", "top block EI", low=0, low_open=True)
    top_block_mass_per_length_kg_per_m: float = quantity(275.0, "kg/m", "top block mass per length", low=0, low_open=True)
    top_block_width_m: float = quantity(0.55, "m", "top block width b (block pad width)", low=0, low_open=True)
    block_pad_bed_modulus_n_per_m3: float = quantity(0.17e9, "N/m^3", "block pad bed modulus", low=0, low_open=True)
    block_pad_damping_ns_per_m2: float = quantity(50e3, "N s/m^2", "block pad damping per metre of block", low=0)
    base_slab_bending_stiffness_n_m2: float = quantity(23.45e6, "N m^2", "base slab EI (per rail line)", low=0, low_open=True)
    base_slab_mass_per_length_kg_per_m: float = quantity(375.0, "kg/m", "base slab mass per length", low=0, low_open=True)
    base_slab_width_m: float = quantity(0.6, "m", "base slab width b", low=0, low_open=True)
    foundation_bed_modulus_n_per_m3: float = quantity(20e6, "N/m^3", "Winkler bed modulus (tuned value)", low=0, low_open=True)
    foundation_damping_ns_per_m2: float = quantity(10e3, "N s/m^2", "Winkler damping per metre of slab", low=0)
    foundation_mass_kg_per_m: float = quantity(
        0.0, "kg/m", "soil mass moving in phase with the base slab, per metre (inertia only, its weight is the "
        "soil's own): the added mass of a lumped half-space model, which lets the bed be stiff enough for the "
        "continuum's static support and still resonate as low as the slab receptance does; 0 = the source's "
        "massless Winkler bed (docs/assumptions.md, 'Slab side')", low=0)


@dataclass(frozen=True)
class Vehicle:
    """Two bogies of two adjacent wagons, half vehicle (one rail)."""
    speed_m_per_s: float = quantity(60 / 3.6, "m/s", "train speed (towards the slab side)", low=0, high=100, low_open=True)
    axle_load_kg: float = quantity(31500.0, "kg", "static axle load", low=0, high=60000, low_open=True)
    wheel_mass_kg: float = quantity(1341.0, "kg", "unsprung mass per wheel of the half model", low=0, low_open=True)
    bogie_mass_kg: float = quantity(800.0, "kg", "bogie frame mass (half model)", low=0, low_open=True)
    bogie_pitch_inertia_kg_m2: float = quantity(730.0, "kg m^2", "bogie frame pitch inertia", low=0, low_open=True)
    primary_stiffness_n_per_m: float = quantity(30e6, "N/m", "primary suspension k1 per wheel", low=0, low_open=True)
    primary_damping_ns_per_m: float = quantity(70e3, "N s/m", "primary suspension c1 per wheel", low=0)
    wheelbase_m: float = quantity(1.78, "m", "wheelbase of one bogie", low=0.5, high=5)
    bogie_gap_m: float = quantity(1.74, "m", "distance between the adjacent wheelsets of the two bogies", low=0.5, high=30)
    hertz_constant_n_per_m1_5: float = quantity(
        4.85e10, "N/m^1.5", "C_H in F = C_H d^1.5; default gives 1.07e3 kN/mm linearised at 31.5 t",
        low=0, low_open=True)
    contact_law: str = choice("hertz", ("hertz", "linear"),
                              "wheel-rail contact: nonlinear Hertz (default, both models) or linearised "
                              "F = k_H <d>+ with linear_contact_stiffness_n_per_m; both allow loss of contact")
    linear_contact_stiffness_n_per_m: float = quantity(1.07e9, "N/m", "k_H of the linearised contact (the source's 3D "
                                                       "1.07e3 kN/mm)", low=0, low_open=True)


@dataclass(frozen=True)
class Analysis:
    """Time integration of the pass-by and the receptance sweep."""
    time_step_s: float = quantity(5e-4, "s", "Newmark time step of the pass-by", low=1e-6, high=0.01)
    lead_in_m: float = quantity(3.0, "m", "distance from the rail end to the rear wheel at the start", low=0.3, high=100)
    lead_out_m: float = quantity(3.0, "m", "distance from the leading wheel to the far rail end at the end", low=0.3, high=100)
    newmark_beta: float = quantity(0.25, "-", "Newmark beta (0.25 = average acceleration)", low=0, high=0.5, low_open=True)
    newmark_gamma: float = quantity(0.5, "-", "Newmark gamma", low=0.5, high=1.0)
    spectral_radius_infinity: float = quantity(
        1.0, "-", "generalised-alpha (Chung and Hulbert) for the 2D pass-by (the 3D model's: "
        "solid3d.spectral_radius_infinity): the spectral radius at infinite frequency, i.e. how much "
        "of a mode far above 1 / time step survives a step. 1 = average acceleration (no numerical damping, "
        "Newmark with the two keys above); below 1 the high modes that contact switching excites are damped and "
        "beta, gamma follow from it (leave those two at 0.25, 0.5); 0.8-0.9 is usual", low=0.0, high=1.0)
    settlement_time_step_s: float = quantity(
        1e-3, "s", "time step of the pass-bys inside the settlement loop (peak forces converge to "
        "0.01 % at 1 ms, see docs/assumptions.md)", low=1e-6, high=0.01)
    receptance_min_hz: float = quantity(1.0, "Hz", "receptance sweep start", low=0, low_open=True)
    receptance_max_hz: float = quantity(500.0, "Hz", "receptance sweep end", low=0, high=5000, low_open=True)
    receptance_step_hz: float = quantity(1.0, "Hz", "receptance sweep step", low=0, low_open=True)


@dataclass(frozen=True)
class Settlement:
    """Threshold settlement model, Eqs. 7-9, and the long-term loop."""
    alpha_m_per_cycle: tuple = field(
        default=(0.02e-3 / 1e5,), metadata={"unit": "m", "doc": "alpha_k per load cycle (0.02 mm per 1e5 cycles)",
                                            "low": 0.0, "high": 1.0})
    beta: tuple = field(default=(2.8,), metadata={"unit": "-", "doc": "beta_k exponents", "low": 0.1, "high": 10.0})
    reference_force_n: float = quantity(1e3, "N", "F0", low=0, low_open=True)
    threshold_initial_n: float = quantity(35e3, "N", "F_th,0 virgin threshold", low=0)
    threshold_final_n: float = quantity(90e3, "N", "F_th,inf consolidated threshold", low=0)
    hardening_rate_per_m: float = quantity(110.0, "1/m", "gamma (0.11 1/mm)", low=0)
    max_cycles_per_step: float = quantity(1e5, "cycles", "extrapolation length of one step", low=1, low_open=False)
    max_increment_m: float = quantity(0.2e-3, "m", "cap on any sleeper's settlement in one step", low=0, high=0.01, low_open=True)
    cycles_per_mgt: float = quantity(0.0, "cycles/MGT", "load cycles (axle passages) per MGT; 0 = 1e6 t / axle load", low=0)


SECTIONS: dict[str, type] = {
    "layout": Layout, "rail": Rail, "ballasted": Ballasted, "slab": Slab,
    "vehicle": Vehicle, "analysis": Analysis, "settlement": Settlement,
    "solid3d": Solid3D, "materials3d": Materials3D, "settlement3d": Settlement3D,
}


@dataclass(frozen=True)
class Site:
    """A transition-zone site: layout, track, vehicle, analysis and settlement data, and effects."""
    name: str = "default (source calibrated data)"
    layout: Layout = field(default_factory=Layout)
    rail: Rail = field(default_factory=Rail)
    ballasted: Ballasted = field(default_factory=Ballasted)
    slab: Slab = field(default_factory=Slab)
    vehicle: Vehicle = field(default_factory=Vehicle)
    analysis: Analysis = field(default_factory=Analysis)
    settlement: Settlement = field(default_factory=Settlement)
    solid3d: Solid3D = field(default_factory=Solid3D)
    materials3d: Materials3D = field(default_factory=Materials3D)
    settlement3d: Settlement3D = field(default_factory=Settlement3D)
    effects: tuple[Effect, ...] = ()

    # --- derived quantities -------------------------------------------------
    @property
    def n_sleepers(self) -> int:
        return round(self.layout.ballasted_length_m / self.layout.sleeper_spacing_m)

    @property
    def n_railseats(self) -> int:
        return round(self.layout.slab_length_m / self.layout.sleeper_spacing_m)

    @property
    def wheel_load_n(self) -> float:
        """Static load of one wheel (half the axle load), N."""
        return 0.5 * self.vehicle.axle_load_kg * G

    @property
    def cycles_per_mgt(self) -> float:
        c = self.settlement.cycles_per_mgt
        return c if c > 0 else 1e9 / self.vehicle.axle_load_kg

    @property
    def vehicle_passages_per_mgt(self) -> float:
        """Passages of the modelled vehicle (its AXLES_PER_VEHICLE axles) per MGT: the 3D
        procedure's load cycles (one per vehicle passage, the source's Section 2.2.2)."""
        return self.cycles_per_mgt / AXLES_PER_VEHICLE

    # --- transformations ----------------------------------------------------
    def replace(self, **sections: Any) -> Site:
        """A copy with whole sections replaced or updated from dicts: ``replace(vehicle={...})``."""
        changes = {}
        for key, value in sections.items():
            if isinstance(value, dict):
                current = getattr(self, key)
                table = {**section_to_dict(current), **value}
                value = build_section(type(current), table, key)
            changes[key] = value
        return dataclasses.replace(self, **changes)

    def with_effects(self, *effects: Effect) -> Site:
        return dataclasses.replace(self, effects=self.effects + tuple(effects))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name}
        for key in SECTIONS:
            out[key] = section_to_dict(getattr(self, key))
        if self.effects:
            out["effects"] = [e.to_dict() for e in self.effects]
        return out

    def digest(self) -> str:
        """Stable digest of every input (used for caches and result metadata)."""
        blob = json.dumps(self.to_dict(), sort_keys=True, default=float)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def check_site(site: Site, where: str) -> Site:
    """Cross-field checks; ``where`` names the source (file) in errors."""
    lay = site.layout
    if lay.elements_per_bay % 2:
        raise SiteError(f"{where}: layout.elements_per_bay = {lay.elements_per_bay} must be even "
                        "(sleepers sit at mid-bay of the rail mesh)")
    for key, length in (("ballasted_length_m", lay.ballasted_length_m), ("slab_length_m", lay.slab_length_m)):
        n = length / lay.sleeper_spacing_m
        if abs(n - round(n)) > 1e-6:
            raise SiteError(f"{where}: layout.{key} = {length:g} m is not a whole number of sleeper "
                            f"spacings (layout.sleeper_spacing_m = {lay.sleeper_spacing_m:g} m)")
    if lay.slab_length_m > 0:
        block = lay.slab_module_length_m / lay.blocks_per_module
        nb = block / lay.sleeper_spacing_m
        if abs(nb - round(nb)) > 1e-6 or round(nb) < 1:
            raise SiteError(f"{where}: a top block ({block:g} m = layout.slab_module_length_m / "
                            f"layout.blocks_per_module) must carry a whole number of rail seats "
                            f"(spacing {lay.sleeper_spacing_m:g} m)")
        nblk = lay.slab_length_m / block
        if abs(nblk - round(nblk)) > 1e-6:
            raise SiteError(f"{where}: layout.slab_length_m = {lay.slab_length_m:g} m must be a whole "
                            f"number of top blocks ({block:g} m)")
    s = site.settlement
    if len(s.alpha_m_per_cycle) != len(s.beta):
        raise SiteError(f"{where}: settlement.alpha_m_per_cycle and settlement.beta need the same "
                        f"number of terms ({len(s.alpha_m_per_cycle)} vs {len(s.beta)})")
    if s.threshold_final_n < s.threshold_initial_n:
        raise SiteError(f"{where}: settlement.threshold_final_n ({s.threshold_final_n:g} N) must be >= "
                        f"settlement.threshold_initial_n ({s.threshold_initial_n:g} N)")
    a = site.analysis
    if a.receptance_max_hz <= a.receptance_min_hz:
        raise SiteError(f"{where}: analysis.receptance_max_hz must exceed analysis.receptance_min_hz")
    wheelset_span = 2 * site.vehicle.wheelbase_m + site.vehicle.bogie_gap_m
    if a.lead_in_m + a.lead_out_m + wheelset_span >= lay.ballasted_length_m + lay.slab_length_m:
        raise SiteError(f"{where}: the track ({lay.ballasted_length_m + lay.slab_length_m:g} m) is too short "
                        f"for the vehicle ({wheelset_span:g} m) plus analysis.lead_in_m and lead_out_m")
    so = site.solid3d
    half_block = site.slab.top_block_width_m / 2
    for ok, msg in (
        (so.sleeper_width_m < lay.sleeper_spacing_m,
         f"solid3d.sleeper_width_m = {so.sleeper_width_m:g} m must be less than layout.sleeper_spacing_m"),
        (so.rail_offset_m < so.sleeper_length_m / 2,
         f"solid3d.rail_offset_m = {so.rail_offset_m:g} m must lie on the sleeper (< sleeper_length_m / 2)"),
        (so.rail_offset_m - half_block > 0 and so.rail_offset_m + half_block < so.base_slab_half_width_m,
         "the top block (slab.top_block_width_m centred at solid3d.rail_offset_m) must lie on the base slab "
         "(0 < y < solid3d.base_slab_half_width_m)"),
        (max(so.sleeper_length_m / 2, so.base_slab_half_width_m) < so.lateral_extent_m,
         f"solid3d.lateral_extent_m = {so.lateral_extent_m:g} m must exceed the sleeper and base slab half widths"),
        (so.top_block_gap_m < lay.sleeper_spacing_m,
         "solid3d.top_block_gap_m must leave the rail seats on the top blocks"),
    ):
        if not ok:
            raise SiteError(f"{where}: {msg}")
    for i, e in enumerate(site.effects):
        for key in ("sleepers",):
            for sl in e.parameters.get(key, ()):
                if sl > site.n_sleepers:
                    raise SiteError(f"{where}: effects[{i}] ({e.kind}).sleepers contains {sl}; the "
                                    f"ballasted side has sleepers 1..{site.n_sleepers}")
    return site


def site_from_dict(data: dict, where: str = "<site>") -> Site:
    data = dict(data)
    allowed = ["name", *SECTIONS, "effects"]
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise SiteError(f"{where}: unknown key {unknown[0]!r}; allowed top-level keys: {', '.join(allowed)}")
    kwargs: dict[str, Any] = {}
    if "name" in data:
        kwargs["name"] = str(data["name"])
    for key, cls in SECTIONS.items():
        if key in data:
            kwargs[key] = build_section(cls, data[key], f"{where}: {key}")
    effects = data.get("effects", [])
    if not isinstance(effects, list):
        raise SiteError(f"{where}: effects must be an array of tables ([[effects]])")
    kwargs["effects"] = tuple(parse_effect(t, f"{where}: effects[{i}]") for i, t in enumerate(effects))
    return check_site(Site(**kwargs), where)


def load_site(path: str | os.PathLike | None) -> Site:
    """Read a site TOML file (``None`` gives the built-in default site)."""
    if path is None:
        return default_site()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8-sig"))
    except FileNotFoundError:
        raise SiteError(f"{path}: no such site file") from None
    except IsADirectoryError:
        raise SiteError(f"{path}: is a folder, not a site file") from None
    except UnicodeDecodeError:
        raise SiteError(f"{path}: not a UTF-8 text (TOML) site file") from None
    except tomllib.TOMLDecodeError as exc:
        raise SiteError(f"{path}: not valid TOML: {exc}") from None
    return site_from_dict(data, str(path))


def save_site(site: Site, path: str | os.PathLike) -> Path:
    """Write a site TOML file atomically."""
    import tomli_w

    return atomic_write_bytes(Path(path), tomli_w.dumps(site.to_dict()).encode())


def default_site() -> Site:
    """The built-in default: the source's calibrated data (see docs/assumptions.md)."""
    return check_site(Site(), "<default site>")


# the uncertain nominal parameters (source Table 4 and the slab's pad and foundation data)
NUISANCE = (
    ("ballasted", "rail_pad_stiffness_n_per_m"), ("ballasted", "rail_pad_damping_ns_per_m"),
    ("ballasted", "ballast_stiffness_n_per_m"), ("ballasted", "ballast_damping_ns_per_m"),
    ("ballasted", "ballast_mass_kg"), ("ballasted", "subgrade_stiffness_n_per_m"),
    ("ballasted", "subgrade_damping_ns_per_m"), ("ballasted", "shear_stiffness_n_per_m"),
    ("ballasted", "shear_damping_ns_per_m"), ("slab", "rail_pad_stiffness_n_per_m"),
    ("slab", "rail_pad_damping_ns_per_m"), ("slab", "foundation_bed_modulus_n_per_m3"),
    ("slab", "foundation_damping_ns_per_m2"), ("slab", "foundation_mass_kg_per_m"),
)
