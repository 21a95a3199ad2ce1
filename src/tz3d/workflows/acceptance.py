"""The diagnosis's acceptance suite, without the inverse crime.

Every bundle is made by the independent form of the synthetic generator
(``synthesize(form="independent")``: finer rail, clamped rail ends, Rayleigh damping, a
dissipative integrator, unfitted parameters perturbed by up to 10 %, noise that is not white),
with the hidden truths off the screening grid (voids next to sensors, spots between them, dips
between grid points, a shear damping ratio unlike the generator's), several seeds per kind, and
bundles with no effect to measure the false-positive rate. The diagnosing model is the nominal
default site.

``run_case`` diagnoses one case and returns a JSON-able record; ``run_suite`` caches each record
in a folder (an interrupted suite resumes where it stopped).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tz3d.compare.diagnose import (
    DIAGNOSIS_FIDELITY,
    MIN_CHANNEL_SHARE,
    MIN_EVIDENCE,
    SPREAD_MARGIN,
    SPREAD_MIN_NULLS,
    SPREAD_STEP,
    Diagnosis,
    Fit,
    _typed,
    apply_diagnosis,
    diagnose,
    fit_baseline,
    forward_selection,
    judge_round,
    what_remains,
    what_would_decide,
    with_factors,
)
from tz3d.compare.objective import Objective, full_comparison
from tz3d.compare.parallel import dask_client
from tz3d.compare.predict import Fidelity, model_time_history, site_for_bundle
from tz3d.measurements import Channel, read_bundle
from tz3d.params import Effect, default_site, load_site
from tz3d.params.channels import channel_kind
from tz3d.params.contract import get, use_effects_files
from tz3d.params.contract import kinds as registered_kinds
from tz3d.results import atomic_write_json
from tz3d.simulate import simulate_passby
from tz3d.workflows.synth import default_channels, hammer_test, synthesize

KW0 = {"ballasted": {"shear_stiffness_n_per_m": 0.0, "shear_damping_ns_per_m": 0.0}}


@dataclass(frozen=True)
class Case:
    name: str
    effects: tuple[tuple[str, dict], ...]
    seed: int
    site_changes: dict = field(default_factory=dict)
    form: str = "independent"  # synthesize's generating form
    # a user's effect file whose kinds make the data (an effect outside the shipped catalogue);
    # the diagnosis screens the shipped catalogue alone, so such a truth must stay unattributed
    effects_file: str = ""
    # sleepers over which a hammer test (synth.hammer_test) was measured later: the bundle of the
    # same seed without them, value for value, plus those receptances (synthesize(added=...))
    hammer_tests: tuple[int, ...] = ()
    # a site file (repository path) whose values the diagnosis fits with, over the generating
    # site: what a user who derived part of the 2D model elsewhere would diagnose with
    fit_config: str = ""


def _e(kind: str, **p) -> tuple[str, dict]:
    return kind, p


# magnitudes chosen visible to these sensors: each truth's signature carries a few noise variances
# in at least one channel (``visibility``, recorded with each case); a 1 mm void next to a sensor
# leaves under one (0.9 at sleeper 12), and no rule can tell it from the noise
SINGLE = (
    Case("void-s12", (_e("voided_sleepers", sleepers=(12,), gaps_m=(0.0020,)),), 1),
    Case("void-s5", (_e("voided_sleepers", sleepers=(5,), gaps_m=(0.0013,)),), 2),
    Case("soft-7-11", (_e("support_stiffness_variation", sleepers=(7, 8, 9, 10, 11), factor=0.5),), 3),
    Case("soft-19-20", (_e("support_stiffness_variation", sleepers=(19, 20), factor=0.4),), 4),
    Case("shear-100", (_e("ballast_shear_coupling", k_w_n_per_m=100e6, c_w_ns_per_m=150e3),), 5, KW0),
    Case("usp-55", (_e("under_sleeper_pads", k_n_per_m=55e6, c_ns_per_m=40e3),), 6),
    Case("oor-w3", (_e("wheel_out_of_roundness", wheel=3, wavelength_m=0.41, amplitude_m=0.0006, phase_rad=1.1),), 7),
    Case("dip-6.47", (_e("rail_irregularity", center_x_m=6.47, length_m=0.7, depth_m=0.003),), 8),
    Case("dip-2.95", (_e("rail_irregularity", center_x_m=2.95, length_m=0.7, depth_m=0.0028),), 9),
    Case("void-s21", (_e("voided_sleepers", sleepers=(21,), gaps_m=(0.0022,)),), 10),
)
DOUBLE = (
    Case("voids-5+12", (_e("voided_sleepers", sleepers=(5,), gaps_m=(0.0012,)),
                        _e("voided_sleepers", sleepers=(12,), gaps_m=(0.0020,))), 11),
    Case("soft-10-12+dip-4.1", (_e("support_stiffness_variation", sleepers=(10, 11, 12), factor=0.5),
                                _e("rail_irregularity", center_x_m=4.1, length_m=0.7, depth_m=0.0028)), 12),
    # the same kind twice where the sensors see both (the second void of voids-5+12, next to a
    # sensor, leaves about 3.6 noise variances in one channel: below what this data shows)
    Case("voids-11+20", (_e("voided_sleepers", sleepers=(11,), gaps_m=(0.0014,)),
                         _e("voided_sleepers", sleepers=(20,), gaps_m=(0.0012,))), 13),
)
NULL = tuple(Case(f"none-{k}", (), 100 + k) for k in range(1, 11))
CASES = SINGLE + DOUBLE + NULL
# no-effect bundles of their own seeds, used only to set the significance threshold
# (diagnose.MIN_EVIDENCE, by threshold_from_nulls); NULL then measures the false-positive rate
NULL_CALIBRATION = tuple(Case(f"cal-none-{k}", (), 200 + k) for k in range(1, 11))
# Issue 32, item 1 (2026-12-23): effects spread thin over many channels. The rule (the
# evidence's frequency bands, then for every kind, compare/evidence.py, and
# diagnose.SPREAD_EVIDENCE) was designed on
# the 20 no-effect records of CASES and NULL_CALIBRATION and on SPREAD_DESIGN, and frozen with
# SPREAD_MEASUREMENT (fresh seeds: ten no-effect bundles and three polygonal wheels of orders
# 18-20 on a 0.92 m wheel, 0.11-0.15 mm) before any of those was diagnosed.
OOR = "wheel_out_of_roundness"
POLYGON_CIRCUMFERENCE_M = math.pi * 0.92  # a wagon wheel's tread; order n has the wavelength C / n
SPREAD_DESIGN = (
    Case("poly-d1", (_e(OOR, wheel=2, wavelength_m=0.1606, amplitude_m=0.00013, phase_rad=0.4),), 501),
    Case("poly-d2", (_e(OOR, wheel=4, wavelength_m=0.1521, amplitude_m=0.00011, phase_rad=2.0),), 502),
)
SPREAD_MEASUREMENT = tuple(Case(f"none-f{k}", (), 400 + k) for k in range(1, 11)) + (
    Case("poly-m1", (_e(OOR, wheel=1, wavelength_m=round(POLYGON_CIRCUMFERENCE_M / 18, 4), amplitude_m=0.00015,
                        phase_rad=2.6),), 511),
    Case("poly-m2", (_e(OOR, wheel=3, wavelength_m=round(POLYGON_CIRCUMFERENCE_M / 19, 4), amplitude_m=0.00012,
                        phase_rad=5.0),), 512),
    Case("poly-m3", (_e(OOR, wheel=4, wavelength_m=round(POLYGON_CIRCUMFERENCE_M / 20, 4), amplitude_m=0.00011,
                        phase_rad=1.3),), 513),
)
# the rule changed after a seen case (only a periodic kind counts by its frequency band,
# docs/diagnosis.md) and was frozen again with this fresh set, before it was diagnosed
SPREAD_MEASUREMENT_2 = tuple(Case(f"none-g{k}", (), 450 + k) for k in range(1, 6)) + (
    Case("poly-n1", (_e(OOR, wheel=2, wavelength_m=round(POLYGON_CIRCUMFERENCE_M / 19, 4), amplitude_m=0.00013,
                        phase_rad=3.3),), 521),
    Case("poly-n2", (_e(OOR, wheel=1, wavelength_m=round(POLYGON_CIRCUMFERENCE_M / 20, 4), amplitude_m=0.00012,
                        phase_rad=0.7),), 522),
)
# Issue 32, item 2 (2026-12-24): dips between the sensors. The dip screening (every dip of
# 0.3-3 m anywhere in the sensed span, from basis runs) and the refinement from several modes
# (diagnose.distinct_modes) were designed on seen cases (dip-6.47, dip-2.95,
# soft-10-12+dip-4.1 and two design bundles of 2026-12-24); the thresholds recomputed on the 20
# no-effect records with the dip kind refitted; then frozen with this fresh set (sensors at
# x 0.9, 2.7, 6.3 and 11.7 m), before any of it was diagnosed. Magnitudes chosen visible
# (``visibility``: at least 1.7 noise variances in one channel, nominal model).
DIP_MEASUREMENT = tuple(Case(f"none-h{k}", (), 610 + k) for k in range(1, 4)) + (
    Case("dip-m1", (_e("rail_irregularity", center_x_m=1.8, length_m=0.5, depth_m=0.0025),), 601),
    Case("bump-m2", (_e("rail_irregularity", center_x_m=4.5, length_m=0.45, depth_m=-0.003),), 602),
    Case("bump-m3", (_e("rail_irregularity", center_x_m=9.0, length_m=0.6, depth_m=-0.004),), 603),
    Case("dip-m4", (_e("rail_irregularity", center_x_m=3.6, length_m=0.8, depth_m=0.003),), 604),
    Case("dip-m5", (_e("rail_irregularity", center_x_m=7.8, length_m=1.0, depth_m=0.0035),), 605),
    Case("void-s5+bump-m6", (_e("voided_sleepers", sleepers=(5,), gaps_m=(0.0013,)),
                             _e("rail_irregularity", center_x_m=9.3, length_m=0.6, depth_m=-0.004)), 606),
)
# Issue 32, item 6 (2026-12-24): data of a form that differs more, the Timoshenko form
# (synthesize(form="timoshenko"): a Timoshenko rail and a continuous top slab besides the
# independent form's differences). Frozen with the rules of DIP_MEASUREMENT, before any of
# it was diagnosed; the 3D form is not in it (one 3D bundle costs a 3D pass-by and receptances).
TIMOSHENKO_FORM = tuple(Case(f"none-t{k}", (), 700 + k, form="timoshenko") for k in range(1, 4)) + (
    Case("poly-t1", (_e(OOR, wheel=2, wavelength_m=round(POLYGON_CIRCUMFERENCE_M / 19, 4), amplitude_m=0.00013,
                        phase_rad=1.9),), 711, form="timoshenko"),
    Case("bump-t2", (_e("rail_irregularity", center_x_m=4.2, length_m=0.5, depth_m=-0.003),), 712, form="timoshenko"),
    Case("wedge-t3", (_e("stiffness_transition_wedge", factor=2.0, length_m=4.5),), 713, form="timoshenko"),
    Case("soft-t4", (_e("support_stiffness_variation", sleepers=(13, 14, 15), factor=0.5),), 714, form="timoshenko"),
)
# Issue 32, item 6 (2026-12-24): data of the 3D model (synthesize(form="3d"), the coarse 0.6 m
# mesh, its structural parts with incompatible modes, c5f1edb), diagnosed by the 2D model.
# Frozen with the rules of DIP_MEASUREMENT (no diagnosis rule changed since), before any of it
# was diagnosed or any 3D bundle was looked at.
COARSE_3D = {"solid3d": {"mesh_size_m": 0.6}}
THREED_FORM = tuple(Case(f"none-d{k}", (), 800 + k, COARSE_3D, form="3d") for k in range(1, 3)) + (
    Case("poly-d1", (_e(OOR, wheel=2, wavelength_m=round(POLYGON_CIRCUMFERENCE_M / 19, 4), amplitude_m=0.00013,
                        phase_rad=2.4),), 811, COARSE_3D, form="3d"),
    Case("bump-d2", (_e("rail_irregularity", center_x_m=6.9, length_m=0.5, depth_m=-0.003),), 812, COARSE_3D,
         form="3d"),
    Case("soft-d3", (_e("support_stiffness_variation", sleepers=(13, 14, 15), factor=0.5),), 813, COARSE_3D,
         form="3d"),
    Case("void-d4", (_e("voided_sleepers", sleepers=(11,), gaps_m=(0.0015,)),), 814, COARSE_3D, form="3d"),
    Case("wedge-d5", (_e("stiffness_transition_wedge", factor=2.0, length_m=4.5),), 815, COARSE_3D, form="3d"),
)
# Issue 32, item 6 (2026-12-24, later): two effects at once in data of the 3D model, the two kinds
# THREED_FORM found alone (a void at a sensor, a bump between sensors), at other places and
# seeds. Frozen with the rules of DIP_MEASUREMENT before it was diagnosed.
THREED_FORM_TWO = (
    Case("void-d6+bump-d6", (_e("voided_sleepers", sleepers=(5,), gaps_m=(0.0015,)),
                             _e("rail_irregularity", center_x_m=9.0, length_m=0.5, depth_m=-0.003)), 816, COARSE_3D,
         form="3d"),
)
# Issue 32, items 2, 4 and 6 (2026-12-24): voids far from the sensors (1.8 m: farther, none can
# be seen, below), alone and beside another effect, worn rail pads (the plug-in example's kind, outside the shipped catalogue: not
# to be attributed to a catalogue kind), and two effects at once, on data of the Timoshenko
# form. Frozen with the rules of DIP_MEASUREMENT (no diagnosis rule changed since) before any of
# it was diagnosed; the void gaps chosen visible (``visibility``, computed before freezing:
# recorded in docs/diagnosis.md). Sensors at sleepers 2, 5, 11 and 20 (x 0.9-11.7 m).
PLUG_IN_EXAMPLE = str(Path(__file__).resolve().parents[3] / "examples" / "add_your_own_effect.py")
FAR_AND_FOREIGN = tuple(Case(f"none-u{k}", (), 900 + k, form="timoshenko") for k in range(1, 3)) + (
    # 1.8 m from sensors 5 and 11 (a void 2.4 m or more from every sensor leaves under 0.2 noise
    # variances in any channel at any gap, seen before freezing: no rule can find it)
    Case("void-u1", (_e("voided_sleepers", sleepers=(8,), gaps_m=(0.0030,)),), 911, form="timoshenko"),
    # 1.8 m from sensor 11, beside a soft spot at sensor 20
    Case("soft-u2+void-u2", (_e("support_stiffness_variation", sleepers=(19, 20, 21), factor=0.5),
                             _e("voided_sleepers", sleepers=(14,), gaps_m=(0.0030,))), 912, form="timoshenko"),
    Case("pads-u3", (_e("rail_pad_degradation", sleepers=(10, 11, 12, 13), factor=0.2),), 913, form="timoshenko",
         effects_file=PLUG_IN_EXAMPLE),
    Case("pads-u4", (_e("rail_pad_degradation", sleepers=(3, 4, 5), factor=0.25),), 914, form="timoshenko",
         effects_file=PLUG_IN_EXAMPLE),
    Case("void-u5+dip-u5", (_e("voided_sleepers", sleepers=(11,), gaps_m=(0.0015,)),
                            _e("rail_irregularity", center_x_m=4.5, length_m=0.6, depth_m=0.0035)), 915,
         form="timoshenko"),
)
# Issue 32, items 2 and 7 (2026-12-24, later): second effects. Two selection rules were designed
# on seen cases (soft-u2+void-u2, void-u5+dip-u5, void-s5+bump-m6, void-d6+bump-d6): every local
# kind screened again in the later rounds, and the first effect's near tie selected again
# (compare/diagnose.py::forward_selection). Frozen with them, and with the judge asking a dip
# for a dip and a bump for a bump, before any of this set was diagnosed. Timoshenko form but
# the last (3D, 0.6 m). Sensors at sleepers 2, 5, 11 and 20 (x 0.9, 2.7, 6.3, 11.7 m); a
# 3 mm void 1.8 m from a sensor leaves about 0.9 noise variances in its moment channel
# (FAR_AND_FOREIGN); each other effect at least 2 in one channel (``visibility``, computed
# before freezing: the dip of w1 moved from 9.9 m, 0.7 m, 3 mm (0.9) to 9.6 m, 0.5 m, 3.5 mm
# (2.4), the spot of w7 from x 0.5 (1.7) to x 0.4 (2.9)). No null: neither rule acts before a
# first effect is accepted.
SECOND_EFFECTS = (
    # a void at a sensor beside a dip or bump between sensors (the near tie with a one-sleeper spot)
    Case("void-w1+dip-w1", (_e("voided_sleepers", sleepers=(20,), gaps_m=(0.0014,)),
                            _e("rail_irregularity", center_x_m=9.6, length_m=0.5, depth_m=0.0035)), 1001,
         form="timoshenko"),
    Case("void-w2+bump-w2", (_e("voided_sleepers", sleepers=(2,), gaps_m=(0.0015,)),
                             _e("rail_irregularity", center_x_m=4.8, length_m=0.5, depth_m=-0.003)), 1002,
         form="timoshenko"),
    # a soft spot at a sensor beside a void 1.8 m from a sensor
    Case("soft-w3+void-w3", (_e("support_stiffness_variation", sleepers=(10, 11, 12), factor=0.5),
                             _e("voided_sleepers", sleepers=(17,), gaps_m=(0.0030,))), 1003, form="timoshenko"),
    Case("soft-w4+void-w4", (_e("support_stiffness_variation", sleepers=(4, 5, 6), factor=0.5),
                             _e("voided_sleepers", sleepers=(8,), gaps_m=(0.0030,))), 1004, form="timoshenko"),
    # the tie the other way round: a one-sleeper soft spot at a sensor, beside a dip
    Case("spot-w5+dip-w5", (_e("support_stiffness_variation", sleepers=(11,), factor=0.4),
                            _e("rail_irregularity", center_x_m=3.9, length_m=0.6, depth_m=0.003)), 1005,
         form="timoshenko"),
    # single effects, which must not gain a second one
    Case("void-w6", (_e("voided_sleepers", sleepers=(17,), gaps_m=(0.0030,)),), 1006, form="timoshenko"),
    Case("soft-w7", (_e("support_stiffness_variation", sleepers=(7, 8, 9), factor=0.4),), 1007, form="timoshenko"),
    # data of the 3D model: a void at a sensor beside a dip between sensors
    Case("void-d8+dip-d8", (_e("voided_sleepers", sleepers=(11,), gaps_m=(0.0015,)),
                            _e("rail_irregularity", center_x_m=3.9, length_m=0.6, depth_m=0.003)), 1008, COARSE_3D,
         form="3d"),
)
# Issue 32, item 7 (2026-12-24, third session of the day): a kind's refinement chosen by evidence
# (compare/diagnose.py::choose_refinements), designed on the seen soft-w7, soft-w4+void-w4, soft-t4, none-t1.
# Frozen with it before any of this set was diagnosed. Timoshenko form but none-r2 (independent);
# single effects of every situation of items 1-3 (spots between sensors and next to the
# transition, a polygonal wheel, a dip between sensors, a soft wedge), two nulls (choosing the
# best of up to three refinements looks in more places) and one two-effect bundle. Magnitudes
# chosen visible before freezing (``visibility``: at least 2.4 noise variances in one channel, the
# polygon aside, 0.06-0.17 in each; first tries with less were moved: the spot of r3 from 14-16
# x 0.4 (0.9), the hard spot of r4 from 7-8 x 2.5 (1.1), the dip of r7 from 8.7 m, 3 mm (1.6), the
# spot of r9 from 15-17 x 0.45 (0.7)).
REFINEMENT_CHOICE = (
    Case("none-r1", (), 1101, form="timoshenko"),
    Case("none-r2", (), 1102),
    Case("soft-r3", (_e("support_stiffness_variation", sleepers=(13, 14, 15), factor=0.35),), 1103, form="timoshenko"),
    Case("hard-r4", (_e("support_stiffness_variation", sleepers=(6, 7, 8), factor=4.0),), 1104, form="timoshenko"),
    Case("soft-r5", (_e("support_stiffness_variation", sleepers=(2, 3, 4), factor=0.45),), 1105, form="timoshenko"),
    Case("poly-r6", (_e(OOR, wheel=3, wavelength_m=round(POLYGON_CIRCUMFERENCE_M / 18, 4), amplitude_m=0.00013,
                        phase_rad=4.1),), 1106, form="timoshenko"),
    Case("dip-r7", (_e("rail_irregularity", center_x_m=8.4, length_m=0.7, depth_m=0.0035),), 1107, form="timoshenko"),
    Case("wedge-r8", (_e("stiffness_transition_wedge", factor=0.5, length_m=3.0),), 1108, form="timoshenko"),
    Case("soft-r9+void-r9", (_e("support_stiffness_variation", sleepers=(16, 17, 18), factor=0.4),
                             _e("voided_sleepers", sleepers=(5,), gaps_m=(0.0015,))), 1109, form="timoshenko"),
)


def with_hammer_test(case: Case, sleeper: int) -> Case:
    """The case's bundle with a hammer test over ``sleeper`` measured later (Case.hammer_tests):
    the other channels value for value those of the case."""
    return dataclasses.replace(case, name=f"{case.name}+h{sleeper}", hammer_tests=(*case.hammer_tests, sleeper))


def _case(cases: tuple[Case, ...], name: str) -> Case:
    return next(c for c in cases if c.name == name)


# Issue 32, items 2 and 7 (2026-12-24, later still): the measurement that decides. In four
# measured two-effect bundles a void under a sensor sleeper came out as a one-sleeper soft spot
# there, and compare/decide.py (committed d2c619e, applied to the records at 3682f6e) called each
# pair undecided (separation 0.31-0.79) and named a hammer test over that sleeper as what would
# decide (20-73 evidence units). These are the same bundles, value for value, with that hammer
# test added (synthesize(added=...)), and soft-r3, where the same tie came out right (0.17), and
# a fresh no-effect bundle with a hammer test over sensor sleeper 11. Frozen before any of
# them was diagnosed; no rule changed.
DECIDING_MEASUREMENT = (
    with_hammer_test(_case(DIP_MEASUREMENT, "void-s5+bump-m6"), 5),
    with_hammer_test(_case(FAR_AND_FOREIGN, "void-u5+dip-u5"), 11),
    with_hammer_test(_case(SECOND_EFFECTS, "void-w1+dip-w1"), 20),
    with_hammer_test(_case(REFINEMENT_CHOICE, "soft-r9+void-r9"), 5),
    with_hammer_test(_case(REFINEMENT_CHOICE, "soft-r3"), 13),
    with_hammer_test(Case("none-x1", (), 1201, form="timoshenko"), 11),
)
# Issue 32, items 6 and 7 (2026-12-25): data of the 3D model again, fresh seeds, diagnosed with
# today's rules (nothing changed in them since REFINEMENT_CHOICE and DECIDING_MEASUREMENT but
# the at-bounds warning, which selects nothing). Frozen before any of it was diagnosed. A
# protocol that calibrates first (``tz3d calibrate``, all parameters or the slab's alone) was
# tried on the seen none-d2 before and dropped: it raised that null's false positive
# (docs/diagnosis.md, "Calibrating first on data of the 3D model"), so this set runs without it.
# Sensors at sleepers 2, 5, 11, 20.
THREED_FORM_3 = (
    Case("none-c1", (), 1301, COARSE_3D, form="3d"),
    Case("soft-c3", (_e("support_stiffness_variation", sleepers=(9, 10, 11), factor=0.5),), 1303, COARSE_3D,
         form="3d"),
    Case("wedge-c4", (_e("stiffness_transition_wedge", factor=2.5, length_m=3.6),), 1304, COARSE_3D, form="3d"),
    Case("void-c5", (_e("voided_sleepers", sleepers=(20,), gaps_m=(0.0015,)),), 1305, COARSE_3D, form="3d"),
)
# Issue 32, items 2 and 7 (2026-12-25): the measurement that decides, on data of the 3D model.
# THREED_FORM_3's void-c5 came out as a spot over 19-20, undecided against the void at 20
# (separation 0.57), and decide.py named a hammer test over sleeper 20 (forecast 8.9). The same
# bundle, value for value, with that hammer test; frozen before it was diagnosed, no rule changed.
DECIDING_3D = (with_hammer_test(_case(THREED_FORM_3, "void-c5"), 20),)
# Issue 32, items 6 and 7 (2026-12-25): data of the 3D model, diagnosed with the 2D slab derived
# from the 3D model (examples/sites/slab_from_3d.toml, scripts/slab_foundation_from_3d.py at the
# 3D model's default 0.3 m mesh; the bundles are made at 0.6 m). The form difference behind
# THREED_FORM_3's fits next to the transition is the 2D slab's Winkler bed (docs/model3d.md,
# "Next to the transition"); this set measures the diagnosis with it removed. Fresh seeds,
# chosen and frozen before any was diagnosed; the diagnosis's rules as in THREED_FORM_3.
SLAB_FROM_3D = "examples/sites/slab_from_3d.toml"
THREED_FORM_4 = tuple(dataclasses.replace(c, fit_config=SLAB_FROM_3D) for c in (
    Case("none-e1", (), 1401, COARSE_3D, form="3d"),
    Case("none-e2", (), 1402, COARSE_3D, form="3d"),
    Case("soft-e3", (_e("support_stiffness_variation", sleepers=(2, 3, 4), factor=0.5),), 1403, COARSE_3D, form="3d"),
    Case("hard-e4", (_e("support_stiffness_variation", sleepers=(4, 5, 6), factor=2.5),), 1404, COARSE_3D, form="3d"),
    Case("void-e5", (_e("voided_sleepers", sleepers=(11,), gaps_m=(0.0015,)),), 1405, COARSE_3D, form="3d"),
    Case("wedge-e6", (_e("stiffness_transition_wedge", factor=2.5, length_m=3.6),), 1406, COARSE_3D, form="3d"),
))
# ... and its control: the same bundles, value for value, diagnosed with the default site (the
# source's Winkler slab), as THREED_FORM_3 was. Defined after THREED_FORM_4 was frozen and before
# either was diagnosed; no rule changed.
THREED_FORM_4_SOURCE_SLAB = tuple(dataclasses.replace(c, fit_config="") for c in THREED_FORM_4)
# THREED_FORM_4's void-e5 came out as a spot over 11-12, undecided against the void at 11
# (separation 0.51), and decide.py named a hammer test over sleeper 11 (forecast 9.3). The same
# bundle, value for value, with that hammer test; frozen before it was diagnosed, no rule changed.
DECIDING_3D_2 = (with_hammer_test(_case(THREED_FORM_4, "void-e5"), 11),)
THRESHOLD_FLOOR = 1.0  # the threshold never goes below the hint level
THRESHOLD_STEP = 0.25  # ... and is the calibration nulls' largest statistic rounded up to this


def first_round(record: dict):
    """The baseline and the first-round fits of a record's diagnosis, re-judged by today's rule
    (diagnose.judge: evidence, channel shares, significance), best first."""
    d = record["diagnosis"]
    base = restored_fit(d["baseline"])
    fits = [restored_fit(x) for x in d["fits"] if not x.get("given")]
    return base, judge_round(base, fits, d["n_channels"])


def restored_fit(x: dict):
    """A diagnose.Fit from its record (asdict), fields unknown to today's Fit left out."""
    f = Fit(**{k: v for k, v in x.items() if k in Fit.__dataclass_fields__})
    f.best_share = tuple(f.best_share) if f.best_share else ("", 0.0)
    f.refinements = [restored_fit(g) for g in f.refinements]
    return f


