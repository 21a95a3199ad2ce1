"""Assembly of the reduced 2D transition-zone model into a :class:`TrackSystem`.

Ballasted side, per sleeper (the seven-parameter substructure, paper Sec. 2.1.1): rail pad
(k_rp, c_rp) from the rail node to the rigid sleeper (m_s); bilinear ballast spring-damper
(k_b, c_b, unilateral with a gap) from the sleeper (or from the under-sleeper-pad node) to
the ballast mass (m_b); shear spring-damper (k_w, c_w) between adjacent ballast masses;
subgrade spring-damper (k_sb, c_sb) to ground.

Slab side (3MB): rail pads at the rail seats onto non-interacting top-block beams, block pads
node by node onto a continuous base-slab beam, and a Winkler bed under the base slab
(optionally with a soil mass moving with it, slab.foundation_mass_kg_per_m).
The rail ends sit at midspan; by default their slope is fixed (symmetry: an infinite
periodic track under gravity), optionally their deflection too (``rail_end_condition``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from tz3d.layout import build_layout
from tz3d.params import G, Site
from tz3d.params.contract import Track2D, get
from tz3d.system import Probes, Rail, TrackSystem, Unilateral
from tz3d.track2d.elements import Triplets, free_dofs, rail_end_constraints


def slab_blocks(site: Site, h: float) -> tuple[int, int]:
    """The number of top blocks and of rail elements per block."""
    block_len = site.layout.slab_module_length_m / site.layout.blocks_per_module
    return round(site.layout.slab_length_m / block_len), round(block_len / h)


def properties_2d(site: Site) -> Track2D:
    """Every per-element property of the 2D model (the contract's Track2D table), from the
    site's uniform values, then changed by the site's effects (each kind's ``track_2d``)."""
    b, slab = site.ballasted, site.slab
    n, nr = site.n_sleepers, site.n_railseats
    h = site.layout.sleeper_spacing_m / site.layout.elements_per_bay
    n_blocks, el_per_block = slab_blocks(site, h) if nr > 0 else (0, 0)
    n_base = round(site.layout.slab_length_m / h) if nr > 0 else 0
    spacing = site.layout.sleeper_spacing_m

    def full(count: int, value: float) -> np.ndarray:
        return np.full(count, float(value))

    nb = max(n - 1, 0)
    block_len = site.layout.slab_module_length_m / site.layout.blocks_per_module
    table = Track2D.from_arrays({
        "sleeper": ({"k_rp": full(n, b.rail_pad_stiffness_n_per_m), "c_rp": full(n, b.rail_pad_damping_ns_per_m),
                     "m_s": full(n, b.sleeper_mass_kg), "k_usp": full(n, 0.0), "c_usp": full(n, 0.0),
                     "k_b": full(n, b.ballast_stiffness_n_per_m), "c_b": full(n, b.ballast_damping_ns_per_m),
                     "gap": full(n, 0.0), "m_b": full(n, b.ballast_mass_kg),
                     "k_sb": full(n, b.subgrade_stiffness_n_per_m), "c_sb": full(n, b.subgrade_damping_ns_per_m)},
                    (np.arange(1, n + 1) - 0.5) * spacing),
        "bay": ({"k_w": full(nb, b.shear_stiffness_n_per_m), "c_w": full(nb, b.shear_damping_ns_per_m)},
                np.arange(1, nb + 1) * spacing),
        "railseat": ({"k_rp": full(nr, slab.rail_pad_stiffness_n_per_m), "c_rp": full(nr, slab.rail_pad_damping_ns_per_m)},
                     -(np.arange(nr, 0, -1) - 0.5) * spacing),
        "block": ({"ei": full(n_blocks, slab.top_block_bending_stiffness_n_m2),
                   "m": full(n_blocks, slab.top_block_mass_per_length_kg_per_m),
                   "k_bp": full(n_blocks, slab.block_pad_bed_modulus_n_per_m3),
                   "c_bp": full(n_blocks, slab.block_pad_damping_ns_per_m2)},
                  -site.layout.slab_length_m + (np.arange(n_blocks) + 0.5) * block_len),
        "base": ({"ei": full(n_base, slab.base_slab_bending_stiffness_n_m2),
                  "m": full(n_base, slab.base_slab_mass_per_length_kg_per_m)},
                 -site.layout.slab_length_m + (np.arange(n_base) + 0.5) * h),
        "bed": ({"k_f": full(n_base + 1 if nr else 0, slab.foundation_bed_modulus_n_per_m3),
                 "c_f": full(n_base + 1 if nr else 0, slab.foundation_damping_ns_per_m2),
                 "m_f": full(n_base + 1 if nr else 0, slab.foundation_mass_kg_per_m)},
                -site.layout.slab_length_m + np.arange(n_base + 1 if nr else 0) * h),
    })
    for e in site.effects:  # each kind changes the tables as its entry says
        if (apply := get(e.kind).track_2d) is not None:
            apply(e.parameters, table)
    return table


def assemble_track_2d(site: Site, *, rail_shear_stiffness_n: float | None = None,
                      continuous_top_slab: bool = False) -> TrackSystem:
    """Build K, M, C, gravity load, rail, unilateral elements and probes of the 2D model.

    The keywords make a model of another form, for the synthetic generator only (``synth
    --form timoshenko``): a Timoshenko rail of that kappa G A, and the slab's top blocks joined
    into one continuous beam; the model that fits data never uses them."""
    lay = build_layout(site)
    t = Triplets()
    h = lay.element_length

    rw, rth = t.rail(site, lay, G, rail_shear_stiffness_n)

    props = properties_2d(site)
    sl = props.sleeper
    ns = site.n_sleepers
    sleeper_dof = _ballasted_side(t, rw[lay.node_at(lay.sleeper_x[lay.sleeper > 0])], props)
    contact_top, ballast_dof = sleeper_dof["contact_top"], sleeper_dof["ballast"]
    seat_block_dof = _slab_side(t, rw, lay, props, h, site.slab, continuous_top_slab) if site.n_railseats > 0 \
        else np.zeros(0, dtype=int)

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

    uni = Unilateral(dof_top=index[contact_top], dof_bottom=index[ballast_dof], stiffness=sl["k_b"],
                     damping=sl["c_b"], gap=sl["gap"], sleeper=np.arange(1, ns + 1))
    rail = Rail(lay.node_x, index[rw], index[rth], site.rail.bending_stiffness_n_m2, rail_shear_stiffness_n)
    # lay.sleeper ascends (-Nr..-1, 1..Ns), and so do seat_x and seat_block_dof
    support_dof = np.concatenate([index[seat_block_dof], index[sleeper_dof["sleeper"]]])
    probes = Probes(
        sleeper=lay.sleeper, sleeper_x=lay.sleeper_x, sleeper_dof=support_dof,
        rail_node=lay.node_at(lay.sleeper_x),
    )
    return TrackSystem("2d", matrix(t.k), matrix(t.m), matrix(t.c), f[free], rail, uni, probes, lay, banded=True,
                       time_step_s=site.analysis.time_step_s,
                       spectral_radius_infinity=site.analysis.spectral_radius_infinity)


def _ballasted_side(t: Triplets, rail_w: np.ndarray, props: Track2D) -> dict[str, np.ndarray]:
    """Per sleeper (the seven-parameter substructure, paper Sec. 2.1.1): rail pad from the rail
    node to the rigid sleeper, the bilinear ballast spring from the sleeper (or from the
    under-sleeper-pad node) to the ballast mass, shear springs between ballast masses, the
    subgrade to ground. Returns the sleeper, contact-top and ballast-mass dofs."""
    sl, bay = props.sleeper, props.bay
    ns = len(sl["k_b"])
    sleeper_dof = t.new_dofs(ns)
    ballast_dof = t.new_dofs(ns)
    t.mass(sleeper_dof, sl["m_s"], G)
    t.mass(ballast_dof, sl["m_b"], G)
    t.spring(rail_w, sleeper_dof, sl["k_rp"], sl["c_rp"])
    contact_top = sleeper_dof.copy()
    usp = sl["k_usp"] > 0
    if usp.any():  # pads glued under the sleeper: a massless node between pad and ballast
        pad_dof = t.new_dofs(int(usp.sum()))
        t.spring(sleeper_dof[usp], pad_dof, sl["k_usp"][usp], sl["c_usp"][usp])
        contact_top[usp] = pad_dof
    t.spring(contact_top, ballast_dof, sl["k_b"], sl["c_b"])
    if ns > 1:
        t.spring(ballast_dof[:-1], ballast_dof[1:], bay["k_w"], bay["c_w"])
    t.spring(ballast_dof, np.full(ns, -1), sl["k_sb"], sl["c_sb"])
    return {"sleeper": sleeper_dof, "contact_top": contact_top, "ballast": ballast_dof}


def _slab_side(t: Triplets, rw: np.ndarray, lay, props: Track2D, h: float, widths,
               continuous: bool = False) -> np.ndarray:
    """The 3MB slab: rail pads at the rail seats onto non-interacting top-block beams, block
    pads node by node onto a continuous base-slab beam, a Winkler bed under the base slab.
    Returns the top-block deflection dof under each rail seat; ``widths``: the site's slab
    section (the top-block and base-slab widths that turn bed moduli into springs);
    ``continuous``: the top blocks joined into one beam (:func:`_continuous_top_slab`)."""
    blocks = props.block
    n_blocks = len(blocks["ei"])
    n_base = len(props.base["ei"])
    el_per_block = n_base // n_blocks
    slab_nodes = np.arange(0, n_base + 1)  # rail node indices x0..0
    base = t.new_dofs(2 * slab_nodes.size).reshape(-1, 2)
    t.beam_chain(base[:, 0], base[:, 1], props.base["ei"], props.base["m"], h, G)
    trib = np.full(slab_nodes.size, h)
    trib[[0, -1]] = h / 2
    t.spring(base[:, 0], np.full(slab_nodes.size, -1), props.bed["k_f"] * widths.base_slab_width_m * trib,
             props.bed["c_f"] * trib)
    if props.bed["m_f"].any():  # the soil moving with the slab: inertia, not weight (its own soil carries that)
        t.mass(base[:, 0], props.bed["m_f"] * trib, 0.0)
    top = _continuous_top_slab if continuous else _top_blocks
    block_w_at_node = top(t, base[:, 0], blocks, el_per_block, h, widths.top_block_width_m)
    seat_nodes = lay.node_at(lay.sleeper_x[lay.sleeper < 0])
    seat_block_dof = np.array([block_w_at_node[int(n)] for n in seat_nodes])
    t.spring(rw[seat_nodes], seat_block_dof, props.railseat["k_rp"], props.railseat["c_rp"])
    return seat_block_dof


def _top_blocks(t: Triplets, base_w: np.ndarray, blocks: dict, el_per_block: int, h: float,
                width: float) -> dict[int, int]:
    """The non-interacting top blocks, each a beam on its block pads (tributary lengths) onto the
    base slab. Returns the block deflection dof at each slab node (the first block's where two
    blocks meet)."""
    block_w_at_node: dict[int, int] = {}
    for blk in range(len(blocks["ei"])):
        nodes = blk * el_per_block + np.arange(el_per_block + 1)
        d = t.new_dofs(2 * nodes.size).reshape(-1, 2)
        t.beam_chain(d[:, 0], d[:, 1], blocks["ei"][blk], blocks["m"][blk], h, G)
        tb = np.full(nodes.size, h)
        tb[[0, -1]] = h / 2
        t.spring(d[:, 0], base_w[nodes], blocks["k_bp"][blk] * width * tb, blocks["c_bp"][blk] * tb)
        for k, n in enumerate(nodes):
            block_w_at_node.setdefault(int(n), int(d[k, 0]))
    return block_w_at_node


def _continuous_top_slab(t: Triplets, base_w: np.ndarray, blocks: dict, el_per_block: int, h: float,
                         width: float) -> dict[int, int]:
    """A continuous top slab instead of non-interacting blocks: one beam over every slab node
    with each block's bending stiffness and mass on its elements, and its block pads lumped to
    the nodes by tributary length. Returns the top slab's deflection dof at each slab node."""
    n_el = base_w.size - 1
    nodes = t.new_dofs(2 * base_w.size).reshape(-1, 2)
    per_el = {key: np.repeat(blocks[key], el_per_block)[:n_el] for key in ("ei", "m", "k_bp", "c_bp")}
    t.beam_chain(nodes[:, 0], nodes[:, 1], per_el["ei"], per_el["m"], h, G)
    k_node, c_node = np.zeros(base_w.size), np.zeros(base_w.size)
    for out, key in ((k_node, "k_bp"), (c_node, "c_bp")):
        out[:-1] += per_el[key] * h / 2
        out[1:] += per_el[key] * h / 2
    t.spring(nodes[:, 0], base_w, k_node * width, c_node)
    return {i: int(d) for i, d in enumerate(nodes[:, 0])}
