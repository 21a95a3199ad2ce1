"""Tutorial: from a first comparison to the corrected model.

A track engineer has hammer-test receptances and pass-by records (sleeper displacement and rail
bending moment at sleepers 2, 5, 11 and 20) of a transition. Here the "field" bundle is made by
a model that differs in form from the one that diagnoses it (``synthesize(form="independent")``:
a finer rail, clamped rail ends, Rayleigh damping, another integrator, the parameters nobody
fits perturbed by up to 10 % and the fitted ones by up to 20 %, coloured noise, drift, sensor
offsets and outliers), with a 1.2 mm void hidden under sleeper 11: the model has to earn its
answer, and part of the misfit stays, as with field data.

1. compare the built-in default site with the data: see where it fails;
2. diagnose: which effect of the catalogue is missing, where, how large (with its interval),
   is it significant, and what stays unexplained;
3. apply it and compare again: watch the error fall in the history.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from tz3d.compare.diagnose import DIAGNOSIS_FIDELITY, apply_diagnosis, diagnose
from tz3d.measurements import read_bundle
from tz3d.params import Effect, default_site, save_site
from tz3d.reports.compare_report import plot_history
from tz3d.reports.diagnosis_report import write_diagnosis
from tz3d.workflows.compare import run_compare
from tz3d.workflows.synth import default_channels, synthesize


def main(fast: bool = False, out: Path = Path("out/examples/diagnosis_tutorial")) -> dict:
    out = Path(out)
    site = default_site()
    # fast: the pass-by sensors at sleepers 5 and 11 only (and no settlement), all four receptances
    channels = [c for c in default_channels()
                if not fast or c.kind == "receptance"
                or (c.kind == "time_history" and c.location["sleeper"] in (5, 11))]
    bundle_path = synthesize(site, [Effect("voided_sleepers", {"sleepers": (11,), "gaps_m": (0.0012,)})],
                             out / "field-bundle", noise=0.03, seed=11, channels=channels, form="independent")

    # 1. where does the default model fail?
    first, where = run_compare(site, bundle_path, out / "runs" / "r0-default", revision="default site")
    print(f"default site: total error {first.total:.2f} x noise; worst: "
          + ", ".join(f"{c['id']} ({c['normalised']:.1f})" for c in where["channels"][:3]))

    # 2. which effect is missing? (fast: a local and a global explanation, a void and pads,
    #    instead of the whole catalogue, fitted with a 4 ms pass-by instead of 2 ms)
    kinds = ("voided_sleepers", "under_sleeper_pads") if fast else None
    fidelity = dataclasses.replace(DIAGNOSIS_FIDELITY, dt=4e-3) if fast else DIAGNOSIS_FIDELITY
    diag = diagnose(site, bundle_path, kinds=kinds, fidelity=fidelity)
    write_diagnosis(diag, read_bundle(bundle_path), out / "runs" / "diagnosis")
    for f in diag.fits:
        print(f"  {f.kind:28s} error {f.error:5.2f}  evidence {f.evidence:5.1f}  significant {f.significant}  "
              f"{f.parameters}  95 %: {f.intervals}")
    for u in diag.unexplained:  # what no effect of the catalogue explains, and what could
        print(f"  unexplained: {u['text']}")

    # 3. add it and compare again
    better = apply_diagnosis(site, diag, read_bundle(bundle_path))
    save_site(better, out / "runs" / "site-with-effect.toml")
    second, _ = run_compare(better, bundle_path, out / "runs" / "r1-with-effect",
                            revision="+ " + ", ".join(e.kind for e in better.effects))
    plot_history(out / "runs", out / "history.png")
    print(f"with the effect: total error {second.total:.2f} x noise (was {first.total:.2f})")
    best = diag.fits[0]
    return {"before": first.total, "after": second.total, "found": best.kind if best.significant else None,
            "parameters": best.parameters, "intervals": best.intervals,
            "unexplained": [u["channel"] for u in diag.unexplained]}


if __name__ == "__main__":
    main(fast="--fast" in sys.argv)
