"""Assembly of the 3D solid-FE transition model into a :class:`TrackSystem` (scikit-fem).

Trilinear hexahedra (with Wilson's incompatible modes in the structural parts, so that a sleeper
one element thick bends without locking) with per-material Lame parameters, consistent mass, Rayleigh damping per
material (C = alpha M + beta K, Table 2), Lysmer viscous dashpots on the lateral and end
boundaries, the bottom on a viscous-spring boundary (or fixed, as in the source), u_y = 0 on the
symmetry plane (track centre). The rail is the 2D
model's Euler-Bernoulli beam on the same rail pads, tied to the sleeper-top or top-block node
under each rail seat. Sleepers rest on the ballast through node-to-node penalty contact:
unilateral normal springs (the TrackSystem's unilateral elements, gap = void) and permanent
tangential ties (the crib ballast holding the sleeper in plan). Coordinates: x along the track,
y lateral, z depth (positive downward, as every displacement in tz3d).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from tz3d.fe3d.elasticity import lame, wave_speeds
from tz3d.fe3d.mesh import TransitionMesh, transition_mesh
from tz3d.fe3d.stress import SolidPassbyObserver
from tz3d.layout import build_layout
from tz3d.params import G, Site
from tz3d.params.contract import Solid3D, get, kinds, property_table
from tz3d.params.solid import GEOMATERIALS, MATERIALS, STRUCTURAL, at_rest_ratios, material
from tz3d.solvers.fused import add_kept, places_in, places_on_free, scatter_add
from tz3d.solvers.linear import factorize, resolve_backend
from tz3d.system import Probes, Rail, TrackSystem, Unilateral
from tz3d.track2d.elements import Triplets, free_dofs, rail_end_constraints

# the layers a soft or hard spot changes under its sleepers: the 2D model's ballast and subgrade
# springs stand for the ballast, the sub-ballast and the first soil layer (docs/model3d.md)
SPOT_LAYERS = ("ballast", "sub_ballast", "soil_1")


@dataclass(frozen=True)
class SolidModel:
    """What the 3D post-processing needs besides K, M, C: mesh, dof maps, materials."""
    tmesh: TransitionMesh
    n_solid_dofs: int  # full (unconstrained) solid dofs, scikit-fem numbering
    free: np.ndarray  # full dof index of each free dof
    index: np.ndarray  # full dof -> free dof (-1 constrained)
    nodal_dofs: np.ndarray  # (3, n_nodes) full solid dofs of each node (x, y, z)
    material_properties: dict  # name -> Table 2 properties
    contact_pairs: np.ndarray  # (n, 2) nodes (sleeper bottom, ballast top)
    seat_nodes: np.ndarray  # solid node under each rail seat, per probe support
    sleeper_centre_nodes: np.ndarray  # sleeper-top node at the track centre, per ballasted sleeper
    modulus_factor: np.ndarray | None = None  # per element: the Young's modulus factor of a soft or hard spot
    # (n_nodes, n_nodes) the solids' mass per node pair: their mass matrix is scalar_mass (x) I3
    scalar_mass: sp.csr_matrix | None = None
    # per material (MATERIALS order): K0 of Eq. 14's initial state (NaN: elastic); None: the elastic state
    initial_k0: np.ndarray | None = None

    @property
    def mesh(self):
        return self.tmesh.mesh

    def solid_vector(self, u_free: np.ndarray) -> np.ndarray:
        """The full solid dof vector (scikit-fem numbering, constrained dofs 0) of a free-dof vector."""
        full = np.zeros(self.index.size)
        full[self.free] = u_free
        return full[:self.n_solid_dofs]

    def nodal_field(self, u_free: np.ndarray) -> np.ndarray:
        """(n_nodes, 3) displacement of every mesh node (x, y, z = down) from a free-dof vector."""
        return self.solid_vector(u_free)[self.nodal_dofs].T


def _vector_basis(mesh, elements=None):
    from skfem import Basis, ElementHex1, ElementVector

    return Basis(mesh, ElementVector(ElementHex1()), intorder=3, elements=elements)


def _forms():
    from skfem import BilinearForm
    from skfem.helpers import ddot, dot, eye, sym_grad, trace

    @BilinearForm
    def stiffness(u, v, w):
        eps_u, eps_v = sym_grad(u), sym_grad(v)
        sig = 2.0 * w["mu"] * eps_u + w["lam"] * eye(trace(eps_u), 3)
        return ddot(sig, eps_v)

    @BilinearForm
    def mass(u, v, w):
        return w["rho"] * dot(u, v)

    return stiffness, mass


def _box_corners(mesh, elems: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """For axis-aligned box elements: their edge lengths (ne, 3) and, per element, the mesh node
    at each corner (ne, 8) in the order (bx, by, bz) -> bx + 2 by + 4 bz. None if any is not a box."""
    p = mesh.p[:, mesh.t[:, elems]]  # (3, 8, ne)
    lo, hi = p.min(axis=1), p.max(axis=1)
    size = hi - lo
    at_lo = np.isclose(p, lo[:, None, :], rtol=0, atol=1e-9 * max(1.0, float(np.abs(mesh.p).max())))
    at_hi = np.isclose(p, hi[:, None, :], rtol=0, atol=1e-9 * max(1.0, float(np.abs(mesh.p).max())))
    if not np.all(at_lo ^ at_hi) or np.any(size <= 0):
        return None
    code = (at_hi[0] * 1 + at_hi[1] * 2 + at_hi[2] * 4).astype(int)  # (8, ne) corner of each local node
    if not np.all(np.sort(code, axis=0) == np.arange(8)[:, None]):
        return None
    corner_node = np.empty((elems.size, 8), dtype=int)
    corner_node[np.arange(elems.size)[None, :].repeat(8, 0), code] = mesh.t[:, elems]
    return size.T, corner_node


@lru_cache(maxsize=1)
def _unit_cube_integrals() -> tuple[np.ndarray, np.ndarray]:
    """On the unit cube, with the trilinear hat functions ordered by corner bx + 2 by + 4 bz:
    G[i, j][a, b] = int dN_a/dxi_i dN_b/dxi_j and Mref[a, b] = int N_a N_b (scikit-fem, 2x2x2 Gauss)."""
    from skfem import Basis, BilinearForm, ElementHex1, MeshHex, asm

    ref = MeshHex.init_tensor(np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.array([0.0, 1.0]))
    b = Basis(ref, ElementHex1(), intorder=3)
    corner = np.rint(ref.p).astype(int)
    order = np.argsort(corner[0] + 2 * corner[1] + 4 * corner[2])  # skfem node of each corner code
    G = np.empty((3, 3, 8, 8))
    for i in range(3):
        for j in range(3):
            form = BilinearForm(lambda u, v, w, i=i, j=j: v.grad[i] * u.grad[j])
            G[i, j] = asm(form, b).toarray()[np.ix_(order, order)]
    Mref = asm(BilinearForm(lambda u, v, w: u * v), b).toarray()[np.ix_(order, order)]
    return G, Mref


@lru_cache(maxsize=1)
def _incompatible_mode_integrals() -> np.ndarray:
    """G[i, j][a, b] as in _unit_cube_integrals over the eight hat functions followed by Wilson's
    three incompatible modes P_k = 4 xi_k (1 - xi_k) (Wilson et al. 1973): (3, 3, 11, 11), by
    3-point Gauss (exact: the integrands are of degree 2 in each coordinate)."""
    pts, wts = np.polynomial.legendre.leggauss(3)
    pts, wts = (pts + 1) / 2, wts / 2
    X = np.stack(np.meshgrid(pts, pts, pts, indexing="ij")).reshape(3, -1)  # (3, 27)
    W = np.einsum("i,j,k->ijk", wts, wts, wts).ravel()
    bits = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1  # (8, 3): the corner of each hat
    f = np.where(bits[:, :, None] == 1, X[None], 1 - X[None])  # (8, 3, 27): the 1D factors
    df = np.where(bits == 1, 1.0, -1.0)[:, :, None]
    dN = np.zeros((3, 11, X.shape[1]))
    for i in range(3):
        others = [k for k in range(3) if k != i]
        dN[i, :8] = df[:, i] * f[:, others[0]] * f[:, others[1]]
        dN[i, 8 + i] = 4 * (1 - 2 * X[i])
    return np.einsum("iaq,jbq,q->ijab", dN, dN, W)


def _box_stiffness(G: np.ndarray, sizes: np.ndarray, lam: float, mu: float) -> np.ndarray:
    """Isotropic elasticity of box elements of edge lengths ``sizes`` (nu, 3) over the scalar
    functions whose unit-cube gradient integrals are G (3, 3, nf, nf): (nu, nf, 3, nf, 3), dofs
    function + component. The integrals of a box are the unit cube's scaled by V / (h_i h_j):
    K[(a,i),(b,j)] = lam g_ij[a,b] + mu g_ji[a,b] + mu delta_ij sum_k g_kk[a,b]."""
    vol = sizes.prod(axis=1)
    g = G[None] * (vol[:, None, None] / (sizes[:, :, None] * sizes[:, None, :]))[..., None, None]  # (nu, 3, 3, nf, nf)
    lap = np.einsum("ukkab->uab", g)
    K = lam * g.transpose(0, 3, 1, 4, 2) + mu * g.transpose(0, 3, 2, 4, 1)  # (nu, a, i, b, j)
    return K + mu * np.einsum("uab,ij->uaibj", lap, np.eye(3))


def _reference_boxes(sizes: np.ndarray, lam: float, mu: float, rho: float,
                     incompatible: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """K and M (nu, 24, 24) of box elements of the given edge lengths (nu, 3), dofs 3 corner + component.

    ``incompatible``: the stiffness of the trilinear hexahedron with Wilson's incompatible modes,
    condensed out element by element (K_uu - K_ua K_aa^-1 K_au). On boxes it passes the patch
    test and represents pure bending exactly, so one element through a sleeper's or slab's
    thickness does not lock in bending; the nodes, the dofs and the mass stay those of the
    trilinear element."""
    G, Mref = _unit_cube_integrals()
    nu = sizes.shape[0]
    if incompatible:
        K = _box_stiffness(_incompatible_mode_integrals(), sizes, lam, mu).reshape(nu, 33, 33)
        Kaa, Kau = K[:, 24:, 24:], K[:, 24:, :24]
        K = K[:, :24, :24] - np.einsum("uab,ubc->uac", Kau.transpose(0, 2, 1), np.linalg.solve(Kaa, Kau))
    else:
        K = _box_stiffness(G, sizes, lam, mu).reshape(nu, 24, 24)
    vol = sizes.prod(axis=1)
    M = rho * vol[:, None, None, None, None] * np.einsum("ab,ij->aibj", Mref, np.eye(3))[None]
    return K, M.reshape(nu, 24, 24)


def _box_assembly(mesh, nodal, elems, lam, mu, rho, n, k_scale: np.ndarray | None = None,
                  incompatible: bool = False):
    """K, M of the box elements ``elems`` from one reference element per distinct size; each
    element's stiffness times ``k_scale`` (its modulus factor: K is linear in E at fixed nu);
    ``incompatible``: with Wilson's incompatible modes (_reference_boxes)."""
    boxes = _box_corners(mesh, elems)
    if boxes is None:
        return None
    size, corner_node = boxes
    key = np.round(size / 1e-9).astype(np.int64)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    first = np.zeros(uniq.shape[0], dtype=int)
    first[inv[::-1]] = np.arange(inv.size)[::-1]  # one element of each distinct size
    Ku, Mu = _reference_boxes(size[first], lam, mu, rho, incompatible)
    dofs = nodal[:, corner_node].transpose(1, 2, 0).reshape(elems.size, 24)  # (ne, 24): 3 corner + comp
    rows = np.repeat(dofs, 24, axis=1).ravel()
    cols = np.tile(dofs, (1, 24)).ravel()
    Ke = Ku[inv] if k_scale is None else Ku[inv] * k_scale[:, None, None]
    K = sp.csr_matrix((Ke.ravel(), (rows, cols)), shape=(n, n))
    M = sp.csr_matrix((Mu[inv].ravel(), (rows, cols)), shape=(n, n))
    return K, M