def null_statistic(record: dict) -> float:
    """What decides a false positive on a no-effect bundle: the top-ranked first-round fit's
    evidence when it removes MIN_CHANNEL_SHARE of some channel's excess (else it can never be
    selected, whatever the threshold: -inf)."""
    _, ranked = first_round(record)
    top = ranked[0] if ranked else None
    if top is None or not np.isfinite(top.J) or top.best_share[1] < MIN_CHANNEL_SHARE:
        return -np.inf
    return float(top.evidence)


def threshold_from_nulls(records: list[dict]) -> float:
    """The significance threshold from no-effect bundles (rule fixed before they were run): their
    largest null statistic rounded up to THRESHOLD_STEP, at least THRESHOLD_FLOOR. With n
    calibration bundles the chance that a new no-effect bundle exceeds the largest of them is
    1/(n + 1) (9 % for 10); the rounding adds a margin."""
    stats = [null_statistic(r) for r in records]
    top = max([s for s in stats if np.isfinite(s)], default=-np.inf)
    return max(THRESHOLD_FLOOR, math.ceil(top / THRESHOLD_STEP) * THRESHOLD_STEP) if np.isfinite(top) \
        else THRESHOLD_FLOOR


def spread_thresholds_from_nulls(records: list[dict]) -> dict[str, float]:
    """diagnose.SPREAD_EVIDENCE from no-effect records: per kind fitted on at least
    SPREAD_MIN_NULLS of them, SPREAD_MARGIN times its largest first-round evidence, rounded up
    to SPREAD_STEP, at least MIN_EVIDENCE. Each kind's own largest, not the top-ranked fit's: a
    kind that can bend to the model-form error everywhere (pads under every sleeper) reaches
    far more than one that must match a phase over the whole record (a wheel defect)."""
    by_kind: dict[str, list[float]] = {}
    for rec in records:
        for f in first_round(rec)[1]:
            if np.isfinite(f.J):
                by_kind.setdefault(f.kind, []).append(float(f.evidence))
    return {k: max(MIN_EVIDENCE, math.ceil(SPREAD_MARGIN * max(v) / SPREAD_STEP) * SPREAD_STEP)
            for k, v in sorted(by_kind.items()) if len(v) >= SPREAD_MIN_NULLS}


