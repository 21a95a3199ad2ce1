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


def sigkill_when(argv: list[str], ready, timeout_s: float) -> None:
    """Start ``argv`` in its own process group and SIGKILL the group once ``ready()`` is true
    (a checkpoint written); fails if the run ends first or ``timeout_s`` passes."""
    import os
    import signal
    import subprocess
    import time

    proc = subprocess.Popen(argv, start_new_session=True)
    t0 = time.time()
    while not ready():
        assert proc.poll() is None, "the run ended before it could be killed"
        assert time.time() - t0 < timeout_s, f"not ready after {timeout_s} s"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