# the viscous-spring boundary's spring factors alpha_N, alpha_T (Deeks & Randolph 1994; Liu et al.
# 2006): k_n = alpha_N G / R, k_t = alpha_T G / R per unit area, R the distance from the load
VISCOUS_SPRING_ALPHA = (4.0 / 3.0, 2.0 / 3.0)


def viscous_spring_coefficients(E: float, nu: float, distance: float) -> tuple[float, float]:
    """Springs per unit area (normal, tangential) of the viscous-spring boundary at ``distance``
    from the load, standing for the half-space beyond it: alpha G / R."""
    _, mu = lame(E, nu)
    return VISCOUS_SPRING_ALPHA[0] * mu / distance, VISCOUS_SPRING_ALPHA[1] * mu / distance


def solid_matrices(tmesh: TransitionMesh, mats: object, absorbing=("lateral", "end_slab", "end_ballasted"),
                   modulus_factor: np.ndarray | None = None, spring_boundary: tuple[str, float] | None = None,
                   incompatible: tuple[str, ...] = (), materials: tuple[str, ...] = MATERIALS):
    """K, M, C (Rayleigh + Lysmer), gravity load over the full solid dofs, and the material properties.

    ``incompatible``: the materials whose hexahedra get Wilson's incompatible modes
    (solid3d.structural_element; box elements only). ``materials``: only these (the others'
    elements contribute nothing).

    ``spring_boundary`` = (boundary name, R): that boundary also gets the viscous-spring
    boundary's springs for the half-space beyond it at distance R (its dashpots come with
    ``absorbing``).

    The transition mesh is made of axis-aligned boxes: their element matrices are scikit-fem's
    for one reference element per distinct box size and material, scattered to every element
    (10x faster than integrating each element; the same matrices). Other meshes (e.g. distorted
    test meshes) are integrated element by element.
    """
    from skfem import asm

    mesh = tmesh.mesh
    stiffness, mass = _forms()
    n = 3 * mesh.p.shape[1]
    nodal = np.arange(n).reshape(-1, 3).T  # scikit-fem's vector numbering: 3 node + component
    terms = _Terms()
    f = np.zeros(n)
    props = {}
    ez = np.zeros(n)
    ez[nodal[2]] = 1.0
    for k, name in enumerate(MATERIALS):
        elems = np.flatnonzero(tmesh.material_of_element == k)
        if elems.size == 0 or name not in materials:
            continue
        p = material(mats, name)
        props[name] = p
        lam, mu = lame(p["youngs_modulus_pa"], p["poisson_ratio"])
        rho = p["density_kg_per_m3"]
        scale = None if modulus_factor is None or np.all(modulus_factor[elems] == 1.0) else modulus_factor[elems]
        unit = _unit_box_blocks(tmesh, nodal, elems, name, p["poisson_ratio"], n, scale, name in incompatible)
        if unit is None and name in incompatible:
            raise ValueError(f"solid3d.structural_element = incompatible_modes needs box elements, and the {name} "
                             "elements are not all axis-aligned boxes; set it to trilinear for this mesh")
        if unit is None:
            b = _vector_basis(mesh, elems)
            Km, Mm = asm(stiffness, b, lam=lam, mu=mu), asm(mass, b, rho=rho)
            if scale is not None:  # soft or hard spots on a mesh of other elements than boxes
                for fac in np.unique(scale[scale != 1.0]):
                    Km = Km + (fac - 1.0) * asm(stiffness, _vector_basis(mesh, elems[scale == fac]), lam=lam, mu=mu)
            k_unit, m_unit, e, r = Km, Mm, 1.0, 1.0
        else:  # the unit blocks times the modulus and the density
            k_unit, m_unit, e, r = unit[0], unit[1], p["youngs_modulus_pa"], rho
        f += G * r * (m_unit @ ez)  # consistent gravity load along +z (depth)
        terms.add("K", k_unit, e)
        terms.add("M", m_unit, r)
        terms.add("C", m_unit, r, p["rayleigh_alpha_per_s"])
        terms.add("C", k_unit, e, p["rayleigh_beta_s"])
    for name, (Bn, Bt) in _boundary_forms(tmesh, tuple(absorbing)).items():  # Lysmer's dashpots
        p = props[name]
        cp, cs = wave_speeds(p["youngs_modulus_pa"], p["poisson_ratio"], p["density_kg_per_m3"])
        terms.add("C", Bn, cp, p["density_kg_per_m3"])
        terms.add("C", Bt, cs, p["density_kg_per_m3"])
    if spring_boundary is not None:
        where, distance = spring_boundary
        for name, (Bn, Bt) in _boundary_forms(tmesh, (where,)).items():
            k_n, k_t = viscous_spring_coefficients(props[name]["youngs_modulus_pa"], props[name]["poisson_ratio"],
                                                   distance)
            terms.add("K", Bn, k_n)
            terms.add("K", Bt, k_t)
    K, M, C = terms.sums(("K", "M", "C"), n)
    return nodal, K, M, C, f, props


