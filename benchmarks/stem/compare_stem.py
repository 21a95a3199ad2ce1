"""tz3d's 3D model against STEM (Kratos GeoMechanics), an independent 3D code (issue 34, item 5).

Both run the one geometry they can both express: a ballasted track only (no slab), a rail on
rail pads on solid sleepers on four layers (ballast, sub-ballast, soil 1, soil 2) of a half
model, absorbing (Lysmer) lateral and end boundaries, the bottom fixed, one Rayleigh pair for
every material, and the vehicle's four wheel loads moving at the train's speed. Everything
STEM models comes from the tz3d site through the spec file this script writes; STEM runs in its
own venv (``make bench-stem``), which imports no tz3d code, and tz3d never imports STEM.

What differs, and stays different on purpose (the forms of the two codes): STEM meshes
tetrahedra (quadratic by default here), tz3d structured hexahedra with incompatible modes in the
sleepers; tz3d's sleepers rest on the ballast through a unilateral penalty contact (closed under
gravity throughout this run), STEM's share the ballast's nodes; tz3d's rail pad spreads over the
rail-seat nodes within the sleeper width, STEM's ties one node; tz3d's wheels are the vehicle
model's (Hertz contact, suspension: on this smooth track their forces stay within a few % of
the static load), STEM's are constant loads.

    python benchmarks/stem/compare_stem.py --out out/stem [--mesh-size 0.3] [--stem-element-size 0.6]

Writes OUT/comparison.json and OUT/comparison.png, prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
# absolute, not resolved: a venv's python is a symlink to the base interpreter, and STEM runs in
# its own working directory
STEM_PYTHON = Path(os.path.abspath(os.environ.get("TZ3D_STEM_PYTHON", HERE.parents[1] / ".venv-stem" / "bin" / "python")))
GEOMATERIALS = ("ballast", "sub_ballast", "soil_1", "soil_2")
# the pass-by sensors: the sleeper top at the track centre of the sensed sleeper, and the ballast
# surface beside the track at 2 and 4 m from the centre, in line with that sleeper
POINTS = (("sleeper", 0.0), ("surface-2m", 2.0), ("surface-4m", 4.0))
SETTLE_S = 0.15  # STEM's loads start at rest; its start-up transient is left out of the shape measure


def comparison_site(mesh_size: float, n_sleepers: int):
    """The default site as both codes can model it: ballasted only, bottom fixed, no
    under-sleeper pads, one Rayleigh pair (the geomaterials' of Table 2) for every material."""
    from tz3d.params import default_site

    site = default_site()
    mat = site.materials3d
    alpha, beta = mat.ballast_rayleigh_alpha_per_s, mat.ballast_rayleigh_beta_s
    one_pair = {f"{m}_{k}": v for m in (*GEOMATERIALS, "sleeper")
                for k, v in (("rayleigh_alpha_per_s", alpha), ("rayleigh_beta_s", beta))}
    L = site.layout.sleeper_spacing_m
    return site.replace(layout={"slab_length_m": 0.0, "ballasted_length_m": n_sleepers * L},
                        solid3d={"mesh_size_m": mesh_size, "bottom_boundary": "fixed",
                                 "under_sleeper_pad_stiffness_n_per_m": 0.0},
                        materials3d=one_pair)


def run_span(site) -> tuple[float, float, int]:
    """Leading wheel's x at the start and end, and the sensed sleeper: four short of the middle
    (16 of 40), so that the vehicle, which starts at the far end, passes the whole of it."""
    from tz3d.simulate import passby_span

    x_start, x_end = passby_span(site)
    return x_start, x_end, site.n_sleepers // 2 - 4


def passes_the_sensor(site) -> bool:
    """The whole vehicle passes the sensed sleeper after STEM's start-up transient."""
    from tz3d.vehicle import build_vehicle

    x_start, x_end, sensed = run_span(site)
    veh = build_vehicle(site)
    x_s = (sensed - 0.5) * site.layout.sleeper_spacing_m
    return x_end + veh.offsets[-1] < x_s < x_start - SETTLE_S * veh.speed


def stem_spec(site, stem_element_size: float, stem_order: int, threads: int) -> dict:
    """Everything STEM models, from the site (SI units; STEM's axes: x lateral, y up, z along)."""
    from tz3d.vehicle import build_vehicle

    so, mat, lay = site.solid3d, site.materials3d, site.layout
    length = site.n_sleepers * lay.sleeper_spacing_m
    layers = []
    for name, t in zip(GEOMATERIALS, (so.ballast_thickness_m, so.sub_ballast_thickness_m, so.soil_1_thickness_m,
                                      so.soil_2_thickness_m), strict=True):
        layers.append({"name": name, "thickness_m": t,
                       **{k: getattr(mat, f"{name}_{k}") for k in ("youngs_modulus_pa", "poisson_ratio",
                                                                    "density_kg_per_m3")}})
    top = sum(layer["thickness_m"] for layer in layers)
    veh = build_vehicle(site)
    x_start, x_end, sensed = run_span(site)
    x_s = (sensed - 0.5) * lay.sleeper_spacing_m
    to_z = lambda x: length - x  # noqa: E731 - tz3d's train runs towards -x, STEM's loads towards +z
    points = [{"name": "sleeper", "stem_xyz": [0.0, top + so.sleeper_height_m, to_z(x_s)]}]
    points += [{"name": n, "stem_xyz": [y, top, to_z(x_s)]} for n, y in POINTS[1:]]
    return {
        "length_m": length, "lateral_extent_m": so.lateral_extent_m, "layers": layers,
        "rail": {"bending_stiffness_nm2": site.rail.bending_stiffness_n_m2, "second_moment_m4": 3.05e-5,
                 "mass_kg_per_m": site.rail.mass_per_length_kg_per_m},
        "rail_pad": {"stiffness_n_per_m": site.ballasted.rail_pad_stiffness_n_per_m,
                     "damping_ns_per_m": site.ballasted.rail_pad_damping_ns_per_m},
        "rail_pad_thickness_m": 0.01,
        "sleeper": {"width_m": so.sleeper_width_m, "height_m": so.sleeper_height_m,
                    "half_length_m": so.sleeper_length_m / 2,
                    **{k: getattr(mat, f"sleeper_{k}") for k in ("youngs_modulus_pa", "poisson_ratio",
                                                                  "density_kg_per_m3")}},
        "sleeper_spacing_m": lay.sleeper_spacing_m, "n_sleepers": site.n_sleepers,
        "first_sleeper_z_m": 0.5 * lay.sleeper_spacing_m, "rail_offset_m": so.rail_offset_m,
        "vehicle": {"wheel_load_n": veh.wheel_load_n, "speed_m_per_s": veh.speed,
                    "start_z_m": [to_z(x_start + o) for o in veh.offsets]},
        "virtual_thickness_m": 1e4,  # a dashpot alone, as tz3d's Lysmer boundary
        "element_size_m": stem_element_size, "element_order": stem_order,
        "time_step_s": so.time_step_s,
        "end_time_s": (x_start - x_end) / veh.speed,
        "rayleigh_alpha_per_s": mat.ballast_rayleigh_alpha_per_s, "rayleigh_beta_s": mat.ballast_rayleigh_beta_s,
        "threads": threads, "points": points, "sensed_sleeper": sensed,
    }


def run_tz3d(site, spec: dict) -> dict:
    """tz3d's pass-by with the spec's output points observed (the vertical displacement of the
    nearest node, less the track's own gravity state)."""
    import scipy.sparse as sp

    from tz3d.simulate import assemble
    from tz3d.solvers import simulate_passby_system, solve_static
    from tz3d.vehicle import build_irregularity, build_vehicle

    t0 = time.perf_counter()
    system = assemble(site, "3d")
    t_asm = time.perf_counter() - t0
    solid = system.solid
    p = solid.mesh.p
    length = spec["length_m"]
    rows, cols, vals, where = [], [], [], {}
    for k, pt in enumerate(spec["points"]):
        xs, ys, zs = pt["stem_xyz"]
        target = np.array([length - zs, xs, -(ys - sum(layer["thickness_m"] for layer in spec["layers"]))])
        # the FE interpolation along the element edge through the point (the points lie on mesh
        # lines in x and z; laterally the graded mesh has nodes at 1.81 and 3.57 m, not 2 and 4)
        on_line = np.flatnonzero((np.abs(p[0] - target[0]) < 1e-6) & (np.abs(p[2] - target[2]) < 1e-6))
        order = on_line[np.argsort(p[1, on_line])]
        y = p[1, order]
        j = int(np.clip(np.searchsorted(y, target[1]) - 1, 0, y.size - 2))
        w = (target[1] - y[j]) / (y[j + 1] - y[j]) if y.size > 1 else 0.0
        for node, weight in ((order[j], 1 - w), (order[j + 1], w)):
            rows.append(k)
            cols.append(solid.index[solid.nodal_dofs[2, node]])
            vals.append(weight)
        where[pt["name"]] = [float(target[0]), float(y[j] + w * (y[j + 1] - y[j])), float(target[2])]
    observe = sp.csr_matrix((vals, (rows, cols)), shape=(len(spec["points"]), system.n_dof))
    u_g = solve_static(system).u
    x_start, x_end, _ = run_span(site)
    a = site.analysis
    t1 = time.perf_counter()
    h = simulate_passby_system(system, build_vehicle(site), build_irregularity(site), x_lead_start=x_start,
                               x_lead_end=x_end, dt=site.solid3d.time_step_s, beta=a.newmark_beta,
                               gamma=a.newmark_gamma, rho_inf=system.spectral_radius_infinity, observe=observe)
    t_run = time.perf_counter() - t1
    import resource

    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # kB on Linux
    disp = h.observed - (observe @ u_g)[None, :]
    return {"time_s": h.time.tolist(), "displacement_m": {pt["name"]: disp[:, k].tolist()
                                                          for k, pt in enumerate(spec["points"])},
            "node_xyz": where, "dofs": system.n_dof, "assembly_s": t_asm, "run_s": t_run, "peak_rss_gb": peak_gb,
            "steps": int(h.time.size - 1), "wheel_rail_force_n": [float(h.wheel_rail_force.min()),
                                                                  float(h.wheel_rail_force.max())]}


def run_stem(spec: dict, work: Path) -> dict:
    """STEM in its own venv, in a child process (its wall time and peak memory are its own)."""
    if not STEM_PYTHON.exists():
        raise SystemExit(f"no STEM venv at {STEM_PYTHON}: run `make bench-stem` (or set TZ3D_STEM_PYTHON)")
    work = work.absolute()  # STEM's child process runs in it
    work.mkdir(parents=True, exist_ok=True)
    spec_path = work / "spec.json"
    spec_path.write_text(json.dumps(spec, indent=1))
    log = work / "stem.log"
    t0 = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.run(["/usr/bin/time", "-f", "MAXRSS_KB %M", str(STEM_PYTHON), str(HERE / "stem_model.py"),
                               str(spec_path), str(work)], stdout=f, stderr=subprocess.STDOUT, cwd=work)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"STEM failed (exit {proc.returncode}); its log: {log}")
    out = read_stem(work)
    out["wall_s"] = wall
    return out


