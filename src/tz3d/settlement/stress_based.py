"""Stress-based settlement of the 3D model (paper Eqs. 14-15, Table 5).

Per geomaterial element, from the train-induced stresses p_am, q_am (maxima over a pass-by of
the increment over the gravity state) and the initial stresses p_ini, q_ini:
    eps1p(N) = eps1p0 (1 - exp(-B N)) (sqrt(p_am^2 + q_am^2) / p_a)^a
               / (m (1 + p_ini / p_am) + s / p_am - q_max / p_am)                   (Eq. 14)

The source writes q_ini + q_am where q_max stands here: the denominator is the distance
(m p + s - q) / p_am of the most loaded state from the limit line q = s + m p. The deviatoric
stress is a norm, and the norms of the initial and the train-induced deviators add only where
the two are aligned: the sum overstates q wherever the train's deviator turns away from the
gravity state's (beside the sleepers, and as the wheel approaches and leaves). Under the track
both are nearly vertical, so it changes little there (docs/assumptions.md: 64 % of the
settlement at the floor against 65 %; what moves it is the initial K0). q_max is the largest q
of the combined tensor sigma_ini + (sigma(t) - sigma_gravity) over the pass-by
(fe3d/stress.py), never more than q_ini + q_am.

and the settlement under a sleeper is the sum of eps1p_e H_e over its column (Eq. 15).
p_am, q_am and q_max enter Eq. 14 averaged over ``settlement3d.nonlocal_length_m`` within each
layer (:func:`nonlocal_average`: a granular layer's internal length, so that the law does not
follow the elastic stress concentration under the rigid sleeper's edges; docs/assumptions.md).
Unit choices (docs/assumptions.md): s is read in kPa (printed as Pa in the source, which would
make it negligible beside stresses of kPa); N counts vehicle passages, one load cycle per
passage as in the source's 3D procedure (its Section 2.2.2), in units of
``settlement3d.passage_unit`` (1 000 by default: the decade whose curve follows the trend the
source measured, docs/assumptions.md; in single passages and B = 0.2 the law saturates within
25 passages); p_a is likewise read as 100 kPa. This module evaluates the law once from one pass-by (the source's estimate,
``--single-pass``); the iterative loop of the source's Fig. 4 is ``settlement/loop3d.py``. Elements whose denominator falls
below DENOMINATOR_FLOOR (stress state at or beyond the law's limit line, which a linear elastic
analysis reaches under the sleeper edges) are capped there and counted (``elements_at_limit``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import xarray as xr

from tz3d.params import Site
from tz3d.params.site import Settlement, Settlement3D
from tz3d.params.solid import GEOMATERIALS, MATERIALS, at_rest_k0, at_rest_ratios, jaky_k0  # noqa: F401 (re-exported)
from tz3d.results import write_netcdf
from tz3d.results.schema import annotate, run_metadata
from tz3d.simulate import assemble, simulate_passby

DENOMINATOR_FLOOR = 0.5  # see the module docstring and docs/assumptions.md
S_UNIT_PA = 1e3  # Table 5's s is read in kPa


def permanent_strain(p_am, q_am, p_ini, q_max, *, m, s, eps1p0, b, a, cycles, p_a=100e3):
    """Eq. 14 (with q_max for q_ini + q_am, module docstring): permanent vertical strain after
    ``cycles`` (already scaled) load cycles.

    Returns (strain (n_cycles, n_elements), denominator before capping). Stresses in Pa,
    compression positive; the law parameters are scalars or per element.
    """
    p_am = np.asarray(p_am, dtype=float)
    safe = np.where(p_am > 0, p_am, np.nan)
    denom = m * (1 + p_ini / safe) + s / safe - q_max / safe
    amplitude = (np.sqrt(p_am**2 + q_am**2) / p_a) ** a
    b = np.broadcast_to(np.asarray(b, dtype=float), p_am.shape)
    growth = 1 - np.exp(-np.multiply.outer(np.atleast_1d(np.asarray(cycles, dtype=float)), b))  # (n_cycles, ne)
    eps = eps1p0 * growth * amplitude / np.maximum(denom, DENOMINATOR_FLOOR)
    return np.where(p_am > 0, eps, 0.0), denom


def law_parameters(site: Site, material: np.ndarray) -> dict[str, np.ndarray]:
    """Table 5 parameters per element (material indices), s converted to Pa."""
    p = site.settlement3d
    out = {k: np.zeros(material.size) for k in ("m", "s", "eps1p0", "b", "a")}
    for name in GEOMATERIALS:
        sel = material == MATERIALS.index(name)
        for k in out:
            out[k][sel] = getattr(p, f"{name}_{k}")
    out["s"] = out["s"] * S_UNIT_PA
    return out


NONLOCAL_REACH = 2.0  # the average's neighbours lie within this many lengths (the weight beyond: under 2 %)
NONLOCAL_CHUNK = 20_000  # elements whose neighbour pairs are held at once (bounds the memory on fine meshes)


def nonlocal_average(values: np.ndarray, centres: np.ndarray, volumes: np.ndarray, groups: np.ndarray,
                     length: float) -> np.ndarray:
    """Each element's value averaged over the elements of its own group (layer) with the weight
    volume * exp(-(r / length)^2), r the distance between centres: the nonlocal stress of a
    granular continuum with an internal length. ``values`` (n_fields, ne); ``length`` 0 gives
    them back unchanged."""
    values = np.atleast_2d(np.asarray(values, dtype=float))
    if length <= 0:
        return values
    from scipy.spatial import cKDTree

    out = np.empty_like(values)
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        tree = cKDTree(centres[idx])
        for lo in range(0, idx.size, NONLOCAL_CHUNK):  # the pairs of a chunk of elements at a time
            rows_of = np.arange(lo, min(lo + NONLOCAL_CHUNK, idx.size))
            W = cKDTree(centres[idx[rows_of]]).sparse_distance_matrix(tree, NONLOCAL_REACH * length,
                                                                       output_type="coo_matrix")
            other = rows_of[W.row] != W.col  # the element itself once, whether or not the pairs hold it
            rows = np.concatenate([W.row[other], np.arange(rows_of.size)])
            cols = np.concatenate([W.col[other], rows_of])
            r = np.concatenate([W.data[other], np.zeros(rows_of.size)])
            w = volumes[idx][cols] * np.exp(-((r / length) ** 2))
            den = np.bincount(rows, w, rows_of.size)
            for k in range(values.shape[0]):
                out[k, idx[rows_of]] = np.bincount(rows, w * values[k, idx][cols], rows_of.size) / den
    return out


def law_stresses(site: Site, passby) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 14's train-induced stresses p_am, q_am and q_max of a 3D pass-by, each averaged over
    ``settlement3d.nonlocal_length_m`` within its layer (:func:`nonlocal_average`); a pass-by
    without element volumes (written before 2026-12-24) is averaged by count."""
    names = ("p_am", "q_am", "q_max")
    raw = np.stack([np.asarray(passby[k]) for k in names])
    length = site.settlement3d.nonlocal_length_m
    if length <= 0:
        return raw[0], raw[1], raw[2]
    centres = np.column_stack([np.asarray(passby[k]) for k in ("element_x", "element_y", "element_z")])
    vol = np.asarray(passby["element_volume"]) if "element_volume" in passby else np.ones(raw.shape[1])
    avg = nonlocal_average(raw, centres, vol, np.asarray(passby["material"]), length)
    return avg[0], avg[1], avg[2]


