"""The rail dip's screening (issue 32, item 2): every dip of 0.3-3 m anywhere in the sensed
span from one run per basis dip, and a refinement that starts from several modes."""

import numpy as np
import pytest

from tz3d.compare import diagnose as D
from tz3d.effects.kinds import rail_irregularity as R
from tz3d.effects.proposals import Proposal
from tz3d.params import Effect


def test_a_dip_between_grid_points_keeps_ninety_percent_of_its_best_gain():
    """Proxy of the gain (as the squared correlation of profiles): a truth half a centre step
    off the grid, its length midway (geometrically) between two screened lengths, against the
    best screened dip as the basis makes it. Measured 0.925 at 0.32 m, 0.97-0.996 from 0.5 m."""
    nodes = R.basis_nodes(0.0, 3.0)
    centers = np.arange(0.0, 3.0 + 1e-9, R.DIP_CENTRE_STEP_M)
    x = np.arange(nodes[0] - 0.5, nodes[-1] + 0.5, 0.005)
    B = R.dip_profile(x[:, None], nodes[None, :], R.BASIS_LENGTH_M)
    lengths = np.array(R.DIP_LENGTHS_M)
    assert lengths[0] == pytest.approx(0.3) and lengths[-1] == pytest.approx(3.0)
    kept = []
    for a, b in zip(lengths[:-1], lengths[1:], strict=True):
        truth = R.dip_profile(x, 1.5 + R.DIP_CENTRE_STEP_M / 2, np.sqrt(a * b))
        best = 0.0
        for length in (a, b):
            S = B @ R.basis_weights(nodes, centers, length)
            best = max(best, float(np.max((S.T @ truth) ** 2 / (np.sum(S * S, axis=0) * (truth @ truth)))))
        kept.append(best)
    assert min(kept) >= 0.9
    assert min(kept[5:]) >= 0.97  # 0.66 m and longer


def test_the_basis_makes_each_screened_dip():
    """The basis weights rebuild a unit dip anywhere along it within 8 % of its depth at 0.3 m
    (measured 7.7 %), 1 % from 1 m (0.7 %, 0.2 % at 3 m)."""
    nodes = R.basis_nodes(0.0, 2.0)
    x = np.linspace(-1.0, 3.0, 4001)
    B = R.dip_profile(x[:, None], nodes[None, :], R.BASIS_LENGTH_M)
    for length, within in ((0.3, 0.08), (1.0, 0.01), (3.0, 0.01)):
        w = R.basis_weights(nodes, np.array([0.73]), length)[:, 0]
        assert np.max(np.abs(B @ w - R.dip_profile(x, 0.73, length))) < within


def test_combinations_screen_as_the_columns_would():
    """The QR-compressed screener gives the same fit as screening the combined column."""
    rng = np.random.default_rng(3)
    n, nb, nj = 400, 9, 4
    basis, jac = rng.normal(size=(n, nb)), rng.normal(size=(n, nj))
    r0 = rng.normal(size=n) + basis @ rng.normal(size=nb) * 0.3
    lf = np.array([0.05, -0.1, 0.0, 0.02])
    screen = D._combinations(basis, r0, jac, lf)
    for bounds in ((-np.inf, np.inf), (-0.05, 0.05)):
        w = rng.normal(size=nb)
        J, c, moves = D._screen_columns((basis @ w)[:, None], r0, jac, lf, bounds)
        J2, c2, moves2 = screen(w, bounds)
        assert J2 == pytest.approx(J, rel=1e-9)
        np.testing.assert_allclose(c2, c, atol=1e-7)
        np.testing.assert_allclose(moves2, moves, atol=1e-7)


def _dips(*specs):
    props = [Proposal(f"x {x} m", lambda th: R.dip(th[0], th[1], th[2] * 1e-3), np.array([x, L, d]),
                      np.array([-10.0, 0.3, -10.0]), np.array([30.0, 6.0, 10.0])) for x, L, d, _ in specs]
    screened = [(J, props[k].theta0, np.zeros(1), k) for k, (*_, J) in enumerate(specs)]
    return D.merge_screenings([D.Screening("rail_irregularity", props, screened, 100.0, len(specs), 0.0)])


def test_the_refinement_starts_from_several_modes():
    """The best dip, a bump 0.35 m away (the other sign: another mode) and a dip 2 m away are
    refined; the best's neighbours (same sign, within half its length) and a mode that gains
    less than half the best's screening gain are not."""
    sc = _dips((6.90, 0.7, 1.7, 20.0),   # the best: gain 80
               (6.95, 0.7, 1.6, 20.5),   # its neighbour
               (7.25, 0.8, -2.9, 21.0),  # the other sign
               (6.85, 0.6, 1.5, 22.0),   # another neighbour
               (8.90, 1.2, 1.0, 45.0),   # another place, gain 55
               (12.0, 0.7, 1.0, 61.0))   # another place, gain 39 < 40
    chosen = D.chosen_proposals(sc)
    assert [sc.props[k].theta0[0] for *_, k in chosen] == [6.90, 7.25, 8.90]
    assert D.MODE_GAIN_SHARE == 0.5


def test_modes_are_distinct_by_sign_or_place():
    a = {"center_x_m": 6.9, "length_m": 0.7, "depth_m": 0.002}
    assert not R.distinct(a, {**a, "center_x_m": 7.2})  # within half the longer dip
    assert R.distinct(a, {**a, "center_x_m": 7.3})
    assert R.distinct(a, {**a, "depth_m": -0.001})
    assert R.distinct(a, {**a, "center_x_m": 7.2, "length_m": 0.5, "depth_m": -0.002})
    assert isinstance(R.dip(1.0, 0.5, 1e-3), Effect)


def test_the_thresholds_hold_with_the_dips_refitted_on_the_no_effect_records():
    """The 20 no-effect records with the rail dip refitted by this screening (docs/acceptance/
    2026-12-24-dips; everything else as recorded): the rules give today's MIN_EVIDENCE and
    SPREAD_EVIDENCE (the dip's best evidence on them: 0.23), and on the three seen dip cases the
    refit ends where the old screening's did."""
    import json
    from pathlib import Path

    from tz3d.workflows.acceptance import CASES, NULL_CALIBRATION, first_round, spread_thresholds_from_nulls, threshold_from_nulls

    folder = Path(__file__).parents[1] / "docs" / "acceptance" / "2026-12-24-dips"
    nulls = [c.name for c in CASES + NULL_CALIBRATION if not c.effects]
    recs = [json.loads((folder / f"{n}.json").read_text()) for n in nulls]
    assert len(recs) == 20 and all(r["dip_refit"]["commit"] == "63893a5" for r in recs)
    assert D.SPREAD_EVIDENCE == spread_thresholds_from_nulls(recs)
    assert D.MIN_EVIDENCE == threshold_from_nulls(recs[10:]) == threshold_from_nulls(recs)
    dip = [f for r in recs for f in first_round(r)[1] if f.kind == "rail_irregularity"]
    assert len(dip) == 20 and max(f.evidence for f in dip) < 0.25
    for name in ("dip-2.95", "dip-6.47", "soft-10-12+dip-4.1"):
        rec = json.loads((folder / f"{name}.json").read_text())
        new = next(f for f in rec["diagnosis"]["fits"] if f["kind"] == "rail_irregularity" and not f.get("given"))
        assert new["J"] == pytest.approx(rec["dip_refit"]["old"]["J"], abs=0.01)
