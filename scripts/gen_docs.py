"""Regenerate the reference pages that are derived from the code."""

from pathlib import Path

from tz3d.params.docs import effects_reference_markdown, site_reference_markdown

DOCS = Path(__file__).parents[1] / "docs"
PAGES = {"site.md": site_reference_markdown, "effects.md": effects_reference_markdown}

if __name__ == "__main__":
    for name, fn in PAGES.items():
        (DOCS / name).write_text(fn())
        print(f"wrote docs/{name}")
