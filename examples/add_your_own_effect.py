"""Add an effect kind of your own, outside tz3d, and watch the error fall.

This file is two things at once:

- a **plug-in**: loaded by ``--effects examples/add_your_own_effect.py`` on any command (or
  ``TZ3D_EFFECTS=examples/add_your_own_effect.py``), it registers a ``rail_pad_degradation``
  kind (worn rail pads: pad stiffness scaled at some sleepers) that tz3d does not ship::

      tz3d diagnose --effects examples/add_your_own_effect.py --config site.toml --data bundle/

- a **script** doing the loop on a bundle from a model of another form
  (``synthesize(form="independent")``: finer rail, clamped ends, Rayleigh damping, another
  integrator, the parameters nobody fits perturbed, coloured noise, drift, offsets) with worn
  pads (80 % softer) at four sleepers:

  1. diagnose with the catalogue as shipped: nothing significant is attributed, and the
     "unexplained" report says where in the structure the residual points (between rail and
     sleeper), with the properties a new kind could change;
  2. diagnose with the kind of this file: found at the right sleepers, and the error falls to
     within 10 % of what the model holding the true worn pads reaches.

The kind is the block between the two rules below: keys and bounds, the catalogue text, how it
changes both models (docs/effects.md, "What a kind may change"), and how the diagnosis screens
it (one run per sleeper, every run of 1-4 sleepers fitted linearly from those columns).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from tz3d.effects import EffectKind, KeySpec, register, sleepers_location
from tz3d.effects.proposals import Proposal, sensed_sleepers
from tz3d.params import Effect

# ------------------------------------------------------------------------------------------------
PAD_BASIS = 0.5  # the screening's per-sleeper run halves one sleeper's pad stiffness


def track_2d(p, t):  # the 2D model: pad stiffness under the rail at those ballasted sleepers
    t.sleeper["k_rp"][np.asarray(p["sleepers"]) - 1] *= p["factor"]


def solid_3d(p, s):  # the 3D model: the pads of those sleepers' rail seats
    s.rail_pads["k"][np.isin(s.rail_pad_sleeper, p["sleepers"])] *= p["factor"]


def worn(sleepers, factor):
    return Effect("rail_pad_degradation", {"sleepers": tuple(int(i) for i in sleepers), "factor": float(factor)})


def scan(ctx):
    """Every run of 1-4 sleepers from one run per sleeper: to first order a run's response is
    (1 - f) / (1 - PAD_BASIS) times the sum of its sleepers' columns."""
    sl = sensed_sleepers(ctx.site, ctx.bundle)
    cols = {i: ctx.obj.residual(ctx.site.with_effects(worn((i,), PAD_BASIS)), fixed_shift=True) - ctx.r_base
            for i in sl}
    out = []
    for n in range(1, 5):
        for block in (tuple(range(a, a + n)) for a in sl if a + n - 1 <= sl[-1]):
            J, coef, moves = ctx.columns(np.sum([cols[i] for i in block], axis=0)[:, None], ctx.r_base, (-8.0, 1.9))
            f0 = float(np.clip(1.0 - (1.0 - PAD_BASIS) * coef[0], 0.06, 4.9))
            out.append((J, moves, Proposal(f"sleepers {block[0]}-{block[-1]}",
                                           lambda th, b=block: worn(b, math.exp(th[0])), np.array([math.log(f0)]),
                                           np.array([math.log(0.05)]), np.array([math.log(5.0)]), family="pads")))
    return out


KIND = register(EffectKind(
    name="rail_pad_degradation",
    keys={"sleepers": KeySpec("-", 1, 10_000, "int_list", "ballasted sleeper numbers (i >= 1)"),
          "factor": KeySpec("-", 0.05, 5.0, "float", "multiplies the rail pad stiffness there")},
    meaning="worn (factor < 1) or stiffened rail pads at some sleepers",
    receptance="a lower rail-on-pad resonance above those sleepers",
    time_history="a larger rail bending moment and rail displacement there, the sleeper hardly changed",
    settlement="little: the load spreads over the same sleepers",
    describe=lambda p: f"rail pads at sleepers {p['sleepers'][0]}-{p['sleepers'][-1]} x {p['factor']:.2f}",
    magnitude_key="factor", location=sleepers_location, level="rail_sleeper",
    track_2d=track_2d, solid_3d=solid_3d, in_3d="the rail seats' pad stiffness at those sleepers",
    scan=scan, refine_n=3, repeatable=True,
    near=lambda f, t, L: abs(float(np.mean(f["sleepers"])) - float(np.mean(t["sleepers"]))) <= 1.0,
    source=str(Path(__file__).resolve()),
))
# ------------------------------------------------------------------------------------------------

