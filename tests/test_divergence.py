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
