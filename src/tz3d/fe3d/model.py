"""The 3D solid-FE model's entry in the model registry."""

from __future__ import annotations

import numpy as np

from tz3d.fe3d.assemble import assemble_track_3d
from tz3d.fe3d.reduction import check_passby, passby_system
from tz3d.fe3d.resolution import describe_resolution, resolved_band_hz
from tz3d.fe3d.stress import static_fields
from tz3d.params import Site
from tz3d.params.models import ModelEntry, register_model

REDUCED_FROM = 12  # the 3D sweep uses the reduced-order model above this many frequencies

# the 2D nuisance factors a 3D run can refit: the same parameter where both models have it (the
# rail pads), else the 3D parameters that play the 2D spring's part (the moduli of the layers it
# stands for, the slab's support); the 2D damping, ballast mass and shear springs have none (the
# 3D model's damping is Rayleigh per material, its shear stiffness is the continuum's)
COUNTERPARTS_3D = {
    "ballasted.rail_pad_stiffness_n_per_m": ("ballasted.rail_pad_stiffness_n_per_m",),
    "ballasted.rail_pad_damping_ns_per_m": ("ballasted.rail_pad_damping_ns_per_m",),
    "slab.rail_pad_stiffness_n_per_m": ("slab.rail_pad_stiffness_n_per_m",),
    "slab.rail_pad_damping_ns_per_m": ("slab.rail_pad_damping_ns_per_m",),
    "ballasted.ballast_stiffness_n_per_m": ("materials3d.ballast_youngs_modulus_pa",),
    "ballasted.subgrade_stiffness_n_per_m": ("materials3d.sub_ballast_youngs_modulus_pa",
                                             "materials3d.soil_1_youngs_modulus_pa",
                                             "materials3d.soil_2_youngs_modulus_pa"),
    "slab.foundation_bed_modulus_n_per_m3": ("solid3d.slab_support_modulus_factor",),
}


def frequencies_3d(site: Site) -> np.ndarray:
    """The 3D receptance sweep: solid3d.receptance_points log-spaced frequencies."""
    a = site.analysis
    return np.geomspace(a.receptance_min_hz, a.receptance_max_hz, site.solid3d.receptance_points)


MODEL_3D = register_model(ModelEntry(
    name="3d", title="3D solid-FE model (gmsh, scikit-fem hexahedra, Lysmer boundaries, penalty contact)",
    assemble=lambda site, progress=None: assemble_track_3d(site, progress=progress),
    frequencies=frequencies_3d, reduced_sweep_from=REDUCED_FROM, own_time_step=True,
    receptance_limit=lambda site: site.solid3d.receptance_points,
    settlement_law="stress_based", calibration="exact_gradient", refits_ranking=True,
    nuisance_counterparts=COUNTERPARTS_3D, passby_frames=6, always_plots=True, renders=True,
    revision_label=" (3D)", static_fields=static_fields,
    resolution=lambda site, system: (resolved_band_hz(site, system.solid.tmesh),
                                     describe_resolution(site, system.solid.tmesh)),
    outputs=("sleeper_centre_displacement", "p_ini", "q_ini", "p_am", "q_am", "q_max", "frames"),
    passby_system=passby_system, passby_check=check_passby,
    refuses="2D-model devices (ballast_shear_coupling): the continuum couples the sleepers already",
))
