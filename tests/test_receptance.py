import numpy as np

from tz3d.reports.runs import receptance_peaks
from tz3d.simulate import compute_receptance


def test_ballasted_receptance_resonances(site):
    ds = compute_receptance(site, 25)
    f = ds.frequency.values
    peaks = np.array(receptance_peaks(f, ds.receptance_magnitude.sel(response="point").values))
    assert ((peaks >= 30) & (peaks <= 60)).any(), peaks  # track resonance
    assert ((peaks >= 260) & (peaks <= 330)).any(), peaks  # rail on pads, source ~290 Hz
    # static limit: receptance ~ static flexibility, and phase ~ 0 at 1 Hz
    assert abs(ds.receptance_phase.sel(response="point").values[0]) < 0.2
    # force transmissibility at 1 Hz: the static load share of the sleeper (about 1/3)
    t25 = float(ds.force_transmissibility.sel(sleeper=25).isel(frequency=0))
    assert 0.25 < t25 < 0.45


def test_slab_first_resonance(site):
    ds = compute_receptance(site, -16)
    f = ds.frequency.values
    peaks = receptance_peaks(f, ds.receptance_magnitude.sel(response="point").values)
    assert 15 <= peaks[0] <= 30, peaks


def test_receptance_is_reciprocal(site):
    """Cross receptance (force at midspan, response at the rail seat) is symmetric in 2D."""
    a = compute_receptance(site, 25, excitation="midspan", freqs=np.array([50.0, 300.0]))
    b = compute_receptance(site, 25, excitation="railseat", freqs=np.array([50.0, 300.0]))
    # b's 'midspan' response (index 2) with railseat excitation equals a's cross response
    np.testing.assert_allclose(a.receptance_magnitude.sel(response="cross_railseat"),
                               b.receptance_magnitude.sel(response="midspan"), rtol=1e-8)