def magnitude(kind: str, p: dict) -> float:
    """The one number a user quotes for an effect (its registry entry's magnitude_key)."""
    return get(kind).magnitude(p)


def located(kind: str, fitted: dict, truth: dict) -> bool:
    """At the right place, as the kind's registry entry says (sleepers within one of the
    truth's centre, the right wheel, a dip within one bay)."""
    return get(kind).near(fitted, truth, default_site().layout.sleeper_spacing_m)


def visibility(case: Case) -> dict[str, float]:
    """Energy of the hidden effects' signature in each time-history channel, in units of the
    variance of 3 % noise: mean((y_with - y_without)^2) / (0.03 range)^2, nominal model, 2 ms."""
    site = default_site().replace(**case.site_changes) if case.site_changes else default_site()
    ds0 = simulate_passby(site, dt=2e-3)
    ds1 = simulate_passby(site.with_effects(*[Effect(k, p) for k, p in case.effects]), dt=2e-3)
    out = {}
    for c in default_channels():
        if not channel_kind(c.kind).time_aligned:
            continue
        ch = Channel(c.id, c.kind, "", np.zeros(1), np.zeros(1), quantity=c.quantity, location=c.location)
        y0, y1 = model_time_history(ds0, ch, None), model_time_history(ds1, ch, None)
        out[c.id] = float(np.mean((y1 - y0) ** 2) / (0.03 * np.ptp(y0)) ** 2)
    return out


