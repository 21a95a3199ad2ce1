"""Reduced 2D transition-zone model: beams, rigid sleepers, seven-parameter substructure, 3MB slab."""

from tz3d.track2d.assemble import assemble_track_2d, properties_2d

__all__ = ["assemble_track_2d", "properties_2d"]
