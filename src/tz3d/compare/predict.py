"""Model predictions for the channels of a bundle, in the channels' own units and grids.

Only what the channels need is run: one receptance solve per distinct excitation point at the
channels' frequencies, one pass-by (ending when the rear wheel is past the last sensor) for all
time histories, one settlement loop for the settlement channels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tz3d.layout import build_layout
from tz3d.measurements import Bundle, BundleError, Channel
from tz3d.params import Site
from tz3d.params.models import model as model_entry
from tz3d.settlement import accumulate_settlement
from tz3d.settlement.stress_based import settlement_3d
from tz3d.simulate import assemble, simulate_passby, train_induced
from tz3d.solvers import harmonic_response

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


# a value past these is a unit slip (mm written as m, kN as N), not a measurement
PLAUSIBLE_MAX = {"sleeper_displacement": 0.05, "rail_displacement": 0.05, "rail_bending_moment": 1e6,
                 "sleeper_ballast_force": 5e6, "wheel_rail_force": 5e6, "sleeper_acceleration": 1e4,
                 "receptance": 1e-5, "settlement": 0.5}


def check_bundle_against_site(site: Site, bundle: Bundle) -> None:
    """Every channel inside the modelled track, the bundle's layout the site's, the values in
    plausible SI ranges; a BundleError naming the manifest, the channel and the limit."""
    manifest = bundle.path / "bundle.toml"
    spacing = bundle.site.get("sleeper_spacing_m")
    if spacing is not None and abs(spacing - site.layout.sleeper_spacing_m) > 1e-6 * spacing:
        raise BundleError(f"{manifest}: site.sleeper_spacing_m = {spacing:g} m, but the model's "
                          f"layout.sleeper_spacing_m is {site.layout.sleeper_spacing_m:g} m: the sensors would be "
                          "placed at the wrong x (set the site file's layout to the bundle's)")
    lay = build_layout(site)
    x_lo, x_hi = float(lay.node_x[0]), float(lay.node_x[-1])
    for c in bundle.channels:
        where = f"{manifest}: channel {c.id!r}"
        for name, point in (("location", c.location), ("excitation", c.excitation), ("response", c.response)):
            if not point or "wheel" in point:
                continue
            try:
                x = lay.point_x(point)
                if point.get("at") == "midspan":
                    lay.index_of(int(point["sleeper"]) + (1 if point["sleeper"] > 0 else -1))
            except ValueError as exc:
                raise BundleError(f"{where}: {name} {point} is outside the modelled track: {exc}") from None
            if not x_lo <= x <= x_hi:
                raise BundleError(f"{where}: {name} x = {x:g} m is outside the modelled rail ({x_lo:g} to {x_hi:g} m)")
        limit = PLAUSIBLE_MAX.get(c.quantity or c.kind)
        peak = float(np.max(np.abs(c.y)))
        if limit is not None and peak > limit:
            raise BundleError(f"{where}: values up to {peak:g} exceed the plausible {limit:g} (SI units) for "
                              f"{c.quantity or c.kind}: a unit slip (mm written as m, kN as N)?")


def site_for_bundle(site: Site, bundle: Bundle) -> Site:
    """The site with the bundle's train (speed, axle load) where the bundle gives one; the
    bundle is checked against the site's layout first (check_bundle_against_site)."""
    check_bundle_against_site(site, bundle)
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


class _Run:
    """What a bundle's channels share in one prediction: the site (with the bundle's train), the
    model and its assembled system, the fidelity, and the pass-by, made once when a channel
    first asks for it (the time histories, and the 3D settlement from the same stresses)."""

    def __init__(self, site: Site, model: str, fidelity: Fidelity, bundle: Bundle) -> None:
        self.site, self.model, self.fidelity, self.bundle = site, model, fidelity, bundle
        self.entry = model_entry(model)
        self.system = assemble(site, model)
        self._passby = None

    def passby(self):
        """The pass-by over the whole span: near the transition the track still responds while
        the wheels run on the slab, and the data's window is unknown. The rail is observed at
        every channel's x."""
        if self._passby is None:
            points = tuple(sorted({float(c.location["x_m"]) for c in self.bundle.channels
                                   if c.location and "x_m" in c.location}))
            self._passby = simulate_passby(self.site, self.model, system=self.system,
                                           dt=None if self.entry.own_time_step else self.fidelity.dt,
                                           rail_points=points)
        return self._passby