def passby_strain(site: Site, passby: xr.Dataset, cycles) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 14 for every element of a 3D pass-by (its p_am, q_am, q_max averaged over the
    nonlocal length, p_ini and materials) after ``cycles`` scaled cycles: (strain (n_cycles,
    ne), denominator before capping)."""
    par = law_parameters(site, passby.material.values)
    p_am, q_am, q_max = law_stresses(site, passby)
    return permanent_strain(p_am, q_am, passby.p_ini.values, q_max,
                            m=par["m"], s=par["s"], eps1p0=par["eps1p0"], b=par["b"], a=par["a"], cycles=cycles,
                            p_a=site.settlement3d.reference_pressure_pa)


def column_operator(tmesh, elements: np.ndarray, footprints) -> np.ndarray:
    """(n_sleepers, n_elements) weights: row i sums eps_e H_e over the columns under sleeper i,
    averaged over the sleeper footprint by plan area (Eq. 15)."""
    mesh = tmesh.mesh
    pts = mesh.p[:, mesh.t[:, elements]]  # (3, 8, ne)
    lo, hi = pts.min(axis=1), pts.max(axis=1)
    cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
    area = (hi[0] - lo[0]) * (hi[1] - lo[1])
    height = hi[2] - lo[2]
    W = np.zeros((len(footprints), elements.size))
    for i, f in enumerate(footprints):
        inside = (cx > f.x0) & (cx < f.x1) & (cy > f.y0) & (cy < f.y1)
        if inside.any():
            # sum over depth of eps*H, averaged over the plan cells: weight = H * a_cell / A_footprint
            W[i, inside] = height[inside] * area[inside] / ((f.x1 - f.x0) * (f.y1 - f.y0))
    return W


def settlement_3d(site: Site, passby: xr.Dataset, tmesh, traffic_mgt: np.ndarray) -> xr.Dataset:
    """Settlement under every ballasted sleeper at the traffic points, from one 3D pass-by."""
    t0 = time.perf_counter()
    traffic_mgt = np.atleast_1d(np.asarray(traffic_mgt, dtype=float))
    e = passby.element.values
    mat = passby.material.values
    p3 = site.settlement3d
    eps, denom = passby_strain(site, passby, traffic_mgt * site.vehicle_passages_per_mgt / p3.passage_unit)
    W = column_operator(tmesh, e, tmesh.geometry.sleepers)
    settle = eps @ W.T  # (n_traffic, n_sleepers)
    sleepers = np.arange(1, W.shape[0] + 1)
    limit_data, limit_attrs = limit_state(site, passby, eps[-1], W, denom)
    ds = xr.Dataset(
        {"settlement": (("traffic_mgt", "sleeper"), settle), **limit_data,
         "permanent_strain": (("element",), eps[-1]),
         "p_am": (("element",), passby.p_am.values), "q_am": (("element",), passby.q_am.values),
         "p_ini": (("element",), passby.p_ini.values), "q_ini": (("element",), passby.q_ini.values),
         "q_max": (("element",), passby.q_max.values),
         "material": (("element",), mat)},
        coords={"traffic_mgt": traffic_mgt, "sleeper": sleepers, "layer": list(GEOMATERIALS),
                "x": ("sleeper", [0.5 * (f.x0 + f.x1) for f in tmesh.geometry.sleepers]),
                "element": e, **{k: ("element", passby[k].values) for k in ("element_x", "element_y", "element_z")}})
    ds.attrs.update(run_metadata("3d", site.digest(), time.perf_counter() - t0, int(passby.attrs["dofs"]),
                                 traffic_mgt.size, kind="settlement", law="stress-based (Eqs. 14-15)",
                                 cycles_per_mgt=site.cycles_per_mgt,
                                 vehicle_passages_per_mgt=site.vehicle_passages_per_mgt, passage_unit=p3.passage_unit,
                                 s_unit="kPa", nonlocal_length_m=p3.nonlocal_length_m, **limit_attrs,
                                 passby_wall_time_s=float(passby.attrs["wall_time_s"]),
                                 mesh_digest=tmesh.digest))
    return annotate(ds)


def layer_shares(eps: np.ndarray, W: np.ndarray, material: np.ndarray, *masks: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per geomaterial layer: its share of the settlement summed over the sleepers, then for
    each element mask the share of that layer's settlement from the elements in it (the
    elements at the denominator floor: a result that rests on them rests on the cap, not on
    Eq. 14; the plastic zone)."""
    per_element = eps * W.sum(axis=0)  # each element's contribution, summed over the sleepers
    total = per_element.sum()
    layer, of_layer = [], [[] for _ in masks]
    for name in GEOMATERIALS:
        sel = material == MATERIALS.index(name)
        amount = per_element[sel].sum()
        layer.append(amount / total if total > 0 else 0.0)
        for out, mask in zip(of_layer, masks, strict=True):
            out.append(per_element[sel & mask].sum() / amount if amount > 0 else 0.0)
    return np.array(layer), *(np.array(x) for x in of_layer)