def shipped_kinds() -> tuple[str, ...]:
    """The catalogue as shipped: the kinds tz3d screens by default (a user's loaded file aside)."""
    return tuple(k for k, kind in registered_kinds().items() if kind.source == "tz3d" and kind.screened_by_default)


def case_bundle(case: Case, folder: Path) -> tuple:
    """The case's site and its bundle (made by the case's generating form, once: kept in
    ``folder/bundles``)."""
    if case.effects_file:
        use_effects_files([case.effects_file])
    site = default_site().replace(**case.site_changes) if case.site_changes else default_site()
    path = Path(folder) / "bundles" / case.name
    if not (path / "bundle.toml").exists():
        channels = [c for c in default_channels() if channel_kind(c.kind).fitted]
        path = synthesize(site, [Effect(k, p) for k, p in case.effects], path, seed=case.seed, channels=channels,
                          form=case.form, noise=0.03, added=[hammer_test(s) for s in case.hammer_tests])
    return site, path


def fit_site(case: Case, site):
    """The site the case's diagnosis fits with: the generating ``site`` with the values of the
    case's ``fit_config`` file (a partial site file: only the keys it sets) over it."""
    if not case.fit_config:
        return site
    import tomllib

    path = ACCEPTANCE_RECORDS.parents[1] / case.fit_config
    load_site(path)  # the file's own check: a bad key or value is named with the file
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    return site.replace(**{k: v for k, v in data.items() if isinstance(v, dict)})