TRUTH = worn((10, 11, 12, 13), 0.2)


def main(fast: bool = False, out: Path = Path("out/examples/add_your_own_effect")) -> dict:
    import dataclasses

    from tz3d.compare.diagnose import DIAGNOSIS_FIDELITY, apply_diagnosis, diagnose, fit_baseline, with_factors
    from tz3d.compare.objective import Objective
    from tz3d.effects import registered_kinds, use_effects_files
    from tz3d.measurements import read_bundle
    from tz3d.params import default_site
    from tz3d.reports.diagnosis_report import write_diagnosis
    from tz3d.workflows.compare import run_compare
    from tz3d.workflows.synth import ChannelSpec, default_channels, synthesize

    out = Path(out)
    use_effects_files([__file__])  # the diagnosis's worker processes load this file too
    site = default_site()
    # the pass-by sensors: sleeper displacement and rail moment at sleepers 2, 5, 11 and 20, and
    # the rail's displacement at the rail seats of sleepers 5 and 11 (optical targets on the rail)
    channels = [c for c in default_channels() if c.kind != "settlement"]
    channels += [ChannelSpec(f"rail-s{i}", "time_history", "rail_displacement", {"sleeper": i, "at": "railseat"})
                 for i in (5, 11)]
    bundle_path = synthesize(site, [TRUTH], out / "field-bundle", noise=0.03, seed=5, channels=channels,
                             form="independent")
    bundle = read_bundle(bundle_path)
    fidelity = dataclasses.replace(DIAGNOSIS_FIDELITY, dt=4e-3) if fast else DIAGNOSIS_FIDELITY
    shipped = [k for k, kind in registered_kinds().items() if kind.source == "tz3d" and kind.screened_by_default]
    if fast:  # a local and a global support explanation (the catalogue's pad kind)
        shipped = ["voided_sleepers", "under_sleeper_pads"]

    # 1. the catalogue as shipped
    before = diagnose(site, bundle, kinds=tuple(shipped), fidelity=fidelity)
    write_diagnosis(before, bundle, out / "runs" / "diagnosis-shipped")
    for u in before.unexplained_levels:
        print(f"  unexplained, {u['text']}")

    # 2. with the kind of this file (the baseline and the shipped kinds' fits are reused from 1.)
    # (fast: the best single explanation only, without the later rounds' search for a second effect)
    after = diagnose(site, bundle, kinds=tuple(shipped) + ("rail_pad_degradation",), fidelity=fidelity,
                     reuse=before, max_effects=1 if fast else 3)
    write_diagnosis(after, bundle, out / "runs" / "diagnosis-with-kind")
    compare_fidelity = {"fidelity": fidelity} if fast else {}  # the fast runs compare at the diagnosis's step
    first, _ = run_compare(site, bundle_path, out / "runs" / "r0-default", revision="default site",
                           **compare_fidelity)
    fixed, _ = run_compare(apply_diagnosis(site, after, bundle), bundle_path, out / "runs" / "r1-diagnosed",
                           revision="+ rail_pad_degradation (diagnosed)", **compare_fidelity)
    # the noise-free fit: the model holding the true worn pads, its nuisance factors fitted as
    # the diagnosis fits them
    nuisance, _, _ = fit_baseline(site.with_effects(TRUTH), Objective(bundle, fidelity))
    true, _ = run_compare(with_factors(site, nuisance.factors()).with_effects(TRUTH), bundle_path,
                          out / "runs" / "r2-true-pads", revision="+ the true worn pads (nuisance fitted)",
                          **compare_fidelity)
    best = after.fits[0]
    print(f"error: default {first.total:.2f} (nuisance fitted {before.baseline.error:.2f}), diagnosed "
          f"{fixed.total:.2f}, true pads {true.total:.2f}; "
          f"found {best.kind} {best.parameters} (significant {best.significant})")
    return {"significant_before": [f.kind for f in before.significant],
            "levels_before": [u["level"] for u in before.unexplained_levels],
            "found": best.kind if best.significant else None, "parameters": best.parameters,
            "before": first.total, "baseline": before.baseline.error, "after": fixed.total, "true": true.total}


if __name__ == "__main__":
    main(fast="--fast" in sys.argv)
