"""settle (2D loop, 3D Fig. 4 loop or the single-pass 3D estimate): runs the settlement with its
checkpoints, writes result.nc, the renders and the summary through the report writers."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from tz3d.params import Site
from tz3d.params.models import model as model_entry
from tz3d.reports.render3d import render_element_fields
from tz3d.reports.runs import write_settlement
from tz3d.results import write_netcdf
from tz3d.settlement import accumulate_settlement
from tz3d.settlement.loop3d import settle_3d_loop
from tz3d.settlement.stress_based import settle_3d
from tz3d.simulate import assemble


def check_settle_request(site: Site, traffic_mgt: float, sleepers: list[int]) -> None:
    """Refuse a bad traffic or sleeper list before any model is assembled."""
    if not 0 < traffic_mgt < float("inf"):  # also refuses nan
        raise ValueError(f"--traffic-mgt {traffic_mgt}: must be a positive number of MGT")
    bad = [s for s in sleepers if not 1 <= s <= site.n_sleepers]
    if bad:
        raise ValueError(f"--sleepers {','.join(map(str, sleepers))}: {bad[0]} is not a ballasted sleeper "
                         f"(1..{site.n_sleepers})")


def run_settle(site: Site, model: str, traffic_mgt: float, out: Path, *, sleepers: list[int],
               at_mgt: list[float], progress=None,
               log: Callable[[str], None] = print, restart: bool = False, single_pass: bool = False,
               renders: bool = True) -> dict:
    """The request is checked before any model is assembled (3D: the mesh from the cache or built);
    the model's settlement law (its registry entry's) chooses the loop."""
    check_settle_request(site, traffic_mgt, sleepers)
    entry = model_entry(model)
    if entry.settlement_law == "stress_based":
        system = assemble(site, model, progress=log)
        if single_pass:
            ds = settle_3d(site, traffic_mgt, out, system=system, progress=progress, log=log, restart=restart)
            write_netcdf(ds, out / "result.nc")
        else:  # the loop checkpoints every step and writes result.nc itself
            ds = settle_3d_loop(site, traffic_mgt, out, system=system, progress=progress, log=log,
                                restart=restart)
        if renders and entry.renders:
            render_element_fields(system.solid.mesh, ds, out, names=("p_am", "q_am", "permanent_strain"))
    else:
        ds = accumulate_settlement(site, traffic_mgt, model=model, out=out, restart=restart, progress=progress)
    return write_settlement(ds, out, sleepers=sleepers, at_mgt=at_mgt, site=site)


# what a settle run's progress bar counts, by settlement law
SETTLE_PROGRESS = {"threshold": ("settlement", "MGT"), "stress_based": ("pass-by for the stresses", "step")}
