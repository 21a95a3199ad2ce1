"""What frequencies a 3D mesh resolves: elements per shear wavelength in each geomaterial layer.

A wave is carried by a mesh of trilinear hexahedra with a phase error of a few per cent when it
spans about ELEMENTS_PER_WAVELENGTH elements (8 is the usual figure for linear elements; the
error grows with the square of h / lambda). A shear wave of frequency f has the wavelength
c_s / f, c_s = sqrt(G / rho), so a layer whose longest element edge is h resolves up to

    f_max = c_s / (ELEMENTS_PER_WAVELENGTH h).

Under the track (the sleepers' lateral extent, where the receptances and the pass-by are
measured) the mesh is uniform along the track and across it; beside it, and with depth, it
grows geometrically, so the far field and the deep layers resolve less. The near field decides
the band of a receptance or a calibration (``resolved_band_hz``), the depth too: an element
under the track limits the band at its own f_max when it lies within one wavelength of the
ballast top at that frequency (top depth d < c_s / f_max = ELEMENTS_PER_WAVELENGTH h); deeper,
the waves of the frequencies it cannot carry hardly reach it. The far field is reported beside
it: a mesh there too coarse for a frequency reflects rather than radiates it.
"""

from __future__ import annotations

import numpy as np

from tz3d.fe3d.mesh import element_extents
from tz3d.params import Site
from tz3d.params.solid import GEOMATERIALS, MATERIALS

ELEMENTS_PER_WAVELENGTH = 8


def shear_wave_speed(site: Site, layer: str) -> float:
    """c_s = sqrt(G / rho), G = E / (2 (1 + nu)), of a material of site.materials3d (m/s)."""
    m = site.materials3d
    e = getattr(m, f"{layer}_youngs_modulus_pa")
    nu = getattr(m, f"{layer}_poisson_ratio")
    return float(np.sqrt(e / (2.0 * (1.0 + nu)) / getattr(m, f"{layer}_density_kg_per_m3")))


def element_edges(tmesh) -> np.ndarray:
    """Each hexahedron's longest edge (its extent along x, y or z; the mesh is structured)."""
    return element_extents(tmesh.mesh).max(axis=0)


def under_track(tmesh) -> np.ndarray:
    """The elements whose centre lies within the sleepers' lateral extent (all without sleepers)."""
    centre_y = tmesh.mesh.p[1, tmesh.mesh.t].mean(axis=0)
    if not tmesh.geometry.sleepers:
        return np.ones(centre_y.size, dtype=bool)
    return centre_y <= max(f.y1 for f in tmesh.geometry.sleepers) + 1e-9


def resolved_frequencies(site: Site, tmesh) -> dict[str, dict[str, float]]:
    """Per geomaterial layer: its shear-wave speed, its longest element edge under the track and
    beside it, and the highest frequency each resolves (module docstring)."""
    h = element_edges(tmesh)
    near = under_track(tmesh)
    out = {}
    for layer in GEOMATERIALS:
        sel = tmesh.material_of_element == MATERIALS.index(layer)
        if not sel.any():
            continue
        c = shear_wave_speed(site, layer)
        h_near = float(h[sel & near].max()) if (sel & near).any() else float(h[sel].max())
        h_far = float(h[sel].max())
        out[layer] = {"shear_wave_speed_m_per_s": c, "element_under_track_m": h_near, "element_far_field_m": h_far,
                      "resolved_hz": c / (ELEMENTS_PER_WAVELENGTH * h_near),
                      "resolved_far_field_hz": c / (ELEMENTS_PER_WAVELENGTH * h_far)}
    return out


def resolved_band_hz(site: Site, tmesh) -> float:
    """The highest frequency the mesh resolves under the track, depth included (module
    docstring): the least c_s / (ELEMENTS_PER_WAVELENGTH h) of the geomaterial elements under
    the sleepers whose top lies less than ELEMENTS_PER_WAVELENGTH h below the ballast top."""
    h = element_edges(tmesh)
    top = tmesh.mesh.p[2, tmesh.mesh.t].min(axis=0)
    reached = under_track(tmesh) & (top < ELEMENTS_PER_WAVELENGTH * h)
    limits = []
    for layer in GEOMATERIALS:
        sel = (tmesh.material_of_element == MATERIALS.index(layer)) & reached
        if sel.any():
            limits.append(shear_wave_speed(site, layer) / (ELEMENTS_PER_WAVELENGTH * float(h[sel].max())))
    return min(limits)


def describe_resolution(site: Site, tmesh) -> str:
    """One line per layer for the logs and reports."""
    rows = [f"{layer}: c_s {v['shear_wave_speed_m_per_s']:.0f} m/s, element {v['element_under_track_m']:.2f} m "
            f"under the track -> {v['resolved_hz']:.0f} Hz ({v['element_far_field_m']:.2f} m beside it -> "
            f"{v['resolved_far_field_hz']:.0f} Hz)" for layer, v in resolved_frequencies(site, tmesh).items()]
    return (f"mesh {tmesh.geometry.mesh_size:g} m resolves (>= {ELEMENTS_PER_WAVELENGTH} elements per shear "
            f"wavelength) up to {resolved_band_hz(site, tmesh):.0f} Hz under the track: " + "; ".join(rows))
