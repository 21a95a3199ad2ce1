"""The package layers of docs (architecture): imports flow down; only the workflows and the command
line use the report writers, and nothing imports the command line. Every import counts, also
those inside functions (the lazy ones)."""

import ast
from pathlib import Path

import tz3d

PACKAGE = Path(tz3d.__file__).parent


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        yield path.relative_to(PACKAGE).as_posix(), _imports(path)


def _uses(imports: set[str], package: str) -> bool:
    return any(m == package or m.startswith(package + ".") for m in imports)


def test_only_workflows_and_the_cli_use_the_report_writers():
    offenders = [name for name, imports in _modules()
                 if _uses(imports, "tz3d.reports") and not name.startswith(("reports/", "workflows/", "cli.py"))]
    assert offenders == []


def test_nothing_imports_the_command_line():
    assert [name for name, imports in _modules() if _uses(imports, "tz3d.cli") and name != "cli.py"] == []


def test_the_workflows_are_not_imported_below_them():
    below = [name for name, imports in _modules()
             if _uses(imports, "tz3d.workflows") and not name.startswith(("workflows/", "cli.py"))]
    assert below == []