def read_stem(work: Path) -> dict:
    """STEM's histories, its dofs, and its peak memory (from /usr/bin/time in its log)."""
    out = json.loads((work / "stem_histories.json").read_text())
    text = (work / "stem.log").read_text()
    out["peak_rss_gb"] = next((int(line.split()[1]) / 1e6 for line in text.splitlines()
                               if line.startswith("MAXRSS_KB")), float("nan"))
    out["dofs"] = stem_dofs(work)
    # Kratos's own log: the linear solves of each step (two per step: its linear-elastic Newton
    # strategy checks the first); what the run spends besides them is meshing, input and the
    # first step's factorisation
    solves = [float(line.rsplit(":", 1)[1]) for line in text.splitlines() if "System solve time:" in line]
    steps = sum(1 for line in text.splitlines() if line.startswith("GeoMechanics Analysis: TIME"))
    if solves and steps:
        out["solves_per_step_ms"] = 1e3 * sum(solves) / steps
        out["steps"] = steps
    return out


def stem_dofs(work: Path) -> int:
    """3 x the nodes of STEM's mesh (its .mdpa file), the rail's rotations not counted."""
    n = 0
    for mdpa in work.glob("*.mdpa"):
        inside = False
        for line in mdpa.read_text().splitlines():
            if line.startswith("Begin Nodes"):
                inside = True
            elif line.startswith("End Nodes"):
                inside = False
            elif inside and line.strip():
                n += 1
    return 3 * n