class _Terms:
    """Sums of scaled fixed matrices (``add(which, base, *scales)``: base times each scale in
    turn), made on the union of their patterns (``OnePattern``, remembered while the bases are
    the same objects: the unit blocks and boundary forms of one mesh) in one scatter each
    instead of a sparse sum per term (47 of them for K, M and C: 0.84 s per assembly at
    134 000 dofs)."""

    def __init__(self) -> None:
        self.bases: list = []
        self.terms: dict[str, list[tuple[int, tuple[float, ...]]]] = {}

    def add(self, which: str, base, *scales: float) -> None:
        i = next((j for j, b in enumerate(self.bases) if b is base), None)
        if i is None:
            self.bases.append(base)
            i = len(self.bases) - 1
        self.terms.setdefault(which, []).append((i, scales))

    def sums(self, which: tuple[str, ...], n: int) -> list[sp.csr_matrix]:
        if not self.bases:
            return [sp.csr_matrix((n, n)) for _ in which]
        hit = _ONE_PATTERN.get(tuple(id(b) for b in self.bases))
        if hit is None or any(a is not b for a, b in zip(hit.bases, self.bases, strict=True)):
            hit = OnePattern(self.bases)
            _ONE_PATTERN.clear()  # one mesh's at a time
            _ONE_PATTERN[tuple(id(b) for b in self.bases)] = hit
        return [hit.combine(self.terms.get(w, [])) for w in which]


_ONE_PATTERN: dict = {}


