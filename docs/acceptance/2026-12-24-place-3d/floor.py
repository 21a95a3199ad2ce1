"""The 3D error (the 3D stage's score, 16 frequencies; and compare --model 3d's, 80) of the
0.6 m model without the effect and with the truth itself: the floor a refit can reach."""
import sys
from tz3d.compare.diagnose3d import FIDELITY_3D
from tz3d.compare.metrics import compare_prediction
from tz3d.compare.predict import Fidelity, predict
from tz3d.measurements import read_bundle
from tz3d.params import Effect, load_site

site = load_site("site06.toml")
bundle = read_bundle(sys.argv[1])
truth = Effect(sys.argv[2], eval(sys.argv[3]))
for label, s in (("without", site), ("truth", site.with_effects(truth))):
    for fid in (FIDELITY_3D, Fidelity(settlement=False)):
        e = compare_prediction(bundle, predict(s, bundle, fid, "3d")).total
        print(label, fid.max_frequencies, f"{e:.3f}", flush=True)
