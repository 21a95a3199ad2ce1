from pathlib import Path

from tz3d.params.docs import effects_reference_markdown, site_reference_markdown
from tz3d.results import QUANTITIES

DOCS = Path(__file__).parents[1] / "docs"


def test_generated_reference_pages_are_current():
    assert (DOCS / "site.md").read_text() == site_reference_markdown(), "run python scripts/gen_docs.py"
    assert (DOCS / "effects.md").read_text() == effects_reference_markdown(), "run python scripts/gen_docs.py"


def test_results_doc_names_every_quantity():
    text = (DOCS / "results.md").read_text()
    for name in QUANTITIES:
        assert f"`{name}`" in text, name
