"""The bundle reader follows shared/spec/measurements.md and rejects malformed bundles clearly."""

import hashlib

import pytest

from tz3d.measurements import BundleError, read_bundle

MANIFEST = """schema = "tz-measurements/1"
[site]
name = "test"
[train]
speed_m_per_s = 16.67
axle_load_kg = 31500
[[channels]]
id = "rec-b"
kind = "receptance"
file = "rec.csv"
excitation = { sleeper = 25, at = "midspan" }
response = { sleeper = 25, at = "midspan" }
valid_hz = [20.0, 500.0]
[[channels]]
id = "disp-s5"
kind = "time_history"
quantity = "sleeper_displacement"
location = { sleeper = 5 }
file = "disp.csv"
[[channels]]
id = "settle-s5"
kind = "settlement"
location = { sleeper = 5 }
file = "settle.csv"
"""
FILES = {
    "rec.csv": "frequency_hz,magnitude_m_per_n,coherence\n10,1.5e-8,0.9\n20,1.6e-8,0.95\n30,1.7e-8,0.99\n",
    "disp.csv": "time_s,value,low,high\n0.0,0.0001,0.00009,0.00011\n0.001,0.0002,0.00018,0.00022\n0.002,0.0003,0.0002,0.0004\n",
    "settle.csv": "traffic_mgt,settlement_m\n0.5,0.001\n1.0,0.0015\n",
}


@pytest.fixture
def bundle(tmp_path):
    d = tmp_path / "b"
    d.mkdir()
    (d / "bundle.toml").write_text(MANIFEST)
    for k, v in FILES.items():
        (d / k).write_text(v)
    return d


def test_reads_the_spec_layout(bundle):
    b = read_bundle(bundle)
    assert [c.id for c in b.channels] == ["rec-b", "disp-s5", "settle-s5"]
    rec = b.channel("rec-b")
    assert rec.valid_hz == (20.0, 500.0) and rec.coherence is not None
    disp = b.channel("disp-s5")
    assert disp.quantity == "sleeper_displacement" and disp.low is not None and disp.sleeper == 5
    assert b.train["axle_load_kg"] == 31500


def digest(folder):
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


CASES = [
    ("missing file", lambda d: (d / "disp.csv").unlink(), ["disp.csv", "disp-s5", "file not found"]),
    ("bad header", lambda d: (d / "rec.csv").write_text("freq,mag\n1,2\n3,4\n"), ["rec.csv", "rec-b", "row 1", "header"]),
    ("unknown quantity", lambda d: edit(d, 'quantity = "sleeper_displacement"', 'quantity = "sleeper_mood"'),
     ["bundle.toml", "disp-s5", "unknown quantity", "sleeper_mood"]),
    ("non-monotone time", lambda d: (d / "disp.csv").write_text("time_s,value\n0.0,1\n0.002,2\n0.001,3\n"),
     ["disp.csv", "disp-s5", "row 4", "increase"]),
    ("non-monotone frequency", lambda d: (d / "rec.csv").write_text("frequency_hz,magnitude_m_per_n\n10,1e-8\n10,2e-8\n"),
     ["rec.csv", "rec-b", "row 3", "increase"]),
    ("NaN", lambda d: (d / "settle.csv").write_text("traffic_mgt,settlement_m\n0.5,0.001\n1.0,nan\n"),
     ["settle.csv", "settle-s5", "row 3", "settlement_m"]),
    ("duplicate id", lambda d: edit(d, 'id = "settle-s5"', 'id = "disp-s5"'), ["bundle.toml", "disp-s5", "duplicate"]),
    ("wrong schema", lambda d: edit(d, "tz-measurements/1", "tz-measurements/9"), ["bundle.toml", "schema"]),
    ("no train", lambda d: edit(d, "[train]\nspeed_m_per_s = 16.67\naxle_load_kg = 31500\n", ""), ["bundle.toml", "[train]"]),
    ("text in data", lambda d: (d / "disp.csv").write_text("time_s,value\n0,1\n0.001,abc\n"), ["disp.csv", "row 3", "abc"]),
    ("bad location", lambda d: edit(d, 'location = { sleeper = 5 }\nfile = "disp.csv"',
                                    'location = { wheel = 2 }\nfile = "disp.csv"'), ["disp-s5", "location"]),
]


def edit(folder, old, new):
    p = folder / "bundle.toml"
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new, 1))


