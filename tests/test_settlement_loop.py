"""The long-term loop on the 2D model: physics of the result, checkpoints and resume."""

import subprocess
import sys

import numpy as np
import pytest
import xarray as xr

from tz3d.params import SiteError, default_site, save_site
from tz3d.settlement import accumulate_settlement, differential_settlement

from .conftest import sigkill_when


@pytest.fixture(scope="module")
def calibrated():
    return accumulate_settlement(default_site(), 12.0)


def test_monotone_with_shakedown(calibrated):
    ds = calibrated
    bal = ds.ballast_settlement.values
    assert (np.diff(bal, axis=0) >= 0).all()
    rolled = np.isfinite(ds.max_sleeper_ballast_force.isel(traffic_mgt=0)).all("wheel").values
    pos = ds.settlement.values[:, rolled]
    assert (np.diff(pos, axis=0) >= -1e-6).all()  # the unloaded position follows the ballast
    # shakedown: mean rate over the first MGT is far above the rate over the last 4 MGT
    s = ds.settlement.sel(sleeper=11)
    early = float(s.interp(traffic_mgt=1.0)) / 1.0
    late = float(s.interp(traffic_mgt=12.0) - s.interp(traffic_mgt=8.0)) / 4.0
    assert late < 0.1 * early
    # where every max force is below the threshold, nothing settles in the next traffic step (the
    # rate of step i -> i + 1 comes from the forces at i; looked for over the whole loop: near
    # 12 MGT the margins are within 0.3 kN of 100 kN forces, and whether a sleeper is quiet at
    # one given step turns on the adaptive steps)
    n_quiet = 0
    for i in range(ds.traffic_mgt.size - 1):
        now, after = ds.isel(traffic_mgt=i), ds.isel(traffic_mgt=i + 1)
        quiet = (now.max_sleeper_ballast_force.max("wheel") < now.threshold_force).values
        n_quiet += int(quiet.sum())
        np.testing.assert_array_equal(after.ballast_settlement.values[quiet], now.ballast_settlement.values[quiet])
    assert n_quiet > 0


def test_local_maximum_near_the_transition(calibrated):
    profile = calibrated.settlement.isel(traffic_mgt=-1).sel(sleeper=slice(1, 20))
    peak = int(profile.idxmax())
    assert 3 <= peak <= 12
    assert float(profile.max()) > float(profile.sel(sleeper=18)) + 0.2e-3
    assert 30 <= calibrated.attrs["steps"] <= 80  # source: 46


def quick_site(**changes):
    return default_site().replace(analysis={"settlement_time_step_s": 2e-3}, settlement={"max_increment_m": 0.4e-3},
                                  **changes)


@pytest.fixture(scope="module")
def quick_calibrated():
    return accumulate_settlement(quick_site(), 12.0)


# the two trends of the source at the comparisons' fidelity (2 ms, 0.4 mm cap): 3.37 vs 2.92 mm
# differential, 5.91 vs 5.44 mm at sleeper 5 (2026-12-14; at the default fidelity the margins are
# larger, docs/benchmarks.md)
@pytest.mark.slow  # the example settlement_2d checks the shear trend in the default suite
def test_shear_coupling_gives_more_differential_settlement(quick_calibrated):
    kw0 = accumulate_settlement(quick_site(ballasted={"shear_stiffness_n_per_m": 0.0, "shear_damping_ns_per_m": 0.0}),
                                12.0)
    assert float(differential_settlement(quick_calibrated)[-1]) > float(differential_settlement(kw0)[-1]) + 0.2e-3


@pytest.mark.slow  # 17 s; the default suite keeps the monotone, resume and shear-trend checks
def test_heavier_axles_settle_more(quick_calibrated):
    heavy = accumulate_settlement(quick_site(vehicle={"axle_load_kg": 32500.0}), 12.0)
    for s in (5, 11):
        assert (float(heavy.settlement.sel(sleeper=s)[-1])
                > float(quick_calibrated.settlement.sel(sleeper=s)[-1]) + 0.2e-3)


def settle_cmd(cfg, out, mgt=0.3):
    return [sys.executable, "-m", "tz3d.cli", "settle", "--config", str(cfg), "--traffic-mgt", str(mgt),
            "--out", str(out), "--quiet"]


def checkpoint_step(out):
    path = out / "checkpoint.npz"
    if not path.exists():
        return -1
    try:
        with np.load(path) as z:
            return int(z["step"])
    except Exception:  # being replaced right now
        return -1


def test_kill_and_resume_gives_the_same_result(tmp_path):
    cfg = save_site(quick_site(), tmp_path / "site.toml")
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    sigkill_when(settle_cmd(cfg, killed), lambda: checkpoint_step(killed) >= 4, 120)
    assert not (killed / "result.nc").exists()
    step_at_kill = checkpoint_step(killed)
    subprocess.run(settle_cmd(cfg, killed), check=True)
    subprocess.run(settle_cmd(cfg, clean), check=True)
    a, b = xr.open_dataset(killed / "result.nc"), xr.open_dataset(clean / "result.nc")
    assert a.attrs["passbys_this_run"] < b.attrs["passbys_this_run"]  # it did resume
    assert step_at_kill >= 4
    for name in ("settlement", "ballast_settlement", "threshold_force", "max_sleeper_ballast_force"):
        np.testing.assert_allclose(a[name].values, b[name].values, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(a.traffic_mgt.values, b.traffic_mgt.values)


def test_changed_config_is_refused_and_restart_works(tmp_path):
    cfg = save_site(quick_site(), tmp_path / "site.toml")
    out = tmp_path / "run"
    subprocess.run(settle_cmd(cfg, out, 0.05), check=True)
    other = save_site(quick_site().replace(vehicle={"axle_load_kg": 30000.0}), tmp_path / "other.toml")
    r = subprocess.run(settle_cmd(other, out, 0.05), capture_output=True, text=True)
    assert r.returncode == 2 and "another configuration" in r.stderr and "--restart" in r.stderr
    r = subprocess.run(settle_cmd(other, out, 0.05) + ["--restart"], capture_output=True, text=True)
    assert r.returncode == 0
    assert xr.open_dataset(out / "result.nc").attrs["target_traffic_mgt"] == 0.05
    for png in ("settlement_vs_traffic.png", "longitudinal_level.png"):
        assert (out / png).stat().st_size > 5000


def test_library_refuses_other_run_and_extends_its_own(tmp_path):
    site = quick_site()
    first = accumulate_settlement(site, 0.02, out=tmp_path)
    more = accumulate_settlement(site, 0.03, out=tmp_path)  # continues from the checkpoint
    assert more.attrs["passbys_this_run"] < first.attrs["passbys_this_run"]
    np.testing.assert_array_equal(more.settlement.values[:first.traffic_mgt.size], first.settlement.values)
    assert float(more.traffic_mgt[-1]) == pytest.approx(0.03)
    assert float(accumulate_settlement(site, 0.02, out=tmp_path).traffic_mgt[-1]) == pytest.approx(0.02)
    with pytest.raises(SiteError):
        accumulate_settlement(site.replace(vehicle={"axle_load_kg": 30000.0}), 0.03, out=tmp_path)
