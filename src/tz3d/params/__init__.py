"""Site, track, vehicle, analysis and settlement parameters: frozen, validated, TOML in/out."""

from tz3d.params.effects import EFFECT_KEYS, Effect, parse_effect
from tz3d.params.fields import SiteError
from tz3d.params.site import (
    SECTIONS,
    Analysis,
    Ballasted,
    G,
    Layout,
    Rail,
    Settlement,
    Site,
    Slab,
    Vehicle,
    default_site,
    load_site,
    save_site,
    site_from_dict,
)

__all__ = [
    "EFFECT_KEYS", "Effect", "parse_effect", "SiteError", "G", "SECTIONS", "Analysis", "Ballasted",
    "Layout", "Rail", "Settlement", "Site", "Slab", "Vehicle", "default_site", "load_site",
    "save_site", "site_from_dict",
]