def limit_state(site: Site, fields, eps: np.ndarray, W: np.ndarray, denom: np.ndarray) -> tuple[dict, dict]:
    """What of the settlement rests on the law's limit line, per layer: the data variables
    layer_share, capped_share (elements at DENOMINATOR_FLOOR) and plastic_share (the plastic
    zone: elements whose stress path over the pass-by reaches or crosses the limit line
    q = s + m p, denominator <= 0, where a linear elastic analysis no longer holds), and the
    attributes that say how many elements and where (``fields``: the pass-by's element fields
    or a dict of them)."""
    mat = np.asarray(fields["material"])
    den = np.nan_to_num(denom, nan=1.0)
    capped, plastic = den < DENOMINATOR_FLOOR, den <= 0.0
    par = law_parameters(site, mat)
    p_ini, q_ini = np.asarray(fields["p_ini"]), np.asarray(fields["q_ini"])
    at_rest_beyond = (par["m"] * p_ini + par["s"] - q_ini <= 0) & np.isin(mat, [MATERIALS.index(g) for g in GEOMATERIALS])
    layer, capped_share, plastic_share = layer_shares(eps, W, mat, capped, plastic)
    x = np.asarray(fields["element_x"])
    data = {"layer_share": (("layer",), layer), "capped_share": (("layer",), capped_share),
            "plastic_share": (("layer",), plastic_share)}
    attrs = {"elements_at_limit": int(capped.sum()), "plastic_elements": int(plastic.sum()),
             "plastic_elements_under_gravity": int(at_rest_beyond.sum()),
             "plastic_zone_x_m": json.dumps([round(float(x[plastic].min()), 2), round(float(x[plastic].max()), 2)]
                                            if plastic.any() else [])}
    return data, attrs


