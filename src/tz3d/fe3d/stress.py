"""Element stresses of the 3D model: mean stress p and deviatoric stress q per hexahedron.

Soil-mechanics signs: p = -tr(sigma)/3 is positive in compression, q = sqrt(3/2 s:s) (von Mises)
with s the deviator. Evaluated at the element centre (one Gauss point), where a trilinear
hexahedron's stress is most accurate.
"""

from __future__ import annotations

import numpy as np

from tz3d.fe3d.assemble import lame
from tz3d.params.solid import MATERIALS


def element_strain(system, u_free: np.ndarray) -> np.ndarray:
    """(n_elements, 3, 3) small strain at each element centre."""
    from skfem import Basis, ElementHex1, ElementVector

    solid = system.solid
    b = Basis(solid.mesh, ElementVector(ElementHex1()), intorder=1)
    grad = b.interpolate(solid.solid_vector(u_free)).grad[..., 0]  # (3, 3, n_el)
    eps = 0.5 * (grad + grad.transpose(1, 0, 2))
    return eps.transpose(2, 0, 1)


def element_stress(system, u_free: np.ndarray) -> np.ndarray:
    """(n_elements, 3, 3) Cauchy stress (tension positive) at each element centre."""
    solid = system.solid
    eps = element_strain(system, u_free)
    lam = np.zeros(eps.shape[0])
    mu = np.zeros(eps.shape[0])
    for k, name in enumerate(MATERIALS):
        sel = solid.tmesh.material_of_element == k
        if sel.any():
            p = solid.material_properties[name]
            lam[sel], mu[sel] = lame(p["youngs_modulus_pa"], p["poisson_ratio"])
    tr = np.trace(eps, axis1=1, axis2=2)
    return 2 * mu[:, None, None] * eps + (lam * tr)[:, None, None] * np.eye(3)


def p_q(sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean stress p (compression positive) and deviatoric stress q of stress tensors (..., 3, 3)."""
    mean = np.trace(sigma, axis1=-2, axis2=-1) / 3
    s = sigma - mean[..., None, None] * np.eye(3)
    q = np.sqrt(1.5 * np.einsum("...ij,...ij->...", s, s))
    return -mean, q


def element_centres(system) -> np.ndarray:
    mesh = system.solid.mesh
    return mesh.p[:, mesh.t].mean(axis=1).T
