"""Element stresses of the 3D model: mean stress p and deviatoric stress q per hexahedron.

Soil-mechanics signs: p = -tr(sigma)/3 is positive in compression, q = sqrt(3/2 s:s) (von Mises)
with s the deviator. Evaluated at the element centre (one Gauss point), where a trilinear
hexahedron's stress is most accurate.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from tz3d.fe3d.elasticity import lame
from tz3d.fe3d.mesh import element_extents
from tz3d.params.solid import GEOMATERIALS, MATERIALS
from tz3d.solvers.fused import StressMaxima
from tz3d.solvers.linear import solver_metadata


def centre_kinematics(system, elements: np.ndarray | None = None):
    """What the stresses at the centres of ``elements`` (default: all) are made of: the free dof
    of each node's x, y, z, (ne, 8, 3), -1 where constrained; the trilinear shape functions'
    gradients there, (ne, 8, 3), d(phi_k)/dx_j; and each element's Lame parameters (ne,), a
    soft or hard spot's modulus factor applied. sigma = lam tr(eps) I + 2 mu eps with
    eps = sym(grad u), grad u_ij = sum_k u_(k,i) d(phi_k)/dx_j."""
    from skfem import Basis, ElementHex1

    solid = system.solid
    mesh = solid.mesh
    elements = np.arange(mesh.t.shape[1]) if elements is None else np.asarray(elements)
    b = Basis(mesh, ElementHex1(), intorder=1, elements=elements)  # one point, the centre
    grads = np.stack([b.basis[k][0].grad[:, :, 0].T for k in range(b.Nbfun)], axis=1)
    nodes = mesh.t[:, elements].T  # (ne, 8), in the basis's local order
    dofs = solid.index[solid.nodal_dofs[:, nodes]].transpose(1, 2, 0)  # (ne, 8, 3)
    lam = np.zeros(elements.size)
    mu = np.zeros(elements.size)
    mat = solid.tmesh.material_of_element[elements]
    for k, name in enumerate(MATERIALS):
        sel = mat == k
        if sel.any():
            p = solid.material_properties[name]
            lam[sel], mu[sel] = lame(p["youngs_modulus_pa"], p["poisson_ratio"])
    if solid.modulus_factor is not None:  # soft or hard spots
        lam, mu = lam * solid.modulus_factor[elements], mu * solid.modulus_factor[elements]
    return np.ascontiguousarray(dofs, dtype=np.int64), np.ascontiguousarray(grads), lam, mu


def centre_stresses(kinematics, u_free: np.ndarray) -> np.ndarray:
    """(ne, 6) stresses (xx, yy, zz, xy, yz, zx; tension positive) at the element centres of
    ``kinematics`` (:func:`centre_kinematics`) for the free-dof displacement ``u_free``."""
    dofs, grads, lam, mu = kinematics
    ue = np.where(dofs >= 0, u_free[np.maximum(dofs, 0)], 0.0)  # (ne, 8, 3), 0 where constrained
    h = np.einsum("eki,ekj->eij", ue, grads)  # grad u
    eps = 0.5 * (h + h.transpose(0, 2, 1))
    tr = np.trace(eps, axis1=1, axis2=2)
    i, j = np.array([0, 1, 2, 0, 1, 2]), np.array([0, 1, 2, 1, 2, 0])
    return 2 * mu[:, None] * eps[:, i, j] + (lam * tr)[:, None] * (i == j)


def voigt_p_q(s6: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """p (compression positive) and q = sqrt(3/2 s:s) from (..., 6) stresses (xx, yy, zz, xy, yz, zx)."""
    mean = (s6[..., 0] + s6[..., 1] + s6[..., 2]) / 3
    d = s6[..., :3] - mean[..., None]
    ss = (d**2).sum(axis=-1) + 2 * (s6[..., 3:] ** 2).sum(axis=-1)
    return -mean, np.sqrt(1.5 * ss)


def initial_voigt(system, elements: np.ndarray, s0: np.ndarray) -> np.ndarray:
    """The initial stresses of Eq. 14 from the static gravity stresses ``s0`` (n, 6) of
    ``elements``: as they are, or (``SolidModel.initial_k0``) with each geomaterial's
    horizontal stresses at rest, sigma_h += (K0 - nu / (1 - nu)) sigma_v: a confined elastic
    layer's nu / (1 - nu) becomes K0, the concentrations under the track are kept."""
    k0 = system.solid.initial_k0
    if k0 is None:
        return s0
    mat = system.solid.tmesh.material_of_element[elements]
    nu = np.array([system.solid.material_properties[name]["poisson_ratio"] if name in system.solid.material_properties
                   else 0.0 for name in MATERIALS])
    raise_by = np.nan_to_num(k0 - nu / (1.0 - nu))[mat]  # 0 where the elastic state stays
    out = s0.copy()
    out[:, 0] += raise_by * s0[:, 2]
    out[:, 1] += raise_by * s0[:, 2]
    return out


def element_centres(system) -> np.ndarray:
    mesh = system.solid.mesh
    return mesh.p[:, mesh.t].mean(axis=1).T


def element_volumes(system) -> np.ndarray:
    """Each element's volume, as its bounding box's (the hexahedra of the layers are boxes; the
    settlement's column sums, Eq. 15, read them the same way)."""
    return np.prod(element_extents(system.solid.mesh), axis=0)


