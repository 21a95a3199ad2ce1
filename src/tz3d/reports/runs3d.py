"""Outputs of the 3D commands: the mesh (tz3d mesh) and the static state (tz3d static)."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import xarray as xr

from tz3d.fe3d import transition_mesh
from tz3d.params import Site
from tz3d.params.solid import MATERIALS
from tz3d.reports.render3d import render_mesh, render_static
from tz3d.results import atomic_write_json, write_netcdf


def mesh_statistics(tmesh) -> dict:
    mesh = tmesh.mesh
    counts = np.bincount(tmesh.material_of_element, minlength=len(MATERIALS))
    g = tmesh.geometry
    return {"nodes": int(mesh.p.shape[1]), "hexahedra": int(mesh.t.shape[1]), "dofs": int(3 * mesh.p.shape[1]),
            "mesh_size_m": g.mesh_size, "layer_cells_xyz": list(g.n_cells),
            "elements_per_material": {m: int(c) for m, c in zip(MATERIALS, counts, strict=True)},
            "boundary_facets": {k: int(v.size) for k, v in tmesh.boundaries.items()},
            "extent_m": {"x": [float(mesh.p[0].min()), float(mesh.p[0].max())], "y": [0.0, float(mesh.p[1].max())],
                         "z": [float(mesh.p[2].min()), float(mesh.p[2].max())]},
            "mesh_digest": tmesh.digest, "cache_file": str(tmesh.path)}


def write_mesh(site: Site, out: Path, log=print, render: bool = True) -> dict:
    """``tz3d mesh``: OUT/mesh.msh (gmsh 4.1), OUT/summary.json, OUT/mesh.png."""
    t0 = time.perf_counter()
    tmesh = transition_mesh(site, progress=log)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".mesh.msh.tmp"
    shutil.copyfile(tmesh.path, tmp)
    tmp.replace(out / "mesh.msh")
    summary = {**mesh_statistics(tmesh), "wall_time_s": time.perf_counter() - t0}
    if render:
        log("rendering the mesh")
        render_mesh(tmesh, out / "mesh.png")
    atomic_write_json(out / "summary.json", summary)
    return summary


def write_static(system, ds: xr.Dataset, out: Path, renders: bool = True) -> dict:
    """``tz3d static``: OUT/result.nc, OUT/summary.json and (3D) the PNG renders."""
    write_netcdf(ds, out / "result.nc")
    a = ds.attrs
    summary = {"model": a["model"], "dofs": a["dofs"], "wall_time_s": a["wall_time_s"],
               "parameter_digest": a["parameter_digest"], "open_contacts": a["open_contacts"],
               "max_static_sleeper_displacement_m": float(ds.static_sleeper_displacement.max()),
               "max_static_rail_displacement_m": float(ds.static_rail_displacement.max())}
    if "p_ini" in ds:
        for name in ("p_ini", "q_ini"):
            summary[f"max_{name}_pa"] = float(ds[name].max())
        summary["mesh_digest"] = a["mesh_digest"]
        if renders:
            summary["renders"] = [p.name for p in render_static(system.solid.mesh, ds, out)]
    atomic_write_json(out / "summary.json", summary)
    return summary
