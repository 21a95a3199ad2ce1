"""The layers of docs/architecture.md, enforced: every import of tz3d's own code (module level, in
functions, under TYPE_CHECKING: all of them) goes down the layer order or stays in its package,
and no two modules import each other, directly or round a cycle. Only the workflows and the
command line use the report writers, and nothing imports the command line."""

import ast
from pathlib import Path

import tz3d

PACKAGE = Path(tz3d.__file__).parent

# bottom first; a module may import its own package and the layers below its own
LAYERS = ("_version", "results", "params", "layout", "vehicle", "effects", "system", "solvers", "track2d", "fe3d",
          "simulate", "settlement", "measurements", "compare", "reports", "workflows", "cli", "__main__", "__init__")


def _module_name(path: Path, root: Path) -> str:
    rel = path.relative_to(root.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, root: Path = PACKAGE) -> list[tuple[str, int]]:
    """(tz3d module imported, line) for every import statement of the file."""
    name = _module_name(path, root)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([node.module] if node.module else []))
            # "from tz3d.solvers import mpi" imports the module tz3d.solvers.mpi (its package's
            # __init__ only implicitly); "from tz3d.solvers import solve_static" imports the __init__
            stem = root.parent / base.replace(".", "/")
            subs = [a.name for a in node.names if (stem / f"{a.name}.py").exists() or (stem / a.name).is_dir()]
            out += [(f"{base}.{name}", node.lineno) for name in subs]
            if len(subs) < len(node.names):
                out.append((base, node.lineno))
    return [(m, line) for m, line in out if m == "tz3d" or m.startswith("tz3d.")]


def _modules(root: Path = PACKAGE) -> dict[str, list[tuple[str, int]]]:
    return {_module_name(p, root): _imports(p, root) for p in sorted(root.rglob("*.py"))}


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _target(imported: str, known: set[str]) -> str:
    """The module an import names (an imported attribute is its module's)."""
    while imported not in known and "." in imported:
        imported = imported.rsplit(".", 1)[0]
    return imported


def upward_imports(root: Path = PACKAGE, layers: tuple[str, ...] = LAYERS) -> list[str]:
    mods = _modules(root)
    known = set(mods)
    rank = {name: k for k, name in enumerate(layers)}
    out = []
    for mod, imports in mods.items():
        own = _layer(mod)
        assert own in rank, f"{mod}: its package {own!r} has no place in LAYERS (docs/architecture.md)"
        for imported, line in imports:
            other = _layer(_target(imported, known))
            if other != own and rank[other] > rank[own]:
                out.append(f"{mod}:{line} imports {imported} ({own} -> {other})")
    return out


def module_cycles(root: Path = PACKAGE) -> list[list[str]]:
    """The strongly connected components of more than one module in the import graph (Tarjan).
    A package's ``__init__`` that re-exports its modules is no edge back: "from tz3d.pkg.mod
    import x" names the module, and only a module naming its own package's ``__init__`` counts."""
    mods = _modules(root)
    known = set(mods)
    graph = {m: sorted({_target(i, known) for i, _ in imps} - {m}) for m, imps in mods.items()}
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_every_import_goes_down_the_layers():
    assert upward_imports() == []


def test_no_import_cycle_between_modules():
    assert module_cycles() == []


def test_the_checks_see_an_upward_import_and_a_cycle(tmp_path):
    """The two checks fail where they should: a params module importing the diagnosis inside a
    function, and two modules importing each other (a copy of the package with both planted)."""
    import shutil

    copy = tmp_path / "tz3d"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    (copy / "params" / "planted.py").write_text("def f():\n    from tz3d.compare import diagnose\n")
    (copy / "layout_a.py").write_text("import tz3d.layout_b\n")
    (copy / "layout_b.py").write_text("from tz3d import layout_a\n")
    ups = upward_imports(copy, LAYERS[:4] + ("layout_a", "layout_b") + LAYERS[4:])
    assert [u for u in ups if "planted" in u] == ["tz3d.params.planted:2 imports tz3d.compare.diagnose (params -> compare)"]
    assert ["tz3d.layout_a", "tz3d.layout_b"] in module_cycles(copy)


def _uses(imports, package: str) -> bool:
    return any(m == package or m.startswith(package + ".") for m, _ in imports)


def test_only_workflows_and_the_cli_use_the_report_writers():
    offenders = [name for name, imports in _modules().items()
                 if _uses(imports, "tz3d.reports") and _layer(name) not in ("reports", "workflows", "cli")]
    assert offenders == []


def test_nothing_imports_the_command_line():
    """Only the program (``tz3d.__main__``, the ``tz3d`` command) runs it."""
    assert [name for name, imports in _modules().items()
            if _uses(imports, "tz3d.cli") and name not in ("tz3d.cli", "tz3d.__main__")] == []


def test_the_contracts_import_no_tz3d_code():
    assert _imports(PACKAGE / "params" / "contract.py") == []
    assert _imports(PACKAGE / "params" / "channels.py") == []
