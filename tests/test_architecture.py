"""The import rules of docs/architecture.md §2 hold: the test reads the rules table from the doc
and every `softnav` import from the source (also those inside functions and TYPE_CHECKING
blocks), so the doc and the code cannot drift apart. Also: no import cycle between modules (at
import time or in type annotations), and no private name imported from another module."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "softnav"
DOC = ROOT / "docs" / "architecture.md"


def _part(module: str) -> str:
    """The part a module belongs to: `sim`, `policy`, ... ; every `softnav.<x>.config` is `*.config`."""
    parts = module.split(".")
    if len(parts) >= 3 and parts[2] == "config":
        return "*.config"
    return parts[1] if len(parts) > 1 else "softnav"


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _deferred(tree: ast.AST) -> set[int]:
    """The ids of import nodes inside a function body (run when called, not when imported)."""
    return {
        id(node)
        for fn in ast.walk(tree)
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef))
        for node in ast.walk(fn)
        if isinstance(node, (ast.Import, ast.ImportFrom))
    }


def _imports(module: str, path: Path, deferred: bool = True) -> list[tuple[str, list[str], int]]:
    """(imported module, names taken from it, line) for every softnav import of one file; with
    `deferred=False`, not those inside function bodies."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found = []
    tree = ast.parse(path.read_text(), str(path))
    skip = set() if deferred else _deferred(tree)
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # a relative import: resolve it against the file's package
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            if base == "softnav" or base.startswith("softnav."):
                found.append((base, [a.name for a in node.names], node.lineno))
        elif isinstance(node, ast.Import):
            found += [(a.name, [], node.lineno) for a in node.names if a.name.startswith("softnav.")]
    return found


def _rules() -> dict[str, set[str] | None]:
    """The table under '## 2.' of docs/architecture.md: part(s) -> the parts they may import (None: any)."""
    text = DOC.read_text()
    section = text.split("## 2.", 1)[1].split("\n## ", 1)[0]
    rules: dict[str, set[str] | None] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 2 or not cells[0].startswith("`"):
            continue
        allowed = None if cells[1].startswith("anything") else set(re.findall(r"`([^`]+)`", cells[1]))
        for part in re.findall(r"`([^`]+)`", cells[0]):
            rules[part] = allowed
    return rules


def test_the_doc_has_a_rule_for_every_part():
    rules = _rules()
    missing = sorted({_part(m) for m in _modules()} - set(rules) - {"softnav", "configs", "data"})
    assert not missing, f"docs/architecture.md §2 has no import rule for {missing}"


def test_every_import_follows_the_rules_of_docs_architecture():
    rules = _rules()
    broken = []
    for module, path in _modules().items():
        here = _part(module)
        allowed = rules.get(here, set())
        for target, _, line in _imports(module, path):
            there = _part(target) if target != "softnav" else "softnav"
            if there in (here, "softnav") or allowed is None:
                continue
            if there == "cli" or there not in allowed:
                broken.append(f"{path.relative_to(ROOT)}:{line} ({here}) imports {target} ({there})")
    assert not broken, "imports that docs/architecture.md §2 does not allow:\n" + "\n".join(broken)


def test_evaluate_imports_nothing_from_train():
    for module, path in _modules().items():
        if _part(module) == "evaluate":
            assert not [t for t, _, _ in _imports(module, path) if _part(t) == "train"], path


def test_no_import_cycle_between_modules():
    """Module-level and TYPE_CHECKING imports form no cycle; an import deferred into a function
    (an optional backend loaded only when asked for) may point back."""
    modules = _modules()
    graph = {
        m: {t for t, _, _ in _imports(m, p, deferred=False) if t in modules and t != m} for m, p in modules.items()
    }
    for module, path in modules.items():  # `from softnav.x import y` may take the submodule softnav.x.y
        for target, names, _ in _imports(module, path, deferred=False):
            graph[module] |= {f"{target}.{n}" for n in names if f"{target}.{n}" in modules}
        graph[module] -= {m for m in graph[module] if module.startswith(m + ".")}  # a package's own __init__
    state: dict[str, int] = {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle = [*stack[stack.index(nxt) :], nxt] if nxt in stack else [node, nxt]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt, [*stack, nxt])
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])


def test_no_private_name_is_imported_from_another_module():
    private = []
    for module, path in _modules().items():
        for target, names, line in _imports(module, path):
            private += [f"{path.relative_to(ROOT)}:{line}: {target}.{n}" for n in names if n.startswith("_")]
    assert not private, "private names imported across modules:\n" + "\n".join(private)
