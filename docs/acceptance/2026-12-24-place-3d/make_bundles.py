"""Bundles of the 3D model at its default 0.3 m mesh (issue 35, item 2): the issue's case
(design: a soft spot at sleepers 10-12 x 0.5) and two fresh cases made now, looked at only
after the 3D place screening is frozen."""
import sys, time
from pathlib import Path
from tz3d.params import Effect, default_site
from tz3d.params.channels import channel_kind
from tz3d.workflows.synth import default_channels, synthesize

CASES = {
    "design-soft-10-12": ([Effect("support_stiffness_variation", {"sleepers": (10, 11, 12), "factor": 0.5})], 3501),
    "fresh-void-7": ([Effect("voided_sleepers", {"sleepers": (7,), "gaps_m": (0.0015,)})], 3502),
    "fresh-soft-15-17": ([Effect("support_stiffness_variation", {"sleepers": (15, 16, 17), "factor": 0.45})], 3503),
}
site = default_site()
channels = [c for c in default_channels() if channel_kind(c.kind).fitted]
for name in sys.argv[1:] or CASES:
    effects, seed = CASES[name]
    t0 = time.perf_counter()
    synthesize(site, effects, Path("bundles") / name, seed=seed, channels=channels, form="3d", noise=0.03)
    print(name, f"{time.perf_counter() - t0:.0f} s", flush=True)