def agreement(t_a, y_a, t_b, y_b, settle: float) -> dict:
    """Peak of a against b (relative), and the shape: the RMS of a - b over the common time
    after ``settle``, relative to b's peak."""
    t_a, y_a, t_b, y_b = map(np.asarray, (t_a, y_a, t_b, y_b))
    t = t_b[(t_b >= settle) & (t_b <= t_a[-1])]
    a, b = np.interp(t, t_a, y_a), np.interp(t, t_b, y_b)
    peak_b = np.max(np.abs(b))
    return {"peak_tz3d_m": float(np.max(np.abs(a))), "peak_stem_m": float(peak_b),
            "peak_difference": float(np.max(np.abs(a)) / peak_b - 1),
            "shape_rms_difference": float(np.sqrt(np.mean((a - b) ** 2)) / peak_b)}


def plot(out: Path, tz, st, table) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(tz["displacement_m"])
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.4 * len(names)), sharex=True)
    for ax, name in zip(axes, names, strict=True):
        ax.plot(tz["time_s"], 1e3 * np.asarray(tz["displacement_m"][name]), label="tz3d")
        ax.plot(st["time_s"], 1e3 * np.asarray(st["displacement_m"][name]), "--", label="STEM")
        r = table[name]
        ax.set_title(f"{name}: peak {100 * r['peak_difference']:+.1f} %, shape {100 * r['shape_rms_difference']:.1f} %",
                     fontsize=9)
        ax.set_ylabel("sleeper_displacement [mm]" if name == "sleeper" else "displacement [mm]")
    axes[0].legend()
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    tmp = out / "comparison.tmp.png"
    fig.savefig(tmp, dpi=110)
    tmp.replace(out / "comparison.png")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/stem"))
    ap.add_argument("--mesh-size", type=float, default=0.3, help="tz3d's solid3d.mesh_size_m")
    ap.add_argument("--stem-element-size", type=float, default=0.6, help="STEM's element size [m]")
    ap.add_argument("--stem-order", type=int, default=2, choices=(1, 2), help="STEM's tetrahedra: linear or quadratic")
    ap.add_argument("--sleepers", type=int, default=40, help="sleepers of the ballasted track (its length / 0.6 m)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reuse-stem", action="store_true", help="read STEM's histories of an earlier run in OUT")
    args = ap.parse_args(argv)
    out = args.out
    site = comparison_site(args.mesh_size, args.sleepers)
    if not passes_the_sensor(site):
        least = next(n for n in range(args.sleepers, 1000) if passes_the_sensor(comparison_site(args.mesh_size, n)))
        raise SystemExit(f"--sleepers {args.sleepers}: the vehicle would not pass the sensed sleeper "
                         f"({site.n_sleepers // 2 - 4}) after STEM's start-up; allowed: {least} or more")
    out.mkdir(parents=True, exist_ok=True)
    spec = stem_spec(site, args.stem_element_size, args.stem_order, args.threads)
    stem_dir = out / f"stem-h{args.stem_element_size:g}-p{args.stem_order}"
    st = read_stem(stem_dir) if args.reuse_stem else run_stem(spec, stem_dir)
    tz = run_tz3d(site, spec)
    table = {name: agreement(tz["time_s"], tz["displacement_m"][name], st["time_s"], st["displacement_m"][name],
                             SETTLE_S) for name in tz["displacement_m"]}
    result = {"spec": spec, "tz3d": {k: v for k, v in tz.items() if k not in ("time_s", "displacement_m")},
              "stem": {k: v for k, v in st.items() if k not in ("time_s", "displacement_m")},
              "agreement": table, "histories": {"tz3d": {"time_s": tz["time_s"], **tz["displacement_m"]},
                                               "stem": {"time_s": st["time_s"], **st["displacement_m"]}}}
    tmp = out / "comparison.json.tmp"
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(out / "comparison.json")
    plot(out, tz, st, table)
    print(f"{'point':12s} {'tz3d peak mm':>13s} {'STEM peak mm':>13s} {'peak diff':>10s} {'shape rms':>10s}")
    for name, r in table.items():
        print(f"{name:12s} {1e3 * r['peak_tz3d_m']:13.3f} {1e3 * r['peak_stem_m']:13.3f} "
              f"{100 * r['peak_difference']:+9.1f}% {100 * r['shape_rms_difference']:9.1f}%")
    print(f"tz3d: {tz['dofs']} dofs, {tz['steps']} steps, assembly {tz['assembly_s']:.1f} s, pass-by {tz['run_s']:.1f} s"
          f" ({1e3 * tz['run_s'] / max(tz['steps'], 1):.0f} ms/step), peak {tz['peak_rss_gb']:.2f} GB")
    nan = float("nan")
    print(f"STEM: {st.get('dofs')} dofs, run {st.get('run_s', nan):.1f} s ({st.get('solves_per_step_ms', nan):.0f} ms "
          f"of solves per step), peak {st.get('peak_rss_gb', nan):.2f} GB")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