class StressTracker:
    """Running maxima over a pass-by of the train-induced stresses of the geomaterial elements.

    p_am, q_am are the largest p and q of the stress increment sigma(t) - sigma_ini (the usual
    reading of Eq. 14's 'stresses induced by the passing train'); p_ini, q_ini are those of the
    initial state (``initial_voigt``: the gravity state, by default with the layers' K0); q_max
    is the largest q of the combined state sigma_ini + (sigma(t) - sigma_gravity), which is what
    Eq. 14's distance to the limit line needs: q_ini + q_am adds the norms of two deviators,
    which overstates it wherever they are not aligned.
    ``frame_steps`` keeps the nodal displacement increment at a few steps for renders.
    """
    def __init__(self, system, u_gravity: np.ndarray, frame_steps=()) -> None:
        solid = system.solid
        geo = [MATERIALS.index(m) for m in GEOMATERIALS]
        self.system = system
        self.elements = np.flatnonzero(np.isin(solid.tmesh.material_of_element, geo))
        self.kinematics = centre_kinematics(system, self.elements)
        self.s0 = centre_stresses(self.kinematics, u_gravity)
        self.s_ini = initial_voigt(system, self.elements, self.s0)
        self.p_ini, self.q_ini = voigt_p_q(self.s_ini)
        self.p_am = np.zeros(self.elements.size)
        self.q_am = np.zeros(self.elements.size)
        self.q_max = self.q_ini.copy()
        self.u_gravity = u_gravity
        self.frame_steps = set(int(k) for k in frame_steps)
        self.frames: dict[int, np.ndarray] = {}
        self._maxima = None

    def __call__(self, k: int, u: np.ndarray) -> None:
        if self._maxima is None:  # compiled on first use (solvers/fused.py: voigt_p_q and the maxima in one pass)

            self._maxima = StressMaxima(*self.kinematics, self.s0, self.s_ini)
        self._maxima.update(u, self.p_am, self.q_am, self.q_max)
        if k in self.frame_steps:
            self.frames[k] = self.system.solid.nodal_field(u - self.u_gravity)


class SolidPassbyObserver:
    """The 3D model's extra pass-by outputs (a :class:`tz3d.system.PassbyObserver`): the
    vertical displacement at each sleeper's centre, the geomaterial elements' stresses of the
    settlement law (:class:`StressTracker`: p_ini, q_ini, p_am, q_am, q_max) and, with ``frames`` > 0,
    that many snapshots of the nodal displacement increment (renders)."""
    def __init__(self, system, u_gravity: np.ndarray, n_steps: int, frames: int = 0) -> None:
        solid = system.solid
        self.system = system
        centre = solid.index[solid.nodal_dofs[2, solid.sleeper_centre_nodes]]
        self.rows = sp.csr_matrix((np.ones(centre.size), (np.arange(centre.size), centre)),
                                  shape=(centre.size, system.n_dof))
        steps = np.unique(np.linspace(0, n_steps, frames).round().astype(int)) if frames else ()
        self.tracker = StressTracker(system, u_gravity, steps)
        self.attrs = solver_metadata(system)

    def __call__(self, k: int, u: np.ndarray) -> None:
        self.tracker(k, u)

    def fields(self, time: np.ndarray, observed: np.ndarray):
        import xarray as xr

        system, tracker = self.system, self.tracker
        pr = system.probes
        full = np.full((time.size, pr.sleeper.size), np.nan)
        full[:, pr.sleeper > 0] = observed
        e = tracker.elements
        c = element_centres(system)[e]
        data = {"sleeper_displacement_centre": (("time", "sleeper"), full),
                "element_volume": (("element",), element_volumes(system)[e]),
                "p_ini": (("element",), tracker.p_ini), "q_ini": (("element",), tracker.q_ini),
                "p_am": (("element",), tracker.p_am), "q_am": (("element",), tracker.q_am),
                "q_max": (("element",), tracker.q_max),
                "material": (("element",), system.solid.tmesh.material_of_element[e].astype(np.int32))}
        coords = {"element": e, "element_x": ("element", c[:, 0]), "element_y": ("element", c[:, 1]),
                  "element_z": ("element", c[:, 2])}
        if tracker.frames:
            steps = sorted(tracker.frames)
            data["displacement_frames"] = (("frame", "node", "component"),
                                           np.stack([tracker.frames[k] for k in steps]))
            coords.update({"frame": np.arange(len(steps)), "frame_time": ("frame", time[steps]),
                           "component": ["x", "y", "z"]})
        return xr.Dataset(data, coords=coords)


def static_fields(system, u: np.ndarray) -> tuple[dict, dict, dict]:
    """The 3D gravity state's fields (``compute_static``): every node's displacement, every
    element's p_ini, q_ini (the settlement law's initial state), von Mises stress and material,
    with their coordinates and the mesh's attributes."""
    solid = system.solid
    s6 = centre_stresses(centre_kinematics(system), u)
    p, q = voigt_p_q(initial_voigt(system, np.arange(s6.shape[0]), s6))
    centres = element_centres(system)
    mesh = solid.mesh
    data = {"displacement": (("node", "component"), solid.nodal_field(u)),
            "p_ini": (("element",), p), "q_ini": (("element",), q),
            "von_mises_stress": (("element",), voigt_p_q(s6)[1]),
            "material": (("element",), solid.tmesh.material_of_element.astype(np.int32))}
    coords = {"component": ["x", "y", "z"], "node_x": ("node", mesh.p[0]), "node_y": ("node", mesh.p[1]),
              "node_z": ("node", mesh.p[2]), "element_x": ("element", centres[:, 0]),
              "element_y": ("element", centres[:, 1]), "element_z": ("element", centres[:, 2])}
    attrs = {"materials": ",".join(MATERIALS), "mesh_digest": solid.tmesh.digest,
             "mesh_size_m": solid.tmesh.geometry.mesh_size, **solver_metadata(system)}
    return data, coords, attrs
