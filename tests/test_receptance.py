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


def test_transfer_receptance_in_a_bundle_is_the_models(site, tmp_path):
    """A hammer test's transfer receptance (response three sleepers away) written by synth is
    what predict computes for that channel, and it decays with distance from the hammer."""
    from tz3d.compare.predict import predict
    from tz3d.measurements import read_bundle
    from tz3d.workflows.synth import ChannelSpec, synthesize

    hammer = {"sleeper": 25, "at": "midspan"}
    channels = [ChannelSpec("point", "receptance", excitation=hammer, response=hammer),
                ChannelSpec("far", "receptance", excitation=hammer, response={"sleeper": 28, "at": "railseat"}),
                ChannelSpec("near", "receptance", excitation=hammer, response={"sleeper": 25, "at": "railseat"})]
    bundle = read_bundle(synthesize(site, [], tmp_path / "b", noise=0.0, parameter_spread=0.0, channels=channels))
    pred = predict(site, bundle)
    for c in bundle.channels:
        data = np.interp(pred.x[c.id], c.x, c.y)
        np.testing.assert_allclose(pred.y[c.id], data, rtol=1e-6, err_msg=c.id)
    low = pred.x["far"] < 10.0
    assert (pred.y["far"][low] < 0.5 * pred.y["near"][low]).all()
    ds = compute_receptance(site, 25, transfer=((28, "railseat"),))
    assert "railseat_s28" in ds.response.values
    np.testing.assert_allclose(ds.receptance_magnitude.sel(response="cross_railseat"),
                               compute_receptance(site, 25).receptance_magnitude.sel(response="cross_railseat"))


def test_slab_soil_mass_is_inertia_only(site):
    """slab.foundation_mass_kg_per_m moves with the base slab without weighing on its bed: the
    static state stays the massless bed's, and the slab's first resonance falls as
    sqrt(m / (m + m_f)) of the slab's own mass per metre (top blocks and base slab)."""
    from tz3d.simulate import compute_static

    s = site.slab
    m_slab = s.top_block_mass_per_length_kg_per_m + s.base_slab_mass_per_length_kg_per_m
    heavy = site.replace(slab={"foundation_mass_kg_per_m": 3 * m_slab})
    w0 = compute_static(site)["static_sleeper_displacement"].values
    w1 = compute_static(heavy)["static_sleeper_displacement"].values
    np.testing.assert_allclose(w1, w0, rtol=1e-9, atol=1e-12)
    f = np.arange(5.0, 40.0, 0.25)
    peak = [receptance_peaks(f, compute_receptance(x, -16, freqs=f).receptance_magnitude.sel(response="point").values)[0]
            for x in (site, heavy)]
    assert 0.4 < peak[1] / peak[0] < 0.6, peak  # sqrt(1/4) = 0.5, the rail and pads aside
