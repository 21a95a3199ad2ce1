"""Measurement bundles (``tz-measurements/1``): reader, and synthetic bundles from the model."""

from tz3d.measurements.bundle import SCHEMA, Bundle, BundleError, Channel, read_bundle

__all__ = ["SCHEMA", "Bundle", "BundleError", "Channel", "read_bundle"]