def passby_digest(site: Site) -> str:
    """Digest of what the pass-by depends on: not the settlement laws' parameters, except what
    sets its initial stresses p_ini, q_ini (the initial state, the m and OCR that give the K0)."""
    import dataclasses

    p3 = site.settlement3d
    initial = {"initial_stress_state": p3.initial_stress_state}
    if p3.initial_stress_state != "elastic":
        initial.update({f"{name}_{k}": getattr(p3, f"{name}_{k}") for name in GEOMATERIALS for k in ("m", "ocr")})
    return dataclasses.replace(site, settlement=Settlement(), settlement3d=Settlement3D(**initial)).digest()


def settle_3d(site: Site, traffic_mgt: float, out: Path | None, *, dt: float | None = None,
              system=None, progress=None, log=print, restart: bool = False, points: int = 13) -> xr.Dataset:
    """``tz3d settle --model 3d``: one 3D pass-by (checkpointed as OUT/passby.nc, reused by a
    resumed run), then Eqs. 14-15 at ``points`` traffic levels up to ``traffic_mgt``."""
    system = assemble(site, "3d", progress=log) if system is None else system
    ckpt = None if out is None else Path(out) / "passby.nc"
    passby = None
    if ckpt is not None and ckpt.exists() and not restart:
        cached = xr.open_dataset(ckpt).load()
        if cached.attrs.get("passby_digest") == passby_digest(site) and cached.attrs.get(
                "mesh_digest") == system.solid.tmesh.digest and (dt is None or cached.attrs.get("dt_s") == dt) \
                and "q_max" in cached:
            passby = cached
            log(f"resuming from the pass-by checkpoint {ckpt}")
        else:
            raise ValueError(f"{ckpt} belongs to another site, mesh or time step (or to a tz3d "
                             "before q_max); use --restart to discard it")
    if passby is None:
        passby = simulate_passby(site, "3d", system=system, dt=dt, progress=progress, log=log)
        passby.attrs["mesh_digest"] = system.solid.tmesh.digest
        passby.attrs["passby_digest"] = passby_digest(site)
        if ckpt is not None:
            write_netcdf(passby, ckpt)
    return settlement_3d(site, passby, system.solid.tmesh, np.linspace(0.0, traffic_mgt, points))
