"""A pass-by that diverges stops with an error naming the step, the time, the chattering
contact elements and the likely cause, and writes nothing (issue 34, item 2: a wrong answer
is not delivered as a result). The threshold is lowered here so that a sound run stands for
one that grows without bound."""

import numpy as np
import pytest

import tz3d.solvers.newmark as nm
from tz3d.cli import main
from tz3d.params import Effect, default_site
from tz3d.simulate import assemble, passby_span
from tz3d.vehicle import Irregularity, build_vehicle


def test_a_diverging_passby_stops_the_command_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(nm, "DIVERGED_DISPLACEMENT_M", 1e-4)
    out = tmp_path / "run"
    assert main(["run", "--model", "2d", "--out", str(out), "--quiet", "--dt", "0.004"]) == 2
    err = capsys.readouterr().err
    assert "tz3d: error: the pass-by diverged at step 200 (t = 0.8000 s" in err, err
    assert "Nothing was written" in err and "furthest from the default site's" in err
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("loop", ["python", "compiled"])
def test_both_loops_check_and_the_python_loop_counts_the_chatter(monkeypatch, loop):
    site = default_site().with_effects(Effect("voided_sleepers", {"sleepers": (11,), "gaps_m": (0.002,)}))
    system = assemble(site, "2d")
    monkeypatch.setattr(nm, "DIVERGED_DISPLACEMENT_M", 1e-4)

    x0, x1 = passby_span(site)
    with pytest.raises(nm.PassbyDiverged) as info:
        nm.simulate_passby_system(system, build_vehicle(site), Irregularity(), x_lead_start=x0, x_lead_end=x1,
                                  dt=0.004, loop=loop)
    err = info.value
    assert err.step == 200 and err.time_s == pytest.approx(0.8)
    assert isinstance(err.chattering, np.ndarray)
    assert ("no contact chatter was counted" in str(err)) == (loop == "compiled" or err.chattering.size == 0)


def test_the_error_names_the_spectral_radius_to_lower(monkeypatch):
    """Average acceleration is told to try a spectral radius below 1 (naming both models' keys);
    generalised-alpha is told which rho_inf did not damp enough."""
    site = default_site().with_effects(Effect("voided_sleepers", {"sleepers": (11,), "gaps_m": (0.002,)}))
    system = assemble(site, "2d")
    x0, x1 = passby_span(site)
    monkeypatch.setattr(nm, "DIVERGED_DISPLACEMENT_M", 1e-4)
    monkeypatch.setattr(nm, "CHATTER_SHARE", -1.0)  # every element counts as chattering: the cause names them
    for rho, says in ((1.0, "solid3d.spectral_radius_infinity for the 3D"),
                      (0.5, "generalised-alpha at rho_inf = 0.5 does not damp enough")):
        with pytest.raises(nm.PassbyDiverged) as info:
            nm.simulate_passby_system(system, build_vehicle(site), Irregularity(), x_lead_start=x0,
                                      x_lead_end=x1, dt=0.004, rho_inf=rho, loop="python")
        assert says in str(info.value), str(info.value)


SOFT_SLAB = """[materials3d]
ballast_youngs_modulus_pa = 50.1e6
sub_ballast_youngs_modulus_pa = 67.8e6
soil_1_youngs_modulus_pa = 370e6
soil_2_youngs_modulus_pa = 709e6

[solid3d]
{rho}under_sleeper_pad_stiffness_n_per_m = 84.7e6
slab_support_modulus_factor = 0.19
bottom_boundary = "fixed"
mesh_size_m = 0.6
"""


