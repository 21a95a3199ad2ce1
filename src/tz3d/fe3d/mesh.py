"""The 3D transition mesh: built with the gmsh Python API, cached by digest, read back with meshio.

Construction (gmsh built-in kernel, all structured): a line along the track is extruded point
by point through the x breakpoints, the lines are extruded laterally into the plan rectangles
(quadrangles), the plan is extruded downward layer by layer (ballast / base slab, sub-ballast,
soil 1, soil 2), and the sleeper and block-pad + top-block footprints are extruded upward.
Extruding lists of entities together makes the volumes conformal; every volume and boundary is
in a physical group (gmsh saves only those).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tz3d.fe3d.geometry import Geometry, build_geometry, fractions_between
from tz3d.params import Site
from tz3d.params.solid import MATERIALS

MESH_VERSION = 1  # bump when the construction changes, so cached meshes are rebuilt
BOUNDARIES = ("bottom", "lateral", "symmetry", "end_slab", "end_ballasted", "contact", "slab_contact")


def mesh_cache_dir() -> Path:
    return Path(os.environ.get("TZ3D_MESH_CACHE", "meshes"))


def mesh_digest(geom: Geometry) -> str:
    blob = {k: (np.concatenate(v).tolist() if isinstance(v, list) and v and isinstance(v[0], np.ndarray)
                else v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in asdict(geom).items()}
    blob["version"] = MESH_VERSION
    return hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _extrude(geo, entities, dx, dy, dz, fractions):
    n = fractions.size
    if np.allclose(np.diff(np.concatenate([[0.0], fractions])), 1.0 / n):
        return geo.extrude(entities, dx, dy, dz, numElements=[n], recombine=True)
    return geo.extrude(entities, dx, dy, dz, numElements=[1] * n, heights=fractions.tolist(), recombine=True)


def _stack(geo, x, y, fx, fy, z0, heights, fz) -> tuple[list[int], int]:
    """Structured boxes stacked in z on one footprint: over (x0, x1) x (y0, y1) from z0, each of
    height heights[k] (signed) with node fractions fz[k]; the x and y node fractions are fx, fy.
    Returns the volume tags and the tag of the face at z0."""
    p = geo.addPoint(x[0], y[0], z0)
    line = _extrude(geo, [(0, p)], x[1] - x[0], 0, 0, fx)[1]
    face = _extrude(geo, [line], 0, y[1] - y[0], 0, fy)[1]
    vols, top = [], face
    for dz, f in zip(heights, fz, strict=True):
        out = _extrude(geo, [top], 0, 0, dz, f)
        top = out[0]
        vols.append(out[1][1])
    return vols, face[1]


def build_gmsh_mesh(geom: Geometry, path: Path) -> dict:
    """Mesh ``geom`` with gmsh and write ``path`` (.msh); returns statistics.

    The layers are a few long structured volumes whose mesh lines run through every sleeper,
    block and rail-seat edge; sleepers, block pads and top blocks are separate structured boxes
    on those lines. Their bottom nodes coincide with the layer nodes but are distinct: the
    sleeper bottoms become the contact interface, the block pads are tied to the base slab
    when the mesh is read (:func:`read_mesh`).
    """
    import gmsh

    gmsh.initialize(["tz3d"], readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
        gmsh.option.setNumber("Mesh.Binary", 1)
        gmsh.model.add("tz3d-transition")
        geo = gmsh.model.geo
        xn, yn = geom.x_nodes, geom.y_nodes
        xr = np.array([xn[0], 0.0, xn[-1]]) if xn[0] < 0 else np.array([0.0, xn[-1]])
        yb = geom.y_breaks
        # the track line in one or two curves (slab | ballasted), extruded across the track
        p = geo.addPoint(xr[0], 0.0, 0.0)
        curves = []
        for a, b in zip(xr[:-1], xr[1:], strict=True):
            out = _extrude(geo, [(0, p)], b - a, 0, 0, fractions_between(xn, a, b))
            p = out[0][1]
            curves.append(out[1])
        nx, ny = len(curves), yb.size - 1
        plan, row = [], curves
        for j in range(ny):
            out = _extrude(geo, row, 0, yb[j + 1] - yb[j], 0, fractions_between(yn, yb[j], yb[j + 1]))
            plan += [(out[4 * i + 1], i, j) for i in range(nx)]
            row = [out[4 * i] for i in range(nx)]
        volumes: dict[str, list[int]] = {}
        top = [s for s, _, _ in plan]
        for k, name in enumerate(geom.layer_names):
            dz = geom.layer_depths[k + 1] - geom.layer_depths[k]
            out = _extrude(geo, top, 0, 0, dz, geom.layer_divisions[k])
            for n, (_, i, j) in enumerate(plan):
                slab_side = xr[i] < 0
                mat = "base_slab" if k == 0 and slab_side and yb[j + 1] <= geom.base_slab_half_width + 1e-9 else name
                volumes.setdefault(mat, []).append(out[6 * n + 1][1])
            top = [out[6 * n] for n in range(len(plan))]
        # superstructure: boxes whose mesh lines are the layers' lines
        contact = []
        for f in geom.sleepers:
            (v,), bottom = _stack(geo, (f.x0, f.x1), (f.y0, f.y1), fractions_between(xn, f.x0, f.x1),
                                  fractions_between(yn, f.y0, f.y1), 0.0, [-geom.sleeper_height],
                                  [geom.sleeper_divisions])
            volumes.setdefault("sleeper", []).append(v)
            contact.append(bottom)
        for f in geom.blocks:
            (pad, block), _ = _stack(geo, (f.x0, f.x1), (f.y0, f.y1), fractions_between(xn, f.x0, f.x1),
                                     fractions_between(yn, f.y0, f.y1), 0.0,
                                     [-geom.pad_thickness, -geom.block_height],
                                     [np.array([1.0]), geom.block_divisions])
            volumes.setdefault("block_pad", []).append(pad)
            volumes.setdefault("top_block", []).append(block)
        geo.synchronize()

        for name, tags in volumes.items():
            gmsh.model.addPhysicalGroup(3, tags, name=name)
        eps = 1e-6
        x0, x1, y1 = xn[0], xn[-1], yn[-1]
        zb = geom.layer_depths[-1]
        zt = -(geom.sleeper_height + geom.pad_thickness + geom.block_height) - 1
        boxes = {
            "bottom": (x0, 0, zb, x1, y1, zb),
            "lateral": (x0, y1, 0, x1, y1, zb),
            "symmetry": (x0, 0, zt, x1, 0, zb),
            "end_slab": (x0, 0, zt, x0, y1, zb),
            "end_ballasted": (x1, 0, zt, x1, y1, zb),
        }
        for name, (a, b, c, d, e, f) in boxes.items():
            ents = gmsh.model.getEntitiesInBoundingBox(a - eps, b - eps, c - eps, d + eps, e + eps, f + eps, 2)
            gmsh.model.addPhysicalGroup(2, [t for _, t in ents], name=name)
        if contact:
            gmsh.model.addPhysicalGroup(2, contact, name="contact")
        gmsh.model.mesh.generate(3)
        node_tags, _, _ = gmsh.model.mesh.getNodes()
        types, elem_tags, _ = gmsh.model.mesh.getElements(3)
        n_hex = int(sum(len(t) for ty, t in zip(types, elem_tags, strict=True) if ty == 5))
        n_other = int(sum(len(t) for ty, t in zip(types, elem_tags, strict=True) if ty != 5))
        if n_other:
            raise RuntimeError(f"gmsh made {n_other} non-hexahedral volume elements")
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".msh", dir=path.parent)
        os.close(fd)
        gmsh.write(tmp)
        os.replace(tmp, path)
        return {"nodes": int(len(node_tags)), "hexahedra": n_hex, "volumes": sum(len(v) for v in volumes.values())}
    finally:
        gmsh.finalize()


@dataclass(frozen=True)
class TransitionMesh:
    """The scikit-fem mesh with its physical groups and the geometry it was built from."""
    mesh: object  # skfem.MeshHex1
    geometry: Geometry
    path: Path
    digest: str
    material_of_element: np.ndarray  # index into MATERIALS per element
    boundaries: dict  # name -> facet indices


def element_extents(mesh) -> np.ndarray:
    """(3, ne): each hexahedron's extent along x, y and z (the mesh is structured: its elements
    are axis-aligned boxes)."""
    pts = mesh.p[:, mesh.t]  # (3, 8, ne)
    return pts.max(axis=1) - pts.min(axis=1)


def read_mesh(path: Path):
    """Read a cached .msh with meshio into a scikit-fem MeshHex (physical groups kept)."""
    import logging

    import meshio
    from skfem.io import from_meshio

    logging.getLogger("skfem").setLevel(logging.ERROR)  # not its C_CONTIGUOUS notices
    m = meshio.read(path)
    for key in [k for k in m.cell_sets if k.startswith("gmsh:")]:
        del m.cell_sets[key]  # meshio adds a bogus 'gmsh:bounding_entities' set
    return from_meshio(m, ignore_orientation=True)


def transition_mesh(site: Site, *, cache: Path | None = None, progress=None) -> TransitionMesh:
    """The 3D mesh of the site's transition (element edge solid3d.mesh_size_m), from the cache or built now."""
    geom = build_geometry(site)
    digest = mesh_digest(geom)
    path = (mesh_cache_dir() if cache is None else Path(cache)) / f"transition-{digest}.msh"
    if not path.exists():
        if progress:
            progress(f"meshing with gmsh ({'x'.join(map(str, geom.n_cells))} cells in the layers) -> {path}")
        build_gmsh_mesh(geom, path)
    elif progress:
        progress(f"mesh from cache {path}")
    mesh = _tie_block_pads(read_mesh(path))
    if site.solid3d.slab_support == "contact":
        mesh = _split_slab_bottom(mesh, float(geom.layer_depths[1]))
    mat = -np.ones(mesh.t.shape[1], dtype=int)
    for k, name in enumerate(MATERIALS):
        if mesh.subdomains and name in mesh.subdomains:
            mat[mesh.subdomains[name]] = k
    if (mat < 0).any():
        raise RuntimeError(f"{path}: {int((mat < 0).sum())} elements belong to no material group")
    bnd = {name: np.asarray(mesh.boundaries.get(name, np.zeros(0, dtype=int))) for name in BOUNDARIES}
    return TransitionMesh(mesh, geom, path, digest, mat, bnd)


