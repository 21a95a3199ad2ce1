"""Model predictions for the channels of a bundle, in the channels' own units and grids.

Only what the channels need is run: one receptance solve per distinct excitation point at the
channels' frequencies, one pass-by (ending when the rear wheel is past the last sensor) for all
time histories, one settlement loop for the settlement channels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tz3d.measurements import Bundle, Channel
from tz3d.params import Site

# what a prediction means (part of the cache key): time histories as changes from the gravity state
PREDICTION_CONVENTION = "train-induced/1"
# settlement loops inside comparisons run at a coarser fidelity than `tz3d settle`
SETTLEMENT_FIDELITY = {"analysis": {"settlement_time_step_s": 2e-3}, "settlement": {"max_increment_m": 0.4e-3}}


@dataclass(frozen=True)
class Fidelity:
    """How accurately to predict: time step of the pass-by and at most how many receptance
    frequencies per channel (subsampled log-uniformly inside the valid band)."""

    dt: float = 1e-3
    max_frequencies: int = 80
    settlement: bool = True


@dataclass
class Prediction:
    """Model values per channel: receptance magnitude at ``x``; time histories as a model time
    series (``t``, ``y``) to be aligned; settlement at the data's traffic points."""

    x: dict[str, np.ndarray] = field(default_factory=dict)
    y: dict[str, np.ndarray] = field(default_factory=dict)
    t: dict[str, np.ndarray] = field(default_factory=dict)


def site_for_bundle(site: Site, bundle: Bundle) -> Site:
    """The site with the bundle's train (speed, axle load) where the bundle gives one."""
    if bundle.train:
        return site.replace(vehicle={"speed_m_per_s": float(bundle.train["speed_m_per_s"]),
                                     "axle_load_kg": float(bundle.train["axle_load_kg"])})
    return site


def receptance_frequencies(ch: Channel, max_n: int) -> np.ndarray:
    """Indices of the channel's frequencies used for comparison (valid band, subsampled)."""
    lo, hi = ch.valid_hz if ch.valid_hz else (ch.x[0], ch.x[-1])
    idx = np.flatnonzero((ch.x >= lo) & (ch.x <= hi) & (ch.x > 0))
    if idx.size > max_n:
        pick = np.unique(np.round(np.geomspace(1, idx.size, max_n)).astype(int) - 1)
        idx = idx[pick]
    return idx


def predict(site: Site, bundle: Bundle, fidelity: Fidelity = Fidelity(), model: str = "2d",
            mesh_size: float | None = None) -> Prediction:
    """The channels' predictions. The 3D model (``mesh_size`` in m, default the site's) runs
    at its own time step (``solid3d.time_step_s``), at most ``solid3d.receptance_points``
    frequencies per receptance channel, and predicts settlement with the stress-based model
    from the same pass-by."""
    from tz3d.simulate import assemble, simulate_passby
    from tz3d.solvers import harmonic_response

    site = site_for_bundle(site, bundle)
    system = assemble(site, model, mesh_size=mesh_size)
    lay = system.layout
    pred = Prediction()
    solid = model == "3d"

    rec = bundle.of_kind("receptance")
    if rec:
        n = system.n_dof
        exc_x = sorted({lay.point_x(c.excitation) for c in rec})
        resp_x = sorted({lay.point_x(c.response) for c in rec})
        max_n = min(fidelity.max_frequencies, site.solid3d.receptance_points) if solid else fidelity.max_frequencies
        idx = {c.id: receptance_frequencies(c, max_n) for c in rec}
        freqs = np.unique(np.concatenate([c.x[idx[c.id]] for c in rec]))
        forces = system.rail.shape_matrix(exc_x, n).T.toarray()  # one column per excitation point
        obs = system.rail.shape_matrix(resp_x, n)
        H = np.abs(harmonic_response(system, freqs, forces, obs))  # (response, frequency, excitation)
        for c in rec:
            f = c.x[idx[c.id]]
            h = H[resp_x.index(lay.point_x(c.response)), :, exc_x.index(lay.point_x(c.excitation))]
            pred.x[c.id] = f
            pred.y[c.id] = np.interp(f, freqs, h)

    th = bundle.of_kind("time_history")
    st = bundle.of_kind("settlement") if fidelity.settlement else []
    ds = None
    if th or (st and solid):
        # the whole span: near the transition the track still responds while the wheels run
        # on the slab, and the data's window is unknown
        ds = simulate_passby(site, model, system=system, dt=None if solid else fidelity.dt)
        for c in th:
            pred.t[c.id] = ds.time.values
            pred.y[c.id] = model_time_history(ds, c, lay)

    if st:
        if solid:
            from tz3d.settlement.stress_based import settlement_3d

            traffic = np.unique(np.concatenate([[0.0], *[c.x for c in st]]))
            sds = settlement_3d(site, ds, system.solid.tmesh, traffic)
        else:
            from tz3d.settlement import accumulate_settlement

            mgt = max(float(c.x[-1]) for c in st)
            sds = accumulate_settlement(site.replace(**SETTLEMENT_FIDELITY), mgt, model=model)
        for c in st:
            pred.x[c.id] = c.x
            pred.y[c.id] = sds.settlement.sel(sleeper=c.sleeper).interp(traffic_mgt=c.x).values
    return pred


def model_time_history(ds, ch: Channel, lay) -> np.ndarray:
    """The model's series for a time-history channel (quantity at its location), as field
    sensors record it: the change from the track loaded by its own weight before the train
    (measurement spec, channel files)."""
    from tz3d.simulate import train_induced

    q, loc = ch.quantity, ch.location
    if q == "wheel_rail_force":
        return ds.wheel_rail_force.sel(wheel=loc["wheel"]).values
    if q in ("sleeper_displacement", "sleeper_acceleration", "sleeper_ballast_force"):
        return train_induced(ds, q).sel(sleeper=loc["sleeper"]).values
    if "x_m" in loc:
        raise ValueError(f"channel {ch.id!r}: rail points by x_m are not supported for time histories yet; "
                         "use { sleeper = i, at = ... }")
    name = q if loc.get("at", "railseat") == "railseat" else f"{q}_midspan"
    return train_induced(ds, name).sel(sleeper=loc["sleeper"]).values
