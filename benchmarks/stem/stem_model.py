"""The STEM side of the tz3d-STEM comparison (issue 34, item 5). Runs in the benchmark's own venv
(``make bench-stem`` makes it with stem-vibrations 1.4; never a tz3d dependency) and imports no
tz3d code: everything it models comes from the spec file that ``compare_stem.py`` writes from a
tz3d site.

    python stem_model.py SPEC.json WORKDIR

STEM's axes: x lateral (0 on the track's symmetry plane), y up (0 at the model's bottom), z
along the track. tz3d's: x along the track, y lateral, z down. The track here is ballasted
only: a rail (Euler beam) on rail pads (spring-dampers) on volume sleepers (concrete) resting
on four layers (ballast, sub-ballast, soil 1, soil 2), a half model with rollers on the
symmetry plane, absorbing boundaries (Lysmer) on the lateral side and both ends, the bottom
fixed. The vehicle's four wheels are four constant loads moving at the train's speed.

Writes WORKDIR/stem_histories.json: time and the vertical displacement history (m, positive
down, as tz3d's) at each of the spec's output points, and the run's wall time.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def build(spec: dict, workdir: Path):
    import numpy as np
    from stem.boundary import AbsorbingBoundary, DisplacementConstraint
    from stem.load import MovingLoad
    from stem.model import Model
    from stem.output import JsonOutputParameters, NodalOutput
    from stem.soil_material import LinearElasticSoil, OnePhaseSoil, SaturatedBelowPhreaticLevelLaw, SoilMaterial
    from stem.solver import (
        AnalysisType,
        DisplacementConvergenceCriteria,
        LinearNewtonRaphsonStrategy,
        Lu,
        NewmarkScheme,
        Problem,
        SolutionType,
        SolverSettings,
        StressInitialisationType,
        TimeIntegration,
    )
    from stem.stem import Stem
    from stem.structural_material import ElasticSpringDamper, EulerBeam

    model = Model(3)
    length, width = spec["length_m"], spec["lateral_extent_m"]
    model.extrusion_length = length

    def soil(name: str, m: dict) -> SoilMaterial:
        # drained one-phase soil: STEM's density is the solid grains' with a porosity; 0 porosity
        # makes DENSITY_SOLID the bulk density tz3d uses
        return SoilMaterial(name, OnePhaseSoil(3, IS_DRAINED=True, DENSITY_SOLID=m["density_kg_per_m3"], POROSITY=0.0),
                            LinearElasticSoil(YOUNG_MODULUS=m["youngs_modulus_pa"], POISSON_RATIO=m["poisson_ratio"]),
                            SaturatedBelowPhreaticLevelLaw())

    top = sum(layer["thickness_m"] for layer in spec["layers"])
    y_top = top
    for layer in spec["layers"]:  # from the ballast down
        y_bot = y_top - layer["thickness_m"]
        coords = [(0.0, y_bot, 0.0), (width, y_bot, 0.0), (width, y_top, 0.0), (0.0, y_top, 0.0)]
        model.add_soil_layer_by_coordinates(coords, soil(layer["name"], layer), f"layer_{layer['name']}")
        y_top = y_bot

    r = spec["rail"]
    # the rail's bending stiffness and mass per metre through E, I and rho A (A = 0.01 m^2 nominal)
    area = 0.01
    rail = EulerBeam(ndim=3, YOUNG_MODULUS=r["bending_stiffness_nm2"] / r["second_moment_m4"], POISSON_RATIO=0.3,
                     DENSITY=r["mass_kg_per_m"] / area, CROSS_AREA=area, I33=r["second_moment_m4"],
                     I22=r["second_moment_m4"], TORSIONAL_INERTIA=2 * r["second_moment_m4"])
    p = spec["rail_pad"]
    pad = ElasticSpringDamper(NODAL_DISPLACEMENT_STIFFNESS=[0, p["stiffness_n_per_m"], 0],
                              NODAL_ROTATIONAL_STIFFNESS=[0, 0, 0],
                              NODAL_DAMPING_COEFFICIENT=[0, p["damping_ns_per_m"], 0],
                              NODAL_ROTATIONAL_DAMPING_COEFFICIENT=[0, 0, 0])
    s = spec["sleeper"]
    sleeper = soil("sleeper", s)
    offset = spec["rail_offset_m"]
    model.generate_straight_track(sleeper_distance=spec["sleeper_spacing_m"], n_sleepers=spec["n_sleepers"],
                                  rail_parameters=rail, sleeper_parameters=sleeper, rail_pad_parameters=pad,
                                  rail_pad_thickness=spec["rail_pad_thickness_m"],
                                  origin_point=np.array([offset, top, spec["first_sleeper_z_m"]]),
                                  direction_vector=np.array([0, 0, 1]), name="rail_track",
                                  sleeper_dimensions=[s["width_m"], s["height_m"], s["half_length_m"]],
                                  distance_middle_sleeper_to_rail=offset)

    y_rail = top + s["height_m"] + spec["rail_pad_thickness_m"]
    v = spec["vehicle"]
    for k, start in enumerate(v["start_z_m"]):  # each wheel a constant load from its own start
        load = MovingLoad(load=[0.0, -v["wheel_load_n"], 0.0], direction_signs=[1, 1, 1],
                          velocity=v["speed_m_per_s"], origin=[offset, y_rail, spec["first_sleeper_z_m"]],
                          offset=start - spec["first_sleeper_z_m"])
        model.add_load_on_line_model_part("rail_track", load, f"wheel_{k + 1}")

    fixed = DisplacementConstraint(is_fixed=[True, True, True], value=[0, 0, 0])
    roller = DisplacementConstraint(is_fixed=[True, False, False], value=[0, 0, 0])
    absorbing = AbsorbingBoundary(absorbing_factors=[1.0, 1.0], virtual_thickness=spec["virtual_thickness_m"])
    model.add_boundary_condition_on_plane([[0, 0, 0], [width, 0, 0], [0, 0, length]], fixed, "bottom_fixed")
    model.add_boundary_condition_on_plane([[0, 0, 0], [0, top, 0], [0, 0, length]], roller, "symmetry")
    model.add_boundary_condition_on_plane([[width, 0, 0], [width, top, 0], [width, 0, length]], absorbing,
                                          "lateral_absorbing")
    model.add_boundary_condition_on_plane([[0, 0, 0], [width, 0, 0], [0, top, 0]], absorbing, "end_0_absorbing")
    model.add_boundary_condition_on_plane([[0, 0, length], [width, 0, length], [0, top, length]], absorbing,
                                          "end_1_absorbing")

    model.set_mesh_size(element_size=spec["element_size_m"])
    model.mesh_settings.element_order = spec["element_order"]
    for name, size in spec.get("group_element_sizes", {}).items():
        model.set_element_size_of_group(size, name)

    dt = spec["time_step_s"]
    settings = SolverSettings(
        analysis_type=AnalysisType.MECHANICAL, solution_type=SolutionType.DYNAMIC,
        stress_initialisation_type=StressInitialisationType.NONE,
        time_integration=TimeIntegration(start_time=0.0, end_time=spec["end_time_s"], delta_time=dt,
                                         reduction_factor=1.0, increase_factor=1.0, max_delta_time_factor=1000),
        is_stiffness_matrix_constant=True, are_mass_and_damping_constant=True,
        convergence_criteria=DisplacementConvergenceCriteria(displacement_relative_tolerance=1.0e-4,
                                                             displacement_absolute_tolerance=1.0e-12),
        strategy_type=LinearNewtonRaphsonStrategy(), scheme=NewmarkScheme(newmark_beta=0.25, newmark_gamma=0.5),
        linear_solver_settings=Lu(),
        rayleigh_k=spec["rayleigh_beta_s"], rayleigh_m=spec["rayleigh_alpha_per_s"])
    model.project_parameters = Problem(problem_name="tz3d_stem_comparison", number_of_threads=spec["threads"],
                                       settings=settings)
    points = [tuple(pt["stem_xyz"]) for pt in spec["points"]]
    model.add_output_settings_by_coordinates(part_name="points", output_dir="output", output_name="json_output",
                                             coordinates=points,
                                             output_parameters=JsonOutputParameters(
                                                 output_interval=dt, nodal_results=[NodalOutput.DISPLACEMENT]))
    return Stem(model, str(workdir))


def histories(spec: dict, workdir: Path) -> dict:
    """The JSON output's vertical displacement at the output node nearest each spec point."""
    import numpy as np

    data = json.loads((workdir / "output" / "json_output.json").read_text())
    nodes = [k for k in data if k.startswith("NODE_")]
    xyz = np.array([data[k]["COORDINATES"] for k in nodes], dtype=float)
    out, where = {}, {}
    for pt in spec["points"]:
        j = int(np.argmin(np.linalg.norm(xyz - np.asarray(pt["stem_xyz"]), axis=1)))
        out[pt["name"]] = [-u for u in data[nodes[j]]["DISPLACEMENT_Y"]]
        where[pt["name"]] = xyz[j].tolist()
    return {"time_s": data["TIME"], "displacement_m": out, "node_xyz": where}


def main(spec_path: str, workdir: str) -> None:
    spec = json.loads(Path(spec_path).read_text())
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stem = build(spec, work)
    stem.write_all_input_files()
    t1 = time.perf_counter()
    stem.run_calculation()
    t2 = time.perf_counter()
    result = histories(spec, work)
    result.update(setup_s=t1 - t0, run_s=t2 - t1)
    tmp = work / "stem_histories.json.tmp"
    tmp.write_text(json.dumps(result))
    tmp.replace(work / "stem_histories.json")


if __name__ == "__main__":
    main(*sys.argv[1:3])
