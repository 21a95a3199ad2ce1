"""Reference pages generated from the parameter and effect metadata (docs/site.md, docs/effects.md)."""

from __future__ import annotations

from tz3d.params.effects import EFFECT_KEYS
from tz3d.params.fields import section_docs
from tz3d.params.site import SECTIONS


def _fmt(v: object) -> str:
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


def effects_reference_markdown() -> str:
    from tz3d.effects.catalogue import CATALOGUE

    lines = ["# Physical effects (`tz-effects/1`)", "",
             "An effect is a piece of physics a baseline model may lack. In a site file it is one",
             "`[[effects]]` table with a `kind` and its keys (SI units); the diagnosis names effects",
             "and reports fitted parameters with the same keys. Generated from the code.", ""]
    for kind, info in CATALOGUE.items():
        lines += [f"## `{kind}`", "", info.meaning[0].upper() + info.meaning[1:] + ".", "",
                  "| key | unit | bounds | meaning |", "| --- | --- | --- | --- |"]
        for key, ks in EFFECT_KEYS[kind].items():
            lines.append(f"| `{key}` | {ks.unit} | [{ks.low:g}, {ks.high:g}] | {ks.doc} |")
        lines += ["", f"- receptance: {info.receptance}", f"- time histories: {info.time_history}",
                  f"- settlement: {info.settlement}", ""]
    return "\n".join(lines)