class OnePattern:
    """Linear combinations of fixed sparse matrices (``bases``) on the union of their patterns:
    each base's entries have their places on it once, so a combination is one scatter-add per
    term, in the order of the terms (the same sums, in the same order, as adding the sparse
    matrices one by one). Entries that sum to exactly zero are dropped, as a sparse sum does."""

    def __init__(self, bases: list) -> None:
        self.bases = list(bases)  # held: a memo compares them by identity
        mats = [_canonical_csr(B) for B in self.bases]
        def ones(B):  # the pattern, explicit zeros included (an element's mass between components)
            return sp.csr_matrix((np.ones(B.indices.size), B.indices, B.indptr), shape=B.shape)

        union = ones(mats[0])
        for B in mats[1:]:
            union = union + ones(B)
        union = sp.csr_matrix(union)
        union.sum_duplicates()
        union.sort_indices()
        self.shape, self.indptr, self.indices = union.shape, union.indptr, union.indices
        self.data = [B.data for B in mats]
        self.places = []
        for j, B in enumerate(mats):
            same = next((i for i in range(j) if np.array_equal(mats[i].indptr, B.indptr)
                         and np.array_equal(mats[i].indices, B.indices)), None)  # a material's K and M
            self.places.append(self.places[same] if same is not None else places_in(union, B))

    def combine(self, terms: list[tuple[int, tuple[float, ...]]]) -> sp.csr_matrix:
        out = np.zeros(self.indices.size)
        for i, scales in terms:
            scatter_add(out, self.places[i], self.data[i], scales)  # a base's places are distinct
        A = sp.csr_matrix((out, self.indices.copy(), self.indptr.copy()), shape=self.shape)
        A.eliminate_zeros()
        return A


def _canonical_csr(A: sp.spmatrix) -> sp.csr_matrix:
    """A as CSR with sorted indices, each entry once (a copy only where A is not already)."""
    A = sp.csr_matrix(A)
    if not A.has_canonical_format:
        A = A.copy()
        A.sum_duplicates()
    return A


def _mesh_memo(store: dict, tmesh, key: tuple, make, size: int):
    """``make()`` remembered in ``store`` under (the mesh, ``key``): the mesh by identity (an id
    alone could be reused by a later mesh), at most ``size`` entries."""
    full = (id(tmesh), *key)
    hit = store.get(full)
    if hit is not None and hit[0] is tmesh:
        return hit[1]
    out = make()
    if len(store) >= size:
        store.clear()
    store[full] = (tmesh, out)
    return out


_UNIT_BLOCKS: dict = {}


def _unit_box_blocks(tmesh: TransitionMesh, nodal: np.ndarray, elems: np.ndarray, name: str, nu: float, n: int,
                     scale: np.ndarray | None, incompatible: bool):
    """_box_assembly of one material's elements at E = 1 Pa and rho = 1 kg/m^3, remembered per
    mesh: K is linear in E at fixed nu (Wilson's condensed modes too) and M in rho, so a site
    that changes a modulus or a density scales these, and a calibration's Jacobian, which
    changes one material per column, assembles none of the others again."""
    import hashlib

    key = (name, nu, incompatible, None if scale is None else hashlib.sha1(np.ascontiguousarray(scale).tobytes()).hexdigest())
    return _mesh_memo(_UNIT_BLOCKS, tmesh, key, lambda: _box_assembly(tmesh.mesh, nodal, elems, *lame(1.0, nu), 1.0, n,
                                                                        scale, incompatible=incompatible), 4 * len(MATERIALS))


_BOUNDARY_FORMS: dict = {}


def _boundary_forms(tmesh: TransitionMesh, boundaries: tuple[str, ...]) -> dict:
    """Per material owning facets of ``boundaries``: (B_n, B_t), the integrals of u_n v_n and
    u_t . v_t over them, so that a_n B_n + a_t B_t is a dashpot or spring boundary of any
    coefficients (remembered per mesh: the facet bases cost more than the sums)."""
    return _mesh_memo(_BOUNDARY_FORMS, tmesh, boundaries, lambda: _integrate_boundary_forms(tmesh, boundaries), 8)


def _integrate_boundary_forms(tmesh: TransitionMesh, boundaries: tuple[str, ...]) -> dict:
    from skfem import BilinearForm, ElementHex1, ElementVector, FacetBasis, asm
    from skfem.helpers import dot

    @BilinearForm
    def normal(u, v, w):
        return dot(u, w.n) * dot(v, w.n)

    @BilinearForm
    def tangential(u, v, w):
        return dot(u, v) - dot(u, w.n) * dot(v, w.n)

    mesh = tmesh.mesh
    facets = np.concatenate([tmesh.boundaries[b] for b in boundaries]) if boundaries else np.zeros(0, dtype=int)
    owner = tmesh.material_of_element[mesh.f2t[0, facets]]
    out = {}
    for k, name in enumerate(MATERIALS):
        sel = facets[owner == k]
        if sel.size:
            fb = FacetBasis(mesh, ElementVector(ElementHex1()), facets=sel, intorder=3)
            out[name] = (asm(normal, fb).tocsr(), asm(tangential, fb).tocsr())
    return out


def nodal_areas(mesh, facets: np.ndarray) -> np.ndarray:
    """Tributary area of every node on ``facets``: the integral of its hat function."""
    from skfem import ElementHex1, FacetBasis, LinearForm, asm

    if facets.size == 0:
        return np.zeros(mesh.p.shape[1])

    @LinearForm
    def one(v, w):
        return v

    return asm(one, FacetBasis(mesh, ElementHex1(), facets=facets, intorder=3))


def _match_nodes(p: np.ndarray, a: np.ndarray, b: np.ndarray, tol: float = 1e-7) -> np.ndarray:
    """For each node in ``a``, the node in ``b`` at the same coordinates."""
    from scipy.spatial import cKDTree

    dist, j = cKDTree(p[:, b].T).query(p[:, a].T)
    if np.any(dist > tol):
        raise RuntimeError(f"{int((dist > tol).sum())} interface nodes have no partner (mesh not conformal)")
    return b[j]


def supported_effects_3d() -> tuple[str, ...]:
    return tuple(name for name, kind in kinds().items() if kind.acts_in_3d)