@pytest.mark.parametrize("name, mutate, words", CASES, ids=[c[0] for c in CASES])
def test_malformed_bundles_are_rejected(bundle, name, mutate, words):
    mutate(bundle)
    before = digest(bundle)
    with pytest.raises(BundleError) as err:
        read_bundle(bundle)
    for w in words:
        assert w in str(err.value), (w, str(err.value))
    assert digest(bundle) == before


def test_a_spreadsheet_bom_header_is_read(bundle):
    (bundle / "disp.csv").write_bytes(b"\xef\xbb\xbf" + FILES["disp.csv"].encode())
    assert read_bundle(bundle).channel("disp-s5").x.size == 3


@pytest.mark.parametrize("edit,words", [
    (('file = "disp.csv"', 'file = "../other/disp.csv"'), ["disp-s5", "inside the bundle folder"]),
    (('file = "disp.csv"', 'file = "/etc/passwd"'), ["disp-s5", "inside the bundle folder"]),
    (("valid_hz = [20.0, 500.0]", "valid_hz = [1000.0, 2000.0]"), ["rec-b", "valid_hz", "fewer than 2"]),
])
def test_bundle_paths_and_bands_are_checked_at_read_time(bundle, edit, words):
    (bundle / "bundle.toml").write_text(MANIFEST.replace(*edit))
    with pytest.raises(BundleError) as e:
        read_bundle(bundle)
    assert all(w in str(e.value) for w in words), str(e.value)


def test_a_binary_manifest_is_named(bundle):
    (bundle / "bundle.toml").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(BundleError, match="bundle.toml: not a UTF-8"):
        read_bundle(bundle)


@pytest.mark.parametrize("edit,words", [
    (("location = { sleeper = 5 }\nfile = \"disp.csv\"", "location = { sleeper = 99 }\nfile = \"disp.csv\""),
     ["disp-s5", "outside the modelled track", "99"]),
    (("excitation = { sleeper = 25", "excitation = { sleeper = -40"), ["rec-b", "excitation", "-40"]),
    (('name = "test"', 'name = "test"\nsleeper_spacing_m = 0.65'), ["sleeper_spacing_m = 0.65", "0.6"]),
])
def test_a_bundle_that_does_not_fit_the_site_is_named_before_any_run(bundle, edit, words):
    from tz3d.compare.predict import site_for_bundle
    from tz3d.params import default_site

    (bundle / "bundle.toml").write_text(MANIFEST.replace(*edit))
    with pytest.raises(BundleError) as e:
        site_for_bundle(default_site(), read_bundle(bundle))
    assert all(w in str(e.value) for w in words), str(e.value)


def test_a_unit_slip_is_flagged(bundle):
    from tz3d.compare.predict import site_for_bundle
    from tz3d.params import default_site

    (bundle / "disp.csv").write_text("time_s,value\n0.0,0.1\n0.001,2.5\n0.002,0.3\n")  # mm written as m
    with pytest.raises(BundleError, match="disp-s5.*unit slip"):
        site_for_bundle(default_site(), read_bundle(bundle))


def test_a_rail_point_given_by_x_is_predicted(tmp_path):
    """{ x_m = ... } (allowed by the spec) at the rail seat of sleeper 5 gives that rail seat's
    series."""
    import numpy as np

    from tz3d.compare.predict import Fidelity, predict
    from tz3d.layout import build_layout
    from tz3d.params import default_site

    x5 = build_layout(default_site()).sleeper_position(5)
    d = tmp_path / "b"
    d.mkdir()
    table = """[[channels]]
id = "{id}"
kind = "time_history"
quantity = "rail_bending_moment"
location = {loc}
file = "m.csv"
"""
    (d / "bundle.toml").write_text(MANIFEST.split("[[channels]]")[0]
                                   + table.format(id="by-x", loc=f"{{ x_m = {x5} }}")
                                   + table.format(id="by-sleeper", loc='{ sleeper = 5, at = "railseat" }'))
    (d / "m.csv").write_text("time_s,value\n0.0,0.0\n0.001,100.0\n0.002,0.0\n")
    pred = predict(default_site(), read_bundle(d), Fidelity(dt=4e-3, settlement=False))
    np.testing.assert_allclose(pred.y["by-x"], pred.y["by-sleeper"], atol=1e-6 * np.abs(pred.y["by-sleeper"]).max())
