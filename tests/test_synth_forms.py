"""The synthetic generator's Timoshenko form (issue 32, item 6): a 2D model that differs from
the fitting model further than the independent form, a shear-flexible (Timoshenko) rail and
the slab's top blocks joined into one continuous beam."""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from tz3d.cli import SYNTH_FORMS
from tz3d.params import default_site
from tz3d.system import Rail
from tz3d.track2d import assemble_track_2d
from tz3d.track2d.elements import Triplets, beam_stiffness, timoshenko_stiffness
from tz3d.workflows import synth


def test_the_timoshenko_element_without_shear_flexibility_is_euler_bernoulli():
    np.testing.assert_allclose(timoshenko_stiffness(6.4e6, 1e20, 0.075), beam_stiffness(6.4e6, 0.075), rtol=1e-9)


@pytest.mark.parametrize("n_el", [2, 4, 8])
def test_a_simply_supported_timoshenko_beam_deflects_and_bends_as_theory(n_el):
    """Midspan load P on span L: w = P L^3 / (48 EI) + P L / (4 kGA) and M = P L / 4 at midspan,
    exact at the nodes for any number of elements (the element is exact for end loads)."""
    EI, kGA, L, P = 6.4e6, synth.RAIL_SHEAR_STIFFNESS_N, 0.6, 1e5
    h = L / n_el
    t = Triplets()
    dofs = t.new_dofs(2 * (n_el + 1)).reshape(-1, 2)
    t.beam_chain(dofs[:, 0], dofs[:, 1], EI, 60.0, h, 9.81, kGA)
    K = sp.csr_matrix((np.concatenate([v for *_, v in t.k]),
                       (np.concatenate([r for r, *_ in t.k]), np.concatenate([c for _, c, _ in t.k]))), shape=(t.n, t.n))
    free = np.setdiff1d(np.arange(t.n), [dofs[0, 0], dofs[-1, 0]])
    f = np.zeros(t.n)
    f[dofs[n_el // 2, 0]] = P
    u = np.zeros(t.n)
    u[free] = sla.spsolve(K[free][:, free].tocsc(), f[free])
    assert u[dofs[n_el // 2, 0]] == pytest.approx(P * L**3 / (48 * EI) + P * L / (4 * kGA), rel=1e-9)
    rail = Rail(np.arange(n_el + 1) * h, dofs[:, 0], dofs[:, 1], EI, kGA)
    x = np.array([L / 4, L / 2])
    np.testing.assert_allclose(rail.moment_matrix(x, t.n) @ u, [P * L / 8, P * L / 4], rtol=1e-9)
    # shear makes it softer than Euler-Bernoulli: phi over the span is 0.86 for a UIC60 rail
    assert 12 * EI / (kGA * L**2) == pytest.approx(0.86, abs=0.01)


def test_the_continuous_top_slab_joins_the_blocks():
    """Fewer dofs (no doubled nodes where blocks meet), the same pads per metre: the slab
    sinks under gravity within 2 % of the blocks' model, not identically."""
    site = default_site()
    blocks, joined = assemble_track_2d(site), assemble_track_2d(site, continuous_top_slab=True)
    assert joined.n_dof < blocks.n_dof
    for s in (blocks, joined):
        assert abs(s.K - s.K.T).max() < 1e-6 * abs(s.K).max()
    seats = [np.flatnonzero(s.probes.sleeper < 0) for s in (blocks, joined)]
    w = [sla.spsolve(s.K, s.f_gravity)[s.probes.sleeper_dof[i]] for s, i in zip((blocks, joined), seats, strict=True)]
    assert np.max(np.abs(w[1] / w[0] - 1)) < 0.02
    assert np.max(np.abs(w[1] - w[0])) > 1e-9


def test_the_timoshenko_form_differs_from_the_independent_one_by_its_form(tmp_path):
    """Same seed, so the same perturbed parameters and noise: what differs is the model's form.
    The slab receptance (continuous top slab) and the rail moment (shear-flexible rail)."""
    assert SYNTH_FORMS == synth.FORMS
    channels = [synth.ChannelSpec("rec-slab-point", "receptance", excitation={"sleeper": -16, "at": "midspan"},
                                  response={"sleeper": -16, "at": "midspan"}),
                synth.ChannelSpec("moment-s11", "time_history", "rail_bending_moment",
                                  {"sleeper": 11, "at": "railseat"})]
    data = {}
    for form in ("independent", "timoshenko"):
        path = synth.synthesize(default_site(), [], tmp_path / form, seed=5, channels=channels, form=form)
        data[form] = {c: np.loadtxt(path / f"{c}.csv", delimiter=",", skiprows=1)
                      for c in ("rec-slab-point", "moment-s11")}
        assert f'form = "{form}"' in (path / "truth.toml").read_text()
    ratio = data["timoshenko"]["rec-slab-point"][:, 1] / data["independent"]["rec-slab-point"][:, 1]
    assert np.max(np.abs(np.log10(ratio))) > 0.2  # measured 0.39 decades at 61 Hz (nominal site)
    m0, m1 = (np.max(np.abs(data[f]["moment-s11"][:, 1])) for f in ("independent", "timoshenko"))
    assert 0.005 < abs(m1 / m0 - 1) < 0.1  # measured -2.2 % (nominal site, noise-free)


def test_a_measurement_added_later_leaves_the_bundle_of_the_same_seed_as_it_was(tmp_path):
    """synthesize(added=...): the hammer test over sleeper 11 comes with noise of its own, drawn
    after every other channel's, so the bundle's other files are those of the same seed without
    it, byte for byte; the added receptance differs from the ballasted point receptance."""
    from tz3d.measurements import read_bundle

    chans = [c for c in synth.default_channels() if c.kind == "receptance" or c.id in ("disp-s11", "moment-s11")]
    a = synth.synthesize(default_site(), [], tmp_path / "a", seed=7, channels=chans, form="independent")
    b = synth.synthesize(default_site(), [], tmp_path / "b", seed=7, channels=chans, form="independent",
                         added=[synth.hammer_test(11)])
    for f in sorted(p.name for p in a.iterdir() if p.name != "bundle.toml"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    ch = {c.id: c for c in read_bundle(b).channels}
    assert set(ch) == {c.id for c in chans} | {"rec-s11-point"}
    assert ch["rec-s11-point"].excitation == {"sleeper": 11, "at": "railseat"}
    assert not np.allclose(ch["rec-s11-point"].y, ch["rec-ballasted-point"].y, rtol=1e-3, atol=0.0)
    with pytest.raises(ValueError, match="added channel 'settle-s5'"):
        synth.synthesize(default_site(), [], tmp_path / "c", seed=7, channels=chans[:1],
                         added=[c for c in synth.default_channels() if c.kind == "settlement"][:1])