def _check_effects(site: Site) -> None:
    for e in site.effects:
        kind = get(e.kind)
        if kind.refused_in_3d:
            raise ValueError(f"effect {e.kind!r} is {kind.in_3d}")
        if not kind.acts_in_3d:
            raise ValueError(f"effect {e.kind!r} is not modelled in the 3D model yet; the 3D model takes "
                             f"{', '.join(supported_effects_3d())}")


@dataclass(frozen=True)
class ContactNodes:
    """The sleeper-ballast contact: sleeper-bottom nodes, their ballast-top partners, and the
    tangential tie stiffness (the normal penalty before any effect changes it)."""
    sleeper_node: np.ndarray
    ballast_node: np.ndarray
    tie_stiffness: np.ndarray


def solid_properties(site: Site, tmesh: TransitionMesh, lay) -> tuple[Solid3D, ContactNodes]:
    """Every per-element property of the 3D model (the contract's Solid3D table), then changed
    by the site's effects (each kind's ``solid_3d``):
    - each element's Young's modulus factor: solid3d.slab_support_modulus_factor on the
      sub-ballast and first soil layer under the base slab, one elsewhere;
    - the sleeper-ballast contact: normal penalty k = factor * E_ballast * A_node / h_element
      (with solid3d's under-sleeper pad in series), no damping, no gap;
    - the rail pads, one per rail seat (ballasted and slab).
    """
    mesh, geom = tmesh.mesh, tmesh.geometry
    p = mesh.p
    centre = p[:, mesh.t].mean(axis=1)  # element centres (3, ne)
    material_index = tmesh.material_of_element
    factor = np.ones(mesh.t.shape[1])
    slab_factor = site.solid3d.slab_support_modulus_factor
    if slab_factor != 1.0:  # the base slab's support
        below = np.isin(material_index, [MATERIALS.index(m) for m in ("sub_ballast", "soil_1")])
        factor[below & (centre[0] < 0) & (centre[1] <= site.solid3d.base_slab_half_width_m + 1e-9)] *= slab_factor
    support = np.isin(material_index, [MATERIALS.index(m) for m in SPOT_LAYERS]) & (
        centre[1] <= site.solid3d.sleeper_length_m / 2 + 1e-9)

    # sleeper-ballast contact: sleeper bottom nodes against the coincident ballast-top nodes
    areas = nodal_areas(mesh, tmesh.boundaries["contact"])
    sl_nodes = np.unique(mesh.facets[:, tmesh.boundaries["contact"]])
    ballast_nodes = np.unique(mesh.t[:, material_index == MATERIALS.index("ballast")])
    ballast_top = ballast_nodes[np.abs(p[2, ballast_nodes]) < 1e-9]
    partner = _match_nodes(p, sl_nodes, ballast_top) if sl_nodes.size else np.zeros(0, dtype=int)
    h_below = geom.layer_divisions[0][0] * (geom.layer_depths[1] - geom.layer_depths[0])
    E_ballast = material(site.materials3d, "ballast")["youngs_modulus_pa"]
    k_n = site.solid3d.contact_penalty_factor * E_ballast * areas[sl_nodes] / h_below
    sleeper_of_node = _sleeper_of(p[0, sl_nodes], geom)
    k_usp = site.solid3d.under_sleeper_pad_stiffness_n_per_m
    if k_usp > 0:  # pads in series with the penalty, spread over each sleeper by tributary area
        share = areas[sl_nodes] / np.bincount(sleeper_of_node, areas[sl_nodes])[sleeper_of_node]
        k_n = 1.0 / (1.0 / k_n + 1.0 / (k_usp * share))

    ballasted = lay.sleeper > 0
    k_rp = np.where(ballasted, site.ballasted.rail_pad_stiffness_n_per_m, site.slab.rail_pad_stiffness_n_per_m)
    c_rp = np.where(ballasted, site.ballasted.rail_pad_damping_ns_per_m, site.slab.rail_pad_damping_ns_per_m)
    table = Solid3D(
        elements=property_table("3d", "elements", {"modulus_factor": factor}),
        contact=property_table("3d", "contact", {"k": k_n, "c": np.zeros_like(k_n), "gap": np.zeros(sl_nodes.size)},
                               p[0, sl_nodes]),
        rail_pads=property_table("3d", "rail_pads", {"k": k_rp, "c": c_rp}, lay.sleeper_x),
        centre=centre, material=np.asarray(MATERIALS)[material_index], support=support,
        contact_area=areas[sl_nodes], contact_sleeper=sleeper_of_node, rail_pad_sleeper=lay.sleeper,
        spacing=site.layout.sleeper_spacing_m)
    for e in site.effects:  # as each kind's entry says
        if (apply := get(e.kind).solid_3d) is not None:
            apply(e.parameters, table)
    return table, ContactNodes(sl_nodes, partner, k_n)


_SOLID_CACHE: dict = {}


def _solid_matrices_cached(tmesh, mats, absorbing, factors, spring, incompatible):
    """solid_matrices, remembered for the last mesh, materials and modulus factors: a
    calibration's Jacobian assembles the site once per parameter, and half of them (the pads,
    the contact) leave the solid as it was (1.4 of 1.8 s per assembly at the 0.6 m mesh)."""
    import hashlib

    key = (mats, absorbing, spring, incompatible, hashlib.sha1(np.ascontiguousarray(factors).tobytes()).hexdigest())
    return _mesh_memo(_SOLID_CACHE, tmesh, key, lambda: solid_matrices(tmesh, mats, absorbing, modulus_factor=factors,
                                                                        spring_boundary=spring,
                                                                        incompatible=incompatible), 1)


