"""Reference pages generated from the parameter and effect metadata (docs/site.md, docs/effects.md)."""

from __future__ import annotations

from tz3d.params.contract import kinds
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
        lines += [f"## [{name}]", "", (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else "", "",
                  "| key | default | unit | allowed | meaning |", "| --- | --- | --- | --- | --- |"]
        for key, default, unit, rng, doc in section_docs(cls):
            lines.append(f"| `{key}` | {_fmt(default)} | {unit} | {rng} | {doc} |")
        lines.append("")
    lines += ["## [[effects]]", "", "Zero or more effect tables; see [effects.md](effects.md).", ""]
    return "\n".join(lines)


ADDING_AN_EFFECT = """## Adding an effect

A kind is one module in `src/tz3d/effects/kinds/` that registers one `EffectKind`
(`tz3d.params.contract`); the assemblers, the diagnosis, the reports and this page read
the registry and hold no per-kind code. The module gives:

- `name`, `keys` (a `KeySpec` per key: unit, bounds, type, meaning) and an optional
  `validate` for checks across keys;
- the catalogue text: `meaning`, and its signature in `receptance`, `time_history` and
  `settlement` data; `describe` (the fitted parameters in words), `magnitude_key`,
  `location`;
- how it changes the models: `support_2d` (the 2D model's per-sleeper ballast, subgrade,
  shear and pad properties, `Support2D`), `solid_elements` (the 3D elements' modulus
  factors, `SolidElements`), `solid_contact` (the 3D sleeper-ballast contact elements'
  stiffness, damping and gap, `SolidContact`), `irregularity` (the wheel-rail path, shared by
  both models); `in_3d` says how the 3D model represents it (`refused_in_3d` for a
  2D-model device, with the reason);
- how the diagnosis looks for it: `propose(site, bundle)` (proposals screened one by one,
  linear in a magnitude where possible) or `scan(ctx)` (its own screening), `channels` (a
  kind a hammer test cannot see is screened on time histories only), `refine_n`,
  `repeatable` (may occur twice), `cost_rank` (Dask scheduling), `screened_by_default`, and
  `near` (at the truth's place, for the acceptance tables).

Add the name to `ORDER` in `tz3d/effects/kinds/__init__.py` for its place in this page, run
`python scripts/gen_docs.py`, and `tests/test_effect_registry.py` runs the new kind through
both models: applied at its bounds' midpoint, the response must change where the kind says
it acts and nowhere it says it does not. `stiffness_transition_wedge` was added this way
(one file). It is not screened by `diagnose` unless asked (`--kinds`): the acceptance table
of docs/diagnosis.md was measured without it.
"""


def effects_reference_markdown() -> str:
    lines = ["# Physical effects (`tz-effects/1`)", "",
             "An effect is a piece of physics a baseline model may lack. In a site file it is one",
             "`[[effects]]` table with a `kind` and its keys (SI units); the diagnosis names effects",
             "and reports fitted parameters with the same keys. Generated from the code.", ""]
    for kind in kinds().values():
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
    return "\n".join(lines) + "\n" + ADDING_AN_EFFECT
