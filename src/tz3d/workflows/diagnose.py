"""diagnose (2D ranking, optional 3D refit): runs the diagnosis, writes its report and, with
``apply``, the updated site; returns what the command line prints."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from tz3d.compare.diagnose import DIAGNOSIS_FIDELITY, MAX_EFFECTS, Diagnosis, apply_diagnosis, diagnose
from tz3d.compare.diagnose3d import apply_diagnosis_3d, diagnose_3d
from tz3d.measurements import read_bundle
from tz3d.params import Site, save_site
from tz3d.params.models import model as model_entry
from tz3d.reports.diagnosis_report import write_diagnosis

JSON_FIELDS = ("baseline_error", "effects", "selected", "hints", "unexplained", "unexplained_levels")


@dataclasses.dataclass
class DiagnoseRun:
    diagnosis: Diagnosis
    diagnosis_3d: object | None  # compare.diagnose3d.Diagnosis3D for a model that refits the 2D ranking
    site_path: Path | None  # the updated site when apply was asked for
    applied: int  # number of effects put into that site

    def to_json(self) -> dict:
        doc = {k: v for k, v in self.diagnosis.to_json().items() if k in JSON_FIELDS}
        if self.diagnosis_3d is not None:
            doc |= {k: v for k, v in self.diagnosis_3d.to_json().items() if k != "diagnosis_2d"}
        return doc


def run_diagnose(site: Site, bundle_path: str | Path, out: Path, *, model: str = "2d", kinds=None,
                 scheduler: str | None = None, dt: float | None = None, apply: bool = False,
                 max_effects: int = MAX_EFFECTS) -> DiagnoseRun:
    bundle = read_bundle(bundle_path)
    fidelity = DIAGNOSIS_FIDELITY if dt is None else dataclasses.replace(DIAGNOSIS_FIDELITY, dt=dt)
    diag = diagnose(site, bundle, kinds=kinds, scheduler=scheduler, fidelity=fidelity, max_effects=max_effects)
    d3 = None
    if model_entry(model).refits_ranking:  # the 2D ranking's best candidates refitted in this model
        d3 = diagnose_3d(site, bundle, diag)
    write_diagnosis(diag, bundle, out, site_name=site.name, d3=d3)
    path, n = None, 0
    if apply:
        if d3 is None:
            new, n = apply_diagnosis(site, diag, bundle), len(diag.selected)
        else:
            new, n = apply_diagnosis_3d(site, d3), int(d3.best is not None)
        path = save_site(new, out / "site.toml")
    return DiagnoseRun(diag, d3, path, n)