def run_case(case: Case, folder: Path) -> dict:
    """Make the case's bundle, diagnose it, apply the selection and score before and after."""
    site, path = case_bundle(case, folder)
    site = fit_site(case, site)
    t0 = time.perf_counter()
    diag = diagnose(site, path, kinds=shipped_kinds())
    return case_record(case, site, path, diag, time.perf_counter() - t0)


def rejudge_case(case: Case, record: dict, folder: Path) -> dict:
    """A record's diagnosis judged again by today's rule: its first-round fits (they minimise the
    misfit and do not depend on the judgement) are evaluated once each for what the rule needs
    (their time windows' misfits), and the forward selection runs again from them with today's
    code. When the first round selects something the baseline is refitted (deterministic; its
    Jacobian seeds the later rounds). The record's ``wall_time_s`` becomes that of the first
    round as recorded plus today's judgement."""
    site0, path = case_bundle(case, folder)
    site0 = fit_site(case, site0)
    t0 = time.perf_counter()
    bundle = read_bundle(path)
    site = site_for_bundle(site0, bundle)
    obj = Objective(bundle, DIAGNOSIS_FIDELITY)
    d = record["diagnosis"]
    base, fits = restored_cells(record, site, obj)
    first_round = d["wall_time_s"] - sum(x.get("wall_time_s", 0.0) for x in d.get("later_rounds", []))
    ranked = judge_round(base, fits, obj.n_channels)
    if ranked and ranked[0].significant:  # later rounds start from the baseline fit's Jacobian
        with dask_client(None) as client:
            _nuis, base, jac = fit_baseline(site, obj, client)
            base.error = float(np.sqrt(base.J_data / obj.n_channels))
            diag = forward_selection(site, bundle, obj, base, fits, jac, DIAGNOSIS_FIDELITY, client)
    else:
        diag = forward_selection(site, bundle, obj, base, fits, None, DIAGNOSIS_FIDELITY)
    what_remains(site, bundle, diag)
    diag.wall_time_s = first_round + time.perf_counter() - t0
    rec = case_record(case, site0, path, diag, diag.wall_time_s)
    rec["rejudged_from"] = {"wall_time_s": record["wall_time_s"], "selected": record["selected"]}
    return rec