def _tie_block_pads(mesh):
    """Merge the block-pad bottom nodes into the coincident base-slab nodes (the pads are bonded;
    only the sleeper bottoms stay separate, for the contact). Physical groups are kept."""
    from scipy.spatial import cKDTree
    from skfem import MeshHex

    sub = mesh.subdomains or {}
    if "block_pad" not in sub:
        return mesh
    p, t = mesh.p, mesh.t
    pad_nodes = np.unique(t[:, sub["block_pad"]])
    pad_bottom = pad_nodes[np.abs(p[2, pad_nodes]) < 1e-9]
    slab_nodes = np.unique(t[:, sub["base_slab"]])
    dist, j = cKDTree(p[:, slab_nodes].T).query(p[:, pad_bottom].T)
    if np.any(dist > 1e-7):
        raise RuntimeError("block pad nodes do not match the base slab nodes")
    remap = np.arange(p.shape[1])
    remap[pad_bottom] = slab_nodes[j]
    t2 = remap[t]
    used = np.unique(t2)
    renumber = -np.ones(p.shape[1], dtype=int)
    renumber[used] = np.arange(used.size)
    new = MeshHex(p[:, used], renumber[t2])
    lookup = {tuple(np.sort(new.facets[:, k])): k for k in range(new.facets.shape[1])}
    boundaries = {}
    for name, facets in (mesh.boundaries or {}).items():
        nodes = renumber[remap[mesh.facets[:, facets]]]
        boundaries[name] = np.array([lookup[tuple(np.sort(nodes[:, k]))] for k in range(nodes.shape[1])], dtype=int)
    return MeshHex(new.p, new.t, _boundaries=boundaries, _subdomains=dict(sub))


