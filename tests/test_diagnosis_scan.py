"""The screening steps of the diagnosis on data from the nominal site (1 % noise): cheap checks of
the search itself (the full acceptance cases, with noise and perturbed parameters, are slow:
tests/test_diagnosis_catalogue.py)."""

import math

import numpy as np
import pytest

from tz3d.compare.candidates import scan_wheel_defect
from tz3d.compare.diagnose import DIAGNOSIS_FIDELITY
from tz3d.compare.objective import Objective
from tz3d.layout import build_layout
from tz3d.measurements import read_bundle
from tz3d.measurements.synth import default_channels, synthesize
from tz3d.params import Effect, default_site
from tz3d.simulate import passby_span
from tz3d.vehicle import build_vehicle

TH = [c for c in default_channels(sensor_sleepers=(5, 11)) if c.kind == "time_history"]


def test_wheel_defect_scan_finds_wheel_wavelength_and_amplitude_off_its_basis(tmp_path):
    """The basis runs are at 1.1 x and 0.85 x the true wavelength: the scan must still land on it
    (the phase has to hold over the whole record) and pick the right wheel."""
    truth = {"wheel": 3, "wavelength_m": 0.42, "amplitude_m": 0.0003, "phase_rad": -1.0}
    path = synthesize(default_site(), [Effect("wheel_out_of_roundness", truth)], tmp_path / "b", noise=0.01,
                      channels=TH, parameter_spread=0.0, dt=DIAGNOSIS_FIDELITY.dt, sample_dt=DIAGNOSIS_FIDELITY.dt)
    obj = Objective(read_bundle(path), DIAGNOSIS_FIDELITY, kinds=("time_history",))
    r_base = obj.residual(default_site())
    scanned = scan_wheel_defect(obj, default_site(), r_base, [0.42 * 1.1, 0.42 * 0.85])
    J, best = min(scanned, key=lambda t: t[0])
    lam, amp_mm, phase = best.theta0
    assert best.label.startswith("wheel 3,"), [(round(j, 3), p.label) for j, p in scanned]
    assert lam == pytest.approx(0.42, rel=5e-3)  # the refinement corrects what is left
    assert amp_mm == pytest.approx(0.3, rel=0.25)
    # in phase where the sensors see the wheel (rolled distance s = x_start + offset - x_sensor)
    site = default_site()
    lay, x_start = build_layout(site), passby_span(site)[0]
    for sensor in (5, 11):
        s = x_start + build_vehicle(site).offsets[2] - lay.sleeper_position(sensor)
        err = 2 * math.pi * s * (1 / lam - 1 / 0.42) + phase - truth["phase_rad"]
        assert abs(math.remainder(err, 2 * math.pi)) < 0.5, (sensor, err)
    assert J < 1.3 * obj.n_channels < 0.5 * float(r_base @ r_base)  # down to the noise (J = 1 per channel)
    # the other wheels explain much less
    others = [j for j, p in scanned if not p.label.startswith("wheel 3,")]
    base = float(r_base @ r_base)
    assert base - min(others) < 0.3 * (base - J)