def restored_cells(record: dict, site, obj: Objective, every: bool = False) -> tuple:
    """A record's baseline and first-round fits with the cell misfits today's evidence needs
    (its time windows and frequency bands), from one run of each at its recorded values: the
    fits minimise the misfit and do not depend on the judgement. Only the fits recorded
    without cells, or (``every``) all of them. Raises ValueError when a recomputed channel
    misfit differs from the record's (the bundle is not the one diagnosed)."""
    d = record["diagnosis"]

    def restored(x: dict):
        f = restored_fit(x)
        if np.isfinite(f.J) and (every or not f.per_cell):
            model = with_factors(site, f.nuisance)
            if f.kind != "baseline":
                model = model.with_effects(Effect(f.kind, _typed(f.kind, f.parameters)))
            r = obj.residual(model)
            f.per_cell = obj.cells(r)
            j = {c.id: float(np.sum(r[obj.rows([c.id])] ** 2)) for c in obj.channels}
            worst = max(abs(j[c] - f.per_channel[c]) / max(1.0, f.per_channel[c]) for c in f.per_channel)
            if worst > 1e-3:
                raise ValueError(f"{record['case']}: the {f.kind} fit's misfit is not the recorded one (relative "
                                 f"difference {worst:.2g}); the bundle differs from the one diagnosed")
        return f

    return restored(d["baseline"]), [restored(x) for x in d["fits"] if not x.get("given")]