def _split_slab_bottom(mesh, depth: float):
    """Give the base slab's bottom its own nodes, coincident with the sub-ballast's (boundary
    "slab_contact"): the slab then rests on the sub-ballast through the unilateral contact of
    the assembly, as the sleepers rest on the ballast, and a void under it can open.

    Facets of the other boundaries keep the nodes of the element they bound (a slab end facet
    takes the slab's new nodes, the sub-ballast's end facet the old ones).
    """
    from skfem import MeshHex

    sub = mesh.subdomains or {}
    if "base_slab" not in sub:
        return mesh
    p, t = mesh.p, mesh.t
    slab = np.asarray(sub["base_slab"])
    slab_nodes = np.unique(t[:, slab])
    bottom = slab_nodes[np.abs(p[2, slab_nodes] - depth) < 1e-9]
    new_of = -np.ones(p.shape[1], dtype=int)
    new_of[bottom] = p.shape[1] + np.arange(bottom.size)
    t2 = t.copy()
    ts = t2[:, slab]
    ts[np.isin(ts, bottom)] = new_of[ts[np.isin(ts, bottom)]]
    t2[:, slab] = ts
    p2 = np.concatenate([p, p[:, bottom]], axis=1)
    new = MeshHex(p2, t2)
    lookup = {tuple(np.sort(new.facets[:, k])): k for k in range(new.facets.shape[1])}
    is_slab = np.zeros(t.shape[1], dtype=bool)
    is_slab[slab] = True
    boundaries = {}
    for name, facets in (mesh.boundaries or {}).items():
        facets = np.asarray(facets, dtype=int)
        nodes = mesh.facets[:, facets].copy()
        on_slab = is_slab[mesh.f2t[0, facets]]
        moved = nodes[:, on_slab]
        moved[new_of[moved] >= 0] = new_of[moved[new_of[moved] >= 0]]
        nodes[:, on_slab] = moved
        boundaries[name] = np.array([lookup[tuple(np.sort(nodes[:, k]))] for k in range(nodes.shape[1])], dtype=int)
    new_bottom = np.zeros(p2.shape[1], dtype=bool)
    new_bottom[new_of[bottom]] = True
    boundaries["slab_contact"] = np.flatnonzero(new_bottom[new.facets].all(axis=0))
    return MeshHex(new.p, new.t, _boundaries=boundaries, _subdomains=dict(sub))
