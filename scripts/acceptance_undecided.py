"""What the data could not decide in the measured acceptance sets (compare/decide.py applied
to their records as recorded: nothing refitted), and which measurement would have decided.

    .venv/bin/python scripts/acceptance_undecided.py BUNDLES_ROOT [OUT.json]

BUNDLES_ROOT holds one folder per set (its lower-case name) with the set's bundles in
``bundles/``; a bundle that is missing is made again from its case's seed (a 3D-form bundle
takes some minutes). Prints one line per selected effect and alternative; OUT.json keeps them.
"""

import json
import sys
import time
from pathlib import Path

from tz3d.results import atomic_write_json
from tz3d.workflows.acceptance import ACCEPTANCE_RECORDS, MEASURED, undecided_of_record

if __name__ == "__main__":
    root = Path(sys.argv[1])
    out = {}
    for m in MEASURED:
        for case in m.cases:
            rec = json.loads((ACCEPTANCE_RECORDS / m.records / f"{case.name}.json").read_text())
            t0 = time.perf_counter()
            und = undecided_of_record(case, rec, root / m.name.lower())
            truth = [t["kind"] for t in rec["truth"]]
            chosen = [s["kind"] for s in rec["selected"]]
            out[case.name] = {"set": m.name, "truth": truth, "selected": chosen, "undecided": und,
                              "wall_time_s": time.perf_counter() - t0}
            print(f"{m.name} {case.name}: truth {truth}, selected {chosen} ({time.perf_counter() - t0:.1f} s)")
            for u in und:
                best = u["measurements"][0] if u["measurements"] else None
                print(f"    {u['effect']} ({u['location']}) vs {u['alternative']} ({u['alternative_location']}): "
                      f"gap {u['evidence_gap']:+.2f}, separation {u['separation']:.2f}"
                      + (" UNDECIDED" if u["undecided"] else "")
                      + (f"; best {best['quantity']} at {best['sleeper']} {best['separation']:.2f}" if best else ""))
    if len(sys.argv) > 2:
        atomic_write_json(Path(sys.argv[2]), out)