def undecided_of_record(case: Case, record: dict, folder: Path) -> list[dict]:
    """What decide.py says of a recorded diagnosis, from its fits as recorded (nothing refitted,
    the judgement of its day kept): each selected effect against its alternatives, on the
    case's bundle (made again in ``folder`` if absent). Raises ValueError when the record's
    selection cannot be read back from its fits."""
    site0, path = case_bundle(case, folder)
    site0 = fit_site(case, site0)
    bundle = read_bundle(path)
    site = site_for_bundle(site0, bundle)
    d = record["diagnosis"]
    diag = Diagnosis(restored_fit(d["baseline"]), [restored_fit(x) for x in d["fits"]], d["n_channels"],
                     d["wall_time_s"], DIAGNOSIS_FIDELITY)
    diag.later_rounds = [restored_fit(x) for x in d.get("later_rounds", [])]
    if [f.kind for f in diag.selected] != [s["kind"] for s in record["selected"]]:
        raise ValueError(f"{record['case']}: the selection {[s['kind'] for s in record['selected']]} is not read "
                         f"back from the recorded fits ({[f.kind for f in diag.selected]})")
    what_would_decide(site, bundle, diag)
    return diag.undecided


def case_record(case: Case, site, path, diag, wall: float) -> dict:
    """The JSON-able record of a diagnosed case: truth, selection, scores before and after."""
    bundle = read_bundle(path)
    fid = Fidelity(settlement=False)
    before = full_comparison(site, bundle, fid).total
    after = full_comparison(apply_diagnosis(site, diag, bundle), bundle, fid).total
    found = []
    for f in diag.selected:
        found.append({"kind": f.kind, "parameters": f.parameters, "intervals": f.intervals, "pinned": f.pinned,
                      "evidence": f.evidence, "error": f.error, "given": f.given})
    truths = [{"kind": k, "parameters": {key: list(v) if isinstance(v, tuple) else v for key, v in p.items()}}
              for k, p in case.effects]
    return {"case": case.name, "truth": truths, "selected": found,
            "ranking": [(f.kind, round(f.evidence, 2), f.significant, f.location) for f in diag.fits],
            "baseline_error": diag.baseline.error, "error_before": before, "error_after": after,
            "unexplained": [u["text"] for u in diag.unexplained], "wall_time_s": wall,
            "visibility": visibility(case) if case.effects else {},
            "diagnosis": diag.to_json()}  # every fit's per-channel misfit: a rule can be re-judged offline


def judge_case(record: dict) -> dict:
    """Per truth: found (selected, first for a single effect), located, magnitude within the
    fitted interval; for a null case whether anything was selected (a false positive)."""
    sel = record["selected"]
    shipped = shipped_kinds()
    foreign = bool(record["truth"]) and all(t["kind"] not in shipped for t in record["truth"])
    # an effect outside the catalogue: anything selected is a misattribution
    out = {"false_positive": bool(sel) and not record["truth"], "misattributed": foreign and bool(sel),
           "out_of_catalogue": foreign, "truths": []}
    for t in record["truth"]:
        kind, p = t["kind"], t["parameters"]
        same = [s for s in sel if s["kind"] == kind and located(kind, s["parameters"], p)]
        if len(record["truth"]) == 1:
            same = [s for s in sel[:1] if s["kind"] == kind]
        hit = same[0] if same else None
        entry = {"kind": kind, "found": hit is not None, "located": bool(hit) and located(kind, hit["parameters"], p)}
        if hit:
            key = get(kind).magnitude_key
            entry["magnitude"] = magnitude(kind, hit["parameters"])
            entry["truth"] = magnitude(kind, p)
            iv = hit["intervals"].get(key)
            entry["interval"] = iv
            entry["in_interval"] = bool(iv) and iv[0] <= entry["truth"] <= iv[1]
        out["truths"].append(entry)
    return out


def run_suite(folder: Path, cases=CASES, log=print, rejudge_from: Path | None = None) -> list[dict]:
    """Every case (records cached as ``folder/records/<case>.json``: an interrupted suite
    resumes). With ``rejudge_from`` (a folder of earlier records), a case recorded there is
    judged again (rejudge_case) rather than diagnosed from scratch."""
    folder = Path(folder)
    (folder / "records").mkdir(parents=True, exist_ok=True)
    out = []
    for case in cases:
        rec_path = folder / "records" / f"{case.name}.json"
        if rec_path.exists():
            out.append(json.loads(rec_path.read_text()))
            continue
        old = Path(rejudge_from) / f"{case.name}.json" if rejudge_from else None
        rec = rejudge_case(case, json.loads(old.read_text()), folder) if old and old.exists() else run_case(case, folder)
        atomic_write_json(rec_path, rec)
        log(f"{case.name}: selected {[s['kind'] for s in rec['selected']]}, "
            f"{rec['error_before']:.2f} -> {rec['error_after']:.2f}, {rec['wall_time_s']:.0f} s")
        out.append(rec)
    return out


