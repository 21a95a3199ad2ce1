"""The 3D settlement loop of the source's Fig. 4, which the source described but did not run.

Each step: a pass-by of the 3D model in its current state -> p_am, q_am per geomaterial
element -> the permanent strain grows over the step's load cycles (Eq. 14) -> the permanent
settlement under each sleeper (Eq. 15, the sum over its column) is applied to the model as
the sleeper-ballast contact gap -> the next pass-by. How many cycles a step covers is chosen
so that no sleeper settles more than ``settlement3d.max_increment_m`` in it (the 2D loop's
rule, docs/assumptions.md).

Why gaps and not node positions: Eq. 15 gives a settlement per sleeper (averaged over its
footprint); the ballast surface under a sleeper that settles moves away from the sleeper,
which the rail holds up until the gap closes under load, exactly what the contact gap of the
2D loop models. Moving the nodes instead would re-mesh (or distort) the ballast elements and
change their stiffness with every step, while the law already accounts for the strain.

Strain under changing stresses (strain hardening): at the new stresses an element's strain
would tend to E = eps(N -> inf); from its present strain eps it continues along Eq. 14's
curve, eps_new = E - (E - eps) exp(-B dN), and never decreases. With constant stresses this
is Eq. 14 exactly (the single-pass result of ``settle_3d``).

Checkpointed after every step in ``OUT/checkpoint3d.npz`` (atomically): a run killed and
started again redoes at most the pass-by that was running and ends with the same result.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import xarray as xr

from tz3d.params import Site, SiteError
from tz3d.params.site import AXLES_PER_VEHICLE
from tz3d.params.solid import GEOMATERIALS, MATERIALS
from tz3d.results import annotate, atomic_write_bytes, run_metadata, write_netcdf
from tz3d.settlement.stress_based import column_operator, law_parameters, limit_state, passby_strain
from tz3d.simulate import assemble, simulate_passby
from tz3d.solvers.newmark import PassbyReuse

MAX_STEPS_3D = 200
# what the result keeps of the last pass-by, per geomaterial element (also in the checkpoint)
ELEMENT_FIELDS = ("element", "element_x", "element_y", "element_z", "material", "p_am", "q_am", "p_ini", "q_ini", "q_max")


def strain_step(eps: np.ndarray, asymptote: np.ndarray, b: np.ndarray, dn: float) -> np.ndarray:
    """Eq. 14 continued from the present strain at the new stresses (strain hardening):
    E - (E - eps) exp(-B dN) where eps < E, eps where it is already there."""
    return np.where(eps < asymptote, asymptote - (asymptote - eps) * np.exp(-b * dn), eps)


def step_length(eps: np.ndarray, asymptote: np.ndarray, b: np.ndarray, W: np.ndarray, cap: float,
                remaining: float) -> float:
    """Scaled cycles dN of the next step: the largest sleeper increment W (eps(dN) - eps)
    equals ``cap``, or the whole ``remaining`` traffic when it stays below. Bisection (the
    increment grows monotonically with dN)."""
    def largest(dn: float) -> float:
        return float(np.max(W @ (strain_step(eps, asymptote, b, dn) - eps), initial=0.0))

    if largest(remaining) <= cap:
        return remaining
    lo, hi = 0.0, remaining
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if largest(mid) <= cap else (lo, mid)
    return lo if lo > 0 else hi


def settled_system(system, gap0: np.ndarray, settlement: np.ndarray):
    """The 3D model with each sleeper's permanent settlement (Eq. 15, per sleeper 1..n) added to
    the contact gaps of its sleeper-ballast contact elements: the ballast surface has moved down."""
    uni = system.unilateral
    under = np.flatnonzero(uni.sleeper > 0)
    gap = np.array(gap0, dtype=float, copy=True)
    gap[under] += np.asarray(settlement)[uni.sleeper[under] - 1]
    return system.with_gap(gap)


def loop_digest(site: Site, mesh_digest: str, dt: float | None) -> str:
    return hashlib.sha256(json.dumps({"site": site.digest(), "mesh": mesh_digest, "dt": dt,
                                      "law": "strain-hardening/2 (q_max)"}).encode()).hexdigest()[:16]


def _load(path: Path, digest: str) -> dict | None:
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        if str(z["digest"]) != digest:
            raise SiteError(f"{path.parent}: holds a 3D settlement run of another configuration (digest "
                            f"{z['digest']}, this one {digest}); use another --out or --restart")
        return {k: z[k] for k in z.files}


def settle_3d_loop(site: Site, traffic_mgt: float, out: Path | None, *, dt: float | None = None,
                   system=None, progress: Callable[[int, int], None] | None = None,
                   log: Callable[[str], None] = print, restart: bool = False,
                   max_steps: int = MAX_STEPS_3D, reuse_setup: bool = True) -> xr.Dataset:
    """``tz3d settle --model 3d``: the iterative stress-based loop to ``traffic_mgt``; the result
    has the 2D loop's schema (``settlement(traffic_mgt, sleeper)`` at the steps' traffic levels).
    ``reuse_setup``: the pass-bys share one time-integration set-up (``newmark.PassbyReuse``);
    False makes it anew for each (the benchmark's baseline)."""
    if not (traffic_mgt > 0 and np.isfinite(traffic_mgt)):
        raise SiteError(f"traffic_mgt = {traffic_mgt!r} is outside the allowed range (0, inf) MGT")
    t0 = time.perf_counter()
    system = assemble(site, "3d", progress=log) if system is None else system
    tmesh = system.solid.tmesh
    p3 = site.settlement3d
    scale = site.vehicle_passages_per_mgt / p3.passage_unit  # Eq. 14's N per MGT
    target = traffic_mgt * scale
    digest = loop_digest(site, tmesh.digest, dt)
    ckpt = None if out is None else Path(out) / "checkpoint3d.npz"
    if ckpt is not None and restart:
        ckpt.unlink(missing_ok=True)
    saved = None if ckpt is None else _load(ckpt, digest)

    uni = system.unilateral
    gap0 = uni.gap.copy()
    n_sl = len(tmesh.geometry.sleepers)
    W = None
    hist: dict[str, list] = {"cycles": [0.0], "settlement": [np.zeros(n_sl)], "peak_force": [],
                             "passby_s": []}
    eps = None
    if saved is not None:
        hist = {"cycles": list(saved["cycles"]), "settlement": list(saved["settlement"]),
                "peak_force": list(saved["peak_force"]), "passby_s": list(saved["passby_s"])}
        eps = saved["strain"]
        log(f"resuming the 3D settlement loop after step {len(hist['cycles']) - 1} "
            f"({hist['cycles'][-1] / scale:.3g} MGT) from {ckpt}")
    fields = None if saved is None else {k[6:]: saved[k] for k in saved if k.startswith("field_")}
    passbys = 0
    # the steps' pass-bys differ in the contact gaps only: the Newmark factor, the rail and contact
    # columns and the predictor's products are made once for the loop (docs/solvers.md)
    reuse = PassbyReuse() if reuse_setup else None
    while True:
        cycles = float(hist["cycles"][-1])
        step = len(hist["cycles"]) - 1
        if cycles >= target * (1 - 1e-12) or step >= max_steps:
            break
        t_pb = time.perf_counter()
        settled = settled_system(system, gap0, np.asarray(hist["settlement"][-1]))
        pb = simulate_passby(site, "3d", system=settled, dt=dt, progress=progress, reuse=reuse, log=log)
        passbys += 1
        E, denom = passby_strain(site, pb, [np.inf])  # the asymptote at this pass-by's stresses
        E = E[0]
        b = law_parameters(site, pb.material.values)["b"]
        if W is None:
            W = column_operator(tmesh, pb.element.values, tmesh.geometry.sleepers)
        if eps is None:
            eps = np.zeros(E.size)
        dn = step_length(eps, E, b, W, p3.max_increment_m, target - cycles)
        eps = strain_step(eps, E, b, dn)
        hist["cycles"].append(cycles + dn)
        hist["settlement"].append(W @ eps)
        hist["peak_force"].append(pb.sleeper_ballast_force.sel(sleeper=np.arange(1, n_sl + 1)).max("time").values)
        hist["passby_s"].append(time.perf_counter() - t_pb)
        fields = {k: pb[k].values for k in ELEMENT_FIELDS} | {"denominator": np.nan_to_num(denom, nan=1.0)}
        if ckpt is not None:
            buf = io.BytesIO()
            np.savez(buf, digest=np.array(digest), strain=eps, **{k: np.asarray(v) for k, v in hist.items()},
                     **{f"field_{k}": v for k, v in fields.items()})
            atomic_write_bytes(ckpt, buf.getvalue())
        log(f"3D settlement step {step + 1}: {cycles / scale:.3g} -> {(cycles + dn) / scale:.3g} MGT, largest "
            f"sleeper {float(np.max(hist['settlement'][-1])) * 1e3:.2f} mm, pass-by {hist['passby_s'][-1]:.0f} s")
    if fields is None:
        raise SiteError("the 3D settlement loop made no step")
    if W is None:
        W = column_operator(tmesh, fields["element"], tmesh.geometry.sleepers)
    limit_data, limit_attrs = limit_state(site, fields, eps, W, fields["denominator"])
    cyc = np.asarray(hist["cycles"])
    peak = np.vstack([*hist["peak_force"], np.full(n_sl, np.nan)])  # no pass-by at the final state
    mgt = cyc / scale
    sleepers = np.arange(1, n_sl + 1)
    ds = xr.Dataset(
        {"settlement": (("traffic_mgt", "sleeper"), np.asarray(hist["settlement"])),
         "contact_gap": (("traffic_mgt", "sleeper"), np.asarray(hist["settlement"]) + _sleeper_gap(gap0, uni, n_sl)),
         "peak_sleeper_ballast_force": (("traffic_mgt", "sleeper"), peak),
         "traffic_cycles": (("traffic_mgt",), cyc * p3.passage_unit * AXLES_PER_VEHICLE),
         **limit_data,
         "permanent_strain": (("element",), eps),
         **{k: (("element",), fields[k]) for k in ("p_am", "q_am", "p_ini", "q_ini", "q_max", "material")}},
        coords={"traffic_mgt": mgt, "sleeper": sleepers, "layer": list(GEOMATERIALS),
                "x": ("sleeper", [0.5 * (f.x0 + f.x1) for f in tmesh.geometry.sleepers]),
                "element": fields["element"],
                **{k: ("element", fields[k]) for k in ("element_x", "element_y", "element_z")}})
    ds.attrs.update(run_metadata("3d", site.digest(), time.perf_counter() - t0, system.n_dof + 8,
                                 len(cyc) - 1, kind="settlement", law="stress-based (Eqs. 14-15), iterative (Fig. 4)",
                                 run_digest=digest, target_traffic_mgt=traffic_mgt, cycles_per_mgt=site.cycles_per_mgt,
                                 passage_unit=p3.passage_unit, s_unit="kPa", max_increment_m=p3.max_increment_m,
                                 nonlocal_length_m=p3.nonlocal_length_m,
                                 **limit_attrs, passbys_this_run=passbys,
                                 passby_wall_times_s=json.dumps([round(float(v), 1) for v in hist["passby_s"]]),
                                 mesh_digest=tmesh.digest, materials=",".join(MATERIALS)))
    ds = annotate(ds)
    if out is not None:
        write_netcdf(ds, Path(out) / "result.nc")
    return ds


def _sleeper_gap(gap0: np.ndarray, uni, n_sl: int) -> np.ndarray:
    """The initial contact gap under each sleeper (mean over its contact nodes: a prescribed void)."""
    out = np.zeros(n_sl)
    for i in range(1, n_sl + 1):
        sel = uni.sleeper == i
        if sel.any():
            out[i - 1] = float(np.mean(gap0[sel]))
    return out
