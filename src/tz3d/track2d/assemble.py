"""Assembly of the reduced 2D transition-zone model into a :class:`TrackSystem`.

Ballasted side, per sleeper (the seven-parameter substructure, paper Sec. 2.1.1): rail pad
(k_rp, c_rp) from the rail node to the rigid sleeper (m_s); bilinear ballast spring-damper
(k_b, c_b, unilateral with a gap) from the sleeper (or from the under-sleeper-pad node) to
the ballast mass (m_b); shear spring-damper (k_w, c_w) between adjacent ballast masses;
subgrade spring-damper (k_sb, c_sb) to ground.

Slab side (3MB): rail pads at the rail seats onto non-interacting top-block beams, block pads
node by node onto a continuous base-slab beam, and a Winkler bed under the base slab.
The rail ends sit at midspan; by default their slope is fixed (symmetry: an infinite
periodic track under gravity), optionally their deflection too (``rail_end_condition``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from tz3d.effects.registry import Support2D, get
from tz3d.layout import build_layout
from tz3d.params import G, Site
from tz3d.system import Probes, Rail, TrackSystem, Unilateral
from tz3d.track2d.elements import Triplets, free_dofs, rail_end_constraints


def support_properties(site: Site) -> dict[str, np.ndarray]:
    """Per-sleeper ballasted-side properties after the site's effects are applied."""
    b = site.ballasted
    n = site.n_sleepers
    props = {
        "k_b": np.full(n, b.ballast_stiffness_n_per_m), "c_b": np.full(n, b.ballast_damping_ns_per_m),
        "k_sb": np.full(n, b.subgrade_stiffness_n_per_m), "c_sb": np.full(n, b.subgrade_damping_ns_per_m),
        "k_w": np.full(max(n - 1, 0), b.shear_stiffness_n_per_m),
        "c_w": np.full(max(n - 1, 0), b.shear_damping_ns_per_m),
        "gap": np.zeros(n), "k_usp": np.zeros(n), "c_usp": np.zeros(n),
    }
    support = Support2D(props, (np.arange(1, n + 1) - 0.5) * site.layout.sleeper_spacing_m)
    for e in site.effects:  # each kind changes the support as its registry entry says
        if (apply := get(e.kind).support_2d) is not None:
            apply(e.parameters, support)
    return props


def assemble_track_2d(site: Site) -> TrackSystem:
    """Build K, M, C, gravity load, rail, unilateral elements and probes of the 2D model."""
    lay = build_layout(site)
    t = Triplets()
    h = lay.element_length

    # rail
    rw, rth = t.rail(site, lay, G)

    # ballasted side
    bal = site.ballasted
    props = support_properties(site)
    ns = site.n_sleepers
    bal_x = lay.sleeper_x[lay.sleeper > 0]
    bal_nodes = lay.node_at(bal_x)
    sleeper_dof = t.new_dofs(ns)
    ballast_dof = t.new_dofs(ns)
    t.mass(sleeper_dof, bal.sleeper_mass_kg, G)
    t.mass(ballast_dof, bal.ballast_mass_kg, G)
    t.spring(rw[bal_nodes], sleeper_dof, bal.rail_pad_stiffness_n_per_m, bal.rail_pad_damping_ns_per_m)
    contact_top = sleeper_dof.copy()
    usp = props["k_usp"] > 0
    if usp.any():  # pads glued under the sleeper: a massless node between pad and ballast
        pad_dof = t.new_dofs(int(usp.sum()))
        t.spring(sleeper_dof[usp], pad_dof, props["k_usp"][usp], props["c_usp"][usp])
        contact_top[usp] = pad_dof
    t.spring(contact_top, ballast_dof, props["k_b"], props["c_b"])
    if ns > 1:
        t.spring(ballast_dof[:-1], ballast_dof[1:], props["k_w"], props["c_w"])
    t.spring(ballast_dof, np.full(ns, -1), props["k_sb"], props["c_sb"])

    # slab side
    slab = site.slab
    nr = site.n_railseats
    seat_block_dof = np.zeros(0, dtype=int)
    if nr > 0:
        block_len = site.layout.slab_module_length_m / site.layout.blocks_per_module
        n_blocks = round(site.layout.slab_length_m / block_len)
        el_per_block = round(block_len / h)
        slab_nodes = np.arange(0, round(site.layout.slab_length_m / h) + 1)  # rail node indices x0..0
        base = t.new_dofs(2 * slab_nodes.size).reshape(-1, 2)
        t.beam_chain(base[:, 0], base[:, 1], slab.base_slab_bending_stiffness_n_m2,
                     slab.base_slab_mass_per_length_kg_per_m, h, G)
        trib = np.full(slab_nodes.size, h)
        trib[[0, -1]] = h / 2
        t.spring(base[:, 0], np.full(slab_nodes.size, -1),
                 slab.foundation_bed_modulus_n_per_m3 * slab.base_slab_width_m * trib,
                 slab.foundation_damping_ns_per_m2 * trib)
        block_w_at_node = {}
        for blk in range(n_blocks):
            nodes = blk * el_per_block + np.arange(el_per_block + 1)
            d = t.new_dofs(2 * nodes.size).reshape(-1, 2)
            t.beam_chain(d[:, 0], d[:, 1], slab.top_block_bending_stiffness_n_m2,
                         slab.top_block_mass_per_length_kg_per_m, h, G)
            tb = np.full(nodes.size, h)
            tb[[0, -1]] = h / 2
            t.spring(d[:, 0], base[nodes, 0], slab.block_pad_bed_modulus_n_per_m3 * slab.top_block_width_m * tb,
                     slab.block_pad_damping_ns_per_m2 * tb)
            for k, n in enumerate(nodes):
                block_w_at_node.setdefault(int(n), d[k, 0])
        seat_x = lay.sleeper_x[lay.sleeper < 0]
        seat_nodes = lay.node_at(seat_x)
        seat_block_dof = np.array([block_w_at_node[int(n)] for n in seat_nodes])
        t.spring(rw[seat_nodes], seat_block_dof, slab.rail_pad_stiffness_n_per_m, slab.rail_pad_damping_ns_per_m)

    # rail ends (at midspan): slope fixed (symmetry), w too if clamped; reduce to free dofs
    n_full = t.n
    free, index = free_dofs(n_full, rail_end_constraints(rw, rth, site.layout.rail_end_condition))

    def matrix(store: list) -> sp.csc_matrix:
        r = np.concatenate([s[0] for s in store])
        c = np.concatenate([s[1] for s in store])
        v = np.concatenate([s[2] for s in store])
        A = sp.csr_matrix((v, (r, c)), shape=(n_full, n_full))
        return A[free][:, free].tocsc()

    f = t.load_vector()

    uni = Unilateral(dof_top=index[contact_top], dof_bottom=index[ballast_dof], stiffness=props["k_b"],
                     damping=props["c_b"], gap=props["gap"], sleeper=np.arange(1, ns + 1))
    rail = Rail(lay.node_x, index[rw], index[rth], site.rail.bending_stiffness_n_m2)
    # lay.sleeper ascends (-Nr..-1, 1..Ns), and so do seat_x and seat_block_dof
    support_dof = np.concatenate([index[seat_block_dof], index[sleeper_dof]])
    probes = Probes(
        sleeper=lay.sleeper, sleeper_x=lay.sleeper_x, sleeper_dof=support_dof,
        rail_node=lay.node_at(lay.sleeper_x),
    )
    return TrackSystem("2d", matrix(t.k), matrix(t.m), matrix(t.c), f[free], rail, uni, probes, lay, banded=True,
                       time_step_s=site.analysis.time_step_s)