def assemble_track_3d(site: Site, *, tmesh: TransitionMesh | None = None,
                      progress=None, geostatic: bool = True) -> TrackSystem:
    """Build the 3D TrackSystem of the site (mesh from the cache, or built with gmsh).
    ``geostatic=False`` leaves out the geostatic boundary tractions (one factorisation): for
    K, M and C alone (receptances, their parameter derivatives).

    The solid (elasticity, Rayleigh damping, absorbing boundaries), then what couples to it in
    the triplets ``t``: the sleeper-ballast and slab contact, the rail on its pads, the
    constraints; then the geostatic state and the solver backend."""
    _check_effects(site)
    tmesh = transition_mesh(site, progress=progress) if tmesh is None else tmesh
    if progress:
        progress(f"assembling {tmesh.mesh.t.shape[1]} hexahedra, {3 * tmesh.mesh.p.shape[1]} solid dofs")
    lay = build_layout(site)
    props3d, cn = solid_properties(site, tmesh, lay)
    factors = props3d.elements["modulus_factor"]
    absorbing, spring = _absorbing(site, tmesh)
    incompatible = STRUCTURAL if site.solid3d.structural_element == "incompatible_modes" else ()
    nodal, Ks, Ms, Cs, fs, props = _solid_matrices_cached(tmesh, site.materials3d, absorbing, factors, spring,
                                                          incompatible)
    n_solid = Ks.shape[0]
    t = Triplets()
    t.n = n_solid
    contact = _contact(site, tmesh, t, nodal, props3d, cn)
    rw, rth, seat_nodes, centre_nodes = _rail_on_pads(site, tmesh, lay, t, nodal, props3d)
    n_full = t.n
    free, index = free_dofs(n_full, _constraints(site, tmesh, nodal, rw, rth))

    def full(A, store):
        return restrict_to_free(A, store, index)

    t.spring(contact.top, contact.bottom, contact.k, contact.c)  # unilateral normal contact: closed in K
    K, M, C = full(Ks, t.k), full(Ms, t.m), full(Cs, t.c)
    H = hysteretic_matrix(site, tmesh, factors, full)
    f = t.load_vector(np.concatenate([fs, np.zeros(n_full - n_solid)]))
    backend = resolve_backend(site.solid3d.linear_solver)
    options = _solver_options(site, backend, tmesh.mesh.p, nodal, free, n_full)
    f_free = _geostatic_state(tmesh, nodal, K, f[free], index, backend, options) if geostatic else f[free]
    uni = Unilateral(dof_top=index[contact.top], dof_bottom=index[contact.bottom], stiffness=contact.k,
                     damping=contact.c, gap=contact.gap, sleeper=contact.sleeper)
    rail = Rail(lay.node_x, index[rw], index[rth], site.rail.bending_stiffness_n_m2)
    probes = Probes(sleeper=lay.sleeper, sleeper_x=lay.sleeper_x, sleeper_dof=index[nodal[2, seat_nodes]],
                    rail_node=lay.node_at(lay.sleeper_x))
    solid = SolidModel(tmesh, n_solid, free, index, nodal, props, np.stack([cn.sleeper_node, cn.ballast_node], axis=1),
                       seat_nodes, centre_nodes, modulus_factor=factors, initial_k0=at_rest_ratios(site),
                       scalar_mass=Ms[nodal[0]][:, nodal[0]].tocsr())  # the x-x block (each component's)
    largest = props[MATERIALS[int(np.argmax(np.bincount(tmesh.material_of_element)))]]
    return TrackSystem("3d", K, M, C, f_free, rail, uni, probes, lay, backend=backend, solid=solid, H=H,
                       solver_options=options, factor_precision=site.solid3d.factor_precision,
                       time_step_s=site.solid3d.time_step_s,
                       spectral_radius_infinity=site.solid3d.spectral_radius_infinity,
                       passby_observer=SolidPassbyObserver,
                       rayleigh=(largest["rayleigh_alpha_per_s"], largest["rayleigh_beta_s"]))


def hysteretic_matrix(site: Site, tmesh: TransitionMesh, factors: np.ndarray, full) -> sp.csc_matrix | None:
    """H = 2 xi K_geo, the geomaterials' stiffness (modulus factors included) times twice the
    hysteretic damping ratio: A(w) = K + i H + i w C - w^2 M in the harmonic solves (a complex
    modulus E (1 + 2 i xi)); None when solid3d.soil_hysteretic_damping_ratio is 0."""
    xi = site.solid3d.soil_hysteretic_damping_ratio
    if xi == 0.0:
        return None
    _, K_geo, *_ = solid_matrices(tmesh, site.materials3d, absorbing=(), modulus_factor=factors,
                                  materials=GEOMATERIALS)
    return (2.0 * xi) * full(K_geo, [])


def _absorbing(site: Site, tmesh: TransitionMesh) -> tuple[tuple[str, ...], tuple[str, float] | None]:
    """The Lysmer boundaries, and the viscous-spring bottom (its boundary and depth) where the
    site puts the half-space of the last soil layer below the model."""
    absorbing = ("lateral", "end_slab", "end_ballasted")
    if site.solid3d.bottom_boundary != "viscous_spring":
        return absorbing, None
    return absorbing + ("bottom",), ("bottom", float(tmesh.geometry.layer_depths[-1]))


@dataclass(frozen=True)
class _Contact:
    """The unilateral normal contact elements: sleeper-ballast first, then base slab on sub-ballast."""

    top: np.ndarray  # the upper node's vertical dof (full numbering)
    bottom: np.ndarray
    k: np.ndarray
    c: np.ndarray
    gap: np.ndarray
    sleeper: np.ndarray  # the sleeper an element belongs to; 0 for the slab's


def _contact(site: Site, tmesh: TransitionMesh, t: Triplets, nodal: np.ndarray, props3d, cn) -> _Contact:
    """Penalty contact under the sleepers and (slab_support = "contact") under the base slab: the
    tangential ties go into ``t``; the normal elements are returned (unilateral in the pass-by)."""
    sl_nodes, partner = cn.sleeper_node, cn.ballast_node
    for axis in (0, 1):  # tangential ties
        t.spring(nodal[axis, sl_nodes], nodal[axis, partner], cn.tie_stiffness, np.zeros_like(cn.tie_stiffness))
    # the base slab on the sub-ballast: the same penalty contact, a void under the slab end where
    # the site gives one
    slab_nodes, slab_partner, k_slab, gap_slab = slab_support_contact(site, tmesh)
    for axis in (0, 1):
        t.spring(nodal[axis, slab_nodes], nodal[axis, slab_partner], k_slab, np.zeros_like(k_slab))
    return _Contact(top=np.concatenate([nodal[2, sl_nodes], nodal[2, slab_nodes]]),
                    bottom=np.concatenate([nodal[2, partner], nodal[2, slab_partner]]),
                    k=np.concatenate([props3d.contact["k"], k_slab]),
                    c=np.concatenate([props3d.contact["c"], np.zeros_like(k_slab)]),
                    gap=np.concatenate([props3d.contact["gap"], gap_slab]),
                    sleeper=np.concatenate([props3d.contact_sleeper, np.zeros(slab_nodes.size, dtype=int)]))