@pytest.mark.slow
def test_the_soft_slab_passby_that_diverged_stops_naming_the_chatter(tmp_path, capsys):
    """The 3D case of docs/model3d.md ("Not calibrated: the slab support"): a calibration's
    ballasted side with its slab support at 0.19 exited 0 with sleeper displacements of 11.2 m.
    Measured 2026-12-20 (0.6 m mesh, 45 s): stopped at step 500, 81 of 1 116 contact elements
    (the slab's and sleeper 6's) chattering. With average acceleration (rho_inf = 1, the 3D
    default before 2026-12-24) it still diverges: that is what the error is tested on."""
    cfg = tmp_path / "site.toml"
    cfg.write_text(SOFT_SLAB.format(rho="spectral_radius_infinity = 1.0\n"))
    out = tmp_path / "run"
    assert main(["run", "--model", "3d", "--config", str(cfg), "--out", str(out), "--quiet", "--no-renders"]) == 2
    err = capsys.readouterr().err
    assert "the pass-by diverged at step" in err and "contact elements (the slab" in err and "chatter" in err, err
    assert "solid3d.spectral_radius_infinity" in err, err
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.slow
def test_the_soft_slab_passby_runs_at_the_3d_default(tmp_path, capsys):
    """The same pass-by at the 3D model's default, generalised-alpha with rho_inf = 0.5
    (solid3d.spectral_radius_infinity): measured 2026-12-24 at 2 ms, it ran at 0.6, 0.5 and 0
    and diverged at 1, 0.8 and 0.7 (docs/solvers.md). It runs through with no plausibility
    warning, and its train-induced sleeper displacement stays a track's."""
    import xarray as xr

    cfg = tmp_path / "site.toml"
    cfg.write_text(SOFT_SLAB.format(rho=""))
    out = tmp_path / "run"
    assert main(["run", "--model", "3d", "--config", str(cfg), "--out", str(out), "--quiet", "--no-renders"]) == 0
    assert "warning" not in capsys.readouterr().err
    with xr.open_dataset(out / "result.nc") as ds:
        d = ds.sleeper_displacement.values
    assert np.nanmax(np.abs(d - d[0])) < 0.01


def test_a_cycling_contact_state_is_held_at_the_gap_and_what_still_cycles_is_warned_of():
    """Where the state cycles between neighbours (a gap closing with speed: the damper's jump),
    the disagreeing elements are held at their gap: the default pass-by, which kept one such
    state unsettled in 4 404 steps, now settles every step, with the element held at its gap in
    one. A state that still does not settle is counted in the result, and more than 1 % of the
    steps is a warning."""
    from tz3d.reports.runs import plausibility
    from tz3d.simulate import simulate_passby

    site = default_site()
    ds = simulate_passby(site)  # its own step, 0.5 ms
    assert ds.attrs["unsettled_contact_steps"] == 0 and ds.attrs["held_contact_steps"] >= 1
    assert not any("did not settle" in w for w in plausibility(ds, site))
    ds.attrs["unsettled_contact_steps"] = ds.attrs["steps"] // 10
    assert any("did not settle within 24 sweeps" in w for w in plausibility(ds, site))


def test_sleepers_faster_than_a_track_are_warned_of_before_the_displacements_show_it():
    """A run whose stiff modes grow can end before any displacement is implausible (at rho_inf
    0.7 the soft-slab run's fastest dof had 7.4 m/s at 1.1 cm one step before it diverged): a
    sleeper faster than 1 m/s is a warning. The default pass-by's sleepers stay near 0.05 m/s."""
    from tz3d.reports.runs import plausibility
    from tz3d.simulate import simulate_passby

    site = default_site()
    ds = simulate_passby(site, dt=0.004)
    assert not any("sleeper velocity" in w for w in plausibility(ds, site))
    t = ds.time.values
    wobble = 5e-3 * np.cos(np.pi * np.arange(t.size))[:, None]  # 5 mm, period 2 steps: 2.5 m/s at 4 ms
    ds["sleeper_displacement"] = ds.sleeper_displacement + wobble
    warnings = plausibility(ds, site)
    assert any(w.startswith("sleeper velocity up to 2.5") for w in warnings), warnings
    assert not any("train-induced sleeper displacement" in w for w in warnings)


def test_a_fit_candidate_whose_passby_diverges_is_a_bad_fit_not_a_crash(tmp_path, monkeypatch):
    """In a calibration or a diagnosis a candidate whose pass-by diverges gets the largest misfit
    (DIVERGED_RESIDUAL in every entry) instead of stopping the fit."""
    from tz3d.compare.objective import DIVERGED_RESIDUAL, Objective
    from tz3d.measurements import read_bundle
    from tz3d.workflows.synth import default_channels, synthesize

    def diverge(*args, **kwargs):
        raise nm.PassbyDiverged("diverged", 5, 0.01, np.zeros(0, dtype=int))

    channels = [c for c in default_channels() if c.kind == "time_history"][:2]
    obj = Objective(read_bundle(synthesize(default_site(), [], tmp_path / "b", channels=channels, seed=1)))
    monkeypatch.setattr("tz3d.compare.objective.predict", diverge)
    r = obj.residual(default_site())
    assert r.size == sum(c.x.size for c in obj.channels) and np.all(r == DIVERGED_RESIDUAL)
