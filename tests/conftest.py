import numpy as np
import pytest

from tz3d.params import default_site


@pytest.fixture(scope="session")
def site():
    return default_site()


@pytest.fixture(scope="session")
def passby(site):
    from tz3d.simulate import simulate_passby

    return simulate_passby(site)


def uniform_ballasted_site(**changes):
    """A long ballasted-only track (no slab, no transition)."""
    s = default_site()
    return s.replace(layout={"slab_length_m": 0.0, "ballasted_length_m": 36.0}, **changes)


@pytest.fixture
def rng():
    return np.random.default_rng(1)


@pytest.fixture(scope="module")
def mesh_cache(tmp_path_factory):
    """A fresh 3D mesh cache for the module (TZ3D_MESH_CACHE), restored afterwards."""
    import os

    old = os.environ.get("TZ3D_MESH_CACHE")
    os.environ["TZ3D_MESH_CACHE"] = str(tmp_path_factory.mktemp("meshes"))
    yield
    if old is None:
        os.environ.pop("TZ3D_MESH_CACHE", None)
    else:
        os.environ["TZ3D_MESH_CACHE"] = old
