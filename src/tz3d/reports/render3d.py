"""Headless pyvista renders of the 3D model (PNG): mesh with materials, displacement and stress fields.

VTK renders off-screen through EGL (Mesa llvmpipe); the system libraries come from
scripts/system-deps.sh. pyvista is imported here only, never by ``import tz3d``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tz3d.params.solid import MATERIALS


def _pv():
    import os

    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")  # no X server: EGL directly
    import pyvista as pv

    pv.OFF_SCREEN = True
    return pv


def to_pyvista(mesh, point_data: dict | None = None, cell_data: dict | None = None):
    """An UnstructuredGrid of a scikit-fem hexahedral mesh (node order converted by skfem.io)."""
    from skfem.io.meshio import to_meshio

    pv = _pv()
    grid = pv.from_meshio(to_meshio(mesh))
    for k, v in (point_data or {}).items():
        grid.point_data[k] = np.asarray(v)
    for k, v in (cell_data or {}).items():
        grid.cell_data[k] = np.asarray(v)
    return grid


def _window(grid, x_range: tuple[float, float] | None, depth: float | None):
    """Clip the grid to the transition window along x and to a depth (z is downward)."""
    if x_range is not None:
        b = grid.bounds
        grid = grid.clip_box([x_range[0], x_range[1], b[2], b[3], b[4], depth if depth else b[5]],
                             invert=False, crinkle=True)
    return grid


def _plotter(size=(1400, 700)):
    pv = _pv()
    p = pv.Plotter(off_screen=True, window_size=size)
    p.set_background("white")
    return p


def _view(p) -> None:
    # z is depth: look from above-front with the z axis pointing down on screen
    p.camera_position = [(-6.0, -14.0, -9.0), (0.0, 2.0, 1.0), (0.0, 0.0, -1.0)]
    p.camera.zoom(1.1)


def render_mesh(tmesh, path: Path, x_range=(-6.0, 6.0), depth: float | None = 3.0) -> Path:
    """The mesh (a fe3d.TransitionMesh) coloured by material, around the transition (edges shown)."""
    grid = to_pyvista(tmesh.mesh, cell_data={"material": tmesh.material_of_element})
    grid = _window(grid, x_range, depth)
    p = _plotter()
    p.add_mesh(grid, scalars="material", show_edges=True, cmap="tab10", clim=[0, len(MATERIALS) - 1],
               categories=True, scalar_bar_args={"title": "material: " + ", ".join(
                   f"{k}={m}" for k, m in enumerate(MATERIALS)), "title_font_size": 10, "n_labels": 0})
    p.add_text("tz3d 3D transition mesh (x > 0 ballasted, x < 0 slab)", font_size=10, color="black")
    _view(p)
    path.parent.mkdir(parents=True, exist_ok=True)
    p.screenshot(str(path))
    p.close()
    return path


def render_field(mesh, path: Path, *, point_field: np.ndarray | None = None, cell_field: np.ndarray | None = None,
                 name: str, units: str, x_range=(-6.0, 6.0), depth: float | None = 3.0, warp: float = 0.0,
                 title: str = "") -> Path:
    """A nodal (point) or element (cell) field, clipped along the symmetry plane of the window.

    ``point_field`` may be (n_nodes, 3) displacements (shown as magnitude, optionally warped by
    ``warp``) or a scalar per node.
    """
    pdata, cdata = {}, {}
    scalars = name
    if point_field is not None:
        pf = np.asarray(point_field)
        if pf.ndim == 2:
            pdata["vector"] = pf
            pdata[name] = np.linalg.norm(pf, axis=1)
        else:
            pdata[name] = pf
    if cell_field is not None:
        cdata[name] = np.asarray(cell_field)
    grid = to_pyvista(mesh, pdata, cdata)
    if warp and "vector" in grid.point_data:
        grid = grid.warp_by_vector("vector", factor=warp)
    grid = _window(grid, x_range, depth)
    p = _plotter()
    p.add_mesh(grid, scalars=scalars, cmap="viridis", show_edges=False,
               scalar_bar_args={"title": f"{name} [{units}]", "title_font_size": 12, "color": "black"})
    p.add_text(title or name, font_size=10, color="black")
    _view(p)
    path.parent.mkdir(parents=True, exist_ok=True)
    p.screenshot(str(path))
    p.close()
    return path


def render_static(mesh, ds, out: Path) -> list[Path]:
    """Renders of a static 3D result (compute_static): displacement magnitude, von Mises, p, q."""
    u = ds["displacement"].values
    paths = [render_field(mesh, out / "static_displacement.png", point_field=u * 1e3, name="displacement",
                          units="mm", title="static displacement under gravity (magnitude)")]
    for var, label in (("von_mises_stress", "von Mises stress"), ("p_ini", "p_ini (mean stress)"),
                       ("q_ini", "q_ini (deviatoric stress)")):
        paths.append(render_field(mesh, out / f"static_{var}.png", cell_field=ds[var].values / 1e3, name=var,
                                  units="kPa", title=f"{label}, gravity state"))
    return paths


def _on_mesh(mesh, elements: np.ndarray, values: np.ndarray) -> np.ndarray:
    full = np.full(mesh.t.shape[1], np.nan)
    full[elements] = values
    return full


def render_element_fields(mesh, ds, out: Path, names=("p_am", "q_am", "permanent_strain"), prefix: str = "") -> list[Path]:
    """Element fields of a 3D pass-by or settlement result (geomaterial elements; kPa for stresses)."""
    paths = []
    for name in names:
        if name not in ds:
            continue
        scale, units = (1e-3, "kPa") if ds[name].attrs.get("units") == "Pa" else (1.0, ds[name].attrs.get("units", "-"))
        field = _on_mesh(mesh, ds.element.values, ds[name].values * scale)
        paths.append(render_field(mesh, out / f"{prefix}{name}.png", cell_field=field, name=name, units=units,
                                  title=ds[name].attrs.get("long_name", name)))
    return paths


def render_frames(mesh, ds, out: Path, warp: float = 300.0) -> list[Path]:
    """One PNG per stored pass-by snapshot (frame_000.png, ...): displacement increment, warped."""
    paths = []
    if "displacement_frames" not in ds:
        return paths
    for k in range(ds.sizes["frame"]):
        u = ds.displacement_frames.isel(frame=k).values
        t = float(ds.frame_time[k])
        paths.append(render_field(mesh, out / f"frame_{k:03d}.png", point_field=u * 1e3, name="displacement",
                                  units="mm", warp=warp / 1e3,
                                  title=f"pass-by t = {t:.3f} s (displacement increment, warped x{warp:g})"))
    return paths