def table(records: list[dict]) -> str:
    """The acceptance table (Markdown) of docs/diagnosis.md."""
    rows = ["| case | hidden | found | location | magnitude (95 % interval) [truth] | error before -> after | time |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for rec in records:
        j = judge_case(rec)
        if not rec["truth"]:
            found = ", ".join(s["kind"] for s in rec["selected"]) or "nothing (correct)"
            rows.append(f"| {rec['case']} | none | {found} | - | - | {rec['error_before']:.2f} -> "
                        f"{rec['error_after']:.2f} | {rec['wall_time_s']:.0f} s |")
            continue
        for t, e in zip(rec["truth"], j["truths"], strict=True):
            mag = "-"
            if e["found"]:
                iv = e.get("interval")
                ivs = f" ({iv[0]:.3g}-{iv[1]:.3g})" if iv else ""
                mag = f"{e['magnitude']:.3g}{ivs} [{e['truth']:.3g}]"
            hit = [s for s in rec["selected"] if s["kind"] == t["kind"] and located(t["kind"], s["parameters"],
                                                                                   t["parameters"])]
            loc = _location(hit[0]["parameters"], t["kind"]) if hit else "-"
            verdict = "yes" if e["found"] else "no"
            if j["out_of_catalogue"]:  # outside the catalogue: found means attributed to nothing
                picked = ", ".join(s["kind"] for s in rec["selected"])
                verdict = f"**misattributed** to {picked}" if picked else "attributed to no kind (correct)"
            top = rec["ranking"][0] if rec["ranking"] else None
            if not e["found"] and top and top[0] == t["kind"] and not top[2] and len(rec["truth"]) == 1:
                verdict = f"no: ranked first, evidence {top[1]:.2f} ({top[3]})"
            rows.append(f"| {rec['case']} | {t['kind']} | {verdict} | {loc} | {mag} | "
                        f"{rec['error_before']:.2f} -> {rec['error_after']:.2f} | {rec['wall_time_s']:.0f} s |")
    return "\n".join(rows)


def _location(p: dict, kind: str) -> str:
    return get(kind).location(p)



@dataclass(frozen=True)
class MeasuredSet:
    """A set frozen with its rules before it was diagnosed, and diagnosed once (issue 32, item 7)."""

    name: str
    cases: tuple[Case, ...]
    records: str  # its records' folder under docs/acceptance
    frozen: str  # the commit that froze the rules and the set
    alone: bool  # diagnosed alone on the machine (else the times shared the two cores)


MEASURED = (
    MeasuredSet("SPREAD_MEASUREMENT", SPREAD_MEASUREMENT, "2026-12-23-spread", "beb4d33", False),
    MeasuredSet("SPREAD_MEASUREMENT_2", SPREAD_MEASUREMENT_2, "2026-12-23-spread-2", "d69f9d8", False),
    MeasuredSet("DIP_MEASUREMENT", DIP_MEASUREMENT, "2026-12-24-dip-measurement", "d607536", False),
    MeasuredSet("TIMOSHENKO_FORM", TIMOSHENKO_FORM, "2026-12-24-timoshenko", "48e2d81", True),
    MeasuredSet("THREED_FORM", THREED_FORM, "2026-12-24-3d-form", "1775a2b", False),
    MeasuredSet("THREED_FORM_TWO", THREED_FORM_TWO, "2026-12-24-3d-form-two", "cd2f15a", True),
    MeasuredSet("FAR_AND_FOREIGN", FAR_AND_FOREIGN, "2026-12-24-far-and-foreign", "e56af54", True),
    MeasuredSet("SECOND_EFFECTS", SECOND_EFFECTS, "2026-12-24-second", "2de80de", True),
    MeasuredSet("REFINEMENT_CHOICE", REFINEMENT_CHOICE, "2026-12-24-refinement", "59643e9", True),
    MeasuredSet("DECIDING_MEASUREMENT", DECIDING_MEASUREMENT, "2026-12-24-deciding", "c0e9987", True),
    MeasuredSet("THREED_FORM_3", THREED_FORM_3, "2026-12-25-3d-form-3", "55db52a", True),
    MeasuredSet("DECIDING_3D", DECIDING_3D, "2026-12-25-deciding-3d", "e118f89", True),
    MeasuredSet("THREED_FORM_4", THREED_FORM_4, "2026-12-25-3d-form-4", "5b9552b", True),
    MeasuredSet("THREED_FORM_4_SOURCE_SLAB", THREED_FORM_4_SOURCE_SLAB, "2026-12-25-3d-form-4-source-slab", "7c91776",
                True),
    MeasuredSet("DECIDING_3D_2", DECIDING_3D_2, "2026-12-25-deciding-3d-2", "9761101", True),
)
ACCEPTANCE_RECORDS = Path(__file__).resolve().parents[3] / "docs" / "acceptance"


CASE_CLASSES = {"single": "single effects found (first, significant) and located",
                "two": "two-effect bundles, both found and located",
                "null": "no-effect bundles without a false positive",
                "foreign": "out-of-catalogue effects attributed to no kind"}


def case_class(case: Case) -> str:
    """A key of CASE_CLASSES: foreign is an effect outside the shipped catalogue (judge_case's rule)."""
    if not case.effects:
        return "null"
    if all(k not in shipped_kinds() for k, _ in case.effects):
        return "foreign"
    return "single" if len(case.effects) == 1 else "two"


def case_passed(record: dict) -> bool:
    """Today's judge on a record: a null or a foreign effect with nothing selected, every truth
    found and located otherwise (a dip as a dip, a bump as a bump)."""
    j = judge_case(record)
    if not record["truth"] or j["out_of_catalogue"]:
        return not record["selected"]
    return all(t["found"] and t["located"] for t in j["truths"])


def measured_summary(sets: tuple[MeasuredSet, ...] = MEASURED, root: Path = ACCEPTANCE_RECORDS) -> dict:
    """Item 7's counts over every measured set whose records are present, per class and form
    (2d: the independent and Timoshenko forms; 3d; "+ hammer test" where the bundle holds one
    the default sensors lack, Case.hammer_tests; "fitted with" the site file the diagnosis fitted
    with, Case.fit_config), with the wall times; each set judged by today's judge."""
    out: dict = {"sets": [], "classes": {}}
    for ms in sets:
        folder = Path(root) / ms.records
        recs = {c.name: folder / f"{c.name}.json" for c in ms.cases}
        if not all(p.exists() for p in recs.values()):
            continue
        out["sets"].append(ms.name)
        for case in ms.cases:
            rec = json.loads(recs[case.name].read_text())
            form = ("3d" if case.form == "3d" else "2d") + (" + hammer test" if case.hammer_tests else "") + \
                (f", fitted with {Path(case.fit_config).stem}" if case.fit_config else "")
            entry = out["classes"].setdefault(case_class(case), {}).setdefault(form, {"n": 0, "passed": 0,
                                                                                       "times_s": [], "failed": []})
            entry["n"] += 1
            ok = case_passed(rec)
            entry["passed"] += ok
            entry["times_s"].append(float(rec["wall_time_s"]))
            if not ok:
                entry["failed"].append(f"{ms.name}:{case.name}")
    return out


def summary_table(summary: dict) -> str:
    """measured_summary as the Markdown table of docs/diagnosis.md."""
    rows = ["| class | form | passed | time (median, max) | missed |", "| --- | --- | --- | --- | --- |"]
    for cls, label in CASE_CLASSES.items():
        for form, e in sorted(summary["classes"].get(cls, {}).items()):
            t = np.asarray(e["times_s"])
            rows.append(f"| {label} | {form} | {e['passed']} of {e['n']} | {np.median(t):.0f} s, {t.max():.0f} s | "
                        f"{', '.join(e['failed']) or '-'} |")
    return "\n".join(rows)
