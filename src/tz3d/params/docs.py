"""Reference pages generated from the parameter and effect metadata (docs/site.md, docs/effects.md)."""

from __future__ import annotations

from tz3d.params.contract import LEVELS, PROPERTIES, kinds
from tz3d.params.fields import section_docs
from tz3d.params.site import SECTIONS


def _fmt(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"  # as TOML writes it
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, tuple):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def site_reference_markdown() -> str:
    lines = ["# Site file reference", "",
             "A site is one TOML file (`tz3d run --config site.toml`); every table and key below is",
             "optional and defaults to the source's calibrated data. SI units. `tz3d site --write FILE`",
             "writes the default site. Generated from the code (`python scripts/gen_docs.py`).", ""]
    for name, cls in SECTIONS.items():
        lines += [f"## [{name}]", "", " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split()), "",
                  "| key | default | unit | allowed | meaning |", "| --- | --- | --- | --- | --- |"]
        for key, default, unit, rng, doc in section_docs(cls):
            lines.append(f"| `{key}` | {_fmt(default)} | {unit} | {rng} | {doc} |")
        lines.append("")
    lines += ["## [[effects]]", "", "Zero or more effect tables; see [effects.md](effects.md).", ""]
    return "\n".join(lines)


ADDING_AN_EFFECT = """## Adding an effect

A kind is one `EffectKind` (`tz3d.params.contract`, re-exported by `tz3d.effects`) passed to
`register`. The assemblers, the diagnosis, the reports and this page read the registry and
hold no per-kind code, so a kind of your own works like a built-in one:

- **in a file of your own**: `tz3d diagnose --effects my_kinds.py ...` (the option is on every
  command that reads a site or diagnoses, and may be repeated), or
  `TZ3D_EFFECTS=my_kinds.py[:other.py]` in the environment (the diagnosis's worker processes
  read it); a file that fails to load, or registers nothing, is an error naming the file;
- **in an installed package**: an entry point in the group `tz3d.effects` naming a module (or a
  callable) that registers its kinds;
- **in tz3d itself**: a module in `src/tz3d/effects/kinds/` (add its name to `ORDER` there for
  its place in this page and run `python scripts/gen_docs.py`).

`examples/add_your_own_effect.py` is such a file (worn rail pads, `rail_pad_degradation`, in
about 40 lines) and a script that runs the whole loop with it on a bundle of the independent
form (pads 80 % softer at sleepers 10-13; sleeper displacement and rail moment at sleepers 2, 5,
11 and 20, rail displacement at 5 and 11). Measured on 2026-12-20 with the test suite's
settings (a 4 ms step, the shipped kinds `voided_sleepers` and `under_sleeper_pads`, 131-148 s alone):

- the catalogue as shipped: nothing significant. The "unexplained" report names three levels:
  the slab's layers (the slab receptances, misfit 299 noise variances: the independent form's
  slab), between rail and sleeper (the rail moment at sleeper 11 and the ballasted
  receptances, 31), and the measurement (the rail and sleeper displacement at sleeper 11 and
  the moment at 20, 30: their residual is mostly a scale, which the frozen rule reads as a
  sensor gain). For each level it lists the kinds acting there (`rail_pad_degradation (not
  screened)`) and the properties a new kind could change (`2d sleeper.k_rp`, `3d rail_pads.k`, ...).
- with the kind: `rail_pad_degradation` at sleepers 10-13, factor 0.21, significant; the error
  falls from 5.14 (nuisance fitted) to 4.91 times the noise, where the model holding the true
  pads, its nuisance fitted alike, reaches 4.92.

Copy it.

A kind gives:

- `name`, `keys` (a `KeySpec` per key: unit, bounds, type, meaning) and an optional
  `validate` for checks across keys;
- the catalogue text: `meaning`, and its signature in `receptance`, `time_history` and
  `settlement` data; `describe` (the fitted parameters in words), `magnitude_key`,
  `location`; `level`, where in the structure it acts (one of the levels below);
- how it changes the models: `track_2d(parameters, Track2D)` and `solid_3d(parameters, Solid3D)`
  change the property tables below in place, `irregularity(parameters)` the wheel-rail path
  that both models share; `in_3d` says how the 3D model represents it (`refused_in_3d` for a
  2D-model device, with the reason);
- how the diagnosis looks for it: `propose(site, bundle)` (proposals screened one by one,
  linear in a magnitude where possible; `tz3d.effects.proposals` has the helpers) or
  `scan(ctx)` (its own screening from response columns: `ctx.columns` fits a few columns,
  `ctx.combinations(basis)` thousands of combinations of one basis, as the rail dip does),
  `channels` (a kind a hammer test cannot see is screened on time histories only), `refine_n`,
  `distinct(a, b)` (two screened parameter sets are different modes: the refinement then starts
  from up to `refine_n` modes, not the best's neighbours), `repeatable` (may occur twice),
  `moved(parameters, step, spacing)` (the parameters moved `step` places along the track, or
  None off the track: `diagnose --model 3d` screens a candidate's place with the 3D model
  through it; `sleepers_moved` in `tz3d.params.contract` moves a kind placed by `sleepers`, a
  sleeper per place; a kind without it keeps its 2D place in 3D),
  `cost_rank` (Dask scheduling), `screened_by_default`, and `near` (at the truth's place, for
  the acceptance tables).

`tests/test_effect_registry.py` runs every registered kind through both models: applied at
its bounds' midpoint, the response must change where the kind says it acts and nowhere it
says it does not. `stiffness_transition_wedge` was added this way (one file).

### What a kind may change

Every per-element property of both models, one table per kind of element
(`Track2D`: `sleeper`, `bay`, `railseat`, `block`, `base`, `bed`; `Solid3D`: `elements`,
`contact`, `rail_pads`). Each table is a mapping of arrays, one entry per element, with the
elements' positions `x` (m from the transition; negative on the slab) where they have one; the
3D tables come with each hexahedron's centre and material, the support elements, the contact
nodes' areas and sleepers and the rail seats' sleepers. Reading or writing a property a table
does not have is a KeyError naming it and the table's properties.

"""


