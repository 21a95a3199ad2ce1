"""Where the 3D mesh lines go: breakpoints of the geometry and the element divisions between them.

The 3D transition is a tensor-product geometry: every material boundary lies on a plane x, y or
z = constant (z is depth, positive downward, as the 2D model's displacements). The plan is cut
at every sleeper, top-block and rail-seat edge; each interval is divided uniformly (near the
track) or with geometric grading (laterally and with depth), so the mesh is structured hexahedra.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tz3d.params import Site


def uniform_fractions(length: float, size: float, minimum: int = 1) -> np.ndarray:
    """Cumulative node fractions (0, 1] of a uniform division with elements of at most ``size``."""
    n = max(minimum, int(np.ceil(length / size - 1e-9)))
    return np.arange(1, n + 1) / n


def graded_fractions(length: float, first: float, growth: float, largest: float) -> np.ndarray:
    """Cumulative fractions of a division whose element sizes grow geometrically from ``first``.

    Sizes first, first*g, first*g^2, ... capped at ``largest``, then scaled to fit ``length``.
    """
    sizes = []
    h = min(first, length)
    while sum(sizes) + 0.5 * h < length:
        sizes.append(h)
        h = min(h * growth, largest)
    sizes = np.asarray(sizes or [length])
    return np.cumsum(sizes) / sizes.sum()


@dataclass(frozen=True)
class Footprint:
    """A box in plan (x0, x1, y0, y1)."""

    x0: float
    x1: float
    y0: float
    y1: float

    def contains(self, x: float, y: float) -> bool:
        return self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1


@dataclass(frozen=True)
class Geometry:
    """Breakpoints and divisions of the 3D transition (all in metres)."""

    x_breaks: np.ndarray
    x_divisions: list
    y_breaks: np.ndarray
    y_divisions: list
    layer_names: tuple
    layer_depths: np.ndarray  # interfaces, 0 = sleeper bottom / top of ballast and base slab
    layer_divisions: list
    sleepers: list  # Footprint of each ballasted sleeper, sleeper 1 first
    blocks: list  # Footprint of each top block
    sleeper_height: float
    sleeper_divisions: np.ndarray
    pad_thickness: float
    block_height: float
    block_divisions: np.ndarray
    base_slab_half_width: float
    rail_offset: float
    mesh_size: float  # target element edge along the track

    @property
    def sleeper_half_width(self) -> float:
        return 0.5 * (self.sleepers[0].x1 - self.sleepers[0].x0) if self.sleepers else 0.125

    @property
    def x_nodes(self) -> np.ndarray:
        return _nodes(self.x_breaks, self.x_divisions)

    @property
    def y_nodes(self) -> np.ndarray:
        return _nodes(self.y_breaks, self.y_divisions)

    @property
    def n_cells(self) -> tuple[int, int, int]:
        return (sum(d.size for d in self.x_divisions), sum(d.size for d in self.y_divisions),
                sum(d.size for d in self.layer_divisions))


def build_geometry(site: Site) -> Geometry:
    so = site.solid3d
    lay = site.layout
    h = so.mesh_size_m
    L = lay.sleeper_spacing_m
    x0, x1 = -site.n_railseats * L, site.n_sleepers * L
    ro, half_sl, bw = so.rail_offset_m, so.sleeper_length_m / 2, site.slab.top_block_width_m

    sleepers = [Footprint((i - 0.5) * L - so.sleeper_width_m / 2, (i - 0.5) * L + so.sleeper_width_m / 2, 0.0, half_sl)
                for i in range(1, site.n_sleepers + 1)]
    blocks = []
    if site.n_railseats:
        block_len = lay.slab_module_length_m / lay.blocks_per_module
        n_blocks = round(lay.slab_length_m / block_len)
        g = so.top_block_gap_m / 2
        blocks = [Footprint(-(j + 1) * block_len + g, -j * block_len - g, ro - bw / 2, ro + bw / 2)
                  for j in range(n_blocks)]
    seats = [-(k - 0.5) * L for k in range(1, site.n_railseats + 1)]
    xs = [x0, x1, 0.0, *seats]
    for f in sleepers:
        xs += [f.x0, (f.x0 + f.x1) / 2, f.x1]
    for f in blocks:
        xs += [f.x0, f.x1]
    x_breaks = _unique(xs)
    x_div = [uniform_fractions(b - a, h) for a, b in zip(x_breaks[:-1], x_breaks[1:], strict=True)]

    near = max(half_sl, so.base_slab_half_width_m)
    y_breaks = _unique([0.0, ro - bw / 2, ro, ro + bw / 2, half_sl, so.base_slab_half_width_m, so.lateral_extent_m])
    y_div = []
    for a, b in zip(y_breaks[:-1], y_breaks[1:], strict=True):
        if b <= near + 1e-9:
            y_div.append(uniform_fractions(b - a, h))
        else:
            y_div.append(graded_fractions(b - a, h, so.mesh_growth, so.mesh_max_size_m))

    names = ("ballast", "sub_ballast", "soil_1", "soil_2")
    thick = [so.ballast_thickness_m, so.sub_ballast_thickness_m, so.soil_1_thickness_m, so.soil_2_thickness_m]
    depths = np.concatenate([[0.0], np.cumsum(thick)])
    # the ballast at least two elements thick and its elements at most half as tall as long, so that
    # refining h refines it too (0.6 and 0.3 m: 2 elements through 0.3 m of ballast, 0.15 m: 4)
    z_div = [uniform_fractions(thick[0], min(h / 2, thick[0] / 2)), uniform_fractions(thick[1], h)]
    last = thick[1] / z_div[1].size
    for t in thick[2:]:
        d = graded_fractions(t, last * so.mesh_growth, so.mesh_growth, so.mesh_max_size_m)
        z_div.append(d)
        last = t * (d[-1] - (d[-2] if d.size > 1 else 0.0))
    return Geometry(x_breaks, x_div, y_breaks, y_div, names, depths, z_div, sleepers, blocks,
                    so.sleeper_height_m, uniform_fractions(so.sleeper_height_m, h),
                    so.block_pad_thickness_m, so.top_block_height_m, uniform_fractions(so.top_block_height_m, h),
                    so.base_slab_half_width_m, ro, h)


def _nodes(breaks: np.ndarray, divisions: list) -> np.ndarray:
    parts = [breaks[:1]] + [a + (b - a) * d for a, b, d in zip(breaks[:-1], breaks[1:], divisions, strict=True)]
    return np.concatenate(parts)


def fractions_between(nodes: np.ndarray, a: float, b: float) -> np.ndarray:
    """Cumulative fractions (0, 1] of the mesh lines ``nodes`` that lie in (a, b]."""
    inside = nodes[(nodes > a + 1e-9) & (nodes <= b + 1e-9)]
    return (inside - a) / (b - a)


def _unique(values: list, tol: float = 1e-9) -> np.ndarray:
    v = np.sort(np.asarray(values, dtype=float))
    keep = np.concatenate([[True], np.diff(v) > tol])
    return v[keep]
