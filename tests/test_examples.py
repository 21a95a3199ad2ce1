"""Every script in examples/ runs (small settings) and gives its physical number."""

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).parents[1] / "examples").glob("*.py"))


def load(path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_example_is_checked():
    assert {p.stem for p in EXAMPLES} <= set(CHECKS), "add a check for each new example"


CHECKS = {
    # worn pads at 10-13 (x 0.2) in independent-form data: the shipped catalogue attributes
    # nothing and points between rail and sleeper; the plug-in kind is found there and the error
    # falls to within 10 % of the model holding the true pads (nuisance fitted alike)
    "add_your_own_effect": lambda r: (r["significant_before"] == [] and "rail_sleeper" in r["levels_before"]
                                      and r["found"] == "rail_pad_degradation"
                                      and set(r["parameters"]["sleepers"]) <= set(range(9, 15))
                                      and len(set(r["parameters"]["sleepers"]) & {10, 11, 12, 13}) >= 3
                                      and abs(r["parameters"]["factor"] - 0.2) < 0.1
                                      and r["after"] < r["baseline"] and r["after"] <= 1.1 * r["true"]),
    "benchmark_2d_vs_3d": lambda r: (r["dofs"]["3d"] > 10 * r["dofs"]["2d"] and r["passby_time_ratio"] > 1
                                     and all(v["3d"] > 0 for v in r["peaks"].values())
                                     and all(v["3d"] > 0 for v in r["settlement_m"].values())),
    "passby_2d": lambda r: (r["voided_peak_displacement_s11_m"] > r["baseline_peak_displacement_s11_m"] + 5e-4
                            and r["voided_peak_force_s10_n"] > r["baseline_peak_force_s10_n"]),
    # independent-form data: the void is found and sized (the truth inside its interval), the
    # error falls, and the slab receptance's model-form misfit is reported, not forced onto it
    "diagnosis_tutorial": lambda r: (r["found"] == "voided_sleepers" and r["parameters"]["sleepers"] == [11]
                                     and abs(r["parameters"]["gaps_m"][0] / 0.0012 - 1) < 0.25
                                     and r["intervals"]["gaps_m"][0] <= 0.0012 <= r["intervals"]["gaps_m"][1]
                                     and r["after"] < r["before"]
                                     and any(c.startswith("rec-slab") for c in r["unexplained"])),
    "settlement_2d": lambda r: 3 <= r["peak_sleeper"] <= 12 and r["differential_kw120_m"] > r["differential_kw0_m"],
}


# run from a file of their own (tests/test_example_plugin.py), so that pytest-xdist's workers,
# which take a file each, share the examples' time
SEPARATE = ("add_your_own_effect",)


def run_example(path, tmp_path):
    result = load(path).main(fast=True, out=tmp_path)
    assert CHECKS[path.stem](result), result
    assert list(tmp_path.rglob("*.png"))


@pytest.mark.parametrize("path", [p for p in EXAMPLES if p.stem not in SEPARATE], ids=lambda p: p.stem)
def test_example(path, tmp_path):
    run_example(path, tmp_path)