def property_reference_markdown() -> str:
    """The documented property table, and the structural levels the "unexplained" report names."""
    lines = ["| model | table | property | unit | one entry per | level | meaning |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {p.model} | `{p.table}` | `{p.name}` | {p.unit} | {p.per} | {p.level} | {p.doc} |"
              for p in PROPERTIES]
    lines += ["", "The levels (`level` of a kind and of a property), top to bottom:", ""]
    lines += [f"- `{name}`: {text}" for name, text in LEVELS.items()]
    return "\n".join(lines) + "\n"


def effects_reference_markdown() -> str:
    lines = ["# Physical effects (`tz-effects/1`)", "",
             "An effect is a piece of physics a baseline model may lack. In a site file it is one",
             "`[[effects]]` table with a `kind` and its keys (SI units); the diagnosis names effects",
             "and reports fitted parameters with the same keys. Generated from the code.", ""]
    for kind in (k for k in kinds().values() if k.source == "tz3d"):  # the catalogue as shipped
        lines += [f"## `{kind.name}`", "", kind.meaning[0].upper() + kind.meaning[1:] + ".", "",
                  "| key | unit | bounds | meaning |", "| --- | --- | --- | --- |"]
        for key, ks in kind.keys.items():
            lines.append(f"| `{key}` | {ks.unit} | [{ks.low:g}, {ks.high:g}] | {ks.doc} |")
        three_d = ("refused: " if kind.refused_in_3d else "") + kind.in_3d
        lines += ["", f"- receptance: {kind.receptance}", f"- time histories: {kind.time_history}",
                  f"- settlement: {kind.settlement}", f"- 3D model: {three_d}",
                  f"- diagnosis: {'screened by default' if kind.screened_by_default else 'screened when asked (--kinds)'}"
                  f"{', time histories only' if kind.time_only else ''}{', may occur more than once' if kind.repeatable else ''}",
                  ""]
    return "\n".join(lines) + "\n" + ADDING_AN_EFFECT + property_reference_markdown()
