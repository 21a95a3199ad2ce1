import subprocess
import sys


def test_import_is_light():
    code = "import sys, tz3d; print(any(m in sys.modules for m in ('gmsh', 'pyvista', 'matplotlib', 'xarray')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_dask_is_hidden_only_from_the_commands_that_never_use_it():
    """xarray imports Dask to ask whether an array is Dask's (0.4 s of a `tz3d run`): the tz3d
    program hides it from the commands that never use it, and from no other."""
    code = ("import sys; from tz3d.__main__ import hide_dask; "
            "print(hide_dask('diagnose'), 'dask' in sys.modules, hide_dask('run'), sys.modules['dask'], "
            "hide_dask('run'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False", "True", "None", "False"]


def test_the_tz3d_program_writes_a_passby_without_importing_dask(tmp_path):
    code = ("import sys; sys.argv = ['tz3d', 'run', '--model', '2d', '--dt', '0.004', '--quiet', '--out', sys.argv[1]]; "
            "from tz3d.__main__ import console; rc = console(); "
            "print(rc, sys.modules.get('dask', 'absent'), sys.modules.get('dask.array', 'absent'))")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["0", "None", "absent"]
    import xarray as xr

    with xr.open_dataset(tmp_path / "result.nc") as ds:
        assert ds.sleeper_displacement.size > 0 and float(abs(ds.sleeper_displacement).max()) > 1e-4