def _rail_on_pads(site: Site, tmesh: TransitionMesh, lay, t: Triplets, nodal: np.ndarray, props3d):
    """The rail (beam dofs appended to ``t``) on its rail pads, each tied to the solid's nodes
    under its rail seat; returns the rail's w and theta dofs, the seat nodes and the sleepers'
    centre nodes."""
    p, geom = tmesh.mesh.p, tmesh.geometry
    rw, rth = t.rail(site, lay, G)
    z_top = np.where(lay.sleeper > 0, -geom.sleeper_height, -(geom.pad_thickness + geom.block_height))
    seat_nodes = _nodes_at(p, np.stack([lay.sleeper_x, np.full(lay.sleeper.size, geom.rail_offset), z_top]))
    n_ballasted = int((lay.sleeper > 0).sum())
    centre_nodes = _nodes_at(p, np.stack([lay.sleeper_x[lay.sleeper > 0], np.zeros(n_ballasted),
                                          np.full(n_ballasted, -geom.sleeper_height)]))
    k_rp, c_rp = props3d.rail_pads["k"], props3d.rail_pads["c"]
    # each pad spreads over the nodes along the rail within the sleeper width (trapezoidal
    # weights): a single-node tie would leave a lifted sleeper free to pitch about it
    rail_at_seat = rw[lay.node_at(lay.sleeper_x)]
    for k, (xc, zt) in enumerate(zip(lay.sleeper_x, z_top, strict=True)):
        nodes, weights = _pad_patch(p, xc, geom.rail_offset, zt, geom.sleeper_half_width)
        t.spring(np.full(nodes.size, rail_at_seat[k]), nodal[2, nodes], k_rp[k] * weights, c_rp[k] * weights)
    return rw, rth, seat_nodes, centre_nodes


def _constraints(site: Site, tmesh: TransitionMesh, nodal: np.ndarray, rw: np.ndarray, rth: np.ndarray) -> np.ndarray:
    """The fixed dofs: the bottom (unless on its viscous-spring boundary), u_y = 0 on the symmetry
    plane, the rail-end slopes (as in 2D)."""
    mesh = tmesh.mesh
    bottom = nodal[:, np.unique(mesh.facets[:, tmesh.boundaries["bottom"]])].ravel()
    return np.concatenate([bottom if site.solid3d.bottom_boundary == "fixed" else np.zeros(0, dtype=int),
                           nodal[1, np.unique(mesh.facets[:, tmesh.boundaries["symmetry"]])],
                           rail_end_constraints(rw, rth, site.layout.rail_end_condition)])


def _solver_options(site: Site, backend: str, p: np.ndarray, nodal: np.ndarray, free: np.ndarray, n_full: int) -> dict:
    """The backend's options: the rigid-body near-nullspace for AMG and PETSc, PETSc's method."""
    options = {"near_nullspace": rigid_body_modes(p, nodal, free, n_full)} if backend in ("amg", "petsc") else {}
    if backend == "petsc":
        options["method"] = site.solid3d.petsc_method
        options["out_of_core"] = site.solid3d.petsc_out_of_core
    return options


def _geostatic_state(tmesh: TransitionMesh, nodal: np.ndarray, K, f_free: np.ndarray, index: np.ndarray,
                     backend: str, options: dict) -> np.ndarray:
    """The load with the geostatic state: rollers on the absorbing boundaries, whose reactions
    become constant boundary tractions, so that the dashpot-bounded model rests in that state
    under gravity."""
    b = tmesh.boundaries
    rollers = np.concatenate([nodal[1, np.unique(tmesh.mesh.facets[:, b["lateral"]])],
                              nodal[0, np.unique(tmesh.mesh.facets[:, np.concatenate([b["end_slab"],
                                                                                      b["end_ballasted"]])])]])
    return geostatic_load(K, f_free, index[np.unique(rollers)], backend, options)


