import json
import subprocess
import sys

import xarray as xr

from tz3d.cli import main


def test_run_writes_result_and_summary(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--model", "2d", "--out", str(out), "--quiet", "--plots", "--dt", "0.001"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("wall_time_s", "dofs", "steps", "dt_s", "travel_m", "peaks"):
        assert key in summary
    assert summary["dt_s"] == 0.001
    assert summary["peaks"]["sleeper_ballast_force"]["max_abs_sleeper_5"] > 30e3
    ds = xr.open_dataset(out / "result.nc")
    assert "rail_bending_moment" in ds and ds.attrs["model"] == "2d"
    assert (out / "passby_sleepers_5_11.png").stat().st_size > 10_000
    assert not list(out.glob(".*"))  # no temporary files left


def test_receptance_cli(tmp_path):
    out = tmp_path / "rec"
    assert main(["receptance", "--model", "2d", "--at", "25", "--out", str(out), "--quiet"]) == 0
    ds = xr.open_dataset(out / "result.nc")
    assert ds.receptance_magnitude.sel(response="point").size == 500


def test_bad_config_is_a_clear_error(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[rail]\nbending_stiffness_n_m2 = -1.0\n")
    r = subprocess.run([sys.executable, "-m", "tz3d.cli", "run", "--config", str(cfg), "--out",
                        str(tmp_path / "o"), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2
    assert str(cfg) in r.stderr and "rail.bending_stiffness_n_m2" in r.stderr and "allowed range" in r.stderr
    assert not (tmp_path / "o").exists()


def test_effects_listing(capsys):
    assert main(["effects"]) == 0
    text = capsys.readouterr().out
    for kind in ("voided_sleepers", "ballast_shear_coupling", "support_stiffness_variation",
                 "under_sleeper_pads", "wheel_out_of_roundness", "rail_irregularity"):
        assert kind in text


def test_version_and_a_closed_pipe_end_cleanly():
    v = subprocess.run([sys.executable, "-m", "tz3d.cli", "--version"], capture_output=True, text=True)
    assert v.returncode == 0 and v.stdout.startswith("tz3d ")
    p = subprocess.run(f"'{sys.executable}' -m tz3d.cli effects | head -1", shell=True, capture_output=True, text=True)
    assert "Traceback" not in p.stderr and p.stdout.startswith("voided_sleepers")


# bad options, site files, bundles and output folders: tests/test_bad_input.py (one table, subprocesses)


def test_a_second_run_into_a_locked_folder_is_refused(tmp_path):
    import fcntl

    out = tmp_path / "out"
    out.mkdir()
    with (out / ".tz3d.lock").open("a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        p = subprocess.run([sys.executable, "-m", "tz3d.cli", "run", "--out", str(out)], capture_output=True, text=True)
    assert p.returncode == 2 and "another tz3d run" in p.stderr and not (out / "result.nc").exists()


def test_outputs_follow_the_umask(tmp_path):
    import os

    from tz3d.results import atomic_write_bytes

    old = os.umask(0o022)
    try:
        atomic_write_bytes(tmp_path / "a.txt", b"x")
        assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644  # mkstemp alone gives 0600
    finally:
        os.umask(old)


def test_an_implausible_run_warns_and_names_the_parameter(tmp_path, capsys):
    site = tmp_path / "soft.toml"
    site.write_text("[ballasted]\nballast_stiffness_n_per_m = 3e5\n")  # 163 mm under the train
    assert main(["run", "--config", str(site), "--out", str(tmp_path / "r"), "--quiet", "--dt", "0.002"]) == 0
    err = capsys.readouterr().err
    assert "warning: train-induced sleeper displacement" in err and "ballasted.ballast_stiffness_n_per_m" in err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert any("ballast_stiffness" in w for w in summary["warnings"])


def test_a_run_that_is_no_track_stops_and_names_the_parameter(tmp_path, capsys):
    """1 N/m of ballast: displacements of some 200 m, which used to be written with a warning."""
    site = tmp_path / "soft.toml"
    site.write_text("[ballasted]\nballast_stiffness_n_per_m = 1.0\n")
    assert main(["run", "--config", str(site), "--out", str(tmp_path / "r"), "--quiet", "--dt", "0.002"]) == 2
    err = capsys.readouterr().err
    assert "tz3d: error: the pass-by diverged at step 200" in err and "ballasted.ballast_stiffness_n_per_m" in err
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").iterdir())


def test_a_passby_result_is_small_and_within_its_stored_precision(tmp_path):
    """The default 2D pass-by's result.nc: under 4 MB (it was 14 MB of float64), every quantized
    variable within half its unit's step plus float32's rounding of the computed value, and
    the coordinates and the gravity state exact."""
    import numpy as np

    from tz3d.params import default_site
    from tz3d.reports.runs import write_passby
    from tz3d.results.schema import STORED_DECIMALS, stored_precision
    from tz3d.simulate import simulate_passby

    ds = simulate_passby(default_site())
    write_passby(ds, tmp_path, plots=False)
    path = tmp_path / "result.nc"
    assert path.stat().st_size < 4e6
    back = xr.load_dataset(path)
    quantized = 0
    for name, v in ds.data_vars.items():
        stored = back[name].values
        if "time" in v.dims and v.attrs["units"] in STORED_DECIMALS:
            quantized += 1
            tol = stored_precision(v.attrs["units"], np.nanmax(np.abs(v.values)))
            assert np.nanmax(np.abs(stored - v.values)) <= tol, name
            assert back[name].dtype == np.float32
        else:
            np.testing.assert_array_equal(stored, v.values, err_msg=name)
    assert quantized >= 9
    np.testing.assert_array_equal(back.time.values, ds.time.values)


def test_progress_is_plain_lines_when_stderr_is_not_a_terminal():
    import io

    from tz3d.workflows.progress import Progress

    log = io.StringIO()
    bar = Progress(False, "2d pass-by", stream=log)
    for k in range(101):
        bar(k, 100)
    bar.close()
    lines = log.getvalue().splitlines()
    assert lines[0].startswith("2d pass-by: 0/100 step (0 %)") and lines[-1].startswith("2d pass-by: 100/100 step (100 %)")
    assert len(lines) == 2 and "\r" not in log.getvalue() and "?step/s" not in log.getvalue()
    quiet = io.StringIO()
    Progress(True, "x", stream=quiet)(5, 10)
    assert quiet.getvalue() == ""


def test_max_effects_is_bounded_by_the_diagnosis_limit(tmp_path, capsys):
    """--max-effects is checked before any work, against the diagnosis's own limit (the CLI keeps
    a copy of it out of its imports for start-up time)."""
    import pytest

    from tz3d.cli import MAX_EFFECTS
    from tz3d.compare import diagnose

    assert MAX_EFFECTS == diagnose.MAX_EFFECTS
    for bad in ("0", str(MAX_EFFECTS + 1)):
        with pytest.raises(SystemExit):
            main(["diagnose", "--data", str(tmp_path), "--out", str(tmp_path / "d"), "--max-effects", bad])
        err = capsys.readouterr().err
        assert f"{bad} is outside the allowed range 1 to {MAX_EFFECTS} of --max-effects" in err
    with pytest.raises(ValueError, match="max_effects = 0: allowed 1..3"):
        diagnose.diagnose(None, tmp_path, max_effects=0)