def _predict_receptances(run: _Run, rec: list[Channel], pred: Prediction) -> None:
    """One harmonic sweep for every receptance channel: one excitation vector per distinct
    excitation point, at the union of the channels' frequencies."""
    system, lay = run.system, run.system.layout
    n = system.n_dof
    exc_x = sorted({lay.point_x(c.excitation) for c in rec})
    resp_x = sorted({lay.point_x(c.response) for c in rec})
    max_n = run.fidelity.max_frequencies
    if run.entry.receptance_limit is not None:
        max_n = min(max_n, run.entry.receptance_limit(run.site))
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


def _predict_time_histories(run: _Run, th: list[Channel], pred: Prediction) -> None:
    ds = run.passby()
    for c in th:
        pred.t[c.id] = ds.time.values
        pred.y[c.id] = model_time_history(ds, c, run.system.layout)


def _predict_settlement(run: _Run, st: list[Channel], pred: Prediction) -> None:
    """The model's settlement law: the stress-based one from the pass-by's stresses (3D), the
    threshold law's loop otherwise; nothing where the fidelity leaves settlement out."""
    if not run.fidelity.settlement:
        return
    if run.entry.settlement_law == "stress_based":
        traffic = np.unique(np.concatenate([[0.0], *[c.x for c in st]]))
        sds = settlement_3d(run.site, run.passby(), run.system.solid.tmesh, traffic)
    else:
        mgt = max(float(c.x[-1]) for c in st)
        sds = accumulate_settlement(run.site.replace(**SETTLEMENT_FIDELITY), mgt, model=run.model)
    for c in st:
        pred.x[c.id] = c.x
        pred.y[c.id] = sds.settlement.sel(sleeper=c.sleeper).interp(traffic_mgt=c.x).values


# how each channel kind is predicted (params/channels.py: one entry per kind), in the kinds' order
PREDICTORS = {"receptance": _predict_receptances, "time_history": _predict_time_histories,
              "settlement": _predict_settlement}


def predict(site: Site, bundle: Bundle, fidelity: Fidelity = Fidelity(), model: str = "2d") -> Prediction:
    """The channels' predictions, kind by kind (PREDICTORS). The 3D model (mesh
    solid3d.mesh_size_m) runs at its own time step (``solid3d.time_step_s``), at most
    ``solid3d.receptance_points`` frequencies per receptance channel, and predicts settlement
    with the stress-based model from the same pass-by."""
    run = _Run(site_for_bundle(site, bundle), model, fidelity, bundle)
    pred = Prediction()
    for kind, predict_kind in PREDICTORS.items():
        channels = bundle.of_kind(kind)
        if channels:
            predict_kind(run, channels, pred)
    return pred


def model_time_history(ds, ch: Channel, lay) -> np.ndarray:
    """The model's series for a time-history channel (quantity at its location), as field
    sensors record it: the change from the track loaded by its own weight before the train
    (measurement spec, channel files)."""
    q, loc = ch.quantity, ch.location
    if q == "wheel_rail_force":
        return ds.wheel_rail_force.sel(wheel=loc["wheel"]).values
    if q in ("sleeper_displacement", "sleeper_acceleration", "sleeper_ballast_force"):
        return train_induced(ds, q).sel(sleeper=loc["sleeper"]).values
    if "x_m" in loc:  # the pass-by observed the rail there (simulate_passby(rail_points=...))
        k = int(np.argmin(np.abs(ds.point_x.values - float(loc["x_m"]))))
        return train_induced(ds, f"{q}_at_point").isel(point=k).values
    name = q if loc.get("at", "railseat") == "railseat" else f"{q}_midspan"
    return train_induced(ds, name).sel(sleeper=loc["sleeper"]).values
