"""The channel kinds' contract (params/channels.py): one entry per kind, and each layer's
behaviour table holds every kind."""

import pytest

from tz3d.compare import evidence, metrics, predict
from tz3d.measurements import bundle
from tz3d.params.channels import CHANNEL_KINDS, channel_kind, kinds_where


def test_every_kind_has_its_reader_checks_and_metric():
    for name in CHANNEL_KINDS:
        assert name in bundle.MANIFEST_READERS
        assert name in bundle.ROW_CHECKS
        assert name in metrics.CHANNEL_ERRORS
    assert bundle.KINDS == tuple(CHANNEL_KINDS)
    assert tuple(predict.PREDICTORS) == tuple(CHANNEL_KINDS)  # predicted in the kinds' order
    # the unexplained report covers the fitted kinds
    assert set(kinds_where(fitted=True)) <= set(evidence.UNEXPLAINED_WHERE)


def test_properties_of_the_shipped_kinds():
    assert kinds_where(spectral=True) == ("receptance",)
    assert kinds_where(time_aligned=True) == ("time_history",)
    assert kinds_where(fitted=True) == ("receptance", "time_history")
    assert kinds_where(needs_train=False) == ("receptance",)
    assert channel_kind("settlement").x_label == "Traffic [MGT]"


def test_an_unknown_kind_names_the_allowed_ones():
    with pytest.raises(KeyError, match="receptance, time_history, settlement"):
        channel_kind("spectrum")


def test_a_bundle_with_an_unknown_kind_names_the_channel(tmp_path):
    (tmp_path / "bundle.toml").write_text('schema = "tz-measurements/1"\n[site]\nname = "x"\n'
                                          '[[channels]]\nid = "a"\nkind = "spectrum"\nfile = "a.csv"\n')
    with pytest.raises(bundle.BundleError, match=r"channel 'a': kind must be one of receptance, time_history"):
        bundle.read_bundle(tmp_path)
