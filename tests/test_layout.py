"""The layout's one rule that code can break silently: imports run service -> worker, never back."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports, at the top or inside a function."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_the_engine_imports_nothing_from_the_service_or_the_clients():
    backwards = {
        str(path.relative_to(ROOT)): sorted(
            m for m in imported_modules(path) if m.split(".")[0] in ("service", "heatskin")
        )
        for path in (ROOT / "worker").rglob("*.py")
    }
    assert not {path: modules for path, modules in backwards.items() if modules}


def test_the_clients_speak_only_http():
    """`heatskin.Client` and the Blender add-on run where the engine is not installed (a modding
    tool, Blender's own Python): they know the server only through its API (/v1/formats, /v1/params)."""
    reaching_in = {
        str(path.relative_to(ROOT)): sorted(
            m for m in imported_modules(path) if m.split(".")[0] in ("service", "worker")
        )
        for folder in ("heatskin", "blender")
        for path in (ROOT / folder).rglob("*.py")
    }
    assert not {path: modules for path, modules in reaching_in.items() if modules}
