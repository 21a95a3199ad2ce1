"""Sleeper and rail-seat positions, numbering and rail nodes along the track.

x = 0 is the interface; ballasted sleepers i = 1, 2, ... sit at x = (i - 1/2) L, slab rail
seats i = -1, -2, ... at x = -(|i| - 1/2) L, so the spacing is uniform across the transition.
The midspan of sleeper i is the middle of the bay between i and the next one further from
the transition (x = i L on the ballasted side, x = -|i| L on the slab side).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tz3d.params import Site


@dataclass(frozen=True)
class Layout:
    spacing: float
    x_start: float  # rail end on the slab side (x < 0)
    x_end: float  # rail end on the ballasted side
    element_length: float
    node_x: np.ndarray  # rail node positions
    sleeper: np.ndarray  # all support numbers, ascending: -Nr..-1, 1..Ns
    sleeper_x: np.ndarray

    @property
    def n_nodes(self) -> int:
        return self.node_x.size

    def node_at(self, x: float | np.ndarray) -> np.ndarray:
        """Index of the rail node at x (x must lie on a node)."""
        k = np.rint((np.asarray(x) - self.x_start) / self.element_length).astype(int)
        if np.any(np.abs(self.node_x[k] - x) > 1e-9):
            raise ValueError(f"x = {x} is not on a rail node")
        return k

    def sleeper_position(self, i: int) -> float:
        return float(self.sleeper_x[self.index_of(i)])

    def midspan_position(self, i: int) -> float:
        self.index_of(i)
        return i * self.spacing if i > 0 else -abs(i) * self.spacing

    def index_of(self, i: int) -> int:
        hit = np.flatnonzero(self.sleeper == i)
        if hit.size == 0:
            raise ValueError(f"no sleeper or rail seat {i}; the track has {self.sleeper.min()}..-1 "
                             f"and 1..{self.sleeper.max()}")
        return int(hit[0])

    def point_x(self, point: dict) -> float:
        """x of a rail point given as {sleeper, at} or {x_m} (measurement-spec style)."""
        if "x_m" in point:
            return float(point["x_m"])
        at = point.get("at", "railseat")
        if at == "railseat":
            return self.sleeper_position(int(point["sleeper"]))
        if at == "midspan":
            return self.midspan_position(int(point["sleeper"]))
        raise ValueError(f"rail point 'at' must be 'railseat' or 'midspan', got {at!r}")


def build_layout(site: Site) -> Layout:
    lay = site.layout
    L = lay.sleeper_spacing_m
    ns, nr = site.n_sleepers, site.n_railseats
    h = L / lay.elements_per_bay
    x0, x1 = -nr * L, ns * L
    n_el = round((x1 - x0) / h)
    node_x = x0 + h * np.arange(n_el + 1)
    numbers = np.concatenate([-np.arange(nr, 0, -1), np.arange(1, ns + 1)])
    sx = np.where(numbers > 0, (numbers - 0.5) * L, -(np.abs(numbers) - 0.5) * L)
    return Layout(L, x0, x1, h, node_x, numbers, sx)
