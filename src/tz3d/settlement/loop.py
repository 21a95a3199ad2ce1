"""The long-term loop (paper Fig. 2): pass-by -> max forces -> settlement step -> voids -> ...

Every step is checkpointed atomically in ``out/checkpoint.npz``; running the same command
again resumes from the last completed step and ends with the same result as an uninterrupted
run. A different configuration with an existing folder is refused (or ``restart=True``).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xarray as xr

from tz3d.params import Site, SiteError
from tz3d.results import annotate, atomic_write_bytes, run_metadata, write_netcdf
from tz3d.settlement.passage import max_force_per_wheel
from tz3d.settlement.threshold import settlement_rate, step_cycles, threshold_force
from tz3d.simulate import assemble, simulate_passby
from tz3d.solvers import solve_static

MAX_STEPS = 5000
FIELDS = ("cycles", "ballast_settlement", "settlement", "threshold_force", "max_sleeper_ballast_force", "void_gap")


@dataclass(frozen=True)
class TrackResponse:
    """What one settlement step needs from a model, for the current ballast settlement."""
    max_force: np.ndarray  # (n_wheels, n_sleepers) [N]
    settlement: np.ndarray  # permanent unloaded sleeper position vs the virgin track [m]
    void_gap: np.ndarray  # open gap in the unloaded track [m]


ForceModel = Callable[[np.ndarray], TrackResponse]


def track_response_2d(site: Site, model: str = "2d") -> ForceModel:
    """The 2D model as a force model: one pass-by and one static solve per call."""
    system = assemble(site, model)
    gap0 = system.unilateral.gap.copy()
    # the ballasted sleepers need the run only until the rear wheel is lead_out_m past x = 0
    v = site.vehicle
    x_end = -(2 * v.wheelbase_m + v.bogie_gap_m) - site.analysis.lead_out_m
    sl = system.unilateral.dof_top
    virgin = solve_static(system).u[system.probes.sleeper_dof[system.probes.sleeper > 0]]

    def respond(ballast_settlement: np.ndarray) -> TrackResponse:
        current = system.with_gap(gap0 + ballast_settlement)
        ds = simulate_passby(site, model, system=current, dt=site.analysis.settlement_time_step_s,
                             x_lead_end=x_end)
        st = solve_static(current)
        d = st.u[sl] - st.u[current.unilateral.dof_bottom]
        pos = st.u[current.probes.sleeper_dof[current.probes.sleeper > 0]]
        return TrackResponse(max_force_per_wheel(ds), pos - virgin, np.maximum(current.unilateral.gap - d, 0.0))

    return respond


PROGRESS_CHECK_STEPS = 100  # from this step on, a run projected past 10 x MAX_STEPS is stopped


def check_progress(step: int, cycles: float, target_cycles: float, rate: np.ndarray, law, site: Site) -> None:
    """Stop a run whose steps, capped at settlement.max_increment_m, advance so little traffic
    that reaching the target would take over 10 x MAX_STEPS pass-bys (a settlement rate typed in
    the wrong unit, or forces past the consolidated threshold), naming the parameters. The
    checkpoint so far stays valid (the run resumes or restarts)."""
    if step < PROGRESS_CHECK_STEPS or cycles <= 0:
        return
    projected = step * target_cycles / cycles
    if projected > 10 * MAX_STEPS:
        cpm = site.cycles_per_mgt
        raise SiteError(
            f"settlement: after {step} steps only {cycles / cpm:.3g} of {target_cycles / cpm:g} MGT: the "
            f"fastest sleeper settles {float(np.max(rate)):.3g} m per load cycle, so each step (capped at "
            f"settlement.max_increment_m = {law.max_increment_m:g} m) covers {cycles / step / cpm:.3g} MGT and the "
            f"run would take about {projected:.3g} pass-bys (at most {MAX_STEPS}); likely cause: "
            f"settlement.alpha_m_per_cycle = {list(law.alpha_m_per_cycle)} (default 2e-10 m per cycle), beta, "
            f"or forces above settlement.threshold_final_n = {law.threshold_final_n:g} N")


def run_digest(site: Site, model: str) -> str:
    """The configuration of a settlement run (site and model; not the traffic target, so a
    finished run can be extended to more traffic from its checkpoint)."""
    blob = json.dumps({"site": site.digest(), "model": model})
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class Checkpoint:
    def __init__(self, folder: Path | None, digest: str) -> None:
        self.path = None if folder is None else Path(folder) / "checkpoint.npz"
        self.digest = digest

    def load(self) -> dict | None:
        if self.path is None or not self.path.exists():
            return None
        with np.load(self.path, allow_pickle=False) as z:
            if str(z["digest"]) != self.digest:
                raise SiteError(
                    f"{self.path.parent}: holds a settlement run of another configuration "
                    f"(digest {z['digest']}, this one {self.digest}); use another --out or --restart")
            return {k: z[k] for k in z.files}

    def save(self, step: int, history: dict[str, list]) -> None:
        if self.path is None:
            return
        buf = io.BytesIO()
        np.savez(buf, digest=np.array(self.digest), step=np.array(step),
                 **{k: np.asarray(v) for k, v in history.items()})
        atomic_write_bytes(self.path, buf.getvalue())


def accumulate_settlement(site: Site, traffic_mgt: float, *, model: str = "2d", out: Path | None = None,
                          restart: bool = False, force_model: ForceModel | None = None,
                          progress: Callable[[float, float, str], None] | None = None) -> xr.Dataset:
    """Settlement history up to ``traffic_mgt`` in the shared schema (coords traffic_mgt, sleeper)."""
    if not (traffic_mgt >= 0 and np.isfinite(traffic_mgt)):
        raise SiteError(f"traffic_mgt = {traffic_mgt!r} is outside the allowed range [0, inf) MGT")
    t0 = time.perf_counter()
    law = site.settlement
    cpm = site.cycles_per_mgt
    target = traffic_mgt * cpm
    digest = run_digest(site, model)
    out = None if out is None else Path(out)
    if out is not None:
        if restart:
            (out / "checkpoint.npz").unlink(missing_ok=True)
            (out / "result.nc").unlink(missing_ok=True)
        elif (out / "result.nc").exists():
            with xr.open_dataset(out / "result.nc") as old:
                old_digest = old.attrs.get("run_digest")
                reached = float(old.attrs.get("target_traffic_mgt", -1.0))
                if old_digest == digest and reached >= traffic_mgt * (1 - 1e-12):
                    return old.sel(traffic_mgt=old.traffic_mgt <= traffic_mgt * (1 + 1e-12)).load()
            if old_digest != digest:
                raise SiteError(f"{out}: holds a settlement result of another configuration "
                                f"(digest {old_digest}, this one {digest}); use another --out or --restart")
            # the same configuration to more traffic: continue from the checkpoint
    ckpt = Checkpoint(out, digest)
    respond = force_model if force_model is not None else track_response_2d(site, model)

    saved = ckpt.load()
    history: dict[str, list] = {k: [] for k in FIELDS}
    if saved is not None:
        for k in FIELDS:
            history[k] = list(saved[k])
    n_sleepers = site.n_sleepers
    delta = np.asarray(history["ballast_settlement"][-1]) if history["cycles"] else np.zeros(n_sleepers)
    cycles = float(history["cycles"][-1]) if history["cycles"] else 0.0
    step = len(history["cycles"]) - 1  # completed steps (state 0 is the virgin track)
    passbys = 0
    while True:
        if not history["cycles"] or history["cycles"][-1] != cycles:
            resp = respond(delta)
            passbys += 1
            fth = threshold_force(delta, law)
            for k, v in zip(FIELDS, (cycles, delta, resp.settlement, fth, resp.max_force, resp.void_gap), strict=True):
                history[k].append(np.array(v, dtype=float))
            step = len(history["cycles"]) - 1
            ckpt.save(step, history)
        if progress is not None:
            progress(cycles / cpm, traffic_mgt, f"step {step}, {cycles / cpm:.3f} MGT")
        if cycles >= target * (1 - 1e-12) or step >= MAX_STEPS:
            break
        rate = settlement_rate(np.asarray(history["max_sleeper_ballast_force"][-1]),
                               np.asarray(history["threshold_force"][-1]), law)
        n = step_cycles(rate, law, target - cycles)
        check_progress(step, cycles + n, target, rate, law, site)
        delta = delta + rate * n
        cycles = cycles + n

    if cycles < target * (1 - 1e-12):
        logging.getLogger("tz3d.settle").warning(
            f"settlement stopped after {MAX_STEPS} steps at {cycles / cpm:.3g} of {traffic_mgt:g} MGT")
    h = {k: np.asarray(v) for k, v in history.items()}
    sleepers = np.arange(1, n_sleepers + 1)
    ds = xr.Dataset(
        {"ballast_settlement": (("traffic_mgt", "sleeper"), h["ballast_settlement"]),
         "settlement": (("traffic_mgt", "sleeper"), h["settlement"]),
         "threshold_force": (("traffic_mgt", "sleeper"), h["threshold_force"]),
         "max_sleeper_ballast_force": (("traffic_mgt", "wheel", "sleeper"), h["max_sleeper_ballast_force"]),
         "void_gap": (("traffic_mgt", "sleeper"), h["void_gap"]),
         "traffic_cycles": (("traffic_mgt",), h["cycles"])},
        coords={"traffic_mgt": h["cycles"] / cpm, "sleeper": sleepers,
                "wheel": np.arange(1, h["max_sleeper_ballast_force"].shape[1] + 1),
                "x": ("sleeper", (sleepers - 0.5) * site.layout.sleeper_spacing_m)},
    )
    ds = ds.transpose("traffic_mgt", "sleeper", "wheel")
    ds.attrs.update(run_metadata(model, site.digest(), time.perf_counter() - t0, 0, len(h["cycles"]) - 1,
                                 kind="settlement", run_digest=digest, target_traffic_mgt=traffic_mgt,
                                 cycles_per_mgt=cpm, passbys_this_run=passbys,
                                 max_increment_m=law.max_increment_m,
                                 max_cycles_per_step=law.max_cycles_per_step, site_name=site.name))
    ds = annotate(ds)
    if out is not None:
        write_netcdf(ds, out / "result.nc")
    return ds


def differential_settlement(ds: xr.Dataset) -> xr.DataArray:
    """Max minus min of ``settlement`` over the sleepers every wheel rolled over, per traffic point."""
    if "max_sleeper_ballast_force" not in ds:  # 3D stress-based law: every ballasted sleeper
        s = ds.settlement
        return s.max("sleeper") - s.min("sleeper")
    rolled = np.isfinite(ds.max_sleeper_ballast_force.isel(traffic_mgt=0)).all("wheel")
    s = ds.settlement.where(rolled)
    return s.max("sleeper") - s.min("sleeper")
