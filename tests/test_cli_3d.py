"""The 3D commands end to end on a small site: mesh, static (with renders), receptance."""

import json

import numpy as np
import pytest
import xarray as xr

pytest.importorskip("gmsh")

from tz3d.cli import main  # noqa: E402

SMALL = """
[layout]
ballasted_length_m = 7.2
slab_length_m = 2.4
[analysis]
lead_in_m = 0.5
lead_out_m = 0.5
receptance_min_hz = 20.0
receptance_max_hz = 400.0
[solid3d]
lateral_extent_m = 3.0
soil_1_thickness_m = 1.0
soil_2_thickness_m = 1.0
receptance_points = 6
"""


@pytest.fixture
def small_site(tmp_path, monkeypatch):
    monkeypatch.setenv("TZ3D_MESH_CACHE", str(tmp_path / "meshes"))
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    return cfg


def test_mesh_command_writes_mesh_statistics_and_render(tmp_path, small_site):
    out = tmp_path / "mesh"
    assert main(["mesh", "--config", str(small_site), "--mesh-size", "0.4", "--out", str(out), "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["hexahedra"] == sum(s["elements_per_material"].values())
    assert all(s["elements_per_material"][m] > 0 for m in ("ballast", "sleeper", "base_slab", "top_block"))
    assert s["mesh_size_m"] == 0.4 and s["dofs"] == 3 * s["nodes"]
    assert (out / "mesh.msh").stat().st_size > 10_000
    assert (out / "mesh.png").stat().st_size > 20_000
    # a second call reads the cached mesh (same digest, no rebuild)
    assert main(["mesh", "--config", str(small_site), "--mesh-size", "0.4", "--out", str(tmp_path / "m2"), "--quiet"]) == 0
    assert json.loads((tmp_path / "m2" / "summary.json").read_text())["mesh_digest"] == s["mesh_digest"]
    assert len(list((tmp_path / "meshes").glob("*.msh"))) == 1


def test_static_3d_writes_fields_and_renders(tmp_path, small_site):
    out = tmp_path / "static"
    assert main(["static", "--model", "3d", "--config", str(small_site), "--mesh-size", "0.4", "--out", str(out),
                 "--quiet"]) == 0
    ds = xr.open_dataset(out / "result.nc")
    assert ds.attrs["model"] == "3d" and ds.attrs["mesh_size_m"] == 0.4
    assert ds.displacement.dims == ("node", "component")
    assert float(ds.p_ini.max()) > 0 and np.all(ds.q_ini.values >= 0)
    assert ds.p_ini.attrs["units"] == "Pa"
    s = json.loads((out / "summary.json").read_text())
    assert s["open_contacts"] == 0
    for name in s["renders"]:
        assert (out / name).stat().st_size > 20_000


def test_receptance_3d_cli(tmp_path, small_site):
    out = tmp_path / "rec"
    assert main(["receptance", "--model", "3d", "--at", "6", "--config", str(small_site), "--mesh-size", "0.4",
                 "--out", str(out), "--quiet"]) == 0
    ds = xr.open_dataset(out / "result.nc")
    m = ds.receptance_magnitude.sel(response="point")
    assert m.size == 6 and np.all(np.isfinite(m.values)) and np.all(m.values > 1e-10)
    assert ds.attrs["model"] == "3d"
    assert (out / "receptance.png").exists()
