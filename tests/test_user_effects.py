"""A user's own effect kinds: a file outside the package (``--effects PATH.py``), the errors a
bad file or a property the models lack gets, and the plug-in example as users copy it."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tz3d.params import Effect, contract, default_site
from tz3d.track2d.assemble import assemble_track_2d

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "add_your_own_effect.py"

KIND_FILE = '''
from tz3d.effects import EffectKind, KeySpec, register

def track_2d(p, t):
    t.sleeper[{prop!r}][p["sleeper"] - 1] *= p["factor"]

register(EffectKind(
    name="heavy_sleeper", keys={{"sleeper": KeySpec("-", 1, 10_000, "int", "sleeper"),
                                "factor": KeySpec("-", 0.1, 10.0, "float", "mass factor")}},
    meaning="a heavier sleeper", receptance="-", time_history="-", settlement="-",
    describe=lambda p: "heavy", magnitude_key="factor", track_2d=track_2d))
'''


@pytest.fixture
def registry(monkeypatch):
    """A scratch copy of the registry: kinds registered in a test leave with it."""
    contract.kinds()
    monkeypatch.setattr(contract, "_REGISTRY", dict(contract._REGISTRY))
    monkeypatch.setattr(contract, "_loaded_files", set(contract._loaded_files))
    monkeypatch.setattr(contract, "_ordered", None)
    monkeypatch.delenv(contract.ENV_VAR, raising=False)
    return contract


def _write(tmp_path, text, name="my_kinds.py"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_a_kind_in_a_users_file_changes_the_2d_model(tmp_path, registry):
    path = _write(tmp_path, KIND_FILE.format(prop="m_s"))
    assert registry.load_effects_file(path) == ["heavy_sleeper"]
    assert registry.load_effects_file(path) == []  # loading twice is a no-op
    kind = registry.get("heavy_sleeper")
    assert kind.source == str(path.resolve())
    site = default_site()
    base = assemble_track_2d(site)
    heavy = assemble_track_2d(site.with_effects(Effect("heavy_sleeper", {"sleeper": 4, "factor": 3.0})))
    dM = (heavy.M - base.M).tocoo()
    dM.eliminate_zeros()
    i = heavy.probes.sleeper_dof[list(heavy.probes.sleeper).index(4)]  # sleeper 4's dof, its mass tripled
    assert dM.nnz == 1 and dM.row[0] == dM.col[0] == i
    assert dM.data[0] == pytest.approx(2.0 * base.M[i, i], rel=1e-12)
    assert abs(heavy.K - base.K).max() == 0.0


def test_a_kind_reaching_a_property_the_model_lacks_is_told_its_name(tmp_path, registry):
    registry.load_effects_file(_write(tmp_path, KIND_FILE.format(prop="sleeper_colour")))
    site = default_site().with_effects(Effect("heavy_sleeper", {"sleeper": 4, "factor": 3.0}))
    with pytest.raises(KeyError, match=r"has no property 'sleeper_colour'; it has: k_rp, c_rp, m_s"):
        assemble_track_2d(site)


@pytest.mark.parametrize("text, name, message", [
    (None, "missing.py", "no such file"),
    ("x = 1\n", "my_kinds.txt", r"an effect file is a Python module \(\.py\)"),
    ("x = 1\n", "empty.py", "the file registered no effect kind"),
    ("import no_such_module_here\n", "broken.py", "loading it failed: ModuleNotFoundError"),
])
def test_a_bad_effects_file_names_the_file_and_why(tmp_path, registry, text, name, message):
    path = tmp_path / name if text is None else _write(tmp_path, text, name)
    with pytest.raises(registry.EffectsFileError, match=rf"--effects {path}: {message}"):
        registry.load_effects_file(path)


def test_a_users_kind_may_not_take_a_built_in_name(tmp_path, registry):
    path = _write(tmp_path, KIND_FILE.format(prop="m_s").replace('"heavy_sleeper"', '"voided_sleepers"'))
    with pytest.raises(registry.EffectsFileError, match="registered twice"):
        registry.load_effects_file(path)


def test_the_command_line_loads_the_example_plug_in(tmp_path):
    p = subprocess.run([sys.executable, "-m", "tz3d.cli", "effects", "--effects", str(EXAMPLE)],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "rail_pad_degradation: worn (factor < 1) or stiffened rail pads" in p.stdout
    assert "effect kind 'rail_pad_degradation' loaded" in p.stderr
    bad = subprocess.run([sys.executable, "-m", "tz3d.cli", "effects", "--effects", "nope.py"],
                         capture_output=True, text=True, cwd=tmp_path)
    assert bad.returncode == 2 and f"tz3d: error: --effects {tmp_path / 'nope.py'}: no such file" in bad.stderr


def test_the_registry_listing_survives_the_kinds_subpackage():
    """tz3d.effects.kinds is the built-in kinds' subpackage; the listing a plug-in author calls
    is tz3d.effects.registered_kinds, which importing the subpackage does not replace."""
    import importlib

    import tz3d.effects as effects

    importlib.import_module("tz3d.effects.kinds.voided_sleepers")
    assert callable(effects.registered_kinds) and "voided_sleepers" in effects.registered_kinds()
