"""Parameters of the 3D solid-FE model: geometry and mesh, materials (Table 2), 3D settlement (Table 5).

The source gives no layer thicknesses, sleeper or slab dimensions for its 3D model; the defaults
here are chosen and explained in docs/assumptions.md ("3D model").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from tz3d.params.fields import choice, quantity

#: materials of the 3D model, in the order of their physical groups
MATERIALS = ("ballast", "sub_ballast", "soil_1", "soil_2", "sleeper", "base_slab", "block_pad", "top_block")
#: the geomaterials (Lysmer boundaries, stress-based settlement)
GEOMATERIALS = ("ballast", "sub_ballast", "soil_1", "soil_2")
#: the structural parts (solid3d.structural_element)
STRUCTURAL = tuple(m for m in MATERIALS if m not in GEOMATERIALS)

# Table 2: E [Pa], nu, rho [kg/m^3], Rayleigh alpha [1/s], beta [s]
_TABLE_2 = {
    "ballast": (50e6, 0.20, 1800.0, 1.84, 4.66e-5),
    "sub_ballast": (120e6, 0.30, 2100.0, 1.84, 4.66e-5),
    "soil_1": (472.5e6, 0.25, 2100.0, 1.84, 4.66e-5),
    "soil_2": (800e6, 0.25, 2100.0, 1.84, 4.66e-5),
    "sleeper": (38e9, 0.15, 2500.0, 0.0, 0.0),
    "base_slab": (30e9, 0.20, 2500.0, 0.61, 1.55e-5),
    "block_pad": (0.25e6, 0.40, 2000.0, 3.06, 7.76e-5),
    "top_block": (30e9, 0.20, 2500.0, 0.61, 1.55e-5),
}
# The default site's 3D trackbed: calibrated on the default 2D site's receptances (ballasted point,
# cross and transfer receptance, slab point receptance, 2-500 Hz; `python benchmarks/run.py
# calibrate3d`, 2026-12-17, docs/model3d.md) on the viscous-spring bottom. Table 2 otherwise.
CALIBRATED_MODULI = {"ballast": 50.9e6, "sub_ballast": 78.7e6, "soil_1": 255e6, "soil_2": 213e6}
CALIBRATED_USP_N_PER_M = 79.6e6
#: the source's 3D model as printed (Table 2's moduli, a fixed bottom, the 2D site's pads under the
#: sleepers): the changes to the default site that give it back (``site.replace(**SOURCE_3D)``)
SOURCE_3D = {"materials3d": {f"{m}_youngs_modulus_pa": v[0] for m, v in _TABLE_2.items() if m in CALIBRATED_MODULI},
             "solid3d": {"bottom_boundary": "fixed", "under_sleeper_pad_stiffness_n_per_m": 157e6}}
MATERIAL_PROPERTIES = ("youngs_modulus_pa", "poisson_ratio", "density_kg_per_m3", "rayleigh_alpha_per_s",
                       "rayleigh_beta_s")


@dataclass(frozen=True)
class Solid3D:
    """3D model geometry (half track, x along the track, y lateral from the centre, z down) and mesh."""

    lateral_extent_m: float = quantity(6.0, "m", "distance from the track centre (symmetry plane) to the lateral "
                                       "(absorbing) boundary", low=1.5, high=50.0)
    ballast_thickness_m: float = quantity(0.3, "m", "ballast below the sleeper bottom (the base slab on the slab side)",
                                          low=0.05, high=2.0)
    sub_ballast_thickness_m: float = quantity(0.5, "m", "sub-ballast layer", low=0.05, high=5.0)
    soil_1_thickness_m: float = quantity(2.0, "m", "soil layer 1", low=0.1, high=50.0)
    soil_2_thickness_m: float = quantity(4.0, "m", "soil layer 2, down to the model's bottom", low=0.1, high=100.0)
    bottom_boundary: str = field(default="viscous_spring", metadata={
        "unit": "-", "doc": "the model's bottom: fixed (as in the source) or viscous_spring (the default: Lysmer's dashpots and "
        "springs alpha G / R, alpha = 4/3 normal and 2/3 tangential, R the bottom's depth below the sleeper: the "
        "half-space of the last soil layer below the model, which carries load statically and lets waves out)",
        "choices": ("fixed", "viscous_spring")})
    sleeper_length_m: float = quantity(2.6, "m", "whole sleeper length (the half model holds half of it)",
                                       low=0.5, high=4.0)
    sleeper_width_m: float = quantity(0.25, "m", "sleeper width along the track", low=0.05, high=0.59)
    sleeper_height_m: float = quantity(0.2, "m", "sleeper height", low=0.05, high=0.5)
    rail_offset_m: float = quantity(0.75, "m", "lateral distance from the track centre to the rail (rail seat)",
                                    low=0.3, high=1.2)
    base_slab_half_width_m: float = quantity(1.5, "m", "half width of the base slab (thickness = ballast_thickness_m)",
                                             low=0.5, high=5.0)
    block_pad_thickness_m: float = quantity(0.005, "m", "block pad thickness (bed modulus E_oed / t)",
                                            low=0.001, high=0.1)
    top_block_height_m: float = quantity(0.2, "m", "precast top block height", low=0.05, high=1.0)
    top_block_gap_m: float = quantity(0.1, "m", "gap between consecutive top blocks", low=0.01, high=0.5)
    structural_element: str = field(default="incompatible_modes", metadata={
        "unit": "-", "doc": "the hexahedron of the structural parts (sleepers, base slab, block pads, top blocks): "
        "incompatible_modes (the default: trilinear with Wilson's incompatible modes condensed per element, which "
        "bends as beam theory says with one element through a sleeper, within 1.5 %, docs/model3d.md) or trilinear "
        "(locks in bending: a sleeper 41 % too stiff; the model before 2026-12-24). The geomaterials are trilinear",
        "choices": ("incompatible_modes", "trilinear")})
    mesh_size_m: float = quantity(0.3, "m", "target element edge along the track (and laterally and vertically near "
                                  "the track); --mesh-size on the CLI", low=0.02, high=2.0)
    mesh_growth: float = quantity(1.35, "-", "element size growth factor with depth and lateral distance",
                                  low=1.0, high=3.0)
    mesh_max_size_m: float = quantity(1.5, "m", "largest element edge in the graded far field", low=0.05, high=10.0)
    under_sleeper_pad_stiffness_n_per_m: float = quantity(
        CALIBRATED_USP_N_PER_M, "N/m", "USP under each half sleeper, in series with the contact penalty and spread "
        "by area (calibrated; the 2D site's pads, the reason its k_b is 50 MN/m, are 157 MN/m); 0 = no pads", low=0)
    contact_penalty_factor: float = quantity(
        10.0, "-", "sleeper-ballast normal penalty: k = factor * E_ballast * A_node / h_element", low=0, low_open=True)
    slab_support: str = field(default="contact", metadata={
        "unit": "-", "doc": "how the base slab rests on the sub-ballast: contact (unilateral normal penalty, "
        "tangential ties; a void under the slab can open, as in the source) or bonded (shared nodes)",
        "choices": ("contact", "bonded")})
    slab_end_gap_m: float = quantity(0.0, "m", "void under the base slab next to the transition (slab_support = "
                                     "contact): the support there carries nothing until the gap closes",
                                     low=0.0, high=0.05)
    slab_end_gap_length_m: float = quantity(0.0, "m", "length of that void along the track, from the slab end at "
                                            "the transition (x = 0)", low=0.0, high=50.0)
    slab_support_modulus_factor: float = quantity(
        1.0, "-", "factor on the sub-ballast and first soil layer moduli under the base slab (the slab's "
        "support, calibrated separately from the ballasted side's)", low=0.05, high=20.0)
    soil_hysteretic_damping_ratio: float = quantity(
        0.0, "-", "hysteretic (frequency-independent) damping ratio xi of the geomaterials in the harmonic "
        "solves (receptances, their calibration): a complex modulus E (1 + 2 i xi), as soils dissipate 2-5 % "
        "nearly independently of frequency; beside each material's Rayleigh damping (set its alpha and beta to 0 "
        "to have this alone). The pass-by keeps Rayleigh damping (a hysteretic law is not causal in time). "
        "0 = off", low=0.0, high=0.2)
    time_step_s: float = quantity(2e-3, "s", "Newmark time step of the 3D pass-by (the source used 5 ms)",
                                  low=1e-5, high=0.01)
    spectral_radius_infinity: float = quantity(
        0.5, "-", "generalised-alpha's spectral radius at infinite frequency for the 3D pass-by (the 2D model's: "
        "analysis.spectral_radius_infinity). Below 1 because the penalty contacts' own modes are not resolved by the "
        "3D time step: at 1 (average acceleration) an element that closes by 0.1 mm can be thrown open by 4 mm in the "
        "next step, and a soft slab support's pass-by diverged at 1, 0.8 and 0.7 and ran at 0.6, 0.5 and 0 "
        "(docs/solvers.md). At 0.5 and the 2 ms step the numerical damping is 0.4 % at 50 Hz and 2 % at 100 Hz; "
        "1 gives back the model before 2026-12-24", low=0.0, high=1.0)
    reduction: str = field(default="none", metadata={
        "unit": "-", "doc": "the 3D pass-by's model: none (the full model, the reference) or constraint_modes (a "
        "reduced-order model that keeps the rail and every contact element exact: the solid's static answers to "
        "each contact element's relative displacement and each pad's seat, the gravity state, "
        "solid3d.reduction_modes low modes, and the vectors an a-posteriori check against the full model's equations "
        "adds on the pass-by itself; fe3d/reduction.py, docs/solvers.md). Receptances, static states and "
        "calibrations use the full model; --reduction on the CLI",
        "choices": ("none", "constraint_modes")})
    reduction_modes: int = quantity(20, "-", "low modes of the solid in the reduced pass-by's basis "
                                    "(solid3d.reduction = constraint_modes), beside its static modes", low=0,
                                    high=2000)
    receptance_points: int = quantity(200, "-", "log-spaced frequencies of the 3D receptance sweep (a reduced-order "
                                      "model from about 20 complex factorisations, checked by direct solves)",
                                      low=3, high=2000)
    factor_precision: str = field(default="mixed", metadata={
        "unit": "-", "doc": "precision of the 3D model's complex factorisations (receptances, calibration): mixed "
        "(PARDISO's factor in single precision, each solve refined in double until every residual is within 1e-6 of "
        "its right-hand side, else solved again with a double factor; half the factor's memory; the 3D calibration "
        "in 0.63x the time, the reduced-order receptance sweep in about the same, both within 3e-4 of double's) or "
        "double. Pass-bys and static solves factorise in double either way; other solvers than PARDISO always do "
        "(docs/solvers.md)",
        "choices": ("mixed", "double")})
    linear_solver: str = field(default="auto", metadata={
        "unit": "-", "doc": "linear solver: auto (PARDISO if installed, else SuperLU), pardiso, superlu, amg "
        "(smoothed-aggregation AMG + CG, for meshes too large to factorise; static solves), or petsc (PETSc "
        "through petsc4py, distributed over the ranks of mpiexec; static solves and pass-bys)",
        "choices": ("auto", "pardiso", "superlu", "amg", "petsc")})
    petsc_method: str = field(default="mumps", metadata={
        "unit": "-", "doc": "the petsc solver's method: mumps (distributed direct; the default: on this model "
        "the AMG options need 230-320 CG iterations), gamg (CG with smoothed aggregation and the rigid-body "
        "near-nullspace) or hypre (CG with BoomerAMG, nodal coarsening)",
        "choices": ("mumps", "gamg", "hypre")})
    petsc_out_of_core: bool = field(default=False, metadata={
        "unit": "-", "boolean": True, "doc": "petsc mumps only: keep the factors on disk (MUMPS out-of-core, in "
        "$MUMPS_OOC_TMPDIR, else /tmp) rather than in memory; a million-dof static solve then fits one 24 GB machine (peak "
        "6.5 against 9.8 GB at 434 390 dofs, the solve 13 % slower)"})


_MATERIAL_UNITS = {"youngs_modulus_pa": "Pa", "poisson_ratio": "-", "density_kg_per_m3": "kg/m^3",
                   "rayleigh_alpha_per_s": "1/s", "rayleigh_beta_s": "s"}
_MATERIAL_LIMITS = {"youngs_modulus_pa": (0, None, True), "poisson_ratio": (0, 0.49, False),
                    "density_kg_per_m3": (0, None, True), "rayleigh_alpha_per_s": (0, None, False),
                    "rayleigh_beta_s": (0, None, False)}


def _material(mat: str, prop: str):
    """The field of one Table 2 property of one material (the calibrated modulus where there is one)."""
    value = _TABLE_2[mat][MATERIAL_PROPERTIES.index(prop)]
    if prop == "youngs_modulus_pa" and mat in CALIBRATED_MODULI:
        value = CALIBRATED_MODULI[mat]
    low, high, open_ = _MATERIAL_LIMITS[prop]
    return quantity(value, _MATERIAL_UNITS[prop], f"{mat.replace('_', ' ')}: {prop}", low=low, high=high,
                    low_open=open_)


@dataclass(frozen=True)
class Materials3D:
    """3D model materials (Table 2; the geomaterials' moduli calibrated, docs/model3d.md): linear
    elastic, Rayleigh damping C = alpha M + beta K.

    One field per material and property, ``{material}_{property}``; ``material(mats, name)``
    gives one material's five as a dict."""

    # ballast
    ballast_youngs_modulus_pa: float = _material("ballast", "youngs_modulus_pa")
    ballast_poisson_ratio: float = _material("ballast", "poisson_ratio")
    ballast_density_kg_per_m3: float = _material("ballast", "density_kg_per_m3")
    ballast_rayleigh_alpha_per_s: float = _material("ballast", "rayleigh_alpha_per_s")
    ballast_rayleigh_beta_s: float = _material("ballast", "rayleigh_beta_s")

    # sub ballast
    sub_ballast_youngs_modulus_pa: float = _material("sub_ballast", "youngs_modulus_pa")
    sub_ballast_poisson_ratio: float = _material("sub_ballast", "poisson_ratio")
    sub_ballast_density_kg_per_m3: float = _material("sub_ballast", "density_kg_per_m3")
    sub_ballast_rayleigh_alpha_per_s: float = _material("sub_ballast", "rayleigh_alpha_per_s")
    sub_ballast_rayleigh_beta_s: float = _material("sub_ballast", "rayleigh_beta_s")

    # soil 1
    soil_1_youngs_modulus_pa: float = _material("soil_1", "youngs_modulus_pa")
    soil_1_poisson_ratio: float = _material("soil_1", "poisson_ratio")
    soil_1_density_kg_per_m3: float = _material("soil_1", "density_kg_per_m3")
    soil_1_rayleigh_alpha_per_s: float = _material("soil_1", "rayleigh_alpha_per_s")
    soil_1_rayleigh_beta_s: float = _material("soil_1", "rayleigh_beta_s")

    # soil 2
    soil_2_youngs_modulus_pa: float = _material("soil_2", "youngs_modulus_pa")
    soil_2_poisson_ratio: float = _material("soil_2", "poisson_ratio")
    soil_2_density_kg_per_m3: float = _material("soil_2", "density_kg_per_m3")
    soil_2_rayleigh_alpha_per_s: float = _material("soil_2", "rayleigh_alpha_per_s")
    soil_2_rayleigh_beta_s: float = _material("soil_2", "rayleigh_beta_s")

    # sleeper
    sleeper_youngs_modulus_pa: float = _material("sleeper", "youngs_modulus_pa")
    sleeper_poisson_ratio: float = _material("sleeper", "poisson_ratio")
    sleeper_density_kg_per_m3: float = _material("sleeper", "density_kg_per_m3")
    sleeper_rayleigh_alpha_per_s: float = _material("sleeper", "rayleigh_alpha_per_s")
    sleeper_rayleigh_beta_s: float = _material("sleeper", "rayleigh_beta_s")

    # base slab
    base_slab_youngs_modulus_pa: float = _material("base_slab", "youngs_modulus_pa")
    base_slab_poisson_ratio: float = _material("base_slab", "poisson_ratio")
    base_slab_density_kg_per_m3: float = _material("base_slab", "density_kg_per_m3")
    base_slab_rayleigh_alpha_per_s: float = _material("base_slab", "rayleigh_alpha_per_s")
    base_slab_rayleigh_beta_s: float = _material("base_slab", "rayleigh_beta_s")

    # block pad
    block_pad_youngs_modulus_pa: float = _material("block_pad", "youngs_modulus_pa")
    block_pad_poisson_ratio: float = _material("block_pad", "poisson_ratio")
    block_pad_density_kg_per_m3: float = _material("block_pad", "density_kg_per_m3")
    block_pad_rayleigh_alpha_per_s: float = _material("block_pad", "rayleigh_alpha_per_s")
    block_pad_rayleigh_beta_s: float = _material("block_pad", "rayleigh_beta_s")

    # top block
    top_block_youngs_modulus_pa: float = _material("top_block", "youngs_modulus_pa")
    top_block_poisson_ratio: float = _material("top_block", "poisson_ratio")
    top_block_density_kg_per_m3: float = _material("top_block", "density_kg_per_m3")
    top_block_rayleigh_alpha_per_s: float = _material("top_block", "rayleigh_alpha_per_s")
    top_block_rayleigh_beta_s: float = _material("top_block", "rayleigh_beta_s")


# Table 5 per geomaterial: m, s, eps1p0, B, a
_TABLE_5 = {
    "ballast": (2.057, 1.726, 0.004, 0.2, 0.65),
    "sub_ballast": (1.976, 1.779, 0.00093, 0.2, 0.65),
    "soil_1": (1.636, 1.950, 0.00093, 0.2, 0.65),
    "soil_2": (1.331, 2.049, 0.00093, 0.2, 0.65),
}


_SETTLEMENT_DOCS = {
    "m": ("-", "m, slope of the critical state line (Mohr-Coulomb: 6 sin phi / (3 - sin phi), at most 3)"),
    "s": ("-", "s, in units of p_am (see assumptions)"),
    "eps1p0": ("-", "eps1p0, permanent strain amplitude"), "b": ("-", "B, in exp(-B N)"),
    "a": ("-", "a, stress exponent")}
SETTLEMENT_PROPERTIES = ("m", "s", "eps1p0", "b", "a")


def _law(mat: str, key: str):
    """The field of one Table 5 constant of one geomaterial."""
    unit, doc = _SETTLEMENT_DOCS[key]
    return quantity(_TABLE_5[mat][SETTLEMENT_PROPERTIES.index(key)], unit, f"{mat.replace('_', ' ')}: {doc}", low=0,
                    high=3.0 if key == "m" else None)


DEFAULT_OCR = 2.0  # compacted, century-preloaded layers of a heavy-haul line (docs/assumptions.md)


def _ocr(mat: str):
    """The overconsolidation ratio of one geomaterial's initial state."""
    return quantity(DEFAULT_OCR, "-", f"{mat.replace('_', ' ')}: overconsolidation ratio OCR of the initial state, "
                    "K0 = (1 - sin phi) OCR^sin phi (Mayne and Kulhawy 1982; 1 = Jaky, normally consolidated)",
                    low=1.0, high=20.0)


@dataclass(frozen=True)
class Settlement3D:
    """Stress-based settlement model of the 3D model (Eqs. 14-15, Table 5), per geomaterial.

    One field per geomaterial and constant: ``{geomaterial}_{m, s, eps1p0, b, a}``, and the
    overconsolidation ratio of its initial state, ``{geomaterial}_ocr``."""

    RETIRED: ClassVar[dict[str, str]] = {
        "cycles_scale": "replaced by passage_unit on 2026-12-23: N now counts vehicle passages (4 axles each), so "
                        "cycles_scale = 5000 axle passages is passage_unit = 1250"}

    # ballast
    ballast_m: float = _law("ballast", "m")
    ballast_s: float = _law("ballast", "s")
    ballast_eps1p0: float = _law("ballast", "eps1p0")
    ballast_b: float = _law("ballast", "b")
    ballast_a: float = _law("ballast", "a")
    ballast_ocr: float = _ocr("ballast")

    # sub ballast
    sub_ballast_m: float = _law("sub_ballast", "m")
    sub_ballast_s: float = _law("sub_ballast", "s")
    sub_ballast_eps1p0: float = _law("sub_ballast", "eps1p0")
    sub_ballast_b: float = _law("sub_ballast", "b")
    sub_ballast_a: float = _law("sub_ballast", "a")
    sub_ballast_ocr: float = _ocr("sub_ballast")

    # soil 1
    soil_1_m: float = _law("soil_1", "m")
    soil_1_s: float = _law("soil_1", "s")
    soil_1_eps1p0: float = _law("soil_1", "eps1p0")
    soil_1_b: float = _law("soil_1", "b")
    soil_1_a: float = _law("soil_1", "a")
    soil_1_ocr: float = _ocr("soil_1")

    # soil 2
    soil_2_m: float = _law("soil_2", "m")
    soil_2_s: float = _law("soil_2", "s")
    soil_2_eps1p0: float = _law("soil_2", "eps1p0")
    soil_2_b: float = _law("soil_2", "b")
    soil_2_a: float = _law("soil_2", "a")
    soil_2_ocr: float = _ocr("soil_2")

    reference_pressure_pa: float = quantity(100e3, "Pa", "p_a in Eq. 14: 100 kPa, the atmospheric reference "
                                            "pressure (printed as 100 Pa)", low=0, low_open=True)
    passage_unit: float = quantity(1e3, "passages", "Eq. 14's N counts vehicle passages (one per pass-by, the "
                                   "source's 3D procedure) in units of this many (see docs/assumptions.md)",
                                   low=0, low_open=True)
    initial_stress_state: str = choice(
        "at_rest_k0", ("at_rest_k0", "jaky_k0", "elastic"), "the initial p_ini, q_ini of Eq. 14: at_rest_k0 (the "
        "default) = the static gravity analysis with each geomaterial's horizontal stresses at rest, K0 = (1 - sin phi) "
        "OCR^sin phi (Mayne and Kulhawy), phi from its m (sin phi = 3 m / (6 + m)), OCR its {layer}_ocr; jaky_k0 = the "
        "same normally consolidated (OCR 1, K0 = 1 - sin phi); elastic = the static gravity analysis as it is "
        "(K0 = nu / (1 - nu) in a confined layer, the source's); see docs/assumptions.md")
    nonlocal_length_m: float = quantity(
        0.25, "m", "Eq. 14's stresses p_am, q_am and q_max averaged over each element's neighbours in its own layer "
        "with the weight exp(-(r / length)^2) by volume: the granular continuum's internal length, about six grain "
        "diameters of ballast (d50 about 40 mm), so that the settlement does not follow the elastic stress "
        "concentration under the rigid sleeper's edges as the mesh is refined; 0 = each element's own stresses (the "
        "source's); see docs/assumptions.md", low=0, high=2.0)
    max_increment_m: float = quantity(1e-3, "m", "iterative 3D loop: cap on any sleeper's settlement in one step "
                                      "(sets how many MGT a step covers)", low=0, high=0.05, low_open=True)


def material(mats: object, name: str) -> dict[str, float]:
    """The five Table 2 properties of material ``name`` as a dict keyed by property."""
    return {p: getattr(mats, f"{name}_{p}") for p in MATERIAL_PROPERTIES}


def jaky_k0(m):
    """At-rest lateral stress ratio K0 = 1 - sin phi (Jaky), with the friction angle from the
    slope m of Eq. 14's limit line q = s + m p: m = 6 sin phi / (3 - sin phi) (Mohr-Coulomb in
    triaxial compression), so sin phi = 3 m / (6 + m)."""
    return 1.0 - 3.0 * np.asarray(m, dtype=float) / (6.0 + np.asarray(m, dtype=float))


def at_rest_k0(m, ocr=1.0):
    """K0 = (1 - sin phi) OCR^sin phi (Mayne and Kulhawy 1982), with sin phi from m as in
    :func:`jaky_k0` (its value at OCR = 1)."""
    sin_phi = 3.0 * np.asarray(m, dtype=float) / (6.0 + np.asarray(m, dtype=float))
    return (1.0 - sin_phi) * np.asarray(ocr, dtype=float) ** sin_phi


def at_rest_ratios(site) -> np.ndarray | None:
    """Per material (MATERIALS order) the K0 of the initial state, NaN where the elastic state
    stays (not a geomaterial); None with ``settlement3d.initial_stress_state = "elastic"``."""
    if site.settlement3d.initial_stress_state == "elastic":
        return None
    out = np.full(len(MATERIALS), np.nan)
    for name in GEOMATERIALS:
        ocr = 1.0 if site.settlement3d.initial_stress_state == "jaky_k0" else getattr(site.settlement3d, f"{name}_ocr")
        out[MATERIALS.index(name)] = at_rest_k0(getattr(site.settlement3d, f"{name}_m"), ocr)
    return out
