"""The wheels' irregularity offsets of a whole pass-by are computed at once (Stepper._path):
what the step-by-step form gives (bit for bit here; a vectorised cosine may differ in the last
bit on another CPU, so the test allows 1e-18 m, about 70 units in the last place)."""

import numpy as np

from tz3d.vehicle import Irregularity


def test_the_offsets_of_every_step_at_once_are_those_of_each_step():
    irr = Irregularity(rail_dips=((4.3, 1.2, 0.002), (4.9, 0.4, -0.001)),
                       wheel_oor=((1, 0.15, 1e-4, 0.3), (1, 0.31, 5e-5, -1.0), (3, 0.9, 2e-4, 0.0)))
    t = np.arange(500) * 2e-3
    wx = 12.0 - 16.7 * t[:, None] - np.array([0.0, 2.5, 17.5, 20.0])[None, :]
    rolled = 16.7 * t
    each = np.array([irr.penetration_offset(wx[k], rolled[k]) for k in range(t.size)])
    at_once = irr.penetration_offsets(wx, rolled)
    assert at_once.shape == (t.size, 4) and np.abs(at_once).max() > 1e-4
    np.testing.assert_allclose(at_once, each, rtol=0, atol=1e-18)
