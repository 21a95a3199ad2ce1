"""The reduced 2D model's entry in the model registry."""

from __future__ import annotations

import numpy as np

from tz3d.params import Site
from tz3d.params.models import ModelEntry, register_model
from tz3d.track2d.assemble import assemble_track_2d


def frequencies_2d(site: Site) -> np.ndarray:
    """The 2D receptance sweep: uniform steps of analysis.receptance_step_hz."""
    a = site.analysis
    n = int(np.floor((a.receptance_max_hz - a.receptance_min_hz) / a.receptance_step_hz + 1e-9)) + 1
    return a.receptance_min_hz + a.receptance_step_hz * np.arange(n)


MODEL_2D = register_model(ModelEntry(
    name="2d", title="reduced 2D model (Euler-Bernoulli rail, rigid sleepers, seven-parameter support, 3MB slab)",
    assemble=lambda site, progress=None: assemble_track_2d(site),
    frequencies=frequencies_2d,
    settlement_law="threshold", calibration="nelder_mead",
))