def slab_support_contact(site: Site, tmesh: TransitionMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The base slab's bottom nodes, their sub-ballast partners, the normal (and tangential)
    penalty k = factor * E_sub_ballast * A_node / h_element, and each node's initial gap (the
    site's slab-end void over x in [-slab_end_gap_length_m, 0]). Empty when the slab is bonded."""
    mesh, geom = tmesh.mesh, tmesh.geometry
    facets = tmesh.boundaries.get("slab_contact", np.zeros(0, dtype=int))
    if facets.size == 0:
        empty = np.zeros(0)
        return empty.astype(int), empty.astype(int), empty, empty
    p = mesh.p
    top = np.unique(mesh.facets[:, facets])
    sub = np.unique(mesh.t[:, tmesh.material_of_element == MATERIALS.index("sub_ballast")])
    depth = geom.layer_depths[1]
    partner = _match_nodes(p, top, sub[np.abs(p[2, sub] - depth) < 1e-9])
    h_below = geom.layer_divisions[1][0] * (geom.layer_depths[2] - geom.layer_depths[1])
    E = site.materials3d.sub_ballast_youngs_modulus_pa
    k = site.solid3d.contact_penalty_factor * E * nodal_areas(mesh, facets)[top] / h_below
    so = site.solid3d
    in_void = (so.slab_end_gap_length_m > 0) & (p[0, top] >= -so.slab_end_gap_length_m - 1e-9)
    gap = np.where(in_void, so.slab_end_gap_m, 0.0)
    return top, partner, k, gap


def rigid_body_modes(p: np.ndarray, nodal: np.ndarray, free: np.ndarray, n_full: int) -> np.ndarray:
    """The six rigid-body modes of the solid over the free dofs (AMG near-nullspace); rail dofs 0."""
    x, y, z = p
    modes = np.zeros((n_full, 6))
    for k in range(3):
        modes[nodal[k], k] = 1.0
    for j, (a, b, ca, cb) in enumerate(((1, 2, -z, y), (2, 0, -x, z), (0, 1, -y, x))):
        modes[nodal[a], 3 + j] = ca
        modes[nodal[b], 3 + j] = cb
    return np.ascontiguousarray(modes[free])


def geostatic_load(K: sp.csc_matrix, f: np.ndarray, rollers: np.ndarray, backend: str,
                   options: dict | None = None) -> np.ndarray:
    """Gravity load plus the reactions of normal rollers at ``rollers`` (free-dof indices).

    Solves K_OO u_O = f_O with u = 0 on the rollers; K u = f + r then holds for the unconstrained K
    with r the roller reactions, so the returned f + r makes the roller state the equilibrium.
    """
    rollers = rollers[rollers >= 0]
    other = np.setdiff1d(np.arange(K.shape[0]), rollers)
    K = K.tocsr()
    options = dict(options or {})
    if "near_nullspace" in options:
        options["near_nullspace"] = options["near_nullspace"][other]
    u_o = factorize(K[other][:, other], backend, **options).solve(f[other])
    out = f.copy()
    out[rollers] = K[rollers][:, other] @ u_o
    return out


class FreeRestriction:
    """The free-dof matrix (CSC) of a solid matrix (CSR over the first solid dofs) plus coupling
    triplets (full numbering): each entry's place on the result's pattern (-1: a constrained
    dof), found once per pattern; an assembly is then one pass over the values (``add_kept``)
    instead of SciPy's embedding, sum and slicing (0.7 of 0.95 s an assembly at 134 000 dofs).
    The same matrix as that sum, up to the order in which coinciding entries add (a pad and the
    solid entry at its node: a last-digit difference); entries that sum to exactly zero are
    dropped as a sparse sum drops them. Each remembered pattern holds about 12 bytes an entry
    (the solid pattern to compare with, the places, the result's indices): 0.5 GB for K, M, C
    and H at 134 000 dofs, as the mesh's unit blocks are kept for the next assembly too."""

    def __init__(self, A: sp.csr_matrix, rows: np.ndarray, cols: np.ndarray, index: np.ndarray) -> None:
        self.indptr_in, self.indices_in = A.indptr.copy(), A.indices.copy()
        self.rows, self.cols, self.index = rows.copy(), cols.copy(), index.copy()
        # the pattern: SciPy's embedding, sum and slicing, once, on ones (nothing cancels)
        n_solid, n_full = A.shape[0], index.size
        embedded = np.concatenate([A.indptr, np.full(n_full - n_solid, A.indptr[-1], dtype=A.indptr.dtype)])
        B = sp.csr_matrix((np.ones(A.indices.size), A.indices, embedded), shape=(n_full, n_full))
        if rows.size:
            B = B + sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n_full, n_full))
        free = np.flatnonzero(index >= 0)
        P = B[free][:, free].tocsc()
        P.sort_indices()
        self.indptr, self.indices = P.indptr.astype(np.int32), P.indices.astype(np.int32)
        places = places_on_free(P, index, A, rows, cols)
        self.places = places.astype(np.int32) if P.nnz < 2**31 - 1 else places
        self.n_solid_entries = A.indices.size

    def matches(self, A: sp.csr_matrix, rows: np.ndarray, cols: np.ndarray, index: np.ndarray) -> bool:
        return (np.array_equal(A.indptr, self.indptr_in) and np.array_equal(A.indices, self.indices_in)
                and np.array_equal(rows, self.rows) and np.array_equal(cols, self.cols)
                and np.array_equal(index, self.index))

    def __call__(self, A: sp.csr_matrix, values: np.ndarray) -> sp.csc_matrix:
        out = np.zeros(self.indices.size)
        add_kept(out, self.places[:self.n_solid_entries], A.data, distinct=True)  # a canonical matrix's
        add_kept(out, self.places[self.n_solid_entries:], values)
        n_free = self.indptr.size - 1
        B = sp.csc_matrix((out, self.indices.copy(), self.indptr.copy()), shape=(n_free, n_free))
        B.eliminate_zeros()
        return B


_FREE_RESTRICTIONS: list[FreeRestriction] = []  # the last few patterns (K, M, C, the hysteretic H)


def restrict_to_free(A: sp.spmatrix, store: list, index: np.ndarray) -> sp.csc_matrix:
    """The free-dof CSC matrix of the solid matrix ``A`` plus the triplets ``store`` (each
    (rows, cols, values), full numbering; ``index``: each full dof's free index, -1 fixed)."""
    A = _canonical_csr(A)
    rows = np.concatenate([s[0] for s in store]).astype(np.int64) if store else np.zeros(0, dtype=np.int64)
    cols = np.concatenate([s[1] for s in store]).astype(np.int64) if store else np.zeros(0, dtype=np.int64)
    values = np.concatenate([s[2] for s in store]).astype(float) if store else np.zeros(0)
    hit = next((f for f in _FREE_RESTRICTIONS if f.matches(A, rows, cols, index)), None)
    if hit is None:
        hit = FreeRestriction(A, rows, cols, index)
        _FREE_RESTRICTIONS.insert(0, hit)
        del _FREE_RESTRICTIONS[4:]
    return hit(A, values)


def _nodes_at(p: np.ndarray, pts: np.ndarray, tol: float = 1e-7) -> np.ndarray:
    from scipy.spatial import cKDTree

    dist, j = cKDTree(p.T).query(pts.T)
    if np.any(dist > tol):
        bad = pts[:, np.argmax(dist)]
        raise RuntimeError(f"no mesh node at ({bad[0]:.3f}, {bad[1]:.3f}, {bad[2]:.3f}) m")
    return j


def _pad_patch(p: np.ndarray, xc: float, y: float, z: float, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Nodes on the line (y, z) within |x - xc| <= half, and their trapezoidal weights (sum 1)."""
    on = np.flatnonzero((np.abs(p[1] - y) < 1e-7) & (np.abs(p[2] - z) < 1e-7) & (np.abs(p[0] - xc) <= half + 1e-7))
    on = on[np.argsort(p[0, on])]
    x = p[0, on]
    if on.size == 1:
        return on, np.ones(1)
    w = np.zeros(on.size)
    dx = np.diff(x)
    w[:-1] += dx / 2
    w[1:] += dx / 2
    return on, w / w.sum()


def _sleeper_of(x: np.ndarray, geom) -> np.ndarray:
    out = np.zeros(x.size, dtype=int)
    for i, f in enumerate(geom.sleepers, start=1):
        out[(x >= f.x0 - 1e-9) & (x <= f.x1 + 1e-9)] = i
    return out


__all__ = ["assemble_track_3d", "SolidModel", "lame", "wave_speeds", "solid_matrices"]
