"""The house rules of the code base, read from the source: services import `crossmaps.shared` and
their own package only, `shared` imports only itself, and no module imports itself back through
others (function-level imports included)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# Source folders and the package names they install as (pyproject's package-dir).
PACKAGES = {"crossmaps": ROOT / "crossmaps", "crossmaps.shared": ROOT / "shared",
            "crossmaps.services": ROOT / "services"}


def _modules() -> dict[str, Path]:
    modules = {}
    for package, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join((package, *parts))] = path
    return modules


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """Every crossmaps module `name` imports, anywhere in its body, resolved to a module."""
    found = set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            targets = [f"{base}.{alias.name}" for alias in node.names] + [base]
        else:
            continue
        for target in targets:
            while target and target not in MODULES:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def test_the_graph_sees_the_known_edges() -> None:
    """The reader resolves `from X import name` and package imports (else the rules prove
    nothing)."""
    assert "crossmaps.shared.wire" in GRAPH["crossmaps.services.mapper.node"]
    assert "crossmaps.services.mapper.fleet" in GRAPH["crossmaps.services.mapper.store"]
    assert "crossmaps.tools.procs" in GRAPH["crossmaps.tools.faults"]


@pytest.mark.parametrize("service", ["bridge", "encoder", "mapper", "query"])
def test_a_service_imports_shared_and_itself_only(service: str) -> None:
    own = f"crossmaps.services.{service}"
    wrong = {f"{name} -> {target}" for name, targets in GRAPH.items()
             if name == own or name.startswith(own + ".")
             for target in targets
             if not (target.startswith("crossmaps.shared") or target == own
                     or target.startswith(own + "."))}
    assert not wrong


def test_shared_imports_nothing_above_it() -> None:
    wrong = {f"{name} -> {target}" for name, targets in GRAPH.items()
             if name.startswith("crossmaps.shared") for target in targets
             if not target.startswith("crossmaps.shared")}
    assert not wrong


def test_no_import_circles() -> None:
    """No module reaches itself through the modules it imports (package __init__ files that
    re-export their own submodules excepted: a package importing its child is no circle)."""
    def edges(name: str) -> set[str]:
        return {t for t in GRAPH[name] if not (MODULES[name].name == "__init__.py"
                                               and t.startswith(name + "."))}

    circles = []
    for start in GRAPH:
        seen, stack = set(), [(start, (start,))]
        while stack:
            node, path = stack.pop()
            for nxt in edges(node):
                if nxt == start:
                    circles.append(" -> ".join((*path, nxt)))
                elif nxt not in seen:
                    seen.add(nxt)
                    stack.append((nxt, (*path, nxt)))
    assert not circles, circles[:5]
