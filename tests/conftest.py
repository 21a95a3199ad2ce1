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
